"""The one batched step shared by every slider-crank environment, compiled.

A control step is ONE compiled call, :func:`step_kernel` (arena, action), on the arena of a
:class:`~.core.BatchCore` (its layout: :mod:`.arena`): clip and scale the actions, pass them
through the delay line, advance the physics (``physics.kernels.rk4_run``, the project's
only dynamics), then per env the divergence checks, the task's reward terms, reward and
failure and the observation (:mod:`.tasks`); with autoreset (the vector envs) the envs
that ended in the previous step are reset in the same call, from random draws the core
has written into the arena. No Python or numpy work per env. The single env calls
:func:`step_one`, the same functions compiled for a batch of the constant size 1
(straight-line code instead of loops over the batch), and the one-column physics
(``kernels.rk4_column``). The physics is not inlined: every kernel calls one of its two
compiled forms, so that a first start compiles it once per form.

The kernels read the arena's sections by name: the header ``arena[HEAD.<field>]``, the
configuration ``config[CFG.<field>]``, the envs' ``table[r.<quantity>, b]`` (``r`` =
:func:`arena_rows`) and ``flags[FLAG.<flag>, b]``.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit, types
from numba.extending import overload

from .._jit import INLINE, JIT, dependency_stamp, fixed_tuple, stack_empty, unmanaged
from ..physics import kernels as K
from .actions import clip_action
from .arena import CFG, CONFIG_SIZE, FLAG, HEAD, arena_views, reset_views, rows_of
from .starting import orbit_state
from .tasks import REWARD_TERMS, Task, encode_columns, failure, reward, reward_terms

N_TERMS = len(REWARD_TERMS)
TWO_PI = 2 * math.pi


@njit(**INLINE)
def _command(table, flags, config, r, action, b0, b1):
    """Clip the actions of the envs b0 <= b < b1 into ``r.action`` (keeping the step
    before's in ``r.action_before``), pass them through the delay line and set the torque
    and voltage inputs. One pass per action channel with a branch-free body, so that the
    loops over the envs vectorize."""
    n_act = int(config[CFG.n_actions])
    bound = config[CFG.action_bound]
    delay = int(config[CFG.delay])
    ring = r.delay_line + int(config[CFG.delay_pos]) * n_act
    for b in range(b0, b1):
        table[r.tau, b] = 0.0
        flags[FLAG.saturated, b] = False
    for j in range(n_act):
        last = j == n_act - 1
        out = r.voltage if last else r.tau
        lim = r.voltage_limit if last else r.torque_limit
        for b in range(b0, b1):
            x = action[b * n_act + j]  # finite: checked before
            a = clip_action(x, bound)
            flags[FLAG.saturated, b] = flags[FLAG.saturated, b] | (x > bound) | (x < -bound)
            table[r.action_before + j, b] = table[r.action + j, b]
            table[r.action + j, b] = a
        if delay > 0:
            for b in range(b0, b1):
                applied = table[ring + j, b]
                table[ring + j, b] = table[r.action + j, b]
                table[out, b] = applied * table[lim, b]
        else:
            for b in range(b0, b1):
                table[out, b] = table[r.action + j, b] * table[lim, b]


@njit(**INLINE)
def _observe(table, config, r, obs, cols):
    """Encode the observations of the envs ``cols`` (plus noise on the measured
    channels, clipped to the observation bounds) into their rows of ``obs``."""
    n_act = int(config[CFG.n_actions])
    n_meas = int(config[CFG.n_measured])
    encode_columns(obs, table, cols, r.cos, r.omega_ref, r.action, n_act, config, CONFIG_SIZE + 2 * n_meas)
    sigma = config[CFG.obs_noise]
    if sigma > 0.0:
        for m in range(n_meas):
            i = int(config[CONFIG_SIZE + m])
            hi = config[CONFIG_SIZE + n_meas + m]
            for k in range(cols.shape[0]):
                b = cols[k]
                v = obs[b, i] + sigma * table[r.noise + m, b]
                v = v if v < hi else hi  # selects, not min/max (branches)
                obs[b, i] = v if v > -hi else -hi


@njit(**INLINE)
def _views(arena):
    """:func:`~.arena.arena_views` of an arena of any size, as its header gives it."""
    return arena_views(arena, int(arena[HEAD.num_envs]), int(arena[HEAD.copies]))


@njit(**INLINE)
def arena_rows(config):
    """The :class:`~.arena.Rows` of ``table`` for the configuration vector ``config``."""
    n_noise = int(config[CFG.n_measured]) if config[CFG.obs_noise] > 0.0 else 0
    return rows_of(int(config[CFG.n_modes]), int(config[CFG.n_actions]), int(config[CFG.delay]), n_noise)


@njit(**INLINE)
def _midspan(table, mode_params, b, n):
    p = b if mode_params.shape[2] > 1 else 0
    w = 0.0
    for i in range(n):
        w += mode_params[i, K.PM_MID, p] * table[1 + i, b]
    return w


@njit(**INLINE)
def task_of(config):
    """The :class:`~slidercrank_env.envs.tasks.Task` of the configuration vector ``config``."""
    w = CFG.weights
    return Task(tracking=config[CFG.prescribed] == 0.0, n_actions=int(config[CFG.n_actions]),
                w_scale=config[CFG.w_scale], w_fail=config[CFG.w_fail], c_fail=config[CFG.c_fail],
                penalty_steps=config[CFG.penalty_steps],
                weights=fixed_tuple(config[w:w + N_TERMS], N_TERMS))


@njit(**INLINE)
def _diverged(table, flags, config, r, n, b0, b1, nan_acc):
    """Flag the envs b0 <= b < b1 whose state is not finite or out of the model's range
    (``nan_acc`` (>= b1 - b0,) is left 0 where the state is finite, NaN where not)."""
    max_speed, q_max, qd_max = config[CFG.max_speed], config[CFG.q_max], config[CFG.q_dot_max]
    for b in range(b0, b1):
        nan_acc[b - b0] = 0.0
    for i in range(2 * (n + 1)):  # 0 where the state is finite, NaN where not
        for b in range(b0, b1):
            nan_acc[b - b0] += 0.0 * table[i, b]
    for b in range(b0, b1):
        flags[FLAG.diverged, b] = (nan_acc[b - b0] != 0.0) | (abs(table[r.theta_dot, b]) > max_speed)
    for i in range(n):
        for b in range(b0, b1):
            flags[FLAG.diverged, b] = (flags[FLAG.diverged, b] | (abs(table[r.q + i, b]) > q_max)
                                       | (abs(table[r.q_dot + i, b]) > qd_max))


@njit(**INLINE)
def _evaluate(table, flags, config, r, pm, n, b0, b1, cols, nan_acc):
    """After the physics, for the envs b0 <= b < b1: step count and time, the divergence and
    failure checks, reward terms, reward (:mod:`.tasks`) and truncation. Writes the indices
    of the envs that did not diverge (whose observation is to be updated) into ``cols``;
    returns their number. Row by row over the envs, so that the loops vectorize; the
    configuration is read into locals once (table and config could alias)."""
    task = task_of(config)
    dt, horizon = config[CFG.dt], config[CFG.horizon]
    for b in range(b0, b1):
        steps = table[r.steps, b] + 1.0
        table[r.steps, b] = steps
        table[r.t, b] = steps * dt
        table[r.w_mid, b] = 0.0
    K.cos_sin(table, table[r.cos:r.sin + 1], b0, b1)
    _diverged(table, flags, config, r, n, b0, b1, nan_acc)
    _midspans(table, pm, n, r.w_mid, b0, b1)
    reward_terms(table, r, task, b0, b1)
    for b in range(b0, b1):
        failed = (nan_acc[b - b0] == 0.0) & failure(table[r.w_mid, b], task)
        ended = flags[FLAG.diverged, b] | failed
        table[r.reward, b] = reward(table, r, task, b, ended)
        flags[FLAG.failure, b] = failed
        flags[FLAG.terminated, b] = ended
        flags[FLAG.truncated, b] = (horizon > 0.0) & (table[r.steps, b] >= horizon)
    m = 0
    for b in range(b0, b1):
        cols[m] = b
        m += 0 if flags[FLAG.diverged, b] else 1
    return m


@njit(**INLINE)
def _midspans(table, pm, n, row, b0, b1):
    """table[row, b] += midspan deflection of env b, b0 <= b < b1 (the row starts at 0): the
    sum of :func:`_midspan`, in the same order, one mode at a time (``pm`` as in
    :func:`_batch_params`)."""
    for i in range(n):
        for b in range(b0, b1):
            table[row, b] += K.mode_par(pm, i, K.PM_MID, b) * table[1 + i, b]


@njit(**INLINE)
def _advance(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque, b0, b1, physics):
    """Physics of the envs b0 <= b < b1 in one RK4 call, the parameters shared or one set
    per env (:func:`_batch_params`); ``physics``: the compiled form (``K.rk4_run``)."""
    K.rk4_run(Y[:, b0:b1], cs0[:, b0:b1], tau[b0:b1], volt[b0:b1], dt, n_sub, prescribed,
              K.ps_columns(ps, b0, b1), K.pm_columns(pm, b0, b1), torque[b0:b1], physics)


def _batch_params(scalar_params, mode_params, per_env):
    """The arena's parameters as the physics kernels take them (``ps``, ``pm``): with
    ``per_env`` (the randomized envs) all of them, one set per env (``scalar_params``
    (PS_SIZE, B), ``mode_params`` (n, PM_SIZE, B)), else the one shared set
    (``scalar_params[:, 0]``, ``mode_params[:, :, 0]``). Compiled, ``per_env`` must be a
    constant: each vector kernel is built for one of the two forms (:func:`_build_step_kernel`)."""
    return (scalar_params, mode_params) if per_env else (scalar_params[:, 0], mode_params[:, :, 0])


@overload(_batch_params, inline="always")
def _batch_params_impl(scalar_params, mode_params, per_env):
    if isinstance(per_env, types.BooleanLiteral):
        if per_env.literal_value:
            return lambda scalar_params, mode_params, per_env: (scalar_params, mode_params)
        return lambda scalar_params, mode_params, per_env: (scalar_params[:, 0], mode_params[:, :, 0])


@njit(**INLINE)
def _step_envs(table, flags, config, ps, pm, action, obs, physics):
    """Command, physics, checks, reward and observation of every env, block by block
    (``ps``, ``pm``: :func:`_batch_params`; ``physics``: ``K.rk4_column`` for an arena of one
    env, else ``K.rk4_columns``)."""
    B = table.shape[1]
    n = int(config[CFG.n_modes])
    r = arena_rows(config)
    base = r.torque  # the state's rows end there
    Y = table[:base]
    cs0 = table[r.cos:r.sin + 1]
    tau = table[r.tau]
    volt = table[r.voltage]
    torque = table[r.torque]
    dt = config[CFG.dt]
    n_sub = int(config[CFG.n_substeps])
    prescribed = config[CFG.prescribed] != 0.0
    cols = stack_empty((min(B, K.BLOCK),), np.int64)
    nan_acc = stack_empty((min(B, K.BLOCK),), np.float64)
    for b0 in range(0, B, K.BLOCK):  # block by block, so that each block stays in cache
        b1 = min(b0 + K.BLOCK, B)
        _command(table, flags, config, r, action, b0, b1)
        _advance(Y, cs0, tau, volt, dt, n_sub, prescribed, ps, pm, torque, b0, b1, physics)
        m = _evaluate(table, flags, config, r, pm, n, b0, b1, cols, nan_acc)
        _observe(table, config, r, obs, cols[:m])
    if config[CFG.delay] > 0.0:
        config[CFG.delay_pos] = (config[CFG.delay_pos] + 1.0) % config[CFG.delay]


@njit(**INLINE)
def _reset_envs(arena, table, flags, config, mode_params, obs, index):
    """Start episodes in the envs ``index`` from the arena's reset inputs (:func:`~.arena.reset_views`):
    crank angle 2 pi u[0]; with two rows of u the speed omega_a + omega_b u[1], else omega_a;
    the mode-1 deflection sigma q1 (added to the steady orbit with "at_speed") and the first
    observation noise."""
    n = int(config[CFG.n_modes])
    r = arena_rows(config)
    w_lo, w_hi = config[CFG.orbit_lo], config[CFG.orbit_hi]
    at_speed = config[CFG.at_speed] != 0.0
    sigma, omega_a, omega_b = config[CFG.sigma], config[CFG.omega_a], config[CFG.omega_b]
    u, q1, noise, limits, orbits = reset_views(arena, index.shape[0])
    steady = np.empty(2 * n)
    for j in range(index.shape[0]):
        b = index[j]
        theta0 = TWO_PI * u[0, j]
        omega = omega_a + omega_b * u[1, j] if u.shape[0] > 1 else omega_a
        for row in range(r.noise):
            table[row, b] = 0.0
        for row in range(flags.shape[0]):
            flags[row, b] = False
        table[r.theta, b] = theta0
        if at_speed:
            table[r.theta_dot, b] = omega
            orbit_state(orbits, w_lo, w_hi, omega, theta0, steady)
            for i in range(n):
                table[r.q + i, b] = steady[i]
                table[r.q_dot + i, b] = steady[n + i]
        table[r.q, b] += sigma * q1[j]
        table[r.omega_ref, b] = omega
        p = b if limits.shape[1] > 1 else 0
        table[r.torque_limit, b] = limits[0, p]
        table[r.voltage_limit, b] = limits[1, p]
        for m in range(noise.shape[0]):
            table[r.noise + m, b] = noise[m, j]
        table[r.w_mid, b] = _midspan(table, mode_params, b, n)
        K.cos_sin(table, table[r.cos:r.sin + 1], b, b + 1)
    _observe(table, config, r, obs, index)


@njit(**INLINE)
def _close(arena, flags, config, pending):
    """List the envs that are terminated or truncated in ``pending`` (ascending; branch-free:
    every index is written, the count advances on ended); with autoreset (the vector envs)
    they are the next call's resets. Returns their number."""
    k = 0
    for b in range(flags.shape[1]):
        pending[k] = b
        k += flags[FLAG.terminated, b] | flags[FLAG.truncated, b]
    arena[HEAD.n_pending] = k if config[CFG.autoreset] != 0.0 else 0
    return k


def _build_array_kernels(stamp: int):
    # step_arrays and reset_arrays are separate compiled functions, not inlined, on purpose:
    # there the arena's sections arrive as array arguments. Inlined into the kernels, where
    # LLVM sees them all derived from one buffer, it cannot keep them apart and many of the
    # loops over the envs stay scalar.
    @njit(**JIT)
    def step_arrays(table, flags, config, ps, pm, action, obs):
        stamp  # noqa: B018 (keys the numba cache, see _STAMP)
        _step_envs(table, flags, config, ps, pm, action, obs, K.rk4_columns)

    @njit(**JIT)
    def reset_arrays(arena, table, flags, config, mode_params, obs, index):
        stamp  # noqa: B018
        _reset_envs(arena, table, flags, config, mode_params, obs, index)

    return step_arrays, reset_arrays


# numba's cache tracks only this file: the stamp of the modules compiled into the kernels,
# held in their closures, keys their cache entries, so that a change there recompiles them
_STAMP = dependency_stamp(__name__)
# module globals, not closure cells of the kernels: numba keys a closure's cache entries by
# its pickled cells, and a dispatcher pickles with a per-process id (a cache miss each run)
_step_arrays, _reset_arrays = _build_array_kernels(_STAMP)


def _build_step_kernel(stamp: int, per_env: bool):
    """The step kernel for arenas whose parameters are shared (``per_env`` False) or one set
    per env (the randomized envs): built, and compiled on first use, for one form each, so
    that vector envs without randomization never compile the per-env form."""

    @njit(**JIT)
    def step_kernel(arena, action):
        """One control step of the ``arena`` of a :class:`~.core.BatchCore`: first every env is
        stepped, unless all are pending; then the pending envs (``pending[:arena[HEAD.n_pending]]``,
        with their reset inputs drawn into the arena) start new episodes instead. Returns -1
        (nothing changed) if an action is not finite, -2 if ``action`` has the wrong size,
        else the number k of envs that terminated or truncated, listed in ``pending[:k]``."""
        stamp  # noqa: B018
        for k in range(action.shape[0]):
            if not np.isfinite(action[k]):
                return -1
        # borrowed from the caller, so views without refcounting are safe (see _jit.unmanaged)
        arena, action = unmanaged(arena), unmanaged(action)
        config, table, flags, pending, obs, scalar_params, mode_params = _views(arena)
        B = table.shape[1]
        if action.shape[0] != B * int(config[CFG.n_actions]):
            return -2
        n_pending = int(arena[HEAD.n_pending])
        if n_pending < B:
            ps, pm = _batch_params(scalar_params, mode_params, per_env)
            _step_arrays(table, flags, config, ps, pm, action, obs)
        if n_pending > 0:
            _reset_arrays(arena, table, flags, config, mode_params, obs, pending[:n_pending])
        return _close(arena, flags, config, pending)

    return step_kernel


def _build_step_one(stamp: int):
    @njit(**JIT)
    def step_one(arena, action):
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
        arena, action = unmanaged(arena), unmanaged(action)
        config, table, flags, pending, obs, scalar_params, mode_params = arena_views(arena, 1, 1)
        if action.shape[0] != int(config[CFG.n_actions]):
            return np.nan
        _step_envs(table, flags, config, scalar_params, mode_params, action, obs, K.rk4_column)
        _close(arena, flags, config, pending)
        return table[arena_rows(config).reward, 0]

    return step_one


def _build_reset_kernel(stamp: int):
    @njit(**JIT)
    def reset_kernel(arena):
        """Start episodes in the envs ``pending[:arena[HEAD.n_pending]]`` from the reset inputs
        drawn into the arena. Returns the number k of envs (of all) still terminated or truncated,
        listed in ``pending[:k]``."""
        stamp  # noqa: B018
        arena = unmanaged(arena)
        config, table, flags, pending, obs, scalar_params, mode_params = _views(arena)
        _reset_arrays(arena, table, flags, config, mode_params, obs, pending[:int(arena[HEAD.n_pending])])
        return _close(arena, flags, config, pending)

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
