"""The one batched step shared by every slider-crank environment.

:class:`BatchCore` holds B environments in one preallocated arena; the single env is a
batch of one, the vector env a batch of ``num_envs``, so both run the same code and
consume their random generator identically. A control step is ONE compiled call,
:func:`step_kernel` (arena, action): clip and scale the actions, pass them through the
delay line, advance the physics (``physics.kernels.rk4_run``, the project's only
dynamics), then per env the divergence checks, the task's reward terms, reward and
failure and the observation (:mod:`.tasks`); with autoreset (the vector envs) the envs
that ended in the previous step are reset in the same call, from random draws the core
has written into the arena. No Python or numpy work per env. The single env calls
:func:`step_one`, the same functions compiled for a batch of the constant size 1
(straight-line code instead of loops over the batch), and the one-column physics
(``kernels.rk4_column``). The physics is not inlined: every kernel calls one of its two
compiled forms, so that a first start compiles it once per form.

The arena's layout has names (:mod:`.arena`): the header ``A[H.<field>]``, the
configuration ``C[CFG.<field>]``, the envs' table ``W[r.<quantity>, b]`` (``r`` =
:func:`arena_rows`) and the flags ``Bo[FLAG.<flag>, b]``. :func:`arena_views` cuts the
sections out, compiled in the kernels and as plain numpy in the core, so both see the
same layout.
"""

from __future__ import annotations

import functools
import hashlib
import math
from pathlib import Path

import numpy as np
from numba import njit, types
from numba.extending import overload

from ..physics import SliderCrankModel, SliderCrankParams, _numba
from ..physics import kernels as K
from ..physics.model import pack
from . import actions, arena, starting, tasks
from .actions import action_bound, clip_action
from .arena import CFG, CONFIG_SIZE, FLAG, FLAGS, HEADER, H, python_rows, rows_of
from .config import EPISODE_SECONDS, MAX_ANGLE_PER_SUBSTEP, layout_of, nominal_params, speed_range, substeps_for
from .starting import SteadyOrbits, orbit_state
from .tasks import REWARD_TERMS, W_FAIL_PER_LENGTH, W_SCALE_PER_LENGTH, Task, encode_columns, failure, reward, reward_terms

N_TERMS = len(REWARD_TERMS)

JIT = dict(cache=True, error_model="numpy", nogil=True)
INLINE = dict(JIT, inline="always")

TWO_PI = 2 * math.pi


def _dependency_stamp() -> int:
    """Hash of the other modules compiled into the kernels. numba's cache only tracks
    this file, so the stamp, held in the kernels' closure, keys their cache entries and a
    change of the physics kernels forces a recompile instead of running stale code."""
    digest = hashlib.sha256()
    for module in (K, _numba, actions, starting, arena, tasks):
        try:
            digest.update(Path(module.__file__).read_bytes())
        except (OSError, TypeError):  # no source file (e.g. a zip install): numba cannot cache anyway
            digest.update(module.__name__.encode())
    return int(digest.hexdigest()[:15], 16)


@njit(**INLINE)
def _command(W, Bo, C, r, action, b0, b1):
    """Clip the actions of the envs b0 <= b < b1 into ``r.action`` (keeping the step
    before's in ``r.action_before``), pass them through the delay line and set the torque
    and voltage inputs. One pass per action channel with a branch-free body, so that the
    loops over the envs vectorize."""
    n_act = int(C[CFG.n_actions])
    bound = C[CFG.action_bound]
    delay = int(C[CFG.delay])
    ring = r.delay_line + int(C[CFG.delay_pos]) * n_act
    for b in range(b0, b1):
        W[r.tau, b] = 0.0
        Bo[FLAG.saturated, b] = False
    for j in range(n_act):
        last = j == n_act - 1
        out = r.voltage if last else r.tau
        lim = r.voltage_limit if last else r.torque_limit
        for b in range(b0, b1):
            x = action[b * n_act + j]  # finite: checked before
            a = clip_action(x, bound)
            Bo[FLAG.saturated, b] = Bo[FLAG.saturated, b] | (x > bound) | (x < -bound)
            W[r.action_before + j, b] = W[r.action + j, b]
            W[r.action + j, b] = a
        if delay > 0:
            for b in range(b0, b1):
                applied = W[ring + j, b]
                W[ring + j, b] = W[r.action + j, b]
                W[out, b] = applied * W[lim, b]
        else:
            for b in range(b0, b1):
                W[out, b] = W[r.action + j, b] * W[lim, b]


@njit(**INLINE)
def _observe(W, C, r, obs, cols):
    """Encode the observations of the envs ``cols`` (plus noise on the measured
    channels, clipped to the observation bounds) into their rows of ``obs``."""
    n_act = int(C[CFG.n_actions])
    n_meas = int(C[CFG.n_measured])
    encode_columns(obs, W, cols, r.cos, r.omega_ref, r.action, n_act, C, CONFIG_SIZE + 2 * n_meas)
    sigma = C[CFG.obs_noise]
    if sigma > 0.0:
        for m in range(n_meas):
            i = int(C[CONFIG_SIZE + m])
            hi = C[CONFIG_SIZE + n_meas + m]
            for k in range(cols.shape[0]):
                b = cols[k]
                v = obs[b, i] + sigma * W[r.noise + m, b]
                v = v if v < hi else hi  # selects, not min/max (branches)
                obs[b, i] = v if v > -hi else -hi


@njit(**INLINE)
def arena_rows(C):
    """The :class:`~.arena.Rows` of ``W`` for the configuration vector ``C``."""
    n_noise = int(C[CFG.n_measured]) if C[CFG.obs_noise] > 0.0 else 0
    return rows_of(int(C[CFG.n_modes]), int(C[CFG.n_actions]), int(C[CFG.delay]), n_noise)


@njit(**INLINE)
def _midspan(W, PM, b, n):
    p = b if PM.shape[2] > 1 else 0
    w = 0.0
    for i in range(n):
        w += PM[i, K.PM_MID, p] * W[1 + i, b]
    return w


@njit(**INLINE)
def task_of(C):
    """The :class:`~slidercrank_env.envs.tasks.Task` of the configuration vector ``C``."""
    w = CFG.weights
    return Task(tracking=C[CFG.prescribed] == 0.0, n_actions=int(C[CFG.n_actions]), w_scale=C[CFG.w_scale],
                w_fail=C[CFG.w_fail], c_fail=C[CFG.c_fail], penalty_steps=C[CFG.penalty_steps],
                weights=K.fixed_tuple(C[w:w + N_TERMS], N_TERMS))


@njit(**INLINE)
def _diverged(W, Bo, C, r, n, b0, b1, nan_acc):
    """Flag the envs b0 <= b < b1 whose state is not finite or out of the model's range
    (``nan_acc`` (>= b1 - b0,) is left 0 where the state is finite, NaN where not)."""
    max_speed, q_max, qd_max = C[CFG.max_speed], C[CFG.q_max], C[CFG.q_dot_max]
    for b in range(b0, b1):
        nan_acc[b - b0] = 0.0
    for i in range(2 * (n + 1)):  # 0 where the state is finite, NaN where not
        for b in range(b0, b1):
            nan_acc[b - b0] += 0.0 * W[i, b]
    for b in range(b0, b1):
        Bo[FLAG.diverged, b] = (nan_acc[b - b0] != 0.0) | (abs(W[r.theta_dot, b]) > max_speed)
    for i in range(n):
        for b in range(b0, b1):
            Bo[FLAG.diverged, b] = (Bo[FLAG.diverged, b] | (abs(W[r.q + i, b]) > q_max)
                                    | (abs(W[r.q_dot + i, b]) > qd_max))


@njit(**INLINE)
def _evaluate(W, Bo, C, r, pm, n, b0, b1, cols, nan_acc):
    """After the physics, for the envs b0 <= b < b1: step count and time, the divergence and
    failure checks, reward terms, reward (:mod:`.tasks`) and truncation. Writes the indices
    of the envs that did not diverge (whose observation is to be updated) into ``cols``;
    returns their number. Row by row over the envs, so that the loops vectorize; the
    configuration is read into locals once (W and C could alias)."""
    task = task_of(C)
    dt, horizon = C[CFG.dt], C[CFG.horizon]
    for b in range(b0, b1):
        steps = W[r.steps, b] + 1.0
        W[r.steps, b] = steps
        W[r.t, b] = steps * dt
        W[r.w_mid, b] = 0.0
    K.cos_sin(W, W[r.cos:r.sin + 1], b0, b1)
    _diverged(W, Bo, C, r, n, b0, b1, nan_acc)
    _midspans(W, pm, n, r.w_mid, b0, b1)
    reward_terms(W, r, task, b0, b1)
    for b in range(b0, b1):
        failed = (nan_acc[b - b0] == 0.0) & failure(W[r.w_mid, b], task)
        ended = Bo[FLAG.diverged, b] | failed
        W[r.reward, b] = reward(W, r, task, b, ended)
        Bo[FLAG.failure, b] = failed
        Bo[FLAG.terminated, b] = ended
        Bo[FLAG.truncated, b] = (horizon > 0.0) & (W[r.steps, b] >= horizon)
    m = 0
    for b in range(b0, b1):
        cols[m] = b
        m += 0 if Bo[FLAG.diverged, b] else 1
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
def _advance(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque, b0, b1, physics):
    """Physics of the envs b0 <= b < b1 in one RK4 call, the parameters shared or one set
    per env (:func:`_batch_params`); ``physics``: the compiled form (``K.rk4_run``)."""
    K.rk4_run(Y[:, b0:b1], cs0[:, b0:b1], tau[b0:b1], volt[b0:b1], dt, n_sub, prescribed,
              K.ps_columns(ps, b0, b1), K.pm_columns(pm, b0, b1), torque[b0:b1], physics)


def _batch_params(PS, PM, per_env):
    """The arena's parameters as the physics kernels take them: with ``per_env`` (the
    randomized envs) all of them, one set per env (``PS`` (PS_SIZE, B), ``PM`` (n, PM_SIZE, B)),
    else the one shared set (``PS[:, 0]``, ``PM[:, :, 0]``). Compiled, ``per_env`` must be a
    constant: each vector kernel is built for one of the two forms (:func:`_build_step_kernel`)."""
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
    (the header's ``H.num_envs``, ``H.copies``): config ``C``, state-major ``W``, flags ``Bo``, the env
    index list ``pending``, observations ``obs`` and the packed parameters ``PS``, ``PM``, as
    views of ``A``. Compiled into the kernels (the one-env kernel passes the constants 1, 1,
    so that the compiler drops the loops over the batch); the core calls the same function
    uncompiled (:func:`numpy_views`) for its numpy views."""
    n, rows, size = int(A[H.n_modes]), int(A[H.rows]), int(A[H.obs_size])
    f8 = np.float64
    C = K.carve(A, int(A[H.config]), (int(A[H.config_size]),), f8)
    W = K.carve(A, int(A[H.W]), (rows, B), f8)
    Bo = K.carve(A, int(A[H.flags]), (len(FLAGS), B), np.bool_)
    pending = K.carve(A, int(A[H.pending]), (B,), np.int64)
    obs = K.carve(A, int(A[H.obs]), (B, size), np.float32)
    PS = K.carve(A, int(A[H.ps]), (K.PS_SIZE, copies), f8)
    PM = K.carve(A, int(A[H.pm]), (n, K.PM_SIZE, copies), f8)
    return C, W, Bo, pending, obs, PS, PM


def _uncompiled(function):
    """The Python function behind a numba dispatcher (itself under ``NUMBA_DISABLE_JIT``)."""
    return getattr(function, "py_func", function)


def numpy_views(A: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`arena_views` of ``A`` as numpy arrays (the function run uncompiled)."""
    return _uncompiled(arena_views)(A, int(A[H.num_envs]), int(A[H.copies]))


@njit(**INLINE)
def reset_views(A, k):
    """The reset inputs of an arena for ``k`` envs: uniforms ``u`` (rows x k), mode-1
    normals ``q1`` (k), first-noise normals (noise rows x k), actuator limits (2 x copies)
    and the steady-orbit table."""
    copies, u_rows, noise_rows = int(A[H.copies]), int(A[H.u_rows]), int(A[H.noise_rows])
    f8 = np.float64
    u = K.carve(A, int(A[H.u]), (u_rows, k), f8)
    q1 = K.carve(A, int(A[H.q1]), (k,), f8)
    noise = K.carve(A, int(A[H.reset_noise]), (noise_rows, k), f8)
    limits = K.carve(A, int(A[H.limits]), (2, copies), f8)
    table = K.carve(A, int(A[H.table]), (int(A[H.table_0]), int(A[H.table_1]), int(A[H.table_2])), f8)
    return u, q1, noise, limits, table


@njit(**INLINE)
def _step_envs(W, Bo, C, ps, pm, action, obs, physics):
    """Command, physics, checks, reward and observation of every env, block by block
    (``ps``, ``pm``: :func:`_batch_params`; ``physics``: ``K.rk4_column`` for an arena of one
    env, else ``K.rk4_columns``)."""
    B = W.shape[1]
    n = int(C[CFG.n_modes])
    r = arena_rows(C)
    base = r.torque  # the state's rows end there
    Y = W[:base]
    cs0 = W[r.cos:r.sin + 1]
    tau = W[r.tau]
    volt = W[r.voltage]
    torque = W[r.torque]
    dt = C[CFG.dt]
    n_sub = int(C[CFG.n_substeps])
    prescribed = C[CFG.prescribed] != 0.0
    cols = K.stack_empty((min(B, K.BLOCK),), np.int64)
    nan_acc = K.stack_empty((min(B, K.BLOCK),), np.float64)
    for b0 in range(0, B, K.BLOCK):  # block by block, so that each block stays in cache
        b1 = min(b0 + K.BLOCK, B)
        _command(W, Bo, C, r, action, b0, b1)
        _advance(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque, b0, b1, physics)
        m = _evaluate(W, Bo, C, r, pm, n, b0, b1, cols, nan_acc)
        _observe(W, C, r, obs, cols[:m])
    if C[CFG.delay] > 0.0:
        C[CFG.delay_pos] = (C[CFG.delay_pos] + 1.0) % C[CFG.delay]


@njit(**INLINE)
def _reset_envs(A, W, Bo, C, PM, obs, index):
    """Start episodes in the envs ``index`` from the arena's reset inputs (:func:`reset_views`):
    crank angle 2 pi u[0]; with two rows of u the speed omega_a + omega_b u[1], else omega_a;
    the mode-1 deflection sigma q1 (added to the steady orbit with "at_speed") and the first
    observation noise."""
    n = int(C[CFG.n_modes])
    r = arena_rows(C)
    w_lo, w_hi = C[CFG.orbit_lo], C[CFG.orbit_hi]
    at_speed = C[CFG.at_speed] != 0.0
    sigma, omega_a, omega_b = C[CFG.sigma], C[CFG.omega_a], C[CFG.omega_b]
    u, q1, noise, limits, table = reset_views(A, index.shape[0])
    steady = np.empty(2 * n)
    for j in range(index.shape[0]):
        b = index[j]
        theta0 = TWO_PI * u[0, j]
        omega = omega_a + omega_b * u[1, j] if u.shape[0] > 1 else omega_a
        for row in range(r.noise):
            W[row, b] = 0.0
        for row in range(Bo.shape[0]):
            Bo[row, b] = False
        W[r.theta, b] = theta0
        if at_speed:
            W[r.theta_dot, b] = omega
            orbit_state(table, w_lo, w_hi, omega, theta0, steady)
            for i in range(n):
                W[r.q + i, b] = steady[i]
                W[r.q_dot + i, b] = steady[n + i]
        W[r.q, b] += sigma * q1[j]
        W[r.omega_ref, b] = omega
        p = b if limits.shape[1] > 1 else 0
        W[r.torque_limit, b] = limits[0, p]
        W[r.voltage_limit, b] = limits[1, p]
        for m in range(noise.shape[0]):
            W[r.noise + m, b] = noise[m, j]
        W[r.w_mid, b] = _midspan(W, PM, b, n)
        K.cos_sin(W, W[r.cos:r.sin + 1], b, b + 1)
    _observe(W, C, r, obs, index)


@njit(**INLINE)
def _close(A, Bo, C, pending):
    """List the envs that are terminated or truncated in ``pending`` (ascending; branch-free:
    every index is written, the count advances on ended); with autoreset (the vector envs)
    they are the next call's resets. Returns their number."""
    k = 0
    for b in range(Bo.shape[1]):
        pending[k] = b
        k += Bo[FLAG.terminated, b] | Bo[FLAG.truncated, b]
    A[H.n_pending] = k if C[CFG.autoreset] != 0.0 else 0
    return k


def _build_array_kernels(stamp: int):
    # step_arrays and reset_arrays are separate compiled functions, not inlined, on purpose:
    # there the arena's sections arrive as array arguments. Inlined into the kernels, where
    # LLVM sees them all derived from one buffer, it cannot keep them apart and many of the
    # loops over the envs stay scalar.
    @njit(**JIT)
    def step_arrays(W, Bo, C, ps, pm, action, obs):
        stamp  # noqa: B018 (keys the numba cache, see _dependency_stamp)
        _step_envs(W, Bo, C, ps, pm, action, obs, K.rk4_columns)

    @njit(**JIT)
    def reset_arrays(A, W, Bo, C, PM, obs, index):
        stamp  # noqa: B018
        _reset_envs(A, W, Bo, C, PM, obs, index)

    return step_arrays, reset_arrays


_STAMP = _dependency_stamp()
# module globals, not closure cells of the kernels: numba keys a closure's cache entries by
# its pickled cells, and a dispatcher pickles with a per-process id (a cache miss each run)
_step_arrays, _reset_arrays = _build_array_kernels(_STAMP)


def _build_step_kernel(stamp: int, per_env: bool):
    """The step kernel for arenas whose parameters are shared (``per_env`` False) or one set
    per env (the randomized envs): built, and compiled on first use, for one form each, so
    that vector envs without randomization never compile the per-env form."""

    @njit(**JIT)
    def step_kernel(A, action):
        """One control step of the arena ``A`` of a :class:`BatchCore`: first every env is
        stepped, unless all are pending; then the pending envs (``pending[:A[H.n_pending]]``,
        with their reset inputs drawn into ``A``) start new episodes instead. Returns -1
        (nothing changed) if an action is not finite, -2 if ``action`` has the wrong size,
        else the number k of envs that terminated or truncated, listed in ``pending[:k]``."""
        stamp  # noqa: B018
        for k in range(action.shape[0]):
            if not np.isfinite(action[k]):
                return -1
        # borrowed from the caller, so views without refcounting are safe (see K.unmanaged)
        A, action = K.unmanaged(A), K.unmanaged(action)
        C, W, Bo, pending, obs, PS, PM = arena_views(A, int(A[H.num_envs]), int(A[H.copies]))
        B = W.shape[1]
        if action.shape[0] != B * int(C[CFG.n_actions]):
            return -2
        n_pending = int(A[H.n_pending])
        if n_pending < B:
            ps, pm = _batch_params(PS, PM, per_env)
            _step_arrays(W, Bo, C, ps, pm, action, obs)
        if n_pending > 0:
            _reset_arrays(A, W, Bo, C, PM, obs, pending[:n_pending])
        return _close(A, Bo, C, pending)

    return step_kernel


def _build_step_one(stamp: int):
    @njit(**JIT)
    def step_one(A, action):
        """:func:`step_kernel` of an arena of one env without autoreset (the single env): the
        same functions, compiled for a batch of the constant size 1, which leaves straight-line
        code instead of loops. The parameters are read in the per-env form, whose one column
        is the same arithmetic as the shared set: one compiled form serves the single env with
        and without randomization. Returns the step's reward, or NaN (nothing changed) if the
        action is not finite or has the wrong size (a reward is never NaN)."""
        stamp  # noqa: B018
        for k in range(action.shape[0]):
            if not np.isfinite(action[k]):
                return np.nan
        A, action = K.unmanaged(A), K.unmanaged(action)
        C, W, Bo, pending, obs, PS, PM = arena_views(A, 1, 1)
        if action.shape[0] != int(C[CFG.n_actions]):
            return np.nan
        _step_envs(W, Bo, C, PS, PM, action, obs, K.rk4_column)
        _close(A, Bo, C, pending)
        return W[arena_rows(C).reward, 0]

    return step_one


def _build_reset_kernel(stamp: int):
    @njit(**JIT)
    def reset_kernel(A):
        """Start episodes in the envs ``pending[:A[H.n_pending]]`` from the reset inputs drawn into
        the arena ``A``. Returns the number k of envs (of all) still terminated or truncated,
        listed in ``pending[:k]``."""
        stamp  # noqa: B018
        A = K.unmanaged(A)
        C, W, Bo, pending, obs, PS, PM = arena_views(A, int(A[H.num_envs]), int(A[H.copies]))
        _reset_arrays(A, W, Bo, C, PM, obs, pending[:int(A[H.n_pending])])
        return _close(A, Bo, C, pending)

    return reset_kernel


step_kernel = _build_step_kernel(_STAMP, False)
step_kernel_per_env = _build_step_kernel(_STAMP, True)
step_one = _build_step_one(_STAMP)
reset_kernel = _build_reset_kernel(_STAMP)


def step_kernel_for(per_env: bool):
    """:func:`step_kernel` for arenas with one parameter set per env (``per_env``, the
    randomized envs) or a shared one."""
    return step_kernel_per_env if per_env else step_kernel


@functools.cache
def step_one_f32():
    """:func:`step_one` for a float32 action of any layout, as the compiled function itself:
    called without numba's dispatcher, whose type resolution is a sixth of a single env's
    step. The caller guarantees the types: a C-contiguous float64 arena and a 1-D float32
    action (anything else would be misread). Compiled, or loaded from the cache, once."""
    compile_for = getattr(step_one, "compile", None)  # None under NUMBA_DISABLE_JIT
    entry = compile_for(types.float64(types.float64[::1], types.float32[:])) if compile_for else None
    return entry if callable(entry) else step_one  # numba's compile returns it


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
    is one compiled call with two array arguments: each array argument costs numba an
    unboxing, which for a small batch is more than its physics.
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
        self.measured = lay.measured
        self.noise_rows = len(self.measured) if config["obs_noise"] > 0 else 0
        self.rows = python_rows(self.n, self.n_act, self.delay, self.noise_rows)
        self.base = self.rows.torque  # rows of the physical state
        self.randomize = config["randomize"]
        self.per_env = bool(self.randomize)  # one parameter set per env (step_kernel_for)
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
        rows, size = self.rows.end, self.layout.size
        u_rows = 1 if self._omega_range is None else 2
        sizes = {H.config: len(C), H.W: rows * B, H.flags: _words(len(FLAGS) * B, 8), H.pending: B, H.obs: _words(B * size, 2),
                 H.ps: copies * K.PS_SIZE, H.pm: copies * self.n * K.PM_SIZE, H.u: u_rows * B, H.q1: B,
                 H.reset_noise: self.noise_rows * B, H.limits: 2 * copies, H.table: table.size}
        header = np.zeros(len(HEADER))
        header[[H.num_envs, H.n_modes, H.copies, H.rows, H.obs_size]] = B, self.n, copies, rows, size
        header[[H.u_rows, H.noise_rows, H.config_size]] = u_rows, self.noise_rows, len(C)
        header[[H.table_0, H.table_1, H.table_2]] = table.shape
        offset = _words(len(HEADER), 8) * 8
        for slot, size_words in sizes.items():
            header[slot] = offset
            offset += _words(size_words, 8) * 8
        A = np.zeros(offset)
        A[:len(HEADER)] = header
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
        self._noise = self.W[self.rows.noise:]
        self._draw_views: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._step_kernel = step_kernel_for(self.per_env)

    _VIEWS = ("C", "W", "Bo", "pending", "obs", "PS", "PM", "limits", "outputs", "_noise", "_draw_views",
              "_step_kernel")

    def output_bytes(self) -> tuple[memoryview, int]:
        """For a batch of one: a memoryview of the arena's bytes from the first row of ``W``
        through the flags (``W`` and ``Bo`` are neighbours), and where the flags start in it:
        ``view.tobytes()`` is a snapshot of a step's outputs in one copy."""
        if self.num_envs != 1:
            raise ValueError("output_bytes is for a batch of one env")
        w0, bo0 = int(self.A[H.W]), int(self.A[H.flags])
        return memoryview(self.A.view(np.uint8)[8 * w0:8 * bo0 + len(FLAGS)]), 8 * (bo0 - w0)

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
        c = np.zeros(CONFIG_SIZE)
        c[CFG.dt], c[CFG.n_substeps], c[CFG.prescribed] = self.dt, self.n_sub, float(self.prescribed)
        c[CFG.action_bound], c[CFG.n_actions], c[CFG.n_modes] = action_bound(cfg["ideal_actuators"]), self.n_act, self.n
        c[CFG.delay], c[CFG.delay_pos] = self.delay, 0.0
        c[CFG.w_scale], c[CFG.w_fail] = w_scale, w_fail
        c[CFG.weights:CFG.weights + N_TERMS] = [w.get(name, 0.0) for name in REWARD_TERMS]
        c[CFG.c_fail] = self.worst_step_cost
        c[CFG.penalty_steps] = self.penalty_steps
        c[CFG.obs_noise] = cfg["obs_noise"]
        c[CFG.max_speed] = min(tasks.OBS_LIMIT * p.omega_1, MAX_ANGLE_PER_SUBSTEP * self.n_sub / self.dt)
        c[CFG.q_max], c[CFG.q_dot_max] = min(p.l, tasks.OBS_LIMIT * p.r), tasks.OBS_LIMIT * p.r * p.omega_1
        c[CFG.n_measured] = len(self.measured)
        c[CFG.autoreset], c[CFG.at_speed] = float(self.autoreset), float(self.orbits is not None)
        if self.orbits is not None:
            c[CFG.orbit_lo], c[CFG.orbit_hi] = self.orbits.speed_span
        c[CFG.sigma] = float(cfg["initial_deflection"])
        w1 = p.omega_1
        if self._omega_range is None:
            c[CFG.omega_a], c[CFG.omega_b] = cfg["omega_ref"] * w1, 0.0
        else:
            lo, hi = self._omega_range
            c[CFG.omega_a], c[CFG.omega_b] = lo, hi - lo
        high = lay.bounds(cfg["obs_noise"], cfg["ideal_actuators"])[1].astype(np.float64)
        c = np.concatenate([c, self.measured.astype(np.float64), high[self.measured], lay.packed])
        self._c_horizon(c, horizon)
        return c

    @property
    def worst_step_cost(self) -> float:
        """c_fail: the cost of a step at the worst value of each term short of failure
        (:func:`~slidercrank_env.envs.tasks.worst_step_cost`)."""
        return tasks.worst_step_cost(self.config["reward_weights"])

    @property
    def penalty_steps(self) -> int:
        """K of the failure penalty: the steps of a default episode, round(5 s / dt)."""
        return max(1, round(EPISODE_SECONDS / self.dt))

    @staticmethod
    def _c_horizon(c: np.ndarray, horizon: int | None) -> None:
        if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer))
                                    or horizon < 1):
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {horizon!r}")
        c[CFG.horizon] = 0.0 if horizon is None else float(horizon)

    # ----- reset ---------------------------------------------------------------
    def reset(self, index: np.ndarray, rng: np.random.Generator) -> int:
        """Start new episodes in the envs ``index`` (sorted int64 array). Returns the number
        of envs (of all) still terminated or truncated (with autoreset, reset in the next step)."""
        k = len(index)
        self.pending[:k] = index
        self.A[H.n_pending] = k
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
        """Rows of ``W`` an info reads: the physical state and the step's outputs."""
        return self.rows.memory

    def state(self, b: int = 0) -> np.ndarray:
        """Physical state y of env b (copy), SI."""
        return self.W[:self.base, b].copy()

    def speed_range(self) -> tuple[float, float]:
        return speed_range(self.config, self.params.omega_1)
