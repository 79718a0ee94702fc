"""Feedback linearization (computed torque), paper §4.1, Eqs. 15-16 (docs/model.md §6)."""

from __future__ import annotations

import numpy as np

from slidercrank_env.physics import SliderCrankModel

from .base import Controller, check_gain, holding_torque, midpoint_state, mode1_drift_and_gain, wrap_angle, zoh_pd_gains


def computed_torque(model: SliderCrankModel, xi: np.ndarray, xi_dot: np.ndarray,
                    a_theta: np.ndarray, a_q1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Torque and voltage that give theta_dd = a_theta and q1_dd = a_q1 on the model.

    With two inputs (motor torque on theta, one piezo voltage acting on every mode through
    the gains g_i) only two accelerations can be imposed. The equations
    ``M xi_dd + h = Q_damping + [tau, g V]`` are solved for the unknowns
    ``(tau, V, q_dd_2..q_dd_n)``: an exact partial feedback linearization of theta and q_1,
    the higher modes left to their own (stable, damped) dynamics, driven by V. For n = 1
    this is the paper's computed torque, ``tau = (M a + h)_theta + c_theta theta_dot`` and
    ``V = ((M a + h)_q + 2 zeta omega_1 m q_dot) / g_1``.
    """
    M = model.mass_matrix(xi)
    h = model.bias_forces(xi, xi_dot)
    Q_damp = model.generalized_forces(xi, xi_dot, 0.0, 0.0)
    B, N = xi.shape
    A = np.zeros((B, N, N))
    A[:, 0, 0] = 1.0
    A[:, 1:, 1] = model.params.piezo_gains
    A[:, :, 2:] = -M[:, :, 2:]
    rhs = M[:, :, 0] * a_theta[:, None] + M[:, :, 1] * a_q1[:, None] + h - Q_damp
    z = np.linalg.solve(A, rhs[..., None])[..., 0]
    return z[:, 0], z[:, 1]


def torque_given_voltage(model: SliderCrankModel, xi: np.ndarray, xi_dot: np.ndarray,
                         a_theta: np.ndarray, voltage: np.ndarray) -> np.ndarray:
    """Torque giving theta_dd = a_theta when the voltage is fixed (e.g. at its limit):
    solves ``M xi_dd + h = Q_damping + [tau, g V]`` for ``(tau, q_dd_1..q_dd_n)``."""
    M = model.mass_matrix(xi)
    h = model.bias_forces(xi, xi_dot)
    Q = model.generalized_forces(xi, xi_dot, 0.0, voltage)
    A = -M.copy()
    A[:, :, 0] = 0.0
    A[:, 0, 0] = 1.0
    rhs = M[:, :, 0] * a_theta[:, None] + h - Q
    return np.linalg.solve(A, rhs[..., None])[:, 0, 0]


class FeedbackLinearization(Controller):
    """Computed torque on the nominal model, switched on at ``switch_on`` seconds.

    Desired accelerations (paper Eqs. 15-16)::

        theta_dd* = theta_dd_des - k1 (theta_dot - theta_dot_des) - k2 (theta - theta_des)
        q1_dd*    = -k1_q q1_dot - k2_q q1

    with ``theta_des = theta0 + omega_ref t`` (theta0: the crank angle at the episode
    start, t: time since the start; the angle error is wrapped to [-pi, pi)). The forces
    that impose them are ``M xi_dd* + h`` minus the damping forces (see
    :func:`computed_torque`); the q-force is delivered through the piezo,
    ``V = Q_q / g_1`` with ``g_1 = c_V (phi_1'(x2) - phi_1'(x1))``.

    Defaults: k1 = k2 = 4 (paper: critically damped crank error, omega_n = 2 rad/s);
    k1_q = 2 omega_1, k2_q = omega_1^2 (critically damped q_1 at the rod's own frequency:
    the piezo keeps the rod's stiffness and only cancels the inertial forcing and adds
    damping). Before ``switch_on`` (paper: 1 s) the open loop runs: the constant torque
    ``c_theta omega_ref``, zero voltage.

    Underactuation: for n > 1 modes only theta and q_1 are linearized; the higher modes
    follow their own dynamics, forced by the same voltage. On the constant-speed task the
    crank row is imposed by the env, and the voltage imposes q1_dd* through the model's
    prescribed-speed dynamics ``q1_dd = F + b V``.

    With the real limits (1 N m, 1000 V) the voltage demand of this law is several times
    the limit (at Omega = 0.4: peaks of ~3.5 kV on the steady orbit, ~5.5 kV in the first
    transient): the action is clipped and the clipping counted. When the voltage is clipped, the torque is recomputed for the
    clipped voltage (:func:`torque_given_voltage`), so the crank stays linearized while the
    rod is not; without this the torque would assume a q_1 acceleration that never comes
    and the crank loop would be upset as well.

    Sampled-data implementation: the env holds each action for dt (10 ms). Evaluated at the
    sampled state, the continuous law leaves an O(dt) bias (measured on SliderCrank-v0 with
    ideal actuators, over the last 2 s of an episode: |q_1| up to 1.15 mm and a crank-speed
    error up to 0.30 rad/s, against 0.06 mm and 0.005 rad/s compensated) and its q-loop, at
    omega_1 dt = 0.16, strays ~6 % from the designed critically damped response. With ``hold_compensation``
    (default) the law is evaluated at the state predicted half a period ahead (the
    midpoint of the hold) under the desired accelerations, which removes the bias, and the
    gains are pole-matched to the hold (:func:`baselines.base.zoh_pd_gains`), so the
    sampled loops have exactly the poles of the continuous design (omega_1 = 15.6 rad/s:
    k1_q, k2_q = 31.2, 243.8 become 27.9, 209.0; the crank's 4, 4 become 3.94, 3.92).
    ``hold_compensation=False`` gives the literal continuous law.
    """

    name = "fl"
    supports = (False, True)
    slots = ("theta0",)

    def __init__(self, env, env_kwargs=None, *, nominal_params=None, k1: float = 4.0, k2: float = 4.0,
                 k1_q: float | None = None, k2_q: float | None = None, switch_on: float = 1.0,
                 hold_compensation: bool = True):
        super().__init__(env, env_kwargs, nominal_params=nominal_params)
        w1 = self.nominal_params.omega_1
        self.k1 = check_gain("k1", k1)
        self.k2 = check_gain("k2", k2)
        self.k1_q = check_gain("k1_q", 2 * w1 if k1_q is None else k1_q)
        self.k2_q = check_gain("k2_q", w1**2 if k2_q is None else k2_q)
        self.switch_on = check_gain("switch_on", switch_on)
        self.hold_compensation = bool(hold_compensation)
        dt = self.env_info.dt
        if self.hold_compensation:
            self._crank_gains = zoh_pd_gains(self.k1, self.k2, dt)
            self._rod_gains = zoh_pd_gains(self.k1_q, self.k2_q, dt)
        else:
            self._crank_gains, self._rod_gains = (self.k1, self.k2), (self.k1_q, self.k2_q)
        if self.nominal_params.piezo_gains[0] == 0:
            raise ValueError("nominal_params: the piezo patch has no authority on mode 1 (g_1 = 0)")

    def _torque_when_clipped(self, xi, xi_dot, a, torque, voltage):
        """Crank torque for a clipped voltage; the hold's midpoint is predicted with the rod
        accelerations that voltage actually produces, not the desired ones."""
        if self.hold_compensation:
            a = a.copy()
            a[:, 1:] = self.model.accelerations(xi, xi_dot, torque, voltage)[:, 1:]
            xi, xi_dot = midpoint_state(xi, xi_dot, a, self.env_info.dt)
        return torque_given_voltage(self.model, xi, xi_dot, a[:, 0], voltage)

    def _reset(self, st, x, rows):
        st[rows, self._ix["theta0"]] = x["theta"][rows]

    def _control(self, x, st):
        t = self._time(st)
        xi, xi_dot = self._xi(x)
        a = np.zeros_like(xi)
        (g1, g2), (g1_q, g2_q) = self._crank_gains, self._rod_gains
        a[:, 1] = -g1_q * x["q_dot"][:, 0] - g2_q * x["q"][:, 0]
        if not self.env_info.prescribed:
            w_ref = x["omega_ref"]
            e = wrap_angle(x["theta"] - st[:, self._ix["theta0"]] - w_ref * t)
            a[:, 0] = -g1 * (x["theta_dot"] - w_ref) - g2 * e
        xi_m, xd_m = midpoint_state(xi, xi_dot, a, self.env_info.dt) if self.hold_compensation else (xi, xi_dot)
        if self.env_info.prescribed:
            F, b = mode1_drift_and_gain(self.model, xi_m, xd_m)
            torque, voltage = np.zeros_like(t), (a[:, 1] - F) / b
        else:
            torque, voltage = computed_torque(self.model, xi_m, xd_m, a[:, 0], a[:, 1])
            clipped = np.clip(voltage, -self.voltage_bound, self.voltage_bound)
            hit = clipped != voltage
            if hit.any():
                torque = np.where(hit, self._torque_when_clipped(xi, xi_dot, a, torque, clipped), torque)
        off = t < self.switch_on - 1e-9
        if not self.env_info.prescribed:
            torque = np.where(off, holding_torque(self.nominal_params, x["omega_ref"]), torque)
        return torque, np.where(off, 0.0, voltage)
