"""The tasks: what the agent sees, what a step is rewarded for and when an episode fails.

This is the module to edit for a new reward term or a new observation channel (recipes:
docs/extending.md). It reads top-down in three parts, each declared once; the rest of the
package reads the declarations.

**Reward.** Per step, with k the step number and K the steps of a default episode:

    r = -sum_i w_i term_i,   or on failure / divergence   r = -c_fail max(K - k + 1, 1)

with ``c_fail = sum_i w_i WORST[i]`` (the worst cost of a surviving step). The term
names (``TERM_FORMULAS``) give the info's ``reward_terms`` keys, the rows of the step's
outputs, the slots of the weights and the rows of the env docstrings' reward tables
(:func:`reward_table`); ``DEFAULT_WEIGHTS`` gives the valid ``reward_weights`` keys of
each task (docs/model.md and the env docstrings give the why).

**Termination.** An episode fails when the rod's mid-span deflection leaves the
small-deflection bound |w(l/2)| > l / 10 (:func:`failure`); it also ends when the state
diverges (non-finite, a normalised state channel beyond ``OBS_LIMIT``, or the crank too
fast for the sub-steps; checked by the core).

**Observation.** What the agent sees, normalised, in float32; two kinds, both with the
crank angle as (cos θ, sin θ):

- ``"state"``: the full state, each channel divided by its natural scale (crank length
  ``r`` for deflections, ``ω1`` for rates).
- ``"sensors"``: only what hardware measures: the crank encoder (angle and speed) and a
  strain gauge at mid-span, ``strain = (t_b/2) w''(l/2)`` (docs/model.md §2-4), scaled by
  ``(t_b/2) (π/l)² r``, the strain of mode 1 at ``q_1 = r``; with one mode the scaled
  strain is ``-q_1/r``.

Both end with the previous (clipped) action, and SliderCrank-v0 includes the reference
speed ω_ref. :class:`ObservationLayout` declares the channels (names, bounds, decoding);
:func:`encode_columns` is the one implementation of the encoding: the environments'
compiled step calls it and :meth:`ObservationLayout.encode` wraps it.

**Compiled code.** The functions below are compiled into the environments' one step
kernel (:mod:`slidercrank_env.envs.step`). The reward and termination functions read the
envs' quantities by name from the state-major ``table`` (``table[r.w_mid, b]``: row
``r.w_mid`` of :class:`~.arena.Rows`, column ``b`` = env ``b``) and the configuration
through ``task`` (:class:`Task`); :func:`encode_columns` reads the state from the columns
of the same table. Each loops over the envs with a branch-free body, so that the loops
vectorize.
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numba import njit

from .._jit import INLINE, JIT

V0 = "SliderCrank-v0"
CONSTANT_SPEED = "SliderCrankConstantSpeed-v0"

# ---------------------------------------------------------------------------------------
# Reward
# ---------------------------------------------------------------------------------------

#: The reward terms, in the order of their output rows and of ``info["reward_terms"]``:
#: name -> its unweighted value per step (a the clipped action, a⁻ the previous step's).
TERM_FORMULAS = {
    "vibration": "(w(l/2) / w_scale)²",
    "tracking": "abs(θ̇ − ω_ref) / ω_ref (0 with the crank speed prescribed)",
    "effort": "mean_j a_j²",
    "rate": "mean_j ((a_j − a⁻_j) / 2)²",
}
REWARD_TERMS = tuple(TERM_FORMULAS)
#: Offset of each term's row from ``r.terms``.
TERM = IntEnum("TERM", [(name, i) for i, name in enumerate(REWARD_TERMS)])

#: Default weight of each term per task; a task's valid ``reward_weights`` keys.
DEFAULT_WEIGHTS = {
    V0: {"vibration": 1.0, "tracking": 3.0, "effort": 0.05, "rate": 0.05},
    CONSTANT_SPEED: {"vibration": 1.0, "effort": 0.05, "rate": 0.05},
}

#: Vibration scale w_scale = l / 15 (20 mm on the paper's rod, about the open-loop peak at 0.4 ω1).
W_SCALE_PER_LENGTH = 1.0 / 15.0
#: Failure bound |w(l/2)| > l / 10 (30 mm): the end of small-deflection theory.
W_FAIL_PER_LENGTH = 0.1

#: Each term's worst value short of failure (sets c_fail): the rod at the failure bound,
#: the crank stopped, full actions, a full swing of the actions.
WORST = {"vibration": (W_FAIL_PER_LENGTH / W_SCALE_PER_LENGTH) ** 2, "tracking": 1.0, "effort": 1.0, "rate": 1.0}

#: The configuration the functions read (:func:`~slidercrank_env.envs.step.task_of` fills it).
Task = namedtuple("Task", ("tracking", "n_actions", "w_scale", "w_fail", "c_fail", "penalty_steps", "weights"))


def reward_table(task: str) -> str:
    """The reward terms of ``task`` as the rows of a table: name, unweighted value, default
    weight ("-": not a term of the task) and worst value (:data:`WORST`)."""
    weights = DEFAULT_WEIGHTS[task]
    rows = [("Term", "Value per step", "Default weight", "Worst before failure")]
    rows += [(name, formula, f"{weights[name]:g}" if name in weights else "-", f"{WORST[name]:g}")
             for name, formula in TERM_FORMULAS.items()]
    widths = [max(len(row[c]) for row in rows) for c in range(4)]
    lines = ["| " + " | ".join(cell.ljust(w) for cell, w in zip(row, widths)) + " |" for row in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def worst_step_cost(weights: dict) -> float:
    """c_fail: the cost of a step at the worst value of each term (a term without a weight counts 0)."""
    cost = 0.0
    for name in REWARD_TERMS:
        cost += weights.get(name, 0.0) * WORST[name]
    return cost


@njit(**INLINE)
def reward_terms(table, r, task, b0, b1):
    """The unweighted terms of the envs b0 <= b < b1 (:data:`TERM_FORMULAS`) into their rows
    ``r.terms + TERM.<name>``."""
    vibration, tracking = r.terms + TERM.vibration, r.terms + TERM.tracking
    effort, rate = r.terms + TERM.effort, r.terms + TERM.rate
    for b in range(b0, b1):
        table[vibration, b] = (table[r.w_mid, b] / task.w_scale) ** 2
        om = table[r.omega_ref, b]
        table[tracking, b] = abs(table[r.theta_dot, b] - om) / om if task.tracking else 0.0
        table[effort, b] = 0.0
        table[rate, b] = 0.0
    for j in range(task.n_actions):
        for b in range(b0, b1):
            a = table[r.action + j, b]
            d = 0.5 * (a - table[r.action_before + j, b])
            table[effort, b] += a * a
            table[rate, b] += d * d
    for b in range(b0, b1):
        table[effort, b] /= task.n_actions
        table[rate, b] /= task.n_actions


@njit(**INLINE)
def reward(table, r, task, b, ended):
    """Env b's reward from its terms: the weighted cost, or the failure penalty if the step
    ``ended`` the episode by failure or divergence."""
    cost = 0.0
    for k in range(len(REWARD_TERMS)):
        cost += task.weights[k] * table[r.terms + k, b]
    left = task.penalty_steps - table[r.steps, b] + 1.0
    penalty = -task.c_fail * (left if left > 1.0 else 1.0)
    return penalty if ended else -cost


# ---------------------------------------------------------------------------------------
# Termination (the bound is W_FAIL_PER_LENGTH above; divergence is the core's check)
# ---------------------------------------------------------------------------------------


@njit(**INLINE)
def failure(w_mid, task):
    """Physical failure: the mid-span deflection beyond the small-deflection bound."""
    return abs(w_mid) > task.w_fail


# ---------------------------------------------------------------------------------------
# Observation
# ---------------------------------------------------------------------------------------

#: Bound of every normalised channel but cos/sin; states beyond it count as diverged.
OBS_LIMIT = 100.0
#: The observation kinds (``observation=`` of ``gym.make``).
KINDS = ("state", "sensors")

# packed spec (float64 array read by the compiled encoder)
SP_KIND, SP_PRESCRIBED, SP_N, SP_R, SP_OMEGA1, SP_COEF = range(6)


@dataclass(frozen=True)
class ObservationLayout:
    """Layout of the observation vector of one task (see the module doc and the env docs).

    ``l`` and ``t_b`` (rod length and thickness, m) are needed only to decode the sensors
    layout's strain into SI units.

    >>> lay = ObservationLayout(n_modes=1, r=0.1, omega_1=15.6, prescribed=False, kind="state")
    >>> lay.names[:6], lay.names[-2:]
    (('cos_theta', 'sin_theta', 'theta_dot', 'omega_ref', 'q_1', 'q_dot_1'), ('prev_torque', 'prev_voltage'))
    >>> obs = lay.encode(0.5, 6.0, [0.01], [0.0], 6.24, [0.0, 0.1])
    >>> round(float(lay.decode(obs)["theta"]), 6), round(float(lay.decode(obs)["q"][0]), 6)
    (0.5, 0.01)
    """

    n_modes: int
    r: float
    omega_1: float
    prescribed: bool
    kind: str = "state"
    l: float | None = None
    t_b: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.n_modes, bool) or not isinstance(self.n_modes, (int, np.integer)) or self.n_modes < 1:
            raise ValueError(f"n_modes must be an integer >= 1, got {self.n_modes!r}")
        for name in ("r", "omega_1"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")

    @property
    def n_actions(self) -> int:
        """2 (torque, voltage) for SliderCrank-v0, 1 (voltage) with prescribed crank speed."""
        return 1 if self.prescribed else 2

    @property
    def action_names(self) -> tuple[str, ...]:
        return ("voltage",) if self.prescribed else ("torque", "voltage")

    @property
    def names(self) -> tuple[str, ...]:
        """Channel names, in order."""
        n = self.n_modes
        head = ["cos_theta", "sin_theta"] + (["omega"] if self.prescribed else ["theta_dot", "omega_ref"])
        if self.kind == "state":
            body = [f"q_{i}" for i in range(1, n + 1)] + [f"q_dot_{i}" for i in range(1, n + 1)]
        else:
            body = ["strain_mid"]
        return tuple(head + body + [f"prev_{a}" for a in self.action_names])

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def measured(self) -> np.ndarray:
        """Indices of the measured channels (observation noise applies to these only; the
        reference speed and the previous action are known exactly)."""
        return np.array([i for i, nm in enumerate(self.names)
                         if nm != "omega_ref" and not nm.startswith("prev_")], dtype=np.int64)

    @property
    def strain_coefficients(self) -> np.ndarray:
        """Scaled mid-span strain per unit q_i: -i² sin(iπ/2) / r."""
        i = np.arange(1, self.n_modes + 1, dtype=np.float64)
        return -(i**2) * np.round(np.sin(i * math.pi / 2)) / self.r

    @property
    def strain_scale(self) -> float:
        """SI strain per unit of the scaled strain channel, (t_b/2) (π/l)² r."""
        if self.l is None or self.t_b is None:
            raise ValueError("the layout needs l and t_b to convert strain to SI units")
        return self.t_b / 2 * (math.pi / self.l) ** 2 * self.r

    @property
    def packed(self) -> np.ndarray:
        """Float64 spec read by :func:`encode_columns`."""
        head = [KINDS.index(self.kind), float(self.prescribed), self.n_modes, self.r, self.omega_1]
        return np.concatenate([np.array(head, dtype=np.float64), self.strain_coefficients])

    def bounds(self, noise: float = 0.0, ideal: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the observation Box: cos/sin in [-1, 1], other state channels
        within ±OBS_LIMIT (beyond it the state is declared diverged), previous actions
        within the action box; widened by 6 noise standard deviations."""
        high = np.full(self.size, OBS_LIMIT)
        high[:2] = 1.0
        if self.kind == "sensors":
            high[self.names.index("strain_mid")] = OBS_LIMIT * float(np.sum(np.abs(self.strain_coefficients))) * self.r
        n_a = self.n_actions
        high[-n_a:] = 1e3 if ideal else 1.0
        high[self.measured] += 6.0 * noise
        return (-high).astype(np.float32), high.astype(np.float32)

    def encode(self, theta, theta_dot, q, q_dot, omega_ref, prev_action) -> np.ndarray:
        """Observation(s) from SI quantities; a leading batch axis is optional.

        ``q``, ``q_dot``: (..., n) in m, m/s; ``prev_action``: (..., n_actions) in action
        units. On the constant-speed task ``theta_dot`` is the prescribed speed ω and
        ``omega_ref`` is ignored."""
        n, n_a = self.n_modes, self.n_actions
        batch = np.shape(theta)
        scalar = [np.broadcast_to(np.asarray(x, dtype=np.float64), batch).reshape(1, -1)
                  for x in (theta, theta_dot, omega_ref)]
        qq = self._rows(q, batch, n, "q").T
        qd = self._rows(q_dot, batch, n, "q_dot").T
        pa = self._rows(prev_action, batch, n_a, "prev_action").T
        X = np.ascontiguousarray(np.concatenate([scalar[0], qq, scalar[1], qd, scalar[2], pa]))
        out = np.empty((X.shape[1], self.size), dtype=np.float32)
        r_omega = 2 * (n + 1)
        encode_columns(out, X, np.arange(X.shape[1]), -1, r_omega, r_omega + 1, n_a, self.packed, 0)
        return out.reshape(batch + (self.size,))

    @staticmethod
    def _rows(x, batch, width, name) -> np.ndarray:
        arr = np.asarray(x, dtype=np.float64)
        if arr.shape[-1:] != (width,):
            raise ValueError(f"{name} must have a last axis of size {width}, got shape {arr.shape}")
        return np.ascontiguousarray(np.broadcast_to(arr, batch + (width,)).reshape(-1, width))

    def decode(self, obs) -> dict:
        """SI quantities from observation(s): theta (atan2 of sin, cos), theta_dot,
        omega_ref (rad/s), prev_action; "state": q, q_dot (m, m/s); "sensors": strain
        (dimensionless, needs ``l`` and ``t_b``) instead of q and q_dot."""
        o = np.asarray(obs, dtype=np.float64)
        if o.shape[-1:] != (self.size,):
            raise ValueError(f"obs must have a last axis of size {self.size}, got shape {o.shape}")
        n, w1 = self.n_modes, self.omega_1
        out = {"theta": np.arctan2(o[..., 1], o[..., 0]), "theta_dot": o[..., 2] * w1}
        j = 3 if self.prescribed else 4
        out["omega_ref"] = out["theta_dot"] if self.prescribed else o[..., 3] * w1
        if self.kind == "state":
            out["q"] = o[..., j:j + n] * self.r
            out["q_dot"] = o[..., j + n:j + 2 * n] * self.r * w1
        else:
            out["strain"] = o[..., j] * self.strain_scale
        out["prev_action"] = o[..., self.size - self.n_actions:]
        return out


@njit(**JIT)
def encode_columns(out, X, cols, r_cos, r_omega, r_prev, n_act, S, s0):
    """Write the observation rows ``out[b]`` (float32) for the env indices ``b`` in
    ``cols`` from the columns of the state-major float64 array ``X``: rows 0..2N-1 the
    physical state [theta, q, theta_dot, q_dot] (SI), rows ``r_cos``, ``r_cos + 1`` cos
    and sin of theta (with ``r_cos < 0`` they are computed here), row ``r_omega`` the
    reference speed, rows ``r_prev..`` the previous action; the packed layout spec is ``S[s0:]``.
    One pass per group of channels, so that each loop body is branch-free."""
    n = int(S[s0 + SP_N])
    N = n + 1
    r = S[s0 + SP_R]
    w1 = S[s0 + SP_OMEGA1]
    m = cols.shape[0]
    if r_cos < 0:
        for k in range(m):
            b = cols[k]
            out[b, 0] = np.cos(X[0, b])
            out[b, 1] = np.sin(X[0, b])
    else:
        for k in range(m):
            b = cols[k]
            out[b, 0] = X[r_cos, b]
            out[b, 1] = X[r_cos + 1, b]
    for k in range(m):
        b = cols[k]
        out[b, 2] = X[N, b] / w1
    j = 3
    if S[s0 + SP_PRESCRIBED] == 0.0:
        for k in range(m):
            b = cols[k]
            out[b, 3] = X[r_omega, b] / w1
        j = 4
    if S[s0 + SP_KIND] == 0.0:
        for i in range(n):
            for k in range(m):
                b = cols[k]
                out[b, j + i] = X[1 + i, b] / r
                out[b, j + n + i] = X[N + 1 + i, b] / (r * w1)
        j += 2 * n
    else:
        for k in range(m):
            b = cols[k]
            strain = 0.0
            for i in range(n):
                strain += S[s0 + SP_COEF + i] * X[1 + i, b]
            out[b, j] = strain
        j += 1
    for i in range(n_act):
        for k in range(m):
            b = cols[k]
            out[b, j + i] = X[r_prev + i, b]
