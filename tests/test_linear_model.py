"""The exact affine step maps of the constant-speed task and the full-step linearization."""

import math

import gymnasium as gym
import numpy as np
import pytest

import slidercrank_env  # noqa: F401
from baselines.linear_model import (
    constant_speed_steps,
    env_substeps,
    episode_steps,
    full_scales,
    linearize_full_steps,
    output_row,
    voltage_bound,
)
from slidercrank_env.physics import SliderCrankModel, SliderCrankParams, rk4_step

PAPER = SliderCrankParams.paper()


def _full_state(params, theta, omega, x):
    n = params.n_modes
    return np.concatenate([[theta], x[:n], [omega], x[n:]])


@pytest.mark.parametrize("params", [PAPER, SliderCrankParams.paper(n_modes=3, g=9.81)],
                         ids=["one-mode", "three-modes-gravity"])
def test_step_map_equals_the_compiled_step_and_superposes(params):
    omega = 0.4 * params.omega_1
    steps = constant_speed_steps(params, 0.7, omega, 20)
    model = SliderCrankModel(params)
    rng = np.random.default_rng(1)
    scale = params.l / 15
    S = steps.n_state
    for k in (0, 7, 19):
        x1, x2 = rng.normal(0, scale, S), rng.normal(0, scale, S)
        v1, v2 = rng.uniform(-1, 1, 2) * params.voltage_limit
        ys = np.array([_full_state(params, steps.theta[k], omega, x) for x in (x1, x2, x1 + x2)])
        out, _tau = rk4_step(model, ys, 0.0, [v1, v2, v1 + v2], 0.01, steps.n_sub, prescribed=True)
        n = params.n_modes
        nxt = np.hstack([out[:, 1:n + 1], out[:, n + 2:]])
        pred = steps.A[k] @ x1 + steps.B[k] * v1 + steps.c[k]
        assert np.max(np.abs(nxt[0] - pred)) < 1e-12 * scale
        # superposition: f(x1 + x2, v1 + v2) = f(x1, v1) + f(x2, v2) - f(0, 0)
        assert np.max(np.abs(nxt[2] - nxt[0] - nxt[1] + steps.c[k])) < 1e-12 * scale
        assert out[0, 0] == pytest.approx(steps.theta[k + 1], abs=1e-13)


def test_condensed_prediction_equals_the_env_rollout():
    env = gym.make("SliderCrankConstantSpeed-v0", params={"n_modes": 2})
    env.reset(seed=3)
    steps, x0 = episode_steps(env, n_steps=120)
    V = np.random.default_rng(0).uniform(-1, 1, 120) * env.unwrapped.params.voltage_limit
    pred = steps.condensed().predict(x0, V)
    w = []
    for v in V:
        *_, info = env.step(np.array([v / env.unwrapped.params.voltage_limit]))
        w.append(info["w_mid"])
    scale = np.max(np.abs(w))
    assert np.max(np.abs(pred - np.array(w))) < 1e-9 * scale
    assert np.max(np.abs(steps.rollout(x0, V)[1:] @ steps.C - pred)) < 1e-12 * scale
    assert steps.window(10, 30).n_steps == 20 and steps.window(10, 30).theta[0] == steps.theta[10]


def test_output_row_is_the_models_midspan_deflection():
    p = SliderCrankParams.paper(n_modes=4)
    q = np.array([1.0, 2.0, 3.0, 4.0])
    xi = np.concatenate([[0.0], q])
    assert output_row(p) @ np.concatenate([q, -q]) == SliderCrankModel(p).midspan_deflection(xi)


def test_substeps_and_voltage_bound_follow_the_env():
    for kwargs in ({}, {"omega_ref": 2.0}, {"params": {"n_modes": 3}}):
        env = gym.make("SliderCrankConstantSpeed-v0", **kwargs)
        u = env.unwrapped
        assert env_substeps(u.params, kwargs.get("omega_ref", 0.4) * u.params.omega_1, u.dt) == u.n_substeps
    assert voltage_bound(PAPER) == 1000.0 and voltage_bound(PAPER, True) == 1e6


def test_axial_load_and_bad_arguments_raise():
    with pytest.raises(ValueError, match="axial_load"):
        constant_speed_steps(SliderCrankParams.paper(axial_load=True), 0.0, 6.0, 5)
    with pytest.raises(ValueError, match="n_steps"):
        constant_speed_steps(PAPER, 0.0, 6.0, 0)
    with pytest.raises(ValueError, match="free-crank"):
        env = gym.make("SliderCrank-v0")
        env.reset(seed=0)
        episode_steps(env)


def test_full_step_linearization_is_the_derivative():
    p = SliderCrankParams.paper(n_modes=2)
    model = SliderCrankModel(p)
    y = np.array([40.0, 0.004, -0.001, 0.4 * p.omega_1, 0.05, 0.02])  # many turns: theta is wrapped
    tau, volt = 0.3, 200.0
    f, A, B = linearize_full_steps(p, y[None], [tau], [volt])
    n_sub = env_substeps(p, y[3], 0.01)
    exact, _ = rk4_step(model, y, tau, volt, 0.01, n_sub)
    x_scale, u_scale = full_scales(p)
    assert np.max(np.abs(f[0] - exact) / x_scale) < 1e-12
    direction = np.random.default_rng(2).normal(size=8)
    residuals = []
    for eps in (1e-3, 5e-4):
        dy, du = eps * direction[:6] * x_scale, eps * direction[6:] * u_scale
        moved, _ = rk4_step(model, y + dy, tau + du[0], volt + du[1], 0.01, n_sub)
        lin = f[0] + A[0] @ dy + B[0] @ du
        residuals.append(np.max(np.abs(moved - lin) / x_scale))
    # second order: halving the perturbation quarters the residual (a wrong Jacobian leaves a first-order one)
    assert 3.5 < residuals[0] / residuals[1] < 4.5
    assert residuals[0] < 1e-2 * 1e-3  # well below the first-order change
    assert math.isclose(A[0][0, 3], 0.01, rel_tol=0.1)  # d theta_next / d theta_dot is about dt
