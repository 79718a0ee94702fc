"""Native vector environments: ``num_envs`` slider-cranks in one :class:`BatchCore`."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..physics import SliderCrankParams
from .actions import action_bound
from .arena import FLAG
from .attributes import CoreAttributes
from .config import CONSTANT_SPEED, DEFAULT_EPISODE_STEPS, V0, env_config
from .core import BatchCore
from .info import STACKED_KEYS, InfoPlan, lazy_info
from .single import check_render_mode

_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


class SliderCrankVectorBase(CoreAttributes, VectorEnv):
    """Shared implementation of the vector envs; see the subclasses. They name ``VectorEnv``
    among their direct bases again: skrl's ``wrap_env`` detects Gymnasium by those."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100, "autoreset_mode": AutoresetMode.NEXT_STEP}
    _task: str = V0

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = DEFAULT_EPISODE_STEPS,
                 render_mode: str | None = None, **kwargs: Any):
        self.render_mode = check_render_mode(render_mode, ("rgb_array",))
        cfg = env_config(self._task, **kwargs)
        self._core = core = BatchCore(cfg, self._task == CONSTANT_SPEED, num_envs, max_episode_steps, autoreset=True)
        self.num_envs = core.num_envs
        self.max_episode_steps = max_episode_steps
        lay = core.layout
        bound = action_bound(cfg["ideal_actuators"])
        self.single_action_space = spaces.Box(-bound, bound, shape=(lay.n_actions,), dtype=np.float32)
        low, high = lay.bounds(cfg["obs_noise"], cfg["ideal_actuators"])
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._action_shape = (self.num_envs, lay.n_actions)
        self._every = np.ones(self.num_envs, dtype=np.bool_)
        self._every.flags.writeable = False
        self._started = False
        self._reward_row = core.rows.reward
        self._info_plan = InfoPlan(core.rows, core.n)

    # ----- contract attributes -----------------------------------------------------
    @property
    def omega_ref_rad_s(self) -> np.ndarray:
        """Reference / prescribed crank speed of each env's episode [rad/s], shape (num_envs,),
        ``info["omega_ref"]`` (the ``omega_ref`` argument counts in ω1)."""
        return self._core.table[self._core.rows.omega_ref].copy()

    @property
    def states(self) -> np.ndarray:
        """Physical states, shape (num_envs, 2N), SI (a copy)."""
        return self._core.table[:self._core.rows.torque].T.copy()

    def episode_params(self, index: int) -> SliderCrankParams:
        return self._core.episode_params(index)

    # ----- Gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset every env, or with ``options={"reset_mask": mask}`` only the envs where
        ``mask`` (bool, (num_envs,)) is True. One generator (seeded by ``seed``) serves all
        envs in index order, so ``num_envs=1`` reproduces the single env bit for bit."""
        super().reset(seed=seed)
        index = np.arange(self.num_envs, dtype=np.int64)
        if options:
            unknown = set(options) - {"reset_mask"}
            if unknown:
                raise ValueError(f"reset options may only hold 'reset_mask', got {sorted(unknown)}")
            mask = np.asarray(options["reset_mask"])
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must be a bool array of shape ({self.num_envs},), got {mask!r}")
            index = np.flatnonzero(mask)
        self._core.reset(index, self.np_random)
        self._started = True
        core = self._core
        return core.obs.copy(), self._lazy_info(core.outputs.copy(), core.flags.copy())

    def step(self, actions):
        """Step every env. Autoreset ``AutoresetMode.NEXT_STEP``: an env that terminated
        or truncated in the previous step is reset in this one instead (its action is
        ignored; reward 0, not terminated, not truncated; observation and info of the
        new episode's start)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = actions
        if type(a) is not np.ndarray or a.shape != self._action_shape or a.dtype not in _FLOATS:
            a = self._core.flat_action(a, self._action_shape)
        core = self._core
        core.step(a.ravel(), self._np_random)
        values, flags = core.outputs.copy(), core.flags.copy()
        return (core.obs.copy(), values[self._reward_row], flags[FLAG.terminated], flags[FLAG.truncated],
                self._lazy_info(values, flags))

    def _lazy_info(self, values: np.ndarray, flags: np.ndarray):
        """The info of a step from fresh copies of the core's output rows and flags."""
        return lazy_info(STACKED_KEYS, self._info, (values, flags), "diverged", flags[FLAG.diverged])

    def _info(self, outputs: tuple[np.ndarray, np.ndarray]) -> dict:
        """Stacked info (Gymnasium's vector convention: key -> array over envs, and a
        boolean mask ``_key``, here always all True and shared read-only) from fresh
        copies ``outputs = (v, f)`` of the core's output rows and flags (the entries of the
        step's :class:`~slidercrank_env.envs.info.LazyInfo`)."""
        return self._info_plan.stacked(*outputs, self._every)

    def render(self):
        """Frames of every env (a tuple of (H, W, 3) uint8 arrays) with render_mode="rgb_array"."""
        if self.render_mode is None:
            return None
        from .rendering import frame_of_core

        return tuple(frame_of_core(self._core, b) for b in range(self.num_envs))


class SliderCrankVectorEnv(SliderCrankVectorBase, VectorEnv):
    """
    ## Description

    ``num_envs`` copies of ``SliderCrank-v0`` (:class:`~slidercrank_env.envs.single.SliderCrankEnv`,
    whose docstring is the specification of dynamics, spaces, reward, start and end) in
    one compiled batch: the same code steps the single env, which is this env with
    ``num_envs=1``: with the same seed both give bitwise identical trajectories.
    ``gym.make_vec("SliderCrank-v0", num_envs, vectorization_mode="vector_entry_point")``.

    ## Autoreset

    ``metadata["autoreset_mode"] = AutoresetMode.NEXT_STEP`` (Gymnasium's default, as
    CartPoleVectorEnv): the step in which an env terminates or reaches
    ``max_episode_steps`` (truncation) returns its last observation and info; the next
    ``step`` resets it instead of stepping it (its action is ignored) and returns the new
    episode's first observation with reward 0 and terminated = truncated = False.
    ``reset(options={"reset_mask": mask})`` resets a subset at once (the SB3 adapter
    uses it for SB3's same-step semantics).

    ## Info

    The single env's keys, each an array over envs (``q``, ``q_dot`` of shape
    (num_envs, n)), with Gymnasium's masks ``_key``; like the single env's, a dict built
    when first read (:class:`~slidercrank_env.envs.info.LazyInfo`).

    ## Arguments

    ``num_envs``, ``max_episode_steps`` (500; None for no time limit), ``render_mode``
    (None | "rgb_array"), and every keyword argument of ``SliderCrank-v0``. One random
    generator, seeded by ``reset(seed=...)``, serves all envs in index order.

    ## Version History

    * v0: Initial version. The episodes' reference speeds in rad/s are
      ``envs.unwrapped.omega_ref_rad_s`` (formerly ``omega_ref``, the name of the argument
      in units of ω1); ``info["omega_ref"]`` is unchanged.

    ## Example

    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import slidercrank_env
    >>> envs = gym.make_vec("SliderCrank-v0", num_envs=4, vectorization_mode="vector_entry_point")
    >>> obs, info = envs.reset(seed=0)
    >>> obs.shape == (4, *envs.single_observation_space.shape), info["q"].shape
    (True, (4, 1))
    >>> obs, reward, terminated, truncated, info = envs.step(np.zeros((4, 2), dtype=np.float32))
    >>> reward.shape, bool(terminated.any())
    ((4,), False)
    """

    _task = V0


class SliderCrankConstantSpeedVectorEnv(SliderCrankVectorBase, VectorEnv):
    """
    ## Description

    ``num_envs`` copies of ``SliderCrankConstantSpeed-v0``
    (:class:`~slidercrank_env.envs.single.SliderCrankConstantSpeedEnv`, the specification)
    in one compiled batch; ``num_envs=1`` is bitwise the single env.

    ## Autoreset

    ``AutoresetMode.NEXT_STEP``, as :class:`SliderCrankVectorEnv`.

    ## Info

    The single env's keys stacked over envs, with masks ``_key`` (built when first read).

    ## Arguments

    ``num_envs``, ``max_episode_steps`` (500), ``render_mode`` (None | "rgb_array") and the
    keyword arguments of ``SliderCrankConstantSpeed-v0``.

    ## Version History

    * v0: Initial version. The episodes' reference speeds in rad/s are
      ``envs.unwrapped.omega_ref_rad_s`` (formerly ``omega_ref``, the name of the argument
      in units of ω1); ``info["omega_ref"]`` is unchanged.

    ## Example

    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import slidercrank_env
    >>> envs = gym.make_vec("SliderCrankConstantSpeed-v0", num_envs=3, vectorization_mode="vector_entry_point")
    >>> obs, info = envs.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = envs.step(np.zeros((3, 1), dtype=np.float32))
    >>> len(obs), info["voltage"].tolist()
    (3, [0.0, 0.0, 0.0])
    """

    _task = CONSTANT_SPEED
