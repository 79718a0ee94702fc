"""Ray Tune's overhead per sweep trial: ``python -m benchmark.sweep_overhead [--seeds N]``.

Runs N tiny PPO trainings (agents/configs/sweeps/tiny.json) one at a time (max_concurrent 1,
so wall times add up) into a temporary folder and prints, per trial, the sweep's wall time
minus the trainings' own: ``trial_wall_s`` is the whole ``agents.train.train`` call in the
worker (env and model construction, learning, saving, learning curve), ``train_wall_s`` the
``model.learn`` part of it. Ray's start and shutdown are reported separately.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from benchmark.sweep import SweepSpec, _import_ray, run_sweep

TINY = Path(__file__).resolve().parents[1] / "agents" / "configs" / "sweeps" / "tiny.json"


def measure(n_seeds: int, out: Path) -> dict:
    spec = SweepSpec.from_json({**json.loads(TINY.read_text()), "algos": ["ppo"], "seeds": list(range(n_seeds)),
                                "max_concurrent": 1})
    ray, _tune = _import_ray()
    started = time.perf_counter()
    ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    ray_start = time.perf_counter() - started
    started = time.perf_counter()
    rows = run_sweep(spec, out, progress=False)
    sweep = time.perf_counter() - started
    started = time.perf_counter()
    ray.shutdown()
    ray_stop = time.perf_counter() - started
    trial = sum(r["trial_wall_s"] for r in rows)
    learn = sum(r["train_wall_s"] for r in rows)
    return {"trials": len(rows), "ray_start_s": ray_start, "ray_shutdown_s": ray_stop, "sweep_s": sweep,
            "sum_trial_wall_s": trial, "sum_learn_s": learn, "overhead_per_trial_s": (sweep - trial) / len(rows),
            "overhead_vs_learn_per_trial_s": (sweep - learn) / len(rows)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=4, help="number of tiny trials (default 4)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        result = measure(args.seeds, Path(tmp) / "overhead")
    for key, value in result.items():
        print(f"{key:30s} {value:.2f}" if isinstance(value, float) else f"{key:30s} {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
