"""``slidercrank bench``: environment speed against Gymnasium's references.

All cases run in one process, round-robin (one timed chunk of each case per repeat, so
that load changes on a shared machine hit every case alike), and the table reports
medians over the repeats:

- single env, ``gym.make`` defaults (TimeLimit, OrderEnforcing, PassiveEnvChecker):
  SliderCrank-v0 and SliderCrankConstantSpeed-v0 against Pendulum-v1, actions drawn
  uniformly from the action box beforehand, episodes reset when they end;
- the native vector env (``gym.make_vec(..., vectorization_mode="vector_entry_point")``,
  next-step autoreset, Gymnasium's default) at each N against Gymnasium's CartPoleVectorEnv at the same N;
- SliderCrank-v0 dynamics stepped the typical way, one ``scipy.integrate.solve_ivp``
  call (RK45, default tolerances) per 10 ms control step.

Ratios are "times faster than the reference" (reference time / our time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np

TARGETS = {"single": 5.0, 64: 3.0, 1024: 0.5}


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=7, help="round-robin repeats; medians are reported (7)")
    parser.add_argument("--single-steps", type=int, default=20000, help="single-env steps per timed chunk (20000)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 1024, 16384],
                        help="vector env sizes N (64 1024 16384)")
    parser.add_argument("--vector-env-steps", type=int, default=400000,
                        help="env-steps per timed vector chunk, i.e. N x batch steps (400000)")
    parser.add_argument("--solve-ivp-steps", type=int, default=100, help="steps per solve_ivp chunk (100)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the results as JSON instead of a table")
    parser.add_argument("--plot", metavar="PATH", default=None,
                        help="also save a bar chart of the ratios against the targets (PNG or SVG)")
    parser.add_argument("--cold-start", action="store_true",
                        help="also time the first start in fresh processes: an empty numba cache (the first use on "
                             "a machine) and a warm one")
    parser.add_argument("--markdown", metavar="PATH", default=None,
                        help="also write the results as a markdown page (e.g. docs/performance.md)")


def _single_case(env_id: str, n_steps: int, seed: int) -> Callable[[], float]:
    import gymnasium as gym

    env = gym.make(env_id)
    space = env.action_space
    rng = np.random.default_rng(seed)
    actions = rng.uniform(space.low, space.high, (4096,) + space.shape).astype(space.dtype)
    env.reset(seed=seed)

    def run() -> float:
        step, reset = env.step, env.reset
        t0 = time.perf_counter()
        for k in range(n_steps):
            _, _, terminated, truncated, _ = step(actions[k & 4095])
            if terminated or truncated:
                reset()
        return (time.perf_counter() - t0) / n_steps
    return run


def _vector_case(env_id: str, num_envs: int, n_steps: int, seed: int) -> Callable[[], float]:
    import gymnasium as gym

    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
    space = envs.action_space
    rng = np.random.default_rng(seed)
    if env_id.startswith("CartPole"):
        actions = rng.integers(0, 2, (16, num_envs))
    else:
        actions = rng.uniform(space.low, space.high, (16,) + space.shape).astype(space.dtype)
    envs.reset(seed=seed)

    def run() -> float:
        step = envs.step
        t0 = time.perf_counter()
        for k in range(n_steps):
            step(actions[k & 15])
        return (time.perf_counter() - t0) / n_steps
    return run


def _solve_ivp_case(n_steps: int, seed: int) -> Callable[[], float]:
    from scipy.integrate import solve_ivp

    from .physics import SliderCrankModel, SliderCrankParams

    model = SliderCrankModel(SliderCrankParams.paper())
    p = model.params
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (256, 2))
    y0 = np.array([0.0, 0.0, 0.4 * p.omega_1, 0.0])

    def run() -> float:
        y = y0.copy()
        t0 = time.perf_counter()
        for k in range(n_steps):
            torque, voltage = actions[k & 255] * (p.torque_limit, p.voltage_limit)

            def rhs(t, s, torque=torque, voltage=voltage):
                return np.concatenate([s[2:], model.accelerations(s[:2], s[2:], torque, voltage)])
            y = solve_ivp(rhs, (0.0, 0.01), y).y[:, -1]
            if abs(y[2]) > 3 * p.omega_1:
                y = y0.copy()
        return (time.perf_counter() - t0) / n_steps
    return run


def measure(repeats: int = 7, single_steps: int = 20000, sizes=(64, 1024, 16384), vector_env_steps: int = 400000,
            solve_ivp_steps: int = 100, seed: int = 0, progress: bool = True) -> dict:
    """Seconds per step (median over ``repeats`` round-robin chunks) of every case."""
    import slidercrank_env  # noqa: F401  (registers the ids)

    cases: dict[str, Callable[[], float]] = {
        "Pendulum-v1": _single_case("Pendulum-v1", single_steps, seed),
        "SliderCrank-v0": _single_case("SliderCrank-v0", single_steps, seed),
        "SliderCrankConstantSpeed-v0": _single_case("SliderCrankConstantSpeed-v0", single_steps, seed),
        "solve_ivp": _solve_ivp_case(solve_ivp_steps, seed),
    }
    for n in sizes:
        steps = max(5, vector_env_steps // n)
        cases[f"CartPoleVectorEnv N={n}"] = _vector_case("CartPole-v1", n, steps, seed)
        cases[f"SliderCrankVectorEnv N={n}"] = _vector_case("SliderCrank-v0", n, steps, seed)
    for run in cases.values():  # warm up: compilation, caches
        run()
    times: dict[str, list[float]] = {name: [] for name in cases}
    rounds = range(repeats)
    if progress:
        from tqdm import tqdm

        rounds = tqdm(rounds, desc="bench (round-robin)", unit="round")
    for _ in rounds:
        for name, run in cases.items():
            times[name].append(run())
    return {name: statistics.median(ts) for name, ts in times.items()}


def table(seconds: dict, sizes) -> list[dict]:
    """Rows: case, our µs per (batch) step, env-steps/s, reference, its µs, ratio, target."""
    rows = []

    def row(case, ours, ref_name, n=1, target=None):
        t, r = seconds[ours], seconds[ref_name]
        rows.append({"case": case, "us_per_step": t * 1e6, "env_steps_per_s": n / t, "reference": ref_name,
                     "reference_us_per_step": r * 1e6, "ratio": r / t, "target": target})
    row("single SliderCrank-v0 (gym.make)", "SliderCrank-v0", "Pendulum-v1", target=TARGETS["single"])
    row("single SliderCrankConstantSpeed-v0 (gym.make)", "SliderCrankConstantSpeed-v0", "Pendulum-v1")
    for n in sizes:
        row(f"vector SliderCrank-v0 N={n}", f"SliderCrankVectorEnv N={n}", f"CartPoleVectorEnv N={n}", n,
            TARGETS.get(n))
    row("single SliderCrank-v0 vs solve_ivp stepping", "SliderCrank-v0", "solve_ivp")
    return rows


def format_table(rows: list[dict]) -> str:
    head = (f"{'case':<48} {'us/step':>10} {'env-steps/s':>12} {'reference':<28} {'ref us':>9} {'ratio':>7} "
            f"{'target':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        target = "" if r["target"] is None else f">={r['target']:g}x"
        lines.append(f"{r['case']:<48} {r['us_per_step']:>10.2f} {r['env_steps_per_s']:>12.3g} {r['reference']:<28} "
                     f"{r['reference_us_per_step']:>9.2f} {r['ratio']:>6.2f}x {target:>7}")
    lines.append("ratio = reference time / our time per (batch) step: above 1 we are faster.")
    return "\n".join(lines)


def plot(rows: list[dict], path: str) -> None:
    """Bar chart of the ratios (log scale), the targets as ticks, parity as a line."""
    import matplotlib.pyplot as plt

    cases = [r for r in rows if "solve_ivp" not in r["case"]]
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    x = np.arange(len(cases))
    ratios = [r["ratio"] for r in cases]
    colors = ["tab:blue" if not r["target"] else "tab:green" if r["ratio"] >= r["target"] else "tab:orange"
              for r in cases]
    ax.bar(x, ratios, color=colors)
    for i, r in enumerate(cases):
        ax.text(i, r["ratio"] * 1.08, f"{r['ratio']:.2f}x", ha="center", fontsize=8)
        if r["target"]:
            ax.plot([i - 0.4, i + 0.4], [r["target"]] * 2, color="tab:red", lw=2)
    ax.axhline(1.0, color="0.4", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_ylim(top=1.5 * max(ratios + [r["target"] for r in cases if r["target"]]))
    from matplotlib.ticker import FuncFormatter

    def label(v, _pos):
        return f"{v:g}" if round(v / 10 ** np.floor(np.log10(v))) in (1, 2, 3, 5) else ""
    ax.yaxis.set_major_formatter(FuncFormatter(label))
    ax.yaxis.set_minor_formatter(FuncFormatter(label))
    ax.set_xticks(x, [r["case"].replace(" (gym.make)", "").replace("SliderCrank", "SC").replace("single ", "single\n")
                      .replace("vector ", "vector\n") for r in cases], fontsize=8)
    ax.set_ylabel("times faster than reference")
    ax.set_title("slidercrank bench: ratio to Pendulum-v1 / CartPoleVectorEnv "
                 "(red: target; green met, orange missed)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


#: What a fresh process times: the import, then the first single env, then the first vector env.
_FIRST_START = """
import time
t0 = time.perf_counter()
import gymnasium as gym, numpy as np, slidercrank_env
t1 = time.perf_counter()
env = gym.make("SliderCrank-v0"); env.reset(seed=0); env.step(np.zeros(2, dtype=np.float32))
t2 = time.perf_counter()
venv = gym.make_vec("SliderCrank-v0", num_envs=8, vectorization_mode="vector_entry_point")
venv.reset(seed=0); venv.step(np.zeros((8, 2), dtype=np.float32))
t3 = time.perf_counter()
print(t1 - t0, t2 - t0, t3 - t2)
"""


def first_start(cold: bool) -> dict:
    """Seconds of a fresh process: ``import`` alone, ``import`` to the first single-env step,
    and the first vector-env step after it; ``cold``: with an empty numba cache."""
    import os
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, **({"NUMBA_CACHE_DIR": cache} if cold else {})}
        out = subprocess.run([sys.executable, "-c", _FIRST_START], capture_output=True, text=True, env=env,
                             check=True, timeout=900).stdout.split()
    return dict(zip(("import_s", "single_s", "vector_after_s"), (float(x) for x in out)))


def markdown(rows: list[dict], starts: dict | None, command: str) -> str:
    """The bench as a markdown page: the machine, the command, the table, the first starts."""
    lines = ["# Performance", "", f"Command: `{command}` (written by it).", "",
             f"Machine: {platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPUs.", "",
             "Ratio = the reference's time per (batch) step / ours: above 1 we are faster. All cases run in one "
             "process, round-robin, medians over the repeats.", "",
             "| case | µs per (batch) step | env-steps/s | reference | reference µs | ratio | target |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        target = "" if r["target"] is None else f"≥ {r['target']:g}×"
        lines.append(f"| {r['case']} | {r['us_per_step']:.2f} | {r['env_steps_per_s']:.3g} | {r['reference']} | "
                     f"{r['reference_us_per_step']:.2f} | {r['ratio']:.2f}× | {target} |")
    if starts:
        lines += ["", "## First start", "",
                  "A fresh process: `import slidercrank_env`, then `gym.make` + reset + step of SliderCrank-v0, then "
                  "the first native vector env (N = 8). Cold: an empty numba cache, the first use on a machine "
                  "(`python -m slidercrank_env.precompile` pays it once); warm: the kernels loaded from the cache.",
                  "", "| start | import [s] | to the first single step [s] | first vector step after it [s] |",
                  "|---|---|---|---|"]
        for name, t in starts.items():
            lines.append(f"| {name} | {t['import_s']:.2f} | {t['single_s']:.2f} | {t['vector_after_s']:.2f} |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1 or args.single_steps < 1 or args.vector_env_steps < 1 or args.solve_ivp_steps < 1:
        raise SystemExit("bench: --repeats and the step counts must be positive")
    seconds = measure(args.repeats, args.single_steps, args.sizes, args.vector_env_steps, args.solve_ivp_steps,
                      args.seed, progress=not args.json)
    rows = table(seconds, args.sizes)
    if args.json:
        print(json.dumps({"machine": platform.platform(), "python": platform.python_version(),
                          "repeats": args.repeats, "rows": rows}, indent=2))
    else:
        print(format_table(rows))
    starts = {"cold": first_start(True), "warm": first_start(False)} if args.cold_start else None
    if starts and not args.json:
        print("\n".join(f"first start, {k}: import {t['import_s']:.2f} s, first single step {t['single_s']:.2f} s, "
                        f"first vector step {t['vector_after_s']:.2f} s more" for k, t in starts.items()))
    if args.plot:
        plot(rows, args.plot)
        if not args.json:
            print(f"saved {args.plot}")
    if args.markdown:
        import sys

        with open(args.markdown, "w") as fh:
            fh.write(markdown(rows, starts, "slidercrank " + " ".join(sys.argv[1:])))
        if not args.json:
            print(f"wrote {args.markdown}")
    return 0
