"""Gymnasium environments of the flexible slider-crank.

- ``SliderCrank-v0`` (:class:`SliderCrankEnv`, vector :class:`SliderCrankVectorEnv`):
  motor torque and piezo voltage; hold the crank at ω_ref while suppressing vibration.
- ``SliderCrankConstantSpeed-v0`` (:class:`SliderCrankConstantSpeedEnv`, vector
  :class:`SliderCrankConstantSpeedVectorEnv`): prescribed crank speed, piezo voltage only.

Both run one compiled batched step (:mod:`.core`); the single env is a batch of one.
The SB3 adapter lives in :mod:`slidercrank_env.envs.sb3` (imports stable-baselines3; not
imported here).
"""

from .actions import IDEAL_BOUND, scale_action, unscale_action
from .config import CONSTANT_SPEED, DEFAULT_EPISODE_STEPS, TASK_IDS, V0, env_config, make_layout
from .observation import ObservationLayout
from .recording import record_episode
from .single import SliderCrankConstantSpeedEnv, SliderCrankEnv
from .vector import SliderCrankConstantSpeedVectorEnv, SliderCrankVectorEnv

__all__ = ["SliderCrankEnv", "SliderCrankConstantSpeedEnv", "SliderCrankVectorEnv",
           "SliderCrankConstantSpeedVectorEnv", "ObservationLayout", "env_config", "make_layout",
           "scale_action", "unscale_action", "record_episode", "TASK_IDS", "V0", "CONSTANT_SPEED",
           "DEFAULT_EPISODE_STEPS", "IDEAL_BOUND"]
