"""Starting states "at speed": the rod on its steady forced vibration at constant crank speed.

A crank that has been running at a constant speed ω carries the rod on a periodic
orbit q*(θ), q̇*(θ) (the steady response of the prescribed-speed model, docs/model.md §6).
Starting there, rather than undeflected, removes the start-up transient (which at
0.4 ω1 overshoots the steady 18.5 mm peak to 24 mm). :class:`SteadyOrbits` computes the
orbit once per env construction on a grid of speeds and crank angles and interpolates
it at each reset.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._jit import JIT
from ..physics import SliderCrankModel, advance, substeps

#: Settling time in decay times of mode 1, 1/(ζ ω1); capped at MAX_SETTLE seconds.
SETTLE_DECAYS = 8.0
MAX_SETTLE = 100.0


class SteadyOrbits:
    """Steady orbits of the prescribed-speed model for speeds in [omega_lo, omega_hi].

    ``table[g, j]`` is the state (q, q_dot) at speed ``omegas[g]`` and crank angle
    ``2π j / n_theta``. :meth:`states` interpolates linearly in speed and angle.
    """

    def __init__(self, model: SliderCrankModel, omega_lo: float, omega_hi: float, n_omega: int = 33,
                 n_theta: int = 128):
        p = model.params
        self.model = model
        self.n_theta = n_theta
        self.omegas = np.linspace(omega_lo, omega_hi, n_omega if omega_hi > omega_lo else 1)
        decay = p.zeta * p.omega_1
        self.settle = min(SETTLE_DECAYS / decay, MAX_SETTLE) if decay > 0 else 0.0
        self.table = self._compute()

    def _compute(self) -> np.ndarray:
        model, n = self.model, self.model.params.n_modes
        G, N = len(self.omegas), n + 1
        zero, out = np.zeros(1), np.empty(1)
        n_settle = substeps(model, self.settle) if self.settle > 0 else 0
        w_lo, w_hi = float(self.omegas.min()), float(self.omegas.max())
        span = min(2 * math.pi / w_lo, MAX_SETTLE)  # one revolution of the slowest
        dt = min(2 * math.pi / (w_hi * self.n_theta), span / self.n_theta)
        n_samples = math.ceil(span / dt - 1e-9)
        n_sub = substeps(model, dt)
        samples = np.empty((n_samples, 2 * N, G))
        # one speed at a time: the one-column physics, the one a single env runs (one compile)
        for g, omega in enumerate(self.omegas):
            Y = np.zeros((2 * N, 1))
            Y[N] = omega
            if n_settle:
                advance(model, Y, zero, zero, self.settle, n_settle, True, out)
            for k in range(n_samples):
                samples[k, :, g] = Y[:, 0]
                advance(model, Y, zero, zero, dt, n_sub, True, out)
        grid = 2 * math.pi * np.arange(self.n_theta) / self.n_theta
        table = np.empty((G, self.n_theta, 2 * n))
        rows = list(range(1, N)) + list(range(N + 1, 2 * N))
        for g in range(G):
            theta = np.mod(samples[:, 0, g], 2 * math.pi)
            for c, row in enumerate(rows):
                table[g, :, c] = np.interp(grid, theta, samples[:, row, g], period=2 * math.pi)
        # no steady orbit within the model (unbounded growth): start undeflected there
        bad = ~np.all(np.isfinite(table), axis=(1, 2)) | (np.abs(table[:, :, :n]).max(axis=(1, 2)) > model.params.l)
        table[bad] = 0.0
        return table

    @property
    def speed_span(self) -> tuple[float, float]:
        return float(self.omegas[0]), float(self.omegas[-1])

    def states(self, omega, theta) -> np.ndarray:
        """(q, q_dot) of shape (k, 2n) at speeds ``omega`` and crank angles ``theta``."""
        omega, theta = np.broadcast_arrays(np.asarray(omega, dtype=np.float64), np.asarray(theta, dtype=np.float64))
        out = np.empty((omega.size, self.table.shape[2]))
        for j, (w, th) in enumerate(zip(omega.ravel(), theta.ravel())):
            orbit_state(self.table, *self.speed_span, w, th, out[j])
        return out


@njit(**JIT)
def orbit_state(table, w_lo, w_hi, omega, theta, out):
    """Bilinear interpolation of ``table`` (G speeds from w_lo to w_hi, M angles over one
    revolution, 2n states) at (omega, theta) into ``out``; speeds outside are clamped."""
    G, M, S = table.shape
    g0, fg = 0, 0.0
    if G > 1:
        u = (omega - w_lo) / (w_hi - w_lo) * (G - 1)
        g0 = min(max(int(math.floor(u)), 0), G - 2)
        fg = min(max(u - g0, 0.0), 1.0)
    g1 = min(g0 + 1, G - 1)
    x = (theta % (2.0 * math.pi)) / (2.0 * math.pi) * M
    j0 = int(math.floor(x)) % M
    j1 = (j0 + 1) % M
    fj = x - math.floor(x)
    for s in range(S):
        lo = (1.0 - fj) * table[g0, j0, s] + fj * table[g0, j1, s]
        hi = (1.0 - fj) * table[g1, j0, s] + fj * table[g1, j1, s]
        out[s] = (1.0 - fg) * lo + fg * hi
