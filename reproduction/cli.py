"""``slidercrank reproduce``: regenerate the seed paper's studies from the model.

Writes, into ``--out`` (default ``results/reproduction/``), PNG + SVG figures matching the paper's
Figs. 2-7 and 9-13 (plus a few that make its claims checkable: an open-loop summary, the
critical-speed map, the feedback linearization with real actuator limits), ``REPORT.md``
(every claim of the paper's Sections 3.1-3.4, 4 and 5 against the model, with the figure
and whether it holds) and ``config.json`` (the settings, command, code version and run
time). ``--quick`` runs every study on a reduced grid in seconds.

The studies live in this package (:mod:`.open_loop`, :mod:`.constant_speed`,
:mod:`.closed_loop`); the closed loop runs the baselines on the Gymnasium environments
through the evaluation protocol's rollout.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from slidercrank_env.physics import SliderCrankParams

from . import closed_loop, constant_speed, open_loop
from .report import write_report
from .settings import Settings
from .simulate import transient_time


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("results") / "reproduction",
                        help="output folder for the figures, REPORT.md and config.json (default results/reproduction)")
    parser.add_argument("--quick", action="store_true",
                        help="reduced grids and horizons (a smoke run in seconds; numbers less converged)")
    parser.add_argument("--no-closed-loop", action="store_true",
                        help="skip Figs. 10-13 (the controller runs on the Gymnasium environments)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from tqdm import tqdm

    settings = Settings.quick_settings() if args.quick else Settings.full()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cl_ok, cl_reason = (False, "skipped (--no-closed-loop)") if args.no_closed_loop else (True, "")
    total = len(open_loop.CASES) + constant_speed.n_tasks(settings) + (closed_loop.n_tasks() if cl_ok else 0) + 1
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    with tqdm(total=total, desc="reproduce", unit="task", disable=args.no_progress, file=sys.stderr) as bar:
        bar.set_postfix_str("Figs. 2-4, 9: free crank under constant torque")
        ol = _timed(timings, "open loop (Figs. 2-4, 9)", open_loop.compute, settings, bar)
        bar.set_postfix_str("Figs. 5-7: imposed crank speed sweeps")
        cs = _timed(timings, "constant speed (Figs. 5-7)", constant_speed.compute, settings, bar)
        cl = None
        if cl_ok:
            bar.set_postfix_str("Figs. 10-13: controllers on the environments")
            cl = _timed(timings, "closed loop (Figs. 10-13)", closed_loop.compute, settings, bar)
        bar.set_postfix_str("figures")
        t0 = time.perf_counter()
        figs = open_loop.figures(ol, out) + constant_speed.figures(cs, out)
        if cl is not None:
            figs += closed_loop.figures(cl, out)
        timings["figures"] = time.perf_counter() - t0
        bar.update(1)
    timings["total"] = time.perf_counter() - t_start
    paper, beyond = _sections(ol, cs, cl)
    seeds = cl.seeds if cl is not None else {}
    provenance = _provenance(args, settings, timings, seeds)
    count = write_report(out / "REPORT.md", _header(settings, provenance), paper, beyond,
                         _notes(settings, provenance, cl_reason, cs, cl), sorted(figs))
    provenance["claims"] = count._asdict()
    (out / "config.json").write_text(json.dumps(provenance, indent=2, default=str))
    print(f"{len(figs)} figures (PNG + SVG), REPORT.md and config.json in {out}/ "
          f"({timings['total']:.1f} s); {count.headline}")
    if not cl_ok:
        print(f"closed loop not run: {cl_reason}")
    return 0


def _timed(timings: dict, name: str, fn, settings, bar):
    t0 = time.perf_counter()
    result = fn(settings, bar)
    timings[name] = time.perf_counter() - t0
    return result


def _sections(ol, cs, cl) -> tuple[list[tuple[str, list]], list[tuple[str, list]]]:
    """(the paper's sections, the sections beyond the paper), each a list of (title, checks);
    a check that returns None (its input is not available) is left out."""
    def run_all(checks, result):
        return [c for c in (check(result) for check in checks) if c is not None]

    s3 = run_all(open_loop.SECTION_3, ol) + run_all(constant_speed.SECTION_3, cs)
    s4 = run_all(open_loop.SECTION_4, ol)
    s5 = run_all(open_loop.SECTION_5, ol)
    beyond = run_all(constant_speed.BEYOND, cs)
    if cl is not None:
        s4 += run_all(closed_loop.SECTION_4, cl)
        s5 += run_all(closed_loop.SECTION_5, cl)
        beyond += run_all(closed_loop.BEYOND, cl)
    return [
        ("§3.1-3.3 Dynamic behaviour: crank length, slider mass, flexibility (Figs. 2-4)", s3),
        ("§3.4 Constant angular velocity of the crank (Figs. 5-7)", run_all(constant_speed.SECTION_34, cs)),
        ("§4 Open loop and controller design (Figs. 9-13)", s4),
        ("§5 Conclusion (and abstract)", s5),
    ], [("Beyond the paper: model facts and real actuator limits (not counted in the paper's claims)", beyond)]


def _git() -> dict:
    def call(*cmd):
        try:
            return subprocess.run(["git", *cmd], capture_output=True, text=True, timeout=10,
                                  cwd=Path(__file__).resolve().parent).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    commit = call("rev-parse", "HEAD")
    return {"commit": commit or "unknown", "dirty": bool(call("status", "--porcelain")) if commit else None}


def _provenance(args, settings: Settings, timings: dict, seeds: dict) -> dict:
    import gymnasium
    import matplotlib
    import numba
    import numpy
    import scipy

    return {
        "command": "slidercrank reproduce " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["reproduce"]
        else " ".join(sys.argv),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "git": _git(),
        "python": platform.python_version(),
        "versions": {m.__name__: m.__version__ for m in (numpy, scipy, numba, gymnasium, matplotlib)},
        "settings": settings.to_dict(),
        "closed_loop_env_kwargs": {"ideal": closed_loop.env_kwargs(settings, True),
                                   "limits": closed_loop.env_kwargs(settings, False)},
        "closed_loop_seeds": seeds,
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
    }


def _header(settings: Settings, prov: dict) -> list[str]:
    mode = " (--quick: reduced grids, numbers less converged)" if settings.quick else ""
    return [
        "# Reproduction of Akbari, Fallahi & Pirbodaghi (2016) with slidercrank-env" + mode,
        "",
        "Dynamic analysis and controller design for a slider-crank mechanism with piezoelectric actuators "
        "(J. Comput. Des. Eng.), re-run on this project's model (docs/model.md: the paper's model with the "
        "deviations of its §11). Every row below is a claim of the paper checked by a small function of the "
        "simulation results (`reproduction/*.py`, `claim_*`); 'holds' says whether the model supports it. "
        "The rows beyond the paper (`fact_*`: model facts and the real actuator limits) are counted apart.",
        "",
        f"Generated by `{prov['command']}` on {prov['date']}, code {prov['git']['commit'][:12]}"
        f"{' (uncommitted changes)' if prov['git'].get('dirty') else ''}, in {prov['timings_s']['total']:.0f} s.",
    ]


def corrections(cs) -> list[str]:
    """The model-versus-paper notes; the numbers come from the constant-speed study ``cs``."""
    cr = cs.critical
    rs, _om, peaks = constant_speed.resonance_peaks(cs)
    return [
        "- **ω₁ (Eq. 13).** The paper's ω₁ = EIπ⁴/(ρAL⁴) is ω₁²; the model uses ω₁ = (π/l)²√(EI/ρA) = 15.615 rad/s "
        "(Table 1 in SI). With the formula as printed the resonance would sit at Ω ≈ 0.064, not at 1.",
        "- **Second resonance near Ω ≈ 1/2.** At imposed speed the rod obeys a damped Hill equation "
        "q̈ + 2ζω₁q̇ + (ω₁² − ω²p²)q = ω²F(θ) (docs/model.md §6). F(θ) has a 2ω harmonic and p² varies at 2ω, so besides "
        "Ω = 1 the rod resonates at 2ω = ω₁ (fig06 panel (b), fig07). The paper shows and discusses only Ω = 1.",
        "- **'Unstable focus' at Ω = 1 (Fig. 5).** From a straight rod the phase trajectory spirals out, but onto a "
        "bounded periodic orbit; the Floquet exponent there is ≈ −ζω₁ (stable). The instabilities of the model are "
        f"the spin-softening divergence at Ω > 1/√(1 − √(1 − λ²)) ({_table_divergence(cr)}) and "
        f"{_tongue_note(cr)} (fig07b_critical_speed): the "
        "paper's 'critical speed' trend is confirmed by these.",
        "- **Slider mass and EI at constant speed.** With the rod deflection normal to the rod (Eq. 2 corrected) "
        "and x_B = r cos θ + l cos ψ (Eq. 9 corrected: l, not x), the slider position does not depend on q, so at "
        "imposed speed m_s drops out of the rod's equation exactly, and EI and ρA enter only through ω₁. A slider-"
        "mass dependence of the frequency response needs the axial load (docs/model.md §7, beyond the paper), shown "
        "in fig07 panel (b): it softens the rod and adds a parametric resonance branch near Ω ≈ 2.",
        "- **Horizontal plane (Eqs. 10-11).** The paper adds a crank weight m_c g (r/2) sin θ while stating a "
        "horizontal plane; the model uses g = 0 (a consistent vertical-plane option exists, not used here).",
        "- **Table 1 in SI.** H = 0.02 m makes the rod 2.96 kg with EI = 0.2 N m²: a heavy, very flexible rod. "
        f"The linear model's resonance peaks ({1e3 * peaks[0]:.3g} mm at r = {rs[0]:g} m to {1e3 * peaks[-1]:.3g} mm "
        f"at r = {rs[-1]:g} m) {_validity_note(rs, peaks, cs)} the small-deflection limit l/10 (dotted line in "
        "Fig. 7); the trends are the paper's claims, the large numbers are outside the model's validity.",
        "- **Actuators (Eqs. 14-16, 21).** The paper puts the control forces straight on q and unlimited; the "
        "model delivers them through the piezo gain c_V(φ₁′(x₂) − φ₁′(x₁)) with a macro-fibre-composite patch "
        "(docs/model.md §10). Figs. 10-13 use ideal (unlimited) actuators as the paper does; the real limits "
        "(1 N m, 1000 V) are reported separately (fig10b, fig12 dashed).",
        "- **Periodicity and predictability (§3.1-3.3, §5).** The model is damped (ζ = 0.02, bearing loss): under a "
        "constant torque every case settles; twin runs 1e-9 rad apart do not separate. The 'non-periodic / "
        "non-predictable' impressions of the paper's phase planes are transients (grey in Figs. 2-4), captures of the "
        "crank below resonances (Sommerfeld effect, fig04b) or subharmonic (period-2) responses, not chaos.",
    ]


def _table_divergence(cr) -> str:
    """The divergence speed of Table 1's crank: as found (where the scan has r = 0.1 m) and estimated."""
    estimate = float(constant_speed.divergence_speed(constant_speed.TABLE_R / cr.l))
    at = np.flatnonzero(np.isclose(cr.r, constant_speed.TABLE_R))
    found = f"Ω = {cr.critical[at[0]]:.2f} found, " if at.size and np.isfinite(cr.critical[at[0]]) else "Ω = "
    return f"{found}{estimate:.2f} estimated for Table 1"


def _tongue_note(cr) -> str:
    if not cr.tongue.any():
        return f"no parametric instability at Ω ≈ 1 for the scanned r ≤ {cr.r.max():.3g} m"
    return f"for r ≥ {cr.tongue_onset:.3g} m, the principal parametric tongue just below Ω = 1"


def _validity_note(rs, peaks, cs) -> str:
    rod = cs.curves[f"r={rs[0]:g}"].params.l
    over = rs[peaks > rod / 10]
    if not over.size:
        return "stay below"
    return "all exceed" if over[0] == rs[0] else f"exceed, from r = {over[0]:g} m,"


PAPER_SLIPS = [
    "- §3.4 cites Figs. 2-4 for the frequency response; Figs. 2-4 are the constant-torque phase planes. The "
    "frequency responses are Figs. 6-7.",
    "- Fig. 8 ('an undershoot at specific angular velocity') is referenced with the piezo moment but never "
    "described; there is nothing to reproduce.",
    "- §4.1 speaks of tracking 'a desired sinusoidal path'; the law it gives (Eq. 15) tracks θ_des = θ₀ + ωt, a "
    "ramp (sinusoidal only in cos θ, sin θ). The paper's Fig. 10 shows θ and θ̇ tending to that path.",
    "- No torque, horizon or initial condition is given for Figs. 2-5 and 9; nor the initial state of Figs. 10-13. "
    "The choices made here are listed below.",
    "- Eq. 14's beam is called aluminium while Table 1 gives ρ = 7850 kg/m³ (steel); the model follows docs/model.md §10.",
]


def _settings_notes(s: Settings, cl_reason: str, cl) -> list[str]:
    fr = s.fr_grid
    lines = [
        f"- **Figs. 2-4, 9 (free crank).** Table 1 (paper preset, 1 mode) and one change per figure: r = 0.003 m "
        f"(the crank stays a bar of the rod's section, so its mass and inertia shrink with it), m_s = 5 kg, "
        f"EI = 20 N m². From rest (θ = 0, straight rod), constant motor torques {list(s.torques)} N m, "
        f"{s.free_horizon:g} s, sampled every {s.dt * 1e3:g} ms (RK4 sub-steps with h·max(ω_n, 2θ̇) ≤ 0.3). "
        f"The figures show τ = {s.figure_torque:g} N m; the claims use all torques. Steady measures over the "
        f"final {s.steady_window:g} s: max|w(l/2)|, once-per-revolution sections (repeat tolerance 1 %), and "
        "twin runs started 1e-9 rad away (predictability).",
        f"- **Figs. 5-7 (imposed speed).** Ω = {fr[0]:g}-{fr[1]:g} step {fr[2]:g}, all speeds of a curve in one "
        f"batch; transient {s.fr_transient_tc:g} rod time constants 1/(ζω₁) (= "
        f"{transient_time(SliderCrankParams.paper(), s.fr_transient_tc):.0f} s for Table 1), then max|w(l/2)| "
        f"over {s.fr_revolutions:g} revolutions of the slowest speed of the batch "
        "(checked against the preceding window: 'unsettled' if they differ by > 1 %). Crank lengths "
        f"{list(s.fr_crank_lengths)} m; slider masses {list(s.fr_slider_masses)} kg and EI {list(s.fr_flexural)} "
        f"N m² at r = {s.fr_crank_lengths[0]:g} m. Fig. 5: {s.phase_horizon:g} s at Ω = 1 from a straight rod.",
        f"- **Critical speed.** Largest Floquet (Lyapunov) exponent of the rod's motion at imposed speed from "
        f"renormalised twin runs over {s.cs_horizon:g} s, for {int(s.cs_crank_lengths[2])} crank lengths "
        f"{s.cs_crank_lengths[0]:g}-{s.cs_crank_lengths[1]:g} m and Ω up to {s.cs_omegas[-1]:g} (finest near "
        "Ω = 1); critical speed = lowest Ω with a positive exponent.",
    ]
    if cl is not None:
        starts = "; ".join(f"{env.split(':')[-1]}: seed {seed} (θ₀ = {cl.traces[_open(env)].theta[0]:.2f} rad)"
                           for env, seed in cl.seeds.items())
        lines.append(
            f"- **Figs. 10-13 (closed loop).** `gym.make` on SliderCrank-v0 / SliderCrankConstantSpeed-v0 with "
            f"omega_ref = {s.cl_omega_ref}, ideal_actuators = True (paper) or False (real limits), defaults "
            f"otherwise (start at speed, random crank angle and initial q₁, 10 ms control period), "
            f"{s.cl_horizon:g} s, run by the evaluation protocol's rollout (`slidercrank_env.evaluation`). "
            f"Controllers from `baselines` with the paper's gains ({_gains(cl)}), switched on at "
            f"{s.cl_switch_on:g} s (open loop before). Initial state: the first seed whose open-loop episode "
            f"stays inside the env's failure bound |w(l/2)| ≤ l/10 - {starts}.")
        lines.append(
            f"- **Real limits at steady state (fig12b).** Feedback linearization, sliding mode (equivalent "
            f"control) and the open loop on SliderCrankConstantSpeed-v0 with the real limits, same seed, for "
            f"{closed_loop.steady_horizon(s):.1f} s: {s.cl_steady_decays:g} rod decay times 1/(ζω₁), then "
            f"2 × {s.cl_steady_periods} crank periods; the steady RMS is taken over the last "
            f"{s.cl_steady_periods} whole crank periods (checked against the {s.cl_steady_periods} before). "
            + ("The floor is `baselines.optimum.periodic_optimum` at the same speed and limits."
               if cl.optimum is not None else
               "The periodic optimum (`baselines.optimum`) was not available: no comparison with it."))
    else:
        lines.append(f"- **Figs. 10-13 (closed loop): not run** - {cl_reason}. The code "
                     "(`reproduction/closed_loop.py`) follows the env contract and runs once they import.")
    return lines


def _gains(cl) -> str:
    fl, smc = cl.traces["fl_ideal"].options, cl.traces["smc_eq"].options
    return f"k₁ = {fl['k1']:g}, k₂ = {fl['k2']:g}; λ = {smc['lam']:g}, η = {smc['eta']:g}"


def _open(env_id: str) -> str:
    return next(n for n, (e, b, *_r) in closed_loop.RUNS.items() if e == env_id and b == "open-loop")


def _notes(s: Settings, prov: dict, cl_reason: str, cs, cl) -> list[tuple[str, list[str]]]:
    timing = [f"- {k}: {v:.1f} s" for k, v in prov["timings_s"].items()]
    return [
        ("Where the corrected model disagrees with the paper, and why", corrections(cs)),
        ("Slips in the paper met while reproducing it", PAPER_SLIPS),
        ("What was simulated (choices where the paper is silent)", _settings_notes(s, cl_reason, cl)),
        ("Provenance", [f"- command: `{prov['command']}`", f"- code: {prov['git']['commit']}"
                        f"{' (with uncommitted changes)' if prov['git'].get('dirty') else ''}",
                        f"- python {prov['python']}, " + ", ".join(f"{k} {v}" for k, v in prov["versions"].items()),
                        "- run time:"] + ["  " + t for t in timing] + ["- settings: `config.json`"]),
    ]
