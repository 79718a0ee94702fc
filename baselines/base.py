"""Common machinery of the baseline controllers: the predict protocol, memory, clipping.

Every baseline is an object with stable-baselines3's ``predict(observation, state=None,
episode_start=None, deterministic=True) -> (action, state)``, so SB3's ``evaluate_policy``
and :func:`slidercrank_env.evaluation.evaluate` take it like a trained agent.

* Observations may be single ``(size,)`` or batched ``(B, size)``; the action and the
  state follow the same shape convention. Rows are computed independently, so a batched
  call equals the per-row calls.
* The controller's memory (steps since the episode start, the crank angle at the start,
  integrators, a reached-the-surface flag, its own saturation count) is a float64 array
  ``state`` of shape ``(B, len(slots))`` (or ``(len(slots),)``). ``predict`` never mutates
  the state it is given; rows where ``episode_start`` is true are re-initialised.
  ``state=None`` starts a new episode on every row.
* The state is decoded from the observation with the environment's own
  ``ObservationLayout.decode``; only the full-state observation is supported.
* Model-based laws use a *nominal* model: the environment's nominal parameters with
  optional ``nominal_params`` overrides (robustness studies), and always the model's own
  ``mass_matrix`` / ``bias_forces`` / ``prescribed_speed_accelerations``.
* Demands are converted to actions with the environment's ``unscale_action`` and clipped
  to the action space. With the real actuator limits the demand of the paper's laws
  exceeds the limits by far: the clipping is counted (``last_saturated`` per call and the
  ``saturations`` slot of the state per episode), never hidden.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from slidercrank_env.physics import SliderCrankModel, SliderCrankParams


@dataclass(frozen=True)
class EnvInfo:
    """What a controller may know about its environment (the public contract only)."""

    env_id: str | None
    layout: Any
    params: SliderCrankParams
    dt: float
    action_low: np.ndarray
    action_high: np.ndarray
    config: dict
    episode_steps: int | None = None   # the time limit (gym.make's max_episode_steps), None for none

    @property
    def prescribed(self) -> bool:
        """True on the constant-speed task (voltage is the only action)."""
        return bool(self.layout.prescribed)

    @property
    def ideal(self) -> bool:
        return bool(self.config.get("ideal_actuators", False))

    @property
    def n_actions(self) -> int:
        return int(self.action_low.shape[0])


def describe_env(env, env_kwargs: Mapping[str, Any] | None = None) -> EnvInfo:
    """EnvInfo from a Gymnasium env, or from an env id plus ``gym.make`` kwargs."""
    if isinstance(env, str):
        import gymnasium as gym

        import slidercrank_env  # noqa: F401  (registers the ids)

        made = gym.make(env, **dict(env_kwargs or {}))
        try:
            return _info_from(made, env)
        finally:
            made.close()
    if env_kwargs:
        raise ValueError("env_kwargs: give them with an env id, not with an env instance")
    if not hasattr(env, "unwrapped") or not hasattr(env, "action_space"):
        raise ValueError(f"env must be an env id or a Gymnasium env, got {type(env).__name__}")
    spec = getattr(env, "spec", None)
    return _info_from(env, spec.id if spec is not None else None)


def _info_from(env, env_id: str | None) -> EnvInfo:
    u = env.unwrapped
    space = env.action_space
    return EnvInfo(env_id=env_id, layout=u.layout, params=u.params, dt=float(u.dt),
                   action_low=np.asarray(space.low, dtype=np.float64).reshape(-1),
                   action_high=np.asarray(space.high, dtype=np.float64).reshape(-1),
                   config=dict(u.config), episode_steps=getattr(getattr(env, "spec", None), "max_episode_steps", None))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle difference wrapped to [-pi, pi)."""
    return np.mod(np.asarray(a) + math.pi, 2 * math.pi) - math.pi


def mode1_drift_and_gain(model: SliderCrankModel, xi: np.ndarray, xi_dot: np.ndarray):
    """At imposed crank speed: q1_dd = F + b V. Returns (F, b), each shape (B,).

    F is the model's q_1 acceleration at zero voltage (coupling forcing, stiffness and
    damping); b = (M_qq^-1 g)_1 is the input gain per volt, equal to g_1 / m_1 for the
    paper model where M_qq = m I."""
    q_dd, _torque = model.prescribed_speed_accelerations(xi, xi_dot, 0.0)
    M_qq = model.mass_matrix(xi)[:, 1:, 1:]
    gains = np.broadcast_to(model.params.piezo_gains, (xi.shape[0], model.params.n_modes))
    b = np.linalg.solve(M_qq, gains[..., None])[:, 0, 0]
    return q_dd[:, 0], b


def holding_torque(params: SliderCrankParams, omega_ref: np.ndarray) -> np.ndarray:
    """Constant torque balancing the bearing loss at the reference speed, c_theta omega_ref
    [N m]: the open-loop torque (the rod's damping and the speed ripple stay uncompensated)."""
    return params.c_theta * np.asarray(omega_ref, dtype=np.float64)


def check_gain(name: str, value: float, positive: bool = False) -> float:
    """A finite, non-negative (or positive) controller parameter, else ValueError naming it."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"{name} must be a finite {'positive' if positive else 'non-negative'} number, got {value!r}")
    return v


def midpoint_state(xi, xi_dot, a, dt):
    """State half a control period ahead under the accelerations a (the zero-order hold's
    midpoint); modes without a desired acceleration are extrapolated at constant velocity."""
    h = 0.5 * dt
    return xi + h * xi_dot + 0.5 * h * h * a, xi_dot + h * a


def zoh_pd_gains(k1: float, k2: float, dt: float) -> tuple[float, float]:
    """PD gains for a double integrator driven through a zero-order hold of period dt such
    that the sampled closed loop has exactly the poles exp(s dt) of the continuous design
    s^2 + k1 s + k2 (pole matching); they tend to (k1, k2) as dt -> 0.

    With u = -K1 v - K2 x held over dt, the closed loop's trace is 2 - K1 dt - K2 dt^2/2
    and its determinant 1 - K1 dt + K2 dt^2/2; matching them to the poles' sum T and
    product D gives K1 = (3 - T - D) / (2 dt), K2 = (1 - T + D) / dt^2."""
    z = np.exp(np.roots([1.0, k1, k2]).astype(complex) * dt)
    T, D = float(np.real(z.sum())), float(np.real(np.prod(z)))
    return (3.0 - T - D) / (2.0 * dt), (1.0 - T + D) / dt**2


class Controller:
    """Base class of the baselines: decoding, memory, action scaling and clipping.

    Subclasses set ``supports`` (the tasks they apply to), ``slots`` (their memory) and
    implement ``_control(x, st)`` returning the demanded (torque [N m], voltage [V])."""

    name = "controller"
    supports: tuple[bool, ...] = (False, True)   # layout.prescribed values it can run on
    slots: tuple[str, ...] = ()

    def __init__(self, env, env_kwargs: Mapping[str, Any] | None = None, *,
                 nominal_params: Mapping[str, Any] | SliderCrankParams | None = None):
        self.env_info = info = env if isinstance(env, EnvInfo) else describe_env(env, env_kwargs)
        if info.layout.kind != "state":
            raise ValueError(f"observation: {type(self).__name__} needs the 'state' observation, "
                             f"got {info.layout.kind!r}")
        if info.prescribed not in self.supports:
            task = "the constant-speed task" if info.prescribed else "the torque + voltage task"
            raise ValueError(f"env: {type(self).__name__} does not apply to {task} ({info.env_id})")
        self.nominal_params = _nominal(info.params, nominal_params)
        if self.nominal_params.n_modes != info.layout.n_modes:
            raise ValueError(f"nominal_params: n_modes={self.nominal_params.n_modes} differs from the "
                             f"observation's {info.layout.n_modes}")
        self.model = SliderCrankModel(self.nominal_params)
        self._slots = ("steps", "saturations") + tuple(self.slots)
        self._ix = {name: i for i, name in enumerate(self._slots)}
        self.last_saturated = np.zeros(0, dtype=bool)
        self.last_demand = np.zeros((0, 2))

    # ----- the predict protocol ----------------------------------------------------
    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3 protocol: ``(action, state)`` for single or batched observations."""
        obs = self._check_obs(observation)
        single = np.ndim(observation) == 1
        B = obs.shape[0]
        st = self._state_rows(state, B)
        starts = self._starts(episode_start, state, B)
        x = self._decode(obs)
        if starts.any():
            st[starts] = 0.0
            self._reset(st, x, starts)
        torque, voltage = self._control(x, st)
        raw = self._to_action(torque, voltage)
        action = np.clip(raw, self.env_info.action_low, self.env_info.action_high)
        sat = np.any(action != raw, axis=1)
        st[:, self._ix["steps"]] += 1
        st[:, self._ix["saturations"]] += sat
        self.last_saturated = sat
        self.last_demand = np.stack([torque, voltage], axis=1)
        action = action.astype(np.float32)
        return (action[0], st[0]) if single else (action, st)

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the memory slots, in the order of the state's last axis."""
        return self._slots

    def initial_state(self, batch: int | None = None) -> np.ndarray:
        """A zeroed memory for one (``batch=None``) or ``batch`` episodes."""
        return np.zeros(len(self._slots)) if batch is None else np.zeros((batch, len(self._slots)))

    def saturation_count(self, state) -> np.ndarray:
        """Control steps this episode at which the controller clipped its own demand."""
        return np.asarray(state)[..., self._ix["saturations"]].astype(int)

    def slot(self, state, name: str) -> np.ndarray:
        """Read one memory slot (e.g. ``"reached"``) from a state returned by predict."""
        if name not in self._ix:
            raise ValueError(f"name must be one of {self._slots}, got {name!r}")
        return np.asarray(state)[..., self._ix[name]]

    def reconcile(self, observation, base_action, applied) -> np.ndarray:
        """The action to apply when a residual agent has moved this controller's
        ``base_action`` (for ``observation``) to ``applied``: ``applied`` itself, unless the
        controller's torque is computed for its own voltage (``pi-dvf`` with
        ``computed_torque``), which then re-solves it for the applied one."""
        return applied

    # ----- hooks for subclasses ----------------------------------------------------
    def _reset(self, st: np.ndarray, x: dict, rows: np.ndarray) -> None:
        """Initialise the subclass slots of the rows starting an episode."""

    def _control(self, x: dict, st: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    # ----- helpers -----------------------------------------------------------------
    def _time(self, st: np.ndarray) -> np.ndarray:
        return st[:, self._ix["steps"]] * self.env_info.dt

    def _xi(self, x: dict) -> tuple[np.ndarray, np.ndarray]:
        """Generalized coordinates and velocities [theta, q], [theta_dot, q_dot] (B, N)."""
        xi = np.column_stack([x["theta"], x["q"]])
        xi_dot = np.column_stack([x["theta_dot"], x["q_dot"]])
        return xi, xi_dot

    @property
    def torque_bound(self) -> float:
        """Largest torque the action space lets through [N m] (0 on the constant-speed task)."""
        if self.env_info.prescribed:
            return 0.0
        return float(self.env_info.action_high[0]) * self.env_info.params.torque_limit

    @property
    def voltage_bound(self) -> float:
        """Largest voltage the action space lets through [V]."""
        return float(self.env_info.action_high[-1]) * self.env_info.params.voltage_limit

    def _to_action(self, torque: np.ndarray, voltage: np.ndarray) -> np.ndarray:
        from slidercrank_env.envs.actions import unscale_action

        p = self.env_info.params
        tq = None if self.env_info.prescribed else torque
        return np.asarray(unscale_action(tq, voltage, p.torque_limit, p.voltage_limit), dtype=np.float64)

    def _check_obs(self, observation) -> np.ndarray:
        size = self.env_info.layout.size
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim not in (1, 2) or obs.shape[-1] != size:
            raise ValueError(f"observation must have shape ({size},) or (B, {size}), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation contains non-finite values")
        return obs.reshape(-1, size)

    def _state_rows(self, state, B: int) -> np.ndarray:
        if state is None:
            return self.initial_state(B)
        st = np.array(state, dtype=np.float64, ndmin=2, copy=True)
        if st.shape != (B, len(self._slots)):
            raise ValueError(f"state must have shape ({B}, {len(self._slots)}) (slots {self._slots}), "
                             f"got {np.shape(state)}")
        return st

    @staticmethod
    def _starts(episode_start, state, B: int) -> np.ndarray:
        if state is None:
            return np.ones(B, dtype=bool)
        if episode_start is None:
            return np.zeros(B, dtype=bool)
        starts = np.asarray(episode_start, dtype=bool).reshape(-1)
        if starts.size == 1:
            starts = np.repeat(starts, B)
        if starts.shape != (B,):
            raise ValueError(f"episode_start must have shape ({B},), got {np.shape(episode_start)}")
        return starts

    def _decode(self, obs: np.ndarray) -> dict:
        raw = self.env_info.layout.decode(obs)
        B = obs.shape[0]
        n = self.env_info.layout.n_modes
        x = {k: np.asarray(raw[k], dtype=np.float64).reshape(B, -1) for k in ("q", "q_dot")}
        for k in ("theta", "theta_dot", "omega_ref"):
            x[k] = np.asarray(raw[k], dtype=np.float64).reshape(B)
        if x["q"].shape[1] != n:
            raise ValueError(f"observation decodes to {x['q'].shape[1]} modes, layout has {n}")
        return x

    def __repr__(self) -> str:
        return f"{type(self).__name__}(env={self.env_info.env_id!r}, name={self.name!r})"


def _nominal(base: SliderCrankParams, overrides) -> SliderCrankParams:
    if overrides is None:
        return base
    if isinstance(overrides, SliderCrankParams):
        return overrides
    if not isinstance(overrides, Mapping):
        raise ValueError(f"nominal_params must be a mapping of parameter overrides, got {type(overrides).__name__}")
    try:
        return base.replace(**dict(overrides))
    except TypeError as err:  # an unknown key of the mapping: a bad value of nominal_params
        raise ValueError(f"nominal_params: {err}") from None
