"""Attributes every environment of this package exposes, read from its batched core."""

from __future__ import annotations

from ..physics import SliderCrankModel, SliderCrankParams
from .tasks import ObservationLayout


class CoreAttributes:
    """The contract attributes shared by the single and the vector environments."""

    _core: object

    @property
    def params(self) -> SliderCrankParams:
        """Nominal physical parameters (before per-episode randomization)."""
        return self._core.params

    @property
    def model(self) -> SliderCrankModel:
        return self._core.model

    @property
    def layout(self) -> ObservationLayout:
        """Encodes and decodes observations (the scaling the controllers use)."""
        return self._core.layout

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return self._core.dt

    @property
    def n_substeps(self) -> int:
        """RK4 sub-steps per control period."""
        return self._core.n_sub

    @property
    def config(self) -> dict:
        """The resolved, JSON-able keyword arguments (``gym.make(id, **env.unwrapped.config)``
        rebuilds the task)."""
        return self._core.config
