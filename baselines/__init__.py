"""Model-based and practitioner baseline controllers with stable-baselines3's predict protocol.

=============  ========================================================  ==================
name           controller                                                tasks
=============  ========================================================  ==================
``fl``         feedback linearization / computed torque (paper §4.1)     both
``smc-sign``   sliding mode, sign(s) (paper §4.2, chattering)            constant speed
``smc-eq``     sliding mode, equivalent control (Filippov, paper)        constant speed
``smc-bl``     sliding mode, boundary layer sat(s/phi)                   constant speed
``pi-dvf``     PI crank speed + direct modal velocity feedback           both
``open-loop``  constant torque, zero voltage (the floor)                 both
=============  ========================================================  ==================

>>> import baselines
>>> baselines.applicable("SliderCrankConstantSpeed-v0")
['fl', 'smc-sign', 'smc-eq', 'smc-bl', 'pi-dvf', 'open-loop']
>>> baselines.applicable("SliderCrank-v0")
['fl', 'pi-dvf', 'open-loop']
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .base import Controller, EnvInfo, describe_env
from .feedback_linearization import FeedbackLinearization
from .practitioner import OpenLoop, PIModalVelocityFeedback
from .sliding_mode import SlidingMode

BASELINES: dict[str, tuple[type[Controller], dict[str, Any]]] = {
    "fl": (FeedbackLinearization, {}),
    "smc-sign": (SlidingMode, {"variant": "sign"}),
    "smc-eq": (SlidingMode, {"variant": "equivalent"}),
    "smc-bl": (SlidingMode, {"variant": "boundary_layer"}),
    "pi-dvf": (PIModalVelocityFeedback, {}),
    "open-loop": (OpenLoop, {}),
}


def make(name: str, env, env_kwargs: Mapping[str, Any] | None = None, **options: Any) -> Controller:
    """Build the baseline ``name`` for an env (id + ``gym.make`` kwargs, or an env instance).

    ``options`` go to the controller's constructor (gains, ``nominal_params``...)."""
    if name not in BASELINES:
        raise ValueError(f"name must be one of {sorted(BASELINES)}, got {name!r}")
    cls, defaults = BASELINES[name]
    return cls(env, env_kwargs, **{**defaults, **options})


def applicable(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> list[str]:
    """Names of the baselines that run on this env (in registry order)."""
    from slidercrank_env.envs import make_layout

    layout = make_layout(env_id, **dict(env_kwargs or {}))
    if layout.kind != "state":
        return []
    return [name for name, (cls, _kw) in BASELINES.items() if bool(layout.prescribed) in cls.supports]


__all__ = ["BASELINES", "make", "applicable", "Controller", "EnvInfo", "describe_env", "FeedbackLinearization",
           "SlidingMode", "PIModalVelocityFeedback", "OpenLoop"]
