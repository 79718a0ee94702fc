"""``slidercrank``: the command line. The top layer: it imports its sub-commands lazily,
so ``slidercrank bench`` never loads torch and ``import slidercrank_env`` never loads this.

Each sub-command lives in a module exposing ``configure_parser(parser)`` and ``run(args)``;
a ``ValueError`` from ``run`` (bad input, naming the parameter) is printed as
``slidercrank COMMAND: error: ...`` with exit status 2, for every sub-command alike.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "demo": ("slidercrank_env.demo", "simulate the open-loop mechanism; print and plot the mid-span deflection"),
    "bench": ("slidercrank_env.bench", "measure env steps/s against Gymnasium's Pendulum-v1 and CartPoleVectorEnv"),
    "evaluate": ("benchmark.evaluate", "evaluate one policy (a baseline or a trained agent) on the fixed seed protocol"),
    "compare": ("benchmark.compare", "evaluate the shipped agents and every baseline on the same seeds; write results/"),
    "train": ("agents.train", "train a PPO, SAC, TQC or CrossQ agent (stable-baselines3, sb3-contrib) from a config file"),
    "reproduce": ("reproduction.cli", "regenerate the seed paper's studies as figures plus REPORT.md"),
    "frequency-response": ("benchmark.frequency_response",
                           "steady-state RMS / peak w(l/2) of every policy against the crank speed"),
    "robustness": ("benchmark.robustness", "every policy on a grid of perturbed plants, sensor noise and delays"),
    "sweep": ("benchmark.sweep", "a grid of trainings (algorithms x tasks x options x seeds) as Ray Tune trials"),
    "tune": ("benchmark.tune", "hyperparameter search on Ray Tune (Optuna TPE, ASHA early stopping) from a spec file"),
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slidercrank",
        description="Flexible slider-crank with piezo actuation: simulate, benchmark, evaluate, train, reproduce.",
        epilog="Run 'slidercrank COMMAND --help' for the options of one command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = importlib.import_module(module_name)
            module.configure_parser(p)
            p.set_defaults(func=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    selected = argv[0] if argv and argv[0] in COMMANDS else None
    args = build_parser(selected).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as err:  # bad input names itself (the parameter); a traceback would bury that
        print(f"slidercrank {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
