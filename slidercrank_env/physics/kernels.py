"""Compiled equations of motion: the single source of the slider-crank dynamics.

Everything here is a pure function of (state, input, packed parameters) compiled by numba;
every public entry point takes a leading batch axis, and scalar use is a batch of one.
Derivation (MODEL.md §1-4, written out in docs/model.md): with e1 = (cos psi, -sin psi),
e2 = (sin psi, cos psi) and psi' = p theta_dot, the rod velocity is

    R_dot = A_dot + w psi_dot e1 + (w_dot - x psi_dot) e2,

so the rod's kinetic energy is a quadratic form in (theta_dot, q_dot) whose x-integrals
reduce to a_i = int phi_i, b_i = int x phi_i and int phi_i phi_j = l/2 delta_ij. The slider is
a point mass at x_B(theta, q); its contribution is m_s X X^T to M and m_s X (xi_dot^T H xi_dot)
to h, X and H being the gradient and Hessian of x_B.

Packed parameters: ``ps`` (scalars, see ``PS_*``) and ``pm`` (one row per mode, ``PM_*``),
built by :func:`slidercrank_env.physics.model.pack`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

PS_R, PS_L, PS_LAM, PS_RHOA, PS_MS, PS_IC, PS_MMODE, PS_G, PS_MCRC, PS_CTH, PS_AXIAL = range(11)
PS_SIZE = 11
PM_A, PM_B, PM_OMEGA, PM_ZETA, PM_GAIN, PM_KAPPA, PM_MID = range(7)
PM_SIZE = 7

JIT = dict(cache=True, error_model="numpy", nogil=True)
INLINE = dict(JIT, inline="always")


@njit(**INLINE)
def mass_and_bias(cth, sth, q, thd, qd, ps, pm, M, h):
    """Fill M (N x N) and h (N) of M xi_dd + h = Q at one state (h includes stiffness and gravity)."""
    n = pm.shape[0]
    r = ps[PS_R]
    l = ps[PS_L]
    lam = ps[PS_LAM]
    rhoA = ps[PS_RHOA]
    m = ps[PS_MMODE]
    S = lam * sth
    C = np.sqrt(1.0 - S * S)
    D = 1.0 / C
    p = lam * cth * D
    dp = -lam * (1.0 - lam * lam) * sth * D * D * D
    s = sth * C + cth * S
    c = cth * C - sth * S
    A1 = 0.0
    A1d = 0.0
    Q2 = 0.0
    Q2d = 0.0
    u = 0.0
    for i in range(n):
        A1 += pm[i, PM_A] * q[i]
        A1d += pm[i, PM_A] * qd[i]
        Q2 += q[i] * q[i]
        Q2d += q[i] * qd[i]
        u += pm[i, PM_KAPPA] * q[i] * q[i]
    axial = ps[PS_AXIAL] != 0.0
    if not axial:
        u = 0.0

    # rod
    l2 = l * l
    l3 = l2 * l
    Mtt = ps[PS_IC] + rhoA * (r * r * l + p * p * l3 / 3.0 - r * c * p * l2
                              + 0.5 * p * p * l * Q2 - 2.0 * p * r * s * A1)
    dMtt = rhoA * (2.0 * p * dp * l3 / 3.0 - r * l2 * (c * dp - s * (1.0 + p) * p)
                   + p * dp * l * Q2 - 2.0 * r * A1 * (dp * s + p * c * (1.0 + p)))
    thd2 = thd * thd
    ht = 0.5 * dMtt * thd2 + thd * rhoA * (p * p * l * Q2d - 2.0 * p * r * s * A1d)
    for i in range(n):
        a = pm[i, PM_A]
        b = pm[i, PM_B]
        M[0, i + 1] = rhoA * (r * c * a - p * b)
        dMti = rhoA * (-r * s * (1.0 + p) * a - dp * b)
        dMtt_dqi = rhoA * (p * p * l * q[i] - 2.0 * p * r * s * a)
        h[i + 1] = (dMti - 0.5 * dMtt_dqi) * thd2 + m * pm[i, PM_OMEGA] ** 2 * q[i]
        for j in range(n):
            M[i + 1, j + 1] = m if i == j else 0.0

    # slider at x_B = r cos(theta) + l C - u / C
    dD = lam * lam * sth * cth * D * D * D
    ddD = lam * lam * (cth * cth - sth * sth) * D * D * D + 3.0 * lam * lam * sth * cth * D * D * dD
    Xt = -r * s * D - u * dD
    Htt = -r * (c * (1.0 + p) * D + s * dD) - u * ddD
    gam = Htt * thd2
    ms = ps[PS_MS]
    if axial:
        for i in range(n):
            k2 = 2.0 * pm[i, PM_KAPPA]
            gam += -2.0 * thd * k2 * q[i] * dD * qd[i] - k2 * D * qd[i] * qd[i]
    Mtt += ms * Xt * Xt
    ht += ms * Xt * gam
    if axial:
        for i in range(n):
            Xi = -2.0 * pm[i, PM_KAPPA] * q[i] * D
            M[0, i + 1] += ms * Xt * Xi
            h[i + 1] += ms * Xi * gam
            for j in range(n):
                M[i + 1, j + 1] += ms * Xi * (-2.0 * pm[j, PM_KAPPA] * q[j] * D)

    # gravity: U_g = g [m_c r_c sin(theta) + rho_A (r l sin(theta) / 2 + C A1)]
    g = ps[PS_G]
    if g != 0.0:
        dC = -lam * sth * p
        ht += g * (ps[PS_MCRC] * cth + rhoA * (0.5 * r * l * cth + dC * A1))
        for i in range(n):
            h[i + 1] += g * rhoA * C * pm[i, PM_A]

    M[0, 0] = Mtt
    h[0] = ht
    for i in range(n):
        M[i + 1, 0] = M[0, i + 1]


@njit(**INLINE)
def generalized_forces(thd, qd, tau, volt, ps, pm, Q):
    """Q = [tau - c_theta theta_dot, gain_i V - 2 zeta_i omega_i m q_dot_i]."""
    m = ps[PS_MMODE]
    Q[0] = tau - ps[PS_CTH] * thd
    for i in range(pm.shape[0]):
        Q[i + 1] = pm[i, PM_GAIN] * volt - 2.0 * pm[i, PM_ZETA] * pm[i, PM_OMEGA] * m * qd[i]


@njit(**INLINE)
def cholesky_solve(M, b, first, x):
    """Solve M[first:, first:] x[first:] = b[first:] in place (M is overwritten)."""
    N = M.shape[0]
    for j in range(first, N):
        d = M[j, j]
        for k in range(first, j):
            d -= M[j, k] * M[j, k]
        d = np.sqrt(d)
        M[j, j] = d
        for i in range(j + 1, N):
            v = M[i, j]
            for k in range(first, j):
                v -= M[i, k] * M[j, k]
            M[i, j] = v / d
    for i in range(first, N):
        v = b[i]
        for k in range(first, i):
            v -= M[i, k] * x[k]
        x[i] = v / M[i, i]
    for i in range(N - 1, first - 1, -1):
        v = x[i]
        for k in range(i + 1, N):
            v -= M[k, i] * x[k]
        x[i] = v / M[i, i]


@njit(**INLINE)
def arrow_solve(M, f, prescribed, acc):
    """Solve M acc = f for M = [[a, b^T], [b, m I]] (the model without axial load) in O(n)."""
    N = M.shape[0]
    m = M[1, 1]
    if prescribed:
        acc[0] = 0.0
    else:
        num = f[0]
        den = M[0, 0]
        for i in range(1, N):
            num -= M[0, i] * f[i] / m
            den -= M[0, i] * M[0, i] / m
        acc[0] = num / den
    for i in range(1, N):
        acc[i] = (f[i] - M[0, i] * acc[0]) / m


@njit(**INLINE)
def accelerations_one(cth, sth, q, thd, qd, tau, volt, prescribed, ps, pm, M, h, Q, acc):
    """xi_dd at one state. With ``prescribed`` the crank speed is imposed (theta_dd = 0),
    only the q rows are solved, and acc[0] returns the torque that imposes the speed."""
    mass_and_bias(cth, sth, q, thd, qd, ps, pm, M, h)
    generalized_forces(thd, qd, tau, volt, ps, pm, Q)
    N = M.shape[0]
    for i in range(N):
        Q[i] -= h[i]
    if ps[PS_AXIAL] == 0.0:
        arrow_solve(M, Q, prescribed, acc)
    else:
        cholesky_solve(M, Q, 1 if prescribed else 0, acc)  # touches rows/columns >= first only
    if prescribed:
        torque = h[0] + ps[PS_CTH] * thd
        for i in range(1, N):
            torque += M[0, i] * acc[i]
        acc[0] = torque


@njit(**INLINE)
def _stage(Y, cs, n, tau, volt, prescribed, ps, pm, M, h, Q, acc, dY, dcs):
    """Time derivative of the augmented state (theta, q, theta_dot, q_dot, cos, sin)."""
    N = n + 1
    thd = Y[N]
    accelerations_one(cs[0], cs[1], Y[1:N], thd, Y[N + 1:], tau, volt, prescribed, ps, pm, M, h, Q, acc)
    for i in range(N):
        dY[i] = Y[N + i]
    dY[N] = 0.0 if prescribed else acc[0]
    for i in range(1, N):
        dY[N + i] = acc[i]
    dcs[0] = -cs[1] * thd
    dcs[1] = cs[0] * thd


@njit(**JIT)
def rk4_steps(Y, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out):
    """Advance every column of Y (2N, B) = [theta, q, theta_dot, q_dot] by ``dt``
    with ``n_sub`` classic RK4 sub-steps, inputs held (zero-order hold) over ``dt``.

    cos/sin(theta) ride along as extra states within the control period (no trig in the
    stages) and are re-anchored to theta at its start. ``torque_out`` receives the motor
    torque: ``tau`` itself, or in prescribed mode the mean torque that imposed the speed."""
    W, B = Y.shape
    N = W // 2
    n = N - 1
    h_sub = dt / n_sub
    M = np.empty((N, N))
    hb = np.empty(N)
    Q = np.empty(N)
    acc = np.empty(N)
    k = np.empty((4, W))
    kc = np.empty((4, 2))
    Yt = np.empty(W)
    ct = np.empty(2)
    cs = np.empty(2)
    weights = np.array([1.0, 2.0, 2.0, 1.0])
    for b in range(B):
        y = Y[:, b]
        cs[0] = np.cos(y[0])
        cs[1] = np.sin(y[0])
        tq = 0.0
        for _ in range(n_sub):
            for st in range(4):
                if st == 0:
                    for j in range(W):
                        Yt[j] = y[j]
                    ct[0] = cs[0]
                    ct[1] = cs[1]
                else:
                    f = h_sub if st == 3 else 0.5 * h_sub
                    for j in range(W):
                        Yt[j] = y[j] + f * k[st - 1, j]
                    ct[0] = cs[0] + f * kc[st - 1, 0]
                    ct[1] = cs[1] + f * kc[st - 1, 1]
                _stage(Yt, ct, n, tau[b], volt[b], prescribed, ps, pm, M, hb, Q, acc, k[st], kc[st])
                if prescribed:
                    tq += weights[st] * acc[0]
            for j in range(W):
                y[j] += h_sub / 6.0 * (k[0, j] + 2.0 * k[1, j] + 2.0 * k[2, j] + k[3, j])
            cs[0] += h_sub / 6.0 * (kc[0, 0] + 2.0 * kc[1, 0] + 2.0 * kc[2, 0] + kc[3, 0])
            cs[1] += h_sub / 6.0 * (kc[0, 1] + 2.0 * kc[1, 1] + 2.0 * kc[2, 1] + kc[3, 1])
        torque_out[b] = tq / (6.0 * n_sub) if prescribed else tau[b]


@njit(**JIT)
def batch_terms(xi, xi_dot, ps, pm, M_out, h_out):
    """M and h for a batch of configurations xi (B, N) and velocities (B, N)."""
    N = xi.shape[1]
    for b in range(xi.shape[0]):
        mass_and_bias(np.cos(xi[b, 0]), np.sin(xi[b, 0]), xi[b, 1:], xi_dot[b, 0], xi_dot[b, 1:],
                      ps, pm, M_out[b], h_out[b])


@njit(**JIT)
def batch_accelerations(xi, xi_dot, tau, volt, prescribed, ps, pm, out):
    N = xi.shape[1]
    M = np.empty((N, N))
    h = np.empty(N)
    Q = np.empty(N)
    for b in range(xi.shape[0]):
        accelerations_one(np.cos(xi[b, 0]), np.sin(xi[b, 0]), xi[b, 1:], xi_dot[b, 0], xi_dot[b, 1:],
                          tau[b], volt[b], prescribed, ps, pm, M, h, Q, out[b])


@njit(**JIT)
def batch_energy(xi, xi_dot, ps, pm, out):
    """Total mechanical energy T + U_strain + U_gravity for a batch."""
    N = xi.shape[1]
    M = np.empty((N, N))
    h = np.empty(N)
    zero = np.zeros(N - 1)
    for b in range(xi.shape[0]):
        cth = np.cos(xi[b, 0])
        sth = np.sin(xi[b, 0])
        q = xi[b, 1:]
        mass_and_bias(cth, sth, q, 0.0, zero, ps, pm, M, h)
        kin = 0.0
        for i in range(N):
            for j in range(N):
                kin += 0.5 * xi_dot[b, i] * M[i, j] * xi_dot[b, j]
        pot = 0.0
        A1 = 0.0
        for i in range(N - 1):
            pot += 0.5 * ps[PS_MMODE] * pm[i, PM_OMEGA] ** 2 * q[i] * q[i]
            A1 += pm[i, PM_A] * q[i]
        lam = ps[PS_LAM]
        C = np.sqrt(1.0 - lam * lam * sth * sth)
        pot += ps[PS_G] * (ps[PS_MCRC] * sth + ps[PS_RHOA] * (0.5 * ps[PS_R] * ps[PS_L] * sth + C * A1))
        out[b] = kin + pot
