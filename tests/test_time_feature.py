"""The time feature: training envs count the episode down and end it as terminal, and the
loaded agent sees, step for step, the feature that training gave it."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import slidercrank_env  # noqa: F401
from slidercrank_env import evaluation as E

pytest.importorskip("stable_baselines3")

from agents.time_feature import HORIZON, TimeFeaturePolicy, time_feature_vec_env  # noqa: E402

CS = "SliderCrankConstantSpeed-v0"


def test_the_feature_counts_the_episode_down_and_its_time_limit_is_terminal():
    from agents.sb3_vec_env import SliderCrankSB3VecEnv

    plain, timed = SliderCrankSB3VecEnv(CS, num_envs=2), time_feature_vec_env(SliderCrankSB3VecEnv(CS, num_envs=2))
    plain.seed(3)
    timed.seed(3)
    obs_plain, obs = plain.reset(), timed.reset()
    np.testing.assert_array_equal(obs[:, :-1], obs_plain)
    assert obs.shape == (2, obs_plain.shape[1] + 1) and timed.observation_space.shape == (obs.shape[1],)
    np.testing.assert_array_equal(obs[:, -1], 1.0)
    actions = np.zeros((2, 1), dtype=np.float32)
    for k in range(1, HORIZON + 1):
        obs_plain, _, dones_plain, infos_plain = plain.step(actions)
        obs, _, dones, infos = timed.step(actions)
        np.testing.assert_array_equal(dones, dones_plain)
        np.testing.assert_array_equal(obs[:, :-1], obs_plain)
        if k < HORIZON:
            assert not dones.any()
            np.testing.assert_allclose(obs[:, -1], 1.0 - k / HORIZON, rtol=0, atol=1e-7)
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos_plain)
    assert not any("TimeLimit.truncated" in info for info in infos)
    for info, info_plain in zip(infos, infos_plain):
        np.testing.assert_array_equal(info["terminal_observation"][:-1], info_plain["terminal_observation"])
        assert info["terminal_observation"][-1] == 0.0
    np.testing.assert_array_equal(obs[:, -1], 1.0)  # the next episode starts afresh


class _Recorder:
    meta = {"algo": "ppo", "env_id": CS, "env_kwargs": {}, "name": "recorder"}

    def __init__(self):
        self.seen = []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        self.seen.append(obs[..., -1].copy())
        return np.zeros(obs.shape[:-1] + (1,), dtype=np.float32), state


def test_the_policy_counts_its_steps_from_episode_start():
    recorder = _Recorder()
    policy = TimeFeaturePolicy(recorder)
    result = E.evaluate(policy, CS, n_episodes=2, seeds=[1000, 1001])
    steps = [len(t.w_mid) for t in result.trajectories]
    assert steps == [HORIZON, HORIZON]
    expected = np.concatenate([1.0 - np.arange(HORIZON) / HORIZON] * 2)
    np.testing.assert_allclose(np.array(recorder.seen, dtype=float), expected, rtol=0, atol=1e-7)

    # batched: each row restarts where its episode starts
    recorder.seen.clear()
    obs = np.zeros((3, 6), dtype=np.float32)
    _, state = policy.predict(obs, state=(np.array([5, 7, 9]), None), episode_start=np.array([True, False, True]))
    np.testing.assert_allclose(recorder.seen[-1], [1.0, 1.0 - 7 / HORIZON, 1.0], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(state[0], [1, 8, 1])
    # without state or episode_start every call reads as a first step
    policy.predict(obs[0])
    policy.predict(obs[0])
    assert recorder.seen[-2:] == [1.0, 1.0]


TINY_PPO = {"n_envs": 2, "eval": {"freq": 128, "episodes": 1}, "checkpoint_freq": 128, "time_feature": True,
            "hyperparams": {"n_steps": 64, "batch_size": 64, "n_epochs": 2}}


def test_a_tiny_time_feature_training_loads_back_as_the_policy_it_trained(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.policy import load_agent
    from agents.train import ConfigError, resolve_config, train

    run = train("ppo", CS, tmp_path / "run", seed=1, timesteps=256, overrides=TINY_PPO, quiet=True)
    assert json.loads((run / "meta.json").read_text())["time_feature"] is True
    assert json.loads((run / "config.json").read_text())["time_feature"] is True
    policy = load_agent(run)
    assert isinstance(policy, TimeFeaturePolicy)
    evaluation = E.evaluate(policy, CS, n_episodes=1, seeds=[1000])

    # the same policy stepped through the training's wrapper gives the same episode
    inner = policy.agent
    venv = time_feature_vec_env(DummyVecEnv([lambda: gym.make(CS)]))
    venv.seed(1000)
    obs, w_mid, done = venv.reset(), [], False
    while not done:
        action, _ = inner.model.predict(inner.normalize(obs), deterministic=True)
        obs, _, dones, infos = venv.step(action)
        w_mid.append(infos[0]["w_mid"])
        done = bool(dones[0])
    np.testing.assert_array_equal(np.array(w_mid), evaluation.trajectories[0].w_mid)

    with pytest.raises(ConfigError, match="time_feature must be true or false"):
        resolve_config("sac", CS, overrides={"time_feature": "yes"})
