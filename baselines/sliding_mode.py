"""Sliding-mode control of q_1 at imposed crank speed, paper §4.2, Eqs. 17-23 (docs/model.md §6)."""

from __future__ import annotations

import numpy as np

from .base import Controller, check_gain, midpoint_state, mode1_drift_and_gain

VARIANTS = ("sign", "equivalent", "boundary_layer")


class SlidingMode(Controller):
    """Sliding mode on ``SliderCrankConstantSpeed-v0``: ``q1_dd = F + b V``.

    Surface ``s = q1_dot + lam q1`` (Eq. 17, q_des = 0). The reaching law
    ``s s_dot <= -eta |s|`` (Eq. 20) gives the acceleration demand (Eq. 23)::

        u = -F - lam q1_dot - eta sign(s),      V = u / b

    with F, the drift of q1_dd at zero voltage, and b, the input gain per volt, both from
    the nominal model (:func:`baselines.base.mode1_drift_and_gain`; b = g_1 / m_1 in the
    paper model). ``u_eq = -F - lam q1_dot`` is the equivalent control (s_dot = 0).

    Variants:

    * ``"sign"``: Eq. 23 as written. Sampled at dt and held, the switching term makes s
      chatter around 0 with amplitude ~ eta dt and the voltage jump by 2 eta / b each step
      (paper Fig. 11).
    * ``"equivalent"``: the paper's Filippov fix: Eq. 23 until the surface is reached
      (|s| <= eta dt, i.e. within one switching step, or s changed sign; a flag kept in
      the state), then the continuous equivalent control. Sampled at dt it takes its
      discrete-time form (Utkin's discrete equivalent control) ``u = u_eq - s / dt``,
      which puts the next sample on the surface; as dt -> 0 on s = 0 it is the paper's
      ``u_eq``. (``u_eq`` alone would freeze s where the sampled trajectory crossed, up to
      eta dt away, and leave q_1 up to eta dt / lam = 1.7 mm off zero.)
    * ``"boundary_layer"``: ``sign(s)`` replaced by ``sat(s / phi)``; inside the layer s
      decays at the rate eta / phi (default phi = 10 eta dt, a time constant of 10 steps).

    Defaults as in the paper: lam = 3 1/s, eta = 0.5 m/s^2. Holding the rod on the surface
    at Omega = 0.4 takes voltage peaks of ~3.5 kV (up to ~4.5 kV while reaching), so with the
    real 1000 V limit the law saturates and the sliding condition cannot be met: this is
    reported through the saturation counts. For n > 1 modes only q_1 is controlled.

    Sampled-data implementation (``hold_compensation``, default): F and b are evaluated at
    the state predicted half a control period ahead under the designed
    ``q1_dd = -lam q1_dot + v`` (v the switching / layer / correction term), which removes
    the O(dt) bias of evaluating them at the sample (see
    :class:`~baselines.feedback_linearization.FeedbackLinearization`).
    """

    name = "smc"
    #: The registered name of each variant.
    variant_names = {"sign": "smc-sign", "equivalent": "smc-eq", "boundary_layer": "smc-bl"}
    supports = (True,)
    slots = ("reached", "s_prev")

    def __init__(self, env, env_kwargs=None, *, nominal_params=None, variant: str = "sign",
                 lam: float = 3.0, eta: float = 0.5, phi: float | None = None, hold_compensation: bool = True):
        super().__init__(env, env_kwargs, nominal_params=nominal_params)
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        self.variant = variant
        self.name = self.variant_names[variant]
        self.lam = check_gain("lam", lam, positive=True)
        self.eta = check_gain("eta", eta, positive=True)
        self.hold_compensation = bool(hold_compensation)
        self.phi = check_gain("phi", 10 * self.eta * self.env_info.dt if phi is None else phi, positive=True)
        if self.nominal_params.piezo_gains[0] == 0:
            raise ValueError("nominal_params: the piezo patch has no authority on mode 1 (g_1 = 0)")

    def surface(self, x: dict) -> np.ndarray:
        """s = q1_dot + lam q1 [m/s] for decoded observations."""
        return x["q_dot"][:, 0] + self.lam * x["q"][:, 0]

    def _control(self, x, st):
        xi, xi_dot = self._xi(x)
        s = self.surface(x)
        dt = self.env_info.dt
        ir, ip = self._ix["reached"], self._ix["s_prev"]
        reached = (st[:, ir] > 0) | (np.abs(s) <= self.eta * dt) | (s * st[:, ip] < 0)
        if self.variant == "boundary_layer":
            v = -self.eta * np.clip(s / self.phi, -1.0, 1.0)
        elif self.variant == "equivalent":
            v = np.where(reached, -s / dt, -self.eta * np.sign(s))
        else:
            v = -self.eta * np.sign(s)
        if self.hold_compensation:  # predicted under the designed q1_dd = -lam q1_dot + v
            a = np.zeros_like(xi)
            a[:, 1] = -self.lam * xi_dot[:, 1] + v
            xi, xi_dot = midpoint_state(xi, xi_dot, a, dt)
        F, b = mode1_drift_and_gain(self.model, xi, xi_dot)
        u = -F - self.lam * xi_dot[:, 1] + v
        st[:, ir] = reached
        st[:, ip] = s
        return np.zeros_like(s), u / b
