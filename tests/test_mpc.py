"""MPC baseline: bounds, the QP it solves, closeness to the optimum, fallbacks, options."""

from __future__ import annotations

import pickle
import sys

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import lsq_linear, minimize

import baselines
import slidercrank_env  # noqa: F401
from baselines._mpc_qp import TRACKING_BAND, StageWeights, TrackingQP
from baselines.linear_model import constant_speed_steps, episode_steps
from baselines.mpc import MPC
from slidercrank_env.evaluation import evaluate
from slidercrank_env.physics import rk4_step

V0, CS = "SliderCrank-v0", "SliderCrankConstantSpeed-v0"


def roll(ctrl, env, n_steps, seed=1000, actions_before=0):
    """Step the env ``actions_before`` times with zero action, then roll the controller from a
    new episode start (state None); returns (actions, states, infos, first obs)."""
    obs, _ = env.reset(seed=seed)
    for _ in range(actions_before):
        obs, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    first = obs
    state, actions, states, infos = None, [], [], []
    for _ in range(n_steps):
        action, state = ctrl.predict(obs, state=state, episode_start=np.array([state is None]))
        obs, _r, terminated, truncated, info = env.step(action)
        actions.append(action)
        states.append(state)
        infos.append(info)
        if terminated or truncated:
            break
    return np.array(actions), np.array(states), infos, first


@pytest.mark.parametrize("env_id", [CS, V0])
def test_actions_inside_the_bounds_on_every_step(env_id):
    env = gym.make(env_id)
    ctrl = MPC(env)
    actions, states, infos, _ = roll(ctrl, env, 40)
    assert len(actions) == 40
    assert np.all(np.abs(actions) <= 1.0)
    assert not any(i["saturated"] for i in infos)                 # the env never had to clip
    volts = np.array([i["voltage"] for i in infos])
    assert np.max(np.abs(volts)) <= env.unwrapped.params.voltage_limit
    assert np.max(np.abs(volts)) > 0.99 * env.unwrapped.params.voltage_limit   # the bound is reached, not avoided
    if env_id == V0:
        assert np.max(np.abs([i["torque"] for i in infos])) <= env.unwrapped.params.torque_limit
    assert ctrl.saturation_count(states[-1]) == 0
    assert ctrl.fallback_count(states[-1]) == 0


def test_constant_speed_first_move_is_the_qp_solved_by_bounded_least_squares():
    env = gym.make(CS)
    T = 20
    ctrl = MPC(env, horizon=T)
    obs, _ = env.reset(seed=1003)
    for _ in range(40):   # leave the orbit a little: the bounds are active on this window
        obs, *_ = env.step(np.array([0.7], dtype=np.float32))
    action, _state = ctrl.predict(obs)
    u = env.unwrapped
    p, y = u.params, u.state
    steps = constant_speed_steps(p, y[0], y[2], T, u.dt, u.n_substeps)
    c = steps.condensed()
    x0 = np.array([y[1], y[3]])
    w = u.config["reward_weights"]
    w_scale = p.l / 15
    a_prev = u.layout.decode(obs)["prev_action"][0]
    D = np.eye(T) - np.eye(T, k=-1)
    rows = np.vstack([np.sqrt(w["vibration"]) * c.H * p.voltage_limit / w_scale, np.sqrt(w["effort"]) * np.eye(T),
                      np.sqrt(w["rate"]) / 2 * D])
    rhs = np.concatenate([-np.sqrt(w["vibration"]) * (c.G @ x0 + c.g) / w_scale, np.zeros(T),
                          np.sqrt(w["rate"]) / 2 * np.eye(T)[0] * a_prev])
    ref = lsq_linear(rows, rhs, bounds=(-1, 1), method="bvls", tol=1e-13)
    assert ref.success
    assert np.any(np.abs(ref.x) >= 1 - 1e-9)                    # a bound is active
    assert abs(float(action[0]) - ref.x[0]) < 1e-4


def _full_cost(env, y0, a, a_prev, w, T):
    """The MPC's objective on SliderCrank-v0 by single shooting through the compiled step."""
    u = env.unwrapped
    p = u.params
    omega_ref = u.omega_ref_rad_s
    y, cost, prev = y0.copy(), 0.0, a_prev
    for j in range(T):
        y, _tq = rk4_step(u.model, y, a[j, 0] * p.torque_limit, a[j, 1] * p.voltage_limit, u.dt, u.n_substeps)
        e = (y[2] - omega_ref) / omega_ref
        cost += (w["vibration"] * (y[1] / (p.l / 15)) ** 2 + w["tracking"] * e * e / (2 * TRACKING_BAND)
                 + w["effort"] * np.mean(a[j] ** 2) + w["rate"] * np.mean(((a[j] - prev) / 2) ** 2))
        prev = a[j]
    return cost


def test_full_task_sqp_converges_to_the_nonlinear_optimum_of_a_short_horizon():
    # a weak film and cheap effort: the voltage bound is active on a short horizon
    env = gym.make(V0, params={"voltage_limit": 100.0}, reward_weights={"effort": 1e-3, "rate": 1e-3})
    T = 8
    ctrl = MPC(env, horizon=T, start_iterations=25)
    obs, _ = env.reset(seed=1001)
    action, state = ctrl.predict(obs)
    u = env.unwrapped
    y0 = u.state
    w = u.config["reward_weights"]
    a_prev = np.zeros(2)
    ref = minimize(lambda z: _full_cost(env, y0, z.reshape(T, 2), a_prev, w, T), np.zeros(2 * T), method="SLSQP",
                   bounds=[(-1, 1)] * (2 * T), options={"ftol": 1e-14, "maxiter": 500})
    assert ref.success
    z = ref.x.reshape(T, 2)
    assert np.any(np.abs(z[:, 1]) >= 1 - 1e-6)                 # the voltage bound is active
    assert np.allclose(action, z[0], atol=2e-3)
    assert _full_cost(env, y0, _plan(ctrl, state), a_prev, w, T) <= ref.fun * (1 + 1e-6)


def _plan(ctrl, state):
    T = ctrl.horizon
    return np.array([[ctrl.slot(state, f"plan_a{2 * j + i}") for i in range(2)] for j in range(T)])


def test_constant_speed_within_five_percent_of_the_optimum_on_a_short_episode():
    n = 100
    ev = evaluate(MPC(CS), CS, {"max_episode_steps": n}, seeds=[1000, 1001])
    env = gym.make(CS)
    for seed, metrics in zip(ev.seeds, ev.metrics):
        env.reset(seed=seed)
        steps, x0 = episode_steps(env, n)
        c = steps.condensed()
        vl = env.unwrapped.params.voltage_limit
        best = lsq_linear(c.H * vl, -(c.G @ x0 + c.g), bounds=(-1, 1), method="bvls", tol=1e-12)
        rms_opt = 1e3 * np.sqrt(np.mean(c.predict(x0, best.x * vl) ** 2))
        assert rms_opt <= metrics["rms_w_mm"] <= 1.05 * rms_opt


def test_batched_rows_equal_single_rows():
    env = gym.make(CS)
    ctrl = MPC(env, horizon=20)
    obs_a, _ = env.reset(seed=1)
    obs_b, _ = env.reset(seed=2)
    single_a, _ = ctrl.predict(obs_a)
    single_b, _ = ctrl.predict(obs_b)
    batched, st = ctrl.predict(np.stack([obs_a, obs_b]))
    assert st.shape == (2, len(ctrl.state_names))
    assert np.allclose(batched, np.stack([single_a, single_b]), atol=1e-6)


def test_pickled_controller_decides_the_same():
    env = gym.make(V0)
    ctrl = MPC(env, horizon=30)
    obs, _ = env.reset(seed=1002)
    action, state = ctrl.predict(obs)
    obs, *_ = env.step(action)
    clone = pickle.loads(pickle.dumps(ctrl))
    a1, _ = ctrl.predict(obs, state, np.array([False]))
    a2, _ = clone.predict(obs, state, np.array([False]))
    assert np.allclose(a1, a2, atol=1e-6)


def test_solver_failure_falls_back_to_the_shifted_plan_and_is_counted(monkeypatch):
    env = gym.make(CS)
    ctrl = MPC(env, horizon=30)
    obs, _ = env.reset(seed=1000)
    action, state = ctrl.predict(obs)
    plan = [ctrl.slot(state, f"plan_a{j}") for j in range(30)]
    obs, *_ = env.step(action)
    qp = ctrl._qps[0]
    monkeypatch.setattr(qp.solver, "solve", lambda raise_error=None: _failed(qp))
    action2, state2 = ctrl.predict(obs, state, np.array([False]))
    assert ctrl.fallback_count(state2) == 1 and ctrl.fallbacks == 1
    assert ctrl.last_status == ["maximum iterations reached"]
    assert float(action2[0]) == pytest.approx(plan[1], abs=1e-7)
    shifted = [ctrl.slot(state2, f"plan_a{j}") for j in range(30)]
    assert np.allclose(shifted, plan[1:] + plan[-1:])
    monkeypatch.undo()
    obs, *_ = env.step(action2)
    _a3, state3 = ctrl.predict(obs, state2, np.array([False]))
    assert ctrl.fallback_count(state3) == 1                        # solved again: no new count
    _a4, state4 = ctrl.predict(obs, state3, np.array([True]))
    assert ctrl.fallback_count(state4) == 0                        # per episode


class _FailedInfo:
    status_val = 7
    status = "maximum iterations reached"
    iter = 4000


class _Failed:
    def __init__(self, m, n):
        self.x = np.full(n, np.nan)
        self.y = np.full(m, np.nan)
        self.info = _FailedInfo()


def _failed(qp):
    return _Failed(qp.m, qp.n_z)


def test_missing_osqp_raises_import_error_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "osqp", None)
    for env_id in (CS, V0):
        with pytest.raises(ImportError, match=r'pip install -e "\.\[mpc\]"'):
            baselines.make("mpc", env_id)


def test_bad_options():
    with pytest.raises(TypeError, match=r"MPC\(\) got an unexpected keyword argument 'horizn'; valid: .*'horizon'"):
        MPC(CS, horizn=10)
    with pytest.raises(ValueError, match="horizon"):
        MPC(CS, horizon=0)
    with pytest.raises(ValueError, match="horizon"):
        MPC(CS, horizon=2.5)
    with pytest.raises(ValueError, match="weights: unknown term 'tracking'"):
        MPC(CS, weights={"tracking": 1.0})
    with pytest.raises(ValueError, match=r"weights\['effort'\]"):
        MPC(CS, weights={"effort": -1.0})
    with pytest.raises(ValueError, match=r"weights\['vibration'\]"):
        MPC(V0, weights={"vibration": 0.0})
    with pytest.raises(ValueError, match="nominal_params"):
        MPC(CS, nominal_params=3)
    with pytest.raises(ValueError, match="start_iterations"):
        MPC(V0, start_iterations=0)
    with pytest.raises(ValueError, match="observation"):
        MPC(CS, {"observation": "sensors"})


@pytest.mark.parametrize("n_x, n_u, weights, charged", [
    (4, 2, StageWeights(1.0, 0.05, 0.05, 3.0), 7),
    (2, 1, StageWeights(1.0, 0.05, 0.05), 12),
    (4, 2, StageWeights(1.0, 0.0, 0.0, 3.0), 3),
    (6, 2, StageWeights(0.7, 0.2, 0.0, 1.0), 12),
])
def test_qp_objective_equals_the_stage_costs(n_x, n_u, weights, charged):
    """The QP's quadratic and linear terms are the change of the summed stage costs (the
    reward's form, stages after the episode's end scaled by AFTER_END) from the plan."""
    rng = np.random.default_rng(n_x + n_u + charged)
    T, speed, omega = 12, (n_x // 2 if weights.tracking else None), 1.7
    output, sx = rng.normal(size=n_x), rng.uniform(0.5, 2.0, n_x)
    qp = TrackingQP(n_x, n_u, T, output, weights, sx, np.ones(n_u), speed)
    qp.charged, qp.omega_ref = charged, omega
    P = qp._hessian().toarray()
    P = P + np.triu(P, 1).T
    s = qp.stage_scale

    def cost(x, a, a_prev):
        rate = np.diff(np.vstack([a_prev[None], a]), axis=0) / 2
        per_stage = (weights.vibration * (x @ output) ** 2 + weights.effort * np.mean(a**2, axis=1)
                     + weights.rate * np.mean(rate**2, axis=1))
        if speed is not None:
            per_stage = per_stage + weights.tracking / (2 * TRACKING_BAND) * ((x[:, speed] - omega) / omega) ** 2
        return float(s @ per_stage)

    x_bar, a_bar, a_prev = rng.normal(size=(T, n_x)), rng.normal(size=(T, n_u)), rng.normal(size=n_u)
    z = rng.normal(size=qp.n_z)
    dx, da = z[qp.ix] * sx, z[qp.iu]
    change = cost(x_bar + dx, a_bar + da, a_prev) - cost(x_bar, a_bar, a_prev)
    assert 0.5 * z @ P @ z + qp._linear_cost(x_bar, a_bar, a_prev) @ z == pytest.approx(change, rel=1e-12)
