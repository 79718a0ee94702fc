"""stable-baselines3 adapter: the native vector env as an SB3 ``VecEnv``.

SB3 cannot take a Gymnasium ``VectorEnv``; this is the one place that converts. SB3's
semantics: ``step_wait`` returns ``(obs, rewards, dones, infos)`` with ``dones =
terminated | truncated``, done envs already reset (by ``reset(options={"reset_mask": dones})``
of the native env, whose own autoreset is next-step), and per env an info dict holding the
last step's info (built when first read, :class:`~slidercrank_env.envs.info.LazyInfo`) plus
``"terminal_observation"`` and ``"TimeLimit.truncated"`` (truncated and not terminated).
Imports stable-baselines3: never imported by ``import slidercrank_env``.

>>> import numpy as np
>>> from agents.sb3_vec_env import SliderCrankSB3VecEnv
>>> venv = SliderCrankSB3VecEnv("SliderCrankConstantSpeed-v0", num_envs=2)
>>> _ = venv.seed(0)
>>> obs = venv.reset()
>>> obs, rewards, dones, infos = venv.step(np.zeros((2, 1), dtype=np.float32))
>>> obs.shape, rewards.dtype, dones.tolist(), sorted(infos[0])[:3]
((2, 6), dtype('float32'), [False, False], ['TimeLimit.truncated', 'diverged', 'failure'])
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from slidercrank_env.envs.config import CONSTANT_SPEED, DEFAULT_EPISODE_STEPS, task_id
from slidercrank_env.envs.info import INFO_KEYS, lazy_info
from slidercrank_env.envs.vector import SliderCrankConstantSpeedVectorEnv, SliderCrankVectorEnv
from slidercrank_env.envs.vector import SliderCrankVectorBase as _SliderCrankVectorBase

_ARRAY_KEYS = ("q", "q_dot")
_ENV_KEYS = frozenset(INFO_KEYS)


def _env_entries(source: tuple[dict, int]) -> dict:
    """Env i's entries of a stacked info ``source = (info, i)`` (masks dropped), as plain values."""
    info, i = source
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        if isinstance(value, dict):
            out[key] = _env_entries((value, i))
        elif key in _ARRAY_KEYS:
            out[key] = value[i].copy()
        else:
            out[key] = value[i].item()
    return out


class SliderCrankSB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` over a native slider-crank vector env.

    Build it from an id and keyword arguments (those of the env) or wrap an existing
    native vector env: ``SliderCrankSB3VecEnv(venv=gym.make_vec(...).unwrapped)``.
    ``seed(s)`` then ``reset()`` seeds the one generator with ``s``.
    """

    def __init__(self, env_id: str = "SliderCrank-v0", num_envs: int = 1, *,
                 venv: _SliderCrankVectorBase | None = None, max_episode_steps: int | None = DEFAULT_EPISODE_STEPS,
                 **kwargs: Any):
        if venv is None:
            cls = SliderCrankConstantSpeedVectorEnv if task_id(env_id) == CONSTANT_SPEED else SliderCrankVectorEnv
            venv = cls(num_envs=num_envs, max_episode_steps=max_episode_steps, **kwargs)
        elif not isinstance(venv, _SliderCrankVectorBase):
            raise ValueError(f"venv must be a native slider-crank vector env, got {type(venv).__name__}")
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seed = self._seeds[0]
        obs, info = self.venv.reset(seed=seed)
        self.reset_infos = [_env_entries((info, i)) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        # per env a lazy info (built from the stacked one when first read: SB3 itself only
        # looks up "episode", "terminal_observation" and "TimeLimit.truncated")
        infos = [lazy_info(_ENV_KEYS, _env_entries, (info, i), "TimeLimit.truncated", flag)
                 for i, flag in enumerate((truncated & ~terminated).tolist())]
        if dones.any():
            index = np.flatnonzero(dones)
            for i in index:
                infos[i]["terminal_observation"] = obs[i].copy()
            obs, reset_info = self.venv.reset(options={"reset_mask": dones})
            for i in index:
                self.reset_infos[i] = _env_entries((reset_info, i))
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """One value per env: per-env arrays (e.g. ``omega_ref``) are split, anything else shared."""
        value = getattr(self.venv, attr_name)
        idx = list(self._get_indices(indices))
        if isinstance(value, np.ndarray) and value.shape[:1] == (self.num_envs,):
            return [value[i] for i in idx]
        return [value for _ in idx]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"cannot set {attr_name!r}: configure the env through its keyword arguments")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """Calls the method once on the batch; returns its result for each index."""
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self):
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs
