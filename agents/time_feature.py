"""The time feature: the fraction of the episode left, as one more observation channel.

The tasks' episodes end after :data:`HORIZON` steps and the return counts nothing after the
end, so the best return is a finite-horizon optimum: near the end, effort that only pays
later is wasted (``baselines.make("mpc", ..., episode_end=False)``, the MPC planning as if the
episode never ended, is measurably below the best return; docs/training.md). A policy of the
observation alone cannot know how many steps are left. With ``"time_feature": true`` in a
config (the time feature of Pardo et al., "Time Limits in Reinforcement Learning", 2018, as in
sb3-contrib's ``TimeFeatureWrapper``) the agent observes

    tau_k = 1 - k / HORIZON,

k the steps taken in the episode (tau is 1 at the reset and 0 on the time limit's terminal
observation), after the env's observation (and after the base action of a residual agent).
Because the agent knows the time, the time limit is the end of its task, not an interruption:
the episodes it ends are terminal for the learner (no bootstrap past the end), where without
the feature SB3 bootstraps them.

* :func:`time_feature_vec_env`: the feature on an SB3 ``VecEnv`` (training and its evaluations).
* :class:`TimeFeaturePolicy`: a trained agent that counts its episode's steps itself (from
  ``episode_start``, carried in ``state`` as a recurrent policy's memory), SB3 ``predict``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from slidercrank_env.envs.config import DEFAULT_EPISODE_STEPS

from .policy import AgentWrapper

#: The episode length the feature counts down (the registered time limit).
HORIZON = DEFAULT_EPISODE_STEPS


def time_left(steps: np.ndarray) -> np.ndarray:
    """tau = 1 - steps / HORIZON, held at 0 past the horizon, as float32."""
    return np.maximum(1.0 - np.asarray(steps, dtype=np.float64) / HORIZON, 0.0).astype(np.float32)


def with_time(obs: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """``obs`` (one or a batch) followed by the feature of ``steps`` (a scalar or one per row)."""
    obs = np.asarray(obs, dtype=np.float32)
    tau = time_left(steps).reshape(obs.shape[:-1] + (1,))
    return np.concatenate([obs, tau], axis=-1)


def observation_space(space: spaces.Box) -> spaces.Box:
    """``space`` with the feature's channel in [0, 1] appended."""
    low = np.append(np.asarray(space.low, dtype=np.float32), np.float32(0.0))
    high = np.append(np.asarray(space.high, dtype=np.float32), np.float32(1.0))
    return spaces.Box(low, high, dtype=np.float32)


def time_feature_vec_env(venv):
    """``venv`` (an SB3 ``VecEnv``) with the feature appended to every observation, the
    terminal ones included (0 at a time limit), and its time limits terminal: the
    ``"TimeLimit.truncated"`` entry is removed, so SB3 does not bootstrap past the end."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class TimeFeatureVecEnv(VecEnvWrapper):
        def __init__(self):
            super().__init__(venv, observation_space=observation_space(venv.observation_space))
            self._steps = np.zeros(venv.num_envs, dtype=np.int64)

        def reset(self):
            self._steps[:] = 0
            return with_time(self.venv.reset(), self._steps)

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            self._steps += 1
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = with_time(infos[i]["terminal_observation"], self._steps[i])
                infos[i].pop("TimeLimit.truncated", None)
            self._steps[dones] = 0
            return with_time(obs, self._steps), rewards, dones, infos

    return TimeFeatureVecEnv()


class TimeFeaturePolicy(AgentWrapper):
    """A trained time-feature agent as one policy with the SB3 ``predict`` protocol.

    ``agent`` (a :class:`~agents.policy.NormalizedPolicy`) was trained on observations with the
    feature; this wrapper counts each episode's steps from ``episode_start`` (``state`` =
    (steps per env, the agent's state)), so a caller passes ``state`` and ``episode_start`` as
    for any recurrent policy. Without them every call reads as an episode's first step."""

    def __init__(self, agent: Any):
        self.agent = agent

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(observation, dtype=np.float32)
        rows = obs.shape[:-1]
        steps, agent_state = (np.zeros(rows, dtype=np.int64), None) if state is None else state
        steps = np.array(steps, dtype=np.int64).reshape(rows)
        if episode_start is not None:
            steps = np.where(np.asarray(episode_start, dtype=bool).reshape(rows), 0, steps)
        action, agent_state = self.agent.predict(with_time(obs, steps), state=agent_state,
                                                 episode_start=episode_start, deterministic=deterministic)
        return action, (steps + 1, agent_state)
