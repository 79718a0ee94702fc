"""``slidercrank robustness``: every policy on a grid of plants that differ from the nominal one.

The grid (:func:`default_grid`): EI, m_s, zeta, the piezo gain ``free_strain_per_volt`` and
c_theta one at a time at x0.7 .. x1.3; a few joint corners; sensor noise (``obs_noise``,
observation units); action delays of 1 and 2 control steps; and the nominal plant, the
reference. Each condition runs the evaluation protocol
(:func:`slidercrank_env.evaluation.evaluate`, seeds 1000, 1001, ...).

The task stays the same while the plant changes. A plant is perturbed through the env's
``randomize`` option with a degenerate range ``[f, f]``: the plant's parameters become
f times the nominal ones while ``params`` (the nominal plant) stays, so the reference speed
stays ``omega_ref`` times the *nominal* omega_1 in rad/s and the "at_speed" start is the
nominal rod's orbit. Every condition, the nominal one included, passes the same
``randomize`` keys (factor 1 where unperturbed), so all of them draw the same initial
states from a seed. The controllers are built once per policy on the nominal task: the
model-based ones plan with their nominal model (``nominal_params`` = the nominal plant),
and none of them is told about the perturbation, the noise or the delay. The oracles,
which plan on the true perturbed episode, run as policies only when named in
``--policies``; the floor of each plant is always run (below).

Regret (:data:`REGRET_DEFINITION`), the ranking: on every condition the yardstick is run
with the TRUE plant (the ``best-return`` oracle at constant speed: the exact best return of
each perturbed, delayed or noisy episode; the ``reference`` on the free crank: the
long-horizon MPC planning on the true plant), while the controllers keep their nominal
model; a policy's regret on a condition is its return gap to that floor (% below it, per
episode, then averaged). The regret score is the mean regret over the conditions, the
nominal one included; ``within 10 %`` is the fraction of conditions where the regret is at
most 10 %.

Stability score (:data:`SCORE_DEFINITION`, secondary): the fraction of the perturbed
conditions on which the policy fails in no episode and its mean RMS w(l/2) is at most 1.1
times its own RMS on the nominal plant. It compares a policy with itself, so a weak policy
that stays weak scores high; the regret does not.

Writes under ``--out`` (default ``results/robustness``): ``robustness.csv`` (one row per
policy and condition), ``robustness.json``, ``robustness.md`` (summary ranked by regret and
a table per policy), ``robustness_regret.png`` (heatmap of the regret) and
``robustness.png`` (heatmap of the RMS ratio to nominal, failures marked).

    slidercrank robustness
    slidercrank robustness --env SliderCrank-v0 --policies pi-dvf agents/trained/ppo_slidercrank
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slidercrank_env.envs.config import CONSTANT_SPEED, task_id

from .evaluate import json_arg
from .policy_sets import PolicyEntry, add_sweep_args, select, task_kwargs
from .reporting import software_versions

PERTURBED = ("EI", "m_s", "zeta", "free_strain_per_volt", "c_theta")
FACTORS = (0.7, 0.8, 0.9, 1.1, 1.2, 1.3)
NOISE_LEVELS = (0.005, 0.01, 0.03)
DELAYS = (1, 2)
TOLERANCE = 0.10
REGRET_WITHIN = 10.0
REGRET_DEFINITION = ("regret = % below the plant-aware best return on each condition (best-return oracle at constant "
                     "speed, reference on SliderCrank-v0, both given the true plant), per episode, then averaged; "
                     "regret score = mean regret over the conditions (lower is better), the ranking")
SCORE_DEFINITION = ("stability score = fraction of the perturbed conditions (every condition but the nominal "
                    "plant) on which the policy fails in no episode and its mean RMS w(l/2) is at most "
                    f"{1 + TOLERANCE:.2f} x its mean RMS on the nominal plant")
COLUMNS = ("policy", "kind", "env", "condition", "group", "factors", "obs_noise", "action_delay", "episodes",
           "return", "floor_return", "regret_pct", "rms_w_mm", "rms_w_mm_ci95", "peak_w_mm", "speed_err_pct",
           "failure_rate", "rms_ratio", "ok")
#: The plant-aware floor of each task: an oracle given the true plant.
FLOOR = {CONSTANT_SPEED: "best-return", "SliderCrank-v0": "reference"}
_SHORT = {"free_strain_per_volt": "piezo", "c_theta": "c_theta", "EI": "EI", "m_s": "m_s", "zeta": "zeta"}


@dataclass(frozen=True)
class Condition:
    """One plant of the grid: parameter factors (others 1), sensor noise and action delay."""

    name: str
    group: str
    factors: dict = field(default_factory=dict)
    obs_noise: float = 0.0
    action_delay: int = 0

    def env_kwargs(self, base: dict) -> dict:
        """``base`` plus this plant: a degenerate ``randomize`` range per perturbed field."""
        unknown = sorted(set(self.factors) - set(PERTURBED))
        if unknown:
            raise ValueError(f"factors: {unknown} are not perturbed fields; valid: {list(PERTURBED)}")
        randomize = {k: [float(self.factors.get(k, 1.0))] * 2 for k in PERTURBED}
        return {**base, "randomize": randomize, "obs_noise": float(self.obs_noise),
                "action_delay": int(self.action_delay)}

    @property
    def nominal(self) -> bool:
        return self.group == "nominal"


NOMINAL = Condition("nominal", "nominal")


def corners() -> list[Condition]:
    """Joint corners: everything soft and weak, everything stiff and strong, and the two
    mixed ones that pair a soft rod with a heavy slider and a weak piezo."""
    lo, hi = 0.7, 1.3
    specs = {
        "all x0.7": dict.fromkeys(PERTURBED, lo),
        "all x1.3": dict.fromkeys(PERTURBED, hi),
        "soft, heavy, weak piezo": {"EI": lo, "m_s": hi, "free_strain_per_volt": lo},
        "soft, light damping, weak piezo": {"EI": lo, "zeta": lo, "free_strain_per_volt": lo},
    }
    return [Condition(name, "corner", factors) for name, factors in specs.items()]


def default_grid(params: tuple[str, ...] = PERTURBED, factors: tuple[float, ...] = FACTORS,
                 noise: tuple[float, ...] = NOISE_LEVELS, delays: tuple[int, ...] = DELAYS,
                 with_corners: bool = True) -> list[Condition]:
    """The nominal plant first, then one-at-a-time factors, corners, noise levels, delays."""
    grid = [NOMINAL]
    for name in params:
        if name not in PERTURBED:
            raise ValueError(f"params: {name!r} is not perturbed here; valid: {list(PERTURBED)}")
        grid += [Condition(f"{_SHORT[name]} x{f:g}", name, {name: float(f)}) for f in factors]
    if with_corners:
        grid += corners()
    grid += [Condition(f"noise {s:g}", "noise", obs_noise=float(s)) for s in noise]
    grid += [Condition(f"delay {d}", "delay", action_delay=int(d)) for d in delays]
    return grid


@dataclass
class PolicyResult:
    """A policy's summary per condition (in grid order)."""

    entry: PolicyEntry
    rows: list[dict]

    @property
    def nominal_rms(self) -> float:
        return next(r["rms_w_mm"] for r in self.rows if r["group"] == "nominal")

    @property
    def score(self) -> float:
        """The stability score (:data:`SCORE_DEFINITION`)."""
        perturbed = [r for r in self.rows if r["group"] != "nominal"]
        return float(np.mean([r["ok"] for r in perturbed])) if perturbed else math.nan

    @property
    def regret_score(self) -> float:
        """Mean regret [%] over the conditions (:data:`REGRET_DEFINITION`)."""
        regrets = [r["regret_pct"] for r in self.rows if math.isfinite(r["regret_pct"])]
        return float(np.mean(regrets)) if regrets else math.nan

    @property
    def within(self) -> float:
        """Fraction of the conditions with a regret of at most :data:`REGRET_WITHIN` %."""
        return float(np.mean([r["regret_pct"] <= REGRET_WITHIN for r in self.rows]))


def plant_floors(env_id: str, grid: list[Condition], base: dict, seeds: list[int], bar=None) -> dict:
    """Condition name -> the evaluation of the task's :data:`FLOOR` oracle on that plant."""
    import baselines
    from slidercrank_env import evaluation as E

    name = FLOOR[task_id(env_id)]
    floors = {}
    for cond in grid:
        kwargs = cond.env_kwargs(base)
        floors[cond.name] = E.evaluate(baselines.make(name, env_id, kwargs), env_id, kwargs, seeds=seeds, name=name)
        if bar is not None:
            bar.update(1)
    return floors


def evaluate_policy(entry: PolicyEntry, env_id: str, grid: list[Condition], omega_ref: float, seeds: list[int],
                    bar=None, floors: dict | None = None) -> PolicyResult:
    """One policy on every condition (the policy built once, on the nominal task); with
    ``floors`` (:func:`plant_floors`) each condition's regret."""
    from slidercrank_env import evaluation as E

    if not any(c.nominal for c in grid):
        raise ValueError("grid: needs the nominal condition (the reference of the RMS ratio)")
    policy = entry.build(env_id)
    base = {**entry.env_kwargs, "omega_ref": float(omega_ref)}
    rows = []
    for cond in grid:
        ev = E.evaluate(policy, env_id, cond.env_kwargs(base), seeds=seeds, name=entry.name)
        s = ev.summary()
        floor = (floors or {}).get(cond.name)
        floor_returns = [m["return"] for m in floor.metrics] if floor is not None else [math.nan] * len(seeds)
        regrets = [E.gap_pct(m["return"], best, True) for m, best in zip(ev.metrics, floor_returns)]
        rows.append({"policy": entry.name, "kind": entry.kind, "env": task_id(env_id), "condition": cond.name,
                     "group": cond.group, "factors": json.dumps(cond.factors, sort_keys=True),
                     "obs_noise": cond.obs_noise, "action_delay": cond.action_delay, "episodes": len(seeds),
                     "return": s["return"]["mean"], "floor_return": float(np.mean(floor_returns)),
                     "regret_pct": float(np.mean(regrets)),
                     "rms_w_mm": s["rms_w_mm"]["mean"], "rms_w_mm_ci95": s["rms_w_mm"]["ci95"],
                     "peak_w_mm": s["peak_w_mm"]["mean"], "speed_err_pct": s["speed_err_pct"]["mean"],
                     "failure_rate": s["failed"]["mean"]})
        if bar is not None:
            bar.update(1)
    nominal = next(r["rms_w_mm"] for r, c in zip(rows, grid) if c.nominal)
    for r in rows:
        r["rms_ratio"] = r["rms_w_mm"] / nominal if nominal > 0 else math.nan
        r["ok"] = int(r["failure_rate"] == 0 and r["rms_ratio"] <= 1 + TOLERANCE)
    return PolicyResult(entry, rows)


# ----- outputs -------------------------------------------------------------------------------
def write_outputs(results: list[PolicyResult], env_id: str, omega_ref: float, seeds: list[int], out: Path,
                  notices: list[str], command: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"robustness.{ext}" for ext in ("csv", "json", "md", "png")] + [out / "robustness_regret.png"]
    rows = [r for res in results for r in res.rows]
    with open(paths[0], "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    data = {"command": command, "software": software_versions(), "env": task_id(env_id), "omega_ref": omega_ref,
            "seeds": seeds,
            "regret_definition": REGRET_DEFINITION, "score_definition": SCORE_DEFINITION, "notices": notices,
            "plant_perturbation": "randomize {field: [f, f]}: plant = f x nominal; omega_ref in units of the "
                                  "nominal omega_1; controllers built on the nominal task",
            "policies": [{"name": res.entry.name, "kind": res.entry.kind, "spec": res.entry.spec,
                          "note": res.entry.note, "nominal_rms_w_mm": res.nominal_rms,
                          "regret_score_pct": res.regret_score, "within_regret": res.within, "score": res.score,
                          "conditions": res.rows} for res in results]}
    paths[1].write_text(json.dumps(_finite(data), indent=2))
    paths[2].write_text(markdown(results, env_id, omega_ref, seeds, command))
    heatmap(results, paths[3], env_id)
    regret_heatmap(results, paths[4], env_id)
    return paths


def _finite(obj):
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def ranked(results: list[PolicyResult]) -> list[PolicyResult]:
    """Lowest regret score first (NaN last)."""
    return sorted(results, key=lambda res: res.regret_score if math.isfinite(res.regret_score) else math.inf)


def summary_table(results: list[PolicyResult]) -> list[str]:
    lines = [f"| policy | regret score [%] | within {REGRET_WITHIN:g} % | worst regret [%] | nominal regret [%] | "
             "nominal RMS [mm] | conditions failed | stability score |", "|---|---|---|---|---|---|---|---|"]
    for res in ranked(results):
        perturbed = [r for r in res.rows if r["group"] != "nominal"]
        failed = sum(r["failure_rate"] > 0 for r in perturbed)
        worst = max(r["regret_pct"] for r in res.rows)
        nominal_regret = next(r["regret_pct"] for r in res.rows if r["group"] == "nominal")
        lines.append(f"| {res.entry.name} | {res.regret_score:.2f} | {res.within:.2f} | {worst:.2f} | "
                     f"{nominal_regret:.2f} | {res.nominal_rms:.2f} | {failed}/{len(perturbed)} | {res.score:.2f} |")
    return lines


def markdown(results: list[PolicyResult], env_id: str, omega_ref: float, seeds: list[int], command: str) -> str:
    head = [f"# Robustness on {task_id(env_id)} at Omega = {omega_ref:g} (nominal omega_1)", "",
            f"Command: `{command}`", "", f"{len(seeds)} episodes per condition (seeds {seeds[0]}..{seeds[-1]}).",
            "", REGRET_DEFINITION + ".", "", SCORE_DEFINITION + " (secondary).", "", *summary_table(results), ""]
    for res in ranked(results):
        head += [f"## {res.entry.name}", "", "| condition | return | floor return | regret [%] | RMS w(l/2) [mm] | "
                 "RMS / nominal | failure rate | stable |", "|---|---|---|---|---|---|---|---|"]
        for r in res.rows:
            ci = r["rms_w_mm_ci95"]
            rms = f"{r['rms_w_mm']:.2f}" + (f" ± {ci:.2f}" if math.isfinite(ci) else "")
            head.append(f"| {r['condition']} | {r['return']:.2f} | {r['floor_return']:.2f} | {r['regret_pct']:.2f} | "
                        f"{rms} | {r['rms_ratio']:.3f} | {r['failure_rate']:.2f} | {'yes' if r['ok'] else 'no'} |")
        head.append("")
    return "\n".join(head)


def heatmap(results: list[PolicyResult], path: Path, env_id: str) -> Path:
    """RMS / nominal RMS per policy (rows) and condition (columns), on a log colour scale
    centred on 1; a cross marks a condition with a failed episode, a dot one outside the
    10 % band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    names = [r["condition"] for r in results[0].rows]
    ratio = np.array([[r["rms_ratio"] for r in res.rows] for res in results], dtype=float)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.32 * len(names) + 3), 0.45 * len(results) + 2.6))
    image = ax.imshow(np.clip(ratio, 0.5, 2.0), cmap="RdBu_r", norm=LogNorm(0.5, 2.0), aspect="auto")
    for i, res in enumerate(results):
        for j, r in enumerate(res.rows):
            if r["failure_rate"] > 0:
                ax.plot(j, i, "x", color="k", ms=7, mew=1.5)
            elif not r["ok"]:
                ax.plot(j, i, ".", color="k", ms=4)
    ax.set_xticks(range(len(names)), names, rotation=75, fontsize=7)
    ax.set_yticks(range(len(results)), [f"{res.entry.name} (score {res.score:.2f})" for res in results], fontsize=8)
    bar = fig.colorbar(image, ax=ax, label="RMS w(l/2) / nominal RMS", shrink=0.8)
    ticks = [0.5, 0.7, 0.9, 1.0, 1.1, 1.4, 2.0]
    bar.set_ticks(ticks, labels=[f"{t:g}" for t in ticks])
    bar.minorticks_off()
    ax.set_title(f"robustness on {task_id(env_id)}: x = failed episode, dot = outside +{TOLERANCE:.0%}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def regret_heatmap(results: list[PolicyResult], path: Path, env_id: str) -> Path:
    """Regret [%] per policy (rows, best regret score first) and condition (columns), on a
    log colour scale from 0.1 % to 1000 %; a cross marks a condition with a failed episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    order = ranked(results)
    names = [r["condition"] for r in order[0].rows]
    regret = np.array([[r["regret_pct"] for r in res.rows] for res in order], dtype=float)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.32 * len(names) + 3), 0.45 * len(order) + 2.6))
    image = ax.imshow(np.clip(regret, 0.1, 1000.0), cmap="magma_r", norm=LogNorm(0.1, 1000.0), aspect="auto")
    for i, res in enumerate(order):
        for j, r in enumerate(res.rows):
            if r["failure_rate"] > 0:
                ax.plot(j, i, "x", color="c", ms=7, mew=1.5)
    ax.set_xticks(range(len(names)), names, rotation=75, fontsize=7)
    ax.set_yticks(range(len(order)), [f"{res.entry.name} (mean {res.regret_score:.1f} %)" for res in order],
                  fontsize=8)
    fig.colorbar(image, ax=ax, label="regret: % below the plant-aware best return", shrink=0.8)
    ax.set_title(f"regret on {task_id(env_id)} (floor: {FLOOR[task_id(env_id)]} on the true plant; x = failed episode)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ----- CLI -----------------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_sweep_args(parser, "results/robustness", 'task kwargs for the baselines, e.g. \'{"ideal_actuators": true}\'')
    parser.add_argument("--omega-ref", type=float, default=0.4,
                        help="reference speed in units of the NOMINAL omega_1 (default 0.4)")
    parser.add_argument("--params", nargs="+", default=list(PERTURBED), metavar="FIELD",
                        help=f"fields perturbed one at a time (default {' '.join(PERTURBED)})")
    parser.add_argument("--factors", nargs="+", type=float, default=list(FACTORS),
                        help="factors of the one-at-a-time perturbations (default 0.7 0.8 0.9 1.1 1.2 1.3)")
    parser.add_argument("--noise", nargs="*", type=float, default=list(NOISE_LEVELS),
                        help="sensor noise levels, std in observation units (default 0.005 0.01 0.03)")
    parser.add_argument("--delays", nargs="*", type=int, default=list(DELAYS),
                        help="action delays in control steps (default 1 2)")
    parser.add_argument("--no-corners", action="store_true", help="leave out the joint corners")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per condition (default 3)")
    parser.add_argument("--seed-start", type=int, default=1000, help="first seed (default 1000)")


def run(args: argparse.Namespace) -> int:
    """Run the sub-command (bad input raises ValueError; the CLI reports it with status 2)."""
    from tqdm.auto import tqdm

    from slidercrank_env import evaluation as E

    env_id = task_id(args.env)
    grid = default_grid(tuple(args.params), tuple(args.factors), tuple(args.noise), tuple(args.delays),
                        not args.no_corners)
    seeds = E.default_seeds(args.episodes, args.seed_start)
    entries, notices = select(args.policies, env_id, task_kwargs(json_arg(args.env_kwargs, "--env-kwargs")),
                              oracles="explicit", exclude=args.exclude)
    results = []
    base = {**task_kwargs(json_arg(args.env_kwargs, "--env-kwargs")), "omega_ref": float(args.omega_ref)}
    with tqdm(total=(len(entries) + 1) * len(grid), desc="robustness", unit="plant", disable=args.no_progress,
              mininterval=1.0) as bar:
        bar.set_postfix_str(f"floor: {FLOOR[env_id]}")
        floors = plant_floors(env_id, grid, base, seeds, bar)
        for entry in entries:
            bar.set_postfix_str(entry.name)
            results.append(evaluate_policy(entry, env_id, grid, args.omega_ref, seeds, bar, floors))
    command = "slidercrank " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    paths = write_outputs(results, env_id, args.omega_ref, seeds, args.out, notices, command)
    for notice in notices:
        print(f"notice: {notice}")
    print("\n".join(summary_table(results)))
    print(f"\n{REGRET_DEFINITION}\n{SCORE_DEFINITION}\nwrote {', '.join(str(p) for p in paths)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from .cli import main as cli

    return cli(["robustness", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
