"""The trainer on the native vector env: the default, its env options, the batched residual,
episode statistics, parallel evaluation, seed determinism, and the SB3 VecEnv options."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import slidercrank_env  # noqa: E402, F401
from agents.policy import load_agent  # noqa: E402
from agents.residual import ResidualActionWrapper, residual_vec_env  # noqa: E402
from agents.sb3_vec_env import SliderCrankSB3VecEnv  # noqa: E402
from agents.train import make_envs, resolve_config, train  # noqa: E402

V0, CS = "SliderCrank-v0", "SliderCrankConstantSpeed-v0"
TINY_PPO = {"n_envs": 2, "eval": {"freq": 256, "episodes": 2}, "checkpoint_freq": 512,
            "hyperparams": {"n_steps": 64, "batch_size": 64, "n_epochs": 2}}
TINY_SAC = {"n_envs": 2, "eval": {"freq": 200, "episodes": 2}, "checkpoint_freq": 400,
            "hyperparams": {"learning_starts": 100, "batch_size": 32, "buffer_size": 1000, "train_freq": 4,
                            "gradient_steps": 1}}
RANDOMIZE = {"EI": [0.7, 1.3], "m_s": [0.7, 1.3]}


def _train(tmp_path, name, algo="ppo", env=CS, steps=512, seed=1, **overrides):
    tiny = TINY_PPO if algo == "ppo" else TINY_SAC
    return train(algo, env, tmp_path / name, seed=seed, timesteps=steps, quiet=True,
                 overrides={**tiny, **overrides})


def _native(venv):
    """The native vector env under a training env's wrappers."""
    return venv.unwrapped.venv


def _parameters(run_dir) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in load_agent(run_dir).model.policy.parameters()]


def test_native_is_the_default_and_a_run_records_its_throughput(tmp_path):
    for algo in ("ppo", "sac", "tqc", "crossq"):
        assert resolve_config(algo, V0)["vec_env"] == "native"
    cfg = resolve_config("ppo", V0)
    assert cfg["n_envs"] == 256 and resolve_config("ppo", CS)["n_envs"] == 8
    # the SliderCrank-v0 block is the committed study's best trial with the study's budget (the
    # study's own evaluation and checkpoint periods aside)
    study = Path(__file__).resolve().parents[1] / "docs" / "results" / "tune" / "ppo_slidercrank_local"
    assert cfg["total_timesteps"] == json.loads((study / "spec.json").read_text())["total_timesteps"]

    def leaves(block, prefix=""):
        for key, value in block.items():
            if isinstance(value, dict) and key != "net_arch":
                yield from leaves(value, f"{prefix}{key}.")
            else:
                yield prefix + key, value

    def lookup(block, dotted):
        for part in dotted.split("."):
            block = block[part]
        return block

    best = json.loads((study / "best.json").read_text())["config"]
    tuned = [key for key, _value in leaves(best) if key not in ("eval.freq", "checkpoint_freq")]
    assert "hyperparams.learning_rate" in tuned and "normalize.norm_reward" in tuned
    assert {key: lookup(cfg, key) for key in tuned} == {key: lookup(best, key) for key in tuned}
    run = _train(tmp_path, "run", steps=1024)
    meta = json.loads((run / "meta.json").read_text())
    assert meta["vec_env"] == "native" and meta["num_timesteps"] == 1024
    # wall_time_s is recorded to 0.1 s: the wall implied by steps/s lies within its rounding
    assert abs(1024 / meta["steps_per_s"] - meta["wall_time_s"]) <= 0.05 + 1e-6
    model = load_agent(run).model
    assert len(model.ep_info_buffer) == 2  # VecMonitor: each of the 2 envs finished its 500-step episode
    assert all(ep["l"] == 500 for ep in model.ep_info_buffer)
    with np.load(run / "evaluations.npz") as data:  # the eval episodes run in parallel envs
        assert data["timesteps"].tolist() == [256, 512, 768, 1024]
        assert data["results"].shape == (4, 2) and (data["ep_lengths"] == 500).all()


@pytest.mark.parametrize("env_kwargs", [{"obs_noise": 0.02}, {"action_delay": 1}, {"randomize": RANDOMIZE}],
                         ids=["obs_noise", "action_delay", "randomize"])
def test_env_options_reach_the_native_training_env(tmp_path, env_kwargs):
    run = _train(tmp_path, "run", env=V0, env_kwargs=env_kwargs)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env_kwargs"] == env_kwargs == json.loads((run / "meta.json").read_text())["env_kwargs"]
    venv, plain = make_envs(cfg, 0, 3, training=False), make_envs({**cfg, "env_kwargs": {}}, 0, 3, training=False)
    native = _native(venv)
    assert {k: native.config[k] for k in env_kwargs} == env_kwargs
    venv.reset()
    plain.reset()
    _, _, _, infos = venv.step(np.ones((3, 2), dtype=np.float32))
    _, _, _, plain_infos = plain.step(np.ones((3, 2), dtype=np.float32))
    if "obs_noise" in env_kwargs:
        assert not np.array_equal(venv.get_original_obs(), plain.get_original_obs())
    if "action_delay" in env_kwargs:  # the first step applies the zero action that was pending
        assert infos[0]["voltage"] == 0.0 and plain_infos[0]["voltage"] != 0.0
    if "randomize" in env_kwargs:
        EI = [native.episode_params(i).EI for i in range(3)]
        assert len(set(EI)) == 3 and all(0.7 * native.params.EI <= e <= 1.3 * native.params.EI for e in EI)


@pytest.mark.parametrize("base_options", [{}, {"computed_torque": True}])
def test_batched_residual_equals_the_wrapper_on_each_env_across_episode_ends(base_options):
    spec = {"base": "pi-dvf", "scale": 0.3, "base_options": base_options}
    venv = residual_vec_env(SliderCrankSB3VecEnv(V0, num_envs=1), V0, {}, **spec)
    venv.seed(7)
    obs = venv.reset()
    wrapper = ResidualActionWrapper(gym.make(V0), **spec)
    reference, _ = wrapper.reset(seed=7)
    np.testing.assert_array_equal(obs[0], reference)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(1050):
        action = rng.uniform(-1, 1, (1, 2)).astype(np.float32)
        obs, rewards, dones, infos = venv.step(action)
        reference, reward, terminated, truncated, _ = wrapper.step(action[0])
        assert dones[0] == (terminated or truncated) and rewards[0] == np.float32(reward)
        if dones[0]:
            np.testing.assert_array_equal(infos[0]["terminal_observation"], reference)
            reference, _ = wrapper.reset()
            ends += 1
        np.testing.assert_array_equal(obs[0], reference)
    assert ends == 2


def test_batched_residual_with_zero_correction_is_the_batched_baseline():
    import baselines

    n = 3
    venv = residual_vec_env(SliderCrankSB3VecEnv(V0, num_envs=n), V0, {}, base="fl", scale=0.5)
    plain = SliderCrankSB3VecEnv(V0, num_envs=n)
    controller = baselines.make("fl", V0)
    venv.seed(3)
    plain.seed(3)
    obs, plain_obs = venv.reset(), plain.reset()
    state, starts, ended = None, np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    for _ in range(520):
        action, state = controller.predict(plain_obs, state=state, episode_start=starts)
        np.testing.assert_array_equal(obs[:, -2:], action)  # the agent observes the base action
        obs, rewards, dones, _ = venv.step(np.zeros((n, 2), dtype=np.float32))
        plain_obs, plain_rewards, starts, _ = plain.step(action)
        np.testing.assert_array_equal(rewards, plain_rewards)
        np.testing.assert_array_equal(obs[:, :-2], plain_obs)
        ended |= starts
    assert ended.all()  # every env went through an episode end


def test_residual_training_on_the_native_env_loads_back(tmp_path):
    from agents.residual import ResidualPolicy

    run = _train(tmp_path, "residual", env=V0, residual={"base": "pi-dvf", "scale": 0.3})
    assert json.loads((run / "meta.json").read_text())["residual"]["base"] == "pi-dvf"
    policy = load_agent(run)
    assert isinstance(policy, ResidualPolicy)
    env = gym.make(V0)
    obs, _ = env.reset(seed=0)
    action, _ = policy.predict(obs)
    assert action.shape == (2,) and env.action_space.contains(action)


@pytest.mark.parametrize("algo, vec_env", [("ppo", "native"), ("sac", "native"), ("ppo", "dummy")])
def test_two_trainings_with_one_seed_are_identical(tmp_path, algo, vec_env):
    steps = 512 if algo == "ppo" else 400
    first = _parameters(_train(tmp_path, "a", algo, steps=steps, seed=5, vec_env=vec_env))
    second = _parameters(_train(tmp_path, "b", algo, steps=steps, seed=5, vec_env=vec_env))
    other = _parameters(_train(tmp_path, "c", algo, steps=steps, seed=6, vec_env=vec_env))
    assert all(np.array_equal(x, y) for x, y in zip(first, second))
    assert not all(np.array_equal(x, y) for x, y in zip(first, other))


def test_subproc_vec_env_is_an_option(tmp_path):
    run = _train(tmp_path, "subproc", vec_env="subproc", residual={"base": "fl"})
    meta = json.loads((run / "meta.json").read_text())
    assert meta["vec_env"] == "subproc" and meta["num_timesteps"] == 512
    with np.load(run / "evaluations.npz") as data:
        assert data["timesteps"].tolist() == [256, 512]


def test_an_extra_callback_runs_beside_the_trainers_own(tmp_path):
    from stable_baselines3.common.callbacks import BaseCallback

    class Count(BaseCallback):
        def _on_step(self) -> bool:
            return True

    count = Count()
    train("ppo", CS, tmp_path / "run", timesteps=512, overrides=TINY_PPO, quiet=True, callback=count)
    assert count.n_calls == 512 // TINY_PPO["n_envs"] and count.num_timesteps == 512
