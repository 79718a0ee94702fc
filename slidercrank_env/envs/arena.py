"""The named layout of a :class:`~slidercrank_env.envs.core.BatchCore` arena.

A batch of B envs lives in one float64 array, the arena, so that a step is one compiled
call with two array arguments. Every quantity in it has a name, declared here once and
read by the compiled kernels and the Python side alike:

- :data:`HEADER`: the arena's first words, counts and the offsets of its sections;
- :data:`CONFIG`: the slots of the task configuration vector ``config`` (weights last,
  one per reward term of :data:`~slidercrank_env.envs.tasks.REWARD_TERMS`);
- :func:`rows_of`: the rows of ``table``, the state-major table of the envs (one column
  per env): the physical state, the step's outputs (contiguous: an info is one copy),
  then the inputs and memory;
- :data:`FLAG`: the rows of ``flags``, the boolean table (terminated, truncated, ...).

Kernels write ``table[r.w_mid, b]``, ``config[CFG.dt]``, ``flags[FLAG.failure, b]``; ``CFG``,
``FLAG`` and ``HEAD`` are integer enums of the slot numbers (compile-time constants; numba
drops stores through a refcount-free view indexed by a constant named tuple's field, not
by an enum's), ``r`` the :class:`Rows` of the arena's sizes. :func:`arena_views` cuts the
sections out, compiled in the kernels and as plain numpy in the core (:func:`python_views`),
so both see the same layout.
"""

from __future__ import annotations

from collections import namedtuple
from enum import IntEnum

import numpy as np
from numba import njit

from .._jit import INLINE, carve
from ..physics.kernels import PM_SIZE, PS_SIZE
from .tasks import REWARD_TERMS

#: The header: counts (the steady-orbit table's shape is orbit_speeds x orbit_angles x
#: orbit_states), then the word offset of each section.
HEADER = ("num_envs", "n_modes", "copies", "rows", "obs_size", "n_pending", "u_rows", "noise_rows", "orbit_speeds",
          "orbit_angles", "orbit_states", "config_size", "config", "table", "flags", "pending", "obs", "scalar_params",
          "mode_params", "u", "q1", "reset_noise", "limits", "orbits")
#: Word of each header field.
HEAD = IntEnum("HEAD", [(name, i) for i, name in enumerate(HEADER)])

CONFIG = ("dt", "n_substeps", "prescribed", "action_bound", "n_actions", "n_modes", "delay", "delay_pos", "horizon",
          "w_scale", "w_fail", "c_fail", "obs_noise", "max_speed", "q_max", "q_dot_max", "n_measured",
          "penalty_steps", "orbit_lo", "orbit_hi", "autoreset", "at_speed", "sigma", "omega_a", "omega_b",
          "weights")
#: Slot of each configuration field; ``weights`` is the first of one slot per reward term.
CFG = IntEnum("CFG", [(name, i) for i, name in enumerate(CONFIG)])
#: Slots of the fixed part of the configuration vector (then: measured channels, their
#: observation bounds, the packed observation spec).
CONFIG_SIZE = len(CONFIG) - 1 + len(REWARD_TERMS)

FLAGS = ("terminated", "truncated", "saturated", "diverged", "failure")
#: Row of each flag in ``flags``.
FLAG = IntEnum("FLAG", [(name, i) for i, name in enumerate(FLAGS)])

OUTPUTS = ("torque", "voltage", "w_mid", "t", "omega_ref", "reward")
#: Rows of a step's outputs after the physical state: OUTPUTS, then one per reward term.
N_OUTPUTS = len(OUTPUTS) + len(REWARD_TERMS)

Rows = namedtuple("Rows", (
    "theta", "q", "theta_dot", "q_dot",                                 # the state [theta, q, theta_dot, q_dot]
    *OUTPUTS, "terms",                                                  # the outputs: an info is table[:memory]
    "memory", "tau", "steps", "torque_limit", "voltage_limit", "cos", "sin",
    "action", "action_before", "delay_line", "noise", "end"))


@njit(**INLINE)
def rows_of(n_modes, n_actions, delay, noise_rows):
    """Row of each quantity of ``table`` (array quantities: their first row) for rods of
    ``n_modes`` modes, ``n_actions`` action channels, a delay line of ``delay`` steps and
    ``noise_rows`` rows of observation noise; ``end`` is the number of rows.

    ``q``, ``q_dot``: n_modes rows; ``terms``: one row per reward term; ``action``: the
    clipped command of this step (the observation's previous action), ``action_before``
    the one of the step before; ``delay_line``: delay x n_actions rows; ``cos``, ``sin``
    of theta, kept from the observation as the start of the next step's integration."""
    N = n_modes + 1
    out = 2 * N
    mem = out + N_OUTPUTS
    action = mem + 6
    delay_line = action + 2 * n_actions
    noise = delay_line + delay * n_actions
    return Rows(theta=0, q=1, theta_dot=N, q_dot=N + 1,
                torque=out, voltage=out + 1, w_mid=out + 2, t=out + 3, omega_ref=out + 4, reward=out + 5,
                terms=out + len(OUTPUTS),
                memory=mem, tau=mem, steps=mem + 1, torque_limit=mem + 2, voltage_limit=mem + 3, cos=mem + 4,
                sin=mem + 5, action=action, action_before=action + n_actions, delay_line=delay_line, noise=noise,
                end=noise + noise_rows)


@njit(**INLINE)
def arena_views(arena, B, copies):
    """The sections of an arena of B envs and ``copies`` parameter sets (the header's
    ``num_envs``, ``copies``) as views: the configuration vector ``config``, the envs'
    ``table``, ``flags``, the env index list ``pending``, the observations ``obs`` and the
    packed parameters ``scalar_params`` (PS_SIZE, copies), ``mode_params`` (n, PM_SIZE,
    copies). The one-env kernel passes the constants 1, 1, so that the compiler drops the
    loops over the batch."""
    n, rows, size = int(arena[HEAD.n_modes]), int(arena[HEAD.rows]), int(arena[HEAD.obs_size])
    f8 = np.float64
    config = carve(arena, int(arena[HEAD.config]), (int(arena[HEAD.config_size]),), f8)
    table = carve(arena, int(arena[HEAD.table]), (rows, B), f8)
    flags = carve(arena, int(arena[HEAD.flags]), (len(FLAGS), B), np.bool_)
    pending = carve(arena, int(arena[HEAD.pending]), (B,), np.int64)
    obs = carve(arena, int(arena[HEAD.obs]), (B, size), np.float32)
    scalar_params = carve(arena, int(arena[HEAD.scalar_params]), (PS_SIZE, copies), f8)
    mode_params = carve(arena, int(arena[HEAD.mode_params]), (n, PM_SIZE, copies), f8)
    return config, table, flags, pending, obs, scalar_params, mode_params


@njit(**INLINE)
def reset_views(arena, k):
    """The reset inputs of an arena for ``k`` envs: uniforms ``u`` (rows x k), mode-1
    normals ``q1`` (k), first-noise normals (noise rows x k), actuator limits (2 x copies)
    and the steady-orbit table."""
    copies, u_rows, noise_rows = int(arena[HEAD.copies]), int(arena[HEAD.u_rows]), int(arena[HEAD.noise_rows])
    f8 = np.float64
    u = carve(arena, int(arena[HEAD.u]), (u_rows, k), f8)
    q1 = carve(arena, int(arena[HEAD.q1]), (k,), f8)
    noise = carve(arena, int(arena[HEAD.reset_noise]), (noise_rows, k), f8)
    limits = carve(arena, int(arena[HEAD.limits]), (2, copies), f8)
    shape = (int(arena[HEAD.orbit_speeds]), int(arena[HEAD.orbit_angles]), int(arena[HEAD.orbit_states]))
    orbits = carve(arena, int(arena[HEAD.orbits]), shape, f8)
    return u, q1, noise, limits, orbits


def _python(function):
    """The Python function behind a numba dispatcher (itself under ``NUMBA_DISABLE_JIT``)."""
    return getattr(function, "py_func", function)


def python_rows(n_modes: int, n_actions: int, delay: int, noise_rows: int) -> Rows:
    """:func:`rows_of` run as Python (the same function, uncompiled)."""
    return _python(rows_of)(n_modes, n_actions, delay, noise_rows)


def python_views(arena: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`arena_views` of ``arena`` as numpy arrays (the function run uncompiled)."""
    return _python(arena_views)(arena, int(arena[HEAD.num_envs]), int(arena[HEAD.copies]))


def python_reset_views(arena: np.ndarray, k: int) -> tuple[np.ndarray, ...]:
    """:func:`reset_views` of ``arena`` for ``k`` envs as numpy arrays."""
    return _python(reset_views)(arena, k)
