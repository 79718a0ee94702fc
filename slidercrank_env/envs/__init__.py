"""Gymnasium environments of the flexible slider-crank.

- ``SliderCrank-v0`` (:class:`SliderCrankEnv`, vector :class:`SliderCrankVectorEnv`):
  motor torque and piezo voltage; hold the crank at ω_ref while suppressing vibration.
- ``SliderCrankConstantSpeed-v0`` (:class:`SliderCrankConstantSpeedEnv`, vector
  :class:`SliderCrankConstantSpeedVectorEnv`): prescribed crank speed, piezo voltage only.

Both run one compiled batched step (:mod:`.step`) on a :class:`~.core.BatchCore`; the single
env is a batch of one. Each task's reward terms, weights, failure rule and observation
channels are in :mod:`.tasks` (the module to edit, docs/extending.md), the arena's named
layout in :mod:`.arena`, the info's entries in :mod:`.info`. The SB3 adapter is
``agents/sb3_vec_env.py``.
"""

from .actions import IDEAL_BOUND, scale_action, unscale_action
from .config import CONSTANT_SPEED, DEFAULT_EPISODE_STEPS, TASK_IDS, V0, env_config, make_layout
from .recording import record_episode
from .single import SliderCrankConstantSpeedEnv, SliderCrankEnv
from .tasks import ObservationLayout
from .vector import SliderCrankConstantSpeedVectorEnv, SliderCrankVectorEnv

__all__ = ["SliderCrankEnv", "SliderCrankConstantSpeedEnv", "SliderCrankVectorEnv",
           "SliderCrankConstantSpeedVectorEnv", "ObservationLayout", "env_config", "make_layout",
           "scale_action", "unscale_action", "record_episode", "TASK_IDS", "V0", "CONSTANT_SPEED",
           "DEFAULT_EPISODE_STEPS", "IDEAL_BOUND"]
