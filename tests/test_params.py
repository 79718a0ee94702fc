"""Parameters: validation (ValueError naming the field), presets, round trips and the
derived numbers of docs/model.md §10."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from slidercrank_env.physics import PRESETS, SliderCrankParams

P = SliderCrankParams

POSITIVE = ["r", "l", "m_s", "EI", "rho_A", "m_c", "r_c", "E_a", "t_a", "w_a", "E_b", "w_b", "t_b",
            "torque_limit", "voltage_limit"]
NON_NEGATIVE = ["I_rotor", "zeta", "c_theta", "free_strain_per_volt"]
REAL = POSITIVE + NON_NEGATIVE + ["g", "x1", "x2"]


def _raises_naming(name: str, **overrides):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        P.paper(**overrides)


# ----- invalid values ---------------------------------------------------------

@pytest.mark.parametrize("name", POSITIVE)
@pytest.mark.parametrize("value", [0.0, -1e-3])
def test_non_positive_rejected(name, value):
    _raises_naming(name, **{name: value})


@pytest.mark.parametrize("name", ["zeta", "c_theta", "I_rotor", "free_strain_per_volt"])
def test_negative_rejected(name):
    _raises_naming(name, **{name: -1e-6})


@pytest.mark.parametrize("name", ["zeta", "c_theta", "I_rotor", "g"])
def test_zero_allowed_where_physical(name):
    assert getattr(P.paper(**{name: 0.0}), name) == 0.0


@pytest.mark.parametrize("name", REAL)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_rejected(name, value):
    _raises_naming(name, **{name: value})


@pytest.mark.parametrize("name", ["EI", "m_s", "zeta", "g", "x1"])
@pytest.mark.parametrize("value", ["0.2", None, [0.2], True])
def test_non_number_rejected(name, value):
    _raises_naming(name, **{name: value})


@pytest.mark.parametrize("name", ["r", "rho_A"])
def test_none_for_preset_derived_fields_rejected(name):
    _raises_naming(name, **{name: None})


def test_string_rho_a_names_field():
    _raises_naming("rho_A", rho_A="abc")


@pytest.mark.parametrize("r", [0.3, 0.31, 1.0])
def test_crank_not_shorter_than_rod_rejected(r):
    _raises_naming("r", r=r)


@pytest.mark.parametrize("x1, x2, name", [
    (0.1, 0.1, "x2"),      # x2 <= x1 (empty patch)
    (0.2, 0.1, "x2"),      # x2 < x1
    (0.015, 0.31, "x2"),   # past the rod's end
    (-0.01, 0.2, "x1"),    # before the rod's start
])
def test_patch_outside_rod_rejected(x1, x2, name):
    _raises_naming(name, x1=x1, x2=x2)


def test_patch_may_cover_whole_rod():
    p = P.paper(x1=0.0, x2=0.3)
    assert (p.x1, p.x2) == (0.0, 0.3)


@pytest.mark.parametrize("n", [0, -1, 1.5, 2.0, True, "2", None])
def test_bad_n_modes_rejected(n):
    _raises_naming("n_modes", n_modes=n)


@pytest.mark.parametrize("value", [1, 0, "yes", None])
def test_axial_load_must_be_bool(value):
    _raises_naming("axial_load", axial_load=value)


def test_unknown_keyword_rejected_everywhere():
    """Unknown keyword arguments: TypeError in Python's wording; unknown keys of a data dict: ValueError."""
    with pytest.raises(TypeError, match="got an unexpected keyword argument 'stifness'; valid: .*'EI'"):
        P.paper(stifness=1.0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'stifness'"):
        P.steel_strip(stifness=1.0)
    with pytest.raises(ValueError, match="unexpected keyword argument 'stifness'"):
        P.from_dict({"preset": "paper", "stifness": 1.0})
    with pytest.raises(TypeError, match=r"replace\(\) got an unexpected keyword argument 'stifness'"):
        P.paper().replace(stifness=1.0)


def test_unknown_preset_rejected():
    with pytest.raises(ValueError, match="preset"):
        P.from_dict({"preset": "aluminium"})


def test_replace_validates():
    with pytest.raises(ValueError, match=r"\bEI\b"):
        P.paper().replace(EI=-1.0)
    with pytest.raises(ValueError, match=r"\br\b"):
        P.paper().replace(r=0.5)


# ----- frozen, round trips, presets --------------------------------------------

def test_frozen():
    p = P.paper()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.EI = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.n_modes = 3


@pytest.mark.parametrize("params", [
    P.paper(), P.paper(n_modes=3, axial_load=True, g=9.81, EI=0.5),
    P.steel_strip(n_modes=2), P.steel_strip(axial_load=True, zeta=0.0),
], ids=["paper", "paper-custom", "steel", "steel-axial"])
def test_round_trip(params):
    d = params.to_dict()
    assert P.from_dict(d) == params
    assert P.from_dict(json.loads(json.dumps(d))) == params
    assert params.replace() == params
    assert set(d) == {f.name for f in dataclasses.fields(P)}


def test_from_dict_presets_and_defaults():
    assert P.from_dict(None) == P.paper()
    assert P.from_dict({}) == P.paper()
    assert P.from_dict({"preset": "steel_strip", "n_modes": 2}) == P.steel_strip(n_modes=2)
    assert P.from_dict({"n_modes": 3, "EI": 0.5}) == P.paper(n_modes=3, EI=0.5)
    assert set(PRESETS) == {"paper", "steel_strip"}


def test_crank_follows_r_unless_overridden():
    """Preset crank: a bar of the rod's section, m_c = rho_A r, r_c = r / 2."""
    p = P.paper(r=0.08)
    assert p.m_c == pytest.approx(p.rho_A * 0.08, rel=1e-15)
    assert p.r_c == pytest.approx(0.04, rel=1e-15)
    q = P.paper(r=0.08, m_c=2.0, r_c=0.01)
    assert (q.m_c, q.r_c) == (2.0, 0.01)


def test_hashable_and_equal_by_value():
    assert hash(P.paper(n_modes=2)) == hash(P.paper(n_modes=2))
    assert P.paper(n_modes=2) != P.paper(n_modes=3)


# ----- derived numbers: docs/model.md §10 --------------------------------------------

def test_paper_numbers():
    p = P.paper()
    assert p.rho_A == pytest.approx(7850 * math.pi * 0.02**2, rel=1e-12)
    assert p.rod_mass == pytest.approx(2.959, abs=5e-4)
    assert p.modal_mass == pytest.approx(p.rod_mass / 2, rel=1e-15)
    assert p.omega_1 == pytest.approx(15.615, abs=5e-4)
    assert p.omega_1 / (2 * math.pi) == pytest.approx(2.49, abs=5e-3)
    assert p.m_c == pytest.approx(0.986, abs=5e-4)
    assert p.r_c == 0.05
    assert p.I_c == pytest.approx(4.29e-3, abs=5e-6)
    assert p.gamma == pytest.approx(28.1, abs=0.05)
    assert p.c_V == pytest.approx(5.52e-5, rel=2e-3)
    assert p.piezo_gains[0] == pytest.approx(-1.141e-3, rel=1e-3)
    assert (p.torque_limit, p.voltage_limit) == (1.0, 1000.0)
    assert (p.g, p.zeta, p.c_theta, p.axial_load) == (0.0, 0.02, 1e-3, False)
    assert p.lam == pytest.approx(1 / 3, rel=1e-15)


def test_derived_formulas_follow_fields():
    """Derived quantities are recomputed from the fields (no stale copies)."""
    p = P.paper(n_modes=4, EI=0.8, l=0.4, r=0.1)
    i = np.arange(1, 5)
    np.testing.assert_allclose(p.omegas, (i * math.pi / 0.4) ** 2 * math.sqrt(0.8 / p.rho_A), rtol=1e-14)
    k = i * math.pi / 0.4
    np.testing.assert_allclose(p.piezo_gains, p.c_V * k * (np.cos(k * p.x2) - np.cos(k * p.x1)), rtol=1e-13)
    gamma = p.E_b * p.w_b * p.t_b / (p.E_a * p.w_a * p.t_a)
    c_V = p.E_a * p.w_a * p.t_a * p.t_b * gamma / (gamma + 6) * p.free_strain_per_volt
    assert p.c_V == pytest.approx(c_V, rel=1e-14)
    np.testing.assert_array_equal(p.midspan_shape, [1, 0, -1, 0])
    assert p.stable_step == pytest.approx(0.3 / p.omegas[-1], rel=1e-15)


def test_omega_scales_with_sqrt_ei():
    assert P.paper(EI=0.8).omega_1 == pytest.approx(2 * P.paper().omega_1, rel=1e-14)


def test_steel_strip_numbers():
    p = P.steel_strip()
    assert p.t_b == 0.843e-3
    assert p.rho_A == pytest.approx(0.1324, abs=5e-5)
    assert p.rod_mass == pytest.approx(0.040, abs=5e-4)
    assert p.omega_1 == pytest.approx(134.8, abs=0.05)
    assert p.EI == 0.2
