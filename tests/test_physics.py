"""Physics of the flexible slider-crank: conservation laws, integrator order, limits and
independent re-derivations of the equations of motion (docs/model.md §2-9).

The independent references used here are written with numpy only and never call the
project's kernels: the n = 1 closed forms of docs/model.md §5, and a general-n Lagrangian
evaluated by Gauss-Legendre quadrature over the rod with complex-step derivatives
(exact to rounding, no finite-difference truncation). The sympy derivation lives in
tests/test_symbolic.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from slidercrank_env.physics import (
    SliderCrankModel,
    SliderCrankParams,
    advance,
    dynamics,
    reference_solve,
    rk4_step,
    simulate_rk4,
    substeps,
)

P = SliderCrankParams
CS = 1e-20  # complex-step size


def _state(n, theta=0.4, q=3e-3, theta_dot=6.0, q_dot=0.05):
    i = np.arange(1, n + 1)
    return np.concatenate([[theta], q / i, [theta_dot], q_dot / i])


def _kinetic(model, xi, xi_dot):
    M = model.mass_matrix(xi)
    return 0.5 * np.einsum("...i,...ij,...j->...", xi_dot, M, xi_dot)


def _random_states(rng, n, size, q_scale=0.02, speed=10.0):
    xi = np.column_stack([rng.uniform(-np.pi, np.pi, size), rng.uniform(-q_scale, q_scale, (size, n))])
    xi_dot = np.column_stack([rng.uniform(-speed, speed, size), rng.uniform(-1.0, 1.0, (size, n))])
    return xi, xi_dot


# ----- independent reference 1: docs/model.md §5 closed forms for n = 1 ---------------------

def _geometry(p, th):
    S = p.lam * np.sin(th)
    C = np.sqrt(1 - S**2)
    pp = p.lam * np.cos(th) / C
    dpp = -p.lam * (1 - p.lam**2) * np.sin(th) / C**3
    s = np.sin(th) * C + np.cos(th) * S          # sin(theta + psi)
    c = np.cos(th) * C - np.sin(th) * S          # cos(theta + psi)
    return S, C, pp, dpp, s, c


def _closed_M_tt(p, th, q):
    _, C, pp, _, s, c = _geometry(p, th)
    r, l, rA = p.r, p.l, p.rho_A
    return (p.I_c + p.m_s * r**2 * s**2 / C**2 + rA * (r**2 * l - r * l**2 * pp * c + l**3 * pp**2 / 3)
            - 4 * rA * r * l / np.pi * pp * s * q + rA * l / 2 * pp**2 * q**2)


def closed_form_terms(p, th, q, thd, qd):
    """M (2x2) and h (2,) of docs/model.md §5 for n = 1, g = 0, typed from the spec."""
    _, C, pp, dpp, s, c = _geometry(p, th)
    r, l, rA = p.r, p.l, p.rho_A
    omega1 = (np.pi / l) ** 2 * np.sqrt(p.EI / rA)
    M_tt = _closed_M_tt(p, th, q)
    M_tq = rA * l * r / np.pi * (2 * c - np.cos(th) / C)
    M_qq = rA * l / 2
    dMtt_dth = np.imag(_closed_M_tt(p, th + 1j * CS, q)) / CS
    dMtt_dq = -4 * rA * r * l / np.pi * pp * s + rA * l * pp**2 * q
    h_t = 0.5 * dMtt_dth * thd**2 + dMtt_dq * thd * qd
    h_q = (-rA * l / np.pi * thd**2 * (2 * r * s + l * dpp) - rA * l / 2 * pp**2 * thd**2 * q
           + rA * l / 2 * omega1**2 * q)
    return np.array([[M_tt, M_tq], [M_tq, M_qq]]), np.array([h_t, h_q])


def closed_form_rhs(p, y, tau, volt):
    """y_dot of the n = 1 model (g = 0) from the closed forms, damping and piezo forcing."""
    th, q, thd, qd = y
    M, h = closed_form_terms(p, th, q, thd, qd)
    omega1 = (np.pi / p.l) ** 2 * np.sqrt(p.EI / p.rho_A)
    k = np.pi / p.l
    gain = p.c_V * k * (np.cos(k * p.x2) - np.cos(k * p.x1))
    Q = np.array([tau - p.c_theta * thd, gain * volt - 2 * p.zeta * omega1 * p.rho_A * p.l / 2 * qd])
    acc = np.linalg.solve(M, Q - h)
    return np.array([thd, qd, acc[0], acc[1]])


# ----- independent reference 2: Lagrangian by quadrature, any n --------------------------

def _gauss(p, n_nodes=48):
    x, w = np.polynomial.legendre.leggauss(n_nodes)
    return 0.5 * p.l * (x + 1), 0.5 * p.l * w


def quadrature_M_U(p, xi):
    """M = d^2 T / d xi_dot^2 and U at one configuration xi (complex allowed).

    R(x) = A + x e1 + w e2, so dR/dtheta = A' + psi'(-x e2 + w e1) and dR/dq_i = phi_i e2;
    the rod's M is rho_A int J^T J dx, the slider adds m_s grad(x_B) grad(x_B)^T."""
    x, wq = _gauss(p)
    n = p.n_modes
    th, q = xi[0], np.asarray(xi[1:])
    k = np.arange(1, n + 1) * np.pi / p.l
    phi = np.sin(np.outer(x, k))
    dphi = np.cos(np.outer(x, k)) * k
    ddphi = -phi * k**2
    w = phi @ q
    S = p.lam * np.sin(th)
    C = np.sqrt(1 - S**2)
    psi_th = p.lam * np.cos(th) / C
    e1 = np.array([C, -S])
    e2 = np.array([S, C])
    J = np.zeros((x.size, 2, n + 1), dtype=complex)
    J[:, :, 0] = (np.array([-p.r * np.sin(th), p.r * np.cos(th)])[None, :]
                  + psi_th * (-x[:, None] * e2[None, :] + w[:, None] * e1[None, :]))
    J[:, :, 1:] = phi[:, None, :] * e2[None, :, None]
    M = p.rho_A * np.einsum("a,aki,akj->ij", wq, J, J)
    M[0, 0] += p.I_c
    wp = dphi @ q
    u = 0.5 * np.sum(wq * wp**2) if p.axial_load else 0.0
    du = (wq * wp) @ dphi if p.axial_load else np.zeros(n)
    dC = -p.lam**2 * np.sin(th) * np.cos(th) / C
    X = np.concatenate([[-p.r * np.sin(th) + (p.l + u / C**2) * dC], -du / C])
    M += p.m_s * np.outer(X, X)
    strain = 0.5 * p.EI * np.sum(wq * (ddphi @ q) ** 2)
    R_y = p.r * np.sin(th) - x * S + w * C
    U = strain + p.g * (p.m_c * p.r_c * np.sin(th) + p.rho_A * np.sum(wq * R_y))
    return M, U


def quadrature_terms(p, xi, xi_dot):
    """(M, h) with h_j = sum_k dM_jl/dxi_k xd_k xd_l - 1/2 xd^T dM/dxi_j xd + dU/dxi_j."""
    N = p.n_modes + 1
    xi = np.asarray(xi, dtype=complex)
    M, _ = quadrature_M_U(p, xi)
    M_dir = np.imag(quadrature_M_U(p, xi + 1j * CS * xi_dot)[0]) / CS      # sum_k dM/dxi_k xd_k
    h = M_dir @ xi_dot
    for j in range(N):
        e = np.zeros(N)
        e[j] = CS
        Mj, Uj = quadrature_M_U(p, xi + 1j * e)
        h[j] += -0.5 * xi_dot @ (np.imag(Mj) / CS) @ xi_dot + np.imag(Uj) / CS
    return np.real(M), np.real(h)


# ----- 1. energy conservation ----------------------------------------------------------

@pytest.mark.parametrize("axial", [False, True], ids=["paper", "axial"])
@pytest.mark.parametrize("g", [0.0, 9.81], ids=["g0", "g9.81"])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_energy_conserved_without_input_and_damping(n, g, axial):
    """No torque, no voltage, zeta = c_theta = 0: E(t) = E(0) to the reference's accuracy.

    Drift is relative to |E(0)|, which is checked to be a fair scale (at least a third of
    the peak kinetic energy, so the energy sloshed around is not small against it)."""
    p = P.paper(n_modes=n, zeta=0.0, c_theta=0.0, g=g, axial_load=axial)
    model = SliderCrankModel(p)
    N = n + 1
    sol = reference_solve(model, _state(n), (0.0, 5.0), t_eval=np.linspace(0.0, 5.0, 251))
    xi, xd = sol.y[:N].T, sol.y[N:].T
    E = model.energy(xi, xd)
    T = _kinetic(model, xi, xd)
    assert abs(E[0]) > T.max() / 3
    assert np.ptp(T) > 0.1 * T.max()                         # energy really moves between forms
    assert np.abs(xi[:, 1:]).max() > 1e-3                     # the rod really bends
    drift = np.max(np.abs(E - E[0])) / abs(E[0])
    assert drift <= 1e-9, f"relative energy drift {drift:.2e}"


def test_energy_is_kinetic_plus_potential_by_quadrature():
    """energy() = 1/2 xd^T M xd + U with M, U from the independent quadrature Lagrangian."""
    rng = np.random.default_rng(7)
    for axial in (False, True):
        p = P.paper(n_modes=3, g=9.81, axial_load=axial)
        model = SliderCrankModel(p)
        xi, xd = _random_states(rng, 3, 5)
        for a, b in zip(xi, xd):
            M, U = quadrature_M_U(p, a.astype(complex))
            expected = 0.5 * b @ np.real(M) @ b + np.real(U)
            assert model.energy(a, b) == pytest.approx(expected, rel=1e-12, abs=1e-14)


# ----- 2. RK4 order ----------------------------------------------------------------------

def _fit_slope(x, y):
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


@pytest.mark.parametrize("n, axial, prescribed", [(2, False, False), (1, True, False), (2, False, True)],
                         ids=["n2", "n1-axial", "n2-prescribed"])
def test_rk4_fourth_order(n, axial, prescribed):
    """Final-state error of rk4_step (one control period of 0.4 s split into n_sub RK4
    sub-steps, inputs and damping on) against DOP853 at rtol 1e-13: log-log slope ~ 4."""
    p = P.paper(n_modes=n, axial_load=axial)
    model = SliderCrankModel(p)
    y0 = _state(n, theta=0.3, q=2e-3, theta_dot=5.0, q_dot=0.02)
    t_final, tau, volt = 0.4, 0.3, 400.0
    ref = reference_solve(model, y0, (0.0, t_final), torque=tau, voltage=volt, prescribed=prescribed,
                          t_eval=np.linspace(0, t_final, 101), rtol=1e-13, atol=1e-16)
    scale = np.maximum(np.abs(ref.y).max(axis=1), 1e-12)
    n_subs = np.array([100, 200, 400, 800])          # omega_max h from 0.25 to 0.03
    errors = []
    for n_sub in n_subs:
        y1, _ = rk4_step(model, y0, tau, volt, t_final, int(n_sub), prescribed=prescribed)
        errors.append(np.max(np.abs(y1 - ref.y[:, -1]) / scale))
    h = t_final / n_subs
    slope = _fit_slope(h, errors)
    assert errors[-1] < 1e-6
    assert 3.7 <= slope <= 4.5, f"RK4 slope {slope:.3f}, errors {errors}"


def test_simulate_rk4_fourth_order_in_dt():
    """simulate_rk4 with one sub-step per step: halving dt divides the error by ~16."""
    p = P.paper(n_modes=2)
    model = SliderCrankModel(p)
    y0 = _state(2, theta=0.3, q=2e-3, theta_dot=5.0, q_dot=0.02)
    ref = reference_solve(model, y0, (0.0, 0.4), torque=0.3, voltage=-300.0, rtol=1e-13, atol=1e-16)
    dts = np.array([0.01, 0.005, 0.0025])
    errors = []
    for dt in dts:
        t, ys = simulate_rk4(model, y0, 0.4, dt, torque=0.3, voltage=-300.0, n_sub=1)
        assert t[-1] == pytest.approx(0.4)
        errors.append(np.max(np.abs(ys[-1] - ref.y[:, -1])))
    slope = _fit_slope(dts, errors)
    assert 3.7 <= slope <= 4.5, f"slope {slope:.3f}, errors {errors}"


# ----- 3. power balance --------------------------------------------------------------------

@pytest.mark.parametrize("n, g, axial", [(2, 0.0, False), (3, 9.81, True)], ids=["paper-n2", "axial-g-n3"])
def test_power_balance(n, g, axial):
    """E(T) - E(0) = int (tau theta_dot + sum Q_i(V) q_dot_i - 2D) dt with time-varying inputs.

    The power is integrated with 8-point Gauss-Legendre on every DOP853 step, evaluated on
    the solver's dense output."""
    p = P.paper(n_modes=n, g=g, axial_load=axial, zeta=0.05, c_theta=0.01)
    model = SliderCrankModel(p)
    N = n + 1
    tau = lambda t, y=None: 0.3 + 0.2 * np.sin(5.0 * t)            # noqa: E731
    volt = lambda t, y=None: 600.0 * np.sin(25.0 * t)              # noqa: E731
    sol = reference_solve(model, _state(n, theta_dot=2.0), (0.0, 2.0), torque=tau, voltage=volt,
                          dense_output=True)
    gx, gw = np.polynomial.legendre.leggauss(8)
    a, b = sol.t[:-1], sol.t[1:]
    ts = (0.5 * (b - a)[:, None] * (gx[None, :] + 1) + a[:, None]).ravel()
    ws = (0.5 * (b - a)[:, None] * gw[None, :]).ravel()
    xd = sol.sol(ts)[N:].T
    p_in = model.input_power(xd, tau(ts), volt(ts))
    p_diss = model.dissipated_power(xd)
    work_in, dissipated = ws @ p_in, ws @ p_diss
    E = model.energy(sol.y[:N, [0, -1]].T, sol.y[N:, [0, -1]].T)
    dE = E[1] - E[0]
    assert abs(dE) > 0.1 and dissipated > 0.05 * abs(dE)             # both terms matter
    assert abs(ws @ (volt(ts) * (xd[:, 1:] @ p.piezo_gains))) > 1e-4  # the piezo does work
    mismatch = abs(dE - (work_in - dissipated)) / abs(dE)
    assert mismatch < 1e-10, f"power balance mismatch {mismatch:.2e}"


def test_power_terms_formulas():
    """input_power and dissipated_power against the spec's formulas at random points."""
    rng = np.random.default_rng(3)
    p = P.paper(n_modes=3, zeta=0.03, c_theta=0.02)
    model = SliderCrankModel(p)
    _, xd = _random_states(rng, 3, 6)
    tau, volt = rng.uniform(-1, 1, 6), rng.uniform(-1000, 1000, 6)
    omega = (np.arange(1, 4) * np.pi / p.l) ** 2 * np.sqrt(p.EI / p.rho_A)
    diss = 0.02 * xd[:, 0] ** 2 + np.sum(2 * 0.03 * omega * p.rho_A * p.l / 2 * xd[:, 1:] ** 2, axis=1)
    np.testing.assert_allclose(model.dissipated_power(xd), diss, rtol=1e-13)
    np.testing.assert_allclose(model.input_power(xd, tau, volt),
                               tau * xd[:, 0] + volt * (xd[:, 1:] @ p.piezo_gains), rtol=1e-13)


# ----- 4. mass matrix ----------------------------------------------------------------------

@pytest.mark.parametrize("axial", [False, True], ids=["paper", "axial"])
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_mass_matrix_symmetric_positive_definite(n, axial):
    rng = np.random.default_rng(100 + n)
    model = SliderCrankModel(P.paper(n_modes=n, axial_load=axial))
    xi, _ = _random_states(rng, n, 2000, q_scale=0.05)
    M = model.mass_matrix(xi)
    assert M.shape == (2000, n + 1, n + 1)
    np.testing.assert_allclose(M, np.swapaxes(M, 1, 2), rtol=1e-14, atol=1e-16)
    eig = np.linalg.eigvalsh(M)
    assert eig.min() > 0
    assert np.all(np.isfinite(M))


# ----- 5. closed forms for n = 1 and the general quadrature Lagrangian ----------------------

def test_crank_rod_geometry_rows_are_the_named_quantities():
    """kernels.crank_rod_geometry's rows are docs/model.md §2's C, p, s, c from
    sin(psi) = lam sin(theta), and each derivative row (p', (1/C)', (1/C)'') is the
    complex-step theta-derivative of the row it differentiates (exact to rounding)."""
    from slidercrank_env.physics import kernels as K
    from slidercrank_env.physics.model import pack

    ps, _ = pack(P.paper(n_modes=1))
    lam = P.paper(n_modes=1).lam
    th = np.linspace(-np.pi, np.pi, 37)

    def rows(theta):
        T = np.empty((K.T_SIZE, theta.size), dtype=np.result_type(theta, float))
        K.crank_rod_geometry.py_func(np.cos(theta), np.sin(theta), ps, T)
        return T

    T, Tc = rows(th), rows(th + 1j * CS)
    psi = np.arcsin(lam * np.sin(th + 1j * CS))
    np.testing.assert_allclose(T[K.T_C], np.cos(psi.real), rtol=1e-14)
    np.testing.assert_allclose(T[K.T_D] * T[K.T_C], 1.0, rtol=1e-15)
    np.testing.assert_allclose(T[K.T_P], psi.imag / CS, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(T[K.T_S], np.sin(th + psi.real), atol=1e-15)
    np.testing.assert_allclose(T[K.T_CC], np.cos(th + psi.real), atol=1e-15)
    for row, of in ((K.T_DP, K.T_P), (K.T_DD, K.T_D), (K.T_DDD, K.T_DD)):
        np.testing.assert_allclose(T[row], Tc[of].imag / CS, rtol=1e-12, atol=1e-14)


def test_closed_forms_n1():
    """docs/model.md §5's single-mode M_tt, M_tq, M_qq, h_t, h_q equal the general model."""
    rng = np.random.default_rng(11)
    p = P.paper(n_modes=1)
    model = SliderCrankModel(p)
    xi, xd = _random_states(rng, 1, 40, q_scale=0.03)
    M, h = model.mass_matrix(xi), model.bias_forces(xi, xd)
    for b in range(40):
        Mc, hc = closed_form_terms(p, xi[b, 0], xi[b, 1], xd[b, 0], xd[b, 1])
        np.testing.assert_allclose(M[b], Mc, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(h[b], hc, rtol=1e-11, atol=1e-12 * np.abs(hc).max())


@pytest.mark.parametrize("g", [0.0, 9.81], ids=["g0", "g9.81"])
@pytest.mark.parametrize("axial", [False, True], ids=["paper", "axial"])
@pytest.mark.parametrize("n", [1, 2, 4])
def test_terms_match_quadrature_lagrangian(n, axial, g):
    """M and h equal the Lagrangian evaluated by quadrature (complex-step derivatives)."""
    rng = np.random.default_rng(20 + n)
    p = P.paper(n_modes=n, axial_load=axial, g=g)
    model = SliderCrankModel(p)
    xi, xd = _random_states(rng, n, 4, q_scale=0.03)
    M, h = model.mass_matrix(xi), model.bias_forces(xi, xd)
    for b in range(4):
        Mq, hq = quadrature_terms(p, xi[b], xd[b])
        np.testing.assert_allclose(M[b], Mq, rtol=1e-12, atol=1e-14 * np.abs(Mq).max())
        np.testing.assert_allclose(h[b], hq, rtol=1e-10, atol=1e-12 * np.abs(hq).max())


def test_slider_position_and_midspan():
    rng = np.random.default_rng(5)
    for axial in (False, True):
        p = P.paper(n_modes=3, axial_load=axial)
        model = SliderCrankModel(p)
        xi, _ = _random_states(rng, 3, 20)
        th, q = xi[:, 0], xi[:, 1:]
        C = np.sqrt(1 - (p.lam * np.sin(th)) ** 2)
        x, w = _gauss(p)
        wp = np.cos(np.outer(x, np.arange(1, 4) * np.pi / p.l)) * (np.arange(1, 4) * np.pi / p.l)
        u = 0.5 * ((q @ wp.T) ** 2) @ w if axial else 0.0
        np.testing.assert_allclose(model.slider_position(xi), p.r * np.cos(th) + p.l * C - u / C, rtol=1e-13)
        np.testing.assert_allclose(model.midspan_deflection(xi), q[:, 0] - q[:, 2], rtol=1e-15)
        np.testing.assert_allclose(model.deflection(xi, [p.l / 2])[:, 0], q[:, 0] - q[:, 2], atol=1e-17)
        k2 = (np.arange(1, 4) * np.pi / p.l) ** 2
        np.testing.assert_allclose(model.midspan_curvature(xi), -k2[0] * q[:, 0] + k2[2] * q[:, 2], rtol=1e-13)


# ----- 7. rigid limit ------------------------------------------------------------------------

def test_rigid_limit_error_falls_like_one_over_EI():
    """From rest under a constant torque, theta(t) tends to the rigid slider-crank's.

    A torque of 0.1 N m for 1 s keeps the crank far below resonance (Omega < 0.08), so the
    rod's deflection is quasi-static plus a start-up transient, both of amplitude ~1/EI;
    the crank-angle error then falls like 1/EI."""
    factors = np.array([10.0, 100.0, 1000.0])
    t_eval = np.linspace(0.0, 1.0, 201)
    errors = []
    for f in factors:
        model = SliderCrankModel(P.paper(n_modes=1, EI=0.2 * f, zeta=0.02))
        flex = reference_solve(model, np.zeros(4), (0.0, 1.0), torque=0.1, t_eval=t_eval, rtol=1e-11, atol=1e-13)
        rigid = solve_ivp(lambda t, y, model=model: [y[1], model.rigid_accelerations(y[0], y[1], 0.1)], (0.0, 1.0),
                          [0.0, 0.0], method="DOP853", rtol=1e-12, atol=1e-14, t_eval=t_eval)
        assert rigid.y[0, -1] > 1.5                           # the crank turned a good part of a turn
        errors.append(np.max(np.abs(flex.y[0] - rigid.y[0])))
    slope = _fit_slope(factors, errors)
    assert errors[-1] < 1e-4
    assert -1.2 <= slope <= -0.8, f"rigid-limit slope {slope:.3f}, errors {errors}"


def test_rigid_accelerations_formula():
    """Rigid slider-crank: (I_c + rho_A(r^2 l - r l^2 p c + l^3 p^2/3) + m_s r^2 s^2/C^2) theta_dd
    + 1/2 dJ/dtheta theta_dot^2 = tau - c_theta theta_dot (the q = 0 rows of §3)."""
    p = P.paper(n_modes=2)
    model = SliderCrankModel(p)
    th = np.linspace(-3, 3, 13)
    thd = np.linspace(-8, 8, 13)
    J = _closed_M_tt(p, th, 0.0)
    dJ = np.imag(_closed_M_tt(p, th + 1j * CS, 0.0)) / CS
    expected = (0.4 - p.c_theta * thd - 0.5 * dJ * thd**2) / J
    np.testing.assert_allclose(model.rigid_accelerations(th, thd, 0.4), expected, rtol=1e-12)


# ----- 8. static piezo deflection ----------------------------------------------------------------

def exact_static_deflection(x, x1, x2, l, kappa):
    """w'' = kappa on [x1, x2], 0 elsewhere, w(0) = w(l) = 0 (double integration)."""
    def F(s):
        s = np.asarray(s, dtype=float)
        inner = kappa * (s - x1) ** 2 / 2
        outer = kappa * ((x2 - x1) ** 2 / 2 + (x2 - x1) * (s - x2))
        return np.where(s < x1, 0.0, np.where(s <= x2, inner, outer))
    return F(x) - np.asarray(x) / l * F(l)


def _static_modal(n, volt, **patch):
    p = P.paper(n_modes=n, **patch)
    q = p.piezo_gains * volt / (p.modal_mass * p.omegas**2)
    return p, q


def _piecewise_gauss(breaks, n_nodes=40):
    """Gauss-Legendre nodes and weights on every interval between consecutive breaks."""
    gx, gw = np.polynomial.legendre.leggauss(n_nodes)
    a, b = np.asarray(breaks[:-1]), np.asarray(breaks[1:])
    x = (0.5 * (b - a)[:, None] * (gx[None, :] + 1) + a[:, None]).ravel()
    w = (0.5 * (b - a)[:, None] * gw[None, :]).ravel()
    return x, w


@pytest.mark.parametrize("patch", [{}, {"x1": 0.037, "x2": 0.211}], ids=["paper-patch", "offset-patch"])
def test_static_piezo_deflection_converges(patch):
    """Constant V on the pinned-pinned rod: the modal static solution (m omega_i^2 q_i =
    gain_i V) converges to the exact EI w'' = c_V V on the patch as n grows.

    The modal q_i are exactly the sine coefficients of the exact solution (checked), so the
    L2 error is a Parseval tail and must fall monotonically with n, as the max-norm error
    does here. The mid-span error is not monotone for the paper's symmetric patch (partial
    sums of an oscillating series: 2.2e-5 at n = 9, 1.0e-4 at n = 15); it must be < 1% at
    n = 15 and ten times smaller than at n = 1."""
    volt = 500.0
    x = np.linspace(0.0, 0.3, 601)
    l2, linf, mid = [], [], []
    for n in (1, 3, 5, 9, 15):
        p, q = _static_modal(n, volt, **patch)
        kappa = p.c_V * volt / p.EI
        exact = exact_static_deflection(x, p.x1, p.x2, p.l, kappa)
        modal = SliderCrankModel(p).deflection(np.concatenate([[0.0], q]), x)
        linf.append(np.max(np.abs(modal - exact)) / np.max(np.abs(exact)))
        mid_exact = exact_static_deflection(p.l / 2, p.x1, p.x2, p.l, kappa)
        mid.append(abs(q @ np.sin(p.mode_numbers * np.pi / 2) - mid_exact) / abs(mid_exact))
        xg, wg = _piecewise_gauss([0.0, p.x1, p.x2, p.l])
        ex_g = exact_static_deflection(xg, p.x1, p.x2, p.l, kappa)
        phi_g = np.sin(np.outer(xg, p.mode_numbers) * np.pi / p.l)
        np.testing.assert_allclose(q, 2 / p.l * (wg * ex_g) @ phi_g, rtol=1e-10, atol=1e-13 * np.abs(q).max())
        l2.append(np.sqrt(wg @ (phi_g @ q - ex_g) ** 2 / (wg @ ex_g**2)))
    assert np.all(np.diff(l2) < 0), l2
    assert np.all(np.diff(linf) < 0), linf
    assert mid[-1] < 0.01 and linf[-1] < 0.01, (mid, linf)
    assert mid[-1] < mid[0] / 10, mid


def test_static_solution_is_model_equilibrium():
    """With the crank held (theta = theta_dot = 0), q_static gives q_dd = 0 in the model."""
    p, q = _static_modal(5, 700.0)
    model = SliderCrankModel(p)
    q_dd, _ = model.prescribed_speed_accelerations(np.concatenate([[0.0], q]), np.zeros(6), 700.0)
    np.testing.assert_allclose(q_dd, 0.0, atol=1e-10 * np.abs(p.piezo_gains * 700.0 / p.modal_mass).max())
    q_dd_off, _ = model.prescribed_speed_accelerations(np.concatenate([[0.0], 1.01 * q]), np.zeros(6), 700.0)
    assert np.abs(q_dd_off).max() > 1e-3


def test_piezo_sign_and_symmetry():
    """Positive voltage pushes q_1 negative; a patch symmetric about mid-span does not force
    even modes, an asymmetric one does."""
    sym = P.paper(n_modes=6)
    assert sym.piezo_gains[0] < 0
    np.testing.assert_allclose(sym.piezo_gains[1::2], 0.0, atol=1e-12 * abs(sym.piezo_gains[0]))
    asym = P.paper(n_modes=6, x1=0.037, x2=0.211)
    assert np.all(np.abs(asym.piezo_gains[1::2]) > 1e-3 * abs(asym.piezo_gains[0]))


# ----- 9. batched == looped, compiled == plain ------------------------------------------------------

@pytest.mark.parametrize("axial", [False, True], ids=["paper", "axial"])
def test_batched_equals_looped(axial):
    """Every batched entry point gives, row by row, exactly (bitwise) the single-state result."""
    rng = np.random.default_rng(9)
    p = P.paper(n_modes=3, axial_load=axial, g=9.81)
    model = SliderCrankModel(p)
    B = 7
    xi, xd = _random_states(rng, 3, B)
    tau, volt = rng.uniform(-1, 1, B), rng.uniform(-1000, 1000, B)
    Y = np.hstack([xi, xd])
    batched = {
        "M": model.mass_matrix(xi), "h": model.bias_forces(xi, xd),
        "acc": model.accelerations(xi, xd, tau, volt), "E": model.energy(xi, xd),
        "Q": model.generalized_forces(xi, xd, tau, volt),
        "pre": np.column_stack(model.prescribed_speed_accelerations(xi, xd, volt)),
        "rk4": rk4_step(model, Y, tau, volt, 0.01, 7)[0],
        "rk4p": np.column_stack(rk4_step(model, Y, tau, volt, 0.01, 7, prescribed=True)),
    }
    for b in range(B):
        single = {
            "M": model.mass_matrix(xi[b]), "h": model.bias_forces(xi[b], xd[b]),
            "acc": model.accelerations(xi[b], xd[b], tau[b], volt[b]), "E": model.energy(xi[b], xd[b]),
            "Q": model.generalized_forces(xi[b], xd[b], tau[b], volt[b]),
            "pre": np.concatenate([a.ravel() for a in model.prescribed_speed_accelerations(xi[b], xd[b], volt[b])]),
            "rk4": rk4_step(model, Y[b], tau[b], volt[b], 0.01, 7)[0],
            "rk4p": np.concatenate([np.ravel(a) for a in
                                    rk4_step(model, Y[b], tau[b], volt[b], 0.01, 7, prescribed=True)]),
        }
        for key, value in single.items():
            assert np.array_equal(batched[key][b], value), key


def test_advance_equals_rk4_step_bitwise():
    """The in-place state-major hot path gives exactly rk4_step's numbers."""
    rng = np.random.default_rng(4)
    model = SliderCrankModel(P.paper(n_modes=2))
    xi, xd = _random_states(rng, 2, 5)
    Y = np.hstack([xi, xd])
    tau, volt = rng.uniform(-1, 1, 5), rng.uniform(-1000, 1000, 5)
    for prescribed in (False, True):
        Ys = np.ascontiguousarray(Y.T)
        tq = np.empty(5)
        advance(model, Ys, tau, volt, 0.02, 4, prescribed, tq)
        y1, tq1 = rk4_step(model, Y, tau, volt, 0.02, 4, prescribed)
        assert np.array_equal(Ys.T, y1) and np.array_equal(tq, tq1)


def test_batch_of_several_stack_passes_equals_each_state_alone():
    """A batch wider than one pass of the integrator's stack scratch (``scratch_columns``,
    capped by STACK_BYTES) gives every state exactly what it gets when advanced alone, in
    both modes and with the axial load (the Cholesky path), for a many-mode rod."""
    from slidercrank_env.physics import kernels

    for axial in (False, True):
        model = SliderCrankModel(P.paper(n_modes=8, axial_load=axial))
        width = kernels.scratch_columns.py_func(2 * model.n_dof, 10**6)
        assert width < kernels.BLOCK  # the cap, not BLOCK, sets the pass width here
        B = 2 * width + 5
        rng = np.random.default_rng(31)
        xi, xd = _random_states(rng, 8, B, q_scale=1e-3)
        Y = np.hstack([xi, xd])
        tau, volt = rng.uniform(-1, 1, B), rng.uniform(-1000, 1000, B)
        for prescribed in (False, True):
            batch, tq = rk4_step(model, Y, tau, volt, 0.01, 2, prescribed)
            for b in (0, width - 1, width, 2 * width, B - 1):
                alone, tq_alone = rk4_step(model, Y[b], tau[b], volt[b], 0.01, 2, prescribed)
                assert np.array_equal(batch[b], alone) and tq[b] == tq_alone


def test_one_parameter_set_per_column_equals_each_state_with_its_own():
    """The per-column form of the kernels (the randomized envs: ``ps`` (PS_SIZE, B), ``pm``
    (n, PM_SIZE, B)) gives every state exactly what the shared form gives it with its own
    parameters, in both modes, with and without the axial load."""
    from slidercrank_env.physics import kernels
    from slidercrank_env.physics.model import pack

    rng = np.random.default_rng(8)
    for axial in (False, True):
        base = P.paper(n_modes=2, axial_load=axial, g=9.81)
        params = [base.replace(EI=base.EI * f, m_s=base.m_s * g, r=base.r * h, zeta=base.zeta * f)
                  for f, g, h in rng.uniform(0.8, 1.2, (7, 3))]
        packed = [pack(p) for p in params]
        ps = np.ascontiguousarray(np.stack([q[0] for q in packed], axis=-1))
        pm = np.ascontiguousarray(np.stack([q[1] for q in packed], axis=-1))
        xi, xd = _random_states(rng, 2, 7, q_scale=1e-3)
        tau, volt = rng.uniform(-1, 1, 7), rng.uniform(-1000, 1000, 7)
        for prescribed in (False, True):
            Y = np.ascontiguousarray(np.hstack([xi, xd]).T)
            tq = np.empty(7)
            kernels.rk4_steps(Y, tau, volt, 0.01, 3, prescribed, ps, pm, tq)
            for b, q in enumerate(packed):
                alone = np.ascontiguousarray(np.hstack([xi[b], xd[b]])[:, None])
                tq1 = np.empty(1)
                kernels.rk4_steps(alone, tau[b:b + 1], volt[b:b + 1], 0.01, 3, prescribed, *q, tq1)
                assert np.array_equal(Y[:, b], alone[:, 0]) and tq[b] == tq1[0]


_PLAIN_SCRIPT = r"""
import json, sys
import numpy as np
from slidercrank_env.physics import SliderCrankModel, SliderCrankParams, kernels
import numba
assert numba.config.DISABLE_JIT and not hasattr(kernels.rk4_steps, "py_func")
args = json.loads(sys.argv[1])
out = {}
for axial in (False, True):
    model = SliderCrankModel(SliderCrankParams.paper(n_modes=2, axial_load=axial, g=9.81))
    xi, xd = np.array(args["xi"]), np.array(args["xd"])
    tau, volt = np.array(args["tau"]), np.array(args["volt"])
    out[f"M{axial}"] = model.mass_matrix(xi).tolist()
    out[f"h{axial}"] = model.bias_forces(xi, xd).tolist()
    out[f"acc{axial}"] = model.accelerations(xi, xd, tau, volt).tolist()
    out[f"E{axial}"] = model.energy(xi, xd).tolist()
    for prescribed in (False, True):
        Y = np.ascontiguousarray(np.hstack([xi, xd]).T)
        tq = np.empty(len(tau))
        kernels.rk4_steps(Y, tau, volt, 0.02, 5, prescribed, *model.packed, tq)
        out[f"rk4{axial}{prescribed}"] = Y.tolist()
        out[f"tq{axial}{prescribed}"] = tq.tolist()
print(json.dumps(out))
"""


def test_compiled_equals_plain_python():
    """The numba kernels equal the same source run as plain Python (NUMBA_DISABLE_JIT=1 in a
    fresh interpreter, so every inner function is plain Python too, unlike ``py_func`` of
    the outer kernel). This checks compilation, not the physics: the physics is checked
    against independent derivations above and in test_symbolic.py. Not bitwise: numba's
    libm cos/sin/sqrt may differ from numpy's by an ulp."""
    rng = np.random.default_rng(12)
    xi, xd = _random_states(rng, 2, 3)
    tau, volt = rng.uniform(-1, 1, 3), rng.uniform(-1000, 1000, 3)
    args = {"xi": xi.tolist(), "xd": xd.tolist(), "tau": tau.tolist(), "volt": volt.tolist()}
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    run = subprocess.run([sys.executable, "-c", _PLAIN_SCRIPT, json.dumps(args)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    plain = {k: np.array(v) for k, v in json.loads(run.stdout).items()}
    for axial in (False, True):
        model = SliderCrankModel(P.paper(n_modes=2, axial_load=axial, g=9.81))
        np.testing.assert_allclose(model.mass_matrix(xi), plain[f"M{axial}"], rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(model.bias_forces(xi, xd), plain[f"h{axial}"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(model.accelerations(xi, xd, tau, volt), plain[f"acc{axial}"], rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(model.energy(xi, xd), plain[f"E{axial}"], rtol=1e-13)
        for prescribed in (False, True):
            y1, tq = rk4_step(model, np.hstack([xi, xd]), tau, volt, 0.02, 5, prescribed)
            np.testing.assert_allclose(y1.T, plain[f"rk4{axial}{prescribed}"], rtol=1e-11, atol=1e-13)
            np.testing.assert_allclose(tq, plain[f"tq{axial}{prescribed}"], rtol=1e-11, atol=1e-13)


def test_rk4_matches_plain_numpy_rk4_on_closed_forms():
    """rk4_step against a textbook RK4 written here on the §3 closed forms (n = 1): both are
    4th-order, so over 0.3 s at h = 1e-4 they agree to far below the RK4 error scale."""
    p = P.paper(n_modes=1)
    model = SliderCrankModel(p)
    y = np.array([0.7, 2e-3, 4.0, -0.05])
    h, steps, tau, volt = 1e-4, 3000, 0.25, -500.0
    y_plain = y.copy()
    for _ in range(steps):
        k1 = closed_form_rhs(p, y_plain, tau, volt)
        k2 = closed_form_rhs(p, y_plain + h / 2 * k1, tau, volt)
        k3 = closed_form_rhs(p, y_plain + h / 2 * k2, tau, volt)
        k4 = closed_form_rhs(p, y_plain + h * k3, tau, volt)
        y_plain = y_plain + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    y_fast, _ = rk4_step(model, y, tau, volt, steps * h, steps)
    scale = np.array([1.0, 1e-3, 1.0, 0.1])
    assert np.max(np.abs(y_fast - y_plain) / scale) < 1e-9
    assert np.max(np.abs(y_plain - y) / scale) > 0.1           # it did move


# ----- 10. prescribed crank speed ----------------------------------------------------------------------

def test_prescribed_speed_is_hill_equation_n1():
    """q_dd + 2 zeta w1 q_d + (w1^2 - w^2 p^2) q = w^2 F(theta) + Q_1(V)/m_1 and the torque is
    the theta row M_tq q_dd + h_t + c_theta w (closed forms of §3, n = 1, g = 0)."""
    rng = np.random.default_rng(21)
    p = P.paper(n_modes=1)
    model = SliderCrankModel(p)
    xi, xd = _random_states(rng, 1, 30, q_scale=0.03)
    volt = rng.uniform(-1000, 1000, 30)
    q_dd, torque = model.prescribed_speed_accelerations(xi, xd, volt)
    th, q, w, qd = xi[:, 0], xi[:, 1], xd[:, 0], xd[:, 1]
    _, C, pp, dpp, s, _ = _geometry(p, th)
    w1 = (np.pi / p.l) ** 2 * np.sqrt(p.EI / p.rho_A)
    m1 = p.rho_A * p.l / 2
    F = 4 * p.r / np.pi * s + 2 * p.l / np.pi * dpp
    k = np.pi / p.l
    Q1 = p.c_V * k * (np.cos(k * p.x2) - np.cos(k * p.x1)) * volt
    hill = -2 * p.zeta * w1 * qd - (w1**2 - w**2 * pp**2) * q + w**2 * F + Q1 / m1
    np.testing.assert_allclose(q_dd[:, 0], hill, rtol=1e-11, atol=1e-11 * np.abs(hill).max())
    for b in range(30):
        M, h = closed_form_terms(p, th[b], q[b], w[b], qd[b])
        expected = M[0, 1] * q_dd[b, 0] + h[0] + p.c_theta * w[b]
        assert torque[b] == pytest.approx(expected, rel=1e-11, abs=1e-12)


@pytest.mark.parametrize("axial", [False, True], ids=["paper", "axial"])
def test_prescribed_torque_reproduces_zero_crank_acceleration(axial):
    """Feeding the returned torque back into the full model gives theta_dd = 0 and the same q_dd."""
    rng = np.random.default_rng(22)
    model = SliderCrankModel(P.paper(n_modes=3, axial_load=axial, g=9.81))
    xi, xd = _random_states(rng, 3, 20)
    volt = rng.uniform(-1000, 1000, 20)
    q_dd, torque = model.prescribed_speed_accelerations(xi, xd, volt)
    acc = model.accelerations(xi, xd, torque, volt)
    np.testing.assert_allclose(acc[:, 0], 0.0, atol=1e-9 * np.abs(q_dd).max())
    np.testing.assert_allclose(acc[:, 1:], q_dd, rtol=1e-9, atol=1e-9 * np.abs(q_dd).max())


def test_prescribed_rk4_holds_speed_and_reports_mean_torque():
    """rk4_step(prescribed=True): theta_dot unchanged, theta = theta0 + w dt, q as the
    prescribed reference, and torque_out = the torque's mean over the step."""
    p = P.paper(n_modes=2)
    model = SliderCrankModel(p)
    y0 = _state(2, theta=0.2, theta_dot=0.4 * p.omega_1)
    dt, volt = 0.05, 300.0
    n_sub = 10 * substeps(model, dt)
    y1, tq = rk4_step(model, y0, 0.0, volt, dt, n_sub, prescribed=True)
    assert y1[3] == y0[3]
    assert y1[0] == pytest.approx(y0[0] + y0[3] * dt, rel=1e-14)
    ref = reference_solve(model, y0, (0.0, dt), voltage=volt, prescribed=True, dense_output=True)
    np.testing.assert_allclose(y1, ref.y[:, -1], rtol=1e-7, atol=1e-12)
    gx, gw = np.polynomial.legendre.leggauss(20)
    ts = 0.5 * dt * (gx + 1)
    ys = ref.sol(ts)
    _, torque = model.prescribed_speed_accelerations(ys[:3].T, ys[3:].T, volt)
    mean_torque = 0.5 * gw @ torque
    assert np.ptp(torque) > 0.05 * abs(mean_torque)                # the torque does vary
    assert tq == pytest.approx(mean_torque, rel=1e-7)


def test_unmanaged_views_alias_their_owner():
    """The refcount-free views used inside the step kernel (_jit.unmanaged) read and
    write the owner's memory with its shape and strides, also for a strided slice, and an
    owner allocated inside compiled code outlives its views up to keep_alive."""
    from numba import njit

    from slidercrank_env import _jit

    @njit
    def fill_through_view(a):
        v = _jit.unmanaged(a)
        for i in range(v.shape[0]):
            for j in range(v.shape[1]):
                v[i, j] = 10.0 * i + j
        return v.strides[0], v.strides[1]

    @njit
    def sum_of_scratch(n):
        owner = np.empty(n)
        v = _jit.unmanaged(owner)
        for i in range(n):
            v[i] = i
        s = 0.0
        for i in range(n):
            s += v[i]
        _jit.keep_alive(owner)
        return s

    base = np.zeros((6, 5))
    strided = base[::2, 1:4]
    assert fill_through_view(strided) == strided.strides
    expected = 10.0 * np.arange(3)[:, None] + np.arange(3)[None, :]
    assert np.array_equal(strided, expected)
    assert np.count_nonzero(base) == np.count_nonzero(expected)  # nothing written outside the view
    assert sum_of_scratch(1000) == 999 * 1000 / 2


# ----- the public state derivative and the sub-step rule --------------------------------
@pytest.mark.parametrize("prescribed", [False, True])
def test_dynamics_is_the_models_state_derivative(prescribed):
    """dynamics(t, x, u, params) = [x_dot, accelerations] for one state and a batch, from
    params or a model; with the speed prescribed theta_dd = 0 and the q rows are the
    prescribed-speed accelerations."""
    p = SliderCrankParams.paper(n_modes=2)
    model = SliderCrankModel(p)
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-1, 1, (4, 3)) * [3, 1e-3, 1e-3], rng.uniform(-1, 1, (4, 3)) * [6, 1e-2, 1e-2]],
                       axis=1)
    u = rng.uniform(-1, 1, (4, 2)) * [1.0, 1000.0]
    dx = dynamics(0.0, x, u, p, prescribed)
    assert dx.shape == x.shape
    np.testing.assert_array_equal(dx[:, :3], x[:, 3:])
    if prescribed:
        q_dd, _ = model.prescribed_speed_accelerations(x[:, :3], x[:, 3:], u[:, 1])
        np.testing.assert_array_equal(dx[:, 3], 0.0)
        np.testing.assert_array_equal(dx[:, 4:], q_dd)
    else:
        np.testing.assert_array_equal(dx[:, 3:], model.accelerations(x[:, :3], x[:, 3:], u[:, 0], u[:, 1]))
    np.testing.assert_array_equal(dynamics(1.0, x[1], u[1], model, prescribed), dx[1])


def test_dynamics_rejects_bad_shapes_and_params():
    p = SliderCrankParams.paper()
    with pytest.raises(ValueError, match="x must have shape"):
        dynamics(0.0, np.zeros(3), [0.0, 0.0], p)
    with pytest.raises(ValueError, match="u must have shape"):
        dynamics(0.0, np.zeros(4), [0.0], p)
    with pytest.raises(ValueError, match="params"):
        dynamics(0.0, np.zeros(4), [0.0, 0.0], {"n_modes": 1})


def test_substeps_is_one_rule_for_stiffness_and_crank_speed():
    model = SliderCrankModel(SliderCrankParams.paper(n_modes=3))
    assert substeps(model, 0.01) == 5  # omega_3 h <= 0.3 (docs/model.md §8.2)
    assert substeps(model, 0.01, crank_speed=0.0) == 5
    assert substeps(model, 0.01, crank_speed=200.0) == 14  # 200 rad/s x 10 ms / 0.15 rad
    assert substeps(model, 0.01, crank_speed=-200.0) == 14
    with pytest.raises(ValueError, match="dt"):
        substeps(model, 0.0)
