"""Physics of the flexible slider-crank (numpy, scipy, numba only: no gymnasium, no torch)."""

from .integrate import advance, dynamics, reference_solve, rk4_step, simulate_rk4, substeps
from .model import SliderCrankModel, pack
from .params import PRESETS, SliderCrankParams

__all__ = ["SliderCrankParams", "SliderCrankModel", "PRESETS", "pack", "rk4_step", "simulate_rk4",
           "reference_solve", "substeps", "advance", "dynamics"]
