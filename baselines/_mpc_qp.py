"""The receding-horizon QP of :mod:`baselines.mpc`, in sparse (multiple-shooting) form for OSQP.

Around a reference plan (states ``x_bar_1..x_bar_T`` after each step, normalized actions
``a_bar_0..a_bar_T-1``) the deviations ``dx_j = x_j - x_bar_j`` and ``da_j = a_j - a_bar_j``
obey the linear steps

    dx_{j+1} = A_j dx_j + B_j diag(limits) da_j + d_j,      dx_0 given,

and the stage cost of step j = 0..T-1 is the environment's reward with its own weights,

    w_v (w(l/2)_{j+1} / w_scale)^2 + w_t track(e_{j+1}) + w_e mean_i a_{j,i}^2
        + w_r mean_i ((a_{j,i} - a_{j-1,i}) / 2)^2,

with ``e = (theta_dot - omega_ref) / omega_ref`` and ``a_{-1}`` the action applied last. The
reward's tracking term is ``|e|``; the QP uses the quadratic ``track(e) = e^2 / (2 delta)``
(``delta`` = :data:`TRACKING_BAND`), the inner branch of the Huber function of ``|e|``, whose
slope equals that of ``|e|`` at ``|e| = delta``: an exact ``|e|`` needs slack variables whose
degenerate active set (the speed held exactly on the reference) makes OSQP's ADMM iterations
converge far more slowly than the decision period allows. The hard bounds
are ``|a_bar_j + da_j| <= bound``. Variables are scaled (states by ``state_scale``) so that OSQP
sees entries of order one.

Near the end of an episode the horizon reaches past it: the stages after the end are not
charged (their weights scaled by :data:`AFTER_END`, a regularization that keeps the problem
strictly convex), so the plan trades nothing for deflections the reward never sees
(:meth:`TrackingQP.solve`'s ``charged``).

The sparsity pattern depends only on (n_x, n_u, T), the quadratic term only on the weights,
omega_ref and the charged stages, so the problem is set up once; every solve updates the
constraint-matrix values, the linear cost and the bounds (:meth:`TrackingQP.solve`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

#: Half-width of the quadratic tracking cost's band (relative speed error).
TRACKING_BAND = 0.01

#: OSQP settings: tolerances well below the cost's sensitivity, polished solutions.
OSQP_SETTINGS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 4000, "polishing": True, "verbose": False,
                 "warm_starting": True, "check_termination": 10}
#: Weight factor of a stage after the episode's end (not charged; nonzero to keep the pattern).
AFTER_END = 1e-9

#: OSQP's status value of a solved problem (solved inaccurate, iteration limits... are failures).
SOLVED = 1


@dataclass(frozen=True)
class StageWeights:
    """The reward's weights as the QP uses them (``tracking`` 0 on the constant-speed task)."""

    vibration: float
    effort: float
    rate: float
    tracking: float = 0.0


@dataclass
class QPSolution:
    ok: bool
    status: str
    dx: np.ndarray      # (T, n_x) state deviations after each step
    da: np.ndarray      # (T, n_u) action deviations
    z: np.ndarray       # the scaled primal vector (for warm starts)
    y: np.ndarray       # the dual vector
    iterations: int


class TrackingQP:
    """One OSQP problem of horizon ``T`` over ``n_x`` states and ``n_u`` normalized actions.

    ``output`` (n_x,) maps a state to the vibration output w(l/2) / w_scale; ``speed_row`` is
    the index of theta_dot in the state (None: no tracking term); ``limits`` (n_u,) are the
    physical units of one action unit (the B_j given to :meth:`solve` act on physical inputs)."""

    def __init__(self, n_x: int, n_u: int, horizon: int, output: np.ndarray, weights: StageWeights,
                 state_scale: np.ndarray, limits: np.ndarray, speed_row: int | None = None,
                 settings: dict | None = None):
        import osqp

        self.n_x, self.n_u, self.T = n_x, n_u, horizon
        self.weights = weights
        self.sx = np.asarray(state_scale, dtype=np.float64)
        self.limits = np.asarray(limits, dtype=np.float64)
        self.output = np.asarray(output, dtype=np.float64)
        self.speed_row = speed_row
        self.tracking = speed_row is not None and weights.tracking > 0
        self.tracking_weight = weights.tracking / (2 * TRACKING_BAND)
        T = horizon
        self.ix = np.arange(T * n_x).reshape(T, n_x)                    # xi_1..xi_T
        self.iu = T * n_x + np.arange(T * n_u).reshape(T, n_u)          # da_0..da_{T-1}
        self.n_z = T * (n_x + n_u)
        self.omega_ref = 1.0
        self.charged = T
        self._build_constraints()
        self.P = self._hessian()
        self.settings = {**OSQP_SETTINGS, **(settings or {})}
        self.solver = osqp.OSQP()
        self.solver.setup(P=self.P, q=np.zeros(self.n_z), A=self.A, l=self.lo, u=self.hi, **self.settings)

    # ----- structure ---------------------------------------------------------------------------
    def _build_constraints(self) -> None:
        """Rows: the dynamics (T n_x equalities), then the action box (T n_u). Each entry of the
        matrix is tagged: -1 a fixed 1, 0 an entry of A_1..A_{T-1}, 1 an entry of B_0..B_{T-1}, in
        the order :meth:`solve` writes them; ``_perm`` maps the CSC storage to that order."""
        n_x, n_u, T = self.n_x, self.n_u, self.T
        r_dyn = np.arange(T * n_x).reshape(T, n_x)
        rows, cols, tags = [r_dyn.ravel()], [self.ix.ravel()], [np.full(T * n_x, -1)]
        for j in range(1, T):
            rr, cc = np.meshgrid(r_dyn[j], self.ix[j - 1], indexing="ij")
            rows.append(rr.ravel())
            cols.append(cc.ravel())
            tags.append(np.zeros(rr.size, dtype=int))
        for j in range(T):
            rr, cc = np.meshgrid(r_dyn[j], self.iu[j], indexing="ij")
            rows.append(rr.ravel())
            cols.append(cc.ravel())
            tags.append(np.ones(rr.size, dtype=int))
        self.m_dyn = T * n_x
        rows.append(self.m_dyn + np.arange(T * n_u))
        cols.append(self.iu.ravel())
        tags.append(np.full(T * n_u, -1))
        self.m = self.m_dyn + T * n_u
        rows, cols, tags = map(np.concatenate, (rows, cols, tags))
        M = sp.csc_matrix((np.arange(1.0, rows.size + 1), (rows, cols)), shape=(self.m, self.n_z))
        M.sort_indices()
        self._perm = M.data.astype(np.int64) - 1
        self._fixed = np.where(tags == -1, 1.0, 0.0)
        self._A_entries, self._B_entries = tags == 0, tags == 1
        self.A = sp.csc_matrix((self._fixed[self._perm], M.indices, M.indptr), shape=(self.m, self.n_z))
        self.lo, self.hi = np.zeros(self.m), np.zeros(self.m)

    def _stage_state_hessian(self) -> np.ndarray:
        """Hessian of one stage's state cost in the scaled state (twice the cost's form)."""
        c = self.output * self.sx
        H = 2 * self.weights.vibration * np.outer(c, c)
        if self.tracking:
            g = self.sx[self.speed_row] / self.omega_ref
            H[self.speed_row, self.speed_row] += 2 * self.tracking_weight * g * g
        return H

    @property
    def stage_scale(self) -> np.ndarray:
        """(T,) weight factor of each stage: 1 up to the episode's end, :data:`AFTER_END` after."""
        scale = np.full(self.T, AFTER_END)
        scale[:self.charged] = 1.0
        return scale

    def _hessian(self) -> sp.csc_matrix:
        """Upper triangle of the cost's Hessian: a block of the stage state Hessian per step
        (states of step j at ``ix[j]``) and, per action channel, the tridiagonal effort and
        rate terms over the steps (``iu[:, i]``)."""
        n_u, w = self.n_u, self.weights
        s = self.stage_scale
        Hx = self._stage_state_hessian()
        hr, hc = np.nonzero(Hx)
        rows = [(self.ix[:, hr]).ravel()]
        cols = [(self.ix[:, hc]).ravel()]
        vals = [(s[:, None] * Hx[hr, hc][None, :]).ravel()]
        e, r = 2 * w.effort / n_u, 2 * w.rate / (4 * n_u)
        diagonal = (e + r) * s
        diagonal[:-1] += r * s[1:]
        rows.append(self.iu.ravel())
        cols.append(self.iu.ravel())
        vals.append(np.repeat(diagonal, n_u))
        if r != 0:
            rows.append(self.iu[:-1].ravel())
            cols.append(self.iu[1:].ravel())
            vals.append(np.repeat(-r * s[1:], n_u))
        rows, cols, vals = map(np.concatenate, (rows, cols, vals))
        upper = rows <= cols
        P = sp.csc_matrix((vals[upper], (rows[upper], cols[upper])), shape=(self.n_z, self.n_z))
        P.eliminate_zeros()
        P.sort_indices()
        return P

    # ----- one solve -----------------------------------------------------------------------------
    def solve(self, A: np.ndarray, B: np.ndarray, d: np.ndarray, dx0: np.ndarray, x_bar: np.ndarray,
              a_bar: np.ndarray, a_prev: np.ndarray, bound: np.ndarray, omega_ref: float = 1.0,
              z0: np.ndarray | None = None, y0: np.ndarray | None = None, charged: int | None = None) -> QPSolution:
        """Solve around the plan (``x_bar`` (T, n_x) after each step, ``a_bar`` (T, n_u)) for the
        steps ``A`` (T, n_x, n_x), ``B`` (T, n_x, n_u) [per physical input], ``d`` (T, n_x), from
        the start deviation ``dx0`` (n_x,); ``bound`` (n_u,) is the action box, ``z0``, ``y0`` a
        warm start (scaled primal, dual), ``charged`` the stages before the episode's end
        (default all T)."""
        sx = self.sx
        charged = self.T if charged is None else max(1, min(int(charged), self.T))
        if (self.tracking and omega_ref != self.omega_ref) or charged != self.charged:
            self.omega_ref = float(omega_ref) if self.tracking else self.omega_ref
            self.charged = charged
            self.solver.update(Px=self._hessian().data)
        At = A / sx[None, :, None] * sx[None, None, :]
        Bt = B / sx[None, :, None] * self.limits[None, None, :]
        rhs = d / sx[None, :]
        rhs[0] += At[0] @ (dx0 / sx)
        vals = self._fixed.copy()
        vals[self._A_entries] = -At[1:].ravel()
        vals[self._B_entries] = -Bt.ravel()
        md = self.m_dyn
        self.lo[:md] = self.hi[:md] = rhs.ravel()
        self.lo[md:] = (-bound[None, :] - a_bar).ravel()
        self.hi[md:] = (bound[None, :] - a_bar).ravel()
        self.solver.update(q=self._linear_cost(x_bar, a_bar, a_prev), l=self.lo, u=self.hi, Ax=vals[self._perm])
        if z0 is not None or y0 is not None:
            self.solver.warm_start(x=z0, y=y0)
        res = self.solver.solve(raise_error=False)
        ok = res.info.status_val == SOLVED and bool(np.all(np.isfinite(res.x)))
        z = res.x if ok else np.zeros(self.n_z)
        return QPSolution(ok=ok, status=str(res.info.status), dx=z[self.ix] * sx[None, :], da=z[self.iu],
                          z=z.copy(), y=res.y.copy() if ok else np.zeros(self.m), iterations=int(res.info.iter))

    def _linear_cost(self, x_bar, a_bar, a_prev) -> np.ndarray:
        w, n_u = self.weights, self.n_u
        s = self.stage_scale[:, None]
        q = np.zeros(self.n_z)
        c = self.output * self.sx
        q[self.ix] = 2 * w.vibration * s * (x_bar @ self.output)[:, None] * c[None, :]
        if self.tracking:
            g = self.sx[self.speed_row] / self.omega_ref
            err = (x_bar[:, self.speed_row] - self.omega_ref) / self.omega_ref
            q[self.ix[:, self.speed_row]] += 2 * self.tracking_weight * s[:, 0] * err * g
        e, r = 2 * w.effort / n_u, 2 * w.rate / (4 * n_u)
        diff = s * np.diff(np.vstack([a_prev[None, :], a_bar]), axis=0)      # s_j (a_bar_j - a_bar_{j-1})
        qa = e * s * a_bar + r * diff
        qa[:-1] -= r * diff[1:]
        q[self.iu] = qa
        return q
