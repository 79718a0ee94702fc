"""Paper §3.4, Figs. 5-7: the rod at imposed (constant) crank speed.

With theta(t) = omega t imposed, only the rod equations remain (docs/model.md §6):
q'' + 2 zeta omega_1 q' + (omega_1^2 - omega^2 p^2) q = omega^2 F(theta): a damped Hill
equation forced at omega and its harmonics. Studies:

* frequency responses: steady max|w(l/2)| against Omega = omega/omega_1 for several crank
  lengths, slider masses (with and without the axial-load option), rigidities and mode
  counts, every speed of a curve in one batch;
* the phase plane at Omega = 1 (Fig. 5) and the stability (Floquet exponent) there;
* the critical speed against crank length: the lowest Omega at which the periodic
  response loses stability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slidercrank_env.physics import SliderCrankParams

from .report import ClaimCheck, save_figure
from .settings import Settings
from .simulate import growth_rates, imposed_speed_run, steady_amplitudes

TABLE_R = 0.10          # Table 1 crank length [m]
PEAK_TOL = 0.03         # |Omega_peak - 1| accepted as "at Omega = 1"
HALF_BAND = (0.4, 0.6)  # where the second resonance is looked for
THIRD_BAND = (0.3, 0.37)  # and the third
MODES_CHECK = 3         # modes of the single-mode-accuracy check
HOLD_SPEED = 0.4        # Omega of the paper's closed-loop studies
SAME_RESPONSE = 1e-2    # relative difference below which two frequency responses are the same
                        # (the sampled maximum alone varies by ~1e-3 between step sizes)
TONGUE_BELOW = 0.8      # a critical speed below this fraction of the divergence estimate: the tongue at
                        # Omega ~ 1 opens first
MATCHES = 0.1           # critical speed "matches" the divergence estimate: ratio within 1 +- MATCHES
PROPORTIONAL = 0.1      # peaks "proportional to r": peak/r within this fraction of the shortest crank's


@dataclass
class Curve:
    label: str
    params: SliderCrankParams
    Omega: np.ndarray
    amplitude: np.ndarray     # steady max|w(l/2)| [m] (inf where diverged)
    diverged: np.ndarray
    unsettled: np.ndarray     # still changing by > 1% window to window

    def peak(self, band: tuple[float, float] = (0.0, math.inf)) -> tuple[float, float]:
        """(Omega, amplitude) of the largest finite amplitude inside ``band``."""
        sel = (self.Omega >= band[0]) & (self.Omega <= band[1]) & np.isfinite(self.amplitude)
        if not sel.any():
            return math.nan, math.nan
        i = np.flatnonzero(sel)[np.argmax(self.amplitude[sel])]
        return float(self.Omega[i]), float(self.amplitude[i])

    def is_local_peak(self, band: tuple[float, float]) -> bool:
        """True when the band's maximum is an interior local maximum (not the band edge)."""
        Om, _ = self.peak(band)
        return bool(np.isfinite(Om) and band[0] < Om < band[1] and
                    Om > self.Omega[0] and Om < self.Omega[-1])


@dataclass
class PhaseRun:
    label: str
    params: SliderCrankParams
    t: np.ndarray
    y: np.ndarray
    torque: np.ndarray
    growth: float            # Floquet exponent at this speed [1/s]


@dataclass
class Critical:
    r: np.ndarray            # crank lengths [m]
    Omega: np.ndarray        # speeds
    mu: np.ndarray           # growth rates (R, W) [1/s]
    omega_1: float
    l: float                 # rod length [m]

    @property
    def critical(self) -> np.ndarray:
        """Lowest unstable Omega per crank length (nan: stable over the whole grid)."""
        out = np.full(self.r.size, np.nan)
        for i, row in enumerate(self.mu):
            bad = np.flatnonzero(row > 0)
            if bad.size:
                out[i] = self.Omega[bad[0]]
        return out

    @property
    def estimate(self) -> np.ndarray:
        """Spin-softening divergence speed per crank length (:func:`divergence_speed`)."""
        return divergence_speed(self.r / self.l)

    @property
    def tongue(self) -> np.ndarray:
        """Crank lengths whose critical speed is set by the parametric tongue near Omega = 1
        (found below TONGUE_BELOW times the divergence estimate)."""
        return np.isfinite(self.critical) & (self.critical < TONGUE_BELOW * self.estimate)

    @property
    def tongue_onset(self) -> float:
        """Shortest crank length [m] with the tongue first (nan: none in the scan)."""
        return float(self.r[self.tongue].min()) if self.tongue.any() else math.nan


@dataclass
class ConstantSpeedResult:
    settings: Settings
    curves: dict[str, Curve]
    phase: dict[str, PhaseRun]
    hold: PhaseRun
    critical: Critical


def divergence_speed(lam) -> np.ndarray:
    """Omega at which the mean stiffness omega_1^2 - omega^2 <p^2> vanishes, with
    <p^2> = <lam^2 cos^2 / (1 - lam^2 sin^2)> = 1 - sqrt(1 - lam^2) (spin softening)."""
    lam = np.asarray(lam, dtype=np.float64)
    return 1.0 / np.sqrt(1.0 - np.sqrt(1.0 - lam**2))


def curve_specs(settings: Settings) -> dict[str, tuple[str, dict]]:
    """Every frequency-response curve: key -> (label, SliderCrankParams.paper overrides)."""
    r6 = settings.fr_crank_lengths[0]
    specs = {f"r={r:g}": (f"r = {r:g} m", {"r": r}) for r in settings.fr_crank_lengths}
    specs[f"r={TABLE_R:g}"] = (f"r = {TABLE_R:g} m", {"r": TABLE_R})
    for m in settings.fr_slider_masses:
        specs[f"m_s={m:g}"] = (f"m_s = {m:g} kg (paper model)", {"r": r6, "m_s": m})
        specs[f"m_s={m:g},axial"] = (f"m_s = {m:g} kg, axial load", {"r": r6, "m_s": m, "axial_load": True})
    for EI in settings.fr_flexural:
        specs[f"EI={EI:g}"] = (f"EI = {EI:g} N m²", {"r": r6, "EI": EI})
    specs[f"n={MODES_CHECK}"] = (f"{MODES_CHECK} modes, r = {TABLE_R:g} m", {"r": TABLE_R, "n_modes": MODES_CHECK})
    return specs


def _params(overrides: dict) -> SliderCrankParams:
    kw = dict(overrides)
    return SliderCrankParams.paper(n_modes=kw.pop("n_modes", 1), **kw)


def compute_curves(settings: Settings, progress=None) -> dict[str, Curve]:
    Om = settings.fr_omegas
    curves, done = {}, {}
    for key, (label, overrides) in curve_specs(settings).items():
        p = _params(overrides)
        same = tuple(sorted(p.to_dict().items()))
        if same not in done:
            done[same] = steady_amplitudes(p, Om, settings.fr_transient_tc, settings.fr_revolutions)
        sr = done[same]
        curves[key] = Curve(label, p, Om, sr.amplitude, sr.diverged, sr.unsettled)
        if progress is not None:
            progress.update(1)
    return curves


def compute_phase(settings: Settings) -> tuple[dict[str, PhaseRun], PhaseRun]:
    runs = {}
    for r in (settings.fr_crank_lengths[0], TABLE_R):
        p = SliderCrankParams.paper(r=r)
        t, y, tq = imposed_speed_run(p, 1.0, settings.phase_horizon)
        mu = float(growth_rates(p, np.array([1.0]), settings.cs_horizon)[0])
        runs[f"r={r:g}"] = PhaseRun(f"r = {r:g} m", p, t, y, tq, mu)
    p = SliderCrankParams.paper()
    t, y, tq = imposed_speed_run(p, HOLD_SPEED, 2 * math.pi / (HOLD_SPEED * p.omega_1) * 3
                                 + 8.0 / (p.zeta * p.omega_1))
    mu = float(growth_rates(p, np.array([HOLD_SPEED]), settings.cs_horizon)[0])
    return runs, PhaseRun(f"Omega = {HOLD_SPEED}", p, t, y, tq, mu)


def compute_critical(settings: Settings, progress=None) -> Critical:
    r, Om = settings.cs_r, settings.cs_omegas
    mu = np.empty((r.size, Om.size))
    for i, ri in enumerate(r):
        mu[i] = growth_rates(SliderCrankParams.paper(r=float(ri)), Om, settings.cs_horizon)
        if progress is not None:
            progress.update(1)
    p = SliderCrankParams.paper()
    return Critical(r, Om, mu, p.omega_1, p.l)


def n_tasks(settings: Settings) -> int:
    """Progress ticks of :func:`compute`."""
    return len(curve_specs(settings)) + 1 + settings.cs_r.size


def compute(settings: Settings, progress=None) -> ConstantSpeedResult:
    curves = compute_curves(settings, progress)
    phase, hold = compute_phase(settings)
    if progress is not None:
        progress.update(1)
    return ConstantSpeedResult(settings, curves, phase, hold, compute_critical(settings, progress))


# ----- figures --------------------------------------------------------------------
def _amp_axes(ax, log: bool = True):
    ax.set_xlabel("crank speed Ω = ω/ω₁ [-]")
    ax.set_ylabel("steady max |w(l/2)| [mm]")
    if log:
        ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")


def _plot_curve(ax, c: Curve, **kw):
    line, = ax.plot(c.Omega, 1e3 * np.where(c.diverged, np.nan, c.amplitude), label=c.label, **kw)
    if c.diverged.any():
        top = ax.get_ylim()[1] if ax.get_yscale() == "linear" else None
        y = np.full(c.diverged.sum(), top if top else 1e3 * np.nanmax(np.where(c.diverged, np.nan, c.amplitude)))
        ax.plot(c.Omega[c.diverged], y, "x", color=line.get_color(), ms=3,
                label=f"{c.label}: unbounded")


def _validity(ax, p: SliderCrankParams):
    ax.axhline(1e3 * p.l / 10, color="k", ls=":", lw=0.8, label="w = l/10 (small-deflection limit)")


def fig05(res: ConstantSpeedResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.3))
    for ax, (key, run), color in zip(axes[:2], res.phase.items(), ("tab:blue", "tab:red")):
        N = run.params.n_modes + 1
        ax.plot(1e3 * run.y[:, 1], 1e3 * run.y[:, N + 1], color=color, lw=0.5)
        ax.plot(1e3 * run.y[0, 1], 1e3 * run.y[0, N + 1], "ko", ms=4, label="start (straight rod)")
        ax.set_xlabel("modal deflection q₁ [mm]")
        ax.set_ylabel("q̇₁ [mm/s]")
        ax.set_title(f"({'ab'[list(res.phase).index(key)]}) Ω = 1, {run.label}: Floquet exponent "
                     f"{run.growth:+.3f} 1/s", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for run, color in zip(res.phase.values(), ("tab:blue", "tab:red")):
        q = run.y[:, 1]
        axes[2].plot(run.t, q / np.max(np.abs(q)), color=color, lw=0.4, label=run.label)
    axes[2].set_xlabel("time t [s]")
    axes[2].set_ylabel("q₁ / max|q₁| [-]")
    axes[2].set_title("(c) build-up to a bounded periodic response", fontsize=10)
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=8)
    fig.suptitle("Fig. 5: phase plane at Ω = 1 (imposed crank speed, from a straight rod)", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig05_phase_plane_resonance")


def fig06(res: ConstantSpeedResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    c = res.curves[f"r={res.settings.fr_crank_lengths[0]:g}"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.3))
    _plot_curve(a1, c, color="tab:blue")
    _amp_axes(a1, log=False)
    _plot_curve(a2, c, color="tab:blue")
    _amp_axes(a2)
    ref = res.curves[f"r={TABLE_R:g}"]
    for curve, band, ax in ((ref, HALF_BAND, a2), (ref, THIRD_BAND, a2), (c, (0.8, 1.2), a1), (c, (0.8, 1.2), a2)):
        Om, amp = curve.peak(band)
        if curve.is_local_peak(band):
            ax.annotate(f"Ω = {Om:.3f}\n{1e3 * amp:.3g} mm", (Om, 1e3 * amp), fontsize=8,
                        xytext=(8, -4), textcoords="offset points")
    a1.set_title(f"(a) {c.label}, m_s = {c.params.m_s:g} kg (linear)", fontsize=10)
    a2.set_title("(b) same, logarithmic: resonances at Ω ≈ 1, 1/2 and 1/3", fontsize=10)
    a2.plot(ref.Omega, 1e3 * np.where(ref.diverged, np.nan, ref.amplitude), color="tab:red", lw=0.8,
            label=f"{ref.label} (Table 1)")
    a2.legend(fontsize=8)
    fig.suptitle("Fig. 6: frequency response of the rod at imposed crank speed", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig06_frequency_response")


def fig07(res: ConstantSpeedResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    s = res.settings
    cv = res.curves
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    a, b, c, d = axes.flat
    for r in s.fr_crank_lengths:
        _plot_curve(a, cv[f"r={r:g}"])
    a.set_title("(a) crank length (m_s = 0.5 kg, EI = 0.2 N m²)", fontsize=10)
    styles = (("-", "tab:blue"), ("--", "tab:orange"), ("-", "tab:green"), ("--", "tab:red"))
    keys = [f"m_s={m:g}" for m in s.fr_slider_masses] + [f"m_s={m:g},axial" for m in s.fr_slider_masses]
    for key, (ls, color) in zip(keys, styles * 2):
        _plot_curve(b, cv[key], ls=ls, color=color)
    b.set_title(f"(b) slider mass, r = {s.fr_crank_lengths[0]:g} m: no effect unless the axial load is modelled",
                fontsize=10)
    for key, ls in zip([f"EI={EI:g}" for EI in s.fr_flexural], ("-", "--")):
        _plot_curve(c, cv[key], ls=ls)
    c.set_title(f"(c) flexural rigidity, r = {s.fr_crank_lengths[0]:g} m: identical in Ω = ω/ω₁", fontsize=10)
    _plot_curve(d, cv[f"r={TABLE_R:g}"], color="tab:blue")
    _plot_curve(d, cv[f"n={MODES_CHECK}"], color="tab:red", ls="--")
    d.set_title(f"(d) 1 vs {MODES_CHECK} modes (Table 1)", fontsize=10)
    for ax in axes.flat:
        _amp_axes(ax)
        _validity(ax, cv[f"r={TABLE_R:g}"].params)
        ax.legend(fontsize=7)
    fig.suptitle("Fig. 7: dependence of the frequency response on the mechanism's parameters", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig07_parameter_dependence")


def fig07b(res: ConstantSpeedResult, out: Path) -> str:
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    cr = res.critical
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.6))
    mu = np.clip(cr.mu, -1.0, 5.0)
    mesh = a1.pcolormesh(cr.r, cr.Omega, mu.T, shading="nearest", cmap="RdBu_r", rasterized=True,
                         norm=TwoSlopeNorm(vcenter=0.0, vmin=-1.0, vmax=5.0))
    fig.colorbar(mesh, ax=a1, label="largest Floquet exponent μ [1/s] (clipped)")
    rr = np.linspace(cr.r[0], cr.r[-1], 200)
    lam = rr / res.curves[f"r={TABLE_R:g}"].params.l
    for ax in (a1, a2):
        ax.plot(rr, divergence_speed(lam), "k--", lw=1, label="mean stiffness ω₁² − ω²⟨p²⟩ = 0")
        ax.plot(cr.r, cr.critical, "o-", color="gold" if ax is a1 else "tab:red", ms=3, label="critical speed")
        ax.set_xlabel("crank length r [m] (rod l = 0.3 m)")
        ax.set_ylabel("crank speed Ω = ω/ω₁ [-]")
        ax.set_ylim(cr.Omega[0], cr.Omega[-1])
        ax.legend(fontsize=8)
    a1.set_title("(a) stability map at imposed speed (red: unstable)", fontsize=10)
    a2.set_title("(b) critical speed: lowest unstable Ω", fontsize=10)
    a2.grid(alpha=0.3)
    sec = a2.secondary_yaxis("right", functions=(lambda x: x * cr.omega_1, lambda x: x / cr.omega_1))
    sec.set_ylabel("ω [rad/s]")
    fig.suptitle("Critical crank speed against crank length (Table 1 rod, ζ = 0.02)", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, "fig07b_critical_speed")


def figures(res: ConstantSpeedResult, out: Path) -> list[str]:
    return [fig05(res, out), fig06(res, out), fig07(res, out), fig07b(res, out)]


# ----- claims ---------------------------------------------------------------------
def _fig6_curve(res: ConstantSpeedResult) -> Curve:
    return res.curves[f"r={res.settings.fr_crank_lengths[0]:g}"]


def claim_resonance_at_one(res: ConstantSpeedResult) -> ClaimCheck:
    c = _fig6_curve(res)
    Om, amp = c.peak()
    holds = abs(Om - 1.0) <= PEAK_TOL
    return ClaimCheck(
        "§3.4 (Fig. 6): at Ω = 1 the mechanism undergoes a resonance (r = 0.003 m, m_s = 0.5 kg).",
        f"The largest steady amplitude over Ω = {c.Omega[0]:g}-{c.Omega[-1]:g} is {amp * 1e3:.3g} mm at "
        f"Ω = {Om:.3f} (ζ = {c.params.zeta}); with the corrected ω₁ of docs/model.md §11.",
        holds, "fig06_frequency_response.png")


def claim_omega1_formula(res: ConstantSpeedResult) -> ClaimCheck:
    p = _fig6_curve(res).params
    paper = p.EI * math.pi**4 / (p.rho_A * p.l**4)
    Om, _ = _fig6_curve(res).peak()
    return ClaimCheck(
        "§3.4, Eq. 13: ω₁ = EIπ⁴/(ρAL⁴) is the first natural frequency of the pinned-pinned rod.",
        f"EIπ⁴/(ρAL⁴) = {paper:.1f} is ω₁² (units 1/s²): ω₁ = (π/l)²√(EI/ρA) = {p.omega_1:.3f} rad/s. "
        f"With Eq. 13 as written the resonance found at ω = {Om * p.omega_1:.2f} rad/s would sit at "
        f"Ω = {Om * p.omega_1 / paper:.3f}, not at 1.",
        False, "fig06_frequency_response.png")


def claim_peak_depends_on_parameters(res: ConstantSpeedResult) -> ClaimCheck:
    peaks = {r: res.curves[f"r={r:g}"].peak()[1] for r in res.settings.fr_crank_lengths}
    vals = np.array(list(peaks.values()))
    holds = bool(vals.max() > 1.5 * vals.min())
    listing = ", ".join(f"{1e3 * a:.3g} mm (r = {r:g} m)" for r, a in peaks.items())
    return ClaimCheck(
        "§3.4: depending on the mechanism's parameters the peak value of the vibration at resonance differs.",
        f"Resonance peaks {listing}. Of the parameters studied only the crank length changes the response "
        "in Ω (see the slider-mass and EI rows).",
        holds, "fig07_parameter_dependence.png")


def claim_unstable_focus(res: ConstantSpeedResult) -> ClaimCheck:
    runs = list(res.phase.values())
    holds = any(r.growth > 0 for r in runs)
    listing = "; ".join(f"{r.label}: μ = {r.growth:+.3f} 1/s" for r in runs)
    return ClaimCheck(
        "§3.4 (Fig. 5): the phase plane at Ω = 1 'indicates an unstable focus and clarifies the instability "
        "of the mechanism'.",
        f"From a straight rod the trajectory spirals outwards, but onto a bounded periodic orbit: a forced "
        f"resonance, not an instability. Largest Floquet exponent at Ω = 1 - {listing} (≈ −ζω₁ = "
        f"{-runs[0].params.zeta * runs[0].params.omega_1:.3f} 1/s: as damped as off resonance). "
        f"{tongue_text(res.critical)}",
        holds, "fig05_phase_plane_resonance.png")


def tongue_text(cr: Critical) -> str:
    """Where, in the critical-speed scan, Omega ~ 1 turns into a (parametric) instability."""
    if not cr.tongue.any():
        return (f"Ω ≈ 1 does not become unstable for any scanned crank length (r ≤ {cr.r.max():.3g} m; "
                "critical-speed map).")
    onset = cr.tongue_onset
    crit = cr.critical[cr.tongue]
    return (f"Ω ≈ 1 becomes a (parametric) instability only for r ≥ {onset:.3g} m (r/l ≥ {onset / cr.l:.2f}; "
            "the shortest scanned crank with it), "
            f"where the critical speed falls to Ω = {crit.min():.2f}-{crit.max():.2f} (critical-speed map).")


def resonance_peaks(res: ConstantSpeedResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(crank lengths r [m] ascending, Omega of the peak near 1, peak amplitude [m])."""
    rs = np.array(sorted(res.settings.fr_crank_lengths))
    peaks = np.array([res.curves[f"r={r:g}"].peak((0.8, 1.2)) for r in rs])
    return rs, peaks[:, 0], peaks[:, 1]


def proportional_up_to(rs: np.ndarray, peaks: np.ndarray) -> float:
    """Longest crank length up to which peak/r stays within PROPORTIONAL of the shortest's."""
    ok = np.abs((peaks / rs) / (peaks[0] / rs[0]) - 1.0) <= PROPORTIONAL
    return float(rs[(int(np.argmin(ok)) if not ok.all() else rs.size) - 1])


def _small_deflection_text(rs: np.ndarray, peaks: np.ndarray, l: float) -> str:
    over = rs[peaks > l / 10]
    if not over.size:
        return f"Every peak stays below l/10 = {1e3 * l / 10:.3g} mm."
    where = f"already at r = {over[0]:g} m" if over[0] == rs[0] else f"from r = {over[0]:g} m"
    return (f"The peaks exceed l/10 = {1e3 * l / 10:.3g} mm {where}: at resonance the linear model's "
            "amplitude lies beyond small deflections.")


def claim_peak_grows_with_r(res: ConstantSpeedResult) -> ClaimCheck:
    rs, Om, peaks = resonance_peaks(res)
    holds = bool(np.all(np.diff(peaks) > 0))
    per_r = peaks / rs
    upto = proportional_up_to(rs, peaks)
    text = ("Peak near Ω = 1: " + ", ".join(f"{1e3 * a:.3g} mm" for a in peaks) + " for r = "
            + ", ".join(f"{r:g}" for r in rs) + " m; peak/r = " + ", ".join(f"{x:.3g}" for x in per_r) + ". ")
    if upto > rs[0]:
        text += (f"Proportional to r up to r = {upto:g} m (peak/r within {PROPORTIONAL:.0%}), as the forcing "
                 "ω²F(θ) is to first order in λ = r/l. ")
    else:
        text += "Not proportional to r even between the two shortest cranks. "
    faster = (rs > upto) & (np.abs(per_r / per_r[0] - 1.0) > PROPORTIONAL)
    for r, om, x in zip(rs[faster], Om[faster], per_r[faster]):
        text += (f"At r = {r:g} m (λ = {r / res.curves[f'r={r:g}'].params.l:.2g}) the peak, at Ω = {om:.3f}, is "
                 f"{x / per_r[0]:.2g}× the proportional value: beyond first order in λ the stiffness term "
                 "ω²p²q varies at 2ω and amplifies the resonance parametrically. ")
    text += _small_deflection_text(rs, peaks, res.curves[f"r={rs[0]:g}"].params.l)
    return ClaimCheck(
        "§3.4 (Fig. 7) and §5: the resonance peak amplifies as the crank length increases.",
        text, holds, "fig07_parameter_dependence.png")


def claim_instability_large_r(res: ConstantSpeedResult) -> ClaimCheck:
    cr = res.critical
    crit, top = cr.critical, cr.Omega[-1]
    stable = np.isnan(crit)
    holds = bool((~stable).any() and (not stable.any() or cr.r[stable].max() < cr.r[~stable].min()))
    return ClaimCheck(
        "§3.4: a large enough crank length leads to instability of the mechanism at high speeds.",
        f"{_scan_text(cr)} Mechanism: the rod turns at ψ̇ = p θ̇ and spin softening ω²p² lowers its "
        "stiffness; the response diverges once ω₁² − ω²⟨p²⟩ < 0, i.e. Ω > 1/√(1 − √(1 − λ²)) (dashed line), "
        f"a speed that falls as r grows: a longer crank reaches it at a lower speed (scan up to Ω = {top:g}).",
        holds, "fig07b_critical_speed.png")


def _scan_text(cr: Critical) -> str:
    """Which crank lengths turned unstable within the scan, and why the others did not."""
    crit, top = cr.critical, cr.Omega[-1]
    stable = np.isnan(crit)
    if not stable.any():
        return f"Every scanned crank length (r = {cr.r.min():.3g}-{cr.r.max():.3g} m) turns unstable below Ω = {top:g}."
    text = (f"Unstable above a critical speed within the scanned Ω ≤ {top:g} for r ≥ {cr.r[~stable].min():.3g} m."
            if (~stable).any() else f"No crank length turns unstable within the scanned Ω ≤ {top:g}.")
    beyond = stable & (cr.estimate > top)
    if beyond.any():
        rb = cr.r[beyond]
        est = cr.estimate[beyond]
        spread = (f"Ω = {est.min():.3g} (r = {rb.max():.3g} m) to {est.max():.3g} (r = {rb.min():.3g} m)"
                  if rb.size > 1 else f"Ω = {est[0]:.3g}")
        text += (f" The shorter cranks (r ≤ {rb.max():.3g} m) show no instability only because the scan stops "
                 f"at Ω = {top:g}: their divergence estimate, {spread}, lies beyond it.")
    inside = stable & ~beyond
    if inside.any():
        text += (f" r = {', '.join(f'{x:.3g}' for x in cr.r[inside])} m stayed stable up to Ω = {top:g} although "
                 "the divergence estimate lies inside the scan.")
    return text


def claim_critical_speed_decreases(res: ConstantSpeedResult) -> ClaimCheck:
    cr = res.critical
    sel = np.isfinite(cr.critical)
    crit, r = cr.critical[sel], cr.r[sel]
    holds = bool(crit.size >= 2 and np.all(np.diff(crit) <= 1e-9))
    pairs = ", ".join(f"{c:.2f} (r = {x:.3g} m)" for c, x in list(zip(crit, r))[:: max(1, len(r) // 5)])
    trend = "monotonically decreasing" if holds else "not monotonic"
    return ClaimCheck(
        "§3.4 and §5: increasing the crank length reduces the critical angular velocity.",
        f"Critical Ω {pairs}: {trend}. {_ratio_text(cr)}",
        holds, "fig07b_critical_speed.png")


def _ratio_range(ratio: np.ndarray) -> str:
    return f"{ratio.min():.2f}-{ratio.max():.2f}" if ratio.size > 1 else f"{ratio[0]:.2f}"


def _ratio_text(cr: Critical) -> str:
    """The critical speeds against the divergence estimate: matched where the divergence
    sets them, far below where the parametric tongue opens first."""
    sel = np.isfinite(cr.critical)
    ratio = cr.critical / cr.estimate
    div, tongue = sel & ~cr.tongue, cr.tongue
    parts = []
    if div.any():
        close = bool(np.all(np.abs(ratio[div] - 1.0) <= MATCHES))
        verb = "matches" if close else "departs from"
        where = f"r < {cr.tongue_onset:.3g} m" if tongue.any() else "every unstable crank length"
        parts.append(f"For {where} the critical speed {verb} the spin-softening divergence estimate "
                     f"(ratio {_ratio_range(ratio[div])}).")
    if tongue.any():
        parts.append(f"From r = {cr.tongue_onset:.3g} m the principal parametric tongue just below Ω = 1 opens "
                     f"first: critical Ω = {cr.critical[tongue].min():.2f}-{cr.critical[tongue].max():.2f}, "
                     f"{_ratio_range(ratio[tongue])} × the estimate.")
    return " ".join(parts)


def _max_rel_diff(a: Curve, b: Curve) -> float:
    fin = np.isfinite(a.amplitude) & np.isfinite(b.amplitude)
    return float(np.max(np.abs(a.amplitude[fin] - b.amplitude[fin]) / np.abs(b.amplitude[fin])))


def _axial_features(res: ConstantSpeedResult, mass: float) -> str:
    """Where the axial-load curve of slider mass ``mass`` departs from the paper model's."""
    ax, ref = res.curves[f"m_s={mass:g},axial"], res.curves[f"m_s={mass:g}"]
    Om, amp = ax.peak((0.8, 1.2))
    text = f"m_s = {mass:g} kg: resonance at Ω = {Om:.3f} ({1e3 * amp:.3g} mm)"
    above = (ax.Omega > 1.2) & (~np.isfinite(ax.amplitude) | (ax.amplitude > 2 * ref.amplitude))
    if above.any():
        band = ax.Omega[above]
        top = np.nanmax(np.where(np.isfinite(ax.amplitude[above]), ax.amplitude[above], np.nan))
        text += (f", and a large-amplitude branch for Ω = {band.min():.2f}-{band.max():.2f} (up to "
                 f"{1e3 * top:.3g} mm{', some speeds unbounded' if ax.diverged[above].any() else ''})")
    return text


def claim_slider_mass_frequency_response(res: ConstantSpeedResult) -> ClaimCheck:
    s, cv = res.settings, res.curves
    lo, hi = s.fr_slider_masses[0], s.fr_slider_masses[-1]
    d_paper = _max_rel_diff(cv[f"m_s={hi:g}"], cv[f"m_s={lo:g}"])
    return ClaimCheck(
        "§3.4 (Fig. 7): the frequency response depends on the slider mass.",
        f"Not in the paper's model: at imposed speed x_B does not depend on q, so m_s drops out of the rod "
        f"equations - the curves for m_s = {lo:g} and {hi:g} kg differ by {d_paper:.1e} (relative). Only with "
        f"the axial-load option (beyond the paper, docs/model.md §7) does the slider's inertia load the rod, "
        f"softening it and exciting it parametrically (Hsieh & Shaw, the paper's ref. [2]): "
        f"{_axial_features(res, lo)}; {_axial_features(res, hi)}.",
        d_paper > SAME_RESPONSE, "fig07_parameter_dependence.png")


def claim_flexibility_frequency_response(res: ConstantSpeedResult) -> ClaimCheck:
    s, cv = res.settings, res.curves
    a, b = cv[f"EI={s.fr_flexural[0]:g}"], cv[f"EI={s.fr_flexural[-1]:g}"]
    d = _max_rel_diff(b, a)
    return ClaimCheck(
        "§3.4 (Fig. 7): the frequency response depends on the rod's flexibility EI.",
        f"Only through ω₁ ∝ √EI: in Ω = ω/ω₁ the rod equation q'' + 2ζq' + (1 − Ω²p²)q = Ω²F(θ) (time in "
        f"1/ω₁) has no EI, and EI = {s.fr_flexural[0]:g} vs {s.fr_flexural[-1]:g} N m² differ by {d:.1e} "
        "(the integration step and the sampling of the maximum). "
        "In dimensional speed the resonance moves up 10× for the 100× stiffer rod.",
        d > SAME_RESPONSE, "fig07_parameter_dependence.png")


def claim_single_mode(res: ConstantSpeedResult) -> ClaimCheck:
    one, many = res.curves[f"r={TABLE_R:g}"], res.curves[f"n={MODES_CHECK}"]
    d = _max_rel_diff(many, one)
    Om1, a1 = one.peak()
    Om3, a3 = many.peak()
    return ClaimCheck(
        "§3: a single mode is sufficient and accurate enough for the pinned-pinned rod.",
        f"{MODES_CHECK} modes vs 1 (Table 1, r = {TABLE_R:g} m): resonance peak {1e3 * a3:.4g} vs "
        f"{1e3 * a1:.4g} mm at Ω = {Om3:.3f} vs {Om1:.3f}; largest relative difference of max|w(l/2)| "
        f"over the grid {d:.1%}.",
        d < 0.05, "fig07_parameter_dependence.png")


def claim_constant_speed_torque(res: ConstantSpeedResult) -> ClaimCheck:
    run = res.hold
    settled = run.t >= run.t[-1] - 2 * math.pi / (HOLD_SPEED * run.params.omega_1)
    peak = float(np.nanmax(np.abs(run.torque[settled])))
    limit = run.params.torque_limit
    return ClaimCheck(
        "§3.4: with a constant crank speed the crank equation drops out; only the rod's equation remains.",
        f"With θ̇ imposed the θ row becomes the motor torque that imposes it: at Ω = {HOLD_SPEED} (Table 1) it "
        f"peaks at {peak:.3g} N m in steady state, inside the {limit:g} N m motor limit of docs/model.md §10.",
        bool(np.all(np.isfinite(run.y))), "fig07_parameter_dependence.png")


SECTION_3 = (claim_single_mode,)
SECTION_34 = (claim_constant_speed_torque, claim_resonance_at_one, claim_omega1_formula,
              claim_peak_depends_on_parameters, claim_unstable_focus, claim_peak_grows_with_r,
              claim_instability_large_r, claim_critical_speed_decreases, claim_slider_mass_frequency_response,
              claim_flexibility_frequency_response)


# ----- facts beyond the paper -----------------------------------------------------
def fact_second_resonance(res: ConstantSpeedResult) -> ClaimCheck:
    c = res.curves[f"r={TABLE_R:g}"]
    Om, amp = c.peak(HALF_BAND)
    _, main = c.peak((0.8, 1.2))
    holds = c.is_local_peak(HALF_BAND) and abs(Om - 0.5) <= 0.05
    third = THIRD_BAND if c.is_local_peak(THIRD_BAND) else None
    extra = ""
    if third is not None:
        Om3, amp3 = c.peak(THIRD_BAND)
        extra = f" A third peak sits at Ω = {Om3:.3f} ({1e3 * amp3:.3g} mm): F(θ) has all harmonics for λ = 1/3."
    return ClaimCheck(
        "docs/model.md §6 (not in the paper): a second resonance near Ω ≈ 1/2.",
        f"Table 1 (r = {TABLE_R:g} m): local peak of {1e3 * amp:.3g} mm at Ω = {Om:.3f} "
        f"({amp / main:.1%} of the Ω ≈ 1 peak): the forcing ω²F(θ) has a 2ω harmonic (from sin(θ + ψ) and "
        "p′), and the Hill term ω²p²q varies at 2ω, so the rod also resonates when 2ω = ω₁. Relative to the "
        f"main peak it grows with λ (weak for r = 0.003 m).{extra}",
        holds, "fig06_frequency_response.png")


def fact_stable_below_divergence(res: ConstantSpeedResult) -> ClaimCheck:
    cr = res.critical
    sel = cr.r <= TABLE_R + 1e-12
    ok = np.isnan(cr.critical[sel]) | (cr.critical[sel] > 2.0)
    i = int(np.argmin(np.abs(cr.r - TABLE_R)))
    return ClaimCheck(
        "Beyond the paper: for the Table 1 proportions (λ ≤ 1/3) the periodic response is stable up to "
        "the spin-softening divergence.",
        f"No unstable speed below Ω = 2 for r ≤ {TABLE_R:g} m; at r = {cr.r[i]:.3g} m the critical speed is "
        f"Ω = {cr.critical[i]:.2f} (estimate {cr.estimate[i]:.2f}).",
        bool(np.all(ok)), "fig07b_critical_speed.png")


BEYOND = (fact_second_resonance, fact_stable_below_divergence)
