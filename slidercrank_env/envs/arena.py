"""The named layout of a :class:`~slidercrank_env.envs.core.BatchCore` arena.

A batch of B envs lives in one float64 array, the arena, so that a step is one compiled
call with two array arguments. Every quantity in it has a name, declared here once and
read by the compiled kernels and the Python side alike:

- :data:`HEADER`: the arena's first words, counts and the offsets of its sections;
- :data:`CONFIG`: the slots of the task configuration vector (weights last, one per
  reward term of :data:`~slidercrank_env.envs.tasks.REWARD_TERMS`);
- :func:`rows_of`: the rows of ``W``, the state-major table of the envs (one column per
  env): the physical state, the step's outputs (contiguous: an info is one copy), then the
  inputs and memory;
- :data:`FLAG`: the rows of ``Bo``, the boolean table (terminated, truncated, ...).

Kernels write ``W[r.w_mid, b]``, ``C[CFG.dt]``, ``Bo[FLAG.failure, b]``; ``CFG``, ``FLAG`` and
``H`` are integer enums of the slot numbers (compile-time constants; numba drops stores
through a refcount-free view indexed by a constant named tuple's field, not by an enum's),
``r`` the :class:`Rows` of the arena's sizes.
"""

from __future__ import annotations

from collections import namedtuple
from enum import IntEnum

from numba import njit

from .tasks import REWARD_TERMS

INLINE = dict(cache=True, error_model="numpy", nogil=True, inline="always")

HEADER = ("num_envs", "n_modes", "copies", "rows", "obs_size", "n_pending", "u_rows", "noise_rows", "table_0",
          "table_1", "table_2", "config_size", "config", "W", "flags", "pending", "obs", "ps", "pm", "u", "q1",
          "reset_noise", "limits", "table")
#: Word of each header field.
H = IntEnum("H", [(name, i) for i, name in enumerate(HEADER)])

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
#: Row of each flag in ``Bo``.
FLAG = IntEnum("FLAG", [(name, i) for i, name in enumerate(FLAGS)])

OUTPUTS = ("torque", "voltage", "w_mid", "t", "omega_ref", "reward")
#: Rows of a step's outputs after the physical state: OUTPUTS, then one per reward term.
N_OUTPUTS = len(OUTPUTS) + len(REWARD_TERMS)

Rows = namedtuple("Rows", (
    "theta", "q", "theta_dot", "q_dot",                                 # the state [theta, q, theta_dot, q_dot]
    *OUTPUTS, "terms",                                                  # the outputs: an info is W[:memory]
    "memory", "tau", "steps", "torque_limit", "voltage_limit", "cos", "sin",
    "action", "action_before", "delay_line", "noise", "end"))


@njit(**INLINE)
def rows_of(n_modes, n_actions, delay, noise_rows):
    """Row of each quantity of ``W`` (array quantities: their first row) for rods of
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


def python_rows(n_modes: int, n_actions: int, delay: int, noise_rows: int) -> Rows:
    """:func:`rows_of` run as Python (the same function, uncompiled)."""
    return getattr(rows_of, "py_func", rows_of)(n_modes, n_actions, delay, noise_rows)
