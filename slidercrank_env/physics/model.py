"""Numpy-facing model: mass matrix, bias forces, accelerations and energy over a batch.

``xi = [theta, q_1..q_n]`` (rad, m) and ``xi_dot`` have shape ``(N,)`` or ``(B, N)`` with
``N = n_modes + 1``; results keep the caller's batch shape. All numbers come from the
compiled kernels in :mod:`slidercrank_env.physics.kernels`.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from . import kernels as K
from .params import SliderCrankParams


def pack(params: SliderCrankParams) -> tuple[np.ndarray, np.ndarray]:
    """Packed (scalars, per-mode rows) arrays the kernels read."""
    p = params
    ps = np.zeros(K.PS_SIZE)
    ps[K.PS_R] = p.r
    ps[K.PS_L] = p.l
    ps[K.PS_LAM] = p.lam
    ps[K.PS_RHOA] = p.rho_A
    ps[K.PS_MS] = p.m_s
    ps[K.PS_IC] = p.I_c
    ps[K.PS_MMODE] = p.modal_mass
    ps[K.PS_G] = p.g
    ps[K.PS_MCRC] = p.m_c * p.r_c
    ps[K.PS_CTH] = p.c_theta
    ps[K.PS_AXIAL] = float(p.axial_load)
    i = p.mode_numbers
    pm = np.zeros((p.n_modes, K.PM_SIZE))
    odd = np.mod(i, 2) == 1
    pm[:, K.PM_A] = np.where(odd, 2 * p.l / (i * math.pi), 0.0)          # int_0^l phi_i dx
    pm[:, K.PM_B] = np.where(odd, 1.0, -1.0) * p.l**2 / (i * math.pi)   # int_0^l x phi_i dx
    pm[:, K.PM_OMEGA] = p.omegas
    pm[:, K.PM_ZETA] = p.zeta
    pm[:, K.PM_GAIN] = p.piezo_gains
    pm[:, K.PM_KAPPA] = (i * math.pi) ** 2 / (4 * p.l)                  # u(l) = sum kappa_i q_i^2
    pm[:, K.PM_MID] = p.midspan_shape
    return ps, pm


def _batch(x: np.ndarray, width: int, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape[-1:] != (width,) or arr.ndim > 2:
        raise ValueError(f"{name} must have shape ({width},) or (B, {width}), got {arr.shape}")
    return np.ascontiguousarray(arr.reshape(-1, width))


def _inputs(u, batch: int, name: str) -> np.ndarray:
    """A writable (batch,) float64 copy (read-only arrays would make numba compile twice)."""
    arr = np.asarray(u, dtype=np.float64)
    if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] not in (1, batch)):
        raise ValueError(f"{name} must be a scalar or shape ({batch},), got shape {arr.shape}")
    return np.array(np.broadcast_to(arr, (batch,)), dtype=np.float64)


class SliderCrankModel:
    """Equations of motion ``M(xi) xi_dd + h(xi, xi_dot) = Q(xi_dot, tau, V)`` (docs/model.md §5).

    >>> model = SliderCrankModel(SliderCrankParams.paper())
    >>> M = model.mass_matrix([0.3, 0.001])
    >>> bool(np.allclose(M, M.T)), bool(np.all(np.linalg.eigvalsh(M) > 0))
    (True, True)
    """

    def __init__(self, params: SliderCrankParams):
        if not isinstance(params, SliderCrankParams):
            raise ValueError(f"params must be SliderCrankParams, got {type(params).__name__}")
        self.params = params

    @cached_property
    def packed(self) -> tuple[np.ndarray, np.ndarray]:
        return pack(self.params)

    @cached_property
    def packed_column(self) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`packed` as the one-column per-env form (``PS_SIZE`` x 1, n x ``PM_SIZE`` x 1)
        that the single env's kernels read: the same arithmetic, one compiled physics."""
        ps, pm = self.packed
        return ps.reshape(-1, 1), pm.reshape(*pm.shape, 1)

    @property
    def n_dof(self) -> int:
        return self.params.n_modes + 1

    def _args(self, xi, xi_dot=None):
        N = self.n_dof
        x = _batch(xi, N, "xi")
        v = np.zeros_like(x) if xi_dot is None else _batch(xi_dot, N, "xi_dot")
        if v.shape != x.shape:
            raise ValueError(f"xi and xi_dot batch sizes differ: {x.shape} vs {v.shape}")
        return x, v, np.ndim(xi) == 1

    def _state_major(self, xi, xi_dot):
        """(2N, B) state array the kernels read, and whether the caller gave one state."""
        x, v, single = self._args(xi, xi_dot)
        return np.ascontiguousarray(np.concatenate([x, v], axis=1).T), single

    def _terms(self, xi, xi_dot):
        Y, single = self._state_major(xi, xi_dot)
        N, B = self.n_dof, Y.shape[1]
        M = np.empty((N, N, B))
        h = np.empty((N, B))
        K.batch_terms(Y, *self.packed, M, h)
        M, h = np.moveaxis(M, -1, 0), h.T
        return (M[0], h[0]) if single else (M, h)

    def mass_matrix(self, xi) -> np.ndarray:
        """M(xi), symmetric positive definite, shape (N, N) or (B, N, N) [SI]."""
        return self._terms(xi, None)[0]

    def bias_forces(self, xi, xi_dot) -> np.ndarray:
        """h = (d(M xi_dot)/dxi) xi_dot - dT/dxi + dU/dxi (velocity, stiffness, gravity)."""
        return self._terms(xi, xi_dot)[1]

    def generalized_forces(self, xi, xi_dot, torque, voltage) -> np.ndarray:
        """Q = [tau - c_theta theta_dot, c_V V (phi_i'(x2) - phi_i'(x1)) - 2 zeta_i omega_i m q_dot_i]."""
        x, v, single = self._args(xi, xi_dot)
        tau = _inputs(torque, x.shape[0], "torque")
        volt = _inputs(voltage, x.shape[0], "voltage")
        p = self.params
        Q = np.empty_like(x)
        Q[:, 0] = tau - p.c_theta * v[:, 0]
        Q[:, 1:] = np.outer(volt, p.piezo_gains) - 2 * p.zeta * p.omegas * p.modal_mass * v[:, 1:]
        return Q[0] if single else Q

    def accelerations(self, xi, xi_dot, torque, voltage) -> np.ndarray:
        """xi_dd solving M xi_dd = Q - h."""
        return self._solve(xi, xi_dot, torque, voltage, prescribed=False)

    def prescribed_speed_accelerations(self, xi, xi_dot, voltage) -> tuple[np.ndarray, np.ndarray]:
        """Crank speed imposed (theta_dd = 0): returns (q_dd, motor torque that imposes it)."""
        out = self._solve(xi, xi_dot, 0.0, voltage, prescribed=True)
        return out[..., 1:], out[..., 0]

    def _solve(self, xi, xi_dot, torque, voltage, prescribed):
        Y, single = self._state_major(xi, xi_dot)
        B = Y.shape[1]
        acc = np.empty((self.n_dof, B))
        K.batch_accelerations(Y, _inputs(torque, B, "torque"), _inputs(voltage, B, "voltage"),
                              prescribed, *self.packed, acc)
        return acc[:, 0] if single else np.ascontiguousarray(acc.T)

    def energy(self, xi, xi_dot) -> np.ndarray:
        """Total mechanical energy T + U_strain + U_gravity [J]."""
        Y, single = self._state_major(xi, xi_dot)
        out = np.empty(Y.shape[1])
        K.batch_energy(Y, *self.packed, out)
        return out[0] if single else out

    def dissipated_power(self, xi_dot) -> np.ndarray:
        """2D = c_theta theta_dot^2 + sum 2 zeta_i omega_i m q_dot_i^2 [W]."""
        v = np.asarray(xi_dot, dtype=np.float64)
        p = self.params
        return p.c_theta * v[..., 0] ** 2 + np.sum(2 * p.zeta * p.omegas * p.modal_mass * v[..., 1:] ** 2, axis=-1)

    def input_power(self, xi_dot, torque, voltage) -> np.ndarray:
        """tau theta_dot + sum_i Q_i(V) q_dot_i [W]."""
        v = np.asarray(xi_dot, dtype=np.float64)
        return np.asarray(torque) * v[..., 0] + np.asarray(voltage) * (v[..., 1:] @ self.params.piezo_gains)

    def midspan_deflection(self, xi) -> np.ndarray:
        """w(l/2) = sum q_i sin(i pi / 2) [m]."""
        return np.asarray(xi, dtype=np.float64)[..., 1:] @ self.params.midspan_shape

    def midspan_curvature(self, xi) -> np.ndarray:
        """w''(l/2) [1/m]: the mid-span bending strain is (t_b / 2) times this."""
        return np.asarray(xi, dtype=np.float64)[..., 1:] @ self.params.midspan_curvature_shape

    def deflection(self, xi, x) -> np.ndarray:
        """w(x) along the rod for positions x [m]; shape (..., len(x))."""
        q = np.asarray(xi, dtype=np.float64)[..., 1:]
        shapes = np.sin(np.outer(np.asarray(x, dtype=np.float64), self.params.mode_numbers) * math.pi / self.params.l)
        return q @ shapes.T

    def slider_position(self, xi) -> np.ndarray:
        """x_B [m] (with axial load: shortened by u(l)/C)."""
        xi = np.asarray(xi, dtype=np.float64)
        p = self.params
        th = xi[..., 0]
        C = np.sqrt(1 - (p.lam * np.sin(th)) ** 2)
        xb = p.r * np.cos(th) + p.l * C
        if p.axial_load:
            kappa = (p.mode_numbers * math.pi) ** 2 / (4 * p.l)
            xb = xb - (xi[..., 1:] ** 2 @ kappa) / C
        return xb

    def rigid_accelerations(self, theta, theta_dot, torque) -> np.ndarray:
        """Crank acceleration of the rigid slider-crank (EI -> infinity, q = 0)."""
        th = np.atleast_1d(np.asarray(theta, dtype=np.float64))
        thd = np.broadcast_to(np.asarray(theta_dot, dtype=np.float64), th.shape)
        xi = np.zeros((th.size, self.n_dof))
        xi[:, 0] = th
        xid = np.zeros_like(xi)
        xid[:, 0] = thd
        M, h = self._terms(xi, xid)
        out = (np.asarray(torque) - self.params.c_theta * thd - h[:, 0]) / M[:, 0, 0]
        return out if np.ndim(theta) else out[0]
