"""``python -m agents.catalog``: the shipped agents' recipes, written from their run folders.

Every run folder keeps what made it (``meta.json``: algorithm, env id and kwargs, seed,
budget, wall time, steps/s, commit; ``command.txt``: the exact command); this module turns
them into ``agents/trained/README.md``, one row per agent folder, so that the recipes shown
are the ones that made the agents and cannot drift from them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .policy import seed_runs, shipped_agents, shipped_run

TRAINED = Path(__file__).parent / "trained"


def _runs(folder: Path) -> list[Path]:
    return seed_runs(folder) or [folder]


def _span(values: list[float], fmt: str) -> str:
    lo, hi = min(values), max(values)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)}–{fmt.format(hi)}"


def row(folder: Path) -> dict:
    """One agent folder's recipe: from the meta.json and command.txt of its seed runs."""
    runs = _runs(folder)
    metas = [json.loads((run / "meta.json").read_text()) for run in runs]
    commands = [(run / "command.txt").read_text().strip() for run in runs if (run / "command.txt").is_file()]
    first = metas[0]
    per_s = [m["steps_per_s"] for m in metas if "steps_per_s" in m]
    return {
        "agent": folder.name, "algo": first["algo"], "env": first["env_id"].split(":")[-1],
        "env_kwargs": json.dumps(first.get("env_kwargs", {}), sort_keys=True),
        "residual": _residual_base(first.get("residual")), "seeds": len(runs),
        "shipped": shipped_run(folder).name if len(runs) > 1 else folder.name,
        "timesteps": _span([m["total_timesteps"] for m in metas], "{:,}"),
        "wall_min": _span([m["wall_time_s"] / 60 for m in metas], "{:.1f}"),
        "steps_per_s": _span(per_s, "{:,.0f}") if per_s else "–",
        "commits": sorted({m.get("git_commit", "unknown")[:12] for m in metas}),
        "command": _seed_pattern(commands[0], first["seed"]) if commands else "",
    }


def _option_text(value) -> str:
    """A base option as JSON writes it: true/false for flags, numbers in short form."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return f"{value:g}" if isinstance(value, (int, float)) else str(value)


def _residual_base(spec: dict | None) -> str:
    """The baseline a residual agent corrects, with the options it was built with."""
    if not spec:
        return ""
    options = ", ".join(f"{key} {_option_text(value)}" for key, value in sorted((spec.get("base_options") or {}).items()))
    return f"{spec['base']} ({options})" if options else spec["base"]


def _seed_pattern(command: str, seed: int) -> str:
    """The command with its seed written as S (and its output folder left to the default)."""
    words = command.split()
    out = []
    skip = False
    for i, word in enumerate(words):
        if skip:
            skip = False
            continue
        if word == "--out":
            skip = True
            continue
        out.append("S" if i > 0 and words[i - 1] == "--seed" and word == str(seed) else word)
    return " ".join(out)


def markdown(root: Path = TRAINED) -> str:
    """The page: one table of every shipped agent, then each agent's command."""
    rows = [row(folder) for folder in shipped_agents(root)]
    lines = ["# The shipped agents", "",
             "Written by `python -m agents.catalog` from each run folder's `meta.json` and `command.txt`. An agent",
             "folder of seed runs stands for one agent through its median seed by the final training evaluation",
             "(`agents.policy.shipped_run`), the `shipped` column; `slidercrank compare` evaluates every seed for the",
             "across-seed statistics. Wall time and steps/s are those of the training machine (one torch thread).", "",
             "| agent | algorithm | task | env kwargs | residual on | seeds | shipped | env steps per seed | "
             "wall per seed [min] | steps/s | commit |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['agent']}` | {r['algo']} | {r['env']} | `{r['env_kwargs']}` | {r['residual'] or '–'} | "
                     f"{r['seeds']} | {r['shipped']} | {r['timesteps']} | {r['wall_min']} | {r['steps_per_s']} | "
                     f"{', '.join(r['commits'])} |")
    lines += ["", "## Commands", "", "Seed `S` of each agent, as recorded in its `command.txt`:", ""]
    for r in rows:
        lines += [f"- `{r['agent']}`: `{r['command']}`"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.catalog", description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=TRAINED, help="the agents' folder (default agents/trained)")
    parser.add_argument("--out", type=Path, default=None, help="the page (default ROOT/README.md)")
    args = parser.parse_args(argv)
    out = args.out or args.root / "README.md"
    out.write_text(markdown(args.root))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
