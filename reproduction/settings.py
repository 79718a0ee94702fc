"""What the reproduction simulates: every grid, torque and horizon in one frozen dataclass.

The paper gives no torque, horizon or grid for its figures; the values chosen here are
stated in REPORT.md. :meth:`Settings.quick_settings` is a reduced version of every study (for the
test suite and a fast look), with the same code paths.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np


def _grid(start: float, stop: float, step: float) -> np.ndarray:
    return np.round(np.arange(start, stop + step / 2, step), 10)


@dataclass(frozen=True)
class Settings:
    """Grids and horizons of every study (SI units; speeds Omega in units of omega_1)."""

    # Figs. 2-4 and 9: free crank under constant motor torque, from rest
    torques: tuple[float, ...] = (0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05)
    """constant motor torques [N m]; claims are checked over all of them"""
    figure_torque: float = 0.01
    """the torque drawn in the phase-plane figures [N m]"""
    free_horizon: float = 120.0
    """simulated time [s]: long enough for the crank speed to settle"""
    steady_window: float = 20.0
    """final window [s] over which steady amplitude and periodicity are measured"""
    dt: float = 0.005
    """sampling period of the free-crank runs [s]"""
    max_crank_speed: float = 60.0
    """bound on the crank speed [rad/s] used to size the RK4 sub-steps"""

    # Figs. 5-7: imposed crank speed
    fr_grid: tuple[float, float, float] = (0.1, 2.5, 0.005)
    """frequency-response speeds Omega: (start, stop, step)"""
    fr_transient_tc: float = 32.0
    """transient skipped, in rod time constants 1/(zeta omega_1)"""
    fr_revolutions: float = 2.0
    """revolutions of the slowest speed over which the amplitude is taken"""
    fr_crank_lengths: tuple[float, ...] = (0.003, 0.01, 0.03, 0.1)
    """crank lengths r [m] of the frequency responses (Fig. 7a); the first is Fig. 6's"""
    fr_slider_masses: tuple[float, ...] = (0.5, 5.0)
    """slider masses m_s [kg] (Fig. 7b)"""
    fr_flexural: tuple[float, ...] = (0.2, 20.0)
    """flexural rigidities EI [N m^2] (Fig. 7c)"""
    phase_horizon: float = 25.0
    """Fig. 5: imposed-speed run at Omega = 1 from a straight rod [s]"""
    cs_crank_lengths: tuple[float, float, int] = (0.02, 0.29, 28)
    """critical-speed crank lengths: linspace(start, stop, count) [m]"""
    cs_grid: tuple[tuple[float, float, float], ...] = ((0.1, 0.6, 0.02), (0.605, 1.2, 0.005), (1.24, 8.0, 0.04))
    """critical-speed Omegas: concatenated (start, stop, step) pieces, finest near Omega = 1"""
    cs_horizon: float = 20.0
    """horizon of each growth-rate estimate [s]"""

    # Figs. 10-13: closed loop (the paper's controllers on the Gymnasium environments)
    cl_horizon: float = 5.0
    """closed-loop episode length [s] (the environments' default)"""
    cl_switch_on: float = 1.0
    """controller switched on after this time; zero input before (paper §4.1) [s]"""
    cl_omega_ref: float = 0.4
    """crank speed to hold, in units of omega_1 (paper §4.2)"""
    cl_steady_decays: float = 12.0
    """real-limit runs judged at the periodic steady state: settling time in rod decay times 1/(zeta omega_1)"""
    cl_steady_periods: int = 5
    """crank periods at the end over which the steady RMS is taken (and as many before, to check it settled)"""
    quick: bool = False

    def __post_init__(self):
        if not self.cl_steady_decays > 0:
            raise ValueError(f"cl_steady_decays must be positive, got {self.cl_steady_decays!r}")
        if isinstance(self.cl_steady_periods, bool) or not isinstance(self.cl_steady_periods, int) \
                or self.cl_steady_periods < 1:
            raise ValueError(f"cl_steady_periods must be a positive integer, got {self.cl_steady_periods!r}")

    @classmethod
    def full(cls) -> Settings:
        return cls()

    @classmethod
    def quick_settings(cls) -> Settings:
        """Every study on a small grid and short horizons (seconds instead of minutes)."""
        return replace(cls(), torques=(0.01, 0.05), free_horizon=40.0, steady_window=10.0,
                       fr_grid=(0.3, 1.3, 0.01), fr_transient_tc=8.0, fr_revolutions=1.0,
                       fr_crank_lengths=(0.003, 0.1), phase_horizon=10.0,
                       cs_crank_lengths=(0.05, 0.29, 4), cs_grid=((0.7, 1.1, 0.02), (1.2, 6.0, 0.2)),
                       cs_horizon=10.0, cl_horizon=3.0, cl_steady_decays=3.0,
                       cl_steady_periods=2, quick=True)

    @property
    def fr_omegas(self) -> np.ndarray:
        return _grid(*self.fr_grid)

    @property
    def cs_r(self) -> np.ndarray:
        start, stop, count = self.cs_crank_lengths
        return np.linspace(start, stop, int(count))

    @property
    def cs_omegas(self) -> np.ndarray:
        return np.unique(np.concatenate([_grid(*piece) for piece in self.cs_grid]))

    def to_dict(self) -> dict:
        return asdict(self)
