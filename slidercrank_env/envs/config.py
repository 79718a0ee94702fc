"""Environment arguments: defaults, validation (once, at construction) and the resolved,
JSON-able config dict that every environment exposes as ``env.unwrapped.config``.

:func:`env_config` and :func:`make_layout` give the config and the observation layout of
a task without building an environment.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from ..errors import unexpected_keywords_message
from ..physics import SliderCrankModel, SliderCrankParams, substeps
from .tasks import CONSTANT_SPEED, DEFAULT_WEIGHTS, KINDS, V0, W_FAIL_PER_LENGTH, W_SCALE_PER_LENGTH, ObservationLayout

__all__ = ["V0", "CONSTANT_SPEED", "TASK_IDS", "DEFAULT_WEIGHTS", "W_FAIL_PER_LENGTH", "W_SCALE_PER_LENGTH",
           "env_config", "make_layout", "task_id", "substeps_for"]

TASK_IDS = (V0, CONSTANT_SPEED)

#: Default episode: 5 s, 500 control periods of 10 ms (the registered time limit).
EPISODE_SECONDS = 5.0
DEFAULT_EPISODE_STEPS = 500
#: A crank turning more than this per RK4 sub-step (rad) is no longer resolved: diverged.
MAX_ANGLE_PER_SUBSTEP = 1.0

DEFAULTS: dict[str, Any] = {
    "params": None,
    "omega_ref": None,
    "omega_ref_range": None,
    "ideal_actuators": False,
    "randomize": None,
    "obs_noise": 0.0,
    "action_delay": 0,
    "start": "at_speed",
    "initial_deflection": 1e-3,
    "observation": "state",
    "reward_weights": None,
    "dt": 0.01,
}

_RANDOMIZABLE = tuple(f.name for f in fields(SliderCrankParams) if f.name not in ("n_modes", "axial_load"))
_OMEGA_AXIS = ("EI", "rho_A", "l")  # the fields that move the natural frequencies


def task_id(env_id: str) -> str:
    """Canonical id from "SliderCrank-v0" or "slidercrank_env:SliderCrank-v0"."""
    name = env_id.split(":", 1)[-1] if isinstance(env_id, str) else env_id
    if name not in TASK_IDS:
        raise ValueError(f"env_id must be one of {TASK_IDS} (optionally prefixed 'slidercrank_env:'), got {env_id!r}")
    return name


def _real(name: str, value: Any, lo: float = -math.inf, hi: float = math.inf, *, open_lo: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < lo or v > hi or (open_lo and v == lo):
        lo_s = f"({lo}" if open_lo else f"[{lo}"
        raise ValueError(f"{name} must be a finite number in {lo_s}, {hi}], got {value!r}")
    return v


def _pair(name: str, value: Any, lo: float, hi: float, open_lo: bool = True) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"{name} must be a pair [lo, hi], got {value!r}")
    a = _real(f"{name}[0]", value[0], lo, hi, open_lo=open_lo)
    b = _real(f"{name}[1]", value[1], lo, hi, open_lo=open_lo)
    if a > b:
        raise ValueError(f"{name} must have lo <= hi, got {value!r}")
    return [a, b]


def _bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be a bool, got {value!r}")
    return value


def _choice(name: str, value: Any, options: tuple) -> str:
    if value not in options:
        raise ValueError(f"{name} must be one of {options}, got {value!r}")
    return value


def _params(value: Any) -> SliderCrankParams:
    if value is None:
        return SliderCrankParams.paper()
    if isinstance(value, SliderCrankParams):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"params must be a dict for SliderCrankParams.from_dict, got {value!r}")
    return SliderCrankParams.from_dict(value)


def _randomize(value: Any, nominal: SliderCrankParams) -> dict[str, list[float]]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"randomize must be a dict {{field: [lo_factor, hi_factor]}}, got {value!r}")
    out = {}
    for key in sorted(value):
        if key not in _RANDOMIZABLE:
            raise ValueError(f"randomize: {key!r} is not a randomizable parameter; valid: {list(_RANDOMIZABLE)}")
        out[key] = _pair(f"randomize[{key!r}]", value[key], 0.0, 1e3)
    keys = list(out)
    corners = itertools.product(*[out[k] for k in keys]) if len(keys) <= 10 else \
        [[out[k][i] for k in keys] for i in (0, 1)]
    for corner in corners:
        try:
            nominal.replace(**{k: getattr(nominal, k) * f for k, f in zip(keys, corner)})
        except ValueError as err:
            raise ValueError(f"randomize: the range {out} gives invalid parameters ({err})") from None
    return out


def _weights(value: Any, tid: str) -> dict[str, float]:
    weights = dict(DEFAULT_WEIGHTS[tid])
    if value is None:
        return weights
    if not isinstance(value, Mapping):
        raise ValueError(f"reward_weights must be a dict, got {value!r}")
    for key, w in value.items():
        if key not in weights:
            extra = " (the constant-speed task has no tracking term)" if key == "tracking" else ""
            raise ValueError(f"reward_weights: unknown term {key!r}{extra}; valid: {sorted(weights)}")
        weights[key] = _real(f"reward_weights[{key!r}]", w, 0.0, 1e6)
    return weights


#: The reference speed [omega_1] of an episode when neither omega_ref nor omega_ref_range is given.
DEFAULT_OMEGA_REF = 0.4


def _speed(omega_ref: Any, omega_ref_range: Any) -> tuple[float | None, list[float] | None]:
    """(omega_ref, omega_ref_range) resolved: one speed, or a range and no single speed."""
    if omega_ref is not None and omega_ref_range is not None:
        raise ValueError(f"omega_ref={omega_ref!r} and omega_ref_range={omega_ref_range!r} conflict: the first fixes "
                         f"the reference speed, the second draws it per episode; give one of them")
    if omega_ref_range is not None:
        return None, _pair("omega_ref_range", omega_ref_range, 0.0, 5.0)
    speed = DEFAULT_OMEGA_REF if omega_ref is None else omega_ref
    return _real("omega_ref", speed, 0.0, 5.0, open_lo=True), None


def env_config(env_id: str, **kwargs: Any) -> dict:
    """Validated, resolved and JSON-able keyword arguments of a task (defaults filled in).

    ``render_mode`` is accepted and left out (it is display, not task). Unknown keyword
    arguments raise ``TypeError`` in Python's wording (``got an unexpected keyword argument
    'x'``) plus the valid names; invalid values raise ``ValueError`` naming the argument.

    >>> cfg = env_config("SliderCrank-v0", omega_ref=0.3)
    >>> cfg["omega_ref"], cfg["start"], cfg["params"]["n_modes"]
    (0.3, 'at_speed', 1)
    """
    tid = task_id(env_id)
    kwargs.pop("render_mode", None)
    unknown = sorted(set(kwargs) - set(DEFAULTS))
    if unknown:
        raise TypeError(unexpected_keywords_message(tid, unknown, sorted(DEFAULTS) + ["render_mode"]))
    given = {**DEFAULTS, **kwargs}
    nominal = _params(given["params"])
    cfg: dict[str, Any] = {"params": nominal.to_dict()}
    cfg["omega_ref"], cfg["omega_ref_range"] = _speed(given["omega_ref"], given["omega_ref_range"])
    cfg["ideal_actuators"] = _bool("ideal_actuators", given["ideal_actuators"])
    cfg["randomize"] = _randomize(given["randomize"], nominal)
    cfg["obs_noise"] = _real("obs_noise", given["obs_noise"], 0.0, 10.0)
    delay = given["action_delay"]
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= 1000:
        raise ValueError(f"action_delay must be an integer number of control steps in [0, 1000], got {delay!r}")
    cfg["action_delay"] = delay
    starts = ("at_speed",) if tid == CONSTANT_SPEED else ("rest", "at_speed")
    cfg["start"] = _choice("start", given["start"], starts)
    cfg["initial_deflection"] = _real("initial_deflection", given["initial_deflection"], 0.0, nominal.l / 10)
    cfg["observation"] = _choice("observation", given["observation"], KINDS)
    cfg["reward_weights"] = _weights(given["reward_weights"], tid)
    cfg["dt"] = _real("dt", given["dt"], 0.0, 1.0, open_lo=True)
    return cfg


def nominal_params(cfg: Mapping[str, Any]) -> SliderCrankParams:
    return SliderCrankParams.from_dict(cfg["params"])


def make_layout(env_id: str, **kwargs: Any) -> ObservationLayout:
    """The observation layout of a task and its arguments, without building an env.

    >>> make_layout("SliderCrankConstantSpeed-v0").names
    ('cos_theta', 'sin_theta', 'omega', 'q_1', 'q_dot_1', 'prev_voltage')
    """
    cfg = env_config(env_id, **kwargs)
    return layout_of(cfg, task_id(env_id) == CONSTANT_SPEED)


def layout_of(cfg: Mapping[str, Any], prescribed: bool) -> ObservationLayout:
    p = nominal_params(cfg)
    return ObservationLayout(n_modes=p.n_modes, r=p.r, omega_1=p.omega_1, prescribed=prescribed,
                             kind=cfg["observation"], l=p.l, t_b=p.t_b)


def speed_range(cfg: Mapping[str, Any], omega_1: float) -> tuple[float, float]:
    """(lowest, highest) reference speed of the episodes [rad/s]."""
    lo, hi = cfg["omega_ref_range"] or (cfg["omega_ref"], cfg["omega_ref"])
    return lo * omega_1, hi * omega_1


def substeps_for(cfg: Mapping[str, Any], nominal: SliderCrankParams) -> int:
    """RK4 sub-steps per control period: the physics' rule (:func:`~slidercrank_env.physics.substeps`)
    at the highest reference speed, for every corner of the randomization range."""
    dt = cfg["dt"]
    ranges = [cfg["randomize"].get(k, [1.0, 1.0]) for k in _OMEGA_AXIS]
    omega_hi = speed_range(cfg, nominal.omega_1)[1]
    n_sub = 1
    for corner in itertools.product(*ranges):
        p = nominal.replace(**{k: getattr(nominal, k) * f for k, f in zip(_OMEGA_AXIS, corner)})
        n_sub = max(n_sub, substeps(SliderCrankModel(p), dt, crank_speed=omega_hi))
    return n_sub
