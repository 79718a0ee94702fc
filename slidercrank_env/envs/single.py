"""The single (non-vector) Gymnasium environments: a batch of one of :class:`BatchCore`."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..physics import SliderCrankParams
from .actions import action_bound
from .arena import FLAG, FLAGS
from .attributes import CoreAttributes
from .config import CONSTANT_SPEED, V0, env_config
from .core import BatchCore, raise_bad_action
from .info import SINGLE_KEYS, InfoPlan, LazyInfo, info_table, lazy_info
from .step import step_one, step_one_f32
from .tasks import DEFAULT_WEIGHTS, reward_table, worst_step_cost

_F32 = np.dtype(np.float32)
_FLOATS = (_F32, np.dtype(np.float64))
RENDER_MODES = ("human", "rgb_array")
_new_info, _set_entry = dict.__new__, dict.__setitem__


def check_render_mode(render_mode: str | None, modes=RENDER_MODES) -> str | None:
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be None or one of {modes}, got {render_mode!r}")
    return render_mode


def with_tables(cls):
    """Fill the generated parts of a task's docstring: the reward table (``{reward_table}``,
    :func:`~.tasks.reward_table`), the failure cost of the default weights (``{c_fail}``) and
    the info table (``{info_table}``, :data:`~.info.INFO`)."""
    doc = cls.__doc__
    indent = doc[:doc.index("{reward_table}")].rsplit("\n", 1)[1]
    for name, text in (("{reward_table}", reward_table(cls._task)), ("{info_table}", info_table()),
                       ("{c_fail}", f"{worst_step_cost(DEFAULT_WEIGHTS[cls._task]):g}")):
        doc = doc.replace(name, text.replace("\n", "\n" + indent))
    cls.__doc__ = doc
    return cls


class SliderCrankBase(CoreAttributes, gym.Env):
    """Shared implementation; the subclasses' docstrings are the specifications. They name
    ``gym.Env`` among their direct bases again: skrl's ``wrap_env`` detects Gymnasium by those."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 100}
    _task: str = V0

    def __init__(self, render_mode: str | None = None, **kwargs: Any):
        self.render_mode = check_render_mode(render_mode)
        self._human = render_mode == "human"
        cfg = env_config(self._task, **kwargs)
        self._core = core = BatchCore(cfg, self._task == CONSTANT_SPEED, num_envs=1, horizon=None)
        lay = core.layout
        bound = action_bound(cfg["ideal_actuators"])
        self.action_space = spaces.Box(-bound, bound, shape=(lay.n_actions,), dtype=np.float32)
        low, high = lay.bounds(cfg["obs_noise"], cfg["ideal_actuators"])
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._started = False
        self._viewer = None
        self._bind_views()

    def _bind_views(self) -> None:
        """Views into the core's arrays read by ``step`` (rebuilt after unpickling)."""
        core = self._core
        self._outputs, self._flags_byte = core.output_bytes()
        self._terminated_byte = self._flags_byte + FLAG.terminated
        self._diverged_byte = self._flags_byte + FLAG.diverged
        self._obs = core.obs[0]
        self._arena = core.arena
        self._noise = core._noise if core.noise_rows else None
        self._action_shape = core.action_shape
        self._step_f32, self._step_one = step_one_f32(), step_one
        self._build_entries = self._entries
        self._info_plan = InfoPlan(core.rows, core.n)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in ("_outputs", "_obs", "_arena", "_noise", "_step_f32", "_step_one", "_build_entries"):
            state.pop(key, None)
        state["_viewer"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    # ----- contract attributes -----------------------------------------------------
    @property
    def episode_params(self) -> SliderCrankParams:
        """Physical parameters of the current episode (differ from ``params`` only with ``randomize``)."""
        return self._core.episode_params(0)

    @property
    def omega_ref_rad_s(self) -> float:
        """Reference (SliderCrank-v0) or prescribed (constant-speed) crank speed of the episode
        [rad/s], ``info["omega_ref"]`` (the ``omega_ref`` argument counts in ω1)."""
        return float(self._core.table[self._core.rows.omega_ref, 0])

    @property
    def state(self) -> np.ndarray:
        """Physical state ``[theta, q_1..q_n, theta_dot, q_dot_1..q_dot_n]`` (SI, a copy)."""
        return self._core.state(0)

    # ----- Gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            raise ValueError(f"reset takes no options, got {options!r}")
        self._core.reset(np.zeros(1, dtype=np.int64), self.np_random)
        self._started = True
        if self._human:
            self.render()
        return self._obs.copy(), self._info(self._outputs.tobytes())

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        # the hot path: one compiled call, a bytes snapshot of the outputs, a lazy info (envs/info.py)
        a = action
        # "==" too: an unpickled float32 (an action from another process) is not the _F32 object
        if type(a) is np.ndarray and (a.dtype is _F32 or a.dtype == _F32) and a.shape == self._action_shape:
            kernel = self._step_f32
        else:
            if type(a) is not np.ndarray or a.shape != self._action_shape or a.dtype not in _FLOATS:
                a = self._core.flat_action(a, self.action_space.shape)
            kernel = self._step_one
        if self._noise is not None:
            self._np_random.standard_normal(out=self._noise)
        reward = kernel(self._arena, a)
        if reward != reward:  # NaN: the kernel rejected the action and changed nothing
            raise_bad_action(action, self._action_shape)
        if self._human:
            self.render()
        out = self._outputs.tobytes()
        info = _new_info(LazyInfo)  # lazy_info(...) inlined: a call is a visible part of this step
        _set_entry(info, "diverged", out[self._diverged_byte] == 1)
        info._src = (SINGLE_KEYS, self._build_entries, out)
        return self._obs.copy(), reward, out[self._terminated_byte] == 1, False, info

    def _info(self, out: bytes) -> LazyInfo:
        """The info of the step whose outputs are the snapshot ``out`` (``core.output_bytes``)."""
        return lazy_info(SINGLE_KEYS, self._entries, out, "diverged", out[self._diverged_byte] == 1)

    def _entries(self, out: bytes) -> dict:
        """The info entries from a step's snapshot ``out``: output column, then flags."""
        values = np.frombuffer(out, np.float64, count=self._core.info_rows)
        return self._info_plan.single(values, out[self._flags_byte:self._flags_byte + len(FLAGS)])

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from .rendering import HumanViewer, frame_of_core

        frame = frame_of_core(self._core, 0)
        if self.render_mode == "rgb_array":
            return frame
        if self._viewer is None:
            self._viewer = HumanViewer(title=self._task, fps=self.metadata["render_fps"])
        self._viewer.show(frame)
        return None

    def close(self):
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None


@with_tables
class SliderCrankEnv(SliderCrankBase, gym.Env):
    r"""
    ## Description

    A flexible slider-crank mechanism: a motor turns the crank (length ``r``), a flexible
    connecting rod (length ``l``, pinned at both ends) drives a slider along a rail, and
    two piezoelectric layers bonded on the rod bend it with a voltage. The rod vibrates
    from the crank's motion. The task: run the crank at a reference speed ω_ref (default
    0.4 ω1, ω1 the rod's first natural frequency) while suppressing the rod's vibration,
    with a torque-limited motor and a voltage-limited piezo actuator. Physical model,
    parameters and the seed paper's corrections: docs/model.md.

    ## Dynamics

    Coordinates ξ = [θ, q_1..q_n]: crank angle and the amplitudes of ``n`` pinned-pinned
    bending modes, w(x, t) = Σ q_i(t) sin(iπx/l). Lagrange's equations (docs/model.md §5)

        M(ξ) ξ̈ + h(ξ, ξ̇) = [τ − c_θ θ̇,  c_V V (φ_i'(x2) − φ_i'(x1)) − 2 ζ_i ω_i m_i q̇_i]

    with motor torque τ and piezo voltage V held constant over each control period
    (zero-order hold, dt = 10 ms) and integrated by classical RK4 with enough sub-steps
    that ω_max h <= 0.3 (one for the default one-mode paper rod). Optional fidelity: the
    rod's axial load (docs/model.md §7), ``params={"axial_load": True}``.

    ## Action Space

    ``Box(-1, 1, (2,), float32)``; one unit is the actuator limit. Actions outside the
    box are clipped (``info["saturated"]`` says so). With ``ideal_actuators=True`` the box
    is [-1000, 1000] and nothing inside it is clipped.

    | Num | Action        | Unit of 1.0                 | Min | Max |
    |-----|---------------|-----------------------------|-----|-----|
    | 0   | motor torque  | torque_limit (1 N m)        | -1  | 1   |
    | 1   | piezo voltage | voltage_limit (1000 V)      | -1  | 1   |

    ## Observation Space

    ``Box(low, high, (4 + 2n + 2,), float32)`` (8 for one mode), normalised:

    | Num          | Observation                      | Unit      | Divided by | Min  | Max |
    |--------------|----------------------------------|-----------|------------|------|-----|
    | 0            | cos θ                            | -         | -          | -1   | 1   |
    | 1            | sin θ                            | -         | -          | -1   | 1   |
    | 2            | crank speed θ̇                   | rad/s     | ω1         | -100 | 100 |
    | 3            | reference speed ω_ref            | rad/s     | ω1         | -100 | 100 |
    | 4..3+n       | modal amplitudes q_i             | m         | r          | -100 | 100 |
    | 4+n..3+2n    | modal velocities q̇_i            | m/s       | r ω1       | -100 | 100 |
    | 4+2n         | previous torque action (clipped) | -         | -          | -1   | 1   |
    | 5+2n         | previous voltage action (clipped)| -         | -          | -1   | 1   |

    ``observation="sensors"`` keeps only what hardware measures: cos θ, sin θ, θ̇/ω1
    (encoder), ω_ref/ω1, the mid-span strain (t_b/2) w''(l/2) divided by (t_b/2)(π/l)² r
    (the strain of mode 1 at q_1 = r; with one mode it equals -q_1/r), and the two
    previous actions (7 channels). ``obs_noise`` adds Gaussian noise of that standard
    deviation (observation units) to the measured channels (not to ω_ref, not to the
    previous actions); the bounds widen by 6 standard deviations and the noisy value is
    clipped to them. ``env.unwrapped.layout`` encodes and decodes observations.

    ## Rewards

    r = −Σ_i w_i term_i over the terms below, with a the clipped action, a⁻ the previous
    one, w_scale = l/15 (20 mm); ``reward_weights`` sets the weights w_i:

    {reward_table}

    The reward is 0 at perfect control; the open-loop rod at constant 0.4 ω1 costs about
    0.3 per step. Each term is at most about 1 in normal operation (the last column: the
    worst value short of failure; tracking 1 with the crank stopped). Tracking is the
    absolute, not the squared, relative speed error: the vibration grows about like ω⁵
    near 0.4 ω1 (the 2ω resonance lies at 0.5 ω1), and a squared error would always pay
    the agent to run slow; with weight 3 it does not. On a terminating step (failure or
    divergence) the reward is −c_fail max(K − k + 1, 1), k the step number and K = 5 s / dt
    = 500 the default episode length, with c_fail = Σ_i w_i worst_i the worst cost of a
    surviving step ({c_fail} with the default weights): failing never pays within 5 s.
    The unweighted terms are in ``info["reward_terms"]``, one entry per row of the table.

    ## Starting State

    θ ~ U[0, 2π); ω_ref = ``omega_ref`` ω1, or uniform in ``omega_ref_range`` ω1.
    ``start="at_speed"`` (default): θ̇ = ω_ref and the rod on its steady forced vibration
    of constant-speed running at that angle (the periodic orbit of the prescribed-speed
    model of the nominal rod, computed at construction; see ``envs/starting.py``), as if
    the machine had been running; ``start="rest"``: θ̇ = 0, rod undeflected. Then q_1 +=
    N(0, σ²) with σ = ``initial_deflection`` (1 mm). Previous action and delay line 0.
    Note that ω_ref near 0.5 ω1 (the 2ω resonance) starts beyond the failure bound.

    ## Episode End

    Terminated on physical failure, |w(l/2)| > l/10 (30 mm, the end of small-deflection
    theory; the uncontrolled rod at constant 0.4 ω1 peaks at 18.5 mm on its steady orbit,
    24 mm when started undeflected), ``info["failure"]``, or on numerical divergence,
    ``info["diverged"]``: a non-finite state, |θ̇| > 100 ω1 or more than 1 rad of crank
    turn per RK4 sub-step, |q_i| > min(l, 100 r), |q̇_i| > 100 r ω1.
    A diverged step returns the last finite observation (never NaN); ``info`` still holds
    the true state. Truncated at 500 steps (5 s) by the TimeLimit of ``gym.make``.

    The crank must be driven from the first step: the rod and slider make the crank's
    inertia vary about 3:1 over a revolution, so with zero torque its speed swings by
    ±40 % or more, through the 2ω resonance at 0.5 ω1, and the rod fails in most episodes
    (13 of 20 seeds, after 0.25-1 s). A proportional speed loop, torque action =
    5 (ω_ref − θ̇)/ω_ref, with zero voltage keeps the rod's peak near 25 mm (20 of 20).

    ## Info

    The true physical state and the step's terms (SI), from ``reset`` and every ``step``:

    {info_table}

    The info is a ``dict`` whose entries are built when it is first read (it holds a copy
    of the step's outputs, so later steps do not change it): building them costs more than
    the step itself, and most steps' info is never read. See
    :class:`~slidercrank_env.envs.info.LazyInfo` (``dict(info)`` gives a plain dict).

    ## Arguments

    ``gym.make("SliderCrank-v0", **kwargs)``, JSON-able, validated at construction
    (unknown names raise ``TypeError`` as Python does, invalid values ``ValueError``);
    ``env.unwrapped.config`` is the resolved dict.

    - ``params``: dict for ``SliderCrankParams.from_dict``: ``{"preset": "paper" |
      "steel_strip", "n_modes": n, "axial_load": bool, "torque_limit": ..., "voltage_limit":
      ..., <any field>: value}`` (default: the paper preset, one mode). Note: the
      "steel_strip" rod with ``axial_load`` is amplified by the slider's inertia load from
      about 0.14 ω1 and buckles dynamically above about 0.18 ω1 (docs/model.md), so at the
      default speed it fails at once.
    - ``omega_ref`` (0.4): reference speed in units of ω1; ``omega_ref_range`` ([lo, hi] in
      ω1 or None): draw it uniformly per episode. Give one of the two: both raise
      ``ValueError`` (they conflict), and with a range the resolved ``config["omega_ref"]``
      is None.
    - ``ideal_actuators`` (False): unlimited actuators (action box ±1000).
    - ``randomize`` ({field: [lo, hi]}): per-episode multiplicative factors of parameters,
      uniform; ``env.unwrapped.params`` stays nominal, ``episode_params`` has the drawn ones.
    - ``obs_noise`` (0): noise standard deviation, in observation units.
    - ``action_delay`` (0): actions act this many control steps late (zeros before).
    - ``start`` ("at_speed" | "rest"), ``initial_deflection`` (1e-3 m).
    - ``observation`` ("state" | "sensors"), ``reward_weights`` ({term: weight}, the terms
      of the reward table), ``dt`` (0.01 s), ``render_mode`` (None | "rgb_array" | "human").

    Actions must be finite: NaN or inf raises ``ValueError``.

    ## Version History

    * v0: Initial version. The episode's reference speed in rad/s is
      ``env.unwrapped.omega_ref_rad_s`` (formerly ``omega_ref``, the name of the argument
      in units of ω1); ``info["omega_ref"]`` is unchanged.

    ## Example

    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import slidercrank_env
    >>> env = gym.make("SliderCrank-v0")
    >>> env
    <TimeLimit<OrderEnforcing<PassiveEnvChecker<SliderCrankEnv<SliderCrank-v0>>>>>
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape == env.observation_space.shape, obs.dtype
    (True, dtype('float32'))
    >>> obs, reward, terminated, truncated, info = env.step(np.array([0.2, 1.5], dtype=np.float32))
    >>> round(info["torque"], 6), info["voltage"], info["saturated"]
    (0.2, 1000.0, True)
    >>> round(info["reward_terms"]["effort"], 6), round(info["reward_terms"]["rate"], 6)
    (0.52, 0.13)
    """

    _task = V0


@with_tables
class SliderCrankConstantSpeedEnv(SliderCrankBase, gym.Env):
    r"""
    ## Description

    The flexible slider-crank of ``SliderCrank-v0`` with the crank speed prescribed: the
    crank turns at a constant ω (default 0.4 ω1) whatever the rod does (an ideal speed
    controller; the paper's §3.4, §4.2), and the only action is the piezo voltage. The
    task: suppress the rod's vibration. Physical model: docs/model.md.

    ## Dynamics

    θ(t) = θ0 + ω t is imposed and only the modal rows of M(ξ) ξ̈ + h = Q (docs/model.md §5)
    are integrated; for one mode and g = 0 this is the damped Hill equation

        q̈ + 2ζ ω1 q̇ + (ω1² − ω² p²) q = ω² F(θ) + c_V V (φ'(x2) − φ'(x1)) / m_1,

    forced at ω and 2ω (resonances at ω ≈ ω1 and ≈ ω1/2). The motor torque that imposes
    the speed is reported in ``info["torque"]``. Voltage held over each control period
    (dt = 10 ms), classical RK4 sub-steps with ω_max h <= 0.3.

    ## Action Space

    ``Box(-1, 1, (1,), float32)``, clipped (``info["saturated"]``); ``ideal_actuators=True``
    gives the box [-1000, 1000], unclipped inside.

    | Num | Action        | Unit of 1.0            | Min | Max |
    |-----|---------------|------------------------|-----|-----|
    | 0   | piezo voltage | voltage_limit (1000 V) | -1  | 1   |

    ## Observation Space

    ``Box(low, high, (3 + 2n + 1,), float32)`` (6 for one mode), normalised:

    | Num        | Observation                       | Unit  | Divided by | Min  | Max |
    |------------|-----------------------------------|-------|------------|------|-----|
    | 0          | cos θ                             | -     | -          | -1   | 1   |
    | 1          | sin θ                             | -     | -          | -1   | 1   |
    | 2          | crank speed ω                     | rad/s | ω1         | -100 | 100 |
    | 3..2+n     | modal amplitudes q_i              | m     | r          | -100 | 100 |
    | 3+n..2+2n  | modal velocities q̇_i             | m/s   | r ω1       | -100 | 100 |
    | 3+2n       | previous voltage action (clipped) | -     | -          | -1   | 1   |

    ``observation="sensors"``: cos θ, sin θ, ω/ω1, the scaled mid-span strain (see
    ``SliderCrank-v0``) and the previous action (5 channels). ``obs_noise`` as in
    ``SliderCrank-v0`` (on all channels but the previous action).

    ## Rewards

    r = −Σ_i w_i term_i over the terms below (the one action a, clipped, a⁻ the previous
    one, w_scale = l/15, 20 mm); ``reward_weights`` sets the weights w_i of the terms that
    have one (there is no tracking term, ``info["reward_terms"]["tracking"]`` is 0):

    {reward_table}

    0 at perfect control, about −0.3 per step open loop at 0.4 ω1. A terminating step
    gives −c_fail max(K − k + 1, 1) with c_fail = Σ_i w_i worst_i ({c_fail} with the
    default weights) and K = 5 s / dt = 500.

    ## Starting State

    θ ~ U[0, 2π), the crank at its prescribed speed ω = ``omega_ref`` ω1 (or uniform in
    ``omega_ref_range`` ω1), the rod on its steady forced vibration at that speed and
    angle (as ``SliderCrank-v0``'s "at_speed"), plus q_1 += N(0, σ²) (σ =
    ``initial_deflection``, 1 mm); previous action and delay line 0.

    ## Episode End

    Terminated on failure, |w(l/2)| > l/10 (30 mm; open loop at 0.4 ω1 peaks at 18.5 mm),
    or divergence (non-finite state, |q_i| > min(l, 100 r), |q̇_i| > 100 r ω1), with
    ``info["failure"]`` / ``info["diverged"]``; a diverged step returns the last finite
    observation. Truncated at 500 steps (5 s) by the TimeLimit of ``gym.make``.

    ## Info

    The keys of ``SliderCrank-v0``'s info (built on first read), where ``torque`` is the
    torque that imposes the speed (period mean), ``omega_ref`` the prescribed speed and
    ``reward_terms["tracking"]`` is 0:

    {info_table}

    ## Arguments

    As ``SliderCrank-v0``, where ``omega_ref`` / ``omega_ref_range`` set the prescribed
    speed, ``start`` accepts only "at_speed", and ``reward_weights`` has no "tracking".
    NaN or inf actions raise ``ValueError``.

    ## Version History

    * v0: Initial version. The episode's prescribed speed in rad/s is
      ``env.unwrapped.omega_ref_rad_s`` (formerly ``omega_ref``, the name of the argument
      in units of ω1); ``info["omega_ref"]`` is unchanged.

    ## Example

    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import slidercrank_env
    >>> env = gym.make("SliderCrankConstantSpeed-v0", omega_ref=0.3)
    >>> obs, info = env.reset(seed=1)
    >>> round(info["theta_dot"] / env.unwrapped.params.omega_1, 6)
    0.3
    >>> obs, reward, terminated, truncated, info = env.step(np.array([0.5], dtype=np.float32))
    >>> info["voltage"], info["reward_terms"]["tracking"]
    (500.0, 0.0)
    """

    _task = CONSTANT_SPEED
