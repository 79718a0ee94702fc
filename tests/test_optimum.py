"""The optimum oracle: feasible, reproduced by the env, not improvable; the periodic optimum."""

import gymnasium as gym
import numpy as np
import pytest

import baselines
import slidercrank_env  # noqa: F401
from baselines.linear_model import episode_steps
from baselines.optimum import Optimum, box_least_squares, periodic_optimum
from slidercrank_env import evaluation as E

CS, V0 = "SliderCrankConstantSpeed-v0", "SliderCrank-v0"


def _plan_and_rollout(env_kwargs=None, seed=1000):
    kwargs = dict(env_kwargs or {})
    opt = baselines.make("optimum", CS, kwargs)
    ev = E.evaluate(opt, CS, kwargs, seeds=[seed])
    return opt, ev


@pytest.fixture(scope="module")
def default_episode():
    return _plan_and_rollout()


def test_the_plan_is_feasible_and_the_env_reproduces_it(default_episode):
    opt, ev = default_episode
    plan, tr = opt.plan, ev.trajectories[0]
    assert tr.length == 500 and not tr.terminated
    assert np.max(np.abs(plan.actions)) <= 1.0 and np.max(np.abs(tr.voltage)) <= 1000.0
    assert not tr.saturated.any()  # the env never had to clip it
    scale = np.max(np.abs(tr.w_mid))
    assert np.max(np.abs(tr.w_mid - plan.w)) < 1e-9 * scale
    np.testing.assert_array_equal(tr.voltage, plan.voltages)
    assert ev.metrics[0]["rms_w_mm"] == pytest.approx(plan.rms_w_mm, rel=1e-9)
    open_loop = E.evaluate(baselines.make("open-loop", CS), CS, seeds=[1000])
    assert np.max(np.abs(open_loop.trajectories[0].w_mid - plan.open_loop_w)) < 1e-9 * scale
    assert plan.rms_w_mm < 0.7 * open_loop.metrics[0]["rms_w_mm"]


def test_no_feasible_perturbation_lowers_the_rms(default_episode):
    opt, ev = default_episode
    env = gym.make(CS)
    env.reset(seed=1000)
    steps, x0 = episode_steps(env)
    cp = steps.condensed()
    vlim = env.unwrapped.params.voltage_limit

    def cost(actions):
        return float(np.sum(cp.predict(x0, actions * vlim) ** 2))

    best = cost(opt.plan.actions)
    rng = np.random.default_rng(0)
    for size in (1e-4, 1e-3, 1e-2, 1e-1, 1.0):
        for _ in range(40):
            moved = np.clip(opt.plan.actions + size * rng.normal(size=500), -1.0, 1.0)
            assert cost(moved) >= best * (1 - 1e-12)
    # and one perturbation through the env itself
    moved = np.clip(opt.plan.actions + 0.05 * rng.normal(size=500), -1.0, 1.0)
    env.reset(seed=1000)
    w = [env.step(np.array([a]))[4]["w_mid"] for a in moved]
    assert np.sqrt(np.mean(np.square(w))) * 1e3 > ev.metrics[0]["rms_w_mm"]


def test_box_least_squares_meets_the_kkt_conditions():
    rng = np.random.default_rng(3)
    H = np.tril(rng.normal(size=(60, 60))) + 3 * np.eye(60)
    r = rng.normal(size=60) * 20
    v = box_least_squares(H, r, 0.5)
    grad = H.T @ (H @ v + r)
    inside = np.abs(v) < 0.5
    assert np.all(np.abs(v) <= 0.5) and 0 < inside.sum() < 60
    assert np.max(np.abs(grad[inside])) < 1e-9 * np.max(np.abs(H.T @ r))
    assert np.all(grad[~inside] * np.sign(v[~inside]) <= 1e-9)  # pushing outward would lower the cost
    from scipy.optimize import lsq_linear

    ref = lsq_linear(H, -r, bounds=(-0.5, 0.5), method="bvls").x
    assert np.sum((H @ v + r) ** 2) <= np.sum((H @ ref + r) ** 2) * (1 + 1e-12)
    np.testing.assert_array_equal(box_least_squares(H, r, 0.0), np.zeros(60))


@pytest.mark.parametrize("kwargs", [{"params": {"n_modes": 2}}, {"randomize": {"EI": [0.8, 1.2], "voltage_limit": [0.5, 1.5]}},
                                    {"action_delay": 3}, {"omega_ref_range": [0.3, 0.45]}],
                         ids=["two-modes", "randomized", "delay", "speed-range"])
def test_the_oracle_reads_each_episode(kwargs):
    opt, ev = _plan_and_rollout(kwargs, seed=1001)
    tr = ev.trajectories[0]
    assert np.max(np.abs(tr.w_mid - opt.plan.w)) < 1e-9 * np.max(np.abs(tr.w_mid))
    assert np.max(np.abs(opt.plan.actions)) <= 1.0
    if "action_delay" in kwargs:
        assert np.all(tr.voltage[:3] == 0.0) and np.all(opt.plan.actions[-3:] == 0.0)
        undelayed = _plan_and_rollout(seed=1001)[1]
        assert ev.metrics[0]["rms_w_mm"] >= undelayed.metrics[0]["rms_w_mm"]


def test_observation_noise_does_not_change_the_floor(default_episode):
    _opt, ev = default_episode
    noisy = _plan_and_rollout({"obs_noise": 0.05})[1]
    assert noisy.metrics[0]["rms_w_mm"] == pytest.approx(ev.metrics[0]["rms_w_mm"], rel=1e-12)


def test_where_the_problem_is_not_convex_it_raises():
    with pytest.raises(ValueError, match="free"):
        baselines.make("optimum", V0)
    with pytest.raises(ValueError, match="axial_load"):
        baselines.make("optimum", CS, {"params": {"axial_load": True}})
    with pytest.raises(ValueError, match="axial_load"):
        periodic_optimum(0.4, {"params": {"axial_load": True}})
    with pytest.raises(TypeError, match="unexpected keyword argument 'horizon'"):
        baselines.make("optimum", CS, horizon=10)
    opt = Optimum(CS)
    env = gym.make(CS)
    obs, _ = env.reset(seed=0)
    with pytest.raises(RuntimeError, match="bind_episode"):
        opt.predict(obs, None, np.array([True]))
    with pytest.raises(ValueError, match="single observation"):
        opt.predict(np.stack([obs, obs]), None, np.array([True, True]))
    assert Optimum.applies(CS) and not Optimum.applies(V0)
    assert not Optimum.applies(CS, {"ideal_actuators": True})  # floor 0: listed nowhere
    assert "optimum" in baselines.applicable(CS, oracles=True) and "optimum" not in baselines.applicable(CS)


def test_periodic_optimum_below_the_open_loop_and_monotone_in_the_limit():
    full = periodic_optimum(0.4)
    assert full["rms_w_mm"] < 0.8 * full["open_loop_rms_w_mm"]
    assert full["peak_w_mm"] < full["open_loop_peak_w_mm"] and full["open_loop_stable"]
    rms = [periodic_optimum(0.4, voltage_bound=v)["rms_w_mm"] for v in (0.0, 250.0, 500.0, 1000.0, 2000.0)]
    assert rms[0] == pytest.approx(full["open_loop_rms_w_mm"], rel=1e-12)
    assert all(a > b for a, b in zip(rms, rms[1:]))
    assert rms[3] == pytest.approx(full["rms_w_mm"], rel=1e-12)
    assert abs(full["dt"] - 0.01) < 1e-4
    with pytest.raises(ValueError, match="voltage_bound"):
        periodic_optimum(0.4, voltage_bound=-1.0)
    with pytest.raises(ValueError, match="omega_ref"):
        periodic_optimum(-0.4)


def test_periodic_open_loop_is_the_envs_steady_orbit():
    # the env starts on its own steady orbit (envs/starting.py, a different computation)
    kwargs = {"initial_deflection": 0.0}
    ev = E.evaluate(baselines.make("open-loop", CS, kwargs), CS, kwargs, seeds=[1000])
    periodic = periodic_optimum(0.4)
    assert ev.metrics[0]["rms_w_mm"] == pytest.approx(periodic["open_loop_rms_w_mm"], rel=0.01)
    assert ev.metrics[0]["peak_w_mm"] == pytest.approx(periodic["open_loop_peak_w_mm"], rel=0.01)


# ----- the best return -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def best_episode():
    best = baselines.make("best-return", CS)
    return best, E.evaluate(best, CS, seeds=[1000])


def test_the_env_reproduces_the_best_returns_prediction(best_episode):
    best, ev = best_episode
    assert best.objective == "return" and baselines.make("optimum", CS, objective="return").objective == "return"
    tr = ev.trajectories[0]
    assert tr.length == 500 and not tr.terminated and not tr.saturated.any()
    assert ev.metrics[0]["return"] == pytest.approx(best.plan.predicted_return, rel=1e-9)
    assert np.max(np.abs(tr.w_mid - best.plan.w)) < 1e-9 * np.max(np.abs(tr.w_mid))


def test_no_feasible_perturbation_raises_the_best_return(best_episode):
    from baselines.optimum import StepCost

    best, ev = best_episode
    env = gym.make(CS)
    env.reset(seed=1000)
    steps, x0 = episode_steps(env)
    cp = steps.condensed()
    cost = StepCost.of_env(env)
    vlim = env.unwrapped.params.voltage_limit

    def episode_return(actions):
        return cost.episode_return(cp.predict(x0, actions * vlim), actions)

    top = episode_return(best.plan.actions)
    assert top == pytest.approx(best.plan.predicted_return, rel=1e-12)
    rng = np.random.default_rng(1)
    for size in (1e-4, 1e-3, 1e-2, 1e-1, 1.0):
        for _ in range(40):
            moved = np.clip(best.plan.actions + size * rng.normal(size=500), -1.0, 1.0)
            assert episode_return(moved) <= top + 1e-12 * abs(top)
    rms = E.evaluate(baselines.make("optimum", CS), CS, seeds=[1000])
    assert rms.metrics[0]["return"] < ev.metrics[0]["return"]  # the RMS floor spends voltage the reward charges
    assert rms.metrics[0]["rms_w_mm"] <= ev.metrics[0]["rms_w_mm"]


@pytest.mark.parametrize("kwargs", [{}, {"action_delay": 2, "omega_ref": 0.25}])
def test_without_effort_and_rate_the_best_return_is_the_rms_optimum(kwargs):
    kwargs = {**kwargs, "reward_weights": {"effort": 0.0, "rate": 0.0}}
    best = baselines.make("best-return", CS, kwargs)
    floor = baselines.make("optimum", CS, kwargs)
    a, b = (E.evaluate(p, CS, kwargs, seeds=[1001]) for p in (best, floor))
    # the same active set; the free actions agree to rounding times the conditioning of H (~1e7)
    np.testing.assert_array_equal(np.abs(best.plan.actions) == 1.0, np.abs(floor.plan.actions) == 1.0)
    np.testing.assert_allclose(best.plan.actions, floor.plan.actions, rtol=0, atol=1e-7)
    assert a.metrics[0]["rms_w_mm"] == pytest.approx(b.metrics[0]["rms_w_mm"], rel=1e-9)
    assert a.metrics[0]["return"] == pytest.approx(b.metrics[0]["return"], rel=1e-9)


def test_the_best_return_honours_the_reward_weights():
    heavy = {"reward_weights": {"effort": 1.0, "rate": 0.5}, "max_episode_steps": 120}
    best = baselines.make("best-return", CS, heavy)
    ev = E.evaluate(best, CS, heavy, seeds=[1002])
    assert ev.metrics[0]["return"] == pytest.approx(best.plan.predicted_return, rel=1e-9)
    default = baselines.make("best-return", CS, {"max_episode_steps": 120})
    E.evaluate(default, CS, {"max_episode_steps": 120}, seeds=[1002])
    assert np.mean(best.plan.actions**2) < np.mean(default.plan.actions**2)  # effort costs 20x more: less of it
    with pytest.raises(ValueError, match="objective must be one of"):
        baselines.make("optimum", CS, objective="speed")
    with pytest.raises(TypeError, match="unexpected keyword argument 'horizon'"):
        baselines.make("best-return", CS, horizon=3)
