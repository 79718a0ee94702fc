"""``slidercrank robustness`` on a reduced grid: outputs, the score, and that a perturbation
reaches the plant only (the task and the controllers' models stay nominal)."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest

import slidercrank_env  # noqa: F401
from benchmark import robustness as R
from benchmark.cli import main as cli
from benchmark.policy_sets import PolicyEntry
from slidercrank_env.physics import SliderCrankParams

CS = "SliderCrankConstantSpeed-v0"


def test_cli_reduced_grid_writes_tables_score_and_heatmap(tmp_path):
    out = tmp_path / "rob"
    rc = cli(["robustness", "--policies", "open-loop", "pi-dvf", "--params", "EI", "c_theta", "--factors", "0.8",
              "1.0", "--noise", "0.01", "--delays", "2", "--no-corners", "--episodes", "1", "--out", str(out),
              "--no-progress"])
    assert rc == 0
    with open(out / "robustness.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == R.COLUMNS
    assert len(rows) == 2 * 7  # nominal + 2 fields x 2 factors + noise + delay, per policy
    by = {(r["policy"], r["condition"]): r for r in rows}
    for r in rows:
        assert np.isfinite(float(r["rms_w_mm"])) and 0 <= float(r["failure_rate"]) <= 1
    for policy in ("open-loop", "pi-dvf"):
        assert float(by[(policy, "nominal")]["rms_ratio"]) == 1.0
        # factor 1 is the nominal plant, seed for seed: it scores itself
        assert float(by[(policy, "EI x1")]["rms_w_mm"]) == float(by[(policy, "nominal")]["rms_w_mm"])
        assert by[(policy, "EI x1")]["ok"] == "1"
        # at imposed crank speed the bearing loss only changes the drive torque
        assert float(by[(policy, "c_theta x0.8")]["rms_ratio"]) == 1.0
    # a softer rod moves 0.4 omega_1 towards the 1/2 resonance: the open loop fails there
    assert by[("open-loop", "EI x0.8")]["failure_rate"] == "1.0" and by[("open-loop", "EI x0.8")]["ok"] == "0"
    # the delay reaches the feedback loop, not the open loop (zero voltage)
    assert float(by[("open-loop", "delay 2")]["rms_ratio"]) == 1.0
    assert float(by[("pi-dvf", "delay 2")]["rms_ratio"]) != 1.0
    data = json.loads((out / "robustness.json").read_text())
    assert data["score_definition"] == R.SCORE_DEFINITION
    assert data["software"]["numpy"] == np.__version__ and data["software"]["python"].startswith("3.")
    for p in data["policies"]:
        assert 0.0 <= p["score"] <= 1.0
        ok = [c["ok"] for c in p["conditions"] if c["group"] != "nominal"]
        assert p["score"] == pytest.approx(sum(ok) / len(ok))
    assert R.SCORE_DEFINITION in (out / "robustness.md").read_text()
    assert (out / "robustness.png").stat().st_size > 10_000
    assert (out / "robustness_regret.png").stat().st_size > 10_000
    # the regret: a plant-aware floor that no policy beats, the ranking's score its mean
    assert data["regret_definition"] == R.REGRET_DEFINITION
    for r in rows:
        assert float(r["floor_return"]) >= float(r["return"]) and float(r["regret_pct"]) >= 0
    for p in data["policies"]:
        assert p["regret_score_pct"] == pytest.approx(sum(c["regret_pct"] for c in p["conditions"]) / 7)
    assert [p["name"] for p in data["policies"]] == ["open-loop", "pi-dvf"]
    text = (out / "robustness.md").read_text()
    assert text.index("| pi-dvf |") < text.index("| open-loop |")  # ranked by regret: pi-dvf damps, open loop fails
    # the perturbed floor is the perturbed plant's: a softer rod near resonance costs the floor too
    floor = {c: float(by[("pi-dvf", c)]["floor_return"]) for c in ("nominal", "EI x0.8", "delay 2", "noise 0.01")}
    assert floor["EI x0.8"] < floor["nominal"] and floor["noise 0.01"] == floor["nominal"]
    assert floor["delay 2"] <= floor["nominal"]


def test_the_mpc_is_near_the_floor_on_the_nominal_plant_and_no_policy_beats_any_floor():
    grid = [R.NOMINAL, R.Condition("EI x0.8", "EI", {"EI": 0.8}), R.Condition("delay 1", "delay", action_delay=1)]
    floors = R.plant_floors(CS, grid, {"omega_ref": 0.4}, [1000, 1001])
    rows = {}
    for name in ("mpc", "best-return"):
        result = R.evaluate_policy(PolicyEntry(name, name, "baseline"), CS, grid, 0.4, [1000, 1001], floors=floors)
        rows[name] = {r["condition"]: r for r in result.rows}
        assert all(r["regret_pct"] >= -1e-9 for r in result.rows)
    assert rows["mpc"]["nominal"]["regret_pct"] <= 2.0
    assert rows["best-return"]["nominal"]["regret_pct"] == pytest.approx(0.0, abs=1e-9)  # given the same plant
    assert rows["mpc"]["EI x0.8"]["regret_pct"] > rows["mpc"]["nominal"]["regret_pct"]  # its model is now wrong


def test_nominal_plant_scores_one():
    entry = PolicyEntry("pi-dvf", "pi-dvf", "baseline")
    grid = [R.NOMINAL, R.Condition("EI x1", "EI", {"EI": 1.0}), R.Condition("zeta x1", "zeta", {"zeta": 1.0})]
    result = R.evaluate_policy(entry, CS, grid, 0.4, [1000])
    assert result.score == 1.0
    with pytest.raises(ValueError, match="nominal"):
        R.evaluate_policy(entry, CS, grid[1:], 0.4, [1000])


def test_perturbation_reaches_the_plant_only():
    nominal = SliderCrankParams.paper()
    cond = R.Condition("EI x0.7", "EI", {"EI": 0.7})
    kwargs = cond.env_kwargs({"omega_ref": 0.4})
    env = gym.make(CS, **kwargs)
    _obs, info = env.reset(seed=0)
    plant = env.unwrapped.episode_params
    assert plant.EI == pytest.approx(0.7 * nominal.EI) and plant.m_s == nominal.m_s
    assert env.unwrapped.params == nominal
    # the task is unchanged: the speed is 0.4 times the NOMINAL omega_1 in rad/s
    assert info["omega_ref"] == pytest.approx(0.4 * nominal.omega_1)
    assert plant.omega_1 < nominal.omega_1
    env.close()
    controller = PolicyEntry("fl", "fl", "baseline").build(CS)
    assert controller.nominal_params == nominal


def test_grid_and_bad_input():
    grid = R.default_grid()
    assert grid[0] == R.NOMINAL and sum(c.nominal for c in grid) == 1
    assert len(grid) == 1 + len(R.PERTURBED) * len(R.FACTORS) + len(R.corners()) + len(R.NOISE_LEVELS) + len(R.DELAYS)
    assert {c.group for c in grid} == {"nominal", *R.PERTURBED, "corner", "noise", "delay"}
    with pytest.raises(ValueError, match="params"):
        R.default_grid(params=("rho_A",))
    with pytest.raises(ValueError, match="factors"):
        R.Condition("x", "corner", {"l": 1.1}).env_kwargs({})
