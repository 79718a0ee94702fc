"""Compiled equations of motion: the single source of the slider-crank dynamics.

Everything here is a pure function of (state, input, packed parameters) compiled by numba
and laid out state-major: a batch of B states is an array (2N, B), so every inner loop runs
over the batch with a branch-free scalar body that LLVM vectorizes (a single env is B = 1).

Derivation (docs/model.md §2-5): with e1 = (cos psi, -sin psi),
e2 = (sin psi, cos psi) and psi_dot = p theta_dot, the rod velocity is

    R_dot = A_dot + w psi_dot e1 + (w_dot - x psi_dot) e2,

so the rod's kinetic energy is a quadratic form in (theta_dot, q_dot) whose x-integrals
reduce to a_i = int phi_i, b_i = int x phi_i and int phi_i phi_j = l/2 delta_ij. The slider is
a point mass at x_B(theta, q); it adds m_s X X^T to M and m_s X (xi_dot^T H xi_dot) to h,
X and H being the gradient and Hessian of x_B.

Packed parameters: ``ps`` (scalars, ``PS_*``) and ``pm`` (one row per mode, ``PM_*``), built
by :func:`slidercrank_env.physics.model.pack`, shared by the batch; or one set per column,
``ps`` (``PS_SIZE``, B) and ``pm`` (n, ``PM_SIZE``, B), read through :func:`par` and
:func:`mode_par` (numba compiles each form for itself).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.extending import overload

from .._jit import INLINE, JIT, STACK_BYTES, any_layout, keep_alive, stack_empty, unmanaged

PS_R, PS_L, PS_LAM, PS_RHOA, PS_MS, PS_IC, PS_MMODE, PS_G, PS_MCRC, PS_CTH, PS_AXIAL = range(11)
PS_SIZE = 11
PM_A, PM_B, PM_OMEGA, PM_ZETA, PM_GAIN, PM_KAPPA, PM_MID = range(7)
PM_SIZE = 7

BLOCK = 256  # columns per pass: keeps the stage temporaries in L1/L2

# Rows of the per-stage scratch array T, in docs/model.md's symbols (§2, §5):
#   T_C    C = cos(psi) = sqrt(1 - lam^2 sin^2 theta)     T_D    1/C
#   T_P    p = d psi / d theta = lam cos(theta) / C        T_DP   p' = dp/d theta
#   T_S    s = sin(theta + psi)                             T_CC   c = cos(theta + psi)
#   T_DD   (1/C)' = d(1/C)/d theta                          T_DDD  (1/C)''
#   T_A1   A = sum_i a_i q_i                                T_A1D  sum_i a_i q_dot_i
#   T_Q2   Q = sum_i q_i^2                                  T_Q2D  sum_i q_i q_dot_i
#   T_U    u(l) = sum_i kappa_i q_i^2 (axial load, §7)      T_XT   X_theta = d x_B / d theta
#   T_GAM  q_dot^T H q_dot (the slider's Hessian term, §5.4)
#   T_DEN, T_NUM: the Schur complement of the arrow solve (§5.7)
(T_C, T_D, T_P, T_DP, T_S, T_CC, T_DD, T_DDD, T_A1, T_A1D, T_Q2, T_Q2D, T_U, T_XT, T_GAM,
 T_DEN, T_NUM) = range(17)
T_SIZE = 17


def par(ps, k, b):
    """Scalar parameter k of batch column b: ``ps[k]`` when the batch shares one parameter
    set (``ps`` 1-D, ``PS_SIZE``), ``ps[k, b]`` with one set per column (2-D, ``PS_SIZE`` x B).
    Compiled, the choice is made by the array's type, so the shared case keeps its code."""
    return ps[k] if ps.ndim == 1 else ps[k, b]


def mode_par(pm, i, k, b):
    """Mode-i parameter k of column b: ``pm[i, k]`` (shared, n x ``PM_SIZE``) or ``pm[i, k, b]``
    (per column, n x ``PM_SIZE`` x B)."""
    return pm[i, k] if pm.ndim == 2 else pm[i, k, b]


def ps_columns(ps, b0, b1):
    """The scalar parameters of columns b0 <= b < b1: ``ps`` if shared, else ``ps[:, b0:b1]``."""
    return ps if ps.ndim == 1 else ps[:, b0:b1]


def pm_columns(pm, b0, b1):
    """The mode parameters of columns b0 <= b < b1: ``pm`` if shared, else ``pm[:, :, b0:b1]``."""
    return pm if pm.ndim == 2 else pm[:, :, b0:b1]


@overload(par, inline="always")
def _par_impl(ps, k, b):
    if ps.ndim == 1:
        return lambda ps, k, b: ps[k]
    return lambda ps, k, b: ps[k, b]


@overload(mode_par, inline="always")
def _mode_par_impl(pm, i, k, b):
    if pm.ndim == 2:
        return lambda pm, i, k, b: pm[i, k]
    return lambda pm, i, k, b: pm[i, k, b]


@overload(ps_columns, inline="always")
def _ps_columns_impl(ps, b0, b1):
    if ps.ndim == 1:
        return lambda ps, b0, b1: ps
    return lambda ps, b0, b1: ps[:, b0:b1]


@overload(pm_columns, inline="always")
def _pm_columns_impl(pm, b0, b1):
    if pm.ndim == 2:
        return lambda pm, b0, b1: pm
    return lambda pm, b0, b1: pm[:, :, b0:b1]


@njit(**INLINE)
def crank_rod_geometry(cth, sth, ps, T):
    """The crank-rod geometry of docs/model.md §2 and §5.4 into T, per column: C = cos(psi),
    1/C, p = d psi / d theta, p', s = sin(theta + psi), c = cos(theta + psi), (1/C)', (1/C)''."""
    for b in range(T.shape[1]):
        lam = par(ps, PS_LAM, b)
        lam2 = lam * lam
        S = lam * sth[b]
        C = np.sqrt(1.0 - S * S)
        D = 1.0 / C
        T[T_C, b] = C
        T[T_D, b] = D
        T[T_P, b] = lam * cth[b] * D
        T[T_DP, b] = -lam * (1.0 - lam2) * sth[b] * D * D * D
        T[T_S, b] = sth[b] * C + cth[b] * S
        T[T_CC, b] = cth[b] * C - sth[b] * S
        dD = lam2 * sth[b] * cth[b] * D * D * D
        T[T_DD, b] = dD
        T[T_DDD, b] = lam2 * (cth[b] * cth[b] - sth[b] * sth[b]) * D * D * D + 3.0 * lam2 * sth[b] * cth[b] * D * D * dD


@njit(**INLINE)
def modal_sums(Y, pm, axial, T):
    """The modal sums into T (docs/model.md §5.1, §7.1): A = sum_i a_i q_i, its rate
    sum_i a_i q_dot_i, Q = sum_i q_i^2, sum_i q_i q_dot_i, and the chord shortening
    u = sum_i kappa_i q_i^2 (0 without the axial-load option)."""
    n = pm.shape[0]
    N = n + 1
    B = Y.shape[1]
    for b in range(B):
        T[T_A1, b] = 0.0
        T[T_A1D, b] = 0.0
        T[T_Q2, b] = 0.0
        T[T_Q2D, b] = 0.0
        T[T_U, b] = 0.0
    for i in range(n):
        for b in range(B):
            a = mode_par(pm, i, PM_A, b)
            kap = mode_par(pm, i, PM_KAPPA, b) if axial else 0.0
            qi = Y[1 + i, b]
            qdi = Y[N + 1 + i, b]
            T[T_A1, b] += a * qi
            T[T_A1D, b] += a * qdi
            T[T_Q2, b] += qi * qi
            T[T_Q2D, b] += qi * qdi
            T[T_U, b] += kap * qi * qi


@njit(**INLINE)
def crank_row(cth, sth, Y, ps, T, M, h):
    """M_theta_theta (rod §5.2 + slider m_s X_theta^2, §5.4) and h_theta's rod and gravity
    terms (§5.3, §5.5); leaves X_theta and the crank part H_theta_theta theta_dot^2 of
    xi_dot^T H xi_dot in T, with x_B = r cos(theta) + l C - u / C (§7.1)."""
    N = Y.shape[0] // 2
    for b in range(Y.shape[1]):
        r = par(ps, PS_R, b)
        l = par(ps, PS_L, b)
        rhoA = par(ps, PS_RHOA, b)
        l2 = l * l
        l3 = l2 * l
        p = T[T_P, b]
        dp = T[T_DP, b]
        s = T[T_S, b]
        c = T[T_CC, b]
        D = T[T_D, b]
        dD = T[T_DD, b]
        u = T[T_U, b]
        thd = Y[N, b]
        thd2 = thd * thd
        A1 = T[T_A1, b]
        Q2 = T[T_Q2, b]
        Mtt = par(ps, PS_IC, b) + rhoA * (r * r * l + p * p * l3 / 3.0 - r * c * p * l2
                                          + 0.5 * p * p * l * Q2 - 2.0 * p * r * s * A1)
        dMtt = rhoA * (2.0 * p * dp * l3 / 3.0 - r * l2 * (c * dp - s * (1.0 + p) * p)
                       + p * dp * l * Q2 - 2.0 * r * A1 * (dp * s + p * c * (1.0 + p)))
        ht = 0.5 * dMtt * thd2 + thd * rhoA * (p * p * l * T[T_Q2D, b] - 2.0 * p * r * s * T[T_A1D, b])
        Xt = -r * s * D - u * dD
        T[T_XT, b] = Xt
        T[T_GAM, b] = (-r * (c * (1.0 + p) * D + s * dD) - u * T[T_DDD, b]) * thd2
        M[0, 0, b] = Mtt + par(ps, PS_MS, b) * Xt * Xt
        # gravity: U_g = g [m_c r_c sin(theta) + rho_A (r l sin(theta) / 2 + C A1)]
        h[0, b] = ht + par(ps, PS_G, b) * (par(ps, PS_MCRC, b) * cth[b]
                                           + rhoA * (0.5 * r * l * cth[b] - par(ps, PS_LAM, b) * sth[b] * p * A1))


@njit(**INLINE)
def slider_crank_force(Y, ps, pm, axial, T, h):
    """Completes xi_dot^T H xi_dot with the axial-load terms H_theta_i, H_ij (§7.1) and adds
    the slider's m_s X_theta (xi_dot^T H xi_dot) to h_theta (§5.4)."""
    n = pm.shape[0]
    N = n + 1
    B = Y.shape[1]
    if axial:
        for i in range(n):
            for b in range(B):
                k2 = 2.0 * mode_par(pm, i, PM_KAPPA, b)
                qdi = Y[N + 1 + i, b]
                T[T_GAM, b] -= 2.0 * Y[N, b] * k2 * Y[1 + i, b] * T[T_DD, b] * qdi + k2 * T[T_D, b] * qdi * qdi
    for b in range(B):
        h[0, b] += par(ps, PS_MS, b) * T[T_XT, b] * T[T_GAM, b]


@njit(**INLINE)
def mode_rows(Y, ps, pm, T, M, h):
    """The mode rows without the slider: M_theta_i = rho_A (r c a_i - p b_i), M_ij = m delta_ij
    (§5.2) and h_i = (d_theta M_theta_i - d_qi M_theta_theta / 2) theta_dot^2 + m omega_i^2 q_i
    + g rho_A C a_i (§5.3, §5.5)."""
    n = pm.shape[0]
    N = n + 1
    B = Y.shape[1]
    for i in range(n):
        for b in range(B):
            r = par(ps, PS_R, b)
            l = par(ps, PS_L, b)
            rhoA = par(ps, PS_RHOA, b)
            a = mode_par(pm, i, PM_A, b)
            bb = mode_par(pm, i, PM_B, b)
            omega = mode_par(pm, i, PM_OMEGA, b)
            stiff = par(ps, PS_MMODE, b) * omega * omega
            p = T[T_P, b]
            s = T[T_S, b]
            thd = Y[N, b]
            qi = Y[1 + i, b]
            M0i = rhoA * (r * T[T_CC, b] * a - p * bb)
            dMti = rhoA * (-r * s * (1.0 + p) * a - T[T_DP, b] * bb)
            dMtt_dqi = rhoA * (p * p * l * qi - 2.0 * p * r * s * a)
            M[0, i + 1, b] = M0i
            M[i + 1, 0, b] = M0i
            h[i + 1, b] = (dMti - 0.5 * dMtt_dqi) * thd * thd + stiff * qi + par(ps, PS_G, b) * rhoA * T[T_C, b] * a
        for j in range(n):
            for b in range(B):
                M[i + 1, j + 1, b] = par(ps, PS_MMODE, b) if i == j else 0.0


@njit(**JIT)  # called, not inlined: only the axial-load model runs it (a shorter first compile)
def axial_slider_terms(Y, ps, pm, T, M, h):
    """The axial-load option's slider terms on the mode rows (§7.1), with X_i = -2 kappa_i q_i / C:
    M_theta_i += m_s X_theta X_i, M_ij += m_s X_i X_j, h_i += m_s X_i (xi_dot^T H xi_dot)."""
    n = pm.shape[0]
    B = Y.shape[1]
    for i in range(n):
        for b in range(B):
            ms = par(ps, PS_MS, b)
            k2i = 2.0 * mode_par(pm, i, PM_KAPPA, b)
            Xi = -k2i * Y[1 + i, b] * T[T_D, b]
            M[0, i + 1, b] += ms * T[T_XT, b] * Xi
            M[i + 1, 0, b] = M[0, i + 1, b]
            h[i + 1, b] += ms * Xi * T[T_GAM, b]
        for j in range(n):
            for b in range(B):
                k2i = 2.0 * mode_par(pm, i, PM_KAPPA, b)
                k2j = 2.0 * mode_par(pm, j, PM_KAPPA, b)
                M[i + 1, j + 1, b] += (par(ps, PS_MS, b) * k2i * k2j * Y[1 + i, b] * Y[1 + j, b]
                                       * T[T_D, b] * T[T_D, b])


@njit(**INLINE)
def mass_and_bias(cth, sth, Y, ps, pm, T, M, h):
    """Fill M (N, N, B) and h (N, B) of M xi_dd + h = Q (docs/model.md §5) for the states Y (2N, B).

    cos/sin(theta) come in as cth, sth (B,); h holds velocity terms, stiffness and gravity.
    Parameters shared by the batch or one set per column (:func:`par`, :func:`mode_par`);
    the axial-load switch is the same for every column."""
    axial = par(ps, PS_AXIAL, 0) != 0.0
    crank_rod_geometry(cth, sth, ps, T)
    modal_sums(Y, pm, axial, T)
    crank_row(cth, sth, Y, ps, T, M, h)
    slider_crank_force(Y, ps, pm, axial, T, h)
    mode_rows(Y, ps, pm, T, M, h)
    if axial:
        axial_slider_terms(Y, ps, pm, T, M, h)


@njit(**INLINE)
def net_forces(Y, tau, volt, ps, pm, h, F):
    """F = Q - h, with Q = [tau - c_theta theta_dot, gain_i V - 2 zeta_i omega_i m q_dot_i]."""
    n = pm.shape[0]
    N = n + 1
    for b in range(Y.shape[1]):
        F[0, b] = tau[b] - par(ps, PS_CTH, b) * Y[N, b] - h[0, b]
    for i in range(n):
        for b in range(Y.shape[1]):
            damp = 2.0 * mode_par(pm, i, PM_ZETA, b) * mode_par(pm, i, PM_OMEGA, b) * par(ps, PS_MMODE, b)
            F[i + 1, b] = mode_par(pm, i, PM_GAIN, b) * volt[b] - damp * Y[N + 1 + i, b] - h[i + 1, b]


@njit(**INLINE)
def arrow_solve(M, F, prescribed, T, acc):
    """Solve M acc = F for M = [[a, b^T], [b, m I]] (no axial load) by the Schur complement."""
    N = M.shape[0]
    B = M.shape[2]
    if prescribed:
        for b in range(B):
            acc[0, b] = 0.0
    else:
        for b in range(B):
            T[T_NUM, b] = F[0, b]
            T[T_DEN, b] = M[0, 0, b]
        for i in range(1, N):
            for b in range(B):
                w = M[0, i, b] / M[i, i, b]
                T[T_NUM, b] -= w * F[i, b]
                T[T_DEN, b] -= w * M[0, i, b]
        for b in range(B):
            acc[0, b] = T[T_NUM, b] / T[T_DEN, b]
    for i in range(1, N):
        for b in range(B):
            acc[i, b] = (F[i, b] - M[0, i, b] * acc[0, b]) / M[i, i, b]


@njit(**JIT)  # called, not inlined, as axial_slider_terms
def cholesky_solve(M, F, first, acc):
    """Solve M[first:, first:] acc[first:] = F[first:] per column (M's lower part is overwritten;
    rows/columns below ``first`` are left untouched)."""
    N = M.shape[0]
    B = M.shape[2]
    for j in range(first, N):
        for k in range(first, j):
            for b in range(B):
                M[j, j, b] -= M[j, k, b] * M[j, k, b]
        for b in range(B):
            M[j, j, b] = np.sqrt(M[j, j, b])
        for i in range(j + 1, N):
            for k in range(first, j):
                for b in range(B):
                    M[i, j, b] -= M[i, k, b] * M[j, k, b]
            for b in range(B):
                M[i, j, b] /= M[j, j, b]
    for i in range(first, N):
        for b in range(B):
            acc[i, b] = F[i, b]
        for k in range(first, i):
            for b in range(B):
                acc[i, b] -= M[i, k, b] * acc[k, b]
        for b in range(B):
            acc[i, b] /= M[i, i, b]
    for i in range(N - 1, first - 1, -1):
        for k in range(i + 1, N):
            for b in range(B):
                acc[i, b] -= M[k, i, b] * acc[k, b]
        for b in range(B):
            acc[i, b] /= M[i, i, b]


@njit(**INLINE)
def accelerations(cth, sth, Y, tau, volt, prescribed, ps, pm, T, M, h, F, acc):
    """xi_dd (N, B). With ``prescribed`` the crank speed is imposed (theta_dd = 0), only the
    q rows are solved and acc[0] returns the motor torque that imposes the speed."""
    mass_and_bias(cth, sth, Y, ps, pm, T, M, h)
    net_forces(Y, tau, volt, ps, pm, h, F)
    N = M.shape[0]
    B = Y.shape[1]
    if par(ps, PS_AXIAL, 0) == 0.0:
        arrow_solve(M, F, prescribed, T, acc)
    else:
        cholesky_solve(M, F, 1 if prescribed else 0, acc)
    if prescribed:
        for b in range(B):
            acc[0, b] = h[0, b] + par(ps, PS_CTH, b) * Y[N, b]
        for i in range(1, N):
            for b in range(B):
                acc[0, b] += M[0, i, b] * acc[i, b]


@njit(**INLINE)
def derivative(Y, cs, tau, volt, prescribed, ps, pm, T, M, h, F, acc, dY, dcs):
    """Time derivative of the state Y (2N, B) and of the carried cos/sin(theta) cs (2, B)."""
    N = M.shape[0]
    B = Y.shape[1]
    accelerations(cs[0], cs[1], Y, tau, volt, prescribed, ps, pm, T, M, h, F, acc)
    for i in range(N):
        for b in range(B):
            dY[i, b] = Y[N + i, b]
    for b in range(B):
        dY[N, b] = 0.0 if prescribed else acc[0, b]
        dcs[0, b] = -cs[1, b] * Y[N, b]
        dcs[1, b] = cs[0, b] * Y[N, b]
    for i in range(1, N):
        for b in range(B):
            dY[N + i, b] = acc[i, b]


@njit(**INLINE)
def scratch_columns(n_rows, B):
    """Columns per pass of :func:`rk4_run` over B states of n_rows = 2N rows: at most
    :data:`BLOCK`, and few enough that the :func:`scratch` arrays fit in :data:`STACK_BYTES`."""
    N = n_rows // 2
    per_column = 8 * (6 * n_rows + 12 + T_SIZE + N * N + 3 * N + 1)
    return max(1, min(B, BLOCK, STACK_BYTES // per_column))


@njit(**INLINE)
def scratch(n_rows, nb_max):
    """The stage arrays of :func:`rk4_run` for blocks of up to nb_max columns of states
    with n_rows = 2N rows, on the caller's stack (:func:`stack_empty`; nb_max from
    :func:`scratch_columns`). Separate arrays on purpose: carving them from one buffer
    hides from LLVM that they do not overlap and halves the speed of the stage loops."""
    N = n_rows // 2
    f8 = np.float64
    return (stack_empty((n_rows, nb_max), f8), stack_empty((2, nb_max), f8), stack_empty((n_rows, nb_max), f8),
            stack_empty((2, nb_max), f8), stack_empty((4, n_rows, nb_max), f8), stack_empty((4, 2, nb_max), f8),
            stack_empty((T_SIZE, nb_max), f8), stack_empty((N, N, nb_max), f8), stack_empty((N, nb_max), f8),
            stack_empty((N, nb_max), f8), stack_empty((N, nb_max), f8), stack_empty((nb_max,), f8))


@njit(**INLINE)
def cos_sin(Y, cs, b0, b1):
    """cs[0, b], cs[1, b] = cos, sin of theta = Y[0, b] for b0 <= b < b1: the start of an RK4
    period (:func:`rk4_run`'s ``cs0``), also kept by the environments between steps."""
    for b in range(b0, b1):
        cs[0, b] = np.cos(Y[0, b])
        cs[1, b] = np.sin(Y[0, b])


@njit(**INLINE)
def rk4_run(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, physics):
    """:func:`rk4_steps` from caller-given ``cs0`` = (cos, sin)(theta) (2, B) of the start
    states (the environments keep them from the observation). ``ps``, ``pm`` are shared by
    the batch (1-D, 2-D) or hold one parameter set per column (``PS_SIZE`` x B,
    n x ``PM_SIZE`` x B: the randomized envs).

    ``physics`` is one of the two compiled forms, :func:`rk4_columns` for any B or
    :func:`rk4_column` for B = 1, whose loops over the batch the compiler removes. Every
    caller (the integrator, the single and the vector env) calls one of them, not an
    inlined copy of its own, so that a first start compiles the physics once; the arrays go
    in as any layout, so that all callers share that compile."""
    physics(any_layout(Y), any_layout(cs0), tau, volt, dt, n_sub, prescribed, any_layout(ps), any_layout(pm),
            torque_out)


@njit(**INLINE)
def _rk4_steps(Y, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, physics):
    B = Y.shape[1]
    cs0 = np.empty((2, B))
    cos_sin(Y, cs0, 0, B)
    rk4_run(unmanaged(Y), unmanaged(cs0), unmanaged(tau), unmanaged(volt), dt, n_sub, prescribed,
            unmanaged(ps), unmanaged(pm), unmanaged(torque_out), physics)
    keep_alive(cs0)


@njit(**INLINE)
def _rk4_on_stack(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, Btot):
    n_rows = Y.shape[0]
    _rk4_blocks(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, n_rows, Btot,
                scratch(n_rows, scratch_columns(n_rows, Btot)))


@njit(**JIT)
def rk4_columns(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out):
    """:func:`rk4_run` (Y, cs0, ps and pm of any layout) on stage arrays of its own stack
    frame (:func:`scratch`: allocated here, so that LLVM knows they do not overlap)."""
    _rk4_on_stack(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, Y.shape[1])


@njit(**JIT)
def rk4_column(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out):
    """:func:`rk4_columns` for one state: the batch size is the constant 1, so the compiler
    turns the loops over the batch into straight-line code."""
    _rk4_on_stack(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, 1)


@njit(**JIT)
def rk4_steps(Y, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out):
    """Advance the states Y (2N, B) = [theta, q, theta_dot, q_dot] in place by ``dt`` with
    ``n_sub`` classic RK4 sub-steps, the inputs held (zero-order hold) over ``dt``.

    cos/sin(theta) ride along as two extra states (no trig inside the stages), anchored to
    theta at the start of the control period. ``torque_out`` (B,) receives the motor torque:
    ``tau`` itself, or in prescribed mode the period-mean torque that imposed the speed.
    ``ps``, ``pm``: one parameter set (:func:`~slidercrank_env.physics.model.pack`) for the
    batch, or one per column stacked on a last axis (``PS_SIZE`` x B, n x ``PM_SIZE`` x B)."""
    _rk4_steps(Y, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, rk4_columns)


@njit(**JIT)
def rk4_steps_one(Y, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out):
    """:func:`rk4_steps` for one state (B = 1), on the one-column physics."""
    _rk4_steps(Y, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, rk4_column)


@njit(**INLINE)
def _rk4_blocks(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque_out, n_rows, Btot, work):
    """The RK4 periods of the Btot states Y (n_rows rows), in blocks of the columns of ``work``."""
    hs = dt / n_sub
    y, cs, yt, ct, k, kc, T, M, h, F, acc, tq = work
    nb_max = min(BLOCK, Btot, y.shape[1])
    for b0 in range(0, Btot, nb_max):
        nb = min(nb_max, Btot - b0)
        yv, csv, ytv, ctv, Tv, Mv, hv, Fv, accv = (y[:, :nb], cs[:, :nb], yt[:, :nb], ct[:, :nb],
                                                   T[:, :nb], M[:, :, :nb], h[:, :nb], F[:, :nb], acc[:, :nb])
        kv = k[:, :, :nb]
        kcv = kc[:, :, :nb]
        tauv = tau[b0:b0 + nb]
        voltv = volt[b0:b0 + nb]
        psv, pmv = ps_columns(ps, b0, b0 + nb), pm_columns(pm, b0, b0 + nb)
        for j in range(n_rows):
            for b in range(nb):
                yv[j, b] = Y[j, b0 + b]
        for b in range(nb):
            csv[0, b] = cs0[0, b0 + b]
            csv[1, b] = cs0[1, b0 + b]
            tq[b] = 0.0
        for _ in range(n_sub):
            for st in range(4):
                ys, cs_s = yv, csv  # stage 1 evaluates at the step's start
                if st > 0:
                    f = hs if st == 3 else 0.5 * hs
                    for j in range(n_rows):
                        for b in range(nb):
                            ytv[j, b] = yv[j, b] + f * kv[st - 1, j, b]
                    for j in range(2):
                        for b in range(nb):
                            ctv[j, b] = csv[j, b] + f * kcv[st - 1, j, b]
                    ys, cs_s = ytv, ctv
                derivative(ys, cs_s, tauv, voltv, prescribed, psv, pmv, Tv, Mv, hv, Fv, accv, kv[st], kcv[st])
                if prescribed:
                    wgt = 1.0 if (st == 0 or st == 3) else 2.0
                    for b in range(nb):
                        tq[b] += wgt * accv[0, b]
            for j in range(n_rows):
                for b in range(nb):
                    yv[j, b] += hs / 6.0 * (kv[0, j, b] + 2.0 * kv[1, j, b] + 2.0 * kv[2, j, b] + kv[3, j, b])
            for j in range(2):
                for b in range(nb):
                    csv[j, b] += hs / 6.0 * (kcv[0, j, b] + 2.0 * kcv[1, j, b] + 2.0 * kcv[2, j, b] + kcv[3, j, b])
        for j in range(n_rows):
            for b in range(nb):
                Y[j, b0 + b] = yv[j, b]
        for b in range(nb):
            torque_out[b0 + b] = tq[b] / (6.0 * n_sub) if prescribed else tau[b0 + b]


@njit(**JIT)
def batch_terms(Y, ps, pm, M, h):
    """M (N, N, B) and h (N, B) at the states Y (2N, B)."""
    T = np.empty((T_SIZE, Y.shape[1]))
    mass_and_bias(np.cos(Y[0]), np.sin(Y[0]), Y, ps, pm, T, M, h)


@njit(**JIT)
def batch_accelerations(Y, tau, volt, prescribed, ps, pm, acc):
    """xi_dd (N, B) at the states Y (2N, B) (see :func:`accelerations`)."""
    N = Y.shape[0] // 2
    B = Y.shape[1]
    T = np.empty((T_SIZE, B))
    M = np.empty((N, N, B))
    h = np.empty((N, B))
    F = np.empty((N, B))
    accelerations(np.cos(Y[0]), np.sin(Y[0]), Y, tau, volt, prescribed, ps, pm, T, M, h, F, acc)


@njit(**JIT)
def batch_energy(Y, ps, pm, out):
    """Total mechanical energy T + U_strain + U_gravity (B,) at the states Y (2N, B)."""
    N = Y.shape[0] // 2
    B = Y.shape[1]
    Z = Y.copy()
    Z[N:] = 0.0  # M does not depend on velocities; h is not needed
    M = np.empty((N, N, B))
    h = np.empty((N, B))
    cth = np.cos(Y[0])
    sth = np.sin(Y[0])
    T = np.empty((T_SIZE, B))
    mass_and_bias(cth, sth, Z, ps, pm, T, M, h)
    lam = ps[PS_LAM]
    for b in range(B):
        out[b] = ps[PS_G] * (ps[PS_MCRC] * sth[b] + ps[PS_RHOA] * 0.5 * ps[PS_R] * ps[PS_L] * sth[b])
    for i in range(N):
        for j in range(N):
            for b in range(B):
                out[b] += 0.5 * Y[N + i, b] * M[i, j, b] * Y[N + j, b]
    for i in range(N - 1):
        stiff = 0.5 * ps[PS_MMODE] * pm[i, PM_OMEGA] ** 2
        grav = ps[PS_G] * ps[PS_RHOA] * pm[i, PM_A]
        for b in range(B):
            q = Y[1 + i, b]
            out[b] += stiff * q * q + grav * np.sqrt(1.0 - lam * lam * sth[b] * sth[b]) * q
