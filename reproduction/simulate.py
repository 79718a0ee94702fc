"""Batched simulations behind the paper studies, all through the project's one physics
implementation (:func:`slidercrank_env.physics.advance` on a state-major ``(2N, B)`` array).

* :func:`free_crank` - the crank driven by constant motor torques (one column per torque),
  each run twinned with a copy started 1e-9 rad away to measure predictability.
* :func:`steady_amplitudes` - at imposed crank speed, the steady mid-span amplitude for a
  whole grid of speeds at once (frequency response).
* :func:`growth_rates` - at imposed crank speed, the largest Lyapunov (Floquet) exponent of
  the rod's motion for a grid of speeds: negative = the periodic response is stable.
* :func:`poincare` / :func:`poincare_period` - once-per-revolution sections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slidercrank_env.physics import SliderCrankModel, SliderCrankParams, advance, substeps

TWIN_OFFSET = 1e-9      # rad: initial crank-angle offset of the twin runs
DIVERGED = 100.0        # |w(l/2)| beyond DIVERGED * l counts as unbounded growth
SETTLED = 1e-2          # window-to-window change of the amplitude accepted as steady


def n_substeps(model: SliderCrankModel, dt: float, crank_speed: float) -> int:
    """RK4 sub-steps per ``dt``: the physics' rule (:func:`slidercrank_env.physics.substeps`,
    omega h <= 0.3) applied to the faster of the highest mode and twice the crank speed.

    The rod is forced at the crank speed and its harmonics (the 2 omega terms matter), so
    the sub-step is also capped at the stable step scaled from omega_n to 2 crank_speed."""
    p = model.params
    forcing_step = p.stable_step * float(p.omegas[-1]) / max(2.0 * abs(crank_speed), 1e-9)
    return substeps(model, dt, max_step=forcing_step)


def _state(model: SliderCrankModel, columns: int) -> np.ndarray:
    return np.zeros((2 * model.n_dof, columns))


@dataclass
class FreeCrankRun:
    """Constant-torque runs from rest: ``y`` has shape (T, 2N, K) for the K torques and
    ``y_twin`` the same runs started TWIN_OFFSET rad away."""

    params: SliderCrankParams
    torques: np.ndarray
    t: np.ndarray
    y: np.ndarray
    y_twin: np.ndarray

    @property
    def n_dof(self) -> int:
        return self.params.n_modes + 1

    def w_mid(self, twin: bool = False) -> np.ndarray:
        """Mid-span deflection, shape (T, K) [m]."""
        y = self.y_twin if twin else self.y
        return np.einsum("tik,i->tk", y[:, 1:self.n_dof], self.params.midspan_shape)


def free_crank(params: SliderCrankParams, torques, horizon: float, dt: float,
               max_speed: float) -> FreeCrankRun:
    """Integrate the free crank from rest under each constant torque for ``horizon`` s,
    sampling every ``dt`` s; ``max_speed`` [rad/s] bounds the crank speed for the step size."""
    if not horizon > 0 or not dt > 0:
        raise ValueError(f"horizon and dt must be positive, got {horizon!r}, {dt!r}")
    model = SliderCrankModel(params)
    tau = np.asarray(torques, dtype=np.float64)
    K = tau.size
    Y = _state(model, 2 * K)
    Y[0, K:] = TWIN_OFFSET
    both = np.ascontiguousarray(np.concatenate([tau, tau]))
    volt = np.zeros(2 * K)
    tq = np.empty(2 * K)
    n_steps = int(round(horizon / dt))
    n_sub = n_substeps(model, dt, max_speed)
    out = np.empty((n_steps + 1, 2 * model.n_dof, 2 * K))
    out[0] = Y
    for k in range(n_steps):
        advance(model, Y, both, volt, dt, n_sub, False, tq)
        out[k + 1] = Y
    return FreeCrankRun(params, tau, np.arange(n_steps + 1) * dt, out[..., :K], out[..., K:])


def transient_time(params: SliderCrankParams, time_constants: float) -> float:
    """``time_constants`` times the rod's decay time 1/(zeta omega_1) [s]."""
    if params.zeta <= 0:
        raise ValueError("zeta must be positive for a steady state (undamped rods never settle)")
    return time_constants / (params.zeta * params.omega_1)


def speed_bands(Omegas, ratio: float = 2.0) -> list[np.ndarray]:
    """Split speeds into groups spanning at most ``ratio`` each (indices into Omegas), so
    each group runs with the step and the window its own speeds need."""
    Om = np.asarray(Omegas, dtype=np.float64)
    if Om.ndim != 1 or Om.size == 0 or np.any(~np.isfinite(Om)) or np.any(Om <= 0):
        raise ValueError("Omegas must be a non-empty 1-D array of positive, finite speeds")
    order = np.argsort(Om)
    bands, first = [], 0
    for k in range(1, order.size + 1):
        if k == order.size or Om[order[k]] > ratio * Om[order[first]]:
            bands.append(order[first:k])
            first = k
    return bands


@dataclass
class SteadyResponse:
    """Steady max|w(l/2)| [m] per speed; ``diverged``: grew beyond DIVERGED * l (amplitude
    inf); ``unsettled``: the last two windows differ by more than SETTLED (relative)."""

    amplitude: np.ndarray
    diverged: np.ndarray
    unsettled: np.ndarray


def steady_amplitudes(params: SliderCrankParams, Omegas, transient_tc: float, revolutions: float,
                      samples_per_period: int = 40) -> SteadyResponse:
    """Steady mid-span amplitude at imposed crank speeds Omega * omega_1.

    The speeds run in batches (one per :func:`speed_bands` group) from theta = 0 and a
    straight rod, through ``transient_tc`` rod time constants 1/(zeta omega_1); then the
    maximum is taken over two consecutive windows of ``revolutions`` revolutions of the
    band's slowest speed, sampled ``samples_per_period`` times per period of its fastest
    2-omega forcing: the second window gives the amplitude, their difference the
    settling check. A column that overflows or grows beyond DIVERGED * l is frozen."""
    Om = np.asarray(Omegas, dtype=np.float64)
    out = SteadyResponse(np.empty(Om.size), np.zeros(Om.size, dtype=bool), np.zeros(Om.size, dtype=bool))
    for idx in speed_bands(Om):
        amp, div, uns = _steady_band(params, Om[idx] * params.omega_1, transient_tc, revolutions,
                                     samples_per_period)
        out.amplitude[idx], out.diverged[idx], out.unsettled[idx] = amp, div, uns
    return out


def _steady_band(params, w, transient_tc, revolutions, samples_per_period):
    model = SliderCrankModel(params)
    N, B = model.n_dof, w.size
    Y = _state(model, B)
    Y[N] = w
    zero, tq = np.zeros(B), np.empty(B)
    diverged = np.zeros(B, dtype=bool)
    chunk = 0.5
    n_chunk = n_substeps(model, chunk, w.max())
    for _ in range(math.ceil(transient_time(params, transient_tc) / chunk)):
        advance(model, Y, zero, zero, chunk, n_chunk, True, tq)
        _freeze(Y, w, params, diverged)
    dt = 2 * math.pi / (2 * w.max()) / samples_per_period
    n_sub = n_substeps(model, dt, w.max())
    windows = np.zeros((2, B))
    for amp in windows:
        for _ in range(math.ceil(revolutions * 2 * math.pi / w.min() / dt)):
            advance(model, Y, zero, zero, dt, n_sub, True, tq)
            np.maximum(amp, np.abs(params.midspan_shape @ Y[1:N]), out=amp)
            _freeze(Y, w, params, diverged)
    amp = windows[1]
    unsettled = ~diverged & (np.abs(windows[1] - windows[0]) > SETTLED * amp)
    amp[diverged] = np.inf
    return amp, diverged, unsettled


def _freeze(Y: np.ndarray, w: np.ndarray, params: SliderCrankParams, diverged: np.ndarray) -> None:
    N = params.n_modes + 1
    bad = ~np.all(np.isfinite(Y), axis=0) | (np.abs(params.midspan_shape @ Y[1:N]) > DIVERGED * params.l)
    if bad.any():
        diverged |= bad
        Y[:, bad] = 0.0
        Y[N, bad] = w[bad]


def growth_rates(params: SliderCrankParams, Omegas, horizon: float, chunk: float = 0.25,
                 offset: float = 1e-6) -> np.ndarray:
    """Largest exponent mu [1/s] of the rod's motion about its periodic response at
    imposed crank speeds Omega * omega_1 (mu < 0: stable; mu = -zeta omega_1 far from any
    instability). At imposed speed the q equations are affine in (q, q_dot) (paper model,
    no axial load), so the difference of a twin pair obeys the homogeneous (Hill)
    equation exactly; the pair is renormalised every ``chunk`` s and mu is the slope of
    the accumulated log-growth over the last two thirds of ``horizon``."""
    if params.axial_load:
        raise ValueError("params: growth_rates needs the paper model (axial_load=False), "
                         "whose rod equations are affine at imposed speed")
    Om = np.asarray(Omegas, dtype=np.float64)
    mu = np.empty(Om.size)
    for idx in speed_bands(Om):
        mu[idx] = _growth_band(params, Om[idx] * params.omega_1, horizon, chunk, offset)
    return mu


def _growth_band(params, w, horizon, chunk, offset):
    model = SliderCrankModel(params)
    N, B = model.n_dof, w.size
    Y = _state(model, 2 * B)
    Y[N] = np.concatenate([w, w])
    scale = np.concatenate([np.ones(N - 1), np.full(N - 1, 1.0 / params.omega_1)])[:, None]
    rows = np.r_[1:N, N + 1:2 * N]
    size = math.sqrt(2 * (N - 1)) * offset
    delta = np.full((2 * (N - 1), B), offset)
    zero, tq = np.zeros(2 * B), np.empty(2 * B)
    n_sub = n_substeps(model, chunk, w.max())
    n_chunks = max(3, math.ceil(horizon / chunk))
    log_growth = np.zeros((n_chunks, B))
    total = np.zeros(B)
    for k in range(n_chunks):
        Y[rows, :B] = 0.0
        Y[rows, B:] = delta / scale
        Y[0, B:] = Y[0, :B]
        advance(model, Y, zero, zero, chunk, n_sub, True, tq)
        d = (Y[rows, B:] - Y[rows, :B]) * scale
        norm = np.sqrt(np.sum(d * d, axis=0))
        total += np.log(norm / size)
        log_growth[k] = total
        delta = d * (size / norm)
    t = chunk * np.arange(1, n_chunks + 1)
    sel = t >= t[-1] / 3
    return np.polyfit(t[sel], log_growth[sel], 1)[0]


def imposed_speed_run(params: SliderCrankParams, Omega: float, horizon: float,
                      samples_per_period: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One imposed-speed run from a straight rod: (t (T,), y (T, 2N), torque (T,)), the
    torque [N m] being the mean motor torque that imposed the speed over each sample."""
    model = SliderCrankModel(params)
    w = Omega * params.omega_1
    Y = _state(model, 1)
    Y[model.n_dof] = w
    dt = 2 * math.pi / (2 * w) / samples_per_period
    n_sub = n_substeps(model, dt, w)
    zero, tq = np.zeros(1), np.empty(1)
    n_steps = int(round(horizon / dt))
    out = np.empty((n_steps + 1, Y.shape[0]))
    torque = np.full(n_steps + 1, np.nan)
    out[0] = Y[:, 0]
    for k in range(n_steps):
        advance(model, Y, zero, zero, dt, n_sub, True, tq)
        out[k + 1] = Y[:, 0]
        torque[k + 1] = tq[0]
    return np.arange(n_steps + 1) * dt, out, torque


def poincare(theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Values of x where the (increasing) crank angle crosses a multiple of 2 pi,
    interpolated linearly between samples."""
    k = np.floor(theta / (2 * math.pi))
    idx = np.nonzero(np.diff(k) > 0)[0]
    if idx.size == 0:
        return np.zeros(0)
    a = (2 * math.pi * k[idx + 1] - theta[idx]) / (theta[idx + 1] - theta[idx])
    return x[idx] + a * (x[idx + 1] - x[idx])


def poincare_period(points: np.ndarray, scale: float, tol: float = 1e-2, max_period: int = 4) -> int:
    """Smallest k <= max_period with |P[i+k] - P[i]| <= tol * scale for every i (the
    response repeats every k revolutions); 0 when none does (irregular) or when fewer than
    2k + 1 crossings are available."""
    for k in range(1, max_period + 1):
        if points.size < 2 * k + 1:
            return 0
        if np.max(np.abs(points[k:] - points[:-k])) <= tol * scale:
            return k
    return 0
