"""Per-speed reward scaling of the generalists' training (agents.reward_scale)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import agents.train as T  # noqa: E402
from agents.reward_scale import FLOOR, BestReturnScale, ScaledRewardVecEnv  # noqa: E402
from agents.sb3_vec_env import SliderCrankSB3VecEnv  # noqa: E402
from baselines.optimum import PERIODIC_MAX_STEPS, periodic_optimum  # noqa: E402
from benchmark.cli import main as cli  # noqa: E402

CS = "SliderCrankConstantSpeed-v0"
V0 = "SliderCrank-v0"
RANGE = {"omega_ref_range": [0.1, 0.45]}


@pytest.fixture(scope="module")
def scale():
    return BestReturnScale(RANGE, points=4)


def test_the_scale_is_the_best_return_per_step_held_at_the_floor(scale):
    omega_1 = scale.omega_1
    for om in scale.speeds:
        best = periodic_optimum(float(om), max_steps=PERIODIC_MAX_STEPS, objective="return")["return_per_episode"]
        assert scale(np.array([om * omega_1]))[0] == pytest.approx(max(abs(best), FLOOR) / 500, rel=1e-12)
    assert scale(np.array([0.1 * omega_1]))[0] == pytest.approx(FLOOR / 500)  # |R*| ~ 0.2 there
    inside = scale(np.linspace(0.1, 0.45, 9) * omega_1)
    assert np.all(np.diff(inside) >= 0) and inside[-1] > 40 * inside[0]


@pytest.mark.parametrize("env_id, n_actions", [(CS, 1), (V0, 2)])
def test_each_reward_is_scaled_at_the_speed_of_its_own_episode(scale, env_id, n_actions):
    """Short episodes, so that envs reset onto new speeds between steps."""
    kwargs = dict(num_envs=3, max_episode_steps=4, **RANGE)
    raw = SliderCrankSB3VecEnv(env_id, **kwargs)
    scaled = ScaledRewardVecEnv(SliderCrankSB3VecEnv(env_id, **kwargs), scale)
    for venv in (raw, scaled):
        venv.seed(7)
        venv.reset()
    action = np.full((3, n_actions), 0.3, dtype=np.float32)
    seen = set()
    for _ in range(10):
        _obs, r_raw, done_raw, infos = raw.step(action)
        _obs, r_scaled, done_scaled, _ = scaled.step(action)
        speeds = np.array([info["omega_ref"] for info in infos])  # the episode each reward belongs to
        seen.update(np.round(speeds, 9).tolist())
        assert np.array_equal(done_raw, done_scaled)
        np.testing.assert_allclose(r_scaled, r_raw / scale(speeds), rtol=1e-6)
    assert len(seen) > 3


def test_the_free_crank_is_scaled_by_the_prescribed_speed_best_return(scale):
    free = BestReturnScale(RANGE, points=4, env_id=V0)
    np.testing.assert_array_equal(free.speeds, scale.speeds)
    np.testing.assert_array_equal(free.log_scale, scale.log_scale)
    weights = {"vibration": 2.0, "tracking": 7.0}
    heavier = BestReturnScale({**RANGE, "reward_weights": weights}, points=4, env_id=V0)
    same = BestReturnScale({**RANGE, "reward_weights": {"vibration": 2.0}}, points=4)
    np.testing.assert_array_equal(heavier.log_scale, same.log_scale)  # the tracking weight has no say
    assert np.all(heavier.log_scale[scale.log_scale > np.log(FLOOR / 500)] >
                  scale.log_scale[scale.log_scale > np.log(FLOOR / 500)])


def test_config_refuses_an_unknown_scale(tmp_path, capsys):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"reward_scale": "relative"}))
    rc = cli(["train", "--algo", "ppo", "--env", V0, "--config", str(path), "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "reward_scale" in err and "reward_scale must be one of" in err


def test_a_scaled_training_runs_and_records_its_scale(tmp_path):
    run = tmp_path / "run"
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"reward_scale": "best_return", "env_kwargs": RANGE, "n_envs": 2,
                                "eval": {"freq": 512, "episodes": 2}, "checkpoint_freq": 512,
                                "hyperparams": {"n_steps": 128, "batch_size": 64, "n_epochs": 1}}))
    assert cli(["train", "--algo", "ppo", "--config", str(path), "--timesteps", "1024", "--out", str(run),
                "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["reward_scale"] == "best_return"
    assert np.load(run / "evaluations.npz")["results"].size
    from agents.policy import load_agent

    action, _ = load_agent(run).predict(np.zeros(6, dtype=np.float32), deterministic=True)
    assert action.shape == (1,)


def test_only_the_training_envs_are_scaled():
    cfg = T.resolve_config("ppo", CS, overrides={"reward_scale": "best_return", "env_kwargs": RANGE,
                                                 "n_envs": 2})
    train, evaluation = T.make_envs(cfg, 0, 2, training=True), T.make_envs(cfg, 0, 2, training=False)
    assert train.venv.scale is not None and evaluation.venv.scale is None  # the same chain, unscaled
    evaluation.reset()
    _obs, rewards, _dones, _infos = evaluation.step(np.zeros((2, 1), dtype=np.float32))
    assert np.all((rewards < 0) & (rewards > -1))  # the task's reward, not in units of the best return
    cfg["reward_scale"] = None
    assert not isinstance(T.make_envs(cfg, 0, 2, training=True).venv, ScaledRewardVecEnv)
