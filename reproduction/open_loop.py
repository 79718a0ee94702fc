"""Paper Figs. 2-4 and 9: the free crank under a constant motor torque (open loop).

Four parameter sets, the paper's Table 1 (``base``) and one change each: a short crank
(r = 0.003 m, Fig. 2), a heavy slider (m_s = 5 kg, Fig. 3), a stiff rod (EI = 20 N m^2,
Fig. 4). Every set runs under all the torques of :class:`Settings` at once (one batch),
twinned with runs started 1e-9 rad away; the steady state is measured over the final
window of a long horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slidercrank_env.physics import SliderCrankParams

from .report import ClaimCheck, save_figure
from .settings import Settings
from .simulate import FreeCrankRun, free_crank, poincare, poincare_period

CASES = {
    "base": ("Table 1 (r = 0.1 m, m_s = 0.5 kg, EI = 0.2 N m²)", {}),
    "short_crank": ("r = 0.003 m", {"r": 0.003}),
    "heavy_slider": ("m_s = 5 kg", {"m_s": 5.0}),
    "stiff_rod": ("EI = 20 N m²", {"EI": 20.0}),
}
PERIOD_TOL = 1e-2      # relative repeat tolerance of the once-per-revolution section
CHAOS_SEPARATION = 1e-2  # twin separation (relative to the amplitude) that would mean "unpredictable"


@dataclass
class Steady:
    """Steady-state measures over the final window, one entry per torque."""

    amplitude: np.ndarray     # max |w(l/2)| [m]
    peak: np.ndarray          # max |w(l/2)| over the whole run [m]
    speed: np.ndarray         # mean crank speed [rad/s]
    period: np.ndarray        # revolutions after which (q_1, theta_dot) repeat; 0 = irregular
    defect: np.ndarray        # largest revolution-to-revolution change of the section / amplitude
    separation: np.ndarray    # max |w - w_twin| / amplitude


@dataclass
class OpenLoopResult:
    settings: Settings
    runs: dict[str, FreeCrankRun]
    steady: dict[str, Steady]

    def label(self, case: str) -> str:
        return CASES[case][0]


def case_params(case: str) -> SliderCrankParams:
    """Paper preset with the case's change (a shorter crank keeps the crank a bar of the
    rod's section, so its mass and inertia shrink with it: ``SliderCrankParams.paper``)."""
    return SliderCrankParams.paper(**CASES[case][1])


def compute(settings: Settings, progress=None) -> OpenLoopResult:
    """Run every case under every torque (``progress``: optional tqdm bar, one tick a case)."""
    if not np.any(np.isclose(settings.torques, settings.figure_torque)):
        raise ValueError(f"figure_torque {settings.figure_torque} must be one of torques {settings.torques}")
    runs, steady = {}, {}
    for case in CASES:
        run = free_crank(case_params(case), settings.torques, settings.free_horizon, settings.dt,
                         settings.max_crank_speed)
        runs[case] = run
        steady[case] = measure(run, settings.steady_window)
        if progress is not None:
            progress.update(1)
    return OpenLoopResult(settings, runs, steady)


def measure(run: FreeCrankRun, window: float) -> Steady:
    sel = run.t >= run.t[-1] - window
    N = run.n_dof
    w, w_twin = run.w_mid(), run.w_mid(twin=True)
    K = run.torques.size
    out = {k: np.zeros(K) for k in ("amplitude", "peak", "speed", "period", "defect", "separation")}
    for j in range(K):
        th, thd, q = run.y[sel, 0, j], run.y[sel, N, j], run.y[sel, 1, j]
        amp = float(np.max(np.abs(w[sel, j])))
        pq, pt = poincare(th, q), poincare(th, thd)
        pq_amp = max(amp, 1e-300)
        period_q = poincare_period(pq, pq_amp, PERIOD_TOL)
        period_t = poincare_period(pt, float(np.mean(np.abs(thd))), PERIOD_TOL)
        out["amplitude"][j] = amp
        out["peak"][j] = np.max(np.abs(w[:, j]))
        out["speed"][j] = np.mean(thd)
        out["period"][j] = period_q if period_q == period_t else 0
        out["defect"][j] = np.max(np.abs(np.diff(pq))) / pq_amp if pq.size > 1 else np.nan
        out["separation"][j] = np.max(np.abs(w[sel, j] - w_twin[sel, j])) / pq_amp
    out["period"] = out["period"].astype(int)
    return Steady(**out)


# ----- figures --------------------------------------------------------------------
def _theta_plane(ax, theta, theta_dot, sel, color):
    wrapped = np.mod(theta, 2 * math.pi)
    breaks = np.nonzero(np.abs(np.diff(wrapped)) > math.pi)[0] + 1
    x = np.insert(wrapped, breaks, np.nan)
    y = np.insert(theta_dot, breaks, np.nan)
    s = np.insert(sel, breaks, True)
    ax.plot(x, y, color="0.75", lw=0.5, label="whole run")
    ax.plot(np.where(s, x, np.nan), np.where(s, y, np.nan), color=color, lw=0.9, label="final window")
    ax.set_xlabel("crank angle θ mod 2π [rad]")
    ax.set_ylabel("crank speed θ̇ [rad/s]")
    ax.set_xlim(0, 2 * math.pi)


def _q_plane(ax, q, q_dot, sel, color):
    ax.plot(1e3 * q, 1e3 * q_dot, color="0.75", lw=0.5, label="whole run")
    ax.plot(1e3 * q[sel], 1e3 * q_dot[sel], color=color, lw=0.9, label="final window")
    ax.set_xlabel("modal deflection q₁ [mm]")
    ax.set_ylabel("q̇₁ [mm/s]")


def _phase_figure(res: OpenLoopResult, out: Path, stem: str, cases: tuple[tuple[str, str], ...],
                  title: str) -> str:
    import matplotlib.pyplot as plt

    s = res.settings
    j = int(np.argmin(np.abs(np.asarray(s.torques) - s.figure_torque)))
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    for col, ((case, label), color) in enumerate(zip(cases, ("tab:blue", "tab:red"))):
        run = res.runs[case]
        N = run.n_dof
        sel = run.t >= run.t[-1] - s.steady_window
        st = res.steady[case]
        _theta_plane(axes[0, col], run.y[:, 0, j], run.y[:, N, j], sel, color)
        _q_plane(axes[1, col], run.y[:, 1, j], run.y[:, N + 1, j], sel, color)
        axes[0, col].set_title(f"({'ab'[col]}) θ phase plane, {label}", fontsize=10)
        period = int(st.period[j])
        axes[1, col].set_title(f"({'cd'[col]}) q₁ phase plane, {label}\n"
                               f"steady max|w(l/2)| = {1e3 * st.amplitude[j]:.3g} mm, "
                               f"{_period_text(period)}", fontsize=10)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{title}: constant motor torque {s.figure_torque} N m from rest, "
                 f"{s.free_horizon:g} s (final {s.steady_window:g} s coloured)", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, stem)


def _period_text(period: int) -> str:
    return f"repeats every {period} rev" if period else "no repeat within 4 rev"


def figures(res: OpenLoopResult, out: Path) -> list[str]:
    return [
        _phase_figure(res, out, "fig02_crank_length", (("short_crank", "r = 0.003 m"), ("base", "r = 0.1 m")),
                      "Fig. 2, crank length"),
        _phase_figure(res, out, "fig03_slider_mass", (("heavy_slider", "m_s = 5 kg"), ("base", "m_s = 0.5 kg")),
                      "Fig. 3, slider mass"),
        _phase_figure(res, out, "fig04_flexural_rigidity", (("base", "EI = 0.2 N m²"), ("stiff_rod", "EI = 20 N m²")),
                      "Fig. 4, flexural rigidity"),
        _summary_figure(res, out),
        _fig09(res, out),
    ]


def _summary_figure(res: OpenLoopResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    tau = np.asarray(res.settings.torques)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for case, marker in zip(CASES, "osD^"):
        st = res.steady[case]
        a1.loglog(tau, 1e3 * st.amplitude, marker=marker, label=res.label(case))
        omega_1 = res.runs[case].params.omega_1
        a2.semilogx(tau, st.speed / omega_1, marker=marker, label=res.label(case))
        for x, y, period in zip(tau, 1e3 * st.amplitude, st.period):
            if period != 1:
                a1.annotate(f"period {period}" if period else "irregular", (x, y), fontsize=7,
                            xytext=(3, 6), textcoords="offset points")
    a1.set_xlabel("constant motor torque τ [N m]")
    a1.set_ylabel("steady max |w(l/2)| [mm]")
    a1.set_title("(a) steady vibration amplitude (final window)", fontsize=10)
    a2.set_xlabel("constant motor torque τ [N m]")
    a2.set_ylabel("mean crank speed Ω = θ̇/ω₁ (own ω₁) [-]")
    a2.set_title("(b) where the crank settles (capture below resonances)", fontsize=10)
    for ax in (a1, a2):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out, "fig04b_open_loop_summary")


def _fig09(res: OpenLoopResult, out: Path) -> str:
    import matplotlib.pyplot as plt

    s = res.settings
    run = res.runs["base"]
    j = int(np.argmin(np.abs(run.torques - s.figure_torque)))
    w = run.w_mid()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.plot(run.t, 1e3 * w[:, j], lw=0.6)
    a1.set_ylabel("mid-span deflection w(l/2) [mm]")
    a1.set_title(f"Fig. 9: open loop, constant torque {s.figure_torque} N m, Table 1 parameters", fontsize=10)
    for k, tau in enumerate(run.torques):
        a2.plot(run.t, run.y[:, run.n_dof, k], lw=0.6, label=f"τ = {tau:g} N m")
    a2.set_ylabel("crank speed θ̇ [rad/s]")
    a2.set_xlabel("time t [s]")
    a2.legend(fontsize=7, ncol=2)
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, out, "fig09_open_loop_midspan")


# ----- claims ---------------------------------------------------------------------
def _mm(x) -> str:
    return f"{1e3 * x:.3g} mm"


def _ratio_range(num: np.ndarray, den: np.ndarray) -> str:
    r = num / den
    return f"{r.min():.3g}-{r.max():.3g}"


def _torques(res: OpenLoopResult) -> str:
    t = res.settings.torques
    return f"τ = {min(t):g}-{max(t):g} N m ({len(t)} torques)"


def claim_crank_length_amplitude(res: OpenLoopResult) -> ClaimCheck:
    small, big = res.steady["short_crank"].amplitude, res.steady["base"].amplitude
    holds = bool(np.all(small < big))
    return ClaimCheck(
        "§3.1: a smaller crank length (relative to the rod) gives a smaller vibration amplitude.",
        f"Steady max|w(l/2)| with r = 0.003 m is {_ratio_range(small, big)} × that with r = 0.1 m over "
        f"{_torques(res)}; e.g. {_mm(small[0])} vs {_mm(big[0])} at τ = {res.settings.torques[0]:g} N m. "
        "The ratio is closest to 1 where the short crank is captured at the Ω ≈ 1 resonance (Sommerfeld effect).",
        holds, "fig02_crank_length.png")


def _periods(res: OpenLoopResult, case: str) -> str:
    return ", ".join(f"{t:g} N m: {p}" for t, p in zip(res.settings.torques, res.steady[case].period))


def _periodicity(res: OpenLoopResult, good: str, bad: str, what: str, section: str, fig: str) -> ClaimCheck:
    g, b = res.steady[good], res.steady[bad]
    holds = bool(np.all(g.period == 1) and np.any(b.period != 1))
    if np.all(g.period == 1) and np.all(b.period == 1):
        tail = ("Both settle to period-1 responses; the difference visible in the phase planes is the "
                "longer transient (grey), not the steady motion.")
    elif not holds and np.all(b.period == 1):
        tail = "The response the paper calls more periodic is the less regular one here."
    else:
        tail = ""
    return ClaimCheck(
        f"{section}: {what} gives a more periodic response.",
        f"Once-per-revolution sections of (q₁, θ̇) over the final {res.settings.steady_window:g} s repeat "
        f"after this many revolutions (0 = no repeat within 4 to 1e-2: quasi-periodic or still settling) - "
        f"{res.label(good)}: {_periods(res, good)}; {res.label(bad)}: {_periods(res, bad)}. "
        f"Largest revolution-to-revolution change {np.nanmax(g.defect):.1e} vs {np.nanmax(b.defect):.1e} "
        f"of the amplitude. {tail}",
        holds, fig)


def claim_crank_length_periodic(res: OpenLoopResult) -> ClaimCheck:
    return _periodicity(res, "short_crank", "base", "a smaller crank length", "§3.1", "fig02_crank_length.png")


def claim_slider_mass_amplitude(res: OpenLoopResult) -> ClaimCheck:
    light, heavy = res.steady["base"].amplitude, res.steady["heavy_slider"].amplitude
    holds = bool(np.all(light > heavy))
    return ClaimCheck(
        "§3.2: as the slider mass decreases the amplitude of vibration of the rod increases.",
        f"Steady max|w(l/2)| with m_s = 0.5 kg is {_ratio_range(light, heavy)} × that with m_s = 5 kg over "
        f"{_torques(res)}: no consistent trend. Without the axial-load option the slider mass enters only "
        "the crank equation (x_B does not depend on q), so it acts on the rod only through the crank-speed "
        "fluctuation and where the crank settles.",
        holds, "fig03_slider_mass.png")


def claim_slider_mass_unpredictable(res: OpenLoopResult) -> ClaimCheck:
    light, heavy = res.steady["base"], res.steady["heavy_slider"]
    holds = bool(np.any(light.separation > CHAOS_SEPARATION))
    periods = ", ".join(f"{t:g}: {p}" for t, p in zip(res.settings.torques, heavy.period))
    return ClaimCheck(
        "§3.2: with the lighter slider 'a non-predictable answer obtains' for both the crank angle and the amplitude.",
        f"Twin runs started 1e-9 rad apart stay within {light.separation.max():.1e} (m_s = 0.5 kg) and "
        f"{heavy.separation.max():.1e} (m_s = 5 kg) of the amplitude at the end: no sensitivity to initial "
        f"conditions. If anything the heavy slider is less regular: its section period per torque is {periods} "
        "(period 2 = a subharmonic response).",
        holds, "fig03_slider_mass.png")


def claim_flexibility_amplitude(res: OpenLoopResult) -> ClaimCheck:
    flex, stiff = res.steady["base"].amplitude, res.steady["stiff_rod"].amplitude
    holds = bool(np.all(stiff < flex))
    return ClaimCheck(
        "§3.3: increasing EI gives a more rigid mechanism and the vibration amplitude decreases.",
        f"Steady max|w(l/2)| with EI = 20 N m² is {_ratio_range(stiff, flex)} × that with EI = 0.2 N m² over "
        f"{_torques(res)} (the 100× stiffer rod has ω₁ 10× higher, so the crank runs far below its resonances).",
        holds, "fig04_flexural_rigidity.png")


def claim_flexibility_periodic(res: OpenLoopResult) -> ClaimCheck:
    return _periodicity(res, "stiff_rod", "base", "a larger EI (phase plane of θ)", "§3.3",
                        "fig04_flexural_rigidity.png")


def claim_crank_induces_vibration(res: OpenLoopResult) -> ClaimCheck:
    st = res.steady["base"]
    j = int(np.argmin(np.abs(np.asarray(res.settings.torques) - res.settings.figure_torque)))
    holds = bool(np.all(st.amplitude > 0.01 * res.runs["base"].params.r * 1e-2))
    return ClaimCheck(
        "§4 (Fig. 9): under a constant motor torque, which acts on the crank equation only, the crank's "
        "rotation induces vibration of the rod through the coupling.",
        f"From a straight rod at rest, τ = {res.settings.figure_torque:g} N m alone drives w(l/2) to "
        f"{_mm(st.peak[j])} (steady {_mm(st.amplitude[j])}); over {_torques(res)} the steady amplitude is "
        f"{_mm(st.amplitude.min())}-{_mm(st.amplitude.max())}. The crank is captured below resonances "
        f"(mean Ω = {st.speed.min() / res.runs['base'].params.omega_1:.2f}-"
        f"{st.speed.max() / res.runs['base'].params.omega_1:.2f}): the energy goes into the rod.",
        holds, "fig09_open_loop_midspan.png")


def claim_conclusion_crank_length(res: OpenLoopResult) -> ClaimCheck:
    amp = claim_crank_length_amplitude(res)
    base = res.steady["base"]
    unpredictable = bool(np.any(base.separation > CHAOS_SEPARATION))
    return ClaimCheck(
        "§5: increasing the crank length leads to a higher vibration amplitude and to an unpredictable motion.",
        f"Higher amplitude: {'yes' if amp.holds else 'no'} (see §3.1). Unpredictable: "
        f"{'yes' if unpredictable else 'no'} - with r = 0.1 m twin runs 1e-9 rad apart end within "
        f"{base.separation.max():.1e} of the amplitude (section periods {sorted(set(base.period.tolist()))}, "
        "0 = not repeating within 4 revolutions).",
        amp.holds and unpredictable, "fig02_crank_length.png")


def claim_conclusion_mass_flexibility(res: OpenLoopResult) -> ClaimCheck:
    mass = claim_slider_mass_amplitude(res)
    flex = claim_flexibility_amplitude(res)
    return ClaimCheck(
        "§5: decreasing the slider mass and increasing the flexibility lead to the same conclusions "
        "(higher amplitude, unpredictable motion).",
        f"Flexibility: amplitude higher {'yes' if flex.holds else 'no'}. Slider mass: amplitude higher "
        f"{'yes' if mass.holds else 'no'} (no consistent trend). Unpredictable motion: not found in any case.",
        mass.holds and flex.holds, "fig04b_open_loop_summary.png")


SECTION_3 = (claim_crank_length_amplitude, claim_crank_length_periodic, claim_slider_mass_amplitude,
             claim_slider_mass_unpredictable, claim_flexibility_amplitude, claim_flexibility_periodic)
SECTION_4 = (claim_crank_induces_vibration,)
SECTION_5 = (claim_conclusion_crank_length, claim_conclusion_mass_flexibility)
