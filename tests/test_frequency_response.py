"""``slidercrank frequency-response`` on reduced grids: outputs, reference curves, failures."""

from __future__ import annotations

import csv
import json
import shutil

import numba
import numpy as np
import pytest

import baselines
from benchmark import frequency_response as F
from benchmark.cli import main as cli
from benchmark.policy_sets import RowwisePolicy, agent_run, select
from benchmark.reporting import readme_markers

SHORT = F.SteadyState(settle_decays=0.5, min_window_s=0.5)


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_cli_writes_csv_json_figure_and_marks_failures(tmp_path):
    out = tmp_path / "fr"
    rc = cli(["frequency-response", "--policies", "open-loop", "fl", "--speeds", "0.25,0.4,0.5",
              "--settle-decays", "0.5", "--window", "0.5", "--optimum-step", "0.25", "--out", str(out),
              "--no-progress"])
    assert rc == 0
    rows = _rows(out / "frequency_response.csv")
    assert tuple(rows[0]) == F.COLUMNS
    names = {r["policy"] for r in rows}
    optimum = {F.OPTIMUM_REFERENCE, F.BEST_RETURN_REFERENCE}
    assert names == {"open-loop", "fl", F.OPEN_LOOP_REFERENCE} | optimum
    for r in rows:
        assert np.isfinite(float(r["rms_w_mm"])) and float(r["peak_w_mm"]) >= float(r["rms_w_mm"]) > 0
    by = {(r["policy"], float(r["omega_ratio"])): r for r in rows}
    # the open loop's steady orbit at Omega = 0.5 is beyond l/10: a failure, kept and flagged
    assert by[("open-loop", 0.5)]["failed"] == "1" and float(by[("open-loop", 0.5)]["failure_time_s"]) > 0
    assert by[("open-loop", 0.4)]["failed"] == "0"
    assert float(by[("open-loop", 0.5)]["peak_w_mm"]) > 30.0
    data = json.loads((out / "frequency_response.json").read_text())
    assert data["omega_ratio"] == [0.25, 0.4, 0.5]
    assert data["software"]["numba"] == numba.__version__
    assert {c["name"] for c in data["curves"]} == names
    assert not data["notices"]
    assert (out / "frequency_response.png").stat().st_size > 10_000
    # the floors of the steady states, below the rod's open-loop orbit at the 1/2 resonance
    assert (F.OPTIMUM_REFERENCE, 0.4) not in by  # only at multiples of --optimum-step
    assert float(by[(F.OPTIMUM_REFERENCE, 0.5)]["rms_w_mm"]) < float(by[(F.OPEN_LOOP_REFERENCE, 0.5)]["rms_w_mm"])
    best, floor = by[(F.BEST_RETURN_REFERENCE, 0.25)], by[(F.OPTIMUM_REFERENCE, 0.25)]
    assert float(best["return_per_episode"]) > float(floor["return_per_episode"])  # the RMS floor pays in voltage
    assert float(best["rms_w_mm"]) > float(floor["rms_w_mm"])
    # both gaps, against the references at that speed only
    fl = by[("fl", 0.25)]
    assert fl["failed"] == "0" and float(fl["return_gap_pct"]) > 0 and float(fl["rms_gap_pct"]) > 0
    assert by[("fl", 0.4)]["return_gap_pct"] == "nan"
    table = (out / "speed_range.md").read_text()
    assert "| `fl` |" in table and "| `open-loop` |" in table and F.BEST_RETURN_REFERENCE not in table.split("\n\n")[-1]
    assert float(fl["return_gap_pct"]) == pytest.approx(
        100 * (float(best["return_per_episode"]) - float(fl["return_per_episode"]))
        / abs(float(best["return_per_episode"])), rel=1e-9)


def test_free_crank_return_gap_is_to_the_reference_curve(tmp_path):
    out, readme = tmp_path / "fr", tmp_path / "README.md"
    start, end = readme_markers("free-crank speed range")
    readme.write_text(f"intro\n{start}\nold\n{end}\nrest\n")
    rc = cli(["frequency-response", "--env", "SliderCrank-v0", "--policies", "mpc", "pi-dvf", "--speeds", "0.25,0.4,0.5",
              "--settle-decays", "0.5", "--window", "0.5", "--optimum-step", "0.05", "--out", str(out),
              "--readme", str(readme), "--no-progress"])
    assert rc == 0
    by = {(r["policy"], float(r["omega_ratio"])): r for r in _rows(out / "frequency_response.csv")}
    # the reference runs over the speed range only, and holds the speed better than the PI loop
    assert (F.FREE_CRANK_REFERENCE, 0.5) not in by
    for om in (0.25, 0.4):
        ref, pi, mpc = by[(F.FREE_CRANK_REFERENCE, om)], by[("pi-dvf", om)], by[("mpc", om)]
        assert ref["kind"] == "reference" and float(ref["speed_err_pct"]) < float(pi["speed_err_pct"])
        assert float(pi["return_gap_pct"]) == pytest.approx(
            100 * (float(ref["return_per_episode"]) - float(pi["return_per_episode"]))
            / abs(float(ref["return_per_episode"])), rel=1e-9)
        assert float(pi["return_gap_pct"]) > 20 and abs(float(mpc["return_gap_pct"])) < 5
        assert float(pi["rms_gap_pct"]) > 0  # the RMS floor of the same rod at the imposed speed
    assert by[("pi-dvf", 0.5)]["return_gap_pct"] == "nan"
    table = (out / "speed_range.md").read_text()
    assert "to the reference at each speed" in table and "| `pi-dvf` |" in table and "| `mpc` |" in table
    text = readme.read_text()
    assert "old" not in text and "| `pi-dvf` |" in text and text.endswith(f"{end}\nrest\n")


def test_periodic_best_return_without_effort_and_rate_is_the_rms_floor():
    from baselines.optimum import periodic_optimum

    free = {"reward_weights": {"effort": 0.0, "rate": 0.0}}
    rms = periodic_optimum(0.3, free, max_steps=200)
    best = periodic_optimum(0.3, free, max_steps=200, objective="return")
    assert best["rms_w_mm"] == pytest.approx(rms["rms_w_mm"], rel=1e-7)
    assert best["return_per_episode"] == pytest.approx(rms["return_per_episode"], rel=1e-7)
    charged = periodic_optimum(0.3, max_steps=200, objective="return")
    assert charged["return_per_episode"] < best["return_per_episode"]  # effort and rate cost something
    assert charged["return_per_episode"] > periodic_optimum(0.3, max_steps=200)["return_per_episode"]


def test_env_open_loop_settles_onto_the_rod_reference():
    """Two independent routes to the open-loop steady state: the env (started on the
    tabulated orbit) and the compiled model from a straight rod. After five decay times the
    start's transient is under exp(-5) < 1 %."""
    ratios = np.array([0.3, 0.4])
    protocol = F.SteadyState(settle_decays=5.0, min_window_s=2.0)
    env = F.sweep_policy(baselines.make("open-loop", "SliderCrankConstantSpeed-v0"), "SliderCrankConstantSpeed-v0",
                         {}, ratios, protocol)
    rod = F.open_loop_reference("SliderCrankConstantSpeed-v0", {}, ratios, protocol)
    assert not env.failed.any() and not rod.failed.any()
    np.testing.assert_allclose(env.rms_w_mm, rod.rms_w_mm, rtol=0.01)
    np.testing.assert_allclose(env.peak_w_mm, rod.peak_w_mm, rtol=0.01)


def test_rod_reference_shows_the_resonances_near_one_half_and_one():
    ratios = np.array([0.3, 0.4, 0.45, 0.5, 0.55, 0.6, 0.7, 0.8])
    rod = F.open_loop_reference("SliderCrankConstantSpeed-v0", {}, ratios, F.SteadyState(min_window_s=1.0))
    low = ratios <= 0.6
    assert ratios[low][np.argmax(rod.rms_w_mm[low])] == 0.5
    assert rod.rms_w_mm[5] < rod.rms_w_mm[6] < rod.rms_w_mm[7]  # rising towards Omega = 1


def test_free_crank_reports_the_speed_error(tmp_path):
    out = tmp_path / "v0"
    rc = cli(["frequency-response", "--env", "SliderCrank-v0", "--policies", "pi-dvf", "open-loop",
              "--speeds", "0.25", "--settle-decays", "0.5", "--window", "0.5", "--no-references",
              "--out", str(out), "--no-progress"])
    assert rc == 0
    rows = {r["policy"]: r for r in _rows(out / "frequency_response.csv")}
    assert set(rows) == {"pi-dvf", "open-loop"}
    # the open loop's constant torque c_theta omega_ref cannot hold the speed; the PI loop does
    assert float(rows["open-loop"]["speed_err_pct"]) > 5 * float(rows["pi-dvf"]["speed_err_pct"]) > 0
    assert abs(float(rows["pi-dvf"]["mean_speed_ratio"]) - 1) < 0.05


def test_rowwise_adapter_equals_the_batched_policy():
    ratios = np.array([0.2, 0.35])
    policy = baselines.make("pi-dvf", "SliderCrankConstantSpeed-v0")
    batched = F.sweep_policy(policy, "SliderCrankConstantSpeed-v0", {}, ratios, SHORT)
    rowwise = F.sweep_policy(RowwisePolicy(policy), "SliderCrankConstantSpeed-v0", {}, ratios, SHORT)
    np.testing.assert_array_equal(batched.rms_w_mm, rowwise.rms_w_mm)
    np.testing.assert_array_equal(batched.peak_w_mm, rowwise.peak_w_mm)


def test_default_grid_and_speed_parsing():
    grid = F.default_speeds()
    assert grid[0] == pytest.approx(0.1) and grid[-1] == pytest.approx(1.1)
    steps = np.diff(grid)
    near = (np.abs(grid[:-1] - 0.5) < 0.05) | (np.abs(grid[:-1] - 1.0) < 0.05)
    assert steps[near].max() <= 0.0101 and steps[~near].max() >= 0.049
    np.testing.assert_allclose(F.parse_speeds("0.1:0.3:0.1"), [0.1, 0.2, 0.3])
    np.testing.assert_allclose(F.parse_speeds("0.4,0.2"), [0.2, 0.4])
    np.testing.assert_allclose(F.optimum_speeds(grid, 0.05), np.round(np.arange(0.1, 1.1001, 0.05), 4))
    np.testing.assert_array_equal(F.optimum_speeds(grid, 0), grid)
    np.testing.assert_array_equal(F.optimum_speeds(np.array([0.33]), 0.05), [0.33])
    for bad in ("0.3:0.1:0.1", "0:1:0.5", "a,b", "0.1:1:0"):
        with pytest.raises(ValueError, match="speeds"):
            F.parse_speeds(bad)
    with pytest.raises(ValueError, match="settle_decays"):
        F.SteadyState(settle_decays=0)


def test_unregistered_and_unknown_policies():
    entries, notices = select(["open-loop", "mpc"], "SliderCrankConstantSpeed-v0")
    names = [e.name for e in entries]
    if "mpc" in baselines.BASELINES:
        assert "mpc" in names
    else:
        assert names == ["open-loop"] and "mpc" in notices[0]
    with pytest.raises(ValueError, match="policies"):
        select(["no-such-controller"], "SliderCrankConstantSpeed-v0")
    entries, notices = select(["open-loop", "fl"], "SliderCrankConstantSpeed-v0", exclude=["fl", "nope"])
    assert [e.name for e in entries] == ["open-loop"] and "nope" in notices[-1]
    with pytest.raises(ValueError, match="exclude"):
        select(["fl"], "SliderCrankConstantSpeed-v0", exclude=["fl"])
    with pytest.raises(ValueError, match="does not apply"):
        select(["smc-eq"], "SliderCrank-v0")


def test_folder_of_seed_runs_runs_one_seed(tmp_path):
    pytest.importorskip("stable_baselines3")
    from agents.policy import shipped_agents, shipped_run

    source = shipped_run(next(p for p in shipped_agents() if p.name == "ppo_constant_speed"))
    multi = tmp_path / "ppo_multi"
    for seed in (0, 1):
        shutil.copytree(source, multi / f"seed{seed}")
    run, how = agent_run(multi)
    assert run.parent == multi and run.name in ("seed0", "seed1") and how
    entries, _ = select([str(multi)], "SliderCrankConstantSpeed-v0")
    assert entries[0].name == "ppo_multi" and entries[0].kind == "agent"
    one_seed, _ = select([str(multi / "seed1")], "SliderCrankConstantSpeed-v0")
    assert one_seed[0].name == "ppo_multi_seed1" and one_seed[0].spec == str(multi / "seed1")  # not just "seed1"
    curve = F.sweep_entries(entries, "SliderCrankConstantSpeed-v0", np.array([0.4]), SHORT, progress=False)[0]
    assert np.isfinite(curve.rms_w_mm).all() and not curve.failed.any()
    with pytest.raises(ValueError, match="trained on"):
        select([str(multi)], "SliderCrank-v0")


def test_the_sweep_tells_a_planner_its_episodes_never_end():
    from benchmark.policy_sets import PolicyEntry

    mpc = PolicyEntry("mpc", "mpc", "baseline")
    assert mpc.build("SliderCrank-v0", endless=True).episode_steps is None
    assert mpc.build("SliderCrank-v0").episode_steps == 500  # the protocol's episodes: planned to their end
    assert PolicyEntry("fl", "fl", "baseline").build("SliderCrank-v0", endless=True).name == "fl"
