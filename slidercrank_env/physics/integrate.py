"""Integrators: the fast compiled RK4 with zero-order-hold inputs, and a DOP853 reference.

State layout everywhere: ``y = [theta, q_1..q_n, theta_dot, q_dot_1..q_dot_n]`` (SI).
In prescribed-speed mode theta_dot is held constant and only the q rows evolve.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

from . import kernels as K
from .model import SliderCrankModel, _inputs


def substeps(model: SliderCrankModel, dt: float, max_step: float | None = None) -> int:
    """Number of RK4 sub-steps so that omega_max h <= 0.3 (or h <= max_step)."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive time step in s, got {dt!r}")
    h = model.params.stable_step if max_step is None else min(max_step, model.params.stable_step)
    return max(1, math.ceil(dt / h - 1e-9))


def advance(model: SliderCrankModel, Y: np.ndarray, torque: np.ndarray, voltage: np.ndarray, dt: float,
            n_sub: int, prescribed: bool, torque_out: np.ndarray) -> None:
    """The hot path, in place: Y is state-major, shape (2N, B), C-contiguous float64;
    torque, voltage and torque_out have shape (B,). No validation: callers check shapes
    once, at construction."""
    K.rk4_steps(Y, torque, voltage, dt, n_sub, prescribed, *model.packed, torque_out)


def rk4_step(model: SliderCrankModel, y: np.ndarray, torque, voltage, dt: float, n_sub: int,
             prescribed: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Advance states y ((2N,) or (B, 2N)) by dt with n_sub RK4 sub-steps; inputs held.

    Returns (new y, motor torque applied over the step)."""
    W = 2 * model.n_dof
    Y = np.array(y, dtype=np.float64, ndmin=2, copy=True)
    if Y.shape[1] != W or Y.ndim != 2:
        raise ValueError(f"y must have shape ({W},) or (B, {W}), got {np.shape(y)}")
    if int(n_sub) < 1:
        raise ValueError(f"n_sub must be >= 1, got {n_sub!r}")
    tau = _inputs(torque, Y.shape[0], "torque")
    volt = _inputs(voltage, Y.shape[0], "voltage")
    torque_out = np.empty(Y.shape[0])
    Ys = np.ascontiguousarray(Y.T)
    advance(model, Ys, tau, volt, float(dt), int(n_sub), bool(prescribed), torque_out)
    Y = Ys.T
    if np.ndim(y) == 1:
        return Y[0].copy(), torque_out[0]
    return np.ascontiguousarray(Y), torque_out


def simulate_rk4(model: SliderCrankModel, y0, t_final: float, dt: float, torque=0.0, voltage=0.0,
                 n_sub: int | None = None, prescribed: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-step simulation with constant inputs; returns (t (T,), y (T, [B,] 2N))."""
    n_steps = int(round(t_final / dt))
    n_sub = substeps(model, dt) if n_sub is None else n_sub
    y = np.asarray(y0, dtype=np.float64)
    out = [y]
    for _ in range(n_steps):
        y, _tq = rk4_step(model, y, torque, voltage, dt, n_sub, prescribed)
        out.append(y)
    return np.arange(n_steps + 1) * dt, np.array(out)


InputFn = Callable[[float, np.ndarray], float]


def _as_fn(u) -> InputFn:
    return u if callable(u) else (lambda t, y, _u=float(u): _u)


def reference_solve(model: SliderCrankModel, y0, t_span: tuple[float, float], torque=0.0, voltage=0.0,
                    prescribed: bool = False, t_eval=None, rtol: float = 1e-12, atol: float = 1e-14,
                    dense_output: bool = False):
    """High-accuracy reference: scipy ``solve_ivp`` (DOP853). torque/voltage are constants
    or functions ``u(t, y)``. Returns scipy's OdeResult (``.t``, ``.y`` of shape (2N, T))."""
    N = model.n_dof
    tau_fn, volt_fn = _as_fn(torque), _as_fn(voltage)

    def rhs(t, y):
        acc = model._solve(y[:N], y[N:], tau_fn(t, y), volt_fn(t, y), prescribed)
        if prescribed:
            acc = acc.copy()
            acc[0] = 0.0
        return np.concatenate([y[N:], acc])

    sol = solve_ivp(rhs, t_span, np.asarray(y0, dtype=np.float64), method="DOP853", rtol=rtol,
                    atol=atol, t_eval=t_eval, dense_output=dense_output)
    if not sol.success:
        raise RuntimeError(f"reference integration failed: {sol.message}")
    return sol
