"""The single environments: registration, API checkers, the spec in the docstrings,
arguments, reward, observation, episode end, determinism and pickling."""

from __future__ import annotations

import json
import math
import pickle
import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import slidercrank_env
from slidercrank_env.envs import (
    SliderCrankConstantSpeedEnv,
    SliderCrankEnv,
    env_config,
    make_layout,
    scale_action,
    unscale_action,
)
from slidercrank_env.envs.config import W_FAIL_PER_LENGTH
from slidercrank_env.envs.info import INFO_KEYS
from slidercrank_env.physics import SliderCrankModel, SliderCrankParams, rk4_step

IDS = ["SliderCrank-v0", "SliderCrankConstantSpeed-v0"]
CLASSES = {"SliderCrank-v0": SliderCrankEnv, "SliderCrankConstantSpeed-v0": SliderCrankConstantSpeedEnv}
SEEDS = [0, 7]


def zeros(env):
    return np.zeros(env.action_space.shape, dtype=np.float32)


def rollout(env, seed, n_steps, actions=None):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(seed)
    for _ in range(n_steps):
        a = actions if actions is not None else rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(a)
        out.append(np.concatenate([obs, [reward, terminated, info["theta"], info["w_mid"]]]))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs)
    return out


# ----- registration -------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_registered_with_entry_points_and_time_limit(env_id):
    spec = gym.spec(env_id)
    assert spec.entry_point.startswith("slidercrank_env.envs.single:")
    assert spec.vector_entry_point.startswith("slidercrank_env.envs.vector:")
    assert spec.max_episode_steps == 500


def test_double_registration_is_harmless():
    import importlib

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(slidercrank_env)
    assert gym.spec("SliderCrank-v0").max_episode_steps == 500


HEAVY = ("torch", "stable_baselines3", "matplotlib", "agents", "scipy.integrate")


def _loaded_after(code: str) -> list[str]:
    names = list(HEAVY) + ["numba", "slidercrank_env.envs"]
    probe = code + f"\nimport json, sys; print(json.dumps([m for m in {names!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_fresh_process_make_and_light_import():
    assert _loaded_after("import slidercrank_env") == []
    loaded = _loaded_after("import gymnasium as gym\nenv = gym.make('slidercrank_env:SliderCrank-v0')\n"
                           "env.reset(seed=0); env.step(env.action_space.sample())")
    assert not set(loaded) & set(HEAVY) and "slidercrank_env.envs" in loaded


# ----- API checkers ---------------------------------------------------------------------
def _checked(fn):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn()
    return [str(w.message) for w in caught]


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("kwargs", [{}, {"observation": "sensors", "obs_noise": 0.01, "action_delay": 1}])
def test_gymnasium_check_env(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    assert _checked(lambda: check_env(env.unwrapped)) == []
    messages = _checked(lambda: check_env(env))
    assert all("different from the unwrapped" in m for m in messages), messages


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id)
    assert _checked(lambda: sb3_check_env(env, warn=True)) == []


# ----- the docstring is the spec ----------------------------------------------------------
SECTIONS = ["Description", "Dynamics", "Action Space", "Observation Space", "Rewards", "Starting State",
            "Episode End", "Arguments", "Version History"]


@pytest.mark.parametrize("cls", [SliderCrankEnv, SliderCrankConstantSpeedEnv])
def test_docstring_has_spec_sections_tables_and_example(cls):
    doc = cls.__doc__
    for section in SECTIONS:
        assert re.search(rf"^\s*## {section}\s*$", doc, re.M), section
    positions = [doc.index(f"## {s}") for s in SECTIONS]
    assert positions == sorted(positions)
    for table_of in ("## Action Space", "## Observation Space"):
        block = doc[doc.index(table_of):].split("##", 2)[1]
        assert "| Num" in block and "Unit" in block and "rad/s" in doc
    assert ">>> env = gym.make(" in doc


# ----- arguments ----------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_unknown_arguments_raise_type_error_and_invalid_values_value_error(env_id):
    with pytest.raises(TypeError, match="got an unexpected keyword argument 'omega_reference'; valid: .*'omega_ref'"):
        gym.make(env_id, omega_reference=0.4)
    with pytest.raises(TypeError, match="got unexpected keyword arguments 'a', 'frameskip'"):
        gym.make(env_id, frameskip=2, a=1)
    bad = [({"omega_ref": -0.1}, "omega_ref"), ({"omega_ref": float("nan")}, "omega_ref"),
           ({"omega_ref_range": [0.5, 0.3]}, "omega_ref_range"), ({"obs_noise": -1.0}, "obs_noise"),
           ({"action_delay": 1.5}, "action_delay"), ({"observation": "pixels"}, "observation"),
           ({"start": "moving"}, "start"), ({"ideal_actuators": 1}, "ideal_actuators"),
           ({"params": {"EI": -1.0}}, "EI"), ({"params": {"bogus": 1.0}}, "bogus"),
           ({"randomize": {"EI": [0.0, 1.2]}}, "EI"), ({"randomize": {"n_modes": [1, 2]}}, "n_modes"),
           ({"randomize": {"r": [1.0, 4.0]}}, "randomize"), ({"reward_weights": {"vib": 1.0}}, "vib"),
           ({"dt": 0.0}, "dt"), ({"initial_deflection": 1.0}, "initial_deflection")]
    for kwargs, name in bad:
        with pytest.raises(ValueError, match=name):
            gym.make(env_id, **kwargs)
    with pytest.raises(ValueError, match="render_mode"):
        CLASSES[env_id](render_mode="ascii")


def test_constant_speed_rejects_rest_start_and_tracking_weight():
    with pytest.raises(ValueError, match="start"):
        gym.make("SliderCrankConstantSpeed-v0", start="rest")
    with pytest.raises(ValueError, match="tracking"):
        gym.make("SliderCrankConstantSpeed-v0", reward_weights={"tracking": 1.0})


@pytest.mark.parametrize("env_id", IDS)
def test_config_is_json_and_rebuilds_the_env(env_id):
    kwargs = {"params": {"preset": "steel_strip", "n_modes": 2}, "omega_ref_range": [0.3, 0.35],
              "randomize": {"EI": [0.9, 1.1]}, "obs_noise": 0.02, "action_delay": 2}
    env = gym.make(env_id, **kwargs)
    cfg = env.unwrapped.config
    assert json.loads(json.dumps(cfg)) == cfg
    assert cfg == env_config(env_id, **kwargs)
    assert gym.make(env_id, **cfg).unwrapped.config == cfg
    assert env.unwrapped.params == SliderCrankParams.steel_strip(n_modes=2)
    assert make_layout(env_id, **kwargs) == env.unwrapped.layout


def test_contract_attributes():
    env = gym.make("SliderCrank-v0", omega_ref=0.3).unwrapped
    env.reset(seed=0)
    assert isinstance(env.params, SliderCrankParams) and isinstance(env.model, SliderCrankModel)
    assert env.dt == 0.01 and env.n_substeps == 1
    assert env.omega_ref_rad_s == pytest.approx(0.3 * env.params.omega_1)
    assert env.layout.size == env.observation_space.shape[0] == 8
    three = gym.make("SliderCrank-v0", params={"n_modes": 3}).unwrapped
    assert three.observation_space.shape == (12,)
    assert three.params.omegas[-1] * three.dt / three.n_substeps <= 0.3


# ----- actions -------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises_and_changes_nothing(env_id, bad):
    env = gym.make(env_id)
    env.reset(seed=0)
    before = env.unwrapped.state
    action = zeros(env)
    action[-1] = bad
    with pytest.raises(ValueError, match="finite"):
        env.step(action)
    np.testing.assert_array_equal(env.unwrapped.state, before)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(5, dtype=np.float32))


@pytest.mark.parametrize("make", [
    lambda v: np.array(v, dtype=np.float64),  # numba's dispatcher, float64 kernel
    lambda v: np.repeat(np.array(v, dtype=np.float32), 2)[::2],  # strided float32: the direct entry
    lambda v: np.array(v, dtype=">f4"),  # non-native byte order: converted
    lambda v: list(v),
])
def test_every_action_form_steps_like_a_float32_array(make):
    """The single env calls its float32 kernel directly (no dispatcher) for float32 arrays;
    every other form takes the checked path; all give the same trajectory."""
    values = [[0.5, -0.25], [1.5, 0.75], [-0.125, 2.0]]
    ref, other = gym.make("SliderCrank-v0"), gym.make("SliderCrank-v0")
    ref.reset(seed=3)
    other.reset(seed=3)
    for v in values:
        r1 = ref.step(np.array(v, dtype=np.float32))
        r2 = other.step(make(v))
        assert np.array_equal(r1[0], r2[0]) and r1[1:4] == r2[1:4] and r1[4] == r2[4]
    with pytest.raises(ValueError, match="shape"):
        other.step(np.zeros((1, 2), dtype=np.float32))
    with pytest.raises(ValueError, match="finite"):
        other.step(np.repeat(np.array([0.0, np.nan], dtype=np.float32), 2)[::2])


def test_out_of_range_actions_are_clipped_and_flagged():
    env = gym.make("SliderCrank-v0")
    env.reset(seed=0)
    obs, _, _, _, info = env.step(np.array([3.0, -7.0], dtype=np.float32))
    p = env.unwrapped.params
    assert info["torque"] == p.torque_limit and info["voltage"] == -p.voltage_limit
    assert info["saturated"] is True
    np.testing.assert_array_equal(obs[-2:], [1.0, -1.0])
    assert info["reward_terms"]["effort"] == pytest.approx(1.0)
    obs, _, _, _, info = env.step([0.25, 0.5])  # a list works too
    assert info["saturated"] is False and info["voltage"] == 500.0 and info["torque"] == 0.25
    torque, voltage = scale_action([0.25, 0.5], p.torque_limit, p.voltage_limit)
    assert (info["torque"], info["voltage"]) == (float(torque), float(voltage))
    np.testing.assert_allclose(unscale_action(torque, voltage, p.torque_limit, p.voltage_limit), [0.25, 0.5])


def test_ideal_actuators_do_not_clip_inside_their_box():
    env = gym.make("SliderCrankConstantSpeed-v0", ideal_actuators=True)
    assert env.action_space.high[0] == 1e3
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5.0], dtype=np.float32))
    assert info["voltage"] == 5000.0 and info["saturated"] is False
    _, _, _, _, info = env.step(np.array([2e3], dtype=np.float32))
    assert info["voltage"] == 1e6 and info["saturated"] is True


def test_action_delay_shifts_the_applied_action():
    env = gym.make("SliderCrankConstantSpeed-v0", action_delay=2)
    env.reset(seed=0)
    commands = [0.1, 0.2, 0.3, 0.4, 0.5]
    applied = [env.step(np.array([c], dtype=np.float32))[4]["voltage"] for c in commands]
    np.testing.assert_allclose(applied, [0.0, 0.0, 100.0, 200.0, 300.0], rtol=1e-6)
    env.reset()
    assert env.step(np.array([0.9], dtype=np.float32))[4]["voltage"] == 0.0  # the line restarts empty


def test_step_matches_the_physics_api():
    """The env's transition is the physics' rk4_step with the scaled action."""
    env = gym.make("SliderCrank-v0").unwrapped
    env.reset(seed=3)
    y = env.state
    _, _, _, _, info = env.step(np.array([0.3, -0.6], dtype=np.float32))
    torque, voltage = scale_action(np.array([0.3, -0.6], dtype=np.float32), 1.0, 1000.0)
    y1, _ = rk4_step(env.model, y, float(torque), float(voltage), env.dt, env.n_substeps)
    np.testing.assert_array_equal(env.state, y1)
    assert info["theta"] == y1[0] and info["q"][0] == y1[1] and info["theta_dot"] == y1[2]


# ----- observation ----------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_observation_is_the_documented_normalised_state(env_id):
    env = gym.make(env_id, params={"n_modes": 2})
    obs, info = env.reset(seed=1)
    for _ in range(20):
        obs, _, _, _, info = env.step(np.full(env.action_space.shape, 0.3, dtype=np.float32))
    lay = env.unwrapped.layout
    d = lay.decode(obs)
    assert obs.dtype == np.float32 and obs.shape == (lay.size,)
    assert d["theta"] == pytest.approx(math.remainder(info["theta"], 2 * math.pi), abs=1e-6)
    assert d["theta_dot"] == pytest.approx(info["theta_dot"], rel=1e-6)
    assert d["omega_ref"] == pytest.approx(info["omega_ref"], rel=1e-6)
    np.testing.assert_allclose(d["q"], info["q"], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(d["q_dot"], info["q_dot"], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(d["prev_action"], 0.3, rtol=1e-6)
    r, w1 = env.unwrapped.params.r, env.unwrapped.params.omega_1
    j = lay.names.index("q_1")
    assert obs[j] == np.float32(info["q"][0] / r)
    assert obs[lay.names.index("q_dot_2")] == np.float32(info["q_dot"][1] / (r * w1))
    np.testing.assert_array_equal(lay.encode(info["theta"], info["theta_dot"], info["q"], info["q_dot"],
                                             info["omega_ref"], obs[-lay.n_actions:]), obs)


@pytest.mark.parametrize("env_id", IDS)
def test_sensors_observation_is_encoder_and_midspan_strain(env_id):
    env = gym.make(env_id, observation="sensors", params={"n_modes": 3})
    env.reset(seed=2)
    for _ in range(15):
        obs, _, _, _, info = env.step(np.full(env.action_space.shape, -0.4, dtype=np.float32))
    lay, model = env.unwrapped.layout, env.unwrapped.model
    assert "q_1" not in lay.names and lay.size == (5 if env_id == "SliderCrankConstantSpeed-v0" else 7)
    xi = np.concatenate([[info["theta"]], info["q"]])
    strain_si = model.params.t_b / 2 * float(model.midspan_curvature(xi))
    assert lay.decode(obs)["strain"] == pytest.approx(strain_si, rel=1e-6)
    one = gym.make(env_id, observation="sensors")
    one.reset(seed=2)
    obs, _, _, _, info = one.step(zeros(one))
    assert obs[one.unwrapped.layout.names.index("strain_mid")] == np.float32(-info["q"][0] / one.unwrapped.params.r)


def test_observation_noise_on_measured_channels_only():
    clean, noisy = (gym.make("SliderCrank-v0", obs_noise=s) for s in (0.0, 0.05))
    a = np.array([0.1, 0.2], dtype=np.float32)
    o1, _ = clean.reset(seed=4)
    o2, _ = noisy.reset(seed=4)
    lay = noisy.unwrapped.layout
    for _ in range(3):
        o1, _, _, _, i1 = clean.step(a)
        o2, _, _, _, i2 = noisy.step(a)
    assert i1["theta"] == i2["theta"]  # noise does not touch the physics
    measured = lay.measured
    exact = np.setdiff1d(np.arange(lay.size), measured)
    np.testing.assert_array_equal(o1[exact], o2[exact])
    diff = (o2 - o1)[measured]
    assert np.all(diff != 0) and np.all(np.abs(diff) < 0.05 * 6)
    assert noisy.observation_space.contains(o2)


# ----- reward ------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_reward_is_the_documented_formula(env_id):
    weights = {"vibration": 2.0, "effort": 0.3, "rate": 0.7}
    if env_id == "SliderCrank-v0":
        weights["tracking"] = 1.5
    env = gym.make(env_id, reward_weights=weights)
    _, info = env.reset(seed=5)
    p = env.unwrapped.params
    rng = np.random.default_rng(0)
    prev = np.zeros(env.action_space.shape)
    for _ in range(30):
        a = rng.uniform(-1.2, 1.2, env.action_space.shape).astype(np.float32)
        if env_id == "SliderCrank-v0":  # hold the speed (random torque runs the crank into resonance)
            a[0] += 8 * (info["omega_ref"] - info["theta_dot"]) / info["omega_ref"]
        _, reward, terminated, _, info = env.step(a)
        assert not terminated
        terms = info["reward_terms"]
        clipped = np.clip(a.astype(np.float64), -1, 1)
        assert terms["vibration"] == pytest.approx((info["w_mid"] / (p.l / 15)) ** 2, rel=1e-12)
        want_track = abs(info["theta_dot"] - info["omega_ref"]) / info["omega_ref"] if "tracking" in weights else 0.0
        assert terms["tracking"] == pytest.approx(want_track, rel=1e-12, abs=1e-300)
        assert terms["effort"] == pytest.approx(np.mean(clipped**2), rel=1e-12)
        assert terms["rate"] == pytest.approx(np.mean(((clipped - prev) / 2) ** 2), rel=1e-12)
        assert reward == pytest.approx(-sum(weights[k] * terms[k] for k in weights), rel=1e-12)
        prev = clipped


def test_reward_scale_open_loop_and_perfect():
    env = gym.make("SliderCrankConstantSpeed-v0", initial_deflection=0.0)
    env.reset(seed=0)
    rewards, peak = [], 0.0
    for _ in range(500):
        _, reward, terminated, truncated, info = env.step(zeros(env))
        rewards.append(reward)
        peak = max(peak, abs(info["w_mid"]))
        assert not terminated
    assert truncated
    # the documented numbers: open-loop peak 18.5 mm < l/10, about -0.3 per step
    assert 0.018 < peak < 0.019 < W_FAIL_PER_LENGTH * env.unwrapped.params.l
    assert -0.45 < np.mean(rewards) < -0.2 and min(rewards) > -2.25
    still = gym.make("SliderCrankConstantSpeed-v0", omega_ref=1e-9, initial_deflection=0.0)
    still.reset(seed=0)
    assert still.step(zeros(still))[1] == pytest.approx(0.0, abs=1e-12)


# ----- episode end ---------------------------------------------------------------------------------
def test_failure_at_the_half_frequency_resonance_terminates_with_penalty():
    env = gym.make("SliderCrankConstantSpeed-v0", omega_ref=0.5)
    env.reset(seed=0)
    for k in range(1, 501):
        obs, reward, terminated, truncated, info = env.step(zeros(env))
        if terminated:
            break
    assert terminated and not truncated and info["failure"] and not info["diverged"]
    assert abs(info["w_mid"]) > 0.1 * env.unwrapped.params.l
    c_fail = 2.25 * 1.0 + 0.05 + 0.05
    assert reward == pytest.approx(-c_fail * (500 - k + 1))
    assert np.all(np.isfinite(obs))


def test_penalty_counts_the_rest_of_a_five_second_episode():
    env = gym.make("SliderCrankConstantSpeed-v0", omega_ref=0.5, dt=0.02, max_episode_steps=1000)
    env.reset(seed=0)
    for k in range(1, 1001):
        _, reward, terminated, truncated, info = env.step(zeros(env))
        if terminated or truncated:
            break
    assert terminated and reward == pytest.approx(-2.35 * (250 - k + 1))


def test_divergence_terminates_with_the_last_finite_observation():
    env = gym.make("SliderCrank-v0", ideal_actuators=True)
    obs0, _ = env.reset(seed=0)
    obs1, *_ = env.step(np.array([0.0, 0.0], dtype=np.float32))
    obs, reward, terminated, truncated, info = env.step(np.array([1e3, 0.0], dtype=np.float32))
    assert terminated and info["diverged"]
    np.testing.assert_array_equal(obs, obs1)
    assert np.all(np.isfinite(obs)) and math.isfinite(reward) and reward < -1000
    assert abs(info["theta_dot"]) > 100  # info keeps the true (absurd) state
    # a rod 10^4 times too soft for the crank speed (omega_ref counts in the nominal omega_1)
    weak = gym.make("SliderCrankConstantSpeed-v0", randomize={"EI": [1e-4, 1e-4]})
    weak.reset(seed=0)
    for _ in range(100):
        obs, _, terminated, _, info = weak.step(zeros(weak))
        assert np.all(np.isfinite(obs))
        if terminated:
            break
    assert terminated and (info["failure"] or info["diverged"])


def test_truncation_only_by_the_time_limit():
    env = gym.make("SliderCrank-v0", max_episode_steps=40)
    env.reset(seed=0)
    for k in range(1, 41):
        _, _, terminated, truncated, info = env.step(zeros(env))
        assert not terminated
        assert truncated == (k == 40)
    assert info["t"] == pytest.approx(0.4)
    assert env.unwrapped.step(zeros(env))[3] is False


# ----- starting state -----------------------------------------------------------------------------
def test_starting_state_options():
    p = SliderCrankParams.paper()
    at_speed = gym.make("SliderCrank-v0", initial_deflection=0.0)
    _, info = at_speed.reset(seed=0)
    assert info["theta_dot"] == pytest.approx(0.4 * p.omega_1) and info["t"] == 0.0
    assert list(info) == list(INFO_KEYS)
    # "at_speed" is the steady orbit: one revolution at constant speed brings the rod back
    model, y = at_speed.unwrapped.model, at_speed.unwrapped.state
    y1, _ = rk4_step(model, y, 0.0, 0.0, 2 * math.pi / y[2], 400, prescribed=True)
    assert abs(y[1]) + abs(y[3]) / y[2] > 5e-3  # on the 18 mm orbit, not at rest
    assert abs(y1[1] - y[1]) < 1e-4 and abs(y1[3] - y[3]) < 1e-3
    rest = gym.make("SliderCrank-v0", start="rest")
    _, info = rest.reset(seed=0)
    assert info["theta_dot"] == 0.0 and info["omega_ref"] == pytest.approx(0.4 * p.omega_1)
    deflections = [rest.reset(seed=s)[1]["q"][0] for s in range(40)]
    assert 0.5e-3 < np.std(deflections) < 1.6e-3
    ranged = gym.make("SliderCrank-v0", omega_ref_range=[0.2, 0.3])
    speeds = [ranged.reset(seed=s)[1]["omega_ref"] / p.omega_1 for s in range(10)]
    assert min(speeds) >= 0.2 and max(speeds) <= 0.3 and np.ptp(speeds) > 0.02
    assert ranged.unwrapped.omega_ref_rad_s == pytest.approx(speeds[-1] * p.omega_1)


def test_domain_randomization_per_episode():
    env = gym.make("SliderCrankConstantSpeed-v0", randomize={"EI": [0.8, 1.2], "m_s": [0.5, 2.0]})
    u = env.unwrapped
    drawn = []
    for s in range(6):
        env.reset(seed=s)
        q = u.episode_params
        drawn.append(q.EI / u.params.EI)
        assert 0.5 <= q.m_s / u.params.m_s <= 2.0
        assert q.rho_A == u.params.rho_A
    assert u.params == SliderCrankParams.paper()
    assert min(drawn) >= 0.8 and max(drawn) <= 1.2 and np.ptp(drawn) > 0.05
    env.reset(seed=11)
    y = u.state
    _, _, _, _, info = env.step(zeros(env))
    y1, _ = rk4_step(SliderCrankModel(u.episode_params), y, 0.0, 0.0, u.dt, u.n_substeps, prescribed=True)
    np.testing.assert_array_equal(u.state, y1)


# ----- determinism, pickling ------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("kwargs", [{}, {"obs_noise": 0.02, "randomize": {"EI": [0.9, 1.1]},
                                     "omega_ref_range": [0.3, 0.4]}])
def test_same_seed_same_trajectory(env_id, kwargs):
    runs = [rollout(gym.make(env_id, **kwargs), seed, 150) for seed in (SEEDS[0], SEEDS[0], SEEDS[1])]
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1]))
    assert not all(np.array_equal(a, b) for a, b in zip(runs[0], runs[2]))


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_continues_identically(env_id):
    env = gym.make(env_id, obs_noise=0.01)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.full(env.action_space.shape, 0.2, dtype=np.float32))
    clone = pickle.loads(pickle.dumps(env))
    a = np.full(env.action_space.shape, -0.3, dtype=np.float32)
    for _ in range(5):
        r1, r2 = env.step(a), clone.step(a)
        np.testing.assert_array_equal(r1[0], r2[0])
        assert r1[1:4] == r2[1:4] and r1[4]["theta"] == r2[4]["theta"]
