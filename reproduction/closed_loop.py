"""Paper §4.1-4.2, Figs. 10-13: the paper's controllers on the Gymnasium environments.

* Feedback linearization (:class:`baselines.FeedbackLinearization`) on
  ``SliderCrank-v0`` (motor torque + piezo voltage), holding Omega = 0.4 and switched on
  after 1 s as in the paper; with ideal (unlimited) actuators as in the paper, and with
  the real limits of docs/model.md §10.
* Sliding mode (:class:`baselines.SlidingMode`) on ``SliderCrankConstantSpeed-v0`` at
  omega = 0.4 omega_1: sign switching (chattering), the equivalent-control fix and the
  boundary layer, ideal actuators; the equivalent control again with the real limits.
* The open loop (:class:`baselines.OpenLoop`) on both tasks, as the reference.
* Beyond the paper: feedback linearization and sliding mode (equivalent control) with the
  real limits on ``SliderCrankConstantSpeed-v0``, run long enough to reach the periodic
  steady state, against the open loop and the periodic optimum under |V| <= 1000 V
  (``baselines.optimum.periodic_optimum``).

Every run is one seeded episode of the evaluation protocol's
:func:`slidercrank_env.evaluation.rollout` (its Trajectory: SI arrays from ``info``),
with the reset state in front.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from slidercrank_env.physics import SliderCrankParams

from .report import ClaimCheck, save_figure
from .settings import Settings
from .simulate import transient_time

V0 = "slidercrank_env:SliderCrank-v0"
CONSTANT_SPEED = "slidercrank_env:SliderCrankConstantSpeed-v0"
SEEDS = range(10)  # candidate seeds; each task uses the first whose open loop stays valid
FINAL = 1.0        # s: the window at the end of an episode over which residuals are measured
GAINS = ("k1", "k2", "lam", "eta")  # controller gains recorded with each trace
TRACK_TOL = 0.05   # "tracks": final crank errors below this fraction of their peak after switch-on

# name -> (env id, baseline name, ideal actuators, controller options)
RUNS = {
    "fl_ideal": (V0, "fl", True, {}),
    "fl_limits": (V0, "fl", False, {}),
    "open_v0": (V0, "open-loop", True, {}),
    "smc_sign": (CONSTANT_SPEED, "smc-sign", True, {}),
    "smc_eq": (CONSTANT_SPEED, "smc-eq", True, {}),
    "smc_bl": (CONSTANT_SPEED, "smc-bl", True, {}),
    "smc_eq_limits": (CONSTANT_SPEED, "smc-eq", False, {}),
    "open_cs": (CONSTANT_SPEED, "open-loop", True, {}),
}
# the real-limit laws at constant speed, run to the periodic steady state (Settings.cl_steady_*)
STEADY_RUNS = {
    "fl_steady": (CONSTANT_SPEED, "fl", False, {}),
    "smc_eq_steady": (CONSTANT_SPEED, "smc-eq", False, {}),
    "open_steady": (CONSTANT_SPEED, "open-loop", False, {}),
}
NEAR_OPTIMUM = 0.10  # "close to the best": steady RMS within this fraction above the periodic optimum
SETTLE_BAND = 0.02   # settled: the RMS of every later crank period within this fraction of the steady RMS


@dataclass
class Trace:
    """One closed-loop episode, sampled at the control period (index 0 = after reset)."""

    name: str
    env_id: str
    env_kwargs: dict
    dt: float
    omega_ref: float
    omega_1: float
    t: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    q: np.ndarray             # (T, n) [m]
    q_dot: np.ndarray         # (T, n) [m/s]
    w_mid: np.ndarray         # [m]
    torque: np.ndarray        # applied over the step that ends at t[k] (nan at k = 0) [N m]
    voltage: np.ndarray       # [V]
    saturated: np.ndarray     # bool, per step
    demand: np.ndarray        # (T, 2) the controller's unclipped demand (torque, voltage)
    surface: np.ndarray       # s = q1_dot + lam q1 for sliding mode (nan otherwise) [m/s]
    reached: np.ndarray       # sliding mode's reached-the-surface flag per step
    terminated: bool
    seed: int = 0
    switch_on: float = 0.0
    options: dict = field(default_factory=dict)

    @property
    def final(self) -> np.ndarray:
        return self.t >= self.t[-1] - FINAL + 1e-9


@dataclass(frozen=True)
class SteadyState:
    """RMS and peak |w(l/2)| [m] over the last whole crank periods of a long episode."""

    rms: float
    rms_before: float        # over as many periods just before (settling check)
    peak: float
    rms_first: float         # over the first Settings.cl_horizon s (the episodes of Figs. 10-13)
    settled_after: float     # s after switch-on from which every crank period's RMS is within SETTLE_BAND
    periods: int
    horizon: float           # episode length [s]
    saturation: float        # fraction of steps clipped over the window

    @property
    def change(self) -> float:
        """Relative window-to-window change of the RMS (small: a periodic steady state)."""
        return abs(self.rms - self.rms_before) / self.rms


@dataclass
class ClosedLoopResult:
    settings: Settings
    traces: dict[str, Trace]
    seeds: dict[str, int] = field(default_factory=dict)   # env id -> seed used
    steady: dict[str, SteadyState] = field(default_factory=dict)   # STEADY_RUNS name -> measures
    optimum: dict | None = None   # periodic_optimum at cl_omega_ref, real limits (None: not available)


def env_kwargs(settings: Settings, ideal: bool) -> dict:
    return {"omega_ref": settings.cl_omega_ref, "ideal_actuators": bool(ideal)}


def crank_period(settings: Settings, omega_1: float) -> float:
    return 2 * math.pi / (settings.cl_omega_ref * omega_1)


def steady_horizon(settings: Settings) -> float:
    """Episode length of STEADY_RUNS [s]: cl_steady_decays rod decay times, then two
    windows of cl_steady_periods crank periods (measured, and the one before)."""
    p = SliderCrankParams.paper()
    return (transient_time(p, settings.cl_steady_decays)
            + 2 * settings.cl_steady_periods * crank_period(settings, p.omega_1))


def steady_state(tr: Trace, settings: Settings) -> SteadyState:
    """RMS over the final cl_steady_periods whole crank periods of ``tr``."""
    n = int(round(settings.cl_steady_periods * crank_period(settings, tr.omega_1) / tr.dt))
    if tr.terminated or tr.t.size <= 2 * n:
        raise ValueError(f"tr: {tr.name} ended at t = {tr.t[-1]:g} s, before two windows of "
                         f"{settings.cl_steady_periods} crank periods")
    w = tr.w_mid
    first = (tr.t > 0) & (tr.t <= settings.cl_horizon + 1e-9)
    rms = _rms(w[-n:])
    t_end, per_period = period_rms(tr, crank_period(settings, tr.omega_1))
    off = np.flatnonzero(np.abs(per_period / rms - 1.0) > SETTLE_BAND)
    settled = (t_end[off[-1]] if off.size else 0.0) - tr.switch_on
    return SteadyState(rms=rms, rms_before=_rms(w[-2 * n:-n]), peak=float(np.max(np.abs(w[-n:]))),
                       rms_first=_rms(w[first]), settled_after=max(float(settled), 0.0),
                       periods=settings.cl_steady_periods, horizon=float(tr.t[-1]),
                       saturation=float(np.mean(tr.saturated[-n:])))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def periodic_floor(settings: Settings) -> dict | None:
    """The best steady RMS any controller reaches under the real limits at cl_omega_ref
    (``baselines.optimum.periodic_optimum``); None where that module is not installed."""
    try:
        from baselines.optimum import periodic_optimum
    except ImportError:
        return None
    return dict(periodic_optimum(settings.cl_omega_ref, env_kwargs(settings, False)))


def rollout(name: str, settings: Settings, seed: int = 0, horizon: float | None = None) -> Trace:
    """One episode of run ``name`` (a key of RUNS or STEADY_RUNS) for ``horizon`` s
    (default ``settings.cl_horizon``), reset with ``seed`` (it draws the initial crank
    angle and the initial deflection), through the evaluation protocol's
    :func:`slidercrank_env.evaluation.rollout`.

    The controllers start after ``settings.cl_switch_on`` s, the rod vibrating by then:
    feedback linearization through its own ``switch_on`` option (open-loop holding torque
    before, its desired path anchored at the episode start); the sliding-mode laws are
    first called at the switch-on time (zero voltage before, a fresh controller memory
    then), so their reaching phase starts from the open-loop vibration."""
    import baselines
    from slidercrank_env.evaluation import rollout as protocol_rollout

    env_id, baseline, ideal, options = {**RUNS, **STEADY_RUNS}[name]
    kw = env_kwargs(settings, ideal)
    switch_on = settings.cl_switch_on if baseline != "open-loop" else 0.0
    if baseline == "fl":
        options = {"switch_on": switch_on, **options}
    ctrl = baselines.make(baseline, env_id, kw, **options)
    options = {**options, **{k: float(getattr(ctrl, k)) for k in GAINS if hasattr(ctrl, k)}}
    probe = gym.make(env_id, **kw)
    dt = float(probe.unwrapped.dt)
    probe.close()
    steps = int(round((settings.cl_horizon if horizon is None else horizon) / dt))
    env = _KeepResetInfo(gym.make(env_id, max_episode_steps=steps, **kw))
    policy = _SwitchedOn(ctrl, 0.0 if baseline == "fl" else switch_on, dt)
    try:
        traj = protocol_rollout(policy, env, int(seed))
        return _trace(name, env, kw, traj, policy, ctrl, switch_on, options)
    finally:
        env.close()


class _KeepResetInfo(gym.Wrapper):
    """The env, keeping the info of its last reset (the protocol's Trajectory starts after
    the first step; the traces start at the reset state, where the desired path is anchored)."""

    reset_info: dict = {}

    def reset(self, **kwargs):
        obs, self.reset_info = self.env.reset(**kwargs)
        return obs, self.reset_info


class _SwitchedOn:
    """A policy that plays zero until ``late`` s, then ``ctrl`` from a fresh memory; it
    records, per step, the controller's unclipped demand, its own clipping and, for
    sliding mode, the reached-the-surface flag (nan / False while off)."""

    def __init__(self, ctrl, late: float, dt: float):
        self.ctrl, self.late, self.dt = ctrl, late, dt
        self._reset()

    def _reset(self):
        self.steps, self.started = 0, False
        self.demand, self.clipped, self.reached = [], [], []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if episode_start is not None and np.any(episode_start):
            self._reset()
        t = self.steps * self.dt
        self.steps += 1
        if t < self.late - 1e-9:
            self.demand.append(np.full(2, np.nan))
            self.clipped.append(False)
            self.reached.append(False)
            return np.zeros_like(self.ctrl.env_info.action_low, dtype=np.float32), state
        first = not self.started
        self.started = True
        action, state = self.ctrl.predict(observation, None if first else state,
                                          episode_start=np.array([first]), deterministic=deterministic)
        self.demand.append(np.asarray(self.ctrl.last_demand, dtype=np.float64).reshape(-1)[:2])
        self.clipped.append(bool(np.any(self.ctrl.last_saturated)))
        self.reached.append("reached" in self.ctrl.state_names and bool(self.ctrl.slot(state, "reached")))
        return action, state


def _prepend(head, values) -> np.ndarray:
    """``values`` (one row per step) with ``head`` (the reset sample) in front."""
    return np.concatenate([np.asarray(head, dtype=np.float64)[None, ...], np.asarray(values, dtype=np.float64)])


def _trace(name, env, kw, traj, policy: _SwitchedOn, ctrl, switch_on, options) -> Trace:
    """The Trace: the reset state, then the protocol trajectory (one row per step)."""
    first, u = env.reset_info, env.unwrapped
    q = _prepend(np.reshape(first["q"], -1), traj.q)
    q_dot = _prepend(np.reshape(first["q_dot"], -1), traj.q_dot)
    lam = getattr(ctrl, "lam", None)
    surface = q_dot[:, 0] + lam * q[:, 0] if lam is not None else np.full(q.shape[0], np.nan)
    return Trace(name=name, env_id=env.spec.id if env.spec else "", env_kwargs=dict(kw), dt=float(u.dt),
                 omega_ref=float(np.asarray(u.omega_ref_rad_s).reshape(-1)[0]), omega_1=float(u.params.omega_1),
                 t=_prepend(first["t"], traj.t), theta=_prepend(first["theta"], traj.theta),
                 theta_dot=_prepend(first["theta_dot"], traj.theta_dot), q=q, q_dot=q_dot,
                 w_mid=_prepend(first["w_mid"], traj.w_mid), torque=_prepend(np.nan, traj.torque),
                 voltage=_prepend(np.nan, traj.voltage),
                 saturated=np.r_[False, traj.saturated | np.asarray(policy.clipped, dtype=bool)],
                 demand=_prepend(np.full(2, np.nan), policy.demand), surface=surface,
                 reached=np.r_[False, np.asarray(policy.reached, dtype=bool)], terminated=traj.terminated,
                 seed=traj.seed, switch_on=switch_on, options=dict(options))


def compute(settings: Settings, progress=None) -> ClosedLoopResult:
    """Every run of RUNS. The paper gives no initial state; each task uses the first seed
    of SEEDS whose open-loop episode stays within the env's failure bound (|w(l/2)| <= l/10,
    the end of small-deflection theory) for the whole horizon, so that the comparison is
    not cut short by the uncontrolled second before switch-on."""
    traces, seeds = {}, {}
    for open_name in ("open_v0", "open_cs"):
        env_id = RUNS[open_name][0]
        for seed in SEEDS:
            traces[open_name] = rollout(open_name, settings, seed)
            if not traces[open_name].terminated:
                break
        seeds[env_id] = traces[open_name].seed
        if progress is not None:
            progress.update(1)
    for name, (env_id, *_rest) in RUNS.items():
        if name not in traces:
            traces[name] = rollout(name, settings, seeds[env_id])
            if progress is not None:
                progress.update(1)
    steady = {}
    for name, (env_id, *_rest) in STEADY_RUNS.items():
        traces[name] = rollout(name, settings, seeds[env_id], steady_horizon(settings))
        steady[name] = steady_state(traces[name], settings)
        if progress is not None:
            progress.update(1)
    optimum = periodic_floor(settings)
    if progress is not None:
        progress.update(1)
    return ClosedLoopResult(settings, traces, seeds, steady, optimum)


def n_tasks() -> int:
    """Progress ticks of :func:`compute`."""
    return len(RUNS) + len(STEADY_RUNS) + 1


# ----- measures -------------------------------------------------------------------
def crank_error(tr: Trace) -> np.ndarray:
    """theta - theta_des, theta_des = theta(0) + omega_ref t, wrapped to [-pi, pi) [rad]."""
    e = tr.theta - tr.theta[0] - tr.omega_ref * tr.t
    return np.mod(e + math.pi, 2 * math.pi) - math.pi


def critically_damped(tr: Trace) -> tuple[np.ndarray, np.ndarray]:
    """The crank error the paper's gains prescribe after switch-on, from the error and
    its rate at switch-on: e'' + k1 e' + k2 e = 0 (critical: k1 = 2 sqrt(k2)); returns
    (mask of t >= switch_on, prediction there)."""
    on = tr.t >= tr.switch_on - 1e-9
    i0 = int(np.argmax(on))
    e = crank_error(tr)
    e0, de0 = e[i0], tr.theta_dot[i0] - tr.omega_ref
    k1, k2 = tr.options["k1"], tr.options["k2"]
    wn = math.sqrt(k2)
    if abs(k1 - 2 * wn) > 1e-12:
        raise ValueError("k1, k2: the closed form here is for critical damping (k1 = 2 sqrt(k2))")
    tau = tr.t[on] - tr.t[i0]
    return on, (e0 + (de0 + wn * e0) * tau) * np.exp(-wn * tau)


def max_abs(x: np.ndarray, mask: np.ndarray) -> float:
    return float(np.nanmax(np.abs(x[mask]))) if mask.any() else math.nan


def vibration_ratio(tr: Trace, ref: Trace) -> float:
    """max|w(l/2)| over the final second of ``tr`` over that of the open-loop ``ref``."""
    return max_abs(tr.w_mid, tr.final) / max_abs(ref.w_mid, ref.final)


def saturation_fraction(tr: Trace, after: float = 0.0) -> float:
    sel = tr.t[1:] > after + 1e-9
    return float(np.mean(tr.saturated[1:][sel])) if sel.any() else math.nan


def chatter(tr: Trace) -> dict:
    """Chattering measures after the surface is first reached: the fraction of steps at
    which s changes sign, the fraction at which the voltage increment reverses (a smooth
    control reverses only at its extrema, a chattering one nearly every step), the median
    step-to-step voltage jump [V] and the largest |s| over the final second."""
    k = int(np.argmax(tr.reached)) if tr.reached.any() else len(tr.t) - 1
    s = tr.surface[k:]
    dv = np.diff(tr.voltage[k:])
    flips = float(np.mean(np.sign(s[1:]) != np.sign(s[:-1]))) if s.size > 1 else math.nan
    reversals = float(np.mean(dv[1:] * dv[:-1] < 0)) if dv.size > 1 else math.nan
    return {"reach_time": float(tr.t[k]), "flips": flips, "reversals": reversals,
            "jump": float(np.median(np.abs(dv))) if dv.size else math.nan,
            "s_final": max_abs(tr.surface, tr.final)}


def failure_time(tr: Trace) -> float:
    """Time the episode ended early (the env's failure bound), nan when it ran to the end."""
    return float(tr.t[-1]) if tr.terminated else math.nan


# ----- figures --------------------------------------------------------------------
def _theta_plane(ax, tr: Trace, **kw):
    x = np.mod(tr.theta, 2 * math.pi)
    breaks = np.nonzero(np.abs(np.diff(x)) > math.pi)[0] + 1
    ax.plot(np.insert(x, breaks, np.nan), np.insert(tr.theta_dot, breaks, np.nan), **kw)
    ax.set_xlabel("crank angle θ mod 2π [rad]")
    ax.set_ylabel("crank speed θ̇ [rad/s]")


def _fl_figure(res: ClosedLoopResult, out: Path, name: str, stem: str, title: str) -> str:
    import matplotlib.pyplot as plt

    tr, ref = res.traces[name], res.traces["open_v0"]
    fig, ax = plt.subplots(3, 3, figsize=(14, 10.5))
    on = dict(color="0.5", ls=":", lw=1)
    ax[0, 0].plot(tr.t, tr.theta, label="θ")
    ax[0, 0].plot(tr.t, tr.theta[0] + tr.omega_ref * tr.t, "k--", lw=0.8, label="θ_des = θ₀ + ω_ref t")
    ax[0, 0].set_ylabel("(a) crank angle θ [rad]")
    ax[0, 1].plot(tr.t, tr.theta_dot, label="θ̇")
    ax[0, 1].axhline(tr.omega_ref, color="k", ls="--", lw=0.8, label="ω_ref")
    ax[0, 1].set_ylabel("(b) crank speed θ̇ [rad/s]")
    ax[0, 2].plot(ref.t, 1e3 * ref.w_mid, color="0.6", lw=0.8, label="open loop")
    ax[0, 2].plot(tr.t, 1e3 * tr.w_mid, label="feedback linearization")
    ax[0, 2].set_ylabel("(c) mid-span deflection w(l/2) [mm]")
    ax[1, 0].plot(tr.t, 1e3 * tr.q_dot[:, 0])
    ax[1, 0].set_ylabel("(d) q̇₁ [mm/s]")
    _theta_plane(ax[1, 1], tr, lw=0.8)
    ax[1, 1].set_title("(e) phase plane of θ", fontsize=10)
    ax[1, 2].plot(1e3 * tr.q[:, 0], 1e3 * tr.q_dot[:, 0], lw=0.8)
    ax[1, 2].set_xlabel("q₁ [mm]")
    ax[1, 2].set_ylabel("q̇₁ [mm/s]")
    ax[1, 2].set_title("(f) phase plane of q₁", fontsize=10)
    mask, pred = critically_damped(tr)
    ax[2, 0].plot(tr.t, crank_error(tr), label="θ − θ_des")
    ax[2, 0].plot(tr.t[mask], pred, "k--", lw=0.8,
                  label=f"critically damped, ω_n = {math.sqrt(tr.options['k2']):g} rad/s")
    ax[2, 0].set_ylabel("crank error [rad]")
    ax[2, 1].plot(tr.t, tr.demand[:, 0], color="0.6", lw=0.8, label="demanded")
    ax[2, 1].plot(tr.t, tr.torque, lw=0.8, label="applied")
    ax[2, 1].set_ylabel("motor torque τ [N m]")
    ax[2, 2].plot(tr.t, 1e-3 * tr.demand[:, 1], color="0.6", lw=0.8, label="demanded")
    ax[2, 2].plot(tr.t, 1e-3 * tr.voltage, lw=0.8, label="applied")
    ax[2, 2].set_ylabel("piezo voltage V [kV]")
    for a in ax.flat:
        a.grid(alpha=0.3)
        if a not in (ax[1, 1], ax[1, 2]):
            a.set_xlabel("time t [s]")
            a.axvline(tr.switch_on, **on)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.suptitle(f"{title} (controller on at {tr.switch_on:g} s, ω_ref = {res.settings.cl_omega_ref} ω₁, "
                 f"saturated {saturation_fraction(tr, tr.switch_on):.0%} of the steps after switch-on)",
                 fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, stem)


def _fig11(res: ClosedLoopResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    tr = res.traces["smc_sign"]
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(14, 4.3))
    k = int(np.argmax(tr.reached)) if tr.reached.any() else 0
    a.plot(1e3 * tr.q[:, 0], 1e3 * tr.q_dot[:, 0], lw=0.6)
    a.set_xlabel("q₁ [mm]")
    a.set_ylabel("q̇₁ [mm/s]")
    a.set_title("(a) phase plane of q₁, sign(s) switching", fontsize=10)
    zoom = a.inset_axes([0.62, 0.06, 0.36, 0.36])
    zoom.plot(1e6 * tr.q[k:, 0], 1e3 * tr.q_dot[k:, 0], lw=0.4, color="tab:red")
    zoom.set_title("after reaching: q₁ [µm], q̇₁ [mm/s]", fontsize=7)
    zoom.tick_params(labelsize=6)
    b.plot(tr.t, 1e3 * tr.surface, lw=0.6)
    b.set_ylabel("sliding variable s = q̇₁ + λ q₁ [mm/s]")
    b.set_title("(b) s chatters around 0", fontsize=10)
    zoom = b.inset_axes([0.45, 0.62, 0.52, 0.33])
    win = (tr.t >= tr.t[k] + 1.0) & (tr.t <= tr.t[k] + 1.3)
    zoom.plot(tr.t[win], 1e3 * tr.surface[win], ".-", lw=0.5, ms=2, color="tab:red")
    zoom.set_title("0.3 s after reaching: s [mm/s] against t [s]", fontsize=7)
    zoom.tick_params(labelsize=6)
    c.plot(tr.t, tr.voltage, lw=0.4)
    c.set_ylabel("piezo voltage V [V]")
    ch = chatter(tr)
    c.set_title(f"(c) voltage: median jump {ch['jump']:.0f} V per step", fontsize=10)
    for x in (b, c):
        x.set_xlabel("time t [s]")
    for x in (a, b, c):
        x.grid(alpha=0.3)
    fig.suptitle(f"Fig. 11: sliding mode with sign switching, ω = {res.settings.cl_omega_ref} ω₁, "
                 "ideal actuators", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig11_sliding_mode_chattering")


def _fig12(res: ClosedLoopResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 7.5))
    runs = (("open_cs", "open loop", dict(color="0.6")), ("smc_sign", "sign(s)", {}),
            ("smc_eq", "equivalent control (Filippov)", {}), ("smc_bl", "boundary layer", {}),
            ("smc_eq_limits", "equivalent, real limits (1000 V)", dict(ls="--")))
    for name, label, kw in runs:
        tr = res.traces[name]
        ax[0, 0].plot(tr.t, 1e3 * tr.q[:, 0], lw=0.8, label=label, **kw)
        ax[0, 1].plot(tr.t, 1e3 * tr.q_dot[:, 0], lw=0.8, label=label, **kw)
        if name != "open_cs":
            ax[1, 0].plot(tr.t, tr.voltage, lw=0.6, label=label, **kw)
            ax[1, 1].semilogy(tr.t, np.abs(tr.w_mid) * 1e3 + 1e-9, lw=0.6, label=label, **kw)
    ax[0, 0].set_ylabel("(a) q₁ [mm]")
    ax[0, 1].set_ylabel("(b) q̇₁ [mm/s]")
    ax[1, 0].set_ylabel("piezo voltage V [V]")
    ax[1, 1].set_ylabel("|w(l/2)| [mm] (log)")
    for a in ax.flat:
        a.set_xlabel("time t [s]")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(f"Fig. 12: sliding mode at ω = {res.settings.cl_omega_ref} ω₁ (λ = 3, η = 0.5), ideal "
                 "actuators unless stated", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig12_sliding_mode_equivalent")


def _fig13(res: ClosedLoopResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, label in (("smc_sign", "sign(s)"), ("smc_eq", "equivalent control")):
        tr = res.traces[name]
        a.plot(1e3 * tr.q[:, 0], 1e3 * tr.q_dot[:, 0], lw=0.8, label=label)
        k = int(np.argmax(tr.reached)) if tr.reached.any() else 0
        b.plot(1e3 * tr.q[k:, 0], 1e3 * tr.q_dot[k:, 0], lw=0.8, label=f"{label}, after reaching")
    for x in (a, b):
        x.set_xlabel("q₁ [mm]")
        x.set_ylabel("q̇₁ [mm/s]")
        x.grid(alpha=0.3)
        x.legend(fontsize=8)
    lam = res.traces["smc_eq"].options["lam"]
    qq = np.linspace(*b.get_xlim(), 10)
    b.plot(qq, -lam * qq, "k:", lw=0.8, label="surface s = 0")
    b.legend(fontsize=8)
    a.set_title("(a) phase plane of q₁", fontsize=10)
    b.set_title("(b) on the surface: chattering gone with the equivalent control", fontsize=10)
    fig.suptitle("Fig. 13: phase plane of q₁ with the equivalent control (chatter eliminated)", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig13_sliding_mode_phase")


def _optimum_detail(optimum: dict) -> str:
    """What the optimum's own dict says about it (where it says it)."""
    parts = []
    if "saturation" in optimum:
        parts.append(f"at the bound {float(optimum['saturation']):.0%} of the time")
    if "open_loop_rms_w_mm" in optimum:
        parts.append(f"its open-loop orbit {float(optimum['open_loop_rms_w_mm']):.3g} mm")
    return f" ({'; '.join(parts)})" if parts else ""


def period_rms(tr: Trace, period: float) -> tuple[np.ndarray, np.ndarray]:
    """(end time [s], RMS |w(l/2)| [m]) over each whole crank period of ``tr``."""
    edges = np.round(np.arange(0.0, tr.t[-1] + 1e-9, period) / tr.dt).astype(int) + 1
    ends = edges[1:][edges[1:] <= tr.t.size]
    starts = edges[:-1][:ends.size]
    return tr.t[ends - 1], np.array([_rms(tr.w_mid[i:j]) for i, j in zip(starts, ends)])


def _fig12b(res: ClosedLoopResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.8))
    names = (("open_steady", "open loop", dict(color="0.5")),
             *((n, f"{label}, 1000 V", {}) for n, label in STEADY_LABELS.items()))
    for name, label, kw in names:
        tr, st = res.traces[name], res.steady[name]
        period = crank_period(res.settings, tr.omega_1)
        t_end, rms = period_rms(tr, period)
        line, = a.plot(t_end, 1e3 * rms, "o-", ms=2.5, lw=0.8, label=label, **kw)
        last = tr.t >= tr.t[-1] - st.periods * period
        b.plot(tr.t[last], 1e3 * tr.w_mid[last], lw=0.8, color=line.get_color(), label=f"{label}: RMS {_mm(st.rms)}")
        b.axhline(1e3 * st.rms, color=line.get_color(), ls=":", lw=0.8)
    if res.optimum is not None:
        best = float(res.optimum["rms_w_mm"])
        for x in (a, b):
            x.axhline(best, color="k", ls="--", lw=1, label=f"periodic optimum |V| ≤ 1000 V: RMS {best:.3g} mm")
    a.axvline(res.settings.cl_horizon, color="k", ls=":", lw=0.8)
    a.set_ylabel("RMS w(l/2) over each crank period [mm]")
    a.set_title(f"(a) settling (dotted: the {res.settings.cl_horizon:g} s episodes of Figs. 10-13)", fontsize=10)
    b.set_ylabel("mid-span deflection w(l/2) [mm]")
    b.set_title("(b) the last crank periods: periodic steady state (dotted: RMS)", fontsize=10)
    for x in (a, b):
        x.set_xlabel("time t [s]")
        x.grid(alpha=0.3)
    a.legend(fontsize=7)
    b.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    fig.suptitle(f"Real limits at steady state: SliderCrankConstantSpeed-v0, ω = {res.settings.cl_omega_ref} ω₁",
                 fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig12b_real_limits_steady_state")


def figures(res: ClosedLoopResult, out: Path) -> list[str]:
    return [
        _fl_figure(res, out, "fl_ideal", "fig10_feedback_linearization",
                   "Fig. 10: feedback linearization, ideal actuators (as in the paper)"),
        _fl_figure(res, out, "fl_limits", "fig10b_feedback_linearization_limits",
                   "Fig. 10 with the real limits (1 N m, 1000 V)"),
        _fig11(res, out), _fig12(res, out), _fig12b(res, out), _fig13(res, out),
    ]


# ----- claims ---------------------------------------------------------------------
def _mm(x: float) -> str:
    return f"{1e3 * x:.3g} mm"


def claim_fl_critical_damping(res: ClosedLoopResult) -> ClaimCheck:
    tr = res.traces["fl_ideal"]
    mask, pred = critically_damped(tr)
    e = crank_error(tr)[mask]
    scale = max(np.max(np.abs(pred)), 1e-12)
    dev = float(np.max(np.abs(e - pred)) / scale)
    k1, k2 = tr.options["k1"], tr.options["k2"]
    wn = math.sqrt(k2)
    return ClaimCheck(
        "§4.1: k₁ = 4 = 2ξω_n, k₂ = 4 = ω_n² give a critically damped (crank-error) response.",
        f"With k₁ = {k1:g}, k₂ = {k2:g}: ξ = k₁/(2√k₂) = {k1 / (2 * wn):g}, ω_n = {wn:g} rad/s. With ideal "
        f"actuators the crank error after switch-on follows e(t) = (e₀ + (ė₀ + ω_n e₀)t)e^(−ω_n t) to within "
        f"{dev:.1e} of its peak (|e₀| = {abs(pred[0]):.3g} rad at switch-on).",
        dev < 0.05, "fig10_feedback_linearization.png")


def claim_fl_suppresses(res: ClosedLoopResult) -> ClaimCheck:
    tr, ref = res.traces["fl_ideal"], res.traces["open_v0"]
    before = max_abs(tr.w_mid, tr.t <= tr.switch_on)
    after = max_abs(tr.w_mid, tr.final)
    ratio = vibration_ratio(tr, ref)
    return ClaimCheck(
        "§4.1 (Fig. 10): the feedback-linearization controller suppresses the rod's vibration efficiently.",
        f"Ideal actuators: max|w(l/2)| {_mm(before)} before switch-on, {_mm(after)} over the last second "
        f"({ratio:.1e} × the open loop's {_mm(max_abs(ref.w_mid, ref.final))}); peak demanded voltage "
        f"{np.nanmax(np.abs(tr.demand[:, 1])):.3g} V, peak torque {np.nanmax(np.abs(tr.demand[:, 0])):.3g} N m.",
        ratio < 0.1, "fig10_feedback_linearization.png")


def claim_fl_tracks(res: ClosedLoopResult) -> ClaimCheck:
    tr = res.traces["fl_ideal"]
    on = tr.t >= tr.switch_on - 1e-9
    e, de = crank_error(tr), tr.theta_dot - tr.omega_ref
    e_end, de_end = max_abs(e, tr.final), max_abs(de, tr.final)
    e_peak, de_peak = max_abs(e, on), max_abs(de, on)
    holds = bool(e_end <= TRACK_TOL * e_peak and de_end <= TRACK_TOL * de_peak)
    return ClaimCheck(
        "§4.1 (Fig. 10): the crank angle and angular velocity track the desired path; the phase plane of θ "
        "confirms the periodic desired path.",
        f"After switch-on the errors decay (ω_n = 2 rad/s): over the last second |θ − θ_des| ≤ {e_end:.2e} rad "
        f"(peak {e_peak:.3g} rad after switch-on) and |θ̇ − ω_ref| ≤ {de_end:.3g} rad/s (peak {de_peak:.3g}, "
        f"ω_ref = {tr.omega_ref:.3g} rad/s): the θ phase plane closes on the line θ̇ = ω_ref. (The 'desired "
        "sinusoidal path' is θ_des = θ₀ + ω_ref t, a ramp; only cos θ and sin θ are sinusoidal.)",
        holds, "fig10_feedback_linearization.png")


def claim_smc_chatters(res: ClosedLoopResult) -> ClaimCheck:
    tr = res.traces["smc_sign"]
    ch = chatter(tr)
    return ClaimCheck(
        "§4.2 (Fig. 11): with the discontinuous law (Eq. 23) the switching is not instantaneous and chattering "
        "occurs: high control activity, harmful to the piezo actuators.",
        f"Sampled at {tr.dt * 1e3:g} ms, after reaching the surface (at {ch['reach_time']:.2f} s) s changes sign "
        f"at {ch['flips']:.0%} of the steps and the voltage reverses direction at {ch['reversals']:.0%} of them, "
        f"jumping by a median {ch['jump']:.0f} V per step (2η/|b|): a swing larger than the 1000 V limit.",
        bool(ch["flips"] > 0.3 and ch["reversals"] > 0.5), "fig11_sliding_mode_chattering.png")


def claim_smc_equivalent(res: ClosedLoopResult) -> ClaimCheck:
    sign, eq = chatter(res.traces["smc_sign"]), chatter(res.traces["smc_eq"])
    return ClaimCheck(
        "§4.2 (Figs. 12-13): applying the equivalent (Filippov) control once on the surface eliminates the "
        "chattering.",
        f"After reaching, s changes sign at {eq['flips']:.0%} of the steps (sign law: {sign['flips']:.0%}) and the "
        f"voltage reverses at {eq['reversals']:.0%} (sign law: {sign['reversals']:.0%}); median jump "
        f"{eq['jump']:.3g} V vs {sign['jump']:.0f} V; |s| ≤ {eq['s_final']:.1e} m/s over the last second.",
        bool(eq["flips"] < 0.1 and eq["reversals"] < 0.1 and sign["reversals"] > 0.5),
        "fig13_sliding_mode_phase.png")


def claim_smc_reaches(res: ClosedLoopResult) -> ClaimCheck:
    tr = res.traces["smc_eq"]
    ch = chatter(tr)
    i_on = int(np.argmax(tr.t >= tr.switch_on - 1e-9))
    s0 = abs(tr.surface[i_on])
    eta = tr.options["eta"]
    bound = s0 / eta
    return ClaimCheck(
        "§4.2: the trajectories approach the sliding surface s = q̇₁ + λq₁ = 0 and stay on it; on it q₁ → 0.",
        f"Switched on at {tr.switch_on:g} s with |s| = {s0:.3g} m/s, the surface is reached at "
        f"{ch['reach_time']:.2f} s (reaching-law bound |s₀|/η = {bound:.2f} s after switch-on); afterwards "
        f"|s| ≤ {ch['s_final']:.1e} m/s and q₁ decays like e^(−λt): max|q₁| over the last second "
        f"{_mm(max_abs(tr.q[:, 0], tr.final))}.",
        bool(tr.reached.any() and ch["reach_time"] <= tr.switch_on + bound + 2 * tr.dt and ch["s_final"] < 1e-3),
        "fig12_sliding_mode_equivalent.png")


def claim_smc_suppresses(res: ClosedLoopResult) -> ClaimCheck:
    ref = res.traces["open_cs"]
    ratios = {n: vibration_ratio(res.traces[n], ref) for n in ("smc_sign", "smc_eq", "smc_bl")}
    return ClaimCheck(
        "§4.2 / abstract: the sliding-mode controller suppresses the vibrations of the very flexible rod.",
        "Ideal actuators, max|w(l/2)| over the last second relative to the open loop's "
        f"{_mm(max_abs(ref.w_mid, ref.final))}: " + ", ".join(f"{n}: {r:.1e}" for n, r in ratios.items()) + ".",
        bool(max(ratios.values()) < 0.1), "fig12_sliding_mode_equivalent.png")


def claim_both_suppress(res: ClosedLoopResult) -> ClaimCheck:
    fl = vibration_ratio(res.traces["fl_ideal"], res.traces["open_v0"])
    smc = vibration_ratio(res.traces["smc_eq"], res.traces["open_cs"])
    return ClaimCheck(
        "Abstract and §5: both controllers successfully suppress the vibrations of the elastic linkage.",
        f"With the paper's ideal actuators: residual/open-loop vibration {fl:.1e} (feedback linearization) and "
        f"{smc:.1e} (sliding mode, equivalent control). With the real limits see 'Beyond the paper'.",
        bool(fl < 0.1 and smc < 0.1), "fig10_feedback_linearization.png")


def _limits_text(tr: Trace, ref: Trace, after: float) -> str:
    fail = failure_time(tr)
    end = (f"the rod passes the env's failure bound |w(l/2)| > l/10 at t = {fail:.2f} s"
           if np.isfinite(fail) else f"residual vibration {vibration_ratio(tr, ref):.2f} × the open loop")
    return (f"saturated at {saturation_fraction(tr, after):.0%} of the steps after switch-on (peak demand "
            f"{np.nanmax(np.abs(tr.demand[:, 1])):.3g} V); {end}")


STEADY_LABELS = {"fl_steady": "feedback linearization", "smc_eq_steady": "sliding mode (equivalent control)"}


def _steady_ratio(res: ClosedLoopResult, name: str) -> float:
    return res.steady[name].rms / res.steady["open_steady"].rms


def _steady_protocol(res: ClosedLoopResult) -> str:
    s, st = res.settings, res.steady["open_steady"]
    change = max(v.change for v in res.steady.values())
    return (f"RMS w(l/2) over the last {st.periods} crank periods of {st.horizon:.0f} s episodes "
            f"({s.cl_steady_decays:g} rod decay times 1/(ζω₁), ζ = 0.02, then the windows), which differs by at "
            f"most {change:.0e} (relative) from the {st.periods} periods before; 'settled': every later crank "
            f"period's RMS within {SETTLE_BAND:.0%} of it")


def fact_real_limits(res: ClosedLoopResult) -> ClaimCheck:
    fl, ref = res.traces["fl_limits"], res.traces["open_v0"]
    rows = ", ".join(f"{label} {_mm(res.steady[n].rms)} ({_steady_ratio(res, n):.2f} × the open loop, saturated "
                     f"at {res.steady[n].saturation:.0%} of the steps, peak demand "
                     f"{np.nanmax(np.abs(res.traces[n].demand[:, 1])):.3g} V, settled {res.steady[n].settled_after:.1f} s "
                     f"after switch-on; RMS over the first {res.settings.cl_horizon:g} s, which hold the open-loop "
                     f"second and the transient: {_mm(res.steady[n].rms_first)})"
                     for n, label in STEADY_LABELS.items())
    ok = not fl.terminated and all(_steady_ratio(res, n) < 0.5 for n in STEADY_LABELS)
    return ClaimCheck(
        "Not in the paper: with the real actuator limits (1 N m, 1000 V) the paper's laws still suppress the "
        "vibration (steady residual RMS < 1/2 of the open loop's).",
        f"SliderCrank-v0, feedback linearization: {_limits_text(fl, ref, fl.switch_on)}. "
        f"SliderCrankConstantSpeed-v0 at Ω = {res.settings.cl_omega_ref}, periodic steady state "
        f"({_steady_protocol(res)}): open loop {_mm(res.steady['open_steady'].rms)}, {rows}. Both laws spend their "
        "authority cancelling the inertial forcing, which needs kilovolts at this speed; clipped to 1000 V "
        "the voltage saturates most of the time and removes only a fraction of the vibration.",
        bool(ok), "fig12b_real_limits_steady_state.png")


def fact_near_optimum(res: ClosedLoopResult) -> ClaimCheck | None:
    """None where the periodic optimum is not available (the row is then not reported)."""
    if res.optimum is None:
        return None
    best = 1e-3 * float(res.optimum["rms_w_mm"])
    gaps = {n: res.steady[n].rms / best - 1.0 for n in STEADY_LABELS}
    listing = ", ".join(f"{label} {_mm(res.steady[n].rms)} (+{gaps[n]:.0%})" for n, label in STEADY_LABELS.items())
    return ClaimCheck(
        f"Not in the paper: clipped to ±1000 V the paper's laws come close to the best any controller can do "
        f"(steady RMS within {NEAR_OPTIMUM:.0%} of the periodic optimum under |V| ≤ 1000 V).",
        f"At Ω = {res.settings.cl_omega_ref} the lowest steady RMS w(l/2) any voltage history |V| ≤ 1000 V can "
        f"reach (`baselines.optimum.periodic_optimum`) is {_mm(best)}{_optimum_detail(res.optimum)}, against "
        f"the open loop's {_mm(res.steady['open_steady'].rms)}; at the periodic steady state: {listing} above "
        "it. The optimum plans the voltage over the whole period with the model known (an oracle, not a "
        "feedback law): the floor, not a controller to deploy.",
        bool(all(g <= NEAR_OPTIMUM for g in gaps.values())), "fig12b_real_limits_steady_state.png")


SECTION_4 = (claim_fl_critical_damping, claim_fl_suppresses, claim_fl_tracks, claim_smc_chatters,
             claim_smc_equivalent, claim_smc_reaches, claim_smc_suppresses)
SECTION_5 = (claim_both_suppress,)
BEYOND = (fact_real_limits, fact_near_optimum)
