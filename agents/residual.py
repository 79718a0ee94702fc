"""Residual reinforcement learning: a learned correction added to a baseline controller's action.

The agent does not replace the controller; it learns what to add to it::

    action_applied = clip(base_action + scale * clip(residual_action, -1, 1), action_low, action_high)

``base_action`` is the baseline's (``fl``, ``pi-dvf``, any name of ``baselines.BASELINES``
that applies to the task, ``mpc`` once registered) for the same raw observation, with its
own memory (state, ``episode_start``) carried across the episode. With a zero residual the
env sees exactly the baseline's actions, so training starts from the baseline's
performance and the agent only has to learn the correction. A base whose torque is
computed for its own voltage (``pi-dvf`` with ``computed_torque``) re-solves it for the
applied voltage (``Controller.reconcile``), so that the agent's voltage does not upset the
crank.

* :class:`ResidualSpec`: the frozen, validated, JSON-able description (base controller,
  scale, whether the agent observes the base action, the base's options). It is stored as
  ``"residual"`` in a run's ``config.json`` and ``meta.json``.
* :class:`ResidualActionWrapper`: the Gymnasium wrapper for training; its action space is
  the residual in [-1, 1]; its observation the env's, optionally followed by the base action.
* :func:`residual_vec_env`: the same on a stable-baselines3 ``VecEnv`` (the native vector
  env's adapter), the base controller predicting for all envs in one batched call.
* :class:`ResidualPolicy`: a trained residual agent as one policy with the SB3 ``predict``
  protocol (the base controller rebuilt from the spec), so it is evaluated by the same
  protocol as every other policy. :func:`agents.policy.load_agent` returns it for a run
  whose ``meta.json`` holds a residual spec.

>>> import gymnasium as gym
>>> import numpy as np
>>> import slidercrank_env
>>> env = ResidualActionWrapper(gym.make("SliderCrank-v0"), base="pi-dvf", scale=0.3)
>>> obs, info = env.reset(seed=0)
>>> obs.shape, env.action_space.shape          # 8 env channels + the 2 base actions
((10,), (2,))
>>> obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from slidercrank_env.errors import unexpected_keywords_message

from .policy import AgentWrapper


@dataclass(frozen=True)
class ResidualSpec:
    """What a residual agent adds its correction to.

    ``base``: the baseline's name (``baselines.BASELINES``); ``scale`` (> 0): the residual's
    authority in action units (the residual action lies in [-1, 1], the env's action box is
    [-1, 1] with the real actuators, so 0.5 lets the agent move an action by half its
    range), one number or one per action (e.g. ``[0.1, 1.0]`` on SliderCrank-v0: a tenth
    of the torque range, the whole voltage range); ``include_base_action``: the agent
    observes the base action after the env's observation; ``base_options``: keyword
    arguments of the baseline's constructor."""

    base: str
    scale: float | tuple[float, ...] = 0.5
    include_base_action: bool = True
    base_options: dict = field(default_factory=dict)

    def __post_init__(self):
        import baselines

        if self.base not in baselines.BASELINES:
            raise ValueError(f"base must be one of {sorted(baselines.BASELINES)}, got {self.base!r}")
        per_action = isinstance(self.scale, (list, tuple))
        values = list(self.scale) if per_action else [self.scale]
        if not values or not all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and v > 0
                                 for v in values):
            raise ValueError(f"scale must be a finite positive number or a list of them (one per action), "
                             f"got {self.scale!r}")
        if not isinstance(self.include_base_action, bool):
            raise ValueError(f"include_base_action must be a bool, got {self.include_base_action!r}")
        if not isinstance(self.base_options, Mapping):
            raise ValueError(f"base_options must be a dict of the baseline's keyword arguments, "
                             f"got {self.base_options!r}")
        object.__setattr__(self, "scale", tuple(float(v) for v in values) if per_action else float(values[0]))
        object.__setattr__(self, "base_options", dict(self.base_options))

    def scales(self, n_actions: int) -> np.ndarray:
        """The scale per action (float32, ``(n_actions,)``); ValueError for a list of another length."""
        if isinstance(self.scale, tuple) and len(self.scale) != n_actions:
            raise ValueError(f"scale: the env has {n_actions} actions, got {len(self.scale)} scales {list(self.scale)}")
        return np.broadcast_to(np.asarray(self.scale, dtype=np.float32), (n_actions,)).copy()

    def to_dict(self) -> dict:
        out = asdict(self)
        out["scale"] = list(self.scale) if isinstance(self.scale, tuple) else self.scale
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ResidualSpec:
        """From a ``to_dict()`` mapping; an unknown key raises ``TypeError``."""
        if isinstance(data, ResidualSpec):
            return data
        if not isinstance(data, Mapping):
            raise ValueError(f"residual must be a dict like {{'base': 'fl', 'scale': 0.5}}, got {data!r}")
        valid = [f for f in cls.__dataclass_fields__]
        unknown = sorted(set(data) - set(valid))
        if unknown:
            raise TypeError(unexpected_keywords_message("ResidualSpec", unknown, valid))
        if "base" not in data:
            raise ValueError("residual: 'base' (a baseline name) is required")
        return cls(**dict(data))

    def controller(self, env, env_kwargs: Mapping[str, Any] | None = None):
        """The base controller for an env instance, or an env id plus its kwargs."""
        import baselines

        return baselines.make(self.base, env, env_kwargs, **self.base_options)


def combine(base_action: np.ndarray, residual: np.ndarray, scale: float, low: np.ndarray,
            high: np.ndarray) -> np.ndarray:
    """``clip(base + scale * clip(residual, -1, 1), low, high)`` as float32."""
    r = np.clip(np.asarray(residual, dtype=np.float32), -1.0, 1.0)
    applied = np.asarray(base_action, dtype=np.float32) + np.float32(scale) * r
    return np.clip(applied, low, high).astype(np.float32)


def _observation_space(env_space: spaces.Box, action_space: spaces.Box, include: bool) -> spaces.Box:
    if not include:
        return env_space
    low = np.concatenate([env_space.low, action_space.low]).astype(np.float32)
    high = np.concatenate([env_space.high, action_space.high]).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32)


class ResidualActionWrapper(gym.Wrapper):
    """Gymnasium wrapper: the action is a residual added to a baseline controller's action.

    At every observation (reset and each non-final step) the base controller computes its
    action from the env's raw observation, with its own state (``episode_start`` at the
    reset); ``step(residual)`` applies ``combine(base_action, residual, scale, low, high)``
    (:func:`combine`; ``low``, ``high``: the env's action box). The action space is
    ``Box(-1, 1)`` of the env's action shape; the observation is the env's, followed by
    the pending base action when ``include_base_action``. Rewards, termination and info
    are the env's.

    Arguments: the :class:`ResidualSpec` fields (``base``, ``scale``, ``include_base_action``,
    ``base_options``)."""

    def __init__(self, env: gym.Env, base: str = "fl", scale: float = 0.5, include_base_action: bool = True,
                 base_options: Mapping[str, Any] | None = None):
        super().__init__(env)
        self.residual_spec = ResidualSpec(base, scale, include_base_action, dict(base_options or {}))
        self.controller = self.residual_spec.controller(env)
        box = env.action_space
        self._scale = self.residual_spec.scales(box.shape[0])
        self._low = np.asarray(box.low, dtype=np.float32)
        self._high = np.asarray(box.high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=box.shape, dtype=np.float32)
        self.observation_space = _observation_space(env.observation_space, box, include_base_action)
        self._base_state = None
        self._base_action = np.zeros(box.shape, dtype=np.float32)

    @property
    def base_action(self) -> np.ndarray:
        """The base controller's action for the current observation (a copy)."""
        return self._base_action.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._base_state = None
        self._plan(obs, start=True)
        return self._observe(obs), info

    def step(self, action):
        applied = combine(self._base_action, np.asarray(action).reshape(self._low.shape), self._scale,
                          self._low, self._high)
        applied = self.controller.reconcile(self._base_obs, self._base_action, applied)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        if not (terminated or truncated):
            self._plan(obs, start=False)
        return self._observe(obs), reward, terminated, truncated, info

    def _plan(self, obs, start: bool) -> None:
        self._base_obs = obs
        action, self._base_state = self.controller.predict(obs, state=self._base_state,
                                                           episode_start=np.array([start]), deterministic=True)
        self._base_action = np.asarray(action, dtype=np.float32).reshape(self._low.shape)

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        if not self.residual_spec.include_base_action:
            return obs
        return np.concatenate([np.asarray(obs, dtype=np.float32), self._base_action])


def residual_vec_env(venv, env_id: str, env_kwargs: Mapping[str, Any] | None = None, **spec: Any):
    """``venv`` (an SB3 ``VecEnv`` of ``env_id`` with ``env_kwargs``) with the residual action of
    :class:`ResidualActionWrapper`, the base controller batched over the envs. ``spec``: the
    :class:`ResidualSpec` fields. Step for step the same as ``ResidualActionWrapper`` on each env
    (a terminal observation carries the base action applied at that step)."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ResidualVecEnv(VecEnvWrapper):
        def __init__(self):
            self.residual_spec = ResidualSpec.from_dict(spec)
            self.controller = self.residual_spec.controller(env_id, env_kwargs)
            box = venv.action_space
            self._scale = self.residual_spec.scales(box.shape[0])
            self._low = np.asarray(box.low, dtype=np.float32)
            self._high = np.asarray(box.high, dtype=np.float32)
            include = self.residual_spec.include_base_action
            super().__init__(venv, observation_space=_observation_space(venv.observation_space, box, include),
                             action_space=spaces.Box(-1.0, 1.0, shape=box.shape, dtype=np.float32))
            self._base_state = None
            self._base_actions = np.zeros((venv.num_envs, *box.shape), dtype=np.float32)

        def reset(self):
            obs = self.venv.reset()
            self._plan(obs, np.ones(self.num_envs, dtype=bool))
            return self._observe(obs, self._base_actions)

        def step_async(self, actions):
            residual = np.asarray(actions).reshape(self._base_actions.shape)
            self._applied = self._base_actions
            applied = combine(self._applied, residual, self._scale, self._low, self._high)
            self.venv.step_async(self.controller.reconcile(self._base_obs, self._applied, applied))

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = self._observe(infos[i]["terminal_observation"], self._applied[i])
            self._plan(obs, dones)
            return self._observe(obs, self._base_actions), rewards, dones, infos

        def _plan(self, obs, starts) -> None:
            self._base_obs = obs
            action, self._base_state = self.controller.predict(obs, state=self._base_state, episode_start=starts,
                                                               deterministic=True)
            self._base_actions = np.asarray(action, dtype=np.float32).reshape(self._base_actions.shape)

        def _observe(self, obs, base_actions):
            if not self.residual_spec.include_base_action:
                return obs
            return np.concatenate([np.asarray(obs, dtype=np.float32), base_actions], axis=-1)

    return ResidualVecEnv()


class ResidualPolicy(AgentWrapper):
    """A trained residual agent with the base controller: one policy, SB3 ``predict`` protocol.

    ``agent`` is the loaded model (a :class:`~agents.policy.NormalizedPolicy`, which
    normalizes the agent's observation as in training); its state and the base's travel
    together in ``state`` = (base state, agent state). Single or batched observations."""

    def __init__(self, agent, controller, spec: ResidualSpec):
        self.agent = agent
        self.controller = controller
        self.residual_spec = spec
        info = controller.env_info
        self._low = np.asarray(info.action_low, dtype=np.float32)
        self._high = np.asarray(info.action_high, dtype=np.float32)
        self._scale = spec.scales(self._low.shape[0])

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(observation, dtype=np.float32)
        base_state, agent_state = (None, None) if state is None else state
        base_action, base_state = self.controller.predict(obs, state=base_state, episode_start=episode_start,
                                                          deterministic=True)
        base_action = np.asarray(base_action, dtype=np.float32)
        agent_obs = np.concatenate([obs, base_action], axis=-1) if self.residual_spec.include_base_action else obs
        residual, agent_state = self.agent.predict(agent_obs, state=agent_state, episode_start=episode_start,
                                                   deterministic=deterministic)
        applied = combine(base_action, np.asarray(residual).reshape(base_action.shape), self._scale,
                          self._low, self._high)
        return self.controller.reconcile(obs, base_action, applied), (base_state, agent_state)
