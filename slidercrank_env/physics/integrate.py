"""Integrators: the fast compiled RK4 with zero-order-hold inputs, and a DOP853 reference.

State layout everywhere: ``y = [theta, q_1..q_n, theta_dot, q_dot_1..q_dot_n]`` (SI).
In prescribed-speed mode theta_dot is held constant and only the q rows evolve.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from . import kernels as K
from .model import SliderCrankModel, _inputs
from .params import SliderCrankParams

#: Most crank turn per RK4 sub-step [rad]: the crank's forcing has harmonics at ω and 2ω.
MAX_CRANK_TURN = 0.15


def substeps(model: SliderCrankModel, dt: float, max_step: float | None = None, crank_speed: float = 0.0) -> int:
    """The sub-step rule: the number of RK4 sub-steps of a period ``dt`` [s] such that
    omega_max h <= 0.3 (``params.stable_step``, docs/model.md), h <= ``max_step`` if given,
    and the crank turns at most :data:`MAX_CRANK_TURN` per sub-step at ``crank_speed`` [rad/s]."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive time step in s, got {dt!r}")
    h = model.params.stable_step if max_step is None else min(max_step, model.params.stable_step)
    return max(1, math.ceil(dt / h - 1e-9), math.ceil(abs(crank_speed) * dt / MAX_CRANK_TURN - 1e-9))


def advance(model: SliderCrankModel, Y: np.ndarray, torque: np.ndarray, voltage: np.ndarray, dt: float,
            n_sub: int, prescribed: bool, torque_out: np.ndarray) -> None:
    """The hot path, in place: Y is state-major, shape (2N, B), C-contiguous float64;
    torque, voltage and torque_out have shape (B,). No validation: callers check shapes
    once, at construction. One state (B = 1) runs the one-column physics with the parameters
    in the form a single env's kernels use (one compile for both)."""
    if Y.shape[1] == 1:
        K.rk4_steps_one(Y, torque, voltage, dt, n_sub, prescribed, *model.packed_column, torque_out)
    else:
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


def dynamics(t: float, x, u, params: SliderCrankParams | SliderCrankModel, prescribed: bool = False) -> np.ndarray:
    """The state derivative dx/dt of the slider-crank (docs/model.md §5), numpy in and out.

    ``x``: the state ``[theta, q_1..q_n, theta_dot, q_dot_1..q_dot_n]`` (rad, m, rad/s, m/s),
    shape (2N,) or (B, 2N) with N = n_modes + 1; ``u``: the inputs (motor torque [N m], piezo
    voltage [V]), shape (2,) or (B, 2); ``params``: :class:`SliderCrankParams` or a
    :class:`SliderCrankModel`. ``t`` [s] is unused (the model is time-invariant; the argument
    gives scipy's ``solve_ivp`` signature). With ``prescribed`` the crank speed is imposed:
    theta_ddot = 0 and the torque input is ignored. Returns the shape of ``x``.

    >>> p = SliderCrankParams.paper()
    >>> dx = dynamics(0.0, [0.0, 0.0, 6.0, 0.0], [0.0, 0.0], p)
    >>> dx.shape, float(dx[0])
    ((4,), 6.0)
    """
    model = params if isinstance(params, SliderCrankModel) else _model_of(params)
    N = model.n_dof
    y = np.asarray(x, dtype=np.float64)
    inputs = np.asarray(u, dtype=np.float64)
    if y.shape[-1:] != (2 * N,) or y.ndim > 2:
        raise ValueError(f"x must have shape ({2 * N},) or (B, {2 * N}), got {y.shape}")
    if inputs.shape[-1:] != (2,) or inputs.ndim > 2:
        raise ValueError(f"u must have shape (2,) or (B, 2) (torque, voltage), got {inputs.shape}")
    acc = model._solve(y[..., :N], y[..., N:], inputs[..., 0], inputs[..., 1], prescribed)
    if prescribed:
        acc = acc.copy()
        acc[..., 0] = 0.0
    return np.concatenate([y[..., N:], acc], axis=-1)


_MODELS: dict[SliderCrankParams, SliderCrankModel] = {}


def _model_of(params: SliderCrankParams) -> SliderCrankModel:
    """A model of ``params``, kept for the next call (its packed parameters are built once)."""
    if not isinstance(params, SliderCrankParams):
        raise ValueError(f"params must be SliderCrankParams or SliderCrankModel, got {type(params).__name__}")
    model = _MODELS.get(params)
    if model is None:
        if len(_MODELS) > 64:
            _MODELS.clear()
        model = _MODELS[params] = SliderCrankModel(params)
    return model


InputFn = Callable[[float, np.ndarray], float]


def _as_fn(u) -> InputFn:
    return u if callable(u) else (lambda t, y, _u=float(u): _u)


def reference_solve(model: SliderCrankModel, y0, t_span: tuple[float, float], torque=0.0, voltage=0.0,
                    prescribed: bool = False, t_eval=None, rtol: float = 1e-12, atol: float = 1e-14,
                    dense_output: bool = False):
    """High-accuracy reference: scipy ``solve_ivp`` (DOP853). torque/voltage are constants
    or functions ``u(t, y)``. Returns scipy's OdeResult (``.t``, ``.y`` of shape (2N, T))."""
    from scipy.integrate import solve_ivp  # here, not at import: no env needs it, and every env process would load it

    tau_fn, volt_fn = _as_fn(torque), _as_fn(voltage)

    def rhs(t, y):
        return dynamics(t, y, (tau_fn(t, y), volt_fn(t, y)), model, prescribed)

    sol = solve_ivp(rhs, t_span, np.asarray(y0, dtype=np.float64), method="DOP853", rtol=rtol,
                    atol=atol, t_eval=t_eval, dense_output=dense_output)
    if not sol.success:
        raise RuntimeError(f"reference integration failed: {sol.message}")
    return sol
