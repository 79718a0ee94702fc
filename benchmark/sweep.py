"""``slidercrank sweep SPEC.json``: a grid of trainings run as Ray Tune trials.

A sweep is the grid algorithms x tasks x env options x hyperparameter overrides x seeds.
Each trial is one :func:`agents.train.train` run with its usual run folder; Ray Tune only
schedules the trials, on a local Ray instance (started for the sweep) or on an existing
cluster (``--address`` or the ``RAY_ADDRESS`` environment variable).

SPEC (a JSON object; only ``algos``, ``tasks`` and ``seeds`` are required)::

    {
      "_doc": "...",                           free text, ignored
      "name": "seeds",                         sweep folder name (default: the file's stem)
      "algos": ["ppo", "sac"],                 any of agents.policy.ALGOS (ppo, sac, tqc, crossq)
      "tasks": ["SliderCrankConstantSpeed-v0", "SliderCrank-v0"],
      "seeds": [0, 1, 2, 3, 4],                training seeds (distinct integers >= 0)
      "env_options": [{}],                     grid axis: env kwargs, merged into env_kwargs
      "overrides": [{}],                       grid axis: config overrides for every algo
      "config": {"ppo": {...}, "sac": {...}},  per-algo base, below "overrides"
      "exclude": [{"algo": "sac", "task": "SliderCrank-v0"}],   grid points to leave out
      "resources": {"cpu": 1, "gpu": 0},       Ray resources per trial
      "max_failures": 1,                       retries of a failed trial
      "max_concurrent": null,                  at most this many trials at once (null: Ray decides)
      "torch_threads": 1,
      "eval_episodes": 0                       > 0: also evaluate each final model on the protocol
    }

Overrides and ``config`` blocks have the shape of a block of ``agents/configs/ALGO.json``
(``total_timesteps``, ``n_envs``, ``eval``, ``hyperparams``, ...); the trial's config is
default <- task block <- ``config[algo]`` <- override <- env options.

Sweep folder (``--out``, default ``runs/sweeps/NAME``)::

    spec.json                   the spec of the last invocation
    trials/TRIAL/               the run folder of one trial (model.zip, meta.json, ...)
    trials/TRIAL/trial.json     written last: the trial's config and results (its completion mark)
    summary.csv, summary.json   one row per trial, in grid order
    ray/                        Ray Tune's experiment state and per-trial logs

TRIAL is ``ALGO_TASK_sSEED`` (plus ``_envI`` / ``_hpJ`` when those axes have several entries).

Faults: Tune retries a failed trial ``max_failures`` times. ``--resume`` reruns a sweep in
its folder: a trial whose ``trial.json`` exists and holds the same trial config is not run
again; a partial run folder (a trial killed mid-training) continues from its latest
checkpoint, as ``slidercrank train --resume`` does (a folder of another config is deleted
and trained afresh). The run folders are the state, so resuming works after any kill and on
another cluster. Trainings are seeded (torch threads 1) and checkpoints hold the envs and
random generators, so a resumed sweep gives the results of an uninterrupted one.

Ray is imported only when a sweep runs (``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.policy import ALGOS
from agents.train import deep_merge, resolve_config
from slidercrank_env.envs.config import task_id

SPEC_KEYS = ("_doc", "name", "algos", "tasks", "seeds", "env_options", "overrides", "config", "exclude", "resources",
             "max_failures", "max_concurrent", "torch_threads", "eval_episodes")
EXCLUDE_KEYS = ("algo", "task", "seed")
RESOURCE_KEYS = ("cpu", "gpu")
TRIAL_FILE = "trial.json"
SUMMARY_FIELDS = ("trial", "algo", "task", "seed", "env_options", "overrides", "final_eval_return",
                  "final_eval_timestep", "eval_return_mean", "eval_rms_w_mm", "train_wall_s", "trial_wall_s",
                  "status", "error", "run_dir")


# ----- the spec ----------------------------------------------------------------------------
def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _dict_list(name: str, value: Any) -> list[dict]:
    if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
        raise ValueError(f"{name} must be a non-empty list of JSON objects, got {value!r}")
    return copy.deepcopy(value)


def _distinct(name: str, values: list) -> None:
    if len(set(map(json.dumps, values))) != len(values):
        raise ValueError(f"{name} must not repeat an entry, got {values!r}")


@dataclass(frozen=True)
class Trial:
    """One grid point: a training of ``algo`` on ``task`` with ``seed`` and merged ``overrides``
    (config data for :func:`agents.train.train`, env options already under ``env_kwargs``)."""

    trial_id: str
    algo: str
    task: str
    seed: int
    env_options: dict
    overrides: dict

    def config(self) -> dict:
        return {"trial": self.trial_id, "algo": self.algo, "task": self.task, "seed": self.seed,
                "env_options": self.env_options, "overrides": self.overrides}


@dataclass(frozen=True)
class SweepSpec:
    """A sweep: the grid ``algos x tasks x env_options x overrides x seeds`` less ``exclude``.

    Field meanings are those of the module docstring's SPEC; every value is validated here
    (ValueError naming the field). :meth:`from_json` reads a JSON object with the same keys."""

    name: str
    algos: tuple[str, ...]
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    env_options: tuple[dict, ...] = ({},)
    overrides: tuple[dict, ...] = ({},)
    config: dict = field(default_factory=dict)
    exclude: tuple[dict, ...] = ()
    resources: dict = field(default_factory=lambda: {"cpu": 1, "gpu": 0})
    max_failures: int = 1
    max_concurrent: int | None = None
    torch_threads: int = 1
    eval_episodes: int = 0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or any(c in self.name for c in "/\\:"):
            raise ValueError(f"name must be a non-empty string usable as a folder name, got {self.name!r}")
        set_ = lambda key, value: object.__setattr__(self, key, value)
        set_("algos", self._algos(self.algos))
        set_("tasks", self._tasks(self.tasks))
        set_("seeds", self._seeds(self.seeds))
        set_("env_options", tuple(_dict_list("env_options", list(self.env_options))))
        set_("overrides", tuple(_dict_list("overrides", list(self.overrides))))
        _distinct("env_options", list(self.env_options))
        _distinct("overrides", list(self.overrides))
        set_("config", self._config(self.config))
        set_("exclude", self._exclude(self.exclude))
        set_("resources", self._resources(self.resources))
        for key, lo in (("max_failures", 0), ("torch_threads", 1), ("eval_episodes", 0)):
            value = getattr(self, key)
            if not _is_int(value) or value < lo:
                raise ValueError(f"{key} must be an integer >= {lo}, got {value!r}")
        if self.max_concurrent is not None and (not _is_int(self.max_concurrent) or self.max_concurrent < 1):
            raise ValueError(f"max_concurrent must be null or a positive integer, got {self.max_concurrent!r}")
        trials = self.trials()
        if not trials:
            raise ValueError("exclude leaves no trial in the grid")
        for trial in trials:
            resolve_config(trial.algo, trial.task, overrides=trial.overrides)

    @staticmethod
    def _algos(algos) -> tuple[str, ...]:
        if not isinstance(algos, (list, tuple)) or not algos or any(a not in ALGOS for a in algos):
            raise ValueError(f"algos must be a non-empty list of {ALGOS}, got {algos!r}")
        _distinct("algos", list(algos))
        return tuple(algos)

    @staticmethod
    def _tasks(tasks) -> tuple[str, ...]:
        if not isinstance(tasks, (list, tuple)) or not tasks:
            raise ValueError(f"tasks must be a non-empty list of env ids, got {tasks!r}")
        try:
            out = [task_id(t) for t in tasks]
        except ValueError as err:
            raise ValueError(f"tasks: {err}") from None
        _distinct("tasks", out)
        return tuple(out)

    @staticmethod
    def _seeds(seeds) -> tuple[int, ...]:
        if not isinstance(seeds, (list, tuple)) or not seeds or not all(_is_int(s) and s >= 0 for s in seeds):
            raise ValueError(f"seeds must be a non-empty list of integers >= 0, got {seeds!r}")
        _distinct("seeds", list(seeds))
        return tuple(seeds)

    def _config(self, config) -> dict:
        if not isinstance(config, dict) or any(k not in ALGOS or not isinstance(v, dict) for k, v in config.items()):
            raise ValueError(f"config must map algo names {ALGOS} to config objects, got {config!r}")
        return copy.deepcopy(config)

    def _exclude(self, exclude) -> tuple[dict, ...]:
        if not isinstance(exclude, (list, tuple)) or not all(isinstance(e, dict) and e for e in exclude):
            raise ValueError(f"exclude must be a list of non-empty JSON objects, got {exclude!r}")
        out = []
        for entry in exclude:
            unknown = sorted(set(entry) - set(EXCLUDE_KEYS))
            if unknown:
                raise ValueError(f"exclude: unknown key(s) {unknown}; valid: {list(EXCLUDE_KEYS)}")
            entry = dict(entry)
            if "task" in entry:
                entry["task"] = self._tasks([entry["task"]])[0]
            out.append(entry)
        return tuple(out)

    @staticmethod
    def _resources(resources) -> dict:
        if not isinstance(resources, dict):
            raise ValueError(f"resources must be a JSON object with keys {list(RESOURCE_KEYS)}, got {resources!r}")
        unknown = sorted(set(resources) - set(RESOURCE_KEYS))
        if unknown:
            raise ValueError(f"resources: unknown key(s) {unknown}; valid: {list(RESOURCE_KEYS)}")
        out = {"cpu": 1, "gpu": 0, **resources}
        for key, value in out.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"resources.{key} must be a finite number >= 0, got {value!r}")
        if out["cpu"] <= 0:
            raise ValueError(f"resources.cpu must be > 0, got {out['cpu']!r}")
        return out

    @classmethod
    def from_json(cls, data: Any, default_name: str = "sweep") -> SweepSpec:
        if not isinstance(data, dict):
            raise ValueError(f"a sweep spec must be a JSON object, got {type(data).__name__}")
        unknown = sorted(set(data) - set(SPEC_KEYS))
        if unknown:
            raise ValueError(f"unknown spec key(s) {unknown}; valid: {list(SPEC_KEYS)}")
        missing = [k for k in ("algos", "tasks", "seeds") if k not in data]
        if missing:
            raise ValueError(f"the spec needs key(s) {missing}")
        kwargs = {"name": default_name, **{k: v for k, v in data.items() if k != "_doc"}}
        for key in ("env_options", "overrides", "exclude"):
            if key in kwargs and isinstance(kwargs[key], list):
                kwargs[key] = tuple(kwargs[key])
        return cls(**kwargs)

    @classmethod
    def load(cls, path: str | Path) -> SweepSpec:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"spec {path} is not valid JSON: {err}") from None
        return cls.from_json(data, default_name=path.stem)

    def to_json(self) -> dict:
        return {key: (list(v) if isinstance(v := getattr(self, key), tuple) else v) for key in SPEC_KEYS[1:]}

    def _excluded(self, algo: str, task: str, seed: int) -> bool:
        point = {"algo": algo, "task": task, "seed": seed}
        return any(all(point[k] == v for k, v in entry.items()) for entry in self.exclude)

    def trials(self) -> list[Trial]:
        out = []
        for algo in self.algos:
            for task in self.tasks:
                for i, env_options in enumerate(self.env_options):
                    for j, override in enumerate(self.overrides):
                        for seed in self.seeds:
                            if self._excluded(algo, task, seed):
                                continue
                            name = f"{algo}_{task}" + (f"_env{i}" if len(self.env_options) > 1 else "")
                            name += (f"_hp{j}" if len(self.overrides) > 1 else "") + f"_s{seed}"
                            merged = deep_merge(self.config.get(algo, {}), override)
                            merged = deep_merge(merged, {"env_kwargs": env_options})
                            out.append(Trial(name, algo, task, seed, copy.deepcopy(env_options), merged))
        return out


# ----- one trial (runs in a Ray worker) -----------------------------------------------------
def read_trial(run_dir: Path) -> dict | None:
    """The completed trial's record, or None if the trial did not finish."""
    try:
        return json.loads((run_dir / TRIAL_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _final_eval(run_dir: Path) -> tuple[float, int]:
    import numpy as np

    path = run_dir / "evaluations.npz"
    if not path.is_file():
        return math.nan, -1
    data = np.load(path)
    return float(data["results"][-1].mean()), int(data["timesteps"][-1])


def _train_trial(config: dict, run_dir: Path, torch_threads: int) -> None:
    """Train the trial into ``run_dir``, continuing a partial run of the same config."""
    from agents.train import train_continuing

    train_continuing(config["algo"], config["task"], run_dir, seed=config["seed"], torch_threads=torch_threads,
                     quiet=True, command=f"slidercrank sweep (trial {config['trial']})", overrides=config["overrides"])


def execute_trial(config: dict, run_dir: str | Path, torch_threads: int = 1, eval_episodes: int = 0) -> dict:
    """Train one trial into ``run_dir`` (continuing a partial run); returns its record."""
    started = time.time()
    run_dir = Path(run_dir)
    _train_trial(config, run_dir, torch_threads)
    meta = json.loads((run_dir / "meta.json").read_text())
    final_return, final_step = _final_eval(run_dir)
    record = {"config": config, "final_eval_return": final_return, "final_eval_timestep": final_step,
              "train_wall_s": meta["wall_time_s"]}
    if eval_episodes:
        from agents.policy import load_agent
        from slidercrank_env import evaluation as E

        cfg = json.loads((run_dir / "config.json").read_text())
        evaluation = E.evaluate(load_agent(run_dir), config["task"], cfg["env_kwargs"], n_episodes=eval_episodes)
        (run_dir / "evaluation.json").write_text(json.dumps(evaluation.to_dict(), indent=1))
        summary = evaluation.summary()
        record.update(eval_return_mean=summary["return"]["mean"], eval_rms_w_mm=summary["rms_w_mm"]["mean"])
    record["trial_wall_s"] = round(time.time() - started, 3)
    (run_dir / TRIAL_FILE).write_text(json.dumps(record, indent=2))
    return record


def _tune_trainable(config: dict) -> None:
    from ray import tune

    job = config["job"]
    record = execute_trial(job["trial"], job["run_dir"], job["torch_threads"], job["eval_episodes"])
    tune.report({k: v for k, v in record.items() if k != "config"})


# ----- the sweep ---------------------------------------------------------------------------
def _import_ray():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    try:
        import ray
        from ray import tune
    except ImportError as err:
        raise ImportError('slidercrank sweep needs Ray Tune: pip install -e ".[ray]"') from err
    return ray, tune


def _progress_callback(tune, total: int, done: int):
    from tqdm.auto import tqdm

    class Progress(tune.Callback):
        """A tqdm bar over the trials; made at the experiment's start (Tune pickles its callbacks)."""

        bar = None

        def setup(self, **info):
            self.bar = tqdm(total=total, initial=done, desc="sweep", unit="trial")

        def __getstate__(self):
            return {}

        def on_trial_complete(self, iteration, trials, trial, **info):
            self.bar.update(1)

        def on_experiment_end(self, trials, **info):
            self.bar.close()

    return Progress()


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, address: str | None = None, resume: bool = False,
              progress: bool = True) -> list[dict]:
    """Run (or resume) ``spec`` into ``out_dir``; returns the summary rows (grid order).

    A running Ray (``ray.is_initialized()``) is used as it is; otherwise ``address`` (or
    ``RAY_ADDRESS``) names a cluster to join, and without either a local instance is
    started and shut down at the end."""
    out = Path(out_dir).resolve()
    trials_dir = out / "trials"
    trials = spec.trials()
    if not resume and trials_dir.is_dir() and any(trials_dir.iterdir()):
        raise ValueError(f"sweep folder {out} already holds trials; pass --resume to continue it "
                         "or --out for a new folder")
    trials_dir.mkdir(parents=True, exist_ok=True)
    (out / "spec.json").write_text(json.dumps(spec.to_json(), indent=2))
    todo = [t for t in trials if not _finished(trials_dir / t.trial_id, t)]
    errors: dict[str, str] = {}
    if todo:
        errors = _run_tune(spec, out, todo, len(trials) - len(todo), address, progress)
    rows = [_summary_row(t, trials_dir / t.trial_id, errors.get(t.trial_id), out) for t in trials]
    write_summary(out, rows)
    return rows


def _finished(run_dir: Path, trial: Trial) -> bool:
    record = read_trial(run_dir)
    if record is None:
        return False
    if record["config"] != json.loads(json.dumps(trial.config())):
        raise ValueError(f"trial {trial.trial_id} in {run_dir} was run with another config; "
                         "use a new --out folder for a changed spec")
    return True


def _run_tune(spec: SweepSpec, out: Path, todo: list[Trial], done: int, address: str | None,
              progress: bool) -> dict[str, str]:
    ray, tune = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        address = address or os.environ.get("RAY_ADDRESS") or None
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        jobs = [{"trial": t.config(), "run_dir": str(out / "trials" / t.trial_id), "torch_threads": spec.torch_threads,
                   "eval_episodes": spec.eval_episodes} for t in todo]
        trainable = tune.with_resources(_tune_trainable, dict(spec.resources))
        run_config = tune.RunConfig(
            name=time.strftime("tune-%Y%m%d-%H%M%S"), storage_path=str(out / "ray"), verbose=0,
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
            callbacks=[_progress_callback(tune, done + len(todo), done)] if progress else None)
        tune_config = tune.TuneConfig(max_concurrent_trials=spec.max_concurrent, reuse_actors=True,
                                      trial_dirname_creator=lambda trial: _job_id(trial.config))
        tuner = tune.Tuner(trainable, param_space={"job": tune.grid_search(jobs)}, tune_config=tune_config,
                           run_config=run_config)
        results = tuner.fit()
        errors = {}
        for result in results:
            if result.error is not None:
                errors[_job_id(result.config)] = f"{type(result.error).__name__}: {result.error}"
        return errors
    finally:
        if started_here:
            ray.shutdown()


def _job_id(tune_config: dict) -> str:
    return tune_config["job"]["trial"]["trial"]


def _summary_row(trial: Trial, run_dir: Path, error: str | None, out: Path) -> dict:
    record = read_trial(run_dir)
    row = {"trial": trial.trial_id, "algo": trial.algo, "task": trial.task, "seed": trial.seed,
           "env_options": trial.env_options, "overrides": trial.overrides, "run_dir": str(run_dir.relative_to(out))}
    if record is None:
        return {**row, "status": "failed" if error else "not run", "error": error or ""}
    keys = ("final_eval_return", "final_eval_timestep", "eval_return_mean", "eval_rms_w_mm", "train_wall_s",
            "trial_wall_s")
    return {**row, **{k: record.get(k) for k in keys}, "status": "done", "error": ""}


def write_summary(out: Path, rows: list[dict]) -> None:
    (out / "summary.json").write_text(json.dumps(rows, indent=2))
    with open(out / "summary.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=SUMMARY_FIELDS)
        writer.writeheader()
        for row in rows:
            flat = {k: (json.dumps(v, sort_keys=True) if isinstance(v, dict) else v) for k, v in row.items()}
            writer.writerow({k: ("" if flat.get(k) is None else flat.get(k)) for k in SUMMARY_FIELDS})


# ----- CLI ---------------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = __doc__[__doc__.index("SPEC ("):__doc__.index("Ray is imported")]
    parser.add_argument("spec", metavar="SPEC.json", help="the sweep's grid (see below; examples in agents/configs/sweeps)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster to join, e.g. 'auto' or HOST:6379 (default: $RAY_ADDRESS, else a local Ray)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the sweep in its folder: finished trials are kept, the rest are (re)run")
    parser.add_argument("--out", default=None, help="sweep folder (default runs/sweeps/NAME)")


def run(args: argparse.Namespace) -> int:
    spec = SweepSpec.load(args.spec)
    out = Path(args.out or Path("runs") / "sweeps" / spec.name)
    started = time.time()
    rows = run_sweep(spec, out, address=args.address, resume=args.resume)
    done = sum(r["status"] == "done" for r in rows)
    print(f"{done}/{len(rows)} trials done in {time.time() - started:.1f} s -> {out}/summary.csv")
    for row in rows:
        if row["status"] != "done":
            print(f"  {row['trial']}: {row['status']} {row['error']}")
    return 0 if done == len(rows) else 1
