"""The batch of environments the single and the vector envs are made of.

:class:`BatchCore` holds B environments in one preallocated arena (its layout:
:mod:`.arena`); the single env is a batch of one, the vector env a batch of ``num_envs``,
so both run the same code and consume their random generator identically. Its ``step``
and ``reset`` draw the random inputs into the arena and make one call to the compiled
kernels of :mod:`.step`.
"""

from __future__ import annotations

import math

import numpy as np

from ..physics import SliderCrankModel, SliderCrankParams
from ..physics import kernels as K
from ..physics.model import pack
from . import tasks
from .actions import action_bound
from .arena import CFG, CONFIG_SIZE, FLAGS, HEAD, HEADER, python_reset_views, python_rows, python_views
from .config import EPISODE_SECONDS, MAX_ANGLE_PER_SUBSTEP, layout_of, nominal_params, speed_range, substeps_for
from .starting import SteadyOrbits
from .step import reset_kernel, step_kernel_for
from .tasks import REWARD_TERMS, W_FAIL_PER_LENGTH, W_SCALE_PER_LENGTH


def _words(count: int, per_word: int) -> int:
    """float64 words that hold ``count`` items of which ``per_word`` fit in a word."""
    return (count + per_word - 1) // per_word


def raise_bad_action(action, shape: tuple[int, ...]) -> None:
    """The error for an action the kernels rejected (wrong size, or not finite)."""
    if np.size(action) != math.prod(shape):
        raise ValueError(f"action must have {shape[0]} values, got {np.shape(action)}")
    raise ValueError(f"action must be finite (no NaN or inf), got {action!r}")


class BatchCore:
    """B slider-crank environments of one task and config in one preallocated arena.

    ``config`` is a resolved config (:func:`~slidercrank_env.envs.config.env_config`);
    ``horizon`` the time limit in steps (sets ``truncated``), None for none (the single
    env, where gym.make's TimeLimit truncates); with ``autoreset`` (the vector envs) the
    envs that end in a step are reset in the next one (Gymnasium's next-step autoreset).

    Every array the kernels read or write is a view of one float64 ``arena`` (header, the
    configuration vector ``config_vector``, the envs' ``table``, ``flags``, the env index
    list ``pending``, observations ``obs``, parameters ``scalar_params``/``mode_params``,
    reset inputs, limits, orbit table), so that a step is one compiled call with two array
    arguments: each array argument costs numba an unboxing, which for a small batch is more
    than its physics.
    """

    def __init__(self, config: dict, prescribed: bool, num_envs: int, horizon: int | None,
                 autoreset: bool = False):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.config = config
        self.prescribed = bool(prescribed)
        self.autoreset = bool(autoreset)
        self.num_envs = B = int(num_envs)
        self.params: SliderCrankParams = nominal_params(config)
        self.model = SliderCrankModel(self.params)
        self.layout = layout_of(config, self.prescribed)
        self.dt: float = config["dt"]
        self.n_sub = substeps_for(config, self.params)
        p, lay = self.params, self.layout
        self.n, self.n_act, self.delay = p.n_modes, lay.n_actions, config["action_delay"]
        self.measured = lay.measured
        self.noise_rows = len(self.measured) if config["obs_noise"] > 0 else 0
        self.rows = python_rows(self.n, self.n_act, self.delay, self.noise_rows)
        self.base = self.rows.torque  # rows of the physical state
        self.randomize = config["randomize"]
        self.per_env = bool(self.randomize)  # one parameter set per env (step_kernel_for)
        self.factors = np.ones((B, len(self.randomize)))
        self.orbits = SteadyOrbits(self.model, *self.speed_range()) if config["start"] == "at_speed" else None
        w1, rng = self.params.omega_1, config["omega_ref_range"]
        self._omega_range = None if rng is None else (rng[0] * w1, rng[1] * w1)
        self._factor_range = np.array(list(self.randomize.values())).T.reshape(2, -1)
        self.action_shape = (B * self.n_act,)
        self.n_pending = 0  # envs to reset in the next step (autoreset): pending[:n_pending]
        self.arena = self._arena(horizon)
        self._bind_views()

    def _arena(self, horizon: int | None) -> np.ndarray:
        """The arena: header, then each section at a multiple of 8 words (64 bytes) from the start, filled."""
        B, copies = self.num_envs, (self.num_envs if self.randomize else 1)
        orbits = self.orbits.table if self.orbits is not None else np.zeros((1, 1, 2 * self.n))
        config = self._config_vector(horizon)
        rows, size = self.rows.end, self.layout.size
        u_rows = 1 if self._omega_range is None else 2
        sizes = {HEAD.config: len(config), HEAD.table: rows * B, HEAD.flags: _words(len(FLAGS) * B, 8),
                 HEAD.pending: B, HEAD.obs: _words(B * size, 2), HEAD.scalar_params: copies * K.PS_SIZE,
                 HEAD.mode_params: copies * self.n * K.PM_SIZE, HEAD.u: u_rows * B, HEAD.q1: B,
                 HEAD.reset_noise: self.noise_rows * B, HEAD.limits: 2 * copies, HEAD.orbits: orbits.size}
        header = np.zeros(len(HEADER))
        header[[HEAD.num_envs, HEAD.n_modes, HEAD.copies, HEAD.rows, HEAD.obs_size]] = B, self.n, copies, rows, size
        header[[HEAD.u_rows, HEAD.noise_rows, HEAD.config_size]] = u_rows, self.noise_rows, len(config)
        header[[HEAD.orbit_speeds, HEAD.orbit_angles, HEAD.orbit_states]] = orbits.shape
        offset = _words(len(HEADER), 8) * 8
        for slot, size_words in sizes.items():
            header[slot] = offset
            offset += _words(size_words, 8) * 8
        arena = np.zeros(offset)
        arena[:len(HEADER)] = header
        config_view, _, _, _, _, scalar_params, mode_params = python_views(arena)
        config_view[:] = config
        ps, pm = self.model.packed
        scalar_params[:], mode_params[:] = ps[:, None], pm[:, :, None]
        limits, orbits_view = python_reset_views(arena, 0)[3:]
        limits[0], limits[1] = self.params.torque_limit, self.params.voltage_limit
        orbits_view[:] = orbits
        return arena

    def _bind_views(self) -> None:
        """The arena's sections as numpy views (rebuilt after unpickling)."""
        (self.config_vector, self.table, self.flags, self.pending, self.obs, self.scalar_params,
         self.mode_params) = python_views(self.arena)
        self.limits = python_reset_views(self.arena, 0)[3]
        self.outputs = self.table[:self.info_rows]
        self._noise = self.table[self.rows.noise:]
        self._draw_views: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._step_kernel = step_kernel_for(self.per_env)

    _VIEWS = ("config_vector", "table", "flags", "pending", "obs", "scalar_params", "mode_params", "limits", "outputs",
              "_noise", "_draw_views", "_step_kernel")

    def output_bytes(self) -> tuple[memoryview, int]:
        """For a batch of one: a memoryview of the arena's bytes from the first row of ``table``
        through the ``flags`` (neighbours in the arena), and where the flags start in it:
        ``view.tobytes()`` is a snapshot of a step's outputs in one copy."""
        if self.num_envs != 1:
            raise ValueError("output_bytes is for a batch of one env")
        table, flags = int(self.arena[HEAD.table]), int(self.arena[HEAD.flags])
        return memoryview(self.arena.view(np.uint8)[8 * table:8 * flags + len(FLAGS)]), 8 * (flags - table)

    def _reset_inputs(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of the arena's reset draws for k envs, (u, q1, noise) as :func:`~.arena.reset_views`
        reads them (cached: a vector step builds them for the same few k over and over)."""
        views = self._draw_views.get(k)
        if views is None:
            views = self._draw_views[k] = python_reset_views(self.arena, k)[:3]
        return views

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    def _config_vector(self, horizon: int | None) -> np.ndarray:
        cfg, p, lay = self.config, self.params, self.layout
        w = cfg["reward_weights"]
        w_scale, w_fail = W_SCALE_PER_LENGTH * p.l, W_FAIL_PER_LENGTH * p.l
        c = np.zeros(CONFIG_SIZE)
        c[CFG.dt], c[CFG.n_substeps], c[CFG.prescribed] = self.dt, self.n_sub, float(self.prescribed)
        c[CFG.action_bound], c[CFG.n_actions], c[CFG.n_modes] = action_bound(cfg["ideal_actuators"]), self.n_act, self.n
        c[CFG.delay], c[CFG.delay_pos] = self.delay, 0.0
        c[CFG.w_scale], c[CFG.w_fail] = w_scale, w_fail
        c[CFG.weights:CFG.weights + len(REWARD_TERMS)] = [w.get(name, 0.0) for name in REWARD_TERMS]
        c[CFG.c_fail] = self.worst_step_cost
        c[CFG.penalty_steps] = self.penalty_steps
        c[CFG.obs_noise] = cfg["obs_noise"]
        c[CFG.max_speed] = min(tasks.OBS_LIMIT * p.omega_1, MAX_ANGLE_PER_SUBSTEP * self.n_sub / self.dt)
        c[CFG.q_max], c[CFG.q_dot_max] = min(p.l, tasks.OBS_LIMIT * p.r), tasks.OBS_LIMIT * p.r * p.omega_1
        c[CFG.n_measured] = len(self.measured)
        c[CFG.autoreset], c[CFG.at_speed] = float(self.autoreset), float(self.orbits is not None)
        if self.orbits is not None:
            c[CFG.orbit_lo], c[CFG.orbit_hi] = self.orbits.speed_span
        c[CFG.sigma] = float(cfg["initial_deflection"])
        w1 = p.omega_1
        if self._omega_range is None:
            c[CFG.omega_a], c[CFG.omega_b] = cfg["omega_ref"] * w1, 0.0
        else:
            lo, hi = self._omega_range
            c[CFG.omega_a], c[CFG.omega_b] = lo, hi - lo
        high = lay.bounds(cfg["obs_noise"], cfg["ideal_actuators"])[1].astype(np.float64)
        c = np.concatenate([c, self.measured.astype(np.float64), high[self.measured], lay.packed])
        self._c_horizon(c, horizon)
        return c

    @property
    def worst_step_cost(self) -> float:
        """c_fail: the cost of a step at the worst value of each term short of failure
        (:func:`~slidercrank_env.envs.tasks.worst_step_cost`)."""
        return tasks.worst_step_cost(self.config["reward_weights"])

    @property
    def penalty_steps(self) -> int:
        """K of the failure penalty: the steps of a default episode, round(5 s / dt)."""
        return max(1, round(EPISODE_SECONDS / self.dt))

    @staticmethod
    def _c_horizon(c: np.ndarray, horizon: int | None) -> None:
        if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer))
                                    or horizon < 1):
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {horizon!r}")
        c[CFG.horizon] = 0.0 if horizon is None else float(horizon)

    # ----- reset ---------------------------------------------------------------
    def reset(self, index: np.ndarray, rng: np.random.Generator) -> int:
        """Start new episodes in the envs ``index`` (sorted int64 array). Returns the number
        of envs (of all) still terminated or truncated (with autoreset, reset in the next step)."""
        k = len(index)
        self.pending[:k] = index
        self.arena[HEAD.n_pending] = k
        self._draw_reset_inputs(k, rng)
        ended = reset_kernel(self.arena)
        if self.autoreset:
            self.n_pending = ended
        return ended

    def _draw_reset_inputs(self, k: int, rng: np.random.Generator) -> None:
        """Random draws for resetting the envs ``pending[:k]``, in this order: uniforms for the
        parameter factors (k x fields sorted by name), uniforms for the crank angle and (with
        a range) the reference speed ((1 or 2) x k), normals for the initial mode-1
        deflection (k), then for the first observation noise ((noise rows) x k), written into
        the arena. "at_speed" starts on the steady orbit of the nominal rod (:mod:`.starting`)."""
        if self.randomize:
            index = self.pending[:k]
            lo, hi = self._factor_range
            self.factors[index] = lo + (hi - lo) * rng.random((k, len(lo)))
            for b in index:
                self._set_episode_params(int(b))
        u, q1, noise = self._reset_inputs(k)
        rng.random(out=u)
        rng.standard_normal(out=q1)
        if self.noise_rows:
            rng.standard_normal(out=noise)

    def episode_params(self, b: int = 0) -> SliderCrankParams:
        """Physical parameters of env b's current episode (the nominal ones unless randomized)."""
        if not self.randomize:
            return self.params
        changes = {k: getattr(self.params, k) * f for k, f in zip(self.randomize, self.factors[b])}
        return self.params.replace(**changes)

    def _set_episode_params(self, b: int) -> None:
        q = self.episode_params(b)
        self.scalar_params[:, b], self.mode_params[:, :, b] = pack(q)
        self.limits[:, b] = q.torque_limit, q.voltage_limit

    # ----- step ------------------------------------------------------------------
    def step(self, action: np.ndarray, rng: np.random.Generator) -> int:
        """Advance every env by one control period (with autoreset, the envs that ended in
        the previous step start new episodes instead); ``action`` flat (B * n_actions,).
        Returns the number of envs that terminated or truncated. A non-finite action raises
        ``ValueError`` and leaves every env's state as it was; this step's random draws are
        spent (and with randomization the pending envs' next parameters drawn)."""
        k = self.n_pending
        if self.noise_rows and k < self.num_envs:
            rng.standard_normal(out=self._noise)
        if k:
            self._draw_reset_inputs(k, rng)
        ended = self._step_kernel(self.arena, action)
        if ended < 0:
            raise_bad_action(action, self.action_shape)
        if self.autoreset:
            self.n_pending = ended
        return ended

    def flat_action(self, action, shape: tuple[int, ...]) -> np.ndarray:
        """``action`` (of ``shape``) as the kernel's flat float array (the slow path)."""
        try:
            a = np.asarray(action)
            if a.dtype not in (np.float32, np.float64):
                a = a.astype(np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be an array of numbers, got {action!r}") from None
        if a.shape != shape:
            raise ValueError(f"action must have shape {shape}, got {a.shape}")
        return np.ascontiguousarray(a.reshape(-1))

    # ----- views -----------------------------------------------------------------
    @property
    def info_rows(self) -> int:
        """Rows of ``table`` an info reads: the physical state and the step's outputs."""
        return self.rows.memory

    def state(self, b: int = 0) -> np.ndarray:
        """Physical state y of env b (copy), SI."""
        return self.table[:self.base, b].copy()

    def speed_range(self) -> tuple[float, float]:
        return speed_range(self.config, self.params.omega_1)
