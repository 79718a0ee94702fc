"""Physical parameters of the flexible slider-crank, validated at construction.

Every field is a plain number (SI units, given in each field's ``metadata``), so a
parameter set round-trips through JSON and through ``gym.make(...)`` keyword arguments.
Derived quantities (natural frequencies, rod mass, piezo moment per volt, modal piezo
gains) are properties computed from the fields, never stored copies.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import unexpected_keywords_message

STEEL_DENSITY = 7850.0  # kg/m^3, paper Table 1
PAPER_ROD_RADIUS = 0.02  # m, Table 1's H read in SI (see docs/model.md §11)


def _f(default: float, unit: str, doc: str):
    return field(default=default, metadata={"unit": unit, "doc": doc})


@dataclass(frozen=True)
class SliderCrankParams:
    """Parameters of the flexible slider-crank with a piezo-actuated connecting rod.

    Build one with a preset, :meth:`paper` (the default, docs/model.md §10) or
    :meth:`steel_strip`, optionally overriding fields; or from a plain mapping with
    :meth:`from_dict`. Invalid values raise ``ValueError`` naming the field.
    """

    r: float = _f(0.10, "m", "crank length")
    l: float = _f(0.30, "m", "connecting-rod length")
    m_s: float = _f(0.5, "kg", "slider mass")
    EI: float = _f(0.2, "N m^2", "flexural rigidity of the rod (with the piezo layers)")
    rho_A: float = _f(STEEL_DENSITY * math.pi * PAPER_ROD_RADIUS**2, "kg/m", "rod mass per length")
    m_c: float = _f(STEEL_DENSITY * math.pi * PAPER_ROD_RADIUS**2 * 0.10, "kg", "crank mass (only weighs with g > 0; sets I_c)")
    r_c: float = _f(0.05, "m", "distance of the crank's centre of mass from the pivot")
    I_rotor: float = _f(1e-3, "kg m^2", "motor rotor inertia added to the crank's")
    g: float = _f(0.0, "m/s^2", "gravity along -y; 0 = horizontal plane (the paper)")
    zeta: float = _f(0.02, "1", "modal damping ratio of every bending mode")
    c_theta: float = _f(1e-3, "N m s", "crank bearing viscous loss")
    x1: float = _f(0.015, "m", "start of the piezo patch along the rod")
    x2: float = _f(0.285, "m", "end of the piezo patch along the rod")
    E_a: float = _f(30.3e9, "Pa", "Young's modulus of the piezo layers")
    t_a: float = _f(0.18e-3, "m", "thickness of one piezo layer")
    w_a: float = _f(20e-3, "m", "width of the piezo layers")
    free_strain_per_volt: float = _f(0.8e-6, "1/V", "piezo free strain d31/t_a per volt")
    E_b: float = _f(200e9, "Pa", "Young's modulus of the rod section under the patch")
    w_b: float = _f(20e-3, "m", "width of the rod section under the patch")
    t_b: float = _f(0.767e-3, "m", "thickness of the rod section under the patch")
    torque_limit: float = _f(1.0, "N m", "motor torque limit")
    voltage_limit: float = _f(1000.0, "V", "piezo voltage limit")
    n_modes: int = field(default=1, metadata={"unit": "1", "doc": "number of pinned-pinned bending modes"})
    axial_load: bool = field(default=False, metadata={"unit": "-", "doc": "axial-load (geometric stiffness), docs/model.md §7"})

    def __post_init__(self) -> None:
        _validate(self)

    # ----- presets -------------------------------------------------------------
    @classmethod
    def paper(cls, n_modes: int = 1, **overrides: Any) -> SliderCrankParams:
        """Table 1 of the paper read in SI units (docs/model.md §10). The crank is a bar of the
        rod's section, so unless overridden ``m_c = rho_A r`` and ``r_c = r/2``."""
        return cls._preset({}, n_modes, overrides)

    @classmethod
    def steel_strip(cls, n_modes: int = 1, **overrides: Any) -> SliderCrankParams:
        """A physical 20 x 0.843 mm spring-steel strip rod (EI = 0.2 N m^2, 40 g).

        Under ``axial_load=True`` the slider's inertia load amplifies the vibration from
        Omega ~ 0.14 (peak inertia force = Euler load) and the rod buckles dynamically above
        Omega ~ 0.18 (Floquet multiplier > 1; docs/model.md). Holding Omega = 0.4 needs ~10 N m,
        above the default 1 N m motor limit."""
        t_b = 0.843e-3
        base = {"t_b": t_b, "rho_A": STEEL_DENSITY * 20e-3 * t_b}
        return cls._preset(base, n_modes, overrides)

    @classmethod
    def _preset(cls, base: dict, n_modes: int, overrides: Mapping[str, Any]) -> SliderCrankParams:
        _reject_unknown(overrides, cls.__name__)
        values = {**base, "n_modes": n_modes, **overrides}
        r = _real(values.get("r", cls.r), "r")
        rho_A = _real(values.get("rho_A", cls.rho_A), "rho_A")
        values.setdefault("m_c", rho_A * r)
        values.setdefault("r_c", r / 2)
        return cls(**values)

    @classmethod
    def from_dict(cls, mapping: Mapping[str, Any] | None) -> SliderCrankParams:
        """Build from plain data: ``{"preset": "paper"|"steel_strip", <field>: value}``.

        Unknown keys raise ``ValueError`` naming them."""
        data = dict(mapping or {})
        preset = data.pop("preset", "paper")
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        n_modes = data.pop("n_modes", 1)
        _reject_unknown(data, "from_dict", ValueError)
        return PRESETS[preset](cls, n_modes=n_modes, **data)

    def to_dict(self) -> dict:
        """Plain-data view (JSON-able); ``from_dict(p.to_dict()) == p``."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> SliderCrankParams:
        _reject_unknown(changes, "replace")
        return dataclasses.replace(self, **changes)

    # ----- derived quantities --------------------------------------------------
    @property
    def lam(self) -> float:
        """Crank-to-rod length ratio r/l (< 1)."""
        return self.r / self.l

    @property
    def rod_mass(self) -> float:
        """Rod mass rho_A l [kg]."""
        return self.rho_A * self.l

    @property
    def modal_mass(self) -> float:
        """Modal mass of every pinned-pinned mode, rho_A l / 2 [kg]."""
        return self.rho_A * self.l / 2

    @property
    def I_c(self) -> float:
        """Crank + rotor inertia about the pivot, m_c r^2/3 + I_rotor [kg m^2]."""
        return self.m_c * self.r**2 / 3 + self.I_rotor

    @property
    def mode_numbers(self) -> np.ndarray:
        return np.arange(1, self.n_modes + 1, dtype=np.float64)

    @property
    def omegas(self) -> np.ndarray:
        """Pinned-pinned natural frequencies omega_i = (i pi / l)^2 sqrt(EI/rho_A) [rad/s]."""
        return (self.mode_numbers * math.pi / self.l) ** 2 * math.sqrt(self.EI / self.rho_A)

    @property
    def omega_1(self) -> float:
        """First natural frequency [rad/s]."""
        return float(self.omegas[0])

    @property
    def gamma(self) -> float:
        """Stiffness ratio of rod section to piezo layer, E_b w_b t_b / (E_a w_a t_a)."""
        return self.E_b * self.w_b * self.t_b / (self.E_a * self.w_a * self.t_a)

    @property
    def c_V(self) -> float:
        """Piezo bending moment per volt (Crawley-de Luis, paper Eq. 14) [N m/V]."""
        g = self.gamma
        return self.E_a * self.w_a * self.t_a * self.t_b * g / (g + 6) * self.free_strain_per_volt

    @property
    def piezo_slope_jump(self) -> np.ndarray:
        """phi_i'(x2) - phi_i'(x1) for every mode [1/m]."""
        k = self.mode_numbers * math.pi / self.l
        return k * (np.cos(k * self.x2) - np.cos(k * self.x1))

    @property
    def piezo_gains(self) -> np.ndarray:
        """Generalized force on each mode per volt, c_V (phi_i'(x2) - phi_i'(x1)) [N/V]."""
        return self.c_V * self.piezo_slope_jump

    @property
    def midspan_shape(self) -> np.ndarray:
        """phi_i(l/2) = sin(i pi / 2): w(l/2) = midspan_shape @ q."""
        return np.round(np.sin(self.mode_numbers * math.pi / 2))

    @property
    def midspan_curvature_shape(self) -> np.ndarray:
        """phi_i''(l/2): w''(l/2) = midspan_curvature_shape @ q [1/m^2 per m]."""
        k = self.mode_numbers * math.pi / self.l
        return -(k**2) * self.midspan_shape

    @property
    def stable_step(self) -> float:
        """RK4 sub-step [s] with omega_max h = 0.3 (accuracy well inside stability)."""
        return 0.3 / float(self.omegas[-1])


PRESETS = {
    "paper": lambda cls, **kw: cls.paper(**kw),
    "steel_strip": lambda cls, **kw: cls.steel_strip(**kw),
}

_FIELD_NAMES = frozenset(f.name for f in dataclasses.fields(SliderCrankParams))

_POSITIVE = ("r", "l", "m_s", "EI", "rho_A", "m_c", "r_c", "E_a", "t_a", "w_a",
             "E_b", "w_b", "t_b", "torque_limit", "voltage_limit")
_NON_NEGATIVE = ("I_rotor", "zeta", "c_theta", "free_strain_per_volt")


def _real(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _reject_unknown(keys, caller: str, error: type[Exception] = TypeError) -> None:
    """Python's wording for an unknown keyword (TypeError), plus the valid names."""
    unknown = sorted(set(keys) - _FIELD_NAMES)
    if unknown:
        raise error(unexpected_keywords_message(caller, unknown, sorted(_FIELD_NAMES)))


def _validate(p: SliderCrankParams) -> None:
    for name in _POSITIVE + _NON_NEGATIVE + ("g", "x1", "x2"):
        _real(getattr(p, name), name)
    for name in _POSITIVE:
        if getattr(p, name) <= 0:
            unit = SliderCrankParams.__dataclass_fields__[name].metadata["unit"]
            raise ValueError(f"{name} must be positive ({unit}), got {getattr(p, name)!r}")
    for name in _NON_NEGATIVE:
        if getattr(p, name) < 0:
            raise ValueError(f"{name} must be non-negative, got {getattr(p, name)!r}")
    if p.r >= p.l:
        raise ValueError(f"r must be smaller than l (r={p.r}, l={p.l}): the crank must not pass the rod")
    if not 0 <= p.x1 < p.x2 <= p.l:
        bad = "x1" if not 0 <= p.x1 < p.l else "x2"
        raise ValueError(f"{bad}: the piezo patch needs 0 <= x1 < x2 <= l (x1={p.x1}, x2={p.x2}, l={p.l})")
    if isinstance(p.n_modes, bool) or not isinstance(p.n_modes, (int, np.integer)) or p.n_modes < 1:
        raise ValueError(f"n_modes must be an integer >= 1, got {p.n_modes!r}")
    if not isinstance(p.axial_load, (bool, np.bool_)):
        raise ValueError(f"axial_load must be a bool, got {p.axial_load!r}")
