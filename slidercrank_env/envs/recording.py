"""Record an episode of a policy as an animated GIF (Pillow) or MP4 (imageio + ffmpeg)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def _actor(policy, action_space) -> Callable[[np.ndarray, bool], np.ndarray]:
    """policy: None (zero action), a callable obs -> action, or an object with the
    ``predict(observation, state, episode_start, deterministic) -> (action, state)`` protocol."""
    if policy is None:
        zero = np.zeros(action_space.shape, dtype=action_space.dtype)
        return lambda obs, start: zero
    if hasattr(policy, "predict"):
        memory = {"state": None}

        def act(obs, start):
            action, memory["state"] = policy.predict(obs, state=memory["state"], episode_start=np.array([start]),
                                                     deterministic=True)
            return action
        return act
    if callable(policy):
        return lambda obs, start: policy(obs)
    raise ValueError(f"policy must be None, a callable or have predict(), got {type(policy).__name__}")


def _write(path: Path, frames: list[np.ndarray], fps: float) -> None:
    suffix = path.suffix.lower()
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=max(20, round(1000 / fps)), loop=0)
    elif suffix == ".mp4":
        try:
            import imageio.v2 as imageio

            imageio.mimwrite(path, frames, fps=fps)
        except (ImportError, ValueError, RuntimeError) as err:
            raise ValueError(f"writing MP4 needs imageio with ffmpeg (pip install imageio-ffmpeg): {err}") from err
    else:
        raise ValueError(f"path must end in .gif or .mp4, got {path.name!r}")


def record_episode(env_id: str, policy=None, path: str | Path = "episode.gif", *, seed: int = 0,
                   max_steps: int | None = None, every: int = 2, fps: float | None = None,
                   env_kwargs: dict[str, Any] | None = None) -> dict:
    """Run one episode of ``policy`` on ``gym.make(env_id, render_mode="rgb_array",
    **env_kwargs)`` from ``reset(seed=seed)`` and write every ``every``-th frame to
    ``path`` (.gif or .mp4), played in real time unless ``fps`` is given.

    Returns ``{"path", "frames", "steps", "return"}``.

    >>> import tempfile, os
    >>> out = os.path.join(tempfile.mkdtemp(), "ep.gif")
    >>> record_episode("SliderCrankConstantSpeed-v0", None, out, max_steps=4)["frames"]
    3
    """
    import gymnasium as gym

    import slidercrank_env  # noqa: F401  (registers the ids)

    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    path = Path(path)
    env = gym.make(env_id, render_mode="rgb_array", **(env_kwargs or {}))
    try:
        act = _actor(policy, env.action_space)
        obs, _ = env.reset(seed=seed)
        frames, total, steps, start = [env.render()], 0.0, 0, True
        while max_steps is None or steps < max_steps:
            obs, reward, terminated, truncated, _ = env.step(act(obs, start))
            start, steps, total = False, steps + 1, total + float(reward)
            if steps % every == 0:
                frames.append(env.render())
            if terminated or truncated:
                break
        fps = fps if fps is not None else 1.0 / (env.unwrapped.dt * every)
        _write(path, frames, fps)
    finally:
        env.close()
    return {"path": str(path), "frames": len(frames), "steps": steps, "return": total}
