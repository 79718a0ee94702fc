"""What a practitioner would try first: PI speed control plus modal velocity feedback, and
the open loop (the floor)."""

from __future__ import annotations

import numpy as np

from slidercrank_env.envs.actions import scale_action, unscale_action

from .base import Controller, check_gain, holding_torque, midpoint_state
from .feedback_linearization import torque_given_voltage


class PIModalVelocityFeedback(Controller):
    """PI crank-speed control on the motor plus direct velocity feedback on the piezo.

    * Motor: ``tau = kp e + ki integral(e dt)`` with ``e = omega_ref - theta_dot``. The
      gains place the rigid crank's closed loop ``J s^2 + kp s + ki`` at ``speed_bandwidth``
      rad/s with damping ratio ``speed_damping``, J the nominal crank inertia M_theta_theta
      averaged over a turn. Anti-windup by conditional integration: the integrator holds
      while the torque is at the action-space bound and the error pushes further into it.
    * Piezo: ``V = -c q1_dot / g_1``: a modal force ``-c q1_dot`` adding the damping ratio
      ``added_damping`` to mode 1 (``c = 2 added_damping omega_1 m_1``). Damping acts most
      near resonance; below it (Omega = 0.4, the default) the forced response is mostly
      stiffness-controlled, so velocity feedback removes only part of the deflection
      (constant-speed task, 20 seeds: RMS 10.4 mm open loop, 7.4 mm with ideal actuators,
      8.7 mm with the real limits).
    * ``computed_torque=True``: the same PI law sets the crank's acceleration instead of its
      torque, ``theta_dd* = (kp e + ki integral(e dt)) / J``, and the torque that gives it on
      the nominal model for the commanded voltage (:func:`torque_given_voltage`, at the
      hold's midpoint) is applied: the slider's inertia, the rod's reaction and the bearing
      loss are cancelled instead of fought by the integrator, so the loop's gains act on
      the rigid crank they were placed for at every crank angle.

    On the constant-speed task only the piezo part runs.
    """

    name = "pi-dvf"
    supports = (False, True)
    slots = ("integral",)

    def __init__(self, env, env_kwargs=None, *, nominal_params=None, speed_bandwidth: float = 20.0,
                 speed_damping: float = 1.0, added_damping: float = 0.5, computed_torque: bool = False):
        super().__init__(env, env_kwargs, nominal_params=nominal_params)
        if not isinstance(computed_torque, (bool, np.bool_)):
            raise ValueError(f"computed_torque must be true or false, got {computed_torque!r}")
        self.computed_torque = bool(computed_torque)
        p = self.nominal_params
        wc = check_gain("speed_bandwidth", speed_bandwidth, positive=True)
        zc = check_gain("speed_damping", speed_damping)
        theta = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
        xi = np.zeros((theta.size, p.n_modes + 1))
        xi[:, 0] = theta
        self.inertia = float(np.mean(self.model.mass_matrix(xi)[:, 0, 0]))
        self.kp = 2 * zc * wc * self.inertia
        self.ki = wc**2 * self.inertia
        self.added_damping = check_gain("added_damping", added_damping)
        if p.piezo_gains[0] == 0:
            raise ValueError("nominal_params: the piezo patch has no authority on mode 1 (g_1 = 0)")
        self.velocity_gain = 2 * self.added_damping * p.omega_1 * p.modal_mass / p.piezo_gains[0]

    def _control(self, x, st):
        voltage = -self.velocity_gain * x["q_dot"][:, 0]
        if self.env_info.prescribed:
            return np.zeros_like(voltage), voltage
        e = x["omega_ref"] - x["theta_dot"]
        iz = self._ix["integral"]
        torque = self.kp * e + self.ki * st[:, iz]
        if self.computed_torque:
            torque = self._torque_for(torque / self.inertia, x, voltage)
        bound = self.torque_bound
        winding = (np.abs(torque) >= bound) & (np.sign(torque) == np.sign(e))
        st[:, iz] += np.where(winding, 0.0, e * self.env_info.dt)
        return torque, voltage

    def reconcile(self, observation, base_action, applied):
        """With ``computed_torque``, the torque moved by what the voltage's change does to the
        crank on the nominal model, so that a residual's voltage does not upset the speed loop;
        the residual's own torque change is kept."""
        if not self.computed_torque or self.env_info.prescribed:
            return applied
        obs = self._check_obs(observation)
        base = np.asarray(base_action, dtype=np.float64).reshape(obs.shape[0], -1)
        out = np.asarray(applied, dtype=np.float64).reshape(base.shape).copy()
        info, p = self.env_info, self.env_info.params
        _torque, base_voltage = scale_action(base, p.torque_limit, p.voltage_limit, info.ideal)
        _torque, applied_voltage = scale_action(out, p.torque_limit, p.voltage_limit, info.ideal)
        xi, xi_dot = self._xi(self._decode(obs))
        zero = np.zeros(obs.shape[0])
        shift = (torque_given_voltage(self.model, xi, xi_dot, zero, applied_voltage)
                 - torque_given_voltage(self.model, xi, xi_dot, zero, base_voltage))
        out[:, 0] += unscale_action(shift, np.zeros_like(shift), p.torque_limit, p.voltage_limit)[:, 0]
        out = np.clip(out, self.env_info.action_low, self.env_info.action_high).astype(np.float32)
        return out.reshape(np.shape(applied))

    def _torque_for(self, theta_dd, x, voltage):
        xi, xi_dot = self._xi(x)
        torque_now = torque_given_voltage(self.model, xi, xi_dot, theta_dd, voltage)
        a = self.model.accelerations(xi, xi_dot, torque_now, voltage)
        xi_m, xd_m = midpoint_state(xi, xi_dot, a, self.env_info.dt)
        return torque_given_voltage(self.model, xi_m, xd_m, theta_dd, voltage)


class TunedPIModalVelocityFeedback(PIModalVelocityFeedback):
    """``pi-dvf`` with its speed loop tuned for the nominal free crank: bandwidth 80 rad/s,
    damping 0.6, the best return of a grid of bandwidths (20-120 rad/s) and dampings
    (0.3-1.4) on the tuning episodes (seeds 2000-2009). The higher gains hold the speed far
    better on the nominal plant and tolerate a step of action delay worse than the defaults
    (docs/training.md). Free crank only: at constant speed the speed loop does not run and
    this is ``pi-dvf``."""

    name = "pi-dvf-tuned"
    supports = (False,)

    def __init__(self, env, env_kwargs=None, *, nominal_params=None, speed_bandwidth: float = 80.0,
                 speed_damping: float = 0.6, added_damping: float = 0.5, computed_torque: bool = False):
        super().__init__(env, env_kwargs, nominal_params=nominal_params, speed_bandwidth=speed_bandwidth,
                         speed_damping=speed_damping, added_damping=added_damping, computed_torque=computed_torque)


class ComputedTorquePIModalVelocityFeedback(TunedPIModalVelocityFeedback):
    """``pi-dvf-tuned`` with ``computed_torque``: its PI law sets the crank's acceleration and
    the nominal model's torque delivers it, cancelling the slider's inertia and the rod's
    reaction, which the plain PI leaves to its integrator. Free crank only."""

    name = "pi-dvf-ct"

    def __init__(self, env, env_kwargs=None, *, nominal_params=None, speed_bandwidth: float = 80.0,
                 speed_damping: float = 0.6, added_damping: float = 0.5, computed_torque: bool = True):
        super().__init__(env, env_kwargs, nominal_params=nominal_params, speed_bandwidth=speed_bandwidth,
                         speed_damping=speed_damping, added_damping=added_damping, computed_torque=computed_torque)


class OpenLoop(Controller):
    """The floor: a constant motor torque and zero voltage.

    ``torque`` [N m] defaults to ``c_theta omega_ref`` (balancing the bearing loss at the
    reference speed read from the observation). On the constant-speed task: zero voltage.
    """

    name = "open-loop"
    supports = (False, True)

    def __init__(self, env, env_kwargs=None, *, nominal_params=None, torque: float | None = None):
        super().__init__(env, env_kwargs, nominal_params=nominal_params)
        if torque is not None:
            t = float(torque) if np.isscalar(torque) else np.nan
            if not np.isfinite(t):
                raise ValueError(f"torque must be a finite number in N m, got {torque!r}")
        self.torque = None if torque is None else float(torque)

    def _control(self, x, st):
        B = x["theta"].shape[0]
        if self.env_info.prescribed:
            return np.zeros(B), np.zeros(B)
        torque = holding_torque(self.nominal_params, x["omega_ref"]) if self.torque is None else np.full(B, self.torque)
        return torque, np.zeros(B)
