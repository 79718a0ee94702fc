"""slidercrank-env: vibration control of a flexible slider-crank with piezo actuation.

Importing the package registers the Gymnasium ids ``SliderCrank-v0`` and
``SliderCrankConstantSpeed-v0`` (string entry points: nothing heavy is imported until an
env is made; no torch, stable-baselines3 or matplotlib). In a fresh process or a
``SubprocVecEnv`` worker, ``gym.make("slidercrank_env:SliderCrank-v0")`` imports it first.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

_ENVS = {
    "SliderCrank-v0": ("SliderCrankEnv", "SliderCrankVectorEnv"),
    "SliderCrankConstantSpeed-v0": ("SliderCrankConstantSpeedEnv", "SliderCrankConstantSpeedVectorEnv"),
}


def _register() -> None:
    for env_id, (single, vector) in _ENVS.items():
        if env_id in registry:
            continue
        register(id=env_id, entry_point=f"slidercrank_env.envs.single:{single}",
                 vector_entry_point=f"slidercrank_env.envs.vector:{vector}", max_episode_steps=500)


_register()
