"""Per-speed reward scaling: a generalist's training reward in units of the best return.

Over the constant-speed task's speed range the best achievable return spans about three
orders of magnitude (``baselines.optimum.periodic_optimum(..., objective="return")``: about
-0.2 per episode at Ω = 0.1, -65 at 0.4, -140 at 0.45). Trained on the task's reward, a
generalist optimizes the sum of the returns over the speeds it draws, so the fast speeds
decide everything and a large relative shortfall at a slow speed costs almost nothing.
Normalizing the reward by its running standard deviation (``VecNormalize``) keeps that
imbalance. The benchmark judges a generalist by its return gap at every speed, so the
training reward can be put in those units: with ``"reward_scale": "best_return"`` in a
config, each env's reward is divided by

    s(Ω) = max(|R*(Ω)|, floor) / K,

R*(Ω) the periodic best return per episode at the episode's speed, K = 500 the steps of an
episode and ``floor`` = :data:`FLOOR` (where the best return is above -3 the benchmark reads
the shortfall in absolute return, and 0.1 there is 3.3 % of 3). An episode's scaled return
is then about -(1 + gap) at every speed. Only the training envs are scaled: the evaluations
and every result read the task's reward.

``R*`` is tabulated once per training on :data:`TABLE_POINTS` speeds across the config's
``omega_ref_range`` (or at its ``omega_ref``) and interpolated in log |R*|.

On ``SliderCrank-v0``, which has no exact optimum, R*(Ω) is the prescribed-speed best return
at the same speed and with the same rod, actuators and weights (no tracking term): the free
crank's reference return has the same three orders of magnitude across the range and stays
close to it (docs/training.md), and the scale only has to even the speeds out.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from slidercrank_env.envs.config import CONSTANT_SPEED, DEFAULT_EPISODE_STEPS, env_config, nominal_params

#: The values of a config's ``reward_scale``: None (the task's reward) or the per-speed scale.
REWARD_SCALES = (None, "best_return")
#: |R*| per episode below which the scale is held (the benchmark's absolute-return regime).
FLOOR = 3.0
#: Speeds of the table of R* across the speed range.
TABLE_POINTS = 15


def check_reward_scale(value: Any) -> None:
    """ValueError unless ``value`` is one of :data:`REWARD_SCALES`."""
    if value not in REWARD_SCALES:
        raise ValueError(f"reward_scale must be one of {list(REWARD_SCALES)}, got {value!r}")


class BestReturnScale:
    """s(Ω) of the module doc for the episodes of ``gym.make(env_id, **env_kwargs)``."""

    def __init__(self, env_kwargs: Mapping[str, Any] | None = None, points: int = TABLE_POINTS, *,
                 env_id: str = CONSTANT_SPEED):
        from baselines.optimum import PERIODIC_KEYS, PERIODIC_MAX_STEPS, periodic_optimum

        cfg = env_config(env_id, **dict(env_kwargs or {}))
        self.omega_1 = nominal_params(cfg).omega_1
        span = cfg["omega_ref_range"] or (cfg["omega_ref"], cfg["omega_ref"])
        self.speeds = np.unique(np.linspace(float(span[0]), float(span[1]), points))
        kwargs = {k: v for k, v in dict(env_kwargs or {}).items() if k in PERIODIC_KEYS}
        if kwargs.get("reward_weights"):
            kwargs["reward_weights"] = {k: w for k, w in kwargs["reward_weights"].items() if k != "tracking"}
        best = [periodic_optimum(float(om), kwargs, max_steps=PERIODIC_MAX_STEPS, objective="return")["return_per_episode"]
                for om in self.speeds]
        self.log_scale = np.log(np.maximum(np.abs(best), FLOOR) / DEFAULT_EPISODE_STEPS)

    def __call__(self, omega_rad_s: np.ndarray) -> np.ndarray:
        """s per env for the crank speeds ``omega_rad_s`` [rad/s] (held beyond the table's ends)."""
        ratio = np.asarray(omega_rad_s, dtype=np.float64) / self.omega_1
        return np.exp(np.interp(ratio, self.speeds, self.log_scale))


class ScaledRewardVecEnv(VecEnvWrapper):
    """SB3 VecEnv wrapper: each env's reward divided by ``scale`` at its episode's speed.

    The speed of each env's running episode is read at the reset and after each step for
    the done envs (which SB3 has reset onto their next episode), so a step's reward is
    scaled at the speed of the episode it belongs to. ``scale=None`` passes the rewards through:
    the evaluation envs of a training carry the wrapper unscaled, because SB3 synchronizes
    the normalization of two envs only through the same chain of wrappers."""

    def __init__(self, venv, scale: BestReturnScale | None):
        super().__init__(venv)
        self.scale = scale
        self._per_env = np.ones(self.num_envs)

    def _read_speeds(self, index: np.ndarray | None = None) -> None:
        """The scale of the running episode of the envs ``index`` (default all)."""
        if self.scale is None:
            return
        index = np.arange(self.num_envs) if index is None else index
        speeds = np.asarray(self.venv.get_attr("omega_ref_rad_s", indices=index.tolist()), dtype=np.float64)
        self._per_env[index] = self.scale(speeds.reshape(index.size))

    def reset(self):
        obs = self.venv.reset()
        self._read_speeds()
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        rewards = (rewards / self._per_env).astype(rewards.dtype)
        if dones.any():  # only a new episode has a new speed
            self._read_speeds(np.flatnonzero(dones))
        return obs, rewards, dones, infos


def scaled_reward_vec_env(venv, cfg: dict, training: bool = True):
    """``venv`` with the config's ``reward_scale`` (itself for None; for an evaluation env,
    ``training=False``, the wrapper without a scale)."""
    if cfg.get("reward_scale") is None:
        return venv
    return ScaledRewardVecEnv(venv, BestReturnScale(cfg["env_kwargs"], env_id=cfg["env_id"]) if training else None)
