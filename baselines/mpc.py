"""Constraint-aware model-predictive control on both tasks (OSQP; the ``mpc`` extra)."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from slidercrank_env.envs.config import substeps_for
from slidercrank_env.errors import unexpected_keywords_message

from ._mpc_qp import QPSolution, StageWeights, TrackingQP
from .base import Controller, describe_env, holding_torque
from .linear_model import constant_speed_steps, full_scales, linearize_full_steps, output_row

OPTIONS = ("horizon", "weights", "nominal_params", "start_iterations", "episode_end")
#: The reward terms the QP models (:mod:`baselines._mpc_qp`).
MODELLED_TERMS = ("vibration", "tracking", "effort", "rate")
EXTRA_HINT = 'pip install -e ".[mpc]"'


def require_osqp():
    """The osqp module, or ImportError naming the extra that installs it."""
    try:
        import osqp
    except ImportError as err:
        raise ImportError(f"the mpc baseline needs the OSQP solver: {EXTRA_HINT} (or pip install 'osqp>=1.0')") from err
    return osqp


class MPC(Controller):
    """Model-predictive control with the hard actuator bounds, solved by OSQP at every step.

    The cost over the horizon is the environment's own reward with its weights (``weights``,
    default the env's ``reward_weights``): per step ``w_v (w(l/2)/w_scale)^2`` (the deflection
    after the step), the speed tracking ``w_t |e|``, ``e = (theta_dot - omega_ref) / omega_ref``
    (``SliderCrank-v0`` only; the QP uses its smooth stand-in ``w_t e^2 / (2 delta)``, see
    :mod:`baselines._mpc_qp`), ``w_e mean a^2`` and ``w_r mean ((a - a_prev)/2)^2`` on the normalized actions, the
    first ``a_prev`` being the previous action read from the observation. The actions are
    bounded by the env's action box (``|V| <= voltage_limit``, ``|tau| <= torque_limit``
    with the real actuators). The model is the project's compiled step for the nominal
    parameters (``nominal_params``, default the plant's), with the env's ``dt`` and RK4
    sub-steps; the QP is :class:`baselines._mpc_qp.TrackingQP`.

    * ``SliderCrankConstantSpeed-v0``: linear time-varying MPC. The step maps
      ``x_{k+1} = A_k x_k + B_k V_k + c_k`` of the modal state depend only on the crank angle,
      known in advance at prescribed speed, so at an episode's first step they are read off the
      compiled step for the whole episode (:func:`baselines.linear_model.constant_speed_steps`)
      and each decision slices its window. The QP is exact: its prediction is the plant's
      (for the nominal parameters). Warm start: the previous solution shifted by one step.
    * ``SliderCrank-v0``: nonlinear MPC by real-time-iteration SQP. The step of the full model
      (crank and rod) is linearized along the previous plan shifted by one step, in one
      batched central-difference call per decision
      (:func:`baselines.linear_model.linearize_full_steps`); one QP per decision, in
      multiple-shooting form (the plan's defects enter as constants). At an episode's first
      step the plan starts from the reference
      (crank at omega_ref, rod at rest, holding torque) and ``start_iterations`` SQP
      iterations are run.

    ``horizon`` (steps, default one crank period at the reference speed, rounded up; with
    ``omega_ref_range`` at the lowest speed). There is no terminal cost: one period covers
    the whole forcing cycle (harmonics at omega and 2 omega), and a longer horizon changes
    the closed loop little while its cost grows with it; a shorter one loses part of the
    cycle. The controller does not know when the episode ends (nor does the protocol tell
    it), so unlike the episode's optimum it never trades the rod's state after the end for
    smaller deflections before it.

    Solver failures: when OSQP does not report "solved" (e.g. iteration limit, or an
    inaccurate solution), the controller applies the previous plan shifted by one step and
    counts the step in the ``fallbacks`` slot of the state (per episode) and in the
    attribute ``fallbacks`` (all calls since construction). The plan (states, actions, QP
    duals) travels in the state, so ``predict`` is a function of its arguments up to the
    solver's tolerance (OSQP keeps its adapted step size between solves); the OSQP problems
    and the per-episode step maps are caches, one per batch row. ``ms_per_decision``: the
    mean wall time of a decision so far.
    """

    name = "mpc"
    supports = (False, True)
    plans_to_episode_end = True  # the option episode_end

    def __init__(self, env, env_kwargs: Mapping[str, Any] | None = None, **options: Any):
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise TypeError(unexpected_keywords_message("MPC", unknown, OPTIONS))
        require_osqp()
        info = describe_env(env, env_kwargs)
        super().__init__(info, nominal_params=options.get("nominal_params"))
        self.horizon = _horizon(options.get("horizon"), info)
        self.weights = _weights(options.get("weights"), info.config["reward_weights"])
        self.start_iterations = _positive_int("start_iterations", options.get("start_iterations", 5))
        end = options.get("episode_end", True)
        if not isinstance(end, bool):
            raise ValueError(f"episode_end must be True or False, got {end!r}")
        self.episode_steps = info.episode_steps if end else None
        self.n_sub = max(substeps_for(info.config, info.params), substeps_for(info.config, self.nominal_params))
        p = self.nominal_params
        if info.prescribed and p.axial_load:
            raise ValueError("nominal_params: with axial_load=True the constant-speed rod is nonlinear in q; the "
                             "linear time-varying MPC needs its affine step maps")
        w_scale = p.l / 15
        if info.prescribed:
            self.n_x, self.n_u = 2 * p.n_modes, 1
            sx = full_scales(p)[0][np.r_[1:p.n_modes + 1, p.n_modes + 2:2 * p.n_modes + 2]]
            self._output = output_row(p) / w_scale
            self._limits = np.array([p.voltage_limit])
            self._speed_row = None
        else:
            N = p.n_modes + 1
            self.n_x, self.n_u = 2 * N, 2
            sx = full_scales(p)[0].copy()
            sx[0], sx[N] = 0.1, 0.1 * p.omega_1
            self._output = np.zeros(2 * N)
            self._output[1:N] = p.midspan_shape / w_scale
            self._limits = np.array([p.torque_limit, p.voltage_limit])
            self._speed_row = N
        self._sx = sx
        self._bound = np.asarray(info.action_high, dtype=np.float64)
        T = self.horizon
        probe = self._new_qp()
        self._m = probe.m
        self._spare = [probe]
        self.slots = (("theta0", "fallbacks") + _names("plan_x", T * self.n_x) + _names("plan_a", T * self.n_u)
                      + _names("dual", self._m))
        self._slots = ("steps", "saturations") + self.slots
        self._ix = {name: i for i, name in enumerate(self._slots)}
        base = 4
        self._sl_x = slice(base, base + T * self.n_x)
        self._sl_a = slice(self._sl_x.stop, self._sl_x.stop + T * self.n_u)
        self._sl_y = slice(self._sl_a.stop, self._sl_a.stop + self._m)
        self._qps: dict[int, TrackingQP] = {}
        self._tables: dict[int, tuple] = {}
        self.fallbacks = 0
        self.decisions = 0
        self.solve_seconds = 0.0
        self.last_status: list[str] = []

    def __getstate__(self) -> dict:
        """Pickles without the caches (OSQP problems, step maps): they are rebuilt on use."""
        state = self.__dict__.copy()
        state.update(_qps={}, _tables={}, _spare=[])
        return state

    # ----- per-row caches ----------------------------------------------------------------------
    def _new_qp(self) -> TrackingQP:
        w = self.weights
        stage = StageWeights(w["vibration"], w["effort"], w["rate"], w.get("tracking", 0.0))
        return TrackingQP(self.n_x, self.n_u, self.horizon, self._output, stage, self._sx, self._limits,
                          self._speed_row)

    def _qp(self, row: int) -> TrackingQP:
        if row not in self._qps:
            self._qps[row] = self._spare.pop() if self._spare else self._new_qp()
        return self._qps[row]

    def _steps_for(self, row: int, theta0: float, omega: float, first: int):
        """The constant-speed step maps of this row's episode covering steps first..first+T."""
        key = (theta0, omega)
        cached = self._tables.get(row)
        need = first + self.horizon
        if cached is None or cached[0] != key or cached[1].n_steps < need:
            n = max(need, 512 + self.horizon) if cached is None or cached[0] != key else 2 * need
            steps = constant_speed_steps(self.nominal_params, theta0, omega, n, self.env_info.dt, self.n_sub)
            self._tables[row] = cached = (key, steps)
        return cached[1]

    # ----- controller hooks --------------------------------------------------------------------
    def _decode(self, obs):
        x = super()._decode(obs)
        x["prev_action"] = np.asarray(self.env_info.layout.decode(obs)["prev_action"], dtype=np.float64).reshape(
            obs.shape[0], -1)
        return x

    def _reset(self, st, x, rows):
        st[rows, self._ix["theta0"]] = x["theta"][rows]

    def _control(self, x, st):
        t0 = time.perf_counter()
        B = st.shape[0]
        torque, voltage = np.zeros(B), np.zeros(B)
        self.last_status = []
        for b in range(B):
            a = self._decide(b, x, st[b])
            if self.env_info.prescribed:
                voltage[b] = a[0] * self._limits[0]
            else:
                torque[b], voltage[b] = a * self._limits
        self.decisions += B
        self.solve_seconds += time.perf_counter() - t0
        return torque, voltage

    def _decide(self, b: int, x: dict, row: np.ndarray) -> np.ndarray:
        T, nx, nu = self.horizon, self.n_x, self.n_u
        x_plan = row[self._sl_x].reshape(T, nx)
        a_plan = row[self._sl_a].reshape(T, nu)
        y_prev = row[self._sl_y]
        first = row[self._ix["steps"]] == 0
        left = None if self.episode_steps is None else self.episode_steps - int(row[self._ix["steps"]])
        charged = left if left is not None and left > 0 else None  # past the known end: plan as if endless
        if self.env_info.prescribed:
            sol, x_new, a_new = self._ltv(b, x, row, x_plan, a_plan, y_prev, first, charged)
        else:
            sol, x_new, a_new = self._rti(b, x, x_plan, a_plan, y_prev, first, charged)
        if sol.ok:
            y_new = sol.y
        else:
            row[self._ix["fallbacks"]] += 1
            self.fallbacks += 1
            x_new, a_new = self._first_plan(x, b) if first else (_shift(x_plan), _shift(a_plan))
            y_new = np.zeros(self._m)
        self.last_status.append(sol.status)
        a_new = np.clip(a_new, -self._bound, self._bound)
        row[self._sl_x] = x_new.ravel()
        row[self._sl_a] = a_new.ravel()
        row[self._sl_y] = y_new
        return a_new[0]

    def _first_plan(self, x, b) -> tuple[np.ndarray, np.ndarray]:
        """The plan before any solve. Constant speed: zero voltage (the states are not used).
        Free crank: the crank on the reference (theta0 + omega_ref t) with the torque that
        balances the bearing loss, the rod at rest, zero voltage."""
        T = self.horizon
        x_plan, a_plan = np.zeros((T, self.n_x)), np.zeros((T, self.n_u))
        if not self.env_info.prescribed:
            N = self.nominal_params.n_modes + 1
            omega_ref = float(x["omega_ref"][b])
            x_plan[:, 0] = x["theta"][b] + omega_ref * self.env_info.dt * np.arange(1, T + 1)
            x_plan[:, N] = omega_ref
            a_plan[:, 0] = holding_torque(self.nominal_params, omega_ref) / self._limits[0]
        return x_plan, a_plan

    # ----- constant speed: linear time-varying MPC ---------------------------------------------
    def _ltv(self, b, x, row, x_plan, a_plan, y_prev, first, charged):
        k = int(row[self._ix["steps"]])
        steps = self._steps_for(b, float(row[self._ix["theta0"]]), float(x["theta_dot"][b]), k)
        win = slice(k, k + self.horizon)
        x0 = np.concatenate([x["q"][b], x["q_dot"][b]])
        qp = self._qp(b)
        zeros_x, zeros_a = np.zeros((self.horizon, self.n_x)), np.zeros((self.horizon, self.n_u))
        z0 = y0 = None
        if not first:
            z0 = np.concatenate([(_shift(x_plan) / self._sx).ravel(), _shift(a_plan).ravel()])
            y0 = _shift_duals(y_prev, qp)
        sol = qp.solve(steps.A[win], steps.B[win][:, :, None], steps.c[win], x0, zeros_x, zeros_a,
                       x["prev_action"][b], self._bound, z0=z0, y0=y0, charged=charged)
        return sol, sol.dx, sol.da

    # ----- free crank: real-time-iteration SQP ---------------------------------------------------
    def _rti(self, b, x, x_plan, a_plan, y_prev, first, charged):
        y_meas = np.concatenate([[x["theta"][b]], x["q"][b], [x["theta_dot"][b]], x["q_dot"][b]])
        omega_ref = float(x["omega_ref"][b])
        qp = self._qp(b)
        if first:
            x_bar, a_bar = self._first_plan(x, b)
            iterations, y0 = self.start_iterations, None
        else:
            y_meas[0] += 2 * math.pi * round((x_plan[0, 0] - y_meas[0]) / (2 * math.pi))
            x_bar, a_bar = _shift(x_plan), _shift(a_plan)
            iterations, y0 = 1, _shift_duals(y_prev, qp)
        for _ in range(iterations):
            points = np.vstack([y_meas[None, :], x_bar[:-1]])
            f, A, Bm = linearize_full_steps(self.nominal_params, points, a_bar[:, 0] * self._limits[0],
                                            a_bar[:, 1] * self._limits[1], self.env_info.dt, self.n_sub)
            x_bar = np.vstack([x_bar[:-1], f[-1:]])                     # the last state: the model's step
            sol = qp.solve(A, Bm, f - x_bar, np.zeros(self.n_x), x_bar, a_bar, x["prev_action"][b], self._bound,
                           omega_ref=omega_ref, z0=np.zeros(qp.n_z), y0=y0, charged=charged)
            if not sol.ok:
                break
            x_bar, a_bar = x_bar + sol.dx, a_bar + sol.da
            y0 = sol.y
        return sol, x_bar, a_bar

    def fallback_count(self, state) -> np.ndarray:
        """Decisions this episode at which the solver failed and the shifted plan was applied."""
        return np.asarray(state)[..., self._ix["fallbacks"]].astype(int)

    @property
    def ms_per_decision(self) -> float:
        """Mean wall time of a decision so far [ms] (nan before the first)."""
        return 1e3 * self.solve_seconds / self.decisions if self.decisions else math.nan


# ----- helpers -----------------------------------------------------------------------------------
def _names(prefix: str, n: int) -> tuple[str, ...]:
    return tuple(f"{prefix}{i}" for i in range(n))


def _shift(plan: np.ndarray) -> np.ndarray:
    """The plan one step later: drop the first stage, repeat the last."""
    return np.vstack([plan[1:], plan[-1:]])


def _shift_duals(y: np.ndarray, qp: TrackingQP) -> np.ndarray:
    """Duals of the shifted problem: the dynamics and the box blocks each shifted by one stage."""
    md = qp.m_dyn
    return np.concatenate([_shift(y[:md].reshape(qp.T, qp.n_x)).ravel(), _shift(y[md:].reshape(qp.T, qp.n_u)).ravel()])


def _horizon(value, info) -> int:
    if value is None:
        lo = (info.config["omega_ref_range"] or [info.config["omega_ref"]])[0]
        omega = lo * info.params.omega_1
        return max(2, math.ceil(2 * math.pi / (omega * info.dt) - 1e-9))
    return _positive_int("horizon", value)


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _weights(value, env_weights: Mapping[str, float]) -> dict[str, float]:
    unmodelled = sorted(k for k, w in env_weights.items() if k not in MODELLED_TERMS and w != 0)
    if unmodelled:
        raise ValueError(f"reward_weights: the MPC does not model the term(s) {unmodelled}; it plans on "
                         f"{list(MODELLED_TERMS)}: set their weights to 0 or model them in baselines/_mpc_qp.py")
    weights = {k: w for k, w in env_weights.items() if k in MODELLED_TERMS}
    if value is None:
        return weights
    if not isinstance(value, Mapping):
        raise ValueError(f"weights must be a dict of cost weights {sorted(weights)}, got {value!r}")
    for key, w in value.items():
        if key not in weights:
            raise ValueError(f"weights: unknown term {key!r}; valid: {sorted(weights)}")
        try:
            v = float(w)
        except (TypeError, ValueError):
            raise ValueError(f"weights[{key!r}] must be a number, got {w!r}") from None
        if isinstance(w, bool) or not math.isfinite(v) or v < 0:
            raise ValueError(f"weights[{key!r}] must be a finite non-negative number, got {w!r}")
        weights[key] = v
    if weights["vibration"] <= 0:
        raise ValueError("weights['vibration'] must be positive: the MPC minimizes the deflection")
    return weights


__all__ = ["MPC", "require_osqp", "QPSolution"]
