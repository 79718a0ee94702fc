"""The optimum: the lowest RMS w(l/2) that any controller can reach on the constant-speed task.

With the crank speed prescribed, the deflections after the steps of an episode are an
affine function of the start state and the voltages, ``w = G x_0 + H V + g``, exactly, for
any number of modes (:mod:`baselines.linear_model`, read off the compiled integrator). So
the lowest sum of w_k^2 over the steps that the protocol measures (k = 1..T, the env's time
limit) under the actuator box |V| <= bound is a bounded linear least-squares problem,
convex, solved to its exact active set by scipy's BVLS (:func:`box_least_squares`).

:class:`Optimum` plays that plan: an oracle policy, evaluated with the same protocol as
every other policy, whose RMS is the floor of each episode. :func:`periodic_optimum` gives
the best steady-state RMS against the crank speed.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any

import numpy as np

from slidercrank_env.envs.actions import action_bound
from slidercrank_env.envs.config import CONSTANT_SPEED, env_config, nominal_params
from slidercrank_env.errors import unexpected_keywords_message

from .base import describe_env
from .linear_model import AffineSteps, constant_speed_steps, env_substeps, episode_steps


def box_least_squares(H: np.ndarray, r: np.ndarray, bound: float) -> np.ndarray:
    """argmin over |v_j| <= bound of ||H v + r||^2, solved to its exact active set.

    A primal-dual interior-point method (Mehrotra predictor-corrector, dense Cholesky of
    H^T H plus the barrier diagonal) finds the active set in a few tens of iterations
    whatever its size; :func:`_polish` then fixes the active variables on their bounds and
    solves the others by least squares on H's columns, releasing or adding variables until
    the KKT conditions hold. Should that fail, scipy's BVLS solves the problem from scratch.
    ``bound == 0`` gives zeros."""
    if not (math.isfinite(bound) and bound >= 0):
        raise ValueError(f"bound must be a finite non-negative number, got {bound!r}")
    n = H.shape[1]
    if bound == 0 or n == 0:
        return np.zeros(n)
    unit = H * bound  # in the variable v / bound, whose box is [-1, 1]
    exact = _polish(unit, r, _interior_point(unit, r))
    if exact is not None:
        return exact * bound
    from scipy.optimize import lsq_linear

    res = lsq_linear(H, -r, bounds=(-bound, bound), method="bvls", tol=1e-12, max_iter=10 * n)
    if res.status < 1:
        raise RuntimeError(f"box_least_squares: BVLS did not converge: {res.message}")
    return np.clip(res.x, -bound, bound)


def _longest_step(pairs) -> float:
    """Largest a <= 1 keeping every x + a dx >= 0 for the (x, dx) pairs."""
    a = 1.0
    for x, dx in pairs:
        neg = dx < 0
        if neg.any():
            a = min(a, float(np.min(-x[neg] / dx[neg])))
    return a


def _newton_direction(factor, rd, s1, z1, s2, z2, t1, t2):
    """Newton step of the box KKT system with complementarity targets s1 z1 = t1, s2 z2 = t2."""
    from scipy.linalg import cho_solve

    dv = cho_solve(factor, -rd - (t1 - s1 * z1) / s1 + (t2 - s2 * z2) / s2)
    return dv, (t1 - s1 * z1 + z1 * dv) / s1, (t2 - s2 * z2 - z2 * dv) / s2


def _interior_point(H: np.ndarray, r: np.ndarray, max_iter: int = 100, tol: float = 1e-13) -> np.ndarray:
    """Near-optimal v for min ||H v + r||^2, |v| <= 1 (slacks s = 1 -+ v, multipliers z)."""
    from scipy.linalg import cho_factor

    Q, q = H.T @ H, H.T @ r
    n = q.shape[0]
    scale = max(1.0, float(np.max(np.abs(q))))
    v = np.zeros(n)
    z1, z2 = np.full(n, scale), np.full(n, scale)
    for _ in range(max_iter):
        s1, s2 = 1.0 - v, 1.0 + v
        rd = Q @ v + q + z1 - z2
        mu = (s1 @ z1 + s2 @ z2) / (2 * n)
        if mu < tol * scale and np.max(np.abs(rd)) < tol * scale:
            break
        factor = cho_factor(Q + np.diag(z1 / s1 + z2 / s2))
        zero = np.zeros(n)
        dv, dz1, dz2 = _newton_direction(factor, rd, s1, z1, s2, z2, zero, zero)  # predictor
        a = _longest_step(((s1, -dv), (s2, dv), (z1, dz1), (z2, dz2)))
        mu_aff = ((s1 - a * dv) @ (z1 + a * dz1) + (s2 + a * dv) @ (z2 + a * dz2)) / (2 * n)
        sigma_mu = (mu_aff / mu) ** 3 * mu
        dv, dz1, dz2 = _newton_direction(factor, rd, s1, z1, s2, z2, sigma_mu + dv * dz1, sigma_mu - dv * dz2)
        a = min(1.0, 0.99 * _longest_step(((s1, -dv), (s2, dv), (z1, dz1), (z2, dz2))))
        v, z1, z2 = v + a * dv, z1 + a * dz1, z2 + a * dz2
    return np.clip(v, -1.0, 1.0)


def _polish(H: np.ndarray, r: np.ndarray, v: np.ndarray, max_rounds: int = 50) -> np.ndarray | None:
    """The exact minimizer over |v| <= 1 near v (active-set refinement), or None."""
    side = np.where(v > 1 - 1e-6, 1.0, np.where(v < -1 + 1e-6, -1.0, 0.0))  # +-1 on a bound, 0 free
    tol = 1e-10 * max(1.0, float(np.max(np.abs(H.T @ r))))
    for _ in range(max_rounds):
        free = side == 0
        x = side.copy()
        if free.any():
            x[free] = np.linalg.lstsq(H[:, free], -(r + H[:, ~free] @ side[~free]), rcond=None)[0]
        out = free & (np.abs(x) > 1.0)
        if out.any():
            # move from the feasible v towards x until the first free variable meets its bound
            step = np.min((np.sign(x[out]) - v[out]) / (x[out] - v[out]))
            v = np.clip(v + step * (x - v), -1.0, 1.0)
            hit = free & (np.abs(v) >= 1.0 - 1e-12)
            side[hit] = np.sign(v[hit])
            v[hit] = side[hit]
            continue
        v = x
        grad = H.T @ (H @ v + r)
        wrong = (side != 0) & (grad * side > tol)  # a bound variable that lowers the cost by moving inside
        if not wrong.any():
            return v
        worst = np.argmax(np.where(wrong, grad * side, -np.inf))
        side[worst] = 0.0
    return None


#: What an oracle minimizes: "rms", the sum of w(l/2)^2 after each step (the floor of the RMS
#: deflection), or "return", the task's per-step cost (vibration, effort and rate with the env's
#: ``reward_weights``: the best return).
OBJECTIVES = ("rms", "return")
#: The task options the periodic problem (:func:`periodic_optimum`) depends on.
PERIODIC_KEYS = ("params", "ideal_actuators", "dt", "reward_weights")
#: Held voltages per cycle of the periodic optimum as the benchmark solves it: one crank
#: period (its hold period then differs from dt by under dt / 2 per period, 0.1 % at
#: Omega = 0.1) unless more periods fit in this many steps; the solve is cubic in it.
PERIODIC_MAX_STEPS = 400


@dataclass(frozen=True)
class StepCost:
    """The constant-speed task's per-step cost ``w_v (w / w_scale)^2 + w_e a^2 + w_r ((a - a_prev) / 2)^2``
    (:mod:`slidercrank_env.envs.tasks`): its weights, ``w_scale`` [m] and the action before
    the first step, ``prev_action`` (action units)."""

    vibration: float
    effort: float
    rate: float
    w_scale: float
    prev_action: float = 0.0

    @classmethod
    def of_env(cls, env) -> StepCost:
        """The cost of the env's task: its ``reward_weights``; every episode starts from a zero
        previous action (the env's reset clears it)."""
        from slidercrank_env.envs.config import W_SCALE_PER_LENGTH

        u = env.unwrapped
        weights = u.config["reward_weights"]
        unmodelled = sorted(k for k, w in weights.items() if k not in ("vibration", "effort", "rate") and w != 0)
        if unmodelled:
            raise ValueError(f"reward_weights: the best return models the terms vibration, effort and rate, not "
                             f"{unmodelled}: set their weights to 0 or add them to StepCost")
        return cls(vibration=weights["vibration"], effort=weights["effort"], rate=weights["rate"],
                   w_scale=W_SCALE_PER_LENGTH * u.params.l)

    def episode_return(self, w: np.ndarray, actions: np.ndarray) -> float:
        """The return of an episode with deflections ``w`` [m] after the steps and ``actions``."""
        before = np.concatenate([[self.prev_action], actions[:-1]])
        cost = (self.vibration * (w / self.w_scale) ** 2 + self.effort * actions**2
                + self.rate * (0.5 * (actions - before)) ** 2)
        return -float(np.sum(cost))


@dataclass(frozen=True)
class EpisodePlan:
    """The optimal episode: ``actions[k]`` (env units) is what the policy sends at step k,
    ``voltages[k]`` [V] what acts over step k (the action of step k - delay), ``w`` [m] the
    predicted deflection after each step, ``open_loop_w`` the same at zero voltage,
    ``predicted_return`` the episode's return under the task's cost (NaN where no cost was
    given), ``seconds`` the planning time."""

    actions: np.ndarray
    voltages: np.ndarray
    w: np.ndarray
    open_loop_w: np.ndarray
    seconds: float
    predicted_return: float = math.nan

    @property
    def rms_w_mm(self) -> float:
        return float(1e3 * np.sqrt(np.mean(self.w**2)))


def plan_episode(steps: AffineSteps, x0: np.ndarray, voltage_limit: float, bound: float,
                 delay: int = 0, cost: StepCost | None = None, objective: str = "rms") -> EpisodePlan:
    """The optimal plan over ``steps`` from x_0: actions in [-bound, bound], one unit =
    ``voltage_limit`` volts, acting ``delay`` steps late (the first ``delay`` voltages are 0).

    ``objective`` "rms" minimizes the sum of w^2; "return" minimizes the task's ``cost``
    summed over the steps (:class:`StepCost`), the actions of the last ``delay`` steps, which
    act after the episode, included: one bounded least-squares problem in the stacked
    residuals (sqrt(w_v) w / w_scale, sqrt(w_e) a, sqrt(w_r) (a_k - a_(k-1)) / 2)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if objective == "return" and cost is None:
        raise ValueError("cost: the return objective needs the task's StepCost")
    t0 = time.perf_counter()
    T = steps.n_steps
    cp = steps.condensed()
    free = cp.G @ np.asarray(x0, dtype=np.float64) + cp.g
    d = min(int(delay), T)
    if objective == "rms":
        w_scale = max(float(np.max(np.abs(free))), 1e-30)
        a = box_least_squares(cp.H[:, d:] * (voltage_limit / w_scale), free / w_scale, float(bound))
        actions = np.concatenate([a, np.zeros(d)])
    else:
        matrix, offset = _return_residuals(cp.H, free, d, voltage_limit, cost)
        actions = box_least_squares(matrix, offset, float(bound))
        if actions.shape[0] < T:
            actions = np.concatenate([actions, np.zeros(T - actions.shape[0])])
    voltages = np.zeros(T)
    voltages[d:] = actions[:T - d] * voltage_limit
    w = free + cp.H[:, d:] @ voltages[d:]
    predicted = cost.episode_return(w, actions) if cost is not None else math.nan
    return EpisodePlan(actions=actions, voltages=voltages, w=w, open_loop_w=free, seconds=time.perf_counter() - t0,
                       predicted_return=predicted)


def _return_residuals(H: np.ndarray, free: np.ndarray, delay: int, voltage_limit: float,
                      cost: StepCost) -> tuple[np.ndarray, np.ndarray]:
    """(M, c) with ``||M a + c||^2`` the episode's cost of the actions ``a``: all T of them
    where effort or rate is charged, else the T - delay that move the rod."""
    T = H.shape[0]
    acting = T - delay
    n = T if (cost.effort > 0 or cost.rate > 0) else acting
    blocks, offsets = [], []
    k_v = math.sqrt(cost.vibration) / cost.w_scale
    vib = np.zeros((T, n))
    vib[:, :acting] = H[:, delay:] * (voltage_limit * k_v)
    blocks.append(vib)
    offsets.append(free * k_v)
    if cost.effort > 0:
        blocks.append(math.sqrt(cost.effort) * np.eye(n))
        offsets.append(np.zeros(n))
    if cost.rate > 0:
        k_r = 0.5 * math.sqrt(cost.rate)
        diff = k_r * (np.eye(n) - np.eye(n, k=-1))
        start = np.zeros(n)
        start[0] = -k_r * cost.prev_action
        blocks.append(diff)
        offsets.append(start)
    return np.vstack(blocks), np.concatenate(offsets)


def check_convex(env_id: str, config: Mapping[str, Any]) -> None:
    """ValueError saying why, where the optimum is not the convex problem above."""
    from slidercrank_env.envs.config import task_id

    if task_id(env_id) != CONSTANT_SPEED:
        raise ValueError(f"env: the optimum needs the prescribed crank speed ({CONSTANT_SPEED}); on {env_id} the "
                         f"crank is free, the rod's response is nonlinear in the inputs and the problem is not convex")
    if config["params"].get("axial_load", False):
        raise ValueError("params: with axial_load=True the prescribed-speed rod is nonlinear in q (docs/model.md §7): "
                         "the optimum's problem is not convex")


class Optimum:
    """Oracle: the episode's optimal voltage plan, with stable-baselines3's ``predict``.

    Applies to ``SliderCrankConstantSpeed-v0``. At an episode's first ``predict`` it reads
    the TRUE start state, the episode's parameters (drawn ones with ``randomize``), speed,
    ``dt`` and sub-steps from the env it was bound to, solves the episode
    (:func:`plan_episode`: minimum of the sum of w(l/2)^2 after each of the time limit's
    steps, actions within the action box), and then plays the plan open loop: each call
    returns the next planned action (float64, shape (1,)), whatever the observation.

    Binding: the protocol (:func:`slidercrank_env.evaluation.rollout`) calls
    ``bind_episode(env)`` after every reset with the env it steps; a ``predict`` with
    ``episode_start`` true and no binding since the last episode raises ``RuntimeError``.
    One env at a time: observations must be single, not batched. The state is the step
    index of the episode.

    Where the problem is not the convex one it raises ``ValueError`` at construction: the
    free crank (``SliderCrank-v0``) and the axial-load option (geometric stiffness quadratic
    in q). Supported, because the dynamics stay affine: gravity, any ``n_modes``,
    ``randomize`` (read per episode), ``omega_ref_range``, ``action_delay`` (the first
    ``delay`` voltages are zero, the last ``delay`` actions act after the episode and are 0),
    ideal actuators (the box ±1000 limits, where the floor is 0: see :meth:`applies`), and
    any ``observation`` or ``obs_noise``: the oracle reads the true state, and noise on what
    a controller observes does not change which voltage sequences it can apply, so the
    optimum stays the floor of every controller on those episodes.

    The floor is that of the protocol's metric, w(l/2) sampled after each control step;
    between the samples the rod is not constrained (the optimal plans are mostly bang-bang,
    their deflection sampled finer has about the same RMS).
    """

    name = "optimum"
    supports = (True,)
    objective = "rms"

    def __init__(self, env, env_kwargs: Mapping[str, Any] | None = None, **options: Any):
        unknown = sorted(set(options) - {"objective"})
        if unknown:
            raise TypeError(unexpected_keywords_message(type(self).__name__, unknown, ["objective"]))
        objective = options.get("objective", self.objective)
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        self.objective = objective
        self.env_info = info = describe_env(env, env_kwargs)
        check_convex(CONSTANT_SPEED if info.prescribed else "SliderCrank-v0", info.config)
        self.bound = float(info.action_high[-1])
        self._env = None
        self._armed = False
        self.plan: EpisodePlan | None = None
        self.plan_seconds: list[float] = []

    @classmethod
    def applies(cls, env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> bool:
        """Whether the optimum is a floor worth listing on this task: the convex problem
        with the real actuator limits. With ideal actuators the box (±1000 limits) admits
        deadbeat voltages of tens of kV that hold w(l/2) at zero at every sample from the
        first step, so the floor is 0 and a gap to it undefined: it still runs there
        (``baselines.make``), but is not listed."""
        try:
            cfg = env_config(env_id, **dict(env_kwargs or {}))
            check_convex(env_id, cfg)
        except ValueError:
            return False
        return not cfg["ideal_actuators"]

    def bind_episode(self, env) -> None:
        """Give the oracle the env of the episode that was just reset (its true state)."""
        self._env = env
        self._armed = True

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3 protocol: ``(action (1,), state (1,) = steps played)``."""
        if np.ndim(observation) != 1:
            raise ValueError(f"observation: the optimum plays one env, give a single observation, got shape "
                             f"{np.shape(observation)}")
        start = state is None or bool(np.any(episode_start))
        if start:
            self._start_episode()
            k = 0
        else:
            k = int(np.asarray(state, dtype=np.float64).reshape(-1)[0])
        actions = self.plan.actions
        a = actions[k] if k < actions.shape[0] else 0.0
        return np.array([a], dtype=np.float64), np.array([k + 1.0])

    def _start_episode(self) -> None:
        if not self._armed:
            raise RuntimeError("optimum: an oracle needs the episode's env: call bind_episode(env) after each reset "
                               "(slidercrank_env.evaluation.rollout does)")
        self._armed = False
        env = self._env
        u = env.unwrapped
        check_convex(CONSTANT_SPEED if u.layout.prescribed else "SliderCrank-v0", u.config)
        t0 = time.perf_counter()
        steps, x0 = episode_steps(env)
        p = u.episode_params
        self.plan = plan_episode(steps, x0, p.voltage_limit, action_bound(u.config["ideal_actuators"]),
                                 u.config["action_delay"], StepCost.of_env(env), self.objective)
        self.plan_seconds.append(time.perf_counter() - t0)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(env={self.env_info.env_id!r}, objective={self.objective!r})"


class BestReturn(Optimum):
    """Oracle: the episode's best return, :class:`Optimum` with ``objective="return"``.

    It minimizes the task's own per-step cost (:class:`StepCost`: vibration, effort and
    rate with the env's ``reward_weights``) over the episode's actions within the action
    box, so its return is the highest any policy can reach on the episode: the yardstick of
    the return gap. With ideal actuators the box is wide but effort still costs, so the best
    return stays finite and it applies there too."""

    name = "best-return"
    objective = "return"

    @classmethod
    def applies(cls, env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> bool:
        """Whether the problem is the convex one on this task (constant speed, no axial load)."""
        try:
            check_convex(env_id, env_config(env_id, **dict(env_kwargs or {})))
        except ValueError:
            return False
        return True


# ----- the periodic steady state -------------------------------------------------------------------
def _cycle(period: float, dt: float, max_periods: int, max_steps: int) -> tuple[int, int]:
    """(crank periods m, control steps M) of the periodic problem: the hold period m P / M
    closest to dt, M at most max(max_steps, the steps of one period)."""
    best = None
    for m in range(1, max_periods + 1):
        M = max(1, round(m * period / dt))
        if m > 1 and M > max_steps:
            break
        err = abs(m * period / M - dt)
        if best is None or err < best[0] - 1e-15:
            best = (err, m, M)
    return best[1], best[2]


def periodic_optimum(omega_ratio: float, env_kwargs: Mapping[str, Any] | None = None, *,
                     voltage_bound: float | None = None, max_periods: int = 4, max_steps: int = 1000,
                     objective: str = "rms") -> dict:
    """Best steady-state RMS and peak w(l/2) at crank speed Omega = omega_ratio omega_1 under
    |V| <= bound, with the task's nominal parameters and actuators (``env_kwargs`` as for
    ``gym.make("SliderCrankConstantSpeed-v0")``; ``omega_ref`` is set here, ``randomize`` is
    ignored) and ``voltage_bound`` [V] overriding the bound (0 = the open loop).

    Method: the periodic problem. The step maps are periodic in the crank angle, so over m
    crank periods of M held voltages the state returns, ``x_M = Phi x_0 + Gamma V + d`` with
    ``x_M = x_0``: x_0 = (I - Phi)^-1 (Gamma V + d), and the deflections after the M steps are
    affine in V alone; their least sum of squares under the box is one bounded
    least-squares problem (:func:`box_least_squares`). This is the best steady average: the
    problem is convex and periodic, so averaging the period-long pieces of any bounded
    long-run trajectory gives a periodic one whose mean square is no larger. The
    voltage is held over dt' = m P / M with m <= ``max_periods`` periods chosen so that dt'
    is the closest to the env's dt (exact where P / dt is rational with a small
    denominator), M at most ``max_steps`` unless one period needs more.

    ``objective`` "rms" minimizes the mean square of w; "return" the task's mean cost per
    step (vibration, effort and rate with the env's ``reward_weights``, the rate term
    closing the cycle): the best steady-state return.

    Returns a dict: ``rms_w_mm``, ``peak_w_mm`` (RMS and peak |w| over the samples after
    each step of the optimal orbit), ``return_per_episode`` (the orbit's mean reward per
    step times the default episode's 500 steps: its steady-state return), ``open_loop_rms_w_mm``, ``open_loop_peak_w_mm``
    (the same orbit at V = 0), ``saturation`` (fraction of steps at the bound), the inputs
    ``omega_ratio``, ``omega`` [rad/s], ``voltage_bound`` [V], and ``n_periods``,
    ``steps_per_cycle``, ``dt`` (the hold period used [s]), ``floquet_radius`` (largest
    |eigenvalue| of the open-loop monodromy matrix over one period) and
    ``open_loop_stable`` (it is below 1: the open-loop orbit attracts).
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    kwargs = {k: v for k, v in dict(env_kwargs or {}).items() if k not in ("omega_ref", "omega_ref_range",
                                                                             "randomize")}
    cfg = env_config(CONSTANT_SPEED, **kwargs, omega_ref=omega_ratio)
    check_convex(CONSTANT_SPEED, cfg)
    for name, value in (("max_periods", max_periods), ("max_steps", max_steps)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if voltage_bound is not None:
        bound = float(voltage_bound)
        if not (math.isfinite(bound) and bound >= 0):
            raise ValueError(f"voltage_bound must be a finite non-negative voltage in V, got {voltage_bound!r}")
    key = json.dumps({k: cfg[k] for k in ("params", "omega_ref", "ideal_actuators", "dt")}, sort_keys=True)
    weights = json.dumps(cfg["reward_weights"], sort_keys=True)
    return dict(_periodic_optimum(key, weights, None if voltage_bound is None else bound, max_periods, max_steps,
                                  objective))


@lru_cache(maxsize=1024)
def _periodic_optimum(key: str, weights: str, voltage_bound: float | None, max_periods: int, max_steps: int,
                      objective: str) -> dict:
    """:func:`periodic_optimum` of a validated, JSON-encoded config (cached: a frequency grid
    asked twice is solved once)."""
    from slidercrank_env.envs.config import DEFAULT_EPISODE_STEPS, W_SCALE_PER_LENGTH

    cfg = json.loads(key)
    params = nominal_params(cfg)
    bound = action_bound(cfg["ideal_actuators"]) * params.voltage_limit if voltage_bound is None else float(voltage_bound)
    omega, m, M, dt, Hp, gp, radius = _periodic_problem(key, max_periods, max_steps)
    w_t = json.loads(weights)
    cost = StepCost(w_t["vibration"], w_t["effort"], w_t["rate"], W_SCALE_PER_LENGTH * params.l)
    if objective == "rms":
        w_scale = max(float(np.max(np.abs(gp))), 1e-30)
        v = box_least_squares(Hp / w_scale, gp / w_scale, bound)
    else:
        v = box_least_squares(*_periodic_residuals(Hp, gp, params.voltage_limit, cost), bound / params.voltage_limit)
        v = v * params.voltage_limit
    w = Hp @ v + gp
    a = v / params.voltage_limit
    steady_cost = -replace(cost, prev_action=float(a[-1])).episode_return(w, a) / M  # the cycle closes on a[-1]
    return {
        "omega_ratio": float(cfg["omega_ref"]), "omega": omega, "voltage_bound": bound, "objective": objective,
        "return_per_episode": -DEFAULT_EPISODE_STEPS * steady_cost,
        "rms_w_mm": float(1e3 * np.sqrt(np.mean(w**2))), "peak_w_mm": float(1e3 * np.max(np.abs(w))),
        "open_loop_rms_w_mm": float(1e3 * np.sqrt(np.mean(gp**2))), "open_loop_peak_w_mm": float(1e3 * np.max(np.abs(gp))),
        "saturation": float(np.mean(np.abs(v) >= bound * (1 - 1e-9))),
        "n_periods": m, "steps_per_cycle": M, "dt": dt, "floquet_radius": radius, "open_loop_stable": radius < 1.0,
    }


def _periodic_residuals(Hp: np.ndarray, gp: np.ndarray, voltage_limit: float,
                        cost: StepCost) -> tuple[np.ndarray, np.ndarray]:
    """(M, c) with ``||M a + c||^2`` the cost of one cycle of the held actions ``a`` (the rate
    term closing the cycle: a_(-1) is a_(M-1))."""
    n = Hp.shape[1]
    k_v = math.sqrt(cost.vibration) / cost.w_scale
    blocks, offsets = [Hp * (voltage_limit * k_v)], [gp * k_v]
    if cost.effort > 0:
        blocks.append(math.sqrt(cost.effort) * np.eye(n))
        offsets.append(np.zeros(n))
    if cost.rate > 0:
        blocks.append(0.5 * math.sqrt(cost.rate) * (np.eye(n) - np.roll(np.eye(n), -1, axis=1)))
        offsets.append(np.zeros(n))
    return np.vstack(blocks), np.concatenate(offsets)


@lru_cache(maxsize=8)
def _periodic_problem(key: str, max_periods: int, max_steps: int) -> tuple:
    """The periodic problem of :func:`periodic_optimum` (cached apart from the bound, which
    only the least-squares solve reads): omega [rad/s], the m periods and M held steps of
    length dt [s], the affine map w = Hp V + gp of the orbit's deflections, and the open-loop
    Floquet radius over one period."""
    cfg = json.loads(key)
    params = nominal_params(cfg)
    omega = cfg["omega_ref"] * params.omega_1
    period = 2 * math.pi / omega
    m, M = _cycle(period, cfg["dt"], max_periods, max_steps)
    dt = m * period / M
    steps = constant_speed_steps(params, 0.0, omega, M, dt, env_substeps(params, omega, dt))
    cp = steps.condensed()
    Phi, Gam, d = steps.transition()
    lift = np.linalg.solve(np.eye(steps.n_state) - Phi, np.hstack([Gam, d[:, None]]))
    radius = float(np.max(np.abs(np.linalg.eigvals(Phi)))) ** (1.0 / m)
    return omega, m, M, dt, cp.G @ lift[:, :M] + cp.H, cp.G @ lift[:, M] + cp.g, radius
