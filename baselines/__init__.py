"""Model-based and practitioner baseline controllers with stable-baselines3's predict protocol.

=================  ========================================================  ==============
name               controller                                                tasks
=================  ========================================================  ==============
``fl``             feedback linearization / computed torque (paper §4.1)     both
``smc-sign``       sliding mode, sign(s) (paper §4.2, chattering)            constant speed
``smc-eq``         sliding mode, equivalent control (Filippov, paper)        constant speed
``smc-bl``         sliding mode, boundary layer sat(s/phi)                   constant speed
``pi-dvf``         PI crank speed + direct modal velocity feedback           both
``pi-dvf-tuned``   the same, speed loop tuned for the nominal plant          free crank
``pi-dvf-ct``      the tuned one, its speed loop through computed torque     free crank
``open-loop``      constant torque, zero voltage                             both
``mpc``            model-predictive control, OSQP (the ``mpc`` extra)        both
``optimum``        oracle: the episode's lowest RMS w(l/2) under the limits  constant speed
``best-return``    oracle: the episode's best return under the limits        constant speed
``reference``      oracle: long-horizon MPC on the episode's true plant      free crank
=================  ========================================================  ==============

``optimum``, ``best-return`` (:mod:`baselines.optimum`) and ``reference``
(:mod:`baselines.reference`) are oracles, the yardsticks of the gaps: they read the true
state or plant of the episode through ``bind_episode(env)``, which the evaluation protocol
calls after each reset, and are listed by :func:`applicable` only with ``oracles=True``.
``mpc`` and ``reference`` need OSQP (the ``mpc`` extra) at construction.

>>> import baselines
>>> [n for n in baselines.applicable("SliderCrankConstantSpeed-v0") if n != "mpc"]
['fl', 'smc-sign', 'smc-eq', 'smc-bl', 'pi-dvf', 'open-loop']
>>> baselines.applicable("SliderCrankConstantSpeed-v0", oracles=True)[-2:]
['optimum', 'best-return']
>>> [n for n in baselines.applicable("SliderCrank-v0", oracles=True) if n != "mpc"]
['fl', 'pi-dvf', 'pi-dvf-tuned', 'pi-dvf-ct', 'open-loop', 'reference']
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .base import Controller, EnvInfo, describe_env
from .feedback_linearization import FeedbackLinearization
from .mpc import MPC
from .optimum import BestReturn, Optimum
from .practitioner import ComputedTorquePIModalVelocityFeedback, OpenLoop, PIModalVelocityFeedback, TunedPIModalVelocityFeedback
from .reference import Reference
from .sliding_mode import SlidingMode

#: Every baseline, in table order: its class and the constructor options it is registered with.
REGISTERED: tuple[tuple[type, dict[str, Any]], ...] = (
    (FeedbackLinearization, {}),
    *((SlidingMode, {"variant": variant}) for variant in SlidingMode.variant_names),
    (PIModalVelocityFeedback, {}),
    (TunedPIModalVelocityFeedback, {}),
    (ComputedTorquePIModalVelocityFeedback, {}),
    (OpenLoop, {}),
    (MPC, {}),
    (Optimum, {}),
    (BestReturn, {}),
    (Reference, {}),
)


def registered_name(cls: type, options: Mapping[str, Any]) -> str:
    """The name a class registers under: its ``name``, or its variant's (``variant_names``)."""
    variants = getattr(cls, "variant_names", None)
    return variants[options["variant"]] if variants and "variant" in options else cls.name


#: name -> (class, options), keyed by each class's own name.
BASELINES: dict[str, tuple[type, dict[str, Any]]] = {registered_name(cls, opts): (cls, opts)
                                                      for cls, opts in REGISTERED}

#: The oracles: policies that read the true episode through ``bind_episode`` rather than
#: observations alone (the yardsticks of the gaps).
ORACLES = tuple(name for name, (cls, _opts) in BASELINES.items() if callable(getattr(cls, "bind_episode", None)))


def make(name: str, env, env_kwargs: Mapping[str, Any] | None = None, **options: Any) -> Controller:
    """Build the baseline ``name`` for an env (id + ``gym.make`` kwargs, or an env instance).

    ``options`` go to the controller's constructor (gains, ``nominal_params``...)."""
    if name not in BASELINES:
        raise ValueError(f"name must be one of {sorted(BASELINES)}, got {name!r}")
    cls, defaults = BASELINES[name]
    return cls(env, env_kwargs, **{**defaults, **options})


def applicable(env_id: str, env_kwargs: Mapping[str, Any] | None = None, *, oracles: bool = False) -> list[str]:
    """Names of the baselines that run on this env (in registry order): the controllers
    that act on the full-state observation, plus with ``oracles`` the :data:`ORACLES`
    whose problem applies there (``Optimum.applies``)."""
    from slidercrank_env.envs import make_layout

    kwargs = dict(env_kwargs or {})
    layout = make_layout(env_id, **kwargs)
    names = []
    for name, (cls, _kw) in BASELINES.items():
        if name in ORACLES:
            if oracles and cls.applies(env_id, kwargs):
                names.append(name)
        elif layout.kind == "state" and bool(layout.prescribed) in cls.supports:
            names.append(name)
    return names


__all__ = ["BASELINES", "ORACLES", "REGISTERED", "registered_name", "make", "applicable", "Controller", "EnvInfo",
           "describe_env", "FeedbackLinearization", "SlidingMode", "PIModalVelocityFeedback",
           "TunedPIModalVelocityFeedback", "ComputedTorquePIModalVelocityFeedback", "OpenLoop", "Optimum",
           "BestReturn", "MPC", "Reference"]
