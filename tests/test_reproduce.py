"""The paper-reproduction machinery (``slidercrank reproduce``, reproduction/).

The claim checks run on the reduced grids of ``Settings.quick_settings()``; the model facts
they rest on are asserted here (resonance at Omega = 1, growth with crank length, a second
peak near 1/2, smaller amplitude with a stiffer rod, no slider-mass effect at imposed
speed, stability at Omega = 1), plus the simulation helpers against closed forms and the
CLI end to end.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from reproduction import closed_loop, constant_speed, open_loop
from reproduction.settings import Settings
from reproduction.simulate import (
    growth_rates,
    poincare,
    poincare_period,
    speed_bands,
    steady_amplitudes,
    transient_time,
)
from slidercrank_env.physics import SliderCrankParams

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
    from dataclasses import replace
    with pytest.raises(ValueError, match="figure_torque"):
        open_loop.compute(replace(QUICK, figure_torque=0.123))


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
