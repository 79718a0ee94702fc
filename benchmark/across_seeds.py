"""Across-seed statistics of the agents in a comparison (``slidercrank compare``).

An agent folder of seed runs (``agents/trained/NAME/seed0 .. seedK``) is one row of the
comparison tables through its median seed (:func:`agents.policy.shipped_run`). Here every
seed is evaluated on the same episodes, and each (algorithm, task) is summarized by the
rliable estimators of :mod:`benchmark.stats` over its (training seeds x episodes) score
matrix: the interquartile mean (IQM) and its 95 % stratified-bootstrap interval, the
episodes being the strata. The baselines enter as a single run: the bootstrap redraws
training seeds, which they do not have, so their interval collapses to the point.

Outputs (under the comparison's folder): ``seeds.md`` (one table per task), ``seeds.csv``,
``seeds.json`` and ``performance_profile_<task>.png`` (fraction of seed x episode runs with
RMS w(l/2) below each threshold, with bootstrap bands).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from agents.policy import load_agent, seed_runs, shipped_run
from slidercrank_env import evaluation as E
from slidercrank_env.envs.config import task_id

from . import stats

#: The metrics summarized over seeds (lower is better for all but the return).
SEED_METRICS = ("return", "return_gap_pct", "rms_w_mm", "rms_gap_pct", "speed_err_pct", "failed")


@dataclass
class SeedGroup:
    """One agent folder: its name, task, the evaluation of every seed run, the median seed."""

    name: str
    env_id: str
    runs: list[Path]
    evaluations: list[E.Evaluation]
    median: Path


def evaluate_seeds(jobs: Sequence[tuple[str, E.Evaluation]], episode_seeds: list[int],
                   progress: bool = False) -> list[SeedGroup]:
    """Every seed run of each agent folder among ``jobs`` ((spec, evaluation of the spec));
    the median seed's evaluation is reused, the others run on the same episodes."""
    groups = []
    for spec, median_ev in jobs:
        folder = Path(spec)
        runs = seed_runs(folder)
        if len(runs) < 2:
            continue
        median = shipped_run(folder)
        evaluations = []
        for run in runs:
            if run == median:
                evaluations.append(median_ev)
                continue
            agent = load_agent(run)
            evaluations.append(E.evaluate(agent, median_ev.env_id, median_ev.env_kwargs, seeds=episode_seeds,
                                          name=f"{folder.name}/{run.name}", progress=progress))
        groups.append(SeedGroup(folder.name, median_ev.env_id, runs, evaluations, median))
    return groups


def add_gaps(groups: Sequence[SeedGroup], floors: Sequence[E.Evaluation]) -> None:
    """The gaps of every seed's episodes against the yardstick rows that share them."""
    for group in groups:
        E.add_optimality_gaps(list(group.evaluations) + list(floors))


def rows(groups: Sequence[SeedGroup], baselines: Sequence[E.Evaluation], reps: int = 20_000) -> list[dict]:
    """One row per agent folder and per baseline of the same tasks: metric -> IQM [lo, hi]."""
    out = []
    tasks = {task_id(g.env_id) for g in groups}
    entries = [(g.name, g.env_id, g.evaluations, g.median.name) for g in groups]
    entries += [(ev.name, ev.env_id, [ev], "") for ev in baselines if task_id(ev.env_id) in tasks and not ev.ideal]
    for name, env_id, evaluations, median in entries:
        metrics = [m for m in SEED_METRICS if m in evaluations[0].metrics[0]]
        estimates = stats.across_seeds(evaluations, metrics, reps=reps)
        row = {"policy": name, "env": task_id(env_id), "seeds": len(evaluations),
               "episodes": len(evaluations[0].seeds), "median_seed": median}
        for metric, est in estimates.items():
            row[metric] = est.point
            row[f"{metric}_lo"] = est.lo
            row[f"{metric}_hi"] = est.hi
        row["worst_seed_return_gap_pct"] = worst_seed_gap(evaluations)
        out.append(row)
    return out


def worst_seed_gap(evaluations: Sequence[E.Evaluation]) -> float:
    """The largest mean return gap of one training seed over its episodes (NaN without a yardstick)."""
    means = [E.aggregate([m["return_gap_pct"] for m in ev.metrics])["mean"] for ev in evaluations]
    finite = [x for x in means if x == x]
    return max(finite) if finite else float("nan")


def _cell(row: dict, metric: str) -> str:
    if metric not in row or row[metric] != row[metric]:
        return "n/a"
    point, lo, hi = row[metric], row[f"{metric}_lo"], row[f"{metric}_hi"]
    digits = 3 if abs(point) < 10 else 1
    if lo == hi:
        return f"{point:.{digits}f}"
    return f"{point:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def markdown(rows_: Sequence[dict]) -> str:
    """One markdown table per task, best IQM return first."""
    heads = {"rms_w_mm": "RMS w(l/2) [mm]", "return_gap_pct": "return gap [%]", "rms_gap_pct": "RMS gap [%]",
             "speed_err_pct": "speed error [%]", "return": "return", "failed": "failed"}
    blocks = []
    for env in dict.fromkeys(r["env"] for r in rows_):
        chosen = sorted((r for r in rows_ if r["env"] == env), key=lambda r: -r["return"])
        metrics = [m for m in SEED_METRICS if any(m in r and r[m] == r[m] for r in chosen)]
        worst = any(r["seeds"] > 1 and r["worst_seed_return_gap_pct"] == r["worst_seed_return_gap_pct"] for r in chosen)
        head = ["policy", "seeds", "median seed"] + [heads[m] for m in metrics] + (["worst seed's return gap [%]"]
                                                                                 if worst else [])
        lines = [f"**{env}** (IQM over seeds x episodes, 95 % stratified-bootstrap CI)", "",
                 "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in chosen:
            cells = [r["policy"], str(r["seeds"]), r["median_seed"] or "-"] + [_cell(r, m) for m in metrics]
            if worst:
                value = r["worst_seed_return_gap_pct"]
                cells.append(f"{value:.2f}" if r["seeds"] > 1 and value == value else "-")
            lines.append("| " + " | ".join(cells) + " |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def profiles(groups: Sequence[SeedGroup], baselines: Sequence[E.Evaluation], out: Path) -> list[Path]:
    """Performance profiles of RMS w(l/2), one figure per task."""
    paths = []
    for env in dict.fromkeys(task_id(g.env_id) for g in groups):
        matrices = {g.name: stats.score_matrix(g.evaluations, "rms_w_mm") for g in groups if task_id(g.env_id) == env}
        matrices.update({ev.name: stats.score_matrix([ev], "rms_w_mm") for ev in baselines
                         if task_id(ev.env_id) == env and not ev.ideal})
        taus = stats.tau_grid(list(matrices.values()))
        curves = {name: stats.performance_profile(m, taus, higher_is_better=False) for name, m in matrices.items()}
        paths.append(stats.plot_performance_profiles(curves, out / f"performance_profile_{env}.png",
                                                     xlabel="RMS w(l/2) threshold tau [mm]",
                                                     title=f"{env}: runs with RMS below tau"))
    return paths


def write(groups: Sequence[SeedGroup], baselines: Sequence[E.Evaluation], out: Path) -> str:
    """seeds.md / .csv / .json and the profile figures; returns the markdown."""
    table_rows = rows(groups, baselines)
    if not table_rows:
        return ""
    text = markdown(table_rows)
    (out / "seeds.md").write_text("# Across seeds\n\n" + text + "\n")
    with open(out / "seeds.csv", "w", newline="") as fh:
        fields = list(dict.fromkeys(k for r in table_rows for k in r))
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(table_rows)
    per_seed = {g.name: {"median_seed": g.median.name,
                         "runs": {run.name: ev.summary() for run, ev in zip(g.runs, g.evaluations)}} for g in groups}
    (out / "seeds.json").write_text(json.dumps(E.jsonable({"rows": table_rows, "per_seed": per_seed}), indent=2))
    profiles(groups, baselines, out)
    return text
