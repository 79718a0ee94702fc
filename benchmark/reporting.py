"""Reporting of evaluations: terminal and markdown tables, CSV / JSON / NPZ files, figures.

The protocol itself (rollouts, metrics, aggregates) is :mod:`slidercrank_env.evaluation`;
this module only presents its :class:`~slidercrank_env.evaluation.Evaluation` objects.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from slidercrank_env.envs.config import task_id
from slidercrank_env.evaluation import METRICS, Evaluation, jsonable


def _fmt(mean: float, ci: float) -> str:
    if not np.isfinite(mean):
        return "n/a"
    digits = 3 if abs(mean) < 10 else (2 if abs(mean) < 1000 else 0)
    if abs(mean) >= 1e5:
        return f"{mean:.3g}" + (f" ± {ci:.2g}" if np.isfinite(ci) else "")
    return f"{mean:.{digits}f}" + (f" ± {ci:.{digits}f}" if np.isfinite(ci) else "")


def summary_rows(evaluations: Sequence[Evaluation], metrics: Sequence[str] = tuple(METRICS)) -> list[dict]:
    """One flat row per evaluation: policy, env, actuators, episodes, metric means and CIs."""
    rows = []
    for ev in evaluations:
        s = ev.summary()
        row: dict[str, Any] = {"policy": ev.name, "env": ev.env_id, "actuators": "ideal" if ev.ideal else "real",
                               "episodes": len(ev.seeds)}
        for k in metrics:
            row[k] = s[k]["mean"]
            row[f"{k}_ci95"] = s[k]["ci95"]
        rows.append(row)
    return rows


def markdown_table(evaluations: Sequence[Evaluation], metrics: Sequence[str] = tuple(METRICS)) -> str:
    """Markdown table of mean ± 95 % CI per metric, one row per evaluation."""
    head = ["policy", "env", "actuators"] + [f"{k} [{METRICS[k][0]}]" for k in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in summary_rows(evaluations, metrics):
        cells = [row["policy"], row["env"], row["actuators"]] + [_fmt(row[k], row[f"{k}_ci95"]) for k in metrics]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


#: The columns of the per-task tables (names of :data:`~slidercrank_env.evaluation.METRICS`).
HEADLINE_METRICS = ("return", "return_gap_pct", "rms_w_mm", "rms_gap_pct", "peak_w_mm", "speed_err_pct", "saturation",
                    "chattering", "failed", "decision_us", "fallbacks")

#: Short column labels of the per-task tables.
LABELS = {"rms_w_mm": "RMS w(l/2) [mm]", "return_gap_pct": "return gap [%]", "rms_gap_pct": "RMS gap [%]",
          "peak_w_mm": "peak w(l/2) [mm]", "speed_err_pct": "speed error [%]", "saturation": "saturated",
          "chattering": "chattering",
          "return": "return", "failed": "failed", "decision_us": "decision cost [us]",
          "fallbacks": "solver fallbacks"}

GAP_NOTE = ("Return gap (return_gap_pct): % below the best return on the same episodes, 100 (R* - R) / |R*|. At constant "
            "speed R* is the `best-return` oracle's return, the exact maximum of the task's reward (vibration, effort and rate) "
            "under the actuator limits; on SliderCrank-v0, which has no convex optimum, R* is the `reference`'s return (a "
            "long-horizon MPC on the true model: a reference, not a proven optimum; a negative gap beats it). This is the "
            "number that says how good a policy is at the task it is rewarded for. RMS gap (rms_gap_pct): % above the "
            "`optimum` oracle's RMS w(l/2), the floor of the vibration alone whatever the voltage costs (constant speed, "
            "real limits). n/a where a yardstick does not apply. Decision cost (decision_us): mean wall time of one "
            "predict call (an oracle's includes its planning).")


#: The README's headline columns: (label, metric, digits).
HEADLINE_COLUMNS = (("return", "return", 1), ("return gap [%]", "return_gap_pct", 2), ("RMS w(l/2) [mm]", "rms_w_mm", 2),
                    ("speed error [%]", "speed_err_pct", 2), ("failed", "failed", 2))
def readme_markers(block: str) -> tuple[str, str]:
    """The lines around a generated block of a README (``slidercrank compare --readme``, ...).

    >>> readme_markers("headline")[0]
    '<!-- headline table: written by a slidercrank command, do not edit -->'
    """
    return f"<!-- {block} table: written by a slidercrank command, do not edit -->", f"<!-- end of {block} table -->"


def headline_markdown(evaluations: Sequence[Evaluation]) -> str:
    """One compact table of every policy with the real actuators, by task, best return first."""
    head = ["task", "policy"] + [label for label, _metric, _digits in HEADLINE_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    real = [ev for ev in evaluations if not ev.ideal]
    for env in dict.fromkeys(task_id(ev.env_id) for ev in real):
        rows = summary_rows([ev for ev in real if task_id(ev.env_id) == env], [m for _l, m, _d in HEADLINE_COLUMNS])
        for row in sorted(rows, key=lambda r: -r["return"] if np.isfinite(r["return"]) else np.inf):
            cells = [env, f"`{row['policy']}`"]
            for _label, metric, digits in HEADLINE_COLUMNS:
                value = row[metric]
                cells.append("n/a" if not np.isfinite(value) else f"{value:.{digits}f}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def replace_readme_block(readme: str, table: str, block: str = "headline") -> str:
    """``readme`` with the text between the markers of ``block`` replaced by ``table``."""
    start, end = readme_markers(block)
    if readme.count(start) != 1 or readme.count(end) != 1:
        raise ValueError(f"readme: needs one {start!r} line and one {end!r} line")
    head, rest = readme.split(start, 1)
    return f"{head}{start}\n{table}\n{end}{rest.split(end, 1)[1]}"


def headline_tables(evaluations: Sequence[Evaluation], metrics: Sequence[str] = HEADLINE_METRICS) -> str:
    """One markdown table per (env, actuators), in order of appearance: policy and the
    ``metrics`` (mean ± 95 % CI)."""
    groups: dict[tuple[str, str], list[Evaluation]] = {}
    for ev in evaluations:
        groups.setdefault((task_id(ev.env_id), "ideal" if ev.ideal else "real"), []).append(ev)
    parts = []
    for (env, act), evs in groups.items():
        head = ["policy"] + [LABELS.get(k, f"{k} [{METRICS[k][0]}]") for k in metrics]
        lines = [f"**{env}, {act} actuators** ({len(evs[0].seeds)} episodes)", "",
                 "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for row in summary_rows(evs, metrics):
            cells = [row["policy"]] + [_fmt(row[k], row[f"{k}_ci95"]) for k in metrics]
            lines.append("| " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def text_table(evaluations: Sequence[Evaluation], metrics: Sequence[str] = tuple(METRICS)) -> str:
    """Fixed-width table for the terminal."""
    head = ["policy", "env", "act"] + list(metrics)
    body = [[r["policy"], r["env"], r["actuators"]] + [_fmt(r[k], r[f"{k}_ci95"]) for k in metrics]
            for r in summary_rows(evaluations, metrics)]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*head), fmt.format(*("-" * w for w in widths))] + [fmt.format(*r) for r in body])


def write_csv(evaluations: Sequence[Evaluation], path: str | Path, per_episode: bool = False) -> Path:
    """Summary rows (or one row per episode) as CSV."""
    path = Path(path)
    if per_episode:
        rows = [{"policy": ev.name, "env": ev.env_id, "actuators": "ideal" if ev.ideal else "real", "seed": s, **m}
                for ev in evaluations for s, m in zip(ev.seeds, ev.metrics)]
    else:
        rows = summary_rows(evaluations, tuple(METRICS))
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


#: The distributions a result can depend on, recorded with it (:func:`software_versions`).
SOFTWARE = ("numpy", "scipy", "numba", "gymnasium", "osqp", "stable-baselines3", "sb3-contrib", "torch")


def software_versions() -> dict[str, str | None]:
    """Python's version and those of :data:`SOFTWARE` (None where not installed), from the
    package metadata: nothing is imported. The oracles' long-horizon solves have differed
    between installations of the same code, so a result file says which installation made
    it."""
    import platform
    from importlib import metadata

    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in SOFTWARE:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def write_json(evaluations: Sequence[Evaluation], path: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    path = Path(path)
    data = {**dict(extra or {}), "evaluations": [ev.to_dict() for ev in evaluations]}
    path.write_text(json.dumps(jsonable(data), indent=2))
    return path


def save_trajectories(evaluations: Sequence[Evaluation], path: str | Path) -> Path:
    """Every trajectory as arrays in one ``.npz`` (keys ``<eval index>/<seed>/<name>``)."""
    arrays = {}
    for i, ev in enumerate(evaluations):
        for tr in ev.trajectories:
            arrays.update(tr.arrays(prefix=f"{i}/{tr.seed}/"))
    np.savez_compressed(path, **arrays)
    return Path(path)


# ----- figures -----------------------------------------------------------------------------
def _label(ev: Evaluation) -> str:
    return f"{ev.name} ({'ideal' if ev.ideal else 'real'})"


def plot_time_histories(evaluations: Sequence[Evaluation], path: str | Path, episode: int = 0,
                        title: str | None = None) -> Path:
    """w(l/2), theta_dot, V and tau over time for one episode of each evaluation."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for ev in evaluations:
        tr = ev.trajectories[min(episode, len(ev.trajectories) - 1)]
        line, = axes[0].plot(tr.t, tr.w_mid * 1e3, lw=1.1, label=_label(ev))
        axes[1].plot(tr.t, tr.theta_dot, lw=1.1, color=line.get_color())
        axes[2].step(tr.t, tr.voltage, where="pre", lw=0.9, color=line.get_color())
        axes[3].step(tr.t, tr.torque, where="pre", lw=0.9, color=line.get_color())
    if evaluations:
        tr0 = evaluations[0].trajectories[min(episode, len(evaluations[0].trajectories) - 1)]
        axes[1].plot(tr0.t, tr0.omega_ref, "k--", lw=0.8, label="omega_ref")
        axes[1].legend(loc="best", fontsize=8)
    for ax, lab in zip(axes, ["w(l/2) [mm]", "crank speed [rad/s]", "voltage V [V]", "torque tau [N m]"]):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(loc="upper right", fontsize=8, ncol=2)
    fig.suptitle(title or f"time histories, seed {evaluations[0].seeds[min(episode, len(evaluations[0].seeds) - 1)]}"
                 if evaluations else "time histories")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_phase_plane(evaluations: Sequence[Evaluation], path: str | Path, episode: int = 0) -> Path:
    """Phase plane (q_1, q_1_dot) of one episode of each evaluation (paper Figs. 4, 11)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    for ev in evaluations:
        tr = ev.trajectories[min(episode, len(ev.trajectories) - 1)]
        ax.plot(tr.q[:, 0] * 1e3, tr.q_dot[:, 0] * 1e3, lw=0.9, label=_label(ev))
        ax.plot(tr.q[-1, 0] * 1e3, tr.q_dot[-1, 0] * 1e3, "o", ms=3, color=ax.lines[-1].get_color())
    ax.set_xlabel("q_1 [mm]")
    ax.set_ylabel("dq_1/dt [mm/s]")
    ax.set_title("phase plane of q_1")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def _short_env(env_id: str) -> str:
    name = task_id(env_id)
    return {"SliderCrank-v0": "v0", "SliderCrankConstantSpeed-v0": "const. speed"}[name]


def plot_metric_bars(evaluations: Sequence[Evaluation], path: str | Path,
                     metrics: Sequence[str] = ("rms_w_mm", "speed_err_pct", "saturation", "chattering")) -> Path:
    """Grouped bar chart, mean with 95 % CI whiskers: one group per (env, actuators), one
    coloured bar per policy, one panel per metric."""
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], list[Evaluation]] = {}
    for ev in evaluations:
        groups.setdefault((_short_env(ev.env_id), "ideal" if ev.ideal else "real"), []).append(ev)
    names = list(dict.fromkeys(ev.name for ev in evaluations))
    colors = {n: f"C{i % 10}" for i, n in enumerate(names)}
    width = 0.8 / max(len(evs) for evs in groups.values())
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 4.4), squeeze=False)
    for ax, k in zip(axes[0], metrics):
        for g, evs in enumerate(groups.values()):
            for j, ev in enumerate(evs):
                s = ev.summary()[k]
                x = g - 0.4 + width * (j + 0.5)
                ax.bar(x, s["mean"], width, yerr=np.nan_to_num(s["ci95"]), capsize=2, color=colors[ev.name],
                       label=ev.name)
        ax.set_xticks(range(len(groups)), [f"{e}\n{a}" for e, a in groups], fontsize=8)
        ax.set_title(f"{METRICS[k][1]} [{METRICS[k][0]}]", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    handles = {h.get_label(): h for h in axes[0][0].containers}
    fig.legend([handles[n] for n in names if n in handles], [n for n in names if n in handles],
               loc="upper center", ncol=min(len(names), 8), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
