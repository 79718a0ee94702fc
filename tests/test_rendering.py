"""Rendering: rgb_array frames, headless human mode, vector frames and the GIF recorder."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PIL import Image  # noqa: E402

import slidercrank_env  # noqa: E402,F401
from slidercrank_env.envs import record_episode  # noqa: E402
from slidercrank_env.envs.rendering import FRAME_SIZE, render_frame, rod_points  # noqa: E402
from slidercrank_env.physics import SliderCrankModel, SliderCrankParams  # noqa: E402

HEIGHT_WIDTH = (FRAME_SIZE[1], FRAME_SIZE[0])


@pytest.mark.parametrize("env_id", ["SliderCrank-v0", "SliderCrankConstantSpeed-v0"])
def test_rgb_array_frame(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.shape == HEIGHT_WIDTH + (3,) and first.dtype == np.uint8
    assert len(np.unique(first.reshape(-1, 3), axis=0)) > 10  # a drawing, not a blank
    for _ in range(10):
        env.step(np.ones(env.action_space.shape, dtype=np.float32))
    assert not np.array_equal(env.render(), first)


def test_frame_shows_the_deflection():
    model = SliderCrankModel(SliderCrankParams.paper())
    straight = render_frame(model, [0.3, 0.0, 6.0, 0.0])
    bent = render_frame(model, [0.3, 0.02, 6.0, 0.0])
    moved = np.any(straight != bent, axis=2)
    assert moved[60:].sum() > 300  # below the readouts: the rod (20 mm drawn x3) moved
    pts, x = rod_points(model, np.array([0.3, 0.02, 6.0, 0.0]))
    mid = pts[len(x) // 2] - (pts[0] + pts[-1]) / 2
    assert np.linalg.norm(mid) == pytest.approx(0.02, rel=1e-9)  # w(l/2) normal to the chord


def test_human_mode_is_headless_safe():
    env = gym.make("SliderCrankConstantSpeed-v0", render_mode="human")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(1, dtype=np.float32))
    assert env.render() is None
    env.close()


def test_vector_render_gives_one_frame_per_env():
    envs = gym.make_vec("SliderCrank-v0", num_envs=2, vectorization_mode="vector_entry_point", render_mode="rgb_array")
    envs.reset(seed=0)
    frames = envs.render()
    assert len(frames) == 2 and all(f.shape == HEIGHT_WIDTH + (3,) for f in frames)
    assert not np.array_equal(frames[0], frames[1])


def test_record_episode_writes_a_gif(tmp_path):
    path = tmp_path / "episode.gif"
    calls = []

    def policy(obs):
        calls.append(obs)
        return np.array([0.0, 0.5], dtype=np.float32)

    summary = record_episode("SliderCrank-v0", policy, path, max_steps=6, every=2)
    assert path.exists() and summary["steps"] == 6 and summary["frames"] == 4 and len(calls) == 6
    with Image.open(path) as gif:
        assert gif.n_frames == 4 and gif.size == FRAME_SIZE
    with pytest.raises(ValueError, match="gif"):
        record_episode("SliderCrank-v0", None, tmp_path / "episode.avi", max_steps=1)
