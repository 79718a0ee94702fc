"""``slidercrank compare``: several policies on the same seeds, one table, a few figures.

Policies are specs as for ``slidercrank evaluate`` (baseline names or trained agents,
``PATH.zip``, a run folder or a folder of seed runs, whose median seed stands for it).
Default: every baseline applicable to each env (the ``mpc`` controller and the yardstick
oracles included: ``best-return`` and, with the real limits, ``optimum`` at constant
speed, ``reference`` on the free crank), plus every agent shipped under
``agents/trained/*/`` (each evaluated only on the env id and actuator setting recorded in its ``meta.json``, on the table's task:
of its training config it keeps only what shapes its observation). Each env is run
with the real actuator limits, the paper's ideal actuators, or both (``--actuators``).

The yardsticks are the floor rows of their tables: every row that ran the same episodes
gets the return gap ``return_gap_pct`` (% below the best return, or the reference's on the
free crank, per episode, then averaged) and the RMS gap ``rms_gap_pct`` (% above the
``optimum``'s RMS w(l/2)); a row whose episodes no yardstick row shares gets its gaps
from the yardsticks run on its episodes (:func:`benchmark.evaluate.hidden_floors`). Every
row gets the decision cost ``decision_us`` (mean wall time of a ``predict`` call). Rows
are sorted by return within each table. A baseline whose optional solver is missing (``mpc``
without OSQP) is left out with a notice.

Writes under ``--out``: ``comparison.md`` (command + markdown table), ``headline.md`` (one
compact table of every policy with the real actuators: the README's, ``--readme``), ``comparison.csv``
(means and CI half-widths), ``episodes.csv``, ``comparison.json``, ``comparison_bars.png``
(bar chart with 95 % CI whiskers) and, per env and actuator setting,
``time_histories_<env>_<actuators>.png`` and ``phase_plane_<env>_<actuators>.png``
(first seed).

    slidercrank compare --episodes 10 --out results/compare
    slidercrank compare --policies fl smc-eq agents/trained/ppo-cs/model.zip --envs SliderCrankConstantSpeed-v0
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from agents.policy import shipped_agents

from .evaluate import ENV_IDS, add_protocol_args, hidden_floors, is_agent_spec, json_arg, load_policy, short_id


def _agent_meta(spec: str) -> dict:
    from agents.policy import find_model_dir

    meta_path = find_model_dir(spec) / "meta.json"
    if not meta_path.is_file():
        raise ValueError(f"policies: no meta.json beside {spec} (needs env_id, algo, env_kwargs)")
    meta = json.loads(meta_path.read_text())
    if "env_id" not in meta:
        raise ValueError(f"policies: {meta_path} has no env_id")
    return meta


#: What an agent keeps of its training config on the comparison's task: what shapes its observation.
AGENT_LAYOUT_KEYS = ("params", "observation")


def plan(policies: list[str] | None, envs: list[str], actuators: list[str], common_kwargs: dict) -> list[tuple]:
    """The (spec, env_id, env_kwargs) jobs, grouped by env then actuator setting. Every job
    of a table runs that table's task: an agent too, keeping only its :data:`AGENT_LAYOUT_KEYS`
    (not its training distribution: speed range, randomization, noise, delay, time limit)."""
    import baselines

    specs = policies if policies is not None else (list(baselines.BASELINES) +
                                                   [str(p) for p in shipped_agents()])
    unknown = [s for s in specs if not is_agent_spec(s) and s not in baselines.BASELINES]
    if unknown:
        raise ValueError(f"policies: unknown {unknown}; baselines are {sorted(baselines.BASELINES)} "
                         f"(or give PATH.zip)")
    jobs, used = [], set()
    for env_id in envs:
        for act in actuators:
            kwargs = {**common_kwargs, "ideal_actuators": act == "ideal"}
            names = baselines.applicable(env_id, kwargs, oracles=True)
            for spec in specs:
                if is_agent_spec(spec):
                    meta = _agent_meta(spec)
                    agent_ideal = bool(meta.get("env_kwargs", {}).get("ideal_actuators", False))
                    if short_id(meta["env_id"]) == short_id(env_id) and agent_ideal == (act == "ideal"):
                        own = meta.get("env_kwargs", {})
                        jobs.append((spec, meta["env_id"], {**kwargs, **{k: own[k] for k in AGENT_LAYOUT_KEYS if k in own}}))
                        used.add(spec)
                elif spec in names:
                    jobs.append((spec, env_id, kwargs))
                    used.add(spec)
    if policies is not None and set(specs) - used:
        raise ValueError(f"policies: {sorted(set(specs) - used)} apply to none of envs={envs} "
                         f"with actuators={actuators}")
    return jobs


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policies", nargs="+", default=None, metavar="SPEC",
                        help="baseline names and/or PATH.zip (default: every applicable baseline + shipped agents)")
    parser.add_argument("--envs", nargs="+", default=list(ENV_IDS), metavar="ID",
                        help=f"env ids (default: {' '.join(ENV_IDS)})")
    parser.add_argument("--actuators", choices=("real", "ideal", "both"), default="both",
                        help="real limits, the paper's ideal actuators, or both (default both)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results/)")
    parser.add_argument("--readme", type=Path, default=None, metavar="PATH",
                        help="also write the headline table into this README, between its headline markers")
    add_protocol_args(parser)


def run(args: argparse.Namespace) -> int:
    """Run the sub-command (bad input raises ValueError; the CLI reports it with status 2)."""
    from slidercrank_env import evaluation as E

    actuators = ["real", "ideal"] if args.actuators == "both" else [args.actuators]
    jobs = plan(args.policies, list(args.envs), actuators, json_arg(args.env_kwargs, "--env-kwargs"))
    seeds = E.default_seeds(args.episodes, args.seed_start)
    progress = not args.no_progress
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc="compare", unit="policy")
    evaluations, agent_jobs = [], []
    for spec, env_id, kwargs in jobs:
        try:
            policy, name, env_id, kwargs = load_policy(spec, env_id, kwargs, own_kwargs=False)
        except ImportError as err:
            print(f"slidercrank compare: {spec} left out: {err}", file=sys.stderr)
            continue
        finally:
            if bar is not None:
                bar.update(1)
        evaluations.append(E.evaluate(policy, env_id, kwargs, seeds=seeds, name=name, progress=progress))
        if is_agent_spec(spec):
            agent_jobs.append((spec, evaluations[-1]))
    if bar is not None:
        bar.close()
    floors = hidden_floors(evaluations, seeds, progress)
    E.add_optimality_gaps(evaluations + floors)
    _write(by_table(evaluations), args.out, seeds, args.readme)
    _write_seed_statistics(agent_jobs, evaluations, floors, seeds, args.out, progress)
    return 0


def _write_seed_statistics(agent_jobs, evaluations, floors, seeds, out: Path, progress: bool) -> None:
    from slidercrank_env import evaluation as E

    from . import across_seeds

    groups = across_seeds.evaluate_seeds(agent_jobs, seeds, progress)
    if not groups:
        return
    yardsticks = {name for names, _metric, _better in E.GAPS.values() for name in names}
    across_seeds.add_gaps(groups, [ev for ev in evaluations + floors if ev.name in yardsticks])
    agent_names = {Path(spec).name for spec, _ev in agent_jobs}
    text = across_seeds.write(groups, [ev for ev in evaluations if ev.name not in agent_names], out)
    print(f"\nacross seeds (IQM [95 % CI]):\n\n{text}\n\nwrote {out}/seeds.md seeds.csv seeds.json "
          f"performance_profile_*.png")


def by_table(evaluations: list) -> list:
    """The evaluations grouped by (env, actuators) in their first-seen order, best mean
    return first within each group (NaN last)."""
    import math

    groups: dict[tuple[str, bool], list] = {}
    for ev in evaluations:
        groups.setdefault((short_id(ev.env_id), ev.ideal), []).append(ev)

    def shortfall(ev):
        value = ev.summary()["return"]["mean"]
        return -value if math.isfinite(value) else math.inf

    return [ev for evs in groups.values() for ev in sorted(evs, key=shortfall)]


def _write(evaluations, out: Path, seeds: list[int], readme: Path | None = None) -> None:

    from . import reporting as R

    out.mkdir(parents=True, exist_ok=True)
    command = "slidercrank " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    table = R.markdown_table(evaluations)
    headline = R.headline_tables(evaluations)
    print(f"\n{len(seeds)} episodes per row, seeds {seeds[0]}..{seeds[-1]}; mean ± 95 % CI\n")
    print(R.text_table(evaluations, R.HEADLINE_METRICS))
    (out / "comparison.md").write_text(
        f"# Comparison\n\nCommand: `{command}`\n\n{len(seeds)} episodes per row (seeds {seeds[0]}..{seeds[-1]}), "
        f"mean ± 95 % confidence half-width (t-distribution). {R.GAP_NOTE}\n\n{headline}\n\n"
        f"## All metrics\n\n{table}\n")
    headline_table = R.headline_markdown(evaluations)
    (out / "headline.md").write_text(f"# Headline\n\nCommand: `{command}`\n\n{headline_table}\n")
    if readme is not None:
        readme.write_text(R.replace_readme_block(readme.read_text(), headline_table))
    R.write_csv(evaluations, out / "comparison.csv")
    R.write_csv(evaluations, out / "episodes.csv", per_episode=True)
    R.write_json(evaluations, out / "comparison.json", extra={"command": command, "seeds": seeds,
                                                                "software": R.software_versions()})
    R.plot_metric_bars(evaluations, out / "comparison_bars.png")
    groups: dict[tuple[str, str], list] = {}
    for ev in evaluations:
        groups.setdefault((short_id(ev.env_id), "ideal" if ev.ideal else "real"), []).append(ev)
    for (env, act), evs in groups.items():
        R.plot_time_histories(evs, out / f"time_histories_{env}_{act}.png", title=f"{env}, {act} actuators")
        R.plot_phase_plane(evs, out / f"phase_plane_{env}_{act}.png")
    print(f"\nwrote {out}/: comparison.md headline.md comparison.csv episodes.csv comparison.json comparison_bars.png "
          f"and {len(groups)} time-history / phase-plane figures")


def main(argv: list[str] | None = None) -> int:
    from .cli import main as cli

    return cli(["compare", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
