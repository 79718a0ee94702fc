"""Baseline controllers: the paper's closed-loop claims, the real limits, the predict protocol."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import baselines
import slidercrank_env  # noqa: F401
from baselines.base import wrap_angle

V0, CS = "SliderCrank-v0", "SliderCrankConstantSpeed-v0"
PAIRS = [(name, env_id) for env_id in (V0, CS) for name in baselines.applicable(env_id)]


def run_steps(ctrl, env, n_steps, seed=1000):
    """Roll a controller; returns (infos, actions, states after each predict, first obs)."""
    obs, _ = env.reset(seed=seed)
    first = obs
    state, start = None, np.ones(1, bool)
    infos, actions, states = [], [], []
    for _ in range(n_steps):
        action, state = ctrl.predict(obs, state=state, episode_start=start)
        obs, _r, terminated, truncated, info = env.step(action)
        infos.append(info)
        actions.append(action)
        states.append(state)
        start = np.zeros(1, bool)
        if terminated or truncated:
            break
    return infos, np.array(actions), np.array(states), first


def col(infos, key):
    return np.array([np.asarray(i[key], dtype=np.float64) for i in infos])


def critically_damped(x0, v0, wn, t):
    """x'' + 2 wn x' + wn^2 x = 0 from (x0, v0) at t = 0."""
    return (x0 + (v0 + wn * x0) * t) * np.exp(-wn * t)


@pytest.fixture(scope="module")
def open_loop_peak():
    env = gym.make(CS, ideal_actuators=True)
    infos, *_ = run_steps(baselines.make("open-loop", env), env, 200)
    return float(np.max(np.abs(col(infos, "q")[:, 0])))


# ----- feedback linearization -----------------------------------------------------------
def surviving_rollout(ctrl, env, n_steps, seeds=range(1000, 1020)):
    """The first seed whose episode lasts n_steps (the open loop before FL's switch-on can
    fail from some initial conditions, and the env's draws may change)."""
    for seed in seeds:
        out = run_steps(ctrl, env, n_steps, seed=seed)
        if len(out[0]) == n_steps:
            return out
    raise AssertionError("no seed survived")


def test_fl_ideal_tracks_critically_damped_after_switch_on():
    env = gym.make(V0, ideal_actuators=True)
    ctrl = baselines.make("fl", env)
    infos, _a, states, _o = surviving_rollout(ctrl, env, 450)
    t, theta, thd = col(infos, "t"), col(infos, "theta"), col(infos, "theta_dot")
    q1, qd1 = col(infos, "q")[:, 0], col(infos, "q_dot")[:, 0]
    w_ref, w1 = env.unwrapped.omega_ref_rad_s, env.unwrapped.params.omega_1
    theta0 = ctrl.slot(states[-1], "theta0")
    e = wrap_angle(theta - theta0 - w_ref * t)
    ed = thd - w_ref
    k = int(np.flatnonzero(np.isclose(t, ctrl.switch_on))[0])  # state at switch-on
    tt = t[k:] - t[k]
    e_design = critically_damped(e[k], ed[k], 2.0, tt)  # k1 = k2 = 4: omega_n = 2 rad/s
    q_design = critically_damped(q1[k], qd1[k], w1, tt)  # k1' = 2 w1, k2' = w1^2
    e_scale = max(abs(e[k]), abs(ed[k]) / 2.0)
    assert e_scale > 0.05  # the open-loop second left a real error to remove
    # sampled at dt with pole-matched gains: the design's response within 1 % (crank), 3 % (rod)
    assert np.max(np.abs(e[k:] - e_design)) < 0.01 * e_scale
    assert np.max(np.abs(e[k:])) < np.max(np.abs(e_design)) + 0.01 * e_scale  # no overshoot beyond design
    peak = np.max(np.abs(q1[:k]))  # the open-loop deflection: the scale of the forcing
    assert np.max(np.abs(q1[k:] - q_design)) < 0.02 * peak
    assert np.max(np.abs(q1[k:])) < np.max(np.abs(q_design)) + 0.02 * peak
    assert np.max(np.abs(q1[t > 2.0])) < 0.01 * peak
    assert np.max(np.abs(e[t > 4.0])) < 0.05 * e_scale
    assert not any(i["saturated"] for i in infos)
    assert np.max(np.abs(col(infos, "voltage"))) > env.unwrapped.params.voltage_limit  # real limits would clip


def test_fl_constant_speed_and_two_modes_drive_q1_to_zero(open_loop_peak):
    env = gym.make(CS, ideal_actuators=True)
    infos, *_ = run_steps(baselines.make("fl", env), env, 250)
    t, q1 = col(infos, "t"), col(infos, "q")[:, 0]
    assert np.max(np.abs(q1[t > 2.0])) < 0.01 * open_loop_peak
    # underactuated: two modes, one voltage; q_1 and the crank are still linearized
    env2 = gym.make(V0, ideal_actuators=True, params={"n_modes": 2})
    ctrl = baselines.make("fl", env2, switch_on=0.0)
    infos2, _a, states, _o = run_steps(ctrl, env2, 250)
    t2, q = col(infos2, "t"), col(infos2, "q")
    e = wrap_angle(col(infos2, "theta") - ctrl.slot(states[-1], "theta0") - env2.unwrapped.omega_ref_rad_s * t2)
    assert q.shape[1] == 2
    assert np.max(np.abs(q[t2 > 1.0, 0])) < 0.01 * open_loop_peak
    assert np.max(np.abs(e[t2 > 2.0])) < 0.02
    assert np.all(np.isfinite(q)) and not infos2[-1]["failure"]


def test_fl_uses_its_nominal_model(open_loop_peak):
    env = gym.make(CS, ideal_actuators=True)
    exact = baselines.make("fl", env, switch_on=0.0)
    detuned = baselines.make("fl", env, switch_on=0.0, nominal_params={"EI": 0.24})
    obs, _ = env.reset(seed=3)
    a1, _ = exact.predict(obs)
    a2, _ = detuned.predict(obs)
    assert detuned.nominal_params.EI == 0.24 and env.unwrapped.params.EI == 0.2
    assert not np.allclose(a1, a2)
    infos, *_ = run_steps(detuned, env, 300)
    q1 = col(infos, "q")[:, 0]
    assert 0 < np.max(np.abs(q1[150:])) < 0.2 * open_loop_peak  # robust, not exact


# ----- sliding mode ----------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["sign", "equivalent", "boundary_layer"])
def test_smc_reaches_the_surface_in_finite_time(variant):
    env = gym.make(CS, ideal_actuators=True)
    eta, lam = 0.05, 3.0
    ctrl = baselines.SlidingMode(env, variant=variant, eta=eta)
    dt = env.unwrapped.dt
    for seed in range(1000, 1100):  # a start at least 30 switching steps from the surface
        obs, _ = env.reset(seed=seed)
        x = env.unwrapped.layout.decode(obs)
        s0 = float(x["q_dot"][0] + lam * x["q"][0])
        if abs(s0) > 30 * eta * dt:
            break
    infos, _a, states, _o = run_steps(ctrl, env, int(abs(s0) / eta / dt) + 120, seed=seed)
    t = col(infos, "t")
    s = col(infos, "q_dot")[:, 0] + lam * col(infos, "q")[:, 0]
    if variant == "boundary_layer":  # finite-time reaching of the layer |s| <= phi, then exponential
        i_reach = int(np.argmax(np.abs(s) <= ctrl.phi))
        t_bound = (abs(s0) - ctrl.phi) / eta
    else:
        i_reach = int(np.argmax(ctrl.slot(states, "reached") > 0))
        t_bound = abs(s0) / eta  # s s_dot <= -eta |s|  =>  t_reach <= |s0| / eta
    assert 0 < t[i_reach] <= t_bound * 1.02 + 2 * dt
    before = t < t[i_reach] - 1e-9  # outside the layer |s| falls at the rate eta
    slope = np.polyfit(t[before], np.abs(s[before]), 1)[0]
    assert slope == pytest.approx(-eta, rel=0.02)
    band = 1.1 * eta * dt if variant == "sign" else 0.2 * eta * dt
    after = t > t[i_reach] + (5 * ctrl.phi / eta if variant == "boundary_layer" else 0.05)
    assert np.max(np.abs(s[after])) < band


def test_smc_equivalent_stops_the_chattering(open_loop_peak):
    from slidercrank_env.evaluation import evaluate

    kw = {"ideal_actuators": True, "max_episode_steps": 200}
    out = {v: evaluate(baselines.make(f"smc-{v}", CS, {"ideal_actuators": True}), CS, kw, n_episodes=2).summary()
           for v in ("sign", "eq", "bl")}
    chat = {v: out[v]["chattering"]["mean"] for v in out}
    rms = {v: out[v]["rms_w_mm"]["mean"] for v in out}
    assert chat["sign"] > 1.0  # the voltage jumps by ~2 eta / b each step (paper Fig. 11)
    assert chat["eq"] < 0.2 * chat["sign"] and chat["bl"] < 0.2 * chat["sign"]
    assert rms["eq"] <= 1.5 * rms["sign"] and rms["bl"] <= 1.5 * rms["sign"]  # at comparable deflection
    assert max(rms.values()) < 0.1 * open_loop_peak * 1e3


# ----- real actuator limits ---------------------------------------------------------------
@pytest.mark.parametrize("name,env_id", PAIRS)
def test_real_limits_saturate_and_are_reported(name, env_id):
    env = gym.make(env_id)
    ctrl = baselines.make(name, env)
    infos, actions, states, _o = run_steps(ctrl, env, 160)
    assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= 1.0)
    on_bound = np.any(np.abs(actions) >= 1.0, axis=1)
    # the MPC plans inside the bounds (hard constraints): its demand is never clipped, though it sits on them
    clipped = 0 if name == "mpc" else int(on_bound.sum())
    assert int(ctrl.saturation_count(states[-1])) == clipped
    if name == "open-loop":
        assert on_bound.sum() == 0
    else:
        assert on_bound.sum() > 10
        assert np.max(np.abs(col(infos, "voltage"))) == pytest.approx(env.unwrapped.params.voltage_limit)


def test_saturated_fl_keeps_the_crank_linearized():
    env = gym.make(V0)
    ctrl = baselines.make("fl", env, switch_on=0.0)
    infos, actions, states, _o = run_steps(ctrl, env, 300)
    t = col(infos, "t")
    e = wrap_angle(col(infos, "theta") - ctrl.slot(states[-1], "theta0") - env.unwrapped.omega_ref_rad_s * t)
    assert np.mean(np.abs(actions[:, 1]) >= 1.0) > 0.3  # the piezo saturates most of the time
    assert np.max(np.abs(actions[:, 0])) < 1.0  # the motor does not
    assert np.max(np.abs(e[t > 2.0])) < 0.02


def test_pi_dvf_holds_the_speed_better_than_open_loop():
    env = gym.make(V0)
    err = {}
    for name in ("pi-dvf-tuned", "pi-dvf", "open-loop"):
        infos, *_ = run_steps(baselines.make(name, env), env, 300)
        err[name] = np.sqrt(np.mean((col(infos, "theta_dot") - env.unwrapped.omega_ref_rad_s) ** 2)) / env.unwrapped.omega_ref_rad_s
    assert err["pi-dvf-tuned"] < err["pi-dvf"] / 4 and err["pi-dvf"] < 0.1 < 0.2 < err["open-loop"]


def test_computed_torque_cancels_the_load_the_pi_fights():
    env = gym.make(V0, omega_ref=0.25)
    err, torque = {}, {}
    for ct in (False, True):
        ctrl = baselines.make("pi-dvf-ct" if ct else "pi-dvf-tuned", env)
        infos, actions, *_ = run_steps(ctrl, env, 300)
        w_ref = env.unwrapped.omega_ref_rad_s
        err[ct] = np.sqrt(np.mean((col(infos, "theta_dot")[100:] - w_ref) ** 2)) / w_ref
        torque[ct] = actions[:, 0]
    assert err[True] < err[False] / 100
    assert np.max(np.abs(torque[True])) < 1.0 and not np.array_equal(torque[True], torque[False])
    with pytest.raises(ValueError, match="computed_torque"):
        baselines.make("pi-dvf", V0, computed_torque="yes")


def test_the_tuned_pi_is_pi_dvf_with_its_gains_on_the_free_crank_only():
    tuned, plain = baselines.make("pi-dvf-tuned", V0), baselines.make("pi-dvf", V0, speed_bandwidth=80,
                                                                     speed_damping=0.6)
    assert (tuned.kp, tuned.ki, tuned.velocity_gain) == (plain.kp, plain.ki, plain.velocity_gain)
    assert "pi-dvf-tuned" in baselines.applicable(V0) and "pi-dvf-tuned" not in baselines.applicable(CS)
    ct = baselines.make("pi-dvf-ct", V0)
    assert ct.computed_torque and (ct.kp, ct.ki, ct.velocity_gain) == (plain.kp, plain.ki, plain.velocity_gain)
    assert "pi-dvf-ct" not in baselines.applicable(CS)


# ----- the predict protocol --------------------------------------------------------------
@pytest.mark.parametrize("name,env_id", PAIRS)
def test_batched_predict_equals_per_observation(name, env_id):
    env = gym.make(env_id, ideal_actuators=True)
    ctrl = baselines.make(name, env)
    obs_a, obs_b = [], []
    for seed in range(4):
        infos, actions, states, first = run_steps(ctrl, env, 120, seed=seed)
        obs_a.append(first)
        obs_b.append(env.unwrapped.layout.encode(infos[-1]["theta"], infos[-1]["theta_dot"], infos[-1]["q"],
                                                 infos[-1]["q_dot"], infos[-1]["omega_ref"], actions[-1]))
    obs_a, obs_b = np.array(obs_a), np.array(obs_b)
    act_a, st_a = ctrl.predict(obs_a)
    for _ in range(110):  # advance the memories past FL's switch-on
        act_a, st_a = ctrl.predict(obs_a, st_a, np.zeros(4, bool))
    starts = np.array([False, True, False, False])
    act_b, st_b = ctrl.predict(obs_b, st_a, starts)
    for i in range(4):
        a1, s1 = ctrl.predict(obs_a[i])
        for _ in range(110):
            a1, s1 = ctrl.predict(obs_a[i], s1, np.zeros(1, bool))
        a2, s2 = ctrl.predict(obs_b[i], s1, starts[i:i + 1])
        assert a1.shape == env.action_space.shape and a1.dtype == np.float32
        if name == "mpc":  # each batch row keeps its own OSQP workspace (its adapted rho): equal to the solver's tolerance
            np.testing.assert_allclose(a2, act_b[i], rtol=0, atol=1e-5)
            np.testing.assert_allclose(a1, act_a[i], rtol=0, atol=1e-5)
            continue
        np.testing.assert_array_equal(a1, act_a[i])
        np.testing.assert_array_equal(a2, act_b[i])
        np.testing.assert_array_equal(s2, st_b[i])


def test_state_is_not_mutated_and_resets_at_episode_start():
    env = gym.make(V0)
    ctrl = baselines.make("pi-dvf", env)
    obs, _ = env.reset(seed=5)
    _a, st = ctrl.predict(obs)
    for _ in range(20):
        slow = obs.copy()
        slow[2] *= np.float32(0.9)  # theta_dot below omega_ref: the integrator winds up
        _a, st = ctrl.predict(slow, st, [False])
    frozen = st.copy()
    a_reset, st_reset = ctrl.predict(obs, st, [True])
    np.testing.assert_array_equal(st, frozen)
    a_fresh, st_fresh = ctrl.predict(obs)
    np.testing.assert_array_equal(a_reset, a_fresh)
    np.testing.assert_array_equal(st_reset, st_fresh)
    assert ctrl.slot(frozen, "integral") != 0.0


@pytest.mark.parametrize("name,env_id", PAIRS)
def test_sb3_evaluate_policy_accepts_every_baseline(name, env_id):
    from stable_baselines3.common.evaluation import evaluate_policy

    env = gym.make(env_id, max_episode_steps=30)
    mean, std = evaluate_policy(baselines.make(name, env), env, n_eval_episodes=2, warn=False)
    assert np.isfinite(mean) and np.isfinite(std) and mean < 0


# ----- bad input -------------------------------------------------------------------------
def test_bad_input_raises_value_error_naming_it():
    with pytest.raises(ValueError, match="observation"):
        baselines.make("fl", V0, {"observation": "sensors"})
    with pytest.raises(ValueError, match="env"):
        baselines.make("smc-sign", V0)
    with pytest.raises(ValueError, match="name"):
        baselines.make("lqr", V0)
    with pytest.raises(ValueError, match="variant"):
        baselines.SlidingMode(CS, variant="super-twisting")
    with pytest.raises(ValueError, match="k1"):
        baselines.make("fl", V0, k1=-1.0)
    with pytest.raises(ValueError, match="eta"):
        baselines.make("smc-bl", CS, eta=float("nan"))
    with pytest.raises(ValueError, match="nominal_params|unknown"):
        baselines.make("fl", V0, nominal_params={"stiffness": 2.0})
    with pytest.raises(ValueError, match="n_modes"):
        baselines.make("fl", V0, nominal_params={"n_modes": 2})
    with pytest.raises(ValueError, match="env_kwargs"):
        baselines.make("fl", gym.make(V0), {"ideal_actuators": True})
    ctrl = baselines.make("smc-eq", CS)
    with pytest.raises(ValueError, match="observation"):
        ctrl.predict(np.zeros(8, np.float32))
    with pytest.raises(ValueError, match="observation"):
        ctrl.predict(np.full(ctrl.env_info.layout.size, np.nan, np.float32))
    obs = np.zeros((2, ctrl.env_info.layout.size), np.float32)
    obs[:, 0] = 1.0
    with pytest.raises(ValueError, match="state"):
        ctrl.predict(obs, state=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="episode_start"):
        ctrl.predict(obs, state=ctrl.initial_state(2), episode_start=[True, False, True])
