"""The one batched step shared by every slider-crank environment.

:class:`BatchCore` holds B environments in one preallocated arena; the single env is a
batch of one, the vector env a batch of ``num_envs``, so both run the same code and
consume their random generator identically. A control step is ONE compiled call,
:func:`step_kernel` (arena, action): clip and scale the actions, pass them through the
delay line, advance the physics (``physics.kernels.rk4_steps``, the project's only
dynamics), then per env the checks, reward terms and observation; with autoreset (the
vector envs) the envs that ended in the previous step are reset in the same call, from
random draws the core has written into the arena. No Python or numpy work per env. The
single env calls :func:`step_one`, the same functions compiled for a batch of the constant
size 1 (straight-line code instead of loops over the batch).

Memory layout. The arena ``A`` (float64) starts with a header (``H_*``: counts and the
offsets of the sections), then holds, each at a multiple of 64 bytes: the configuration ``C``
(indices ``C_*``, then the measured-channel indices, their observation bounds and the
packed observation spec), ``W``, ``Bo``, the env index list ``pending``, the float32
observations, the packed parameters ``PS``/``PM``, the reset draws, the actuator limits
and the steady-orbit table. :func:`arena_views` cuts them out, compiled in the kernels
and as plain numpy in the core, so both see the same layout. ``W`` (rows x B,
state-major) holds per env, by row:

- ``0 .. 2N-1``: the physical state ``[theta, q_1..q_n, theta_dot, q_dot_1..q_dot_n]``
  (what ``physics.advance`` integrates in place);
- ``2N + O_*``: the step's outputs (torque, voltage, w_mid, t, omega_ref, reward and
  its four terms), contiguous so that an info dict is one copy;
- then inputs and memory: motor torque input, step count, actuator limits, cos and
  sin of theta (computed once per step for the observation, reused as the start of the
  next step's integration), previous command, the delay line and (with observation
  noise) this step's standard normals.

``Bo`` (bool, 5 x B) holds terminated, truncated, saturated, diverged, failure.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
from numba import njit, types
from numba.extending import overload

from ..physics import SliderCrankModel, SliderCrankParams
from ..physics import kernels as K
from ..physics.model import pack
from . import actions, observation, starting
from .actions import action_bound
from .config import (
    EPISODE_SECONDS,
    MAX_ANGLE_PER_SUBSTEP,
    W_FAIL_PER_LENGTH,
    W_SCALE_PER_LENGTH,
    layout_of,
    nominal_params,
    speed_range,
    substeps_for,
)
from .observation import OBS_LIMIT, encode_columns
from .starting import SteadyOrbits, orbit_state

JIT = dict(cache=True, error_model="numpy", nogil=True)
INLINE = dict(JIT, inline="always")

# output rows, offsets from 2N
O_TORQUE, O_VOLTAGE, O_WMID, O_T, O_OMREF, O_REWARD, O_VIB, O_TRACK, O_EFFORT, O_RATE = range(10)
N_OUT = 10
# memory rows, offsets from 2N + N_OUT
M_TAU, M_STEPS, M_TLIM, M_VLIM, M_COS, M_SIN, M_PREV = range(7)
# bool rows
B_TERM, B_TRUNC, B_SAT, B_DIV, B_FAIL = range(5)
N_BOOL = 5
# configuration vector
(C_DT, C_NSUB, C_PRESCRIBED, C_BOUND, C_NACT, C_NMODES, C_DELAY, C_POS, C_HORIZON, C_WSCALE, C_WFAIL,
 C_WV, C_WT, C_WE, C_WR, C_CFAIL, C_NOISE, C_MAX_SPEED, C_QMAX, C_QDMAX, C_NMEAS,
 C_PENALTY_STEPS, C_ORBIT_LO, C_ORBIT_HI, C_AUTORESET, C_AT_SPEED, C_SIGMA, C_OMEGA_A, C_OMEGA_B) = range(29)
C_FIXED = 29
# arena header: float64 slots holding counts and the offsets (in float64 words) of the sections
(H_B, H_NMODES, H_COPIES, H_ROWS, H_OBS_SIZE, H_NPEND, H_U_ROWS, H_NOISE_ROWS, H_T0, H_T1, H_T2,
 H_NC, H_C, H_W, H_BO, H_PENDING, H_OBS, H_PS, H_PM, H_U, H_Q1, H_RNOISE, H_LIMITS, H_TABLE) = range(24)
H_SIZE = 24
TWO_PI = 2 * math.pi


def _dependency_stamp() -> int:
    """Hash of the other modules compiled into the kernels. numba's cache only tracks
    this file, so the stamp, held in the kernels' closure, keys their cache entries and a
    change of the physics kernels forces a recompile instead of running stale code."""
    digest = hashlib.sha256()
    for module in (K, observation, actions, starting):
        try:
            digest.update(Path(module.__file__).read_bytes())
        except (OSError, TypeError):  # no source file (e.g. a zip install): numba cannot cache anyway
            digest.update(module.__name__.encode())
    return int(digest.hexdigest()[:15], 16)


@njit(**INLINE)
def _command(W, Bo, C, action, b0, b1, base):
    """Clip the actions of the envs b0 <= b < b1, pass them through the delay line, set
    torque and voltage inputs, and write the effort and rate terms (computed on the
    clipped command). One pass per action channel with a branch-free body, so that the
    loops over the envs vectorize (the per-env sums keep the channel order)."""
    n_act = int(C[C_NACT])
    bound = C[C_BOUND]
    mem = base + N_OUT
    delay = int(C[C_DELAY])
    ring = mem + M_PREV + n_act + int(C[C_POS]) * n_act
    for b in range(b0, b1):
        W[mem + M_TAU, b] = 0.0
        W[base + O_EFFORT, b] = 0.0
        W[base + O_RATE, b] = 0.0
        Bo[B_SAT, b] = False
    for j in range(n_act):
        last = j == n_act - 1
        out = base + O_VOLTAGE if last else mem + M_TAU
        lim = mem + (M_VLIM if last else M_TLIM)
        for b in range(b0, b1):
            x = action[b * n_act + j]
            # clip by selects (x is finite, checked before): min/max compile to branches
            a = x if x < bound else bound
            a = a if a > -bound else -bound
            Bo[B_SAT, b] = Bo[B_SAT, b] | (x > bound) | (x < -bound)
            d = 0.5 * (a - W[mem + M_PREV + j, b])
            W[base + O_EFFORT, b] += a * a
            W[base + O_RATE, b] += d * d
            W[mem + M_PREV + j, b] = a
        if delay > 0:
            for b in range(b0, b1):
                applied = W[ring + j, b]
                W[ring + j, b] = W[mem + M_PREV + j, b]
                W[out, b] = applied * W[lim, b]
        else:
            for b in range(b0, b1):
                W[out, b] = W[mem + M_PREV + j, b] * W[lim, b]
    for b in range(b0, b1):
        W[base + O_EFFORT, b] /= n_act
        W[base + O_RATE, b] /= n_act


@njit(**INLINE)
def _observe(W, C, obs, cols, base):
    """Encode the observations of the envs ``cols`` (plus noise on the measured
    channels, clipped to the observation bounds) into their rows of ``obs``."""
    n_act = int(C[C_NACT])
    prev = base + N_OUT + M_PREV
    n_meas = int(C[C_NMEAS])
    encode_columns(obs, W, cols, base + N_OUT + M_COS, base + O_OMREF, prev, n_act, C, C_FIXED + 2 * n_meas)
    sigma = C[C_NOISE]
    if sigma > 0.0:
        noise = prev + n_act * (1 + int(C[C_DELAY]))
        for m in range(n_meas):
            i = int(C[C_FIXED + m])
            hi = C[C_FIXED + n_meas + m]
            for k in range(cols.shape[0]):
                b = cols[k]
                v = obs[b, i] + sigma * W[noise + m, b]
                v = v if v < hi else hi  # selects, not min/max (branches)
                obs[b, i] = v if v > -hi else -hi


@njit(**INLINE)
def _midspan(W, PM, b, n):
    p = b if PM.shape[2] > 1 else 0
    w = 0.0
    for i in range(n):
        w += PM[i, K.PM_MID, p] * W[1 + i, b]
    return w


@njit(**INLINE)
def _evaluate(W, Bo, C, pm, n, base, b0, b1, cols, nan_acc):
    """After the physics, for the envs b0 <= b < b1: step count and time, the failure and
    divergence checks, reward terms, reward and truncation. Writes the indices of the envs
    that did not diverge (whose observation is to be updated) into ``cols``; returns their
    number. Row by row over the envs (``nan_acc`` (>= b1 - b0,) is scratch), so that the
    loops vectorize; the configuration is read into locals once (W and C could alias)."""
    N = n + 1
    dt, w_scale, w_fail = C[C_DT], C[C_WSCALE], C[C_WFAIL]
    max_speed, q_max, qd_max = C[C_MAX_SPEED], C[C_QMAX], C[C_QDMAX]
    w_v, w_t, w_e, w_r = C[C_WV], C[C_WT], C[C_WE], C[C_WR]
    c_fail, k_pen, horizon = C[C_CFAIL], C[C_PENALTY_STEPS], C[C_HORIZON]
    tracking = C[C_PRESCRIBED] == 0.0
    r_steps = base + N_OUT + M_STEPS
    r_mid = base + O_WMID
    r_cos = base + N_OUT + M_COS
    for b in range(b0, b1):
        steps = W[r_steps, b] + 1.0
        W[r_steps, b] = steps
        W[base + O_T, b] = steps * dt
        nan_acc[b - b0] = 0.0
        W[r_mid, b] = 0.0
    K.cos_sin(W, W[r_cos:r_cos + 2], b0, b1)
    for i in range(2 * N):  # 0 where the state is finite, NaN where not
        for b in range(b0, b1):
            nan_acc[b - b0] += 0.0 * W[i, b]
    for b in range(b0, b1):
        Bo[B_DIV, b] = (nan_acc[b - b0] != 0.0) | (abs(W[N, b]) > max_speed)
    for i in range(n):
        for b in range(b0, b1):
            Bo[B_DIV, b] = Bo[B_DIV, b] | (abs(W[1 + i, b]) > q_max) | (abs(W[N + 1 + i, b]) > qd_max)
    _midspans(W, pm, n, r_mid, b0, b1)
    for b in range(b0, b1):
        steps = W[r_steps, b]
        w_mid = W[r_mid, b]
        vib = (w_mid / w_scale) ** 2
        om = W[base + O_OMREF, b]
        track = abs(W[N, b] - om) / om if tracking else 0.0
        W[base + O_VIB, b] = vib
        W[base + O_TRACK, b] = track
        absurd = Bo[B_DIV, b]
        failure = (nan_acc[b - b0] == 0.0) & (abs(w_mid) > w_fail)
        left = k_pen - steps + 1.0
        penalty = -c_fail * (left if left > 1.0 else 1.0)
        cost = -(w_v * vib + w_t * track + w_e * W[base + O_EFFORT, b] + w_r * W[base + O_RATE, b])
        W[base + O_REWARD, b] = penalty if absurd | failure else cost
        Bo[B_FAIL, b] = failure
        Bo[B_TERM, b] = absurd | failure
        Bo[B_TRUNC, b] = (horizon > 0.0) & (steps >= horizon)
    m = 0
    for b in range(b0, b1):
        cols[m] = b
        m += 0 if Bo[B_DIV, b] else 1
    return m


@njit(**INLINE)
def _midspans(W, pm, n, row, b0, b1):
    """W[row, b] += midspan deflection of env b, b0 <= b < b1 (the row starts at 0): the
    sum of :func:`_midspan`, in the same order, one mode at a time (``pm`` as in
    :func:`_batch_params`)."""
    for i in range(n):
        for b in range(b0, b1):
            W[row, b] += K.mode_par(pm, i, K.PM_MID, b) * W[1 + i, b]


@njit(**INLINE)
def _advance(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque, b0, b1, work):
    """Physics of the envs b0 <= b < b1 in one RK4 call on the stage arrays ``work``
    (:func:`~slidercrank_env.physics.kernels.scratch`), the parameters shared or one set
    per env (:func:`_batch_params`)."""
    K.rk4_run(Y[:, b0:b1], cs0[:, b0:b1], tau[b0:b1], volt[b0:b1], dt, n_sub, prescribed,
              K.ps_columns(ps, b0, b1), K.pm_columns(pm, b0, b1), torque[b0:b1], work)


def _batch_params(PS, PM, per_env):
    """The arena's parameters as the physics kernels take them: with ``per_env`` (the
    randomized envs) all of them, one set per env (``PS`` (PS_SIZE, B), ``PM`` (n, PM_SIZE, B)),
    else the one shared set (``PS[:, 0]``, ``PM[:, :, 0]``). Compiled, ``per_env`` must be a
    constant: each kernel is built for one of the two forms (:func:`_build_step_kernels`)."""
    return (PS, PM) if per_env else (PS[:, 0], PM[:, :, 0])


@overload(_batch_params, inline="always")
def _batch_params_impl(PS, PM, per_env):
    if isinstance(per_env, types.BooleanLiteral):
        if per_env.literal_value:
            return lambda PS, PM, per_env: (PS, PM)
        return lambda PS, PM, per_env: (PS[:, 0], PM[:, :, 0])


def _words(count: int, per_word: int) -> int:
    """float64 words that hold ``count`` items of which ``per_word`` fit in a word."""
    return (count + per_word - 1) // per_word


@njit(**INLINE)
def arena_views(A, B, copies):
    """The arrays of a :class:`BatchCore` arena ``A`` of B envs and ``copies`` parameter sets
    (the header's ``H_B``, ``H_COPIES``): config ``C``, state-major ``W``, flags ``Bo``, the env
    index list ``pending``, observations ``obs`` and the packed parameters ``PS``, ``PM``, as
    views of ``A``. Compiled into the kernels (the one-env kernel passes the constants 1, 1,
    so that the compiler drops the loops over the batch); the core calls the same function
    uncompiled (:func:`numpy_views`) for its numpy views."""
    n, rows, size = int(A[H_NMODES]), int(A[H_ROWS]), int(A[H_OBS_SIZE])
    f8 = np.float64
    C = K.carve(A, int(A[H_C]), (int(A[H_NC]),), f8)
    W = K.carve(A, int(A[H_W]), (rows, B), f8)
    Bo = K.carve(A, int(A[H_BO]), (N_BOOL, B), np.bool_)
    pending = K.carve(A, int(A[H_PENDING]), (B,), np.int64)
    obs = K.carve(A, int(A[H_OBS]), (B, size), np.float32)
    PS = K.carve(A, int(A[H_PS]), (K.PS_SIZE, copies), f8)
    PM = K.carve(A, int(A[H_PM]), (n, K.PM_SIZE, copies), f8)
    return C, W, Bo, pending, obs, PS, PM


def _uncompiled(function):
    """The Python function behind a numba dispatcher (itself under ``NUMBA_DISABLE_JIT``)."""
    return getattr(function, "py_func", function)


def numpy_views(A: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`arena_views` of ``A`` as numpy arrays (the function run uncompiled)."""
    return _uncompiled(arena_views)(A, int(A[H_B]), int(A[H_COPIES]))


@njit(**INLINE)
def reset_views(A, k):
    """The reset inputs of an arena for ``k`` envs: uniforms ``u`` (rows x k), mode-1
    normals ``q1`` (k), first-noise normals (noise rows x k), actuator limits (2 x copies)
    and the steady-orbit table."""
    copies, u_rows, noise_rows = int(A[H_COPIES]), int(A[H_U_ROWS]), int(A[H_NOISE_ROWS])
    f8 = np.float64
    u = K.carve(A, int(A[H_U]), (u_rows, k), f8)
    q1 = K.carve(A, int(A[H_Q1]), (k,), f8)
    noise = K.carve(A, int(A[H_RNOISE]), (noise_rows, k), f8)
    limits = K.carve(A, int(A[H_LIMITS]), (2, copies), f8)
    table = K.carve(A, int(A[H_TABLE]), (int(A[H_T0]), int(A[H_T1]), int(A[H_T2])), f8)
    return u, q1, noise, limits, table


@njit(**INLINE)
def _step_envs(W, Bo, C, ps, pm, action, obs):
    """Command, physics, checks, reward and observation of every env, block by block
    (``ps``, ``pm``: :func:`_batch_params`)."""
    B = W.shape[1]
    n = int(C[C_NMODES])
    base = 2 * (n + 1)
    Y = W[:base]
    cs0 = W[base + N_OUT + M_COS:base + N_OUT + M_SIN + 1]
    tau = W[base + N_OUT + M_TAU]
    volt = W[base + O_VOLTAGE]
    torque = W[base + O_TORQUE]
    dt = C[C_DT]
    n_sub = int(C[C_NSUB])
    prescribed = C[C_PRESCRIBED] != 0.0
    cols = K.stack_empty((min(B, K.BLOCK),), np.int64)
    nan_acc = K.stack_empty((min(B, K.BLOCK),), np.float64)
    work = K.scratch(base, K.scratch_columns(base, B))
    for b0 in range(0, B, K.BLOCK):  # block by block, so that each block stays in cache
        b1 = min(b0 + K.BLOCK, B)
        _command(W, Bo, C, action, b0, b1, base)
        _advance(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque, b0, b1, work)
        m = _evaluate(W, Bo, C, pm, n, base, b0, b1, cols, nan_acc)
        _observe(W, C, obs, cols[:m], base)
    if C[C_DELAY] > 0.0:
        C[C_POS] = (C[C_POS] + 1.0) % C[C_DELAY]


@njit(**INLINE)
def _reset_envs(A, W, Bo, C, PM, obs, index):
    """Start episodes in the envs ``index`` from the arena's reset inputs (:func:`reset_views`):
    crank angle 2 pi u[0]; with two rows of u the speed omega_a + omega_b u[1], else omega_a;
    the mode-1 deflection sigma q1 (added to the steady orbit with "at_speed") and the first
    observation noise."""
    n = int(C[C_NMODES])
    N = n + 1
    base = 2 * N
    n_act = int(C[C_NACT])
    noise_row = base + N_OUT + M_PREV + n_act * (1 + int(C[C_DELAY]))
    w_lo, w_hi = C[C_ORBIT_LO], C[C_ORBIT_HI]
    at_speed = C[C_AT_SPEED] != 0.0
    sigma, omega_a, omega_b = C[C_SIGMA], C[C_OMEGA_A], C[C_OMEGA_B]
    u, q1, noise, limits, table = reset_views(A, index.shape[0])
    steady = np.empty(2 * n)
    for j in range(index.shape[0]):
        b = index[j]
        theta0 = TWO_PI * u[0, j]
        omega = omega_a + omega_b * u[1, j] if u.shape[0] > 1 else omega_a
        for r in range(noise_row):
            W[r, b] = 0.0
        for r in range(Bo.shape[0]):
            Bo[r, b] = False
        W[0, b] = theta0
        if at_speed:
            W[N, b] = omega
            orbit_state(table, w_lo, w_hi, omega, theta0, steady)
            for i in range(n):
                W[1 + i, b] = steady[i]
                W[N + 1 + i, b] = steady[n + i]
        W[1, b] += sigma * q1[j]
        W[base + O_OMREF, b] = omega
        p = b if limits.shape[1] > 1 else 0
        W[base + N_OUT + M_TLIM, b] = limits[0, p]
        W[base + N_OUT + M_VLIM, b] = limits[1, p]
        for m in range(noise.shape[0]):
            W[noise_row + m, b] = noise[m, j]
        W[base + O_WMID, b] = _midspan(W, PM, b, n)
        K.cos_sin(W, W[base + N_OUT + M_COS:base + N_OUT + M_SIN + 1], b, b + 1)
    _observe(W, C, obs, index, base)


@njit(**INLINE)
def _close(A, Bo, C, pending):
    """List the envs that are terminated or truncated in ``pending`` (ascending; branch-free:
    every index is written, the count advances on ended); with autoreset (the vector envs)
    they are the next call's resets. Returns their number."""
    k = 0
    for b in range(Bo.shape[1]):
        pending[k] = b
        k += Bo[B_TERM, b] | Bo[B_TRUNC, b]
    A[H_NPEND] = k if C[C_AUTORESET] != 0.0 else 0
    return k


def _build_array_kernels(stamp: int):
    # step_arrays and reset_arrays are separate compiled functions, not inlined, on purpose:
    # there the arena's sections arrive as array arguments. Inlined into the kernels, where
    # LLVM sees them all derived from one buffer, it cannot keep them apart, a third of the
    # loops stay scalar and a step at N = 64 or 1024 takes 1.6-1.8x as long (measured).
    @njit(**JIT)
    def step_arrays(W, Bo, C, ps, pm, action, obs):
        stamp  # noqa: B018 (keys the numba cache, see _dependency_stamp)
        _step_envs(W, Bo, C, ps, pm, action, obs)

    @njit(**JIT)
    def reset_arrays(A, W, Bo, C, PM, obs, index):
        stamp  # noqa: B018
        _reset_envs(A, W, Bo, C, PM, obs, index)

    return step_arrays, reset_arrays


_STAMP = _dependency_stamp()
# module globals, not closure cells of the kernels: numba keys a closure's cache entries by
# its pickled cells, and a dispatcher pickles with a per-process id (a cache miss each run)
_step_arrays, _reset_arrays = _build_array_kernels(_STAMP)


def _build_step_kernels(stamp: int, per_env: bool):
    """The step kernels for arenas whose parameters are shared (``per_env`` False) or one
    set per env (the randomized envs): built, and compiled on first use, for one form each,
    so that envs without randomization never compile the per-env form."""

    @njit(**JIT)
    def step_kernel(A, action):
        """One control step of the arena ``A`` of a :class:`BatchCore`: first every env is
        stepped, unless all are pending; then the pending envs (``pending[:A[H_NPEND]]``,
        with their reset inputs drawn into ``A``) start new episodes instead. Returns -1
        (nothing changed) if an action is not finite, -2 if ``action`` has the wrong size,
        else the number k of envs that terminated or truncated, listed in ``pending[:k]``."""
        stamp  # noqa: B018
        for k in range(action.shape[0]):
            if not np.isfinite(action[k]):
                return -1
        # borrowed from the caller, so views without refcounting are safe (see K.unmanaged)
        A, action = K.unmanaged(A), K.unmanaged(action)
        C, W, Bo, pending, obs, PS, PM = arena_views(A, int(A[H_B]), int(A[H_COPIES]))
        B = W.shape[1]
        if action.shape[0] != B * int(C[C_NACT]):
            return -2
        n_pending = int(A[H_NPEND])
        if n_pending < B:
            ps, pm = _batch_params(PS, PM, per_env)
            _step_arrays(W, Bo, C, ps, pm, action, obs)
        if n_pending > 0:
            _reset_arrays(A, W, Bo, C, PM, obs, pending[:n_pending])
        return _close(A, Bo, C, pending)

    @njit(**JIT)
    def step_one(A, action):
        """:func:`step_kernel` of an arena of one env without autoreset (the single env): the
        same functions, compiled for a batch of the constant size 1, which leaves straight-line
        code instead of loops. Returns the step's reward, or NaN (nothing changed) if the
        action is not finite or has the wrong size (a reward is never NaN)."""
        stamp  # noqa: B018
        for k in range(action.shape[0]):
            if not np.isfinite(action[k]):
                return np.nan
        A, action = K.unmanaged(A), K.unmanaged(action)
        C, W, Bo, pending, obs, PS, PM = arena_views(A, 1, 1)
        if action.shape[0] != int(C[C_NACT]):
            return np.nan
        ps, pm = _batch_params(PS, PM, per_env)
        _step_envs(W, Bo, C, ps, pm, action, obs)
        _close(A, Bo, C, pending)
        return W[2 * (int(C[C_NMODES]) + 1) + O_REWARD, 0]

    return step_kernel, step_one


def _build_reset_kernel(stamp: int):
    @njit(**JIT)
    def reset_kernel(A):
        """Start episodes in the envs ``pending[:A[H_NPEND]]`` from the reset inputs drawn into
        the arena ``A``. Returns the number k of envs (of all) still terminated or truncated,
        listed in ``pending[:k]``."""
        stamp  # noqa: B018
        A = K.unmanaged(A)
        C, W, Bo, pending, obs, PS, PM = arena_views(A, int(A[H_B]), int(A[H_COPIES]))
        _reset_arrays(A, W, Bo, C, PM, obs, pending[:int(A[H_NPEND])])
        return _close(A, Bo, C, pending)

    return reset_kernel


step_kernel, step_one = _build_step_kernels(_STAMP, False)
step_kernel_per_env, step_one_per_env = _build_step_kernels(_STAMP, True)
reset_kernel = _build_reset_kernel(_STAMP)


def step_kernels(per_env: bool):
    """(:func:`step_kernel`, :func:`step_one`) for arenas with one parameter set per env
    (``per_env``, the randomized envs) or a shared one."""
    return (step_kernel_per_env, step_one_per_env) if per_env else (step_kernel, step_one)


def step_one_f32(per_env: bool):
    """:func:`step_one` (of :func:`step_kernels`) for a float32 action of any layout, as the
    compiled function itself: called without numba's dispatcher, whose type resolution is a
    sixth of a single env's step. The caller guarantees the types: a C-contiguous float64
    arena and a 1-D float32 action (anything else would be misread). Compiled, or loaded
    from the cache, once."""
    entry = _STEP_ONE_F32.get(per_env)
    if entry is None:
        one = step_kernels(per_env)[1]
        compile_for = getattr(one, "compile", None)  # None under NUMBA_DISABLE_JIT
        entry = compile_for(types.float64(types.float64[::1], types.float32[:])) if compile_for else None
        entry = _STEP_ONE_F32[per_env] = entry if callable(entry) else one  # numba's compile returns it
    return entry


_STEP_ONE_F32: dict = {}


def raise_bad_action(action, shape: tuple[int, ...]) -> None:
    """The error for an action the kernels rejected (wrong size, or not finite)."""
    if np.size(action) != math.prod(shape):
        raise ValueError(f"action must have {shape[0]} values, got {np.shape(action)}")
    raise ValueError(f"action must be finite (no NaN or inf), got {action!r}")


class BatchCore:
    """B slider-crank environments of one task and config in one preallocated arena.

    ``config`` is a resolved config (:func:`~slidercrank_env.envs.config.env_config`);
    ``horizon`` the time limit in steps (sets ``truncated``), None for none (the single
    env, where gym.make's TimeLimit truncates); with ``autoreset`` (the vector envs) the
    envs that end in a step are reset in the next one (Gymnasium's next-step autoreset).

    Every array the kernels read or write is a view of one float64 arena ``A`` (header,
    config ``C``, state ``W``, flags ``Bo``, env index list ``pending``, observations
    ``obs``, parameters ``PS``/``PM``, reset inputs, limits, orbit table), so that a step
    is one compiled call with two array arguments: each array argument costs numba about
    85 ns of unboxing, more than the physics of a small batch.
    """

    def __init__(self, config: dict, prescribed: bool, num_envs: int, horizon: int | None,
                 autoreset: bool = False):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.config = config
        self.prescribed = bool(prescribed)
        self.autoreset = bool(autoreset)
        self.num_envs = B = int(num_envs)
        self.params: SliderCrankParams = nominal_params(config)
        self.model = SliderCrankModel(self.params)
        self.layout = layout_of(config, self.prescribed)
        self.dt: float = config["dt"]
        self.n_sub = substeps_for(config, self.params)
        p, lay = self.params, self.layout
        self.n, self.n_act, self.delay = p.n_modes, lay.n_actions, config["action_delay"]
        self.base = 2 * (self.n + 1)
        self.mem = self.base + N_OUT
        self.measured = lay.measured
        self.noise_rows = len(self.measured) if config["obs_noise"] > 0 else 0
        self.noise_row = self.mem + M_PREV + self.n_act * (1 + self.delay)
        self.randomize = config["randomize"]
        self.per_env = bool(self.randomize)  # one parameter set per env (step_kernels)
        self.factors = np.ones((B, len(self.randomize)))
        self.orbits = SteadyOrbits(self.model, *self.speed_range()) if config["start"] == "at_speed" else None
        w1, rng = self.params.omega_1, config["omega_ref_range"]
        self._omega_range = None if rng is None else (rng[0] * w1, rng[1] * w1)
        self._factor_range = np.array(list(self.randomize.values())).T.reshape(2, -1)
        self.action_shape = (B * self.n_act,)
        self.n_pending = 0  # envs to reset in the next step (autoreset): pending[:n_pending]
        self.A = self._arena(horizon)
        self._bind_views()

    def _arena(self, horizon: int | None) -> np.ndarray:
        """The arena: header, then each section at a multiple of 8 words (64 bytes) from the start, filled."""
        B, copies = self.num_envs, (self.num_envs if self.randomize else 1)
        table = self.orbits.table if self.orbits is not None else np.zeros((1, 1, 2 * self.n))
        C = self._config_vector(horizon)
        rows, size = self.noise_row + self.noise_rows, self.layout.size
        u_rows = 1 if self._omega_range is None else 2
        sizes = {H_C: len(C), H_W: rows * B, H_BO: _words(N_BOOL * B, 8), H_PENDING: B, H_OBS: _words(B * size, 2),
                 H_PS: copies * K.PS_SIZE, H_PM: copies * self.n * K.PM_SIZE, H_U: u_rows * B, H_Q1: B,
                 H_RNOISE: self.noise_rows * B, H_LIMITS: 2 * copies, H_TABLE: table.size}
        header = np.zeros(H_SIZE)
        header[[H_B, H_NMODES, H_COPIES, H_ROWS, H_OBS_SIZE]] = B, self.n, copies, rows, size
        header[[H_U_ROWS, H_NOISE_ROWS, H_NC]] = u_rows, self.noise_rows, len(C)
        header[[H_T0, H_T1, H_T2]] = table.shape
        offset = _words(H_SIZE, 8) * 8
        for slot, size_words in sizes.items():
            header[slot] = offset
            offset += _words(size_words, 8) * 8
        A = np.zeros(offset)
        A[:H_SIZE] = header
        C_, _, _, _, _, PS, PM = numpy_views(A)
        C_[:] = C
        ps, pm = self.model.packed
        PS[:], PM[:] = ps[:, None], pm[:, :, None]
        limits, orbit_table = _uncompiled(reset_views)(A, 0)[3:]
        limits[0], limits[1] = self.params.torque_limit, self.params.voltage_limit
        orbit_table[:] = table
        return A

    def _bind_views(self) -> None:
        """The arena's sections as numpy views (rebuilt after unpickling)."""
        self.C, self.W, self.Bo, self.pending, self.obs, self.PS, self.PM = numpy_views(self.A)
        self.limits = _uncompiled(reset_views)(self.A, 0)[3]
        self.outputs = self.W[:self.info_rows]
        self._noise = self.W[self.noise_row:]
        self._draw_views: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._step_kernel = step_kernels(self.per_env)[0]

    _VIEWS = ("C", "W", "Bo", "pending", "obs", "PS", "PM", "limits", "outputs", "_noise", "_draw_views",
              "_step_kernel")

    def output_bytes(self) -> tuple[memoryview, int]:
        """For a batch of one: a memoryview of the arena's bytes from the first row of ``W``
        through the flags (``W`` and ``Bo`` are neighbours), and where the flags start in it:
        ``view.tobytes()`` is a snapshot of a step's outputs in one copy."""
        if self.num_envs != 1:
            raise ValueError("output_bytes is for a batch of one env")
        w0, bo0 = int(self.A[H_W]), int(self.A[H_BO])
        return memoryview(self.A.view(np.uint8)[8 * w0:8 * bo0 + N_BOOL]), 8 * (bo0 - w0)

    def _reset_inputs(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of the arena's reset draws for k envs, (u, q1, noise) as :func:`reset_views`
        reads them (cached: a vector step builds them for the same few k over and over)."""
        views = self._draw_views.get(k)
        if views is None:
            views = self._draw_views[k] = _uncompiled(reset_views)(self.A, k)[:3]
        return views

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    def _config_vector(self, horizon: int | None) -> np.ndarray:
        cfg, p, lay = self.config, self.params, self.layout
        w = cfg["reward_weights"]
        w_scale, w_fail = W_SCALE_PER_LENGTH * p.l, W_FAIL_PER_LENGTH * p.l
        c = np.zeros(C_FIXED)
        c[C_DT], c[C_NSUB], c[C_PRESCRIBED] = self.dt, self.n_sub, float(self.prescribed)
        c[C_BOUND], c[C_NACT], c[C_NMODES] = action_bound(cfg["ideal_actuators"]), self.n_act, self.n
        c[C_DELAY], c[C_POS] = self.delay, 0.0
        c[C_WSCALE], c[C_WFAIL] = w_scale, w_fail
        c[C_WV], c[C_WT], c[C_WE], c[C_WR] = w["vibration"], w.get("tracking", 0.0), w["effort"], w["rate"]
        c[C_CFAIL] = self.worst_step_cost
        c[C_PENALTY_STEPS] = self.penalty_steps
        c[C_NOISE] = cfg["obs_noise"]
        c[C_MAX_SPEED] = min(OBS_LIMIT * p.omega_1, MAX_ANGLE_PER_SUBSTEP * self.n_sub / self.dt)
        c[C_QMAX], c[C_QDMAX] = min(p.l, OBS_LIMIT * p.r), OBS_LIMIT * p.r * p.omega_1
        c[C_NMEAS] = len(self.measured)
        c[C_AUTORESET], c[C_AT_SPEED] = float(self.autoreset), float(self.orbits is not None)
        if self.orbits is not None:
            c[C_ORBIT_LO], c[C_ORBIT_HI] = self.orbits.speed_span
        c[C_SIGMA] = float(cfg["initial_deflection"])
        w1 = p.omega_1
        if self._omega_range is None:
            c[C_OMEGA_A], c[C_OMEGA_B] = cfg["omega_ref"] * w1, 0.0
        else:
            lo, hi = self._omega_range
            c[C_OMEGA_A], c[C_OMEGA_B] = lo, hi - lo
        high = lay.bounds(cfg["obs_noise"], cfg["ideal_actuators"])[1].astype(np.float64)
        c = np.concatenate([c, self.measured.astype(np.float64), high[self.measured], lay.packed])
        self._c_horizon(c, horizon)
        return c

    @property
    def worst_step_cost(self) -> float:
        """Cost of a step at the worst value of each term short of failure: vibration
        (w_fail/w_scale)² = 2.25, tracking 1 (crank stopped), effort 1, rate 1."""
        w = self.config["reward_weights"]
        return (w["vibration"] * (W_FAIL_PER_LENGTH / W_SCALE_PER_LENGTH) ** 2 + w.get("tracking", 0.0)
                + w["effort"] + w["rate"])

    @property
    def penalty_steps(self) -> int:
        """K of the failure penalty: the steps of a default episode, round(5 s / dt)."""
        return max(1, round(EPISODE_SECONDS / self.dt))

    @staticmethod
    def _c_horizon(c: np.ndarray, horizon: int | None) -> None:
        if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer))
                                    or horizon < 1):
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {horizon!r}")
        c[C_HORIZON] = 0.0 if horizon is None else float(horizon)

    # ----- reset ---------------------------------------------------------------
    def reset(self, index: np.ndarray, rng: np.random.Generator) -> int:
        """Start new episodes in the envs ``index`` (sorted int64 array). Returns the number
        of envs (of all) still terminated or truncated (with autoreset, reset in the next step)."""
        k = len(index)
        self.pending[:k] = index
        self.A[H_NPEND] = k
        self._draw_reset_inputs(k, rng)
        ended = reset_kernel(self.A)
        if self.autoreset:
            self.n_pending = ended
        return ended

    def _draw_reset_inputs(self, k: int, rng: np.random.Generator) -> None:
        """Random draws for resetting the envs ``pending[:k]``, in this order: uniforms for the
        parameter factors (k x fields sorted by name), uniforms for the crank angle and (with
        a range) the reference speed ((1 or 2) x k), normals for the initial mode-1
        deflection (k), then for the first observation noise ((noise rows) x k), written into
        the arena. "at_speed" starts on the steady orbit of the nominal rod (:mod:`.starting`)."""
        if self.randomize:
            index = self.pending[:k]
            lo, hi = self._factor_range
            self.factors[index] = lo + (hi - lo) * rng.random((k, len(lo)))
            for b in index:
                self._set_episode_params(int(b))
        u, q1, noise = self._reset_inputs(k)
        rng.random(out=u)
        rng.standard_normal(out=q1)
        if self.noise_rows:
            rng.standard_normal(out=noise)

    def episode_params(self, b: int = 0) -> SliderCrankParams:
        """Physical parameters of env b's current episode (the nominal ones unless randomized)."""
        if not self.randomize:
            return self.params
        changes = {k: getattr(self.params, k) * f for k, f in zip(self.randomize, self.factors[b])}
        return self.params.replace(**changes)

    def _set_episode_params(self, b: int) -> None:
        q = self.episode_params(b)
        self.PS[:, b], self.PM[:, :, b] = pack(q)
        self.limits[:, b] = q.torque_limit, q.voltage_limit

    # ----- step ------------------------------------------------------------------
    def step(self, action: np.ndarray, rng: np.random.Generator) -> int:
        """Advance every env by one control period (with autoreset, the envs that ended in
        the previous step start new episodes instead); ``action`` flat (B * n_actions,).
        Returns the number of envs that terminated or truncated. A non-finite action raises
        ``ValueError`` and leaves every env's state as it was; this step's random draws are
        spent (and with randomization the pending envs' next parameters drawn)."""
        k = self.n_pending
        if self.noise_rows and k < self.num_envs:
            rng.standard_normal(out=self._noise)
        if k:
            self._draw_reset_inputs(k, rng)
        ended = self._step_kernel(self.A, action)
        if ended < 0:
            raise_bad_action(action, self.action_shape)
        if self.autoreset:
            self.n_pending = ended
        return ended

    def flat_action(self, action, shape: tuple[int, ...]) -> np.ndarray:
        """``action`` (of ``shape``) as the kernel's flat float array (the slow path)."""
        try:
            a = np.asarray(action)
            if a.dtype not in (np.float32, np.float64):
                a = a.astype(np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be an array of numbers, got {action!r}") from None
        if a.shape != shape:
            raise ValueError(f"action must have shape {shape}, got {a.shape}")
        return np.ascontiguousarray(a.reshape(-1))

    # ----- views -----------------------------------------------------------------
    @property
    def info_rows(self) -> int:
        return self.base + N_OUT

    def state(self, b: int = 0) -> np.ndarray:
        """Physical state y of env b (copy), SI."""
        return self.W[:self.base, b].copy()

    def speed_range(self) -> tuple[float, float]:
        return speed_range(self.config, self.params.omega_1)
