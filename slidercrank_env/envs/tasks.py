"""The tasks: what a step is rewarded for and when an episode fails.

This is the module to edit for a new reward term (recipe: docs/extending.md). The rest
of the package reads its declarations: the term names give the info's
``reward_terms`` keys, the rows of the step's outputs and the slots of the weights;
``DEFAULT_WEIGHTS`` gives the valid ``reward_weights`` keys of each task.

The functions below are compiled into the environments' one step kernel
(:mod:`slidercrank_env.envs.core`). They read the envs' quantities by name from the
state-major table ``W`` (``W[r.w_mid, b]``: row ``r.w_mid`` of :class:`~.arena.Rows`,
column ``b`` = env ``b``) and the configuration through ``task`` (:class:`Task`). Each
loops over the envs ``b0 <= b < b1`` with a branch-free body, so that the loops vectorize.

The reward of a step (docs/model.md and the env docstrings give the why):

    r = -sum_k w_k term_k,   or on failure / divergence   r = -c_fail max(K - k + 1, 1)

with ``c_fail = sum_k w_k WORST[k]`` (the worst cost of a surviving step), k the step
number and K the steps of a default episode.
"""

from __future__ import annotations

from collections import namedtuple
from enum import IntEnum

from numba import njit

V0 = "SliderCrank-v0"
CONSTANT_SPEED = "SliderCrankConstantSpeed-v0"

#: The reward terms, in the order of their output rows and of ``info["reward_terms"]``.
REWARD_TERMS = ("vibration", "tracking", "effort", "rate")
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

#: The configuration the functions read (:func:`~slidercrank_env.envs.core.task_of` fills it).
Task = namedtuple("Task", ("tracking", "n_actions", "w_scale", "w_fail", "c_fail", "penalty_steps", "weights"))

INLINE = dict(cache=True, error_model="numpy", nogil=True, inline="always")


def worst_step_cost(weights: dict) -> float:
    """c_fail: the cost of a step at the worst value of each term (a term without a weight counts 0)."""
    cost = 0.0
    for name in REWARD_TERMS:
        cost += weights.get(name, 0.0) * WORST[name]
    return cost


@njit(**INLINE)
def reward_terms(W, r, task, b0, b1):
    """The unweighted terms of the envs b0 <= b < b1 into their rows ``r.terms + TERM.<name>``:

    - vibration (w(l/2) / w_scale)²;
    - tracking |θ̇ − ω_ref| / ω_ref (SliderCrank-v0; 0 with the crank speed prescribed);
    - effort mean_j a_j², a the clipped action;
    - rate mean_j ((a_j − a⁻_j) / 2)², a⁻ the previous step's action."""
    vibration, tracking = r.terms + TERM.vibration, r.terms + TERM.tracking
    effort, rate = r.terms + TERM.effort, r.terms + TERM.rate
    for b in range(b0, b1):
        W[vibration, b] = (W[r.w_mid, b] / task.w_scale) ** 2
        om = W[r.omega_ref, b]
        W[tracking, b] = abs(W[r.theta_dot, b] - om) / om if task.tracking else 0.0
        W[effort, b] = 0.0
        W[rate, b] = 0.0
    for j in range(task.n_actions):
        for b in range(b0, b1):
            a = W[r.action + j, b]
            d = 0.5 * (a - W[r.action_before + j, b])
            W[effort, b] += a * a
            W[rate, b] += d * d
    for b in range(b0, b1):
        W[effort, b] /= task.n_actions
        W[rate, b] /= task.n_actions


@njit(**INLINE)
def failure(w_mid, task):
    """Physical failure: the mid-span deflection beyond the small-deflection bound."""
    return abs(w_mid) > task.w_fail


@njit(**INLINE)
def reward(W, r, task, b, ended):
    """Env b's reward from its terms: the weighted cost, or the failure penalty if the step
    ``ended`` the episode by failure or divergence."""
    cost = 0.0
    for k in range(len(REWARD_TERMS)):
        cost += task.weights[k] * W[r.terms + k, b]
    left = task.penalty_steps - W[r.steps, b] + 1.0
    penalty = -task.c_fail * (left if left > 1.0 else 1.0)
    return penalty if ended else -cost
