"""The equations of motion against an independent sympy derivation from the Lagrangian.

Built here from docs/model.md §2-5 only (nothing from the project's kernels): R(x, t) = A + x e1
+ w e2, e1 = (cos psi, -sin psi), e2 = (sin psi, cos psi), sin psi = lambda sin theta,
w = sum_i sin(i pi x / l) q_i, and

    T = 1/2 I_c theta_dot^2 + 1/2 rho_A int_0^l |R_dot|^2 dx + 1/2 m_s x_B_dot^2,
    U = 1/2 EI int_0^l w''^2 dx + g (m_c r_c sin theta + rho_A int_0^l R_y dx),

M = d^2 T / d xi_dot^2 and h = (d/dt dT/dxi_dot at xi_dd = 0) - dT/dxi + dU/dxi.

The x-integrals are done once, term by term: R_dot is affine in x and in the mode shapes
phi_i(x), R_dot = a0 + a1 x + sum_i b_i phi_i, so int |R_dot|^2 needs only the integrals of
1, x, x^2, phi_i, x phi_i and phi_i phi_j, which sympy computes exactly.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

sp = pytest.importorskip("sympy")

from slidercrank_env.physics import SliderCrankModel, SliderCrankParams  # noqa: E402

PARAM_NAMES = ("r", "l", "rho_A", "m_s", "I_c", "EI", "g", "mcrc")


def _x_integrals(n, x, l):
    """Exact integrals over [0, l] of the monomials of an affine-in-(x, phi) form, squared."""
    phi = [sp.sin((i + 1) * sp.pi * x / l) for i in range(n)]
    I = lambda f: sp.integrate(f, (x, 0, l))  # noqa: E731
    return {
        "1": l, "x": I(x), "xx": I(x**2),
        "phi": [I(f) for f in phi], "xphi": [I(x * f) for f in phi],
        "phiphi": [[I(fi * fj) for fj in phi] for fi in phi],
    }


def _integral_of_square(v, X, Ps, ints):
    """int_0^l v.v dx for a vector v affine in the placeholders X (= x) and P_i (= phi_i(x))."""
    zero = {X: 0, **{P: 0 for P in Ps}}
    a0 = [c.subs(zero) for c in v]
    a1 = [sp.diff(c, X) for c in v]
    b = [[sp.diff(c, P) for c in v] for P in Ps]
    for c in v:                                   # affine: no second derivatives anywhere
        assert all(sp.diff(c, s1, s2) == 0 for s1 in (X, *Ps) for s2 in (X, *Ps))
    dot = lambda u, w: sum(ui * wi for ui, wi in zip(u, w))  # noqa: E731
    n = len(Ps)
    out = dot(a0, a0) * ints["1"] + 2 * dot(a0, a1) * ints["x"] + dot(a1, a1) * ints["xx"]
    for i in range(n):
        out += 2 * dot(a0, b[i]) * ints["phi"][i] + 2 * dot(a1, b[i]) * ints["xphi"][i]
        for j in range(n):
            out += dot(b[i], b[j]) * ints["phiphi"][i][j]
    return out


def _integral_of_affine(c, X, Ps, ints):
    zero = {X: 0, **{P: 0 for P in Ps}}
    out = c.subs(zero) * ints["1"] + sp.diff(c, X) * ints["x"]
    return out + sum(sp.diff(c, P) * ints["phi"][i] for i, P in enumerate(Ps))


@functools.cache
def derive(n: int, axial: bool):
    """Lambdified M(args), h(args), E(args) with args = (theta, q.., theta_dot, q_dot.., params..)."""
    r, l, rhoA, ms, Ic, EI, g, mcrc = sp.symbols(PARAM_NAMES, positive=True)
    th, thd = sp.symbols("theta theta_dot", real=True)
    q = sp.symbols(f"q1:{n + 1}", real=True)
    qd = sp.symbols(f"qd1:{n + 1}", real=True)
    x, X = sp.symbols("x X", real=True)
    Ps = sp.symbols(f"P1:{n + 1}", real=True)
    coords, vels = (th, *q), (thd, *qd)
    ints = _x_integrals(n, x, l)

    S = r / l * sp.sin(th)
    C = sp.sqrt(1 - S**2)
    e1 = sp.Matrix([C, -S])
    e2 = sp.Matrix([S, C])
    w = sum(P * qi for P, qi in zip(Ps, q))
    R = sp.Matrix([r * sp.cos(th), r * sp.sin(th)]) + X * e1 + w * e2
    R_dot = sum((sp.diff(R, c) * v for c, v in zip(coords, vels)), sp.zeros(2, 1))

    if axial:
        u = sp.Rational(1, 2) * sum(
            q[i] * q[j] * sp.integrate(sp.diff(sp.sin((i + 1) * sp.pi * x / l), x)
                                       * sp.diff(sp.sin((j + 1) * sp.pi * x / l), x), (x, 0, l))
            for i in range(n) for j in range(n))
        eps, U_ = sp.symbols("epsilon U_", positive=True)
        xb_exact = r * sp.cos(th) + sp.sqrt((l - eps * U_) ** 2 - (r * sp.sin(th)) ** 2)
        xb = sp.series(xb_exact, eps, 0, 2).removeO().subs({eps: 1, U_: u})
    else:
        xb = r * sp.cos(th) + l * C
    xb_dot = sum(sp.diff(xb, c) * v for c, v in zip(coords, vels))

    T = (Ic * thd**2 / 2 + rhoA / 2 * _integral_of_square(list(R_dot), X, Ps, ints)
         + ms / 2 * xb_dot**2)
    w_xx = sum(-((i + 1) * sp.pi / l) ** 2 * Ps[i] * q[i] for i in range(n))
    strain = EI / 2 * _integral_of_square([w_xx], X, Ps, ints)
    U = strain + g * (mcrc * sp.sin(th) + rhoA * _integral_of_affine(R[1], X, Ps, ints))

    N = n + 1
    dT_dv = [sp.diff(T, v) for v in vels]
    M = sp.Matrix(N, N, lambda i, j: sp.diff(dT_dv[i], vels[j]))
    h = [sum(sp.diff(dT_dv[j], c) * v for c, v in zip(coords, vels)) - sp.diff(T, coords[j])
         + sp.diff(U, coords[j]) for j in range(N)]
    args = (*coords, *vels, r, l, rhoA, ms, Ic, EI, g, mcrc)
    return (sp.lambdify(args, M, "numpy", cse=True), sp.lambdify(args, h, "numpy", cse=True),
            sp.lambdify(args, T + U, "numpy", cse=True))


def _param_values(p):
    return (p.r, p.l, p.rho_A, p.m_s, p.I_c, p.EI, p.g, p.m_c * p.r_c)


def _compare(n, axial, g, seed):
    p = SliderCrankParams.paper(n_modes=n, axial_load=axial, g=g)
    model = SliderCrankModel(p)
    M_fn, h_fn, E_fn = derive(n, axial)
    rng = np.random.default_rng(seed)
    for _ in range(6):
        xi = np.concatenate([[rng.uniform(-np.pi, np.pi)], rng.uniform(-0.03, 0.03, n)])
        xd = np.concatenate([[rng.uniform(-10, 10)], rng.uniform(-1, 1, n)])
        args = (*xi, *xd, *_param_values(p))
        M_sym = np.array(M_fn(*args), dtype=float)
        h_sym = np.array(h_fn(*args), dtype=float).ravel()
        np.testing.assert_allclose(model.mass_matrix(xi), M_sym, rtol=1e-10, atol=1e-13 * np.abs(M_sym).max())
        np.testing.assert_allclose(model.bias_forces(xi, xd), h_sym, rtol=1e-10, atol=1e-13 * np.abs(h_sym).max())
        assert model.energy(xi, xd) == pytest.approx(float(E_fn(*args)), rel=1e-10, abs=1e-13)


@pytest.mark.parametrize("g", [0.0, 9.81], ids=["g0", "g9.81"])
@pytest.mark.parametrize("n", [2, 3])
def test_paper_model_matches_sympy(n, g):
    _compare(n, False, g, seed=10 * n + int(g))


@pytest.mark.parametrize("g", [0.0, 9.81], ids=["g0", "g9.81"])
def test_axial_load_model_matches_sympy(g):
    """Axial load (docs/model.md §7 as implemented): the chord shortening u = 1/2 int w'^2 enters
    only the slider position, x_B = r cos theta + (l - u) cos psi_u with
    sin psi_u = r sin theta / (l - u), expanded to first order in u (second order in q)."""
    _compare(2, True, g, seed=50 + int(g))


def test_sympy_reference_detects_a_wrong_parameter():
    """The comparison is sharp: a 1e-6 change of the slider mass is seen."""
    p = SliderCrankParams.paper(n_modes=2)
    model = SliderCrankModel(p)
    M_fn, _, _ = derive(2, False)
    xi, xd = np.array([0.7, 0.01, -0.02]), np.zeros(3)
    values = list(_param_values(p))
    values[3] *= 1 + 1e-6
    M_sym = np.array(M_fn(*xi, *xd, *values), dtype=float)
    assert not np.allclose(model.mass_matrix(xi), M_sym, rtol=1e-10, atol=1e-13 * np.abs(M_sym).max())
