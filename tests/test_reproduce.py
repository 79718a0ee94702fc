"""The paper-reproduction machinery (``slidercrank reproduce``, reproduction/).

The claim checks run on the reduced grids of ``Settings.quick_settings()``; the model facts
they rest on are asserted here (resonance at Omega = 1, growth with crank length, a second
peak near 1/2, smaller amplitude with a stiffer rod, no slider-mass effect at imposed
speed, stability at Omega = 1), plus the simulation helpers against closed forms and the
CLI end to end. The report's generated sentences are held to the numbers they describe
(thresholds, ratios, proportionality, the small-deflection bound), on the computed scans
and on constructed ones that exercise each branch.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

from reproduction import closed_loop, constant_speed, open_loop
from reproduction.cli import corrections
from reproduction.report import ClaimCheck, ClaimCount, write_report
from reproduction.settings import Settings
from reproduction.simulate import (
    growth_rates,
    n_substeps,
    poincare,
    poincare_period,
    speed_bands,
    steady_amplitudes,
    transient_time,
)
from slidercrank_env.physics import SliderCrankModel, SliderCrankParams, substeps

QUICK = Settings.quick_settings()


@pytest.fixture(scope="module")
def speed_result():
    return constant_speed.compute(QUICK)


@pytest.fixture(scope="module")
def free_result():
    return open_loop.compute(QUICK)


# ----- simulation helpers -----------------------------------------------------------
def test_small_crank_amplitude_matches_linear_oscillator():
    """For lam -> 0 the rod is a damped oscillator forced by omega^2 (2r/pi) sin(omega t)."""
    p = SliderCrankParams.paper(r=0.003)
    Om = np.array([0.3, 0.7, 1.3])
    sr = steady_amplitudes(p, Om, transient_tc=16.0, revolutions=2.0)
    z = p.zeta
    linear = Om**2 * (2 * p.r / math.pi) / np.sqrt((1 - Om**2) ** 2 + (2 * z * Om) ** 2)
    np.testing.assert_allclose(sr.amplitude, linear, rtol=0.03)
    assert not sr.diverged.any() and not sr.unsettled.any()


def test_growth_rate_is_modal_decay_away_from_instability():
    p = SliderCrankParams.paper(r=0.003)
    mu = growth_rates(p, np.array([0.3, 1.0, 2.0]), horizon=10.0)
    np.testing.assert_allclose(mu, -p.zeta * p.omega_1, atol=0.03)


def test_growth_rate_detects_divergence_and_parametric_tongue():
    """Table 1 diverges above Omega ~ 4.2 (spin softening); r = 0.29 m has a tongue near 0.76."""
    mu = growth_rates(SliderCrankParams.paper(), np.array([3.5, 5.0]), horizon=10.0)
    assert mu[0] < 0 < mu[1]
    mu = growth_rates(SliderCrankParams.paper(r=0.29), np.array([0.6, 0.76]), horizon=10.0)
    assert mu[0] < 0 < mu[1]



def test_divergence_speed_is_the_mean_spin_softening():
    """<p^2> over a revolution, p = lam cos / sqrt(1 - lam^2 sin^2), by quadrature."""
    theta = np.linspace(0, 2 * math.pi, 20001)[:-1]
    for lam in (0.1, 1 / 3, 0.9):
        p2 = np.mean(lam**2 * np.cos(theta) ** 2 / (1 - lam**2 * np.sin(theta) ** 2))
        assert constant_speed.divergence_speed(lam) == pytest.approx(1 / math.sqrt(p2), rel=1e-9)


def test_poincare_period_recognises_periods():
    theta = np.linspace(0, 12 * 2 * math.pi, 12001)
    one = np.cos(theta)
    two = np.cos(theta / 2)
    drift = np.cos(theta * 0.9)
    assert poincare(theta, one).size == 12
    assert poincare_period(poincare(theta, one), 1.0) == 1
    assert poincare_period(poincare(theta, two), 1.0) == 2
    assert poincare_period(poincare(theta, drift), 1.0) == 0


def test_substeps_follow_the_physics_rule():
    """Slow crank: exactly physics.substeps; fast crank: the same omega h <= 0.3 at 2 omega, and minimal."""
    for n_modes in (1, 3):
        model = SliderCrankModel(SliderCrankParams.paper(n_modes=n_modes))
        for dt in (0.005, 0.25, 0.5):
            assert n_substeps(model, dt, 0.0) == substeps(model, dt)
            fast = 4.0 * float(model.params.omegas[-1])
            n = n_substeps(model, dt, fast)
            assert 2 * fast * dt / n <= 0.3 * (1 + 1e-12)
            assert n == 1 or 2 * fast * dt / (n - 1) > 0.3


def test_speed_bands_partition():
    Om = np.array([0.1, 2.5, 0.15, 0.3, 1.0, 0.21, 0.6])
    bands = speed_bands(Om)
    assert sorted(np.concatenate(bands).tolist()) == list(range(Om.size))
    for b in bands:
        assert Om[b].max() <= 2 * Om[b].min()


def test_bad_input_raises_naming_the_problem():
    p = SliderCrankParams.paper()
    with pytest.raises(ValueError, match="Omegas"):
        steady_amplitudes(p, [0.5, -1.0], 4.0, 1.0)
    with pytest.raises(ValueError, match="axial_load"):
        growth_rates(p.replace(axial_load=True), [0.5], 5.0)
    with pytest.raises(ValueError, match="zeta"):
        transient_time(p.replace(zeta=0.0), 8.0)
    with pytest.raises(ValueError, match="figure_torque"):
        open_loop.compute(replace(QUICK, figure_torque=0.123))
    with pytest.raises(ValueError, match="cl_steady_periods"):
        replace(QUICK, cl_steady_periods=0)
    with pytest.raises(ValueError, match="cl_steady_decays"):
        replace(QUICK, cl_steady_decays=-1.0)


# ----- claims at imposed speed (Figs. 5-7) ------------------------------------------
def test_frequency_response_peak_near_one(speed_result):
    check = constant_speed.claim_resonance_at_one(speed_result)
    assert check.holds, check.finding
    Om, _ = speed_result.curves["r=0.003"].peak()
    assert abs(Om - 1) <= 0.03


def test_peak_grows_with_crank_length(speed_result):
    assert constant_speed.claim_peak_grows_with_r(speed_result).holds
    small = speed_result.curves["r=0.003"].peak((0.8, 1.2))[1]
    big = speed_result.curves["r=0.1"].peak((0.8, 1.2))[1]
    assert big > 10 * small


def test_second_peak_near_half(speed_result):
    check = constant_speed.fact_second_resonance(speed_result)
    assert check.holds, check.finding


def test_slider_mass_drops_out_at_imposed_speed(speed_result):
    cv = speed_result.curves
    np.testing.assert_array_equal(cv["m_s=0.5"].amplitude, cv["m_s=5"].amplitude)
    assert not constant_speed.claim_slider_mass_frequency_response(speed_result).holds
    assert np.max(np.abs(cv["m_s=5,axial"].amplitude - cv["m_s=5"].amplitude) / cv["m_s=5"].amplitude) > 0.05


def test_rigidity_enters_only_through_omega_1(speed_result):
    a, b = speed_result.curves["EI=0.2"], speed_result.curves["EI=20"]
    np.testing.assert_allclose(a.amplitude, b.amplitude, rtol=constant_speed.SAME_RESPONSE)
    assert not constant_speed.claim_flexibility_frequency_response(speed_result).holds


def test_resonance_is_not_an_unstable_focus(speed_result):
    check = constant_speed.claim_unstable_focus(speed_result)
    assert not check.holds
    assert all(run.growth < -0.2 for run in speed_result.phase.values())


def test_critical_speed_falls_with_crank_length(speed_result):
    assert constant_speed.claim_instability_large_r(speed_result).holds
    check = constant_speed.claim_critical_speed_decreases(speed_result)
    assert check.holds, check.finding
    assert not constant_speed.claim_omega1_formula(speed_result).holds


# ----- the generated sentences against the numbers ----------------------------------
def _critical(r, critical, top=8.0):
    """A constructed critical-speed scan: unstable (mu = +1) from each critical speed up."""
    Om = np.round(np.arange(0.1, top + 1e-9, 0.01), 10)
    mu = np.where(Om[None, :] >= np.asarray(critical, dtype=float)[:, None], 1.0, -1.0)
    p = SliderCrankParams.paper()
    return constant_speed.Critical(np.asarray(r, dtype=float), Om, mu, p.omega_1, p.l)


def _stated(pattern: str, text: str) -> list[float]:
    return [float(x) for x in re.findall(pattern, text)]


def _thresholds(res) -> dict[str, list[float]]:
    """Every crank length at which a report sentence says the Omega ~ 1 instability begins."""
    focus = constant_speed.claim_unstable_focus(res).finding
    critical = constant_speed.claim_critical_speed_decreases(res).finding
    note = next(n for n in corrections(res) if "Unstable focus" in n)
    return {"focus": _stated(r"instability only for r ≥ ([\d.]+) m", focus),
            "critical": _stated(r"From r = ([\d.]+) m the principal parametric tongue", critical),
            "corrections": _stated(r"for r ≥ ([\d.]+) m, the principal parametric tongue", note)}


def test_instability_onset_is_stated_once_and_from_the_scan(speed_result):
    """One threshold in r, the scan's: the shortest crank whose critical speed is the tongue's."""
    cr = speed_result.critical
    onset = cr.tongue_onset
    assert np.isfinite(onset)
    i = int(np.flatnonzero(cr.r == onset)[0])
    assert cr.critical[i] < 1.0
    assert np.all(~np.isfinite(cr.critical[:i]) | (cr.critical[:i] >= constant_speed.TONGUE_BELOW * cr.estimate[:i]))
    for where, values in _thresholds(speed_result).items():
        assert values == [float(f"{onset:.3g}")], (where, values)
    moved = replace(speed_result, critical=_critical([0.06, 0.1, 0.2, 0.25], [7.1, 4.2, 0.9, 0.8]))
    for where, values in _thresholds(moved).items():
        assert values == [0.2], (where, values)


def test_stable_short_cranks_are_attributed_to_the_scan_bound(speed_result):
    """The quick scan's r = 0.05 m has no unstable speed only because its divergence lies above the scan."""
    cr = speed_result.critical
    stable = np.isnan(cr.critical)
    assert stable.any()
    top = cr.Omega[-1]
    assert np.all(cr.estimate[stable] > top)
    text = constant_speed.claim_instability_large_r(speed_result).finding
    assert "stable for r ≤" not in text
    assert f"only because the scan stops at Ω = {top:g}" in text
    assert f"{cr.estimate[stable].min():.3g}" in text
    inside = replace(speed_result, critical=_critical([0.02, 0.1, 0.2], [np.inf, 4.2, 0.9], top=30.0))
    text = constant_speed.claim_instability_large_r(inside).finding
    assert "only because the scan stops" not in text and "although the divergence estimate lies inside" in text


def test_critical_speeds_called_matching_only_where_they_match(speed_result):
    """'matches the estimate' only over the crank lengths whose ratio is within MATCHES of 1."""
    est = constant_speed.divergence_speed(np.array([0.06, 0.1, 0.14]) / 0.3)
    for res in (speed_result,
                replace(speed_result, critical=_critical([0.06, 0.1, 0.14], [est[0], est[1], 0.94])),
                replace(speed_result, critical=_critical([0.06, 0.1], [0.7 * est[0] + 0.8, est[1]]))):
        cr = res.critical
        text = constant_speed.claim_critical_speed_decreases(res).finding
        assert "close to" not in text
        for lo, hi in re.findall(r"matches the spin-softening divergence estimate \(ratio ([\d.]+)-?([\d.]*)\)", text):
            for x in (lo, hi or lo):
                assert abs(float(x) - 1.0) <= constant_speed.MATCHES, text
        ratio = cr.critical / cr.estimate
        div = np.isfinite(cr.critical) & ~cr.tongue
        if div.any() and np.any(np.abs(ratio[div] - 1) > constant_speed.MATCHES):
            assert "departs from" in text and "matches" not in text
    text = constant_speed.claim_critical_speed_decreases(
        replace(speed_result, critical=_critical([0.06, 0.1, 0.14], [est[0], est[1], 0.94]))).finding
    assert "matches" in text and "0.32 × the estimate" in text


def _with_peaks(res, rs, peaks):
    """The result with constructed Omega ~ 1 peaks (peaks [m] at Omega = 1) for crank lengths rs."""
    curves = dict(res.curves)
    for r, a in zip(rs, peaks):
        p = SliderCrankParams.paper(r=r)
        Om = np.array([0.9, 1.0, 1.1])
        curves[f"r={r:g}"] = constant_speed.Curve(f"r = {r:g} m", p, Om, np.array([0.5, 1.0, 0.5]) * a,
                                                  np.zeros(3, bool), np.zeros(3, bool))
    return replace(res, settings=replace(res.settings, fr_crank_lengths=tuple(rs)), curves=curves)


def test_peak_growth_sentence_follows_peak_over_r(speed_result):
    """'Proportional' only while peak/r stays within PROPORTIONAL; the faster growth is quantified."""
    rs = (0.003, 0.01, 0.03, 0.1)
    res = _with_peaks(speed_result, rs, [0.0477, 0.159, 0.477, 3.21])
    text = constant_speed.claim_peak_grows_with_r(res).finding
    assert "about proportional" not in text
    assert _stated(r"Proportional to r up to r = ([\d.]+) m", text) == [0.03]
    assert "At r = 0.1 m" in text and f"{3.21 / 0.1 / (0.0477 / 0.003):.2g}× the proportional value" in text
    rs_q, _om, peaks = constant_speed.resonance_peaks(speed_result)
    per_r = peaks / rs_q
    text = constant_speed.claim_peak_grows_with_r(speed_result).finding
    upto = constant_speed.proportional_up_to(rs_q, peaks)
    assert np.all(np.abs(per_r[rs_q <= upto] / per_r[0] - 1) <= constant_speed.PROPORTIONAL)
    if upto == rs_q[0]:
        assert "Not proportional" in text
    else:
        assert _stated(r"Proportional to r up to r = ([\d.]+) m", text) == [upto]


def test_small_deflection_sentence_names_the_first_crank_beyond_l_over_10(speed_result):
    """The bound l/10 = 30 mm: stated from the first crank length whose peak passes it."""
    rs = (0.003, 0.01, 0.03, 0.1)
    for peaks, first in (([0.0477, 0.159, 0.477, 3.21], "already at r = 0.003 m"),
                         ([0.01, 0.02, 0.477, 3.21], "from r = 0.03 m")):
        res = _with_peaks(speed_result, rs, peaks)
        assert f"exceed l/10 = 30 mm {first}" in constant_speed.claim_peak_grows_with_r(res).finding
    res = _with_peaks(speed_result, rs, [0.01, 0.02, 0.025, 0.029])
    assert "Every peak stays below l/10" in constant_speed.claim_peak_grows_with_r(res).finding
    rs_q, _om, peaks = constant_speed.resonance_peaks(speed_result)
    first = rs_q[peaks > speed_result.critical.l / 10][0]
    text = constant_speed.claim_peak_grows_with_r(speed_result).finding
    assert (f"already at r = {first:g} m" if first == rs_q[0] else f"from r = {first:g} m") in text


# ----- claims under constant torque (Figs. 2-4, 9) ----------------------------------
def test_larger_EI_gives_smaller_amplitude(free_result):
    check = open_loop.claim_flexibility_amplitude(free_result)
    assert check.holds, check.finding
    assert open_loop.claim_crank_length_amplitude(free_result).holds


def test_constant_torque_runs_are_predictable(free_result):
    for case in open_loop.CASES:
        assert np.all(free_result.steady[case].separation < 1e-4)
    assert not open_loop.claim_slider_mass_unpredictable(free_result).holds


def test_every_claim_returns_a_complete_check(speed_result, free_result):
    checks = [c(speed_result) for c in constant_speed.SECTION_3 + constant_speed.SECTION_34 + constant_speed.BEYOND]
    checks += [c(free_result) for c in open_loop.SECTION_3 + open_loop.SECTION_4 + open_loop.SECTION_5]
    for c in checks:
        assert c.claim and c.finding and isinstance(c.holds, bool) and c.figure.endswith(".png")
        assert not re.search(r"\bnan\b", c.finding), c.finding


# ----- closed loop (Figs. 10-13) ------------------------------------------------------
def test_sliding_mode_chatters_and_equivalent_control_fixes_it():
    res = closed_loop.ClosedLoopResult(QUICK, {n: closed_loop.rollout(n, QUICK)
                                                for n in ("smc_sign", "smc_eq", "open_cs")})
    assert closed_loop.claim_smc_chatters(res).holds
    assert closed_loop.claim_smc_equivalent(res).holds
    assert closed_loop.chatter(res.traces["smc_sign"])["jump"] > 10 * closed_loop.chatter(res.traces["smc_eq"])["jump"]


def test_closed_loop_runs_through_the_protocol_rollout(monkeypatch):
    """closed_loop.rollout is one call of evaluation.rollout; the trace is its trajectory after the reset state."""
    import gymnasium as gym

    import baselines
    from slidercrank_env import evaluation

    calls = []
    protocol = evaluation.rollout

    def counted(*args, **kwargs):
        calls.append(args)
        return protocol(*args, **kwargs)

    monkeypatch.setattr(evaluation, "rollout", counted)
    tr = closed_loop.rollout("fl_ideal", QUICK, seed=1)
    assert len(calls) == 1
    kw = closed_loop.env_kwargs(QUICK, True)
    env = gym.make(closed_loop.V0, max_episode_steps=len(tr.t) - 1, **kw)
    _obs, info = env.reset(seed=1)
    ref = protocol(baselines.make("fl", closed_loop.V0, kw, switch_on=QUICK.cl_switch_on), env, 1)
    env.close()
    assert tr.t[0] == 0.0 and tr.theta[0] == info["theta"]
    for name in ("t", "theta", "theta_dot", "w_mid", "torque", "voltage"):
        np.testing.assert_array_equal(getattr(tr, name)[1:], getattr(ref, name))
    np.testing.assert_array_equal(tr.q[1:], ref.q)


def _steady(rms_mm, before_mm=None):
    rms = 1e-3 * rms_mm
    return closed_loop.SteadyState(rms=rms, rms_before=1e-3 * (before_mm or rms_mm), peak=2 * rms, rms_first=rms,
                                   settled_after=1.0, periods=5, horizon=48.0, saturation=0.8)


def test_near_optimum_row_compares_steady_rms_with_the_periodic_optimum():
    steady = {"fl_steady": _steady(8.4), "smc_eq_steady": _steady(9.0), "open_steady": _steady(10.4)}
    res = closed_loop.ClosedLoopResult(QUICK, {}, {}, steady, {"rms_w_mm": 8.0})
    check = closed_loop.fact_near_optimum(res)
    assert not check.holds                       # 9.0 mm is 12 % above 8.0 mm
    assert "8 mm" in check.finding and "8.4 mm (+5%)" in check.finding and "9 mm (+12%)" in check.finding
    steady["smc_eq_steady"] = _steady(8.6)
    assert closed_loop.fact_near_optimum(res).holds
    assert closed_loop.fact_near_optimum(replace(res, optimum=None)) is None


def test_steady_state_is_measured_over_whole_crank_periods():
    tr = closed_loop.rollout("open_steady", QUICK, seed=0, horizon=closed_loop.steady_horizon(QUICK))
    st = closed_loop.steady_state(tr, QUICK)
    period = closed_loop.crank_period(QUICK, tr.omega_1)
    n = int(round(QUICK.cl_steady_periods * period / tr.dt))
    assert abs(n * tr.dt - QUICK.cl_steady_periods * period) <= tr.dt / 2
    assert st.rms == pytest.approx(math.sqrt(np.mean(tr.w_mid[-n:] ** 2)), rel=1e-12)
    assert st.change < 1e-2 and st.saturation == 0.0
    t_end, per_period = closed_loop.period_rms(tr, period)
    assert np.all(np.diff(t_end) == pytest.approx(period, abs=tr.dt))
    assert st.settled_after == 0.0 and np.all(np.abs(per_period / st.rms - 1) <= closed_loop.SETTLE_BAND)
    assert tr.t[-1] == pytest.approx(closed_loop.steady_horizon(QUICK), abs=tr.dt)
    short = closed_loop.rollout("open_steady", QUICK, seed=0, horizon=1.5 * period)
    with pytest.raises(ValueError, match="tr:"):
        closed_loop.steady_state(short, QUICK)


def test_headline_counts_the_papers_claims_only(tmp_path):
    def row(holds):
        return ClaimCheck("claim", "finding", holds, None)

    paper = [("§3", [row(True), row(False)]), ("§4", [row(True)])]
    beyond = [("Beyond the paper", [row(False), row(False), row(True)])]
    count = write_report(tmp_path / "REPORT.md", ["# t"], paper, beyond, [], [])
    assert count == ClaimCount(2, 3, 1, 3)
    text = (tmp_path / "REPORT.md").read_text()
    assert "**2 of the paper's 3 checked claims hold in the model; 1 do not. Beyond the paper: 1 of 3" in text


# ----- the command line -------------------------------------------------------------
def test_cli_quick_end_to_end(tmp_path):
    from benchmark.cli import main

    assert main(["reproduce", "--out", str(tmp_path), "--quick", "--no-progress"]) == 0
    report = (tmp_path / "REPORT.md").read_text()
    figures = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(figures) >= 14
    for name in figures:
        assert (tmp_path / name).with_suffix(".svg").exists()
        assert f"]({name})" in report
    assert "ω₁ = EIπ⁴/(ρAL⁴)" in report and "| **no** |" in report and "| yes |" in report
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["settings"]["quick"] is True
    claims = config["claims"]
    beyond = report[report.index("## Beyond the paper"):report.index("## Where the corrected model")]
    rows = [ln for ln in report.splitlines() if ln.startswith("| ") and ln.endswith(("| yes |", "| **no** |"))]
    assert claims["beyond_total"] == beyond.count("| yes |") + beyond.count("| **no** |")
    assert claims["paper_total"] + claims["beyond_total"] == len(rows)
    assert claims["paper_held"] == sum(r.endswith("| yes |") for r in rows) - beyond.count("| yes |")
    assert f"**{ClaimCount(**claims).headline}**" in report
