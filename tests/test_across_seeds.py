"""Across-seed statistics of a comparison: IQM rows, the median seed, files and figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import baselines
from benchmark import across_seeds, stats
from slidercrank_env import evaluation as E

ENV = "SliderCrankConstantSpeed-v0"
SHORT = {"max_episode_steps": 30}


@pytest.fixture(scope="module")
def evaluations():
    seeds = E.default_seeds(3)
    return {name: E.evaluate(baselines.make(name, ENV, SHORT), ENV, SHORT, seeds=seeds, name=name)
            for name in ("open-loop", "pi-dvf", "fl", "optimum")}


def test_a_group_row_is_the_iqm_of_its_seed_by_episode_matrix(evaluations):
    runs = [evaluations[n] for n in ("open-loop", "pi-dvf", "fl")]
    group = across_seeds.SeedGroup("agent", ENV, [Path("seed0"), Path("seed1"), Path("seed2")], runs, Path("seed1"))
    across_seeds.add_gaps([group], [evaluations["optimum"]])
    rows = across_seeds.rows([group], [evaluations["optimum"]], reps=2000)
    agent = next(r for r in rows if r["policy"] == "agent")
    matrix = stats.score_matrix(runs, "rms_w_mm")
    assert matrix.shape == (3, 3)
    assert agent["rms_w_mm"] == pytest.approx(stats.iqm(matrix))
    assert agent["rms_w_mm_lo"] <= agent["rms_w_mm"] <= agent["rms_w_mm_hi"]
    assert agent["rms_w_mm_lo"] < agent["rms_w_mm_hi"]                 # three different "seeds"
    assert agent["rms_gap_pct"] > 0 and agent["median_seed"] == "seed1"
    floor = next(r for r in rows if r["policy"] == "optimum")
    assert floor["rms_w_mm_lo"] == floor["rms_w_mm"] == floor["rms_w_mm_hi"]   # no training seeds
    assert floor["rms_gap_pct"] == 0


def test_write_gives_the_tables_and_a_profile(evaluations, tmp_path):
    runs = [evaluations[n] for n in ("open-loop", "pi-dvf")]
    group = across_seeds.SeedGroup("agent", ENV, [Path("seed0"), Path("seed1")], runs, Path("seed0"))
    text = across_seeds.write([group], [evaluations["fl"], evaluations["optimum"]], tmp_path)
    assert "**SliderCrankConstantSpeed-v0**" in text and "| agent | 2 | seed0 |" in text
    table = list(csv.DictReader(open(tmp_path / "seeds.csv")))
    assert {r["policy"] for r in table} == {"agent", "fl", "optimum"}
    rms = [float(r["rms_w_mm"]) for r in sorted(table, key=lambda r: float(r["rms_w_mm"]))]
    assert rms == sorted(rms) and np.all(np.isfinite(rms))
    data = json.loads((tmp_path / "seeds.json").read_text())
    assert set(data["per_seed"]["agent"]["runs"]) == {"seed0", "seed1"}
    assert (tmp_path / f"performance_profile_{ENV}.png").stat().st_size > 10_000


def test_the_shipped_median_seed_is_the_median_of_the_final_evaluations():
    from agents.policy import final_eval_return, seed_runs, shipped_agents, shipped_run

    folder = next(p for p in shipped_agents() if len(seed_runs(p)) >= 3)
    scores = [final_eval_return(r) for r in seed_runs(folder)]
    assert final_eval_return(shipped_run(folder)) == sorted(scores)[(len(scores) - 1) // 2]
