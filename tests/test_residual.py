"""Residual RL: the wrapper reproduces its baseline with a zero residual, clips, and a tiny
residual training through the CLI writes a run that loads back as one policy."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import baselines
import slidercrank_env  # noqa: F401
from agents.residual import ResidualActionWrapper, ResidualSpec, combine
from slidercrank_env import evaluation as E

V0 = "SliderCrank-v0"


def _wrapper_rollout(wrapper, seed, residual_of, steps=None):
    obs, _ = wrapper.reset(seed=seed)
    w, actions, done, k = [], [], False, 0
    while not done and (steps is None or k < steps):
        obs, _r, terminated, truncated, info = wrapper.step(residual_of(obs))
        w.append(info["w_mid"])
        actions.append(info["voltage"])
        done, k = terminated or truncated, k + 1
    return np.array(w), np.array(actions)


@pytest.mark.parametrize("base", ["fl", "pi-dvf"])
def test_zero_residual_reproduces_the_baseline_exactly(base):
    env = gym.make(V0)
    reference = E.rollout(baselines.make(base, V0), env, seed=1000)
    wrapper = ResidualActionWrapper(gym.make(V0), base=base, scale=0.7)
    w, voltage = _wrapper_rollout(wrapper, 1000, lambda obs: np.zeros(2, dtype=np.float32))
    np.testing.assert_array_equal(w, reference.w_mid)
    np.testing.assert_array_equal(voltage, reference.voltage)
    env.close()
    wrapper.close()


def test_the_applied_action_is_clipped_to_the_env_box():
    low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    out = combine(np.array([0.9, -0.8]), np.array([1.0, -1.0]), 0.5, low, high)
    np.testing.assert_array_equal(out, [1.0, -1.0])
    out = combine(np.array([0.1, 0.2]), np.array([5.0, -0.5]), 0.5, low, high)  # residual clipped to [-1, 1]
    np.testing.assert_allclose(out, [0.6, -0.05], rtol=1e-6)
    wrapper = ResidualActionWrapper(gym.make(V0), base="pi-dvf", scale=2.0)
    wrapper.reset(seed=3)
    base = wrapper.base_action
    _obs, _r, _te, _tr, info = wrapper.step(np.array([1.0, -1.0], dtype=np.float32))
    p = wrapper.unwrapped.params
    expected = np.clip(base + 2.0 * np.array([1.0, -1.0]), -1, 1)
    assert info["torque"] == pytest.approx(expected[0] * p.torque_limit, rel=1e-6)
    assert info["voltage"] == pytest.approx(expected[1] * p.voltage_limit, rel=1e-6)
    assert info["voltage"] == -p.voltage_limit
    wrapper.close()


def test_a_scale_per_action():
    wrapper = ResidualActionWrapper(gym.make(V0), base="pi-dvf", scale=[0.1, 1.0])
    wrapper.reset(seed=3)
    base = wrapper.base_action
    _obs, _r, _te, _tr, info = wrapper.step(np.array([1.0, -0.5], dtype=np.float32))
    p = wrapper.unwrapped.params
    expected = np.clip(base + np.array([0.1, -0.5]), -1, 1)
    assert info["torque"] == pytest.approx(expected[0] * p.torque_limit, rel=1e-6)
    assert info["voltage"] == pytest.approx(expected[1] * p.voltage_limit, rel=1e-6)
    spec = wrapper.residual_spec
    assert spec.to_dict()["scale"] == [0.1, 1.0] and ResidualSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(ValueError, match="the env has 1 actions, got 2 scales"):
        ResidualActionWrapper(gym.make("SliderCrankConstantSpeed-v0"), base="pi-dvf", scale=[0.1, 1.0])
    for bad in ([], [0.1, -1.0], [0.1, True]):
        with pytest.raises(ValueError, match="scale must be"):
            ResidualSpec("pi-dvf", scale=bad)
    wrapper.close()


def test_observation_carries_the_base_action_when_asked():
    with_base = ResidualActionWrapper(gym.make(V0), base="fl")
    plain = ResidualActionWrapper(gym.make(V0), base="fl", include_base_action=False)
    obs, _ = with_base.reset(seed=5)
    obs_plain, _ = plain.reset(seed=5)
    assert obs.shape == (obs_plain.shape[0] + 2,) and with_base.observation_space.contains(obs)
    np.testing.assert_array_equal(obs[:-2], obs_plain)
    np.testing.assert_array_equal(obs[-2:], with_base.base_action)
    assert plain.observation_space == plain.env.observation_space
    assert with_base.action_space.shape == (2,) and float(with_base.action_space.high[0]) == 1.0


def test_the_pi_recipe_leaves_the_whole_voltage_to_the_agent():
    """agents/configs/residual_pi.json: its base holds the speed with torque and applies no voltage."""
    recipe = json.loads((Path(__file__).resolve().parents[1] / "agents/configs/residual_pi.json").read_text())
    wrapper = ResidualActionWrapper(gym.make(V0), **recipe["residual"])
    wrapper.reset(seed=1000)
    torques, voltages = [], []
    for _ in range(200):
        torques.append(float(wrapper.base_action[0]))
        voltages.append(wrapper.step(np.zeros(2, dtype=np.float32))[4]["voltage"])
    assert np.all(np.array(voltages) == 0.0) and np.ptp(torques) > 0.01
    wrapper.close()


def test_a_computed_torque_base_keeps_the_speed_under_the_agents_voltage():
    """The torque is re-solved for the applied voltage: a voltage residual the base did not
    plan for leaves the crank speed as the base alone holds it."""
    options = {"speed_bandwidth": 80, "speed_damping": 0.6, "added_damping": 0.0, "computed_torque": True}
    voltage = np.sin(np.arange(300) * 0.37).astype(np.float32)
    err = {}
    for reconciled in (True, False):
        wrapper = ResidualActionWrapper(gym.make(V0, omega_ref=0.25), base="pi-dvf", scale=[0.2, 1.0],
                                        base_options=options)
        if not reconciled:
            wrapper.controller.reconcile = lambda observation, base_action, applied: applied
        wrapper.reset(seed=1000)
        speed = [wrapper.step(np.array([0.0, v], dtype=np.float32))[4]["theta_dot"] for v in voltage]
        w_ref = wrapper.unwrapped.omega_ref_rad_s
        err[reconciled] = np.sqrt(np.mean((np.array(speed[100:]) - w_ref) ** 2)) / w_ref
        wrapper.close()
    assert err[True] < err[False] / 10


def test_spec_validation():
    spec = ResidualSpec.from_dict({"base": "pi-dvf", "scale": 0.25})
    assert ResidualSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(TypeError, match="unexpected keyword argument 'scal'"):
        ResidualSpec.from_dict({"base": "fl", "scal": 0.2})
    with pytest.raises(ValueError, match="base"):
        ResidualSpec("no-such")
    with pytest.raises(ValueError, match="scale"):
        ResidualSpec("fl", scale=0.0)
    with pytest.raises(TypeError, match="unexpected keyword argument"):
        ResidualActionWrapper(gym.make(V0), base="fl", gain=1.0)


TINY_PPO = {"n_envs": 2, "eval": {"freq": 128, "episodes": 1}, "checkpoint_freq": 128,
            "hyperparams": {"n_steps": 64, "batch_size": 64, "n_epochs": 2}}


def test_tiny_residual_training_through_cli_loads_back_for_evaluation(tmp_path):
    pytest.importorskip("stable_baselines3")
    from agents.policy import load_agent
    from agents.residual import ResidualPolicy
    from agents.train import resolve_config
    from benchmark.cli import main as cli

    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY_PPO))
    out = tmp_path / "residual_run"
    rc = cli(["train", "--algo", "ppo", "--env", V0, "--residual", "pi-dvf", "--residual-scale", "0.3",
              "--timesteps", "256", "--seed", "1", "--config", str(cfg), "--out", str(out), "--quiet"])
    assert rc == 0
    for name in ("model.zip", "vecnormalize.pkl", "meta.json", "config.json", "command.txt", "evaluations.npz",
                 "learning_curve.csv", "learning_curve.png"):
        assert (out / name).is_file(), name
    spec = {"base": "pi-dvf", "scale": 0.3, "include_base_action": True, "base_options": {}}
    assert json.loads((out / "meta.json").read_text())["residual"] == spec
    assert json.loads((out / "config.json").read_text())["residual"] == spec

    policy = load_agent(out)
    assert isinstance(policy, ResidualPolicy) and policy.residual_spec == ResidualSpec(**spec)
    evaluation = E.evaluate(policy, V0, n_episodes=1, seeds=[1000])
    assert np.isfinite(evaluation.metrics[0]["rms_w_mm"])

    # the policy object and the training wrapper apply the same actions
    wrapper = ResidualActionWrapper(gym.make(V0), **spec)
    w, _ = _wrapper_rollout(wrapper, 1000, lambda obs: policy.agent.predict(obs, deterministic=True)[0])
    np.testing.assert_array_equal(w, evaluation.trajectories[0].w_mid)
    wrapper.close()

    # batched observations give the rows' actions
    env = gym.make_vec(V0, num_envs=3, vectorization_mode="vector_entry_point")
    obs, _ = env.reset(seed=2)
    batch, _ = policy.predict(obs, episode_start=np.ones(3, dtype=bool))
    rows = np.stack([policy.predict(o, episode_start=np.ones(1, dtype=bool))[0] for o in obs])
    np.testing.assert_allclose(batch, rows, rtol=1e-6, atol=1e-7)
    env.close()

    with pytest.raises(ValueError, match="does not apply"):
        resolve_config("ppo", V0, overrides={"residual": {"base": "smc-eq"}})
