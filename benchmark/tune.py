"""``slidercrank tune SPEC.json``: hyperparameter search on Ray Tune.

Optuna's TPE sampler (``ray.tune.search.optuna.OptunaSearch``) proposes configs from the
spec's ``search`` space; ASHA (``ray.tune.schedulers.ASHAScheduler``) stops the weaker trials
early. A trial is one :func:`agents.train.train` run per training seed, each with its usual
run folder; while it trains, the model is evaluated with
:func:`slidercrank_env.evaluation.evaluate` every ``eval_interval`` env steps on the *tuning
episodes* (env seeds ``tuning_seed_start``, ``+1``, ...; 2000 on by default, disjoint from
the evaluation seeds 1000-1009 of ``slidercrank compare``), and the mean of ``metric`` over
those episodes is reported to Tune. Ray runs locally (started for the study) or on a cluster
(``--address`` or ``RAY_ADDRESS``), as for ``slidercrank sweep``.

SPEC (a JSON object; ``algo``, ``task``, ``search`` and ``total_timesteps`` are required)::

    {
      "_doc": "...",                           free text, ignored
      "name": "ppo_small",                     study folder name (default: the file's stem)
      "algo": "ppo",                           a name of agents.policy.ALGORITHMS
      "task": "SliderCrank-v0",                env id
      "env_kwargs": {},                        env options (merged into the config's env_kwargs)
      "config": {"n_envs": 64},                base config block (the shape of a block of
                                               agents/configs/ALGO.json), under the sampled values
      "search": {                              dotted config key -> distribution
        "hyperparams.learning_rate": {"loguniform": [1e-4, 3e-3]},
        "hyperparams.policy_kwargs.log_std_init": {"uniform": [-4, -1]},
        "hyperparams.n_epochs": {"randint": [3, 10]},          integers, both ends included
        "hyperparams.batch_size": {"lograndint": [256, 4096]}, integers, log scale, both ends
        "hyperparams.gamma": {"choice": [0.98, 0.99, 0.995]}   any JSON values
      },
      "num_samples": 16,                       trials (configs) to try
      "total_timesteps": 200000,               budget of a trial, per training seed
      "eval_interval": 25000,                  env steps between tuning evaluations
                                               (default total_timesteps / 10)
      "asha": {"grace_period": 50000,          ASHA in env steps (all seeds of a trial
               "reduction_factor": 2,          together); null: no early stopping
               "brackets": 1},
      "metric": "return",                      return (maximized) or rms_w_mm, peak_w_mm,
                                               speed_err_pct, settling_s, failed (minimized)
      "seeds": [0],                            training seeds of every trial
      "tuning_episodes": 5,                    episodes per tuning evaluation
      "tuning_seed_start": 2000,               their env seeds: start, start + 1, ...
      "search_seed": 0,                        seed of the TPE sampler
      "resources": {"cpu": 1, "gpu": 0},       Ray resources per trial
      "max_concurrent": null,                  at most this many trials at once (null: Ray decides)
      "max_failures": 1,                       retries of a failed trial
      "torch_threads": 1
    }

A trial's config is agents/configs/ALGO.json (default <- task block) <- ``config`` <-
``env_kwargs`` <- the sampled values <- ``total_timesteps``. Every key is checked before Ray
starts, each search dimension at its ends (every value of a ``choice``). A sampled value that
is a JSON object is merged as a config block is. With several training seeds a trial trains
them one after another; its reported step count runs over all of them (the budget is
``total_timesteps`` x seeds) and its score is the mean over the seeds trained so far of each
one's latest tuning evaluation.

Study folder (``--out``, default ``runs/tune/NAME``)::

    spec.json                   the spec
    trials.csv                  one row per trial: its sampled values, the last and best
                                score, the env steps reached, stopped early or not
    best.json                   the best trial: its config block (mergeable into
                                agents/configs/ALGO.json), score, trial id, sampled values
    best_config.json            that block as a config file: slidercrank train --config
    trials/TRIAL/params.json    the trial's sampled values and config block
    trials/TRIAL/sSEED/         the run folder of one training seed, with tuning.json
                                (the tuning evaluations of that run)
    ray/study/                  Ray Tune's experiment state (searcher, scheduler, trials)

The best trial is the one with the best last score among the trials that trained their
whole budget (the others, when none did).

``--resume`` continues an interrupted study: Tune restores the experiment (the Optuna
study, ASHA's rungs, the trials) and each unfinished trial continues from the latest
checkpoint of its run folder (``slidercrank train --resume``). A finished study is
reported as such and not run again.

Ray and Optuna are imported only when a study runs (``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.train import ConfigError, deep_merge, differing_keys, read_json, resolve_config
from slidercrank_env import evaluation as E
from slidercrank_env.envs.config import task_id

from .sweep import SweepSpec, _import_ray, _is_int

#: the env seeds of the evaluation protocol (``slidercrank compare`` / ``evaluate``: 10 episodes from 1000)
EVALUATION_SEEDS = tuple(E.default_seeds(10))
SPEC_KEYS = ("_doc", "name", "algo", "task", "env_kwargs", "config", "search", "num_samples", "total_timesteps",
             "eval_interval", "asha", "metric", "seeds", "tuning_episodes", "tuning_seed_start", "search_seed",
             "resources", "max_concurrent", "max_failures", "torch_threads")
REQUIRED_KEYS = ("algo", "task", "search", "total_timesteps")
ASHA_KEYS = ("grace_period", "reduction_factor", "brackets")
DISTRIBUTIONS = ("uniform", "loguniform", "randint", "lograndint", "choice")
#: metric -> mode (Evaluation.summary keys)
METRICS = {"return": "max", "rms_w_mm": "min", "peak_w_mm": "min", "speed_err_pct": "min", "settling_s": "min",
           "failed": "min"}
#: config keys the spec sets itself, so not searchable
RESERVED_KEYS = ("algo", "env_id", "seed", "total_timesteps")
EXPERIMENT = "study"
TUNING_FILE = "tuning.json"
PARAMS_FILE = "params.json"
TRIAL_FIELDS = ("trial", "status", "stopped_early", "steps", "budget", "last_score", "best_score", "best_step")


# ----- seeds -------------------------------------------------------------------------------
def tuning_seeds(n_episodes: int, start: int = 2000) -> list[int]:
    """The env seeds of the tuning episodes, refused where they meet :data:`EVALUATION_SEEDS`.

    >>> tuning_seeds(3)
    [2000, 2001, 2002]
    """
    seeds = E.default_seeds(n_episodes, start)
    check_disjoint(seeds)
    return seeds


def check_disjoint(seeds) -> None:
    """Tuning on the evaluation episodes would make the evaluation of a tuned agent optimistic."""
    shared = sorted(set(int(s) for s in seeds) & set(EVALUATION_SEEDS))
    if shared:
        raise ValueError(f"tuning seeds {shared} are evaluation seeds ({EVALUATION_SEEDS[0]}-{EVALUATION_SEEDS[-1]}, "
                         "slidercrank compare): tune on other episodes (tuning_seed_start >= 2000)")


# ----- the spec ----------------------------------------------------------------------------
def _unknown(source: str, block: dict, valid, prefix: str = "") -> None:
    for key in block:
        if key not in valid:
            raise ConfigError(f"{source}: unknown key {prefix + key!r}; valid keys: {', '.join(valid)}")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def set_dotted(block: dict, key: str, value) -> dict:
    """A copy of ``block`` with the dotted ``key`` set to ``value`` (a dict value is merged as a block)."""
    head, *rest = key.split(".")
    nested: dict = value
    for part in reversed(rest):
        nested = {part: nested}
    return deep_merge(block, {head: nested})


@dataclass(frozen=True)
class Dimension:
    """One search dimension: the dotted config key and its distribution."""

    key: str
    kind: str
    args: tuple

    @classmethod
    def parse(cls, key: str, value: Any, source: str) -> Dimension:
        where = f"search.{key}"
        if not isinstance(value, dict) or len(value) != 1:
            raise ConfigError(f"{source}: {where} must be one distribution, e.g. {{\"uniform\": [0, 1]}}; "
                              f"valid keys: {', '.join(DISTRIBUTIONS)}; got {value!r}")
        _unknown(source, value, DISTRIBUTIONS, f"{where}.")
        (kind, args), = value.items()
        if not isinstance(args, list) or not args:
            raise ConfigError(f"{source}: {where}.{kind} must be a non-empty list, got {args!r}")
        if kind == "choice":
            if len(set(map(json.dumps, args))) != len(args):
                raise ConfigError(f"{source}: {where}.choice must not repeat a value, got {args!r}")
            return cls(key, kind, tuple(copy.deepcopy(args)))
        integer = kind in ("randint", "lograndint")
        ok = len(args) == 2 and all(_is_int(a) if integer else _number(a) for a in args)
        lo, hi = (args + [None, None])[:2]
        ok = ok and (lo <= hi if integer else lo < hi) and (kind in ("uniform", "randint") or lo > 0)
        if not ok:
            what = "integers" if integer else "numbers"
            cond = "0 < low" if kind.startswith("log") else "low"
            raise ConfigError(f"{source}: {where}.{kind} must be [low, high], {what} with {cond} "
                              f"{'<=' if integer else '<'} high, got {args!r}")
        return cls(key, kind, (lo, hi))

    @property
    def encoded(self) -> bool:
        """A choice among values Optuna cannot hold (lists, objects) goes to it as JSON text."""
        return self.kind == "choice" and any(isinstance(v, (list, dict)) for v in self.args)

    def ends(self) -> tuple:
        """The values that the check of the spec tries."""
        return self.args

    def domain(self, tune):
        lo, hi = self.args[0], self.args[-1]
        if self.kind == "choice":
            return tune.choice([json.dumps(v) for v in self.args] if self.encoded else list(self.args))
        return {"uniform": lambda: tune.uniform(lo, hi), "loguniform": lambda: tune.loguniform(lo, hi),
                "randint": lambda: tune.randint(lo, hi + 1), "lograndint": lambda: tune.lograndint(lo, hi + 1)}[
            self.kind]()

    def decode(self, value):
        if self.encoded:
            return json.loads(value)
        if self.kind in ("randint", "lograndint"):
            return int(value)
        return value.item() if hasattr(value, "item") else value

    def to_json(self) -> dict:
        return {self.kind: list(self.args)}


@dataclass(frozen=True)
class TuneSpec:
    """A study: the fields of the module docstring's SPEC, every one checked here
    (:class:`~agents.train.ConfigError` naming ``source`` and the dotted key)."""

    name: str
    algo: str
    task: str
    search: tuple[Dimension, ...]
    total_timesteps: int
    env_kwargs: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    num_samples: int = 8
    eval_interval: int | None = None
    asha: dict | None = field(default_factory=dict)
    metric: str = "return"
    seeds: tuple[int, ...] = (0,)
    tuning_episodes: int = 5
    tuning_seed_start: int = 2000
    search_seed: int = 0
    resources: dict = field(default_factory=lambda: {"cpu": 1, "gpu": 0})
    max_concurrent: int | None = None
    max_failures: int = 1
    torch_threads: int = 1
    source: str = field(default="spec", compare=False)

    @property
    def mode(self) -> str:
        return METRICS[self.metric]

    @property
    def budget(self) -> int:
        """Env steps of a trial: all its training seeds."""
        return self.total_timesteps * len(self.seeds)

    @property
    def tuning_seeds(self) -> list[int]:
        return tuning_seeds(self.tuning_episodes, self.tuning_seed_start)

    def base_overrides(self) -> dict:
        """The config block under the sampled values (config <- env_kwargs)."""
        return deep_merge(self.config, {"env_kwargs": self.env_kwargs}) if self.env_kwargs else copy.deepcopy(self.config)

    def trial_block(self, params: Mapping[str, Any]) -> dict:
        """The config block of a trial with the sampled ``params`` (dotted key -> value)."""
        block = self.base_overrides()
        for dim in self.search:
            block = set_dotted(block, dim.key, params[dim.key])
        return block

    def trial_overrides(self, params: Mapping[str, Any]) -> dict:
        return {**self.trial_block(params), "total_timesteps": self.total_timesteps}

    # ----- reading and checking
    @classmethod
    def from_json(cls, data: Any, source: str = "spec", default_name: str = "tune") -> TuneSpec:
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: a tune spec must be a JSON object, got {type(data).__name__}")
        _unknown(source, data, SPEC_KEYS)
        missing = [k for k in REQUIRED_KEYS if k not in data]
        if missing:
            raise ConfigError(f"{source}: the spec needs key(s) {', '.join(missing)}")
        data = copy.deepcopy(data)
        data.pop("_doc", None)
        name = data.pop("name", default_name)
        if not isinstance(name, str) or not name or any(c in name for c in "/\\:"):
            raise ConfigError(f"{source}: name must be a non-empty string usable as a folder name, got {name!r}")
        search = data.pop("search")
        if not isinstance(search, dict) or not search:
            raise ConfigError(f"{source}: search must be a non-empty JSON object (dotted config key -> distribution), "
                              f"got {search!r}")
        dims = tuple(Dimension.parse(k, v, source) for k, v in search.items())
        return cls(name=name, search=dims, source=source, **data)

    @classmethod
    def load(cls, path: str | Path) -> TuneSpec:
        path = Path(path)
        return cls.from_json(read_json(path), source=str(path), default_name=path.stem)

    def to_json(self) -> dict:
        out = {"name": self.name, "algo": self.algo, "task": self.task, "env_kwargs": self.env_kwargs,
               "config": self.config, "search": {d.key: d.to_json() for d in self.search}}
        for key in SPEC_KEYS[7:]:
            value = getattr(self, key)
            out[key] = list(value) if isinstance(value, tuple) else value
        return json.loads(json.dumps(out))

    def __post_init__(self):
        src = self.source
        set_ = lambda key, value: object.__setattr__(self, key, value)  # noqa: E731
        from agents.policy import ALGOS

        if self.algo not in ALGOS:
            raise ConfigError(f"{src}: algo must be one of {list(ALGOS)}, got {self.algo!r}")
        try:
            set_("task", task_id(self.task))
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{src}: task: {err}") from None
        for key in ("env_kwargs", "config"):
            if not isinstance(getattr(self, key), dict):
                raise ConfigError(f"{src}: {key} must be a JSON object, got {getattr(self, key)!r}")
        if "total_timesteps" in self.config:
            raise ConfigError(f"{src}: config.total_timesteps: the budget of a trial is the spec's total_timesteps")
        for key, lo in (("num_samples", 1), ("total_timesteps", 1), ("tuning_episodes", 1), ("tuning_seed_start", 0),
                        ("search_seed", 0), ("max_failures", 0), ("torch_threads", 1)):
            value = getattr(self, key)
            if not _is_int(value) or value < lo:
                raise ConfigError(f"{src}: {key} must be an integer >= {lo}, got {value!r}")
        if self.eval_interval is None:
            set_("eval_interval", max(1, self.total_timesteps // 10))
        if not _is_int(self.eval_interval) or not 1 <= self.eval_interval <= self.total_timesteps:
            raise ConfigError(f"{src}: eval_interval must be an integer in [1, total_timesteps = "
                              f"{self.total_timesteps}], got {self.eval_interval!r}")
        if self.max_concurrent is not None and (not _is_int(self.max_concurrent) or self.max_concurrent < 1):
            raise ConfigError(f"{src}: max_concurrent must be null or a positive integer, got {self.max_concurrent!r}")
        if self.metric not in METRICS:
            raise ConfigError(f"{src}: metric must be one of {list(METRICS)}, got {self.metric!r}")
        seeds = self.seeds
        if not isinstance(seeds, (list, tuple)) or not seeds or not all(_is_int(s) and s >= 0 for s in seeds) \
                or len(set(seeds)) != len(seeds):
            raise ConfigError(f"{src}: seeds must be a non-empty list of distinct integers >= 0, got {seeds!r}")
        set_("seeds", tuple(seeds))
        try:
            check_disjoint(E.default_seeds(self.tuning_episodes, self.tuning_seed_start))
            set_("resources", SweepSpec._resources(self.resources))
        except ValueError as err:
            raise ConfigError(f"{src}: {err}") from None
        set_("asha", self._asha(self.asha))
        self._check_search()
        self._check_configs()

    def _asha(self, asha) -> dict | None:
        src = self.source
        if asha is None:
            return None
        if not isinstance(asha, dict):
            raise ConfigError(f"{src}: asha must be null or a JSON object; valid keys: {', '.join(ASHA_KEYS)}")
        _unknown(src, asha, ASHA_KEYS, "asha.")
        out = {"grace_period": None, "reduction_factor": 2, "brackets": 1, **asha}
        if out["grace_period"] is None:
            out["grace_period"] = self.eval_interval
        grace, factor, brackets = out["grace_period"], out["reduction_factor"], out["brackets"]
        if not _is_int(grace) or not 1 <= grace <= self.budget:
            raise ConfigError(f"{src}: asha.grace_period must be an integer in [1, the trial budget = {self.budget}] "
                              f"(env steps), got {grace!r}")
        if not _number(factor) or factor <= 1:
            raise ConfigError(f"{src}: asha.reduction_factor must be a number > 1, got {factor!r}")
        if not _is_int(brackets) or brackets < 1:
            raise ConfigError(f"{src}: asha.brackets must be a positive integer, got {brackets!r}")
        return out

    def _check_search(self) -> None:
        keys = [d.key for d in self.search]
        for key in keys:
            if not key or any(not part for part in key.split(".")):
                raise ConfigError(f"{self.source}: search: {key!r} is not a dotted config key")
            if key.split(".")[0] in RESERVED_KEYS:
                raise ConfigError(f"{self.source}: search.{key}: {key.split('.')[0]} is set by the spec, not searched")
            for other in keys:
                if other != key and other.startswith(key + "."):
                    raise ConfigError(f"{self.source}: search: {key!r} and {other!r} overlap")

    def _resolve(self, block: dict, where: str) -> dict:
        try:
            return resolve_config(self.algo, self.task, overrides={**block, "total_timesteps": self.total_timesteps})
        except ConfigError as err:
            message = str(err)
            message = message[len("overrides: "):] if message.startswith("overrides: ") else message
            raise ConfigError(f"{self.source}: {where}: {message}") from None

    def _check_configs(self) -> None:
        """The base block, then each search dimension at its ends (the others at their first)."""
        self._resolve(self.base_overrides(), "config")
        first = {d.key: d.ends()[0] for d in self.search}
        for dim in self.search:
            for value in dim.ends():
                self._resolve(self.trial_block({**first, dim.key: value}), f"search.{dim.key} = {json.dumps(value)}")


# ----- one trial (runs in a Ray worker) -----------------------------------------------------
def read_tuning(run_dir: Path) -> list[dict]:
    """The tuning evaluations of a run folder (``tuning.json``), oldest first."""
    try:
        return json.loads((run_dir / TUNING_FILE).read_text())["evaluations"]
    except (OSError, json.JSONDecodeError, KeyError):
        return []


def _write_json(path: Path, data) -> None:
    partial = path.with_suffix(".partial")
    partial.write_text(json.dumps(data, indent=1))
    os.replace(partial, path)


def trial_curve(trial_dir: Path, seeds, total: int, metric: str) -> list[tuple[int, float]]:
    """(env steps over the trial's seeds, score) at each tuning evaluation, as reported to Tune."""
    latest: dict[int, float] = {}
    curve = []
    for j, seed in enumerate(seeds):
        for entry in read_tuning(trial_dir / f"s{seed}"):
            latest[seed] = entry[metric]
            curve.append((j * total + int(entry["timesteps"]), float(sum(latest.values()) / len(latest))))
    return curve


def _live_policy(model, cfg: dict):
    """The model being trained as a policy on raw observations (a NormalizedPolicy with the
    current VecNormalize statistics, as :func:`agents.policy.as_policy` of the config)."""
    from agents.policy import NormalizedPolicy, as_policy

    meta = {"algo": cfg["algo"], "env_id": cfg["env_id"], "env_kwargs": cfg["env_kwargs"], "name": "tuning",
            "residual": cfg.get("residual"), "time_feature": cfg.get("time_feature", False)}
    return as_policy(NormalizedPolicy.from_vec_normalize(model, model.get_vec_normalize_env(), meta))


def _tuning_callback(run_dir: Path, task: str, every: int, seeds: list[int], metric: str,
                     on_evaluation: Callable[[int, float], None]):
    """An SB3 callback: tuning evaluations at the first step at or past each multiple of
    ``every`` (at or just past ASHA's rungs when they are multiples of it) and at the end,
    appended to ``tuning.json`` (entries past the step a resumed run starts from are dropped:
    they are redone); each one before the end of the budget is handed to ``on_evaluation``
    (a report at the budget may end the trial before the run is saved)."""
    import numpy as np
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    class TuningEvaluation(BaseCallback):
        def _on_training_start(self) -> None:
            self.cfg = json.loads((run_dir / "config.json").read_text())
            self.every = every
            start = int(self.model.num_timesteps)
            self.entries = [e for e in read_tuning(run_dir) if e["timesteps"] <= start]
            self.next_eval = (start // self.every + 1) * self.every
            self.last = self.entries[-1]["timesteps"] if self.entries else None

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                self.next_eval = (self.num_timesteps // self.every + 1) * self.every
                if self.num_timesteps < self.cfg["total_timesteps"]:  # the budget's: at the end of the last rollout
                    self._evaluate()
            return True

        def _on_training_end(self) -> None:
            if self.num_timesteps >= self.cfg["total_timesteps"] and self.last != self.num_timesteps:
                self._evaluate()

        def _evaluate(self) -> None:
            generators = (torch.get_rng_state(), np.random.get_state(), random.getstate())
            try:  # the training's random streams are left as they were
                summary = E.evaluate(_live_policy(self.model, self.cfg), task, self.cfg["env_kwargs"],
                                     seeds=seeds).summary()
            finally:
                torch.set_rng_state(generators[0])
                np.random.set_state(generators[1])
                random.setstate(generators[2])
            step = int(self.num_timesteps)
            entry = {"timesteps": step, **{k: float(v["mean"]) for k, v in summary.items() if k in METRICS}}
            self.entries.append(entry)
            self.last = step
            _write_json(run_dir / TUNING_FILE, {"metric": metric, "seeds": seeds, "evaluations": self.entries})
            if step < self.cfg["total_timesteps"]:  # the last one is reported once the run is saved
                on_evaluation(step, entry[metric])

    return TuningEvaluation()


def _train_seed(algo: str, task: str, run_dir: Path, seed: int, overrides: dict, torch_threads: int,
                trial_id: str, callback) -> None:
    """Train one seed of a trial into ``run_dir``, continuing a partial run of the same config."""
    from agents.train import train_continuing

    train_continuing(algo, task, run_dir, seed=seed, torch_threads=torch_threads, quiet=True,
                     command=f"slidercrank tune (trial {trial_id})", overrides=overrides, callback=callback)


def run_trial(spec: TuneSpec, trial_dir: Path, params: dict, report: Callable[[dict], None],
              trial_id: str = "trial") -> None:
    """Train the trial's seeds one after another into ``trial_dir``, reporting the score after
    each tuning evaluation; a seed already trained is not trained again."""
    trial_dir.mkdir(parents=True, exist_ok=True)
    block = spec.trial_block(params)
    _write_json(trial_dir / PARAMS_FILE, {"trial": trial_id, "params": params, "config": block})
    overrides = spec.trial_overrides(params)
    seeds = spec.tuning_seeds
    latest: dict[int, float] = {}
    reported = [-1]  # the step of the last report

    def send(steps: int, seed: int) -> None:
        reported.append(steps)
        report({spec.metric: sum(latest.values()) / len(latest), "timesteps": steps, "seed": seed})

    for j, seed in enumerate(spec.seeds):
        run_dir = trial_dir / f"s{seed}"
        offset = j * spec.total_timesteps

        def on_evaluation(step: int, score: float, seed=seed, offset=offset) -> None:
            latest[seed] = score
            send(offset + step, seed)

        callback = _tuning_callback(run_dir, spec.task, spec.eval_interval, seeds, spec.metric, on_evaluation)
        _train_seed(spec.algo, spec.task, run_dir, seed, overrides, spec.torch_threads, trial_id, callback)
        done = read_tuning(run_dir)
        if done and offset + done[-1]["timesteps"] != reported[-1]:  # the run's last evaluation (or an earlier run's)
            latest[seed] = done[-1][spec.metric]
            send(offset + done[-1]["timesteps"], seed)


def _trainable(params: dict, spec_data: dict) -> None:
    from ray import tune

    spec_data = dict(spec_data)
    trials_dir = Path(spec_data.pop("_trials_dir"))
    spec = TuneSpec.from_json(spec_data)
    values = {d.key: d.decode(params[d.key]) for d in spec.search}
    trial_id = tune.get_context().get_trial_id()
    run_trial(spec, trials_dir / trial_id, values, lambda metrics: tune.report(metrics),
              trial_id=trial_id)


# ----- the study ---------------------------------------------------------------------------
@dataclass
class StudyResult:
    rows: list[dict]
    best: dict | None
    finished_before: bool = False


def _import_tune():
    try:
        ray, tune = _import_ray()
        import optuna  # noqa: F401
        from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
        from ray.tune.search.optuna import OptunaSearch
    except ImportError as err:
        raise ImportError('slidercrank tune needs Ray Tune and Optuna: pip install -e ".[ray]"') from err
    return ray, tune, OptunaSearch, ASHAScheduler, FIFOScheduler


def _spec_payload(spec: TuneSpec, out: Path) -> dict:
    return {**spec.to_json(), "_trials_dir": str(out / "trials")}


def run_study(spec: TuneSpec, out_dir: str | Path, *, address: str | None = None, resume: bool = False,
              progress: bool = True) -> StudyResult:
    """Run (or with ``resume`` continue) the study ``spec`` in ``out_dir``.

    A running Ray (``ray.is_initialized()``) is used as it is; otherwise ``address`` (or
    ``RAY_ADDRESS``) names a cluster to join, and without either a local instance is started
    and shut down at the end."""
    out = Path(out_dir).resolve()
    state = out / "ray" / EXPERIMENT
    if resume:
        if not (out / "spec.json").is_file():
            raise ConfigError(f"--resume: {out} holds no study (no spec.json)")
        diff = differing_keys(read_json(out / "spec.json"), spec.to_json())
        if diff:
            raise ConfigError(f"--resume: {out}/spec.json holds another spec; differing keys: {', '.join(diff)} "
                              "(resume with the study's spec, or use a new --out)")
        best = _read_best(out)
        if best is not None and best.get("complete"):
            return StudyResult(_read_rows(out), best, finished_before=True)
    elif state.exists() or (out / "trials").is_dir():
        raise ConfigError(f"study folder {out} already holds a study; pass --resume to continue it or --out for a "
                          "new folder")
    out.mkdir(parents=True, exist_ok=True)
    (out / "spec.json").write_text(json.dumps(spec.to_json(), indent=2))
    results = _run_tune(spec, out, address, resume, progress)
    rows = _rows(spec, out, results)
    _write_rows(out, rows, spec)
    best = _best(spec, rows, out)
    return StudyResult(rows, best)


def _run_tune(spec: TuneSpec, out: Path, address: str | None, resume: bool, progress: bool) -> list[dict]:
    ray, tune, OptunaSearch, ASHAScheduler, FIFOScheduler = _import_tune()
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # a restored trial's reports count Tune's iterations from 1 again: Optuna keeps the first of each
    warnings.filterwarnings("ignore", message="The reported value is ignored because this", category=UserWarning)
    started_here = not ray.is_initialized()
    if started_here:
        address = address or os.environ.get("RAY_ADDRESS") or None
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        trainable = tune.with_resources(tune.with_parameters(_trainable, spec_data=_spec_payload(spec, out)),
                                        dict(spec.resources))
        state = out / "ray" / EXPERIMENT
        if resume and tune.Tuner.can_restore(str(state)):
            tuner = tune.Tuner.restore(str(state), trainable, resume_unfinished=True, resume_errored=True)
        else:
            tuner = _new_tuner(spec, out, tune, trainable, OptunaSearch, ASHAScheduler, FIFOScheduler, progress)
        grid = tuner.fit()
        errors = {Path(r.path).name.removeprefix("trial_"): r.error for r in grid}
        # the statuses as saved (the trials of an interrupted run are stopped when fit returns)
        trials = tune.ExperimentAnalysis(str(state)).trials
        trials.sort(key=lambda t: int(t.experiment_tag.split("_")[0]) if t.experiment_tag[:1].isdigit() else 0)
        return [{"trial": t.trial_id, "error": errors.get(t.trial_id), "config": t.config,
                 "finished": t.status in ("TERMINATED", "ERROR")} for t in trials]
    finally:
        if started_here:
            ray.shutdown()


def _new_tuner(spec, out, tune, trainable, OptunaSearch, ASHAScheduler, FIFOScheduler, progress: bool):
    import optuna

    searcher = OptunaSearch(sampler=optuna.samplers.TPESampler(seed=spec.search_seed))
    if spec.asha is None:
        scheduler = FIFOScheduler()
    else:
        scheduler = ASHAScheduler(time_attr="timesteps", max_t=spec.budget, grace_period=spec.asha["grace_period"],
                                  reduction_factor=spec.asha["reduction_factor"], brackets=spec.asha["brackets"])
    tune_config = tune.TuneConfig(metric=spec.metric, mode=spec.mode, search_alg=searcher, scheduler=scheduler,
                                  num_samples=spec.num_samples, max_concurrent_trials=spec.max_concurrent,
                                  reuse_actors=False, trial_dirname_creator=lambda trial: f"trial_{trial.trial_id}")
    run_config = tune.RunConfig(
        name=EXPERIMENT, storage_path=str(out / "ray"), verbose=0,
        failure_config=tune.FailureConfig(max_failures=spec.max_failures),
        callbacks=[_progress_callback(tune, spec)] if progress else None)
    space = {d.key: d.domain(tune) for d in spec.search}
    return tune.Tuner(trainable, param_space=space, tune_config=tune_config, run_config=run_config)


def _progress_callback(tune, spec: TuneSpec):
    from tqdm.auto import tqdm

    class Progress(tune.Callback):
        """A tqdm bar over the trials with the best score so far (made at the experiment's
        start: Tune pickles its callbacks)."""

        bar = None
        best = None

        def setup(self, **info):
            self.bar = tqdm(total=spec.num_samples, desc="tune", unit="trial")

        def __getstate__(self):
            return {}

        def on_trial_result(self, iteration, trials, trial, result, **info):
            score = result.get(spec.metric)
            if isinstance(score, (int, float)) and math.isfinite(score):
                if self.best is None or (score > self.best if spec.mode == "max" else score < self.best):
                    self.best = score
                    self.bar.set_postfix_str(f"best {spec.metric} {score:.4g}")

        def on_trial_complete(self, iteration, trials, trial, **info):
            self.bar.update(1)

        def on_trial_error(self, iteration, trials, trial, **info):
            self.bar.update(1)

        def on_experiment_end(self, trials, **info):
            self.bar.close()

    return Progress()


# ----- results -----------------------------------------------------------------------------
def _trial_row(spec: TuneSpec, out: Path, trial: str, error: str | None, finished: bool = True,
               config: dict | None = None) -> dict:
    trial_dir = out / "trials" / trial
    try:
        params = json.loads((trial_dir / PARAMS_FILE).read_text())["params"]
    except (OSError, json.JSONDecodeError, KeyError):  # a trial not started: its values as Tune holds them
        params = {d.key: d.decode(config[d.key]) for d in spec.search if d.key in (config or {})}
    curve = trial_curve(trial_dir, spec.seeds, spec.total_timesteps, spec.metric)
    complete = all((trial_dir / f"s{s}" / "meta.json").is_file() for s in spec.seeds)
    steps = curve[-1][0] if curve else 0
    scores = [(s, v) for s, v in curve if math.isfinite(v)]
    pick = max if spec.mode == "max" else min
    best_step, best_score = pick(scores, key=lambda sv: sv[1]) if scores else (None, None)
    status = "error" if error else ("done" if complete else "stopped" if finished else "unfinished")
    return {"trial": trial, **{d.key: params.get(d.key) for d in spec.search}, "status": status,
            "stopped_early": status == "stopped", "steps": steps, "budget": spec.budget,
            "last_score": curve[-1][1] if curve else None, "best_score": best_score, "best_step": best_step,
            "error": error or "", "run_dir": str(trial_dir.relative_to(out))}


def _rows(spec: TuneSpec, out: Path, results: list[dict]) -> list[dict]:
    rows = []
    for result in results:
        error = None if result["error"] is None else f"{type(result['error']).__name__}: {result['error']}"
        rows.append(_trial_row(spec, out, result["trial"], error, result["finished"], result["config"]))
    return rows


def _fields(spec: TuneSpec) -> list[str]:
    return [TRIAL_FIELDS[0], *(d.key for d in spec.search), *TRIAL_FIELDS[1:], "error", "run_dir"]


def _write_rows(out: Path, rows: list[dict], spec: TuneSpec) -> None:
    with open(out / "trials.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=_fields(spec))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (json.dumps(v) if isinstance(v, (dict, list)) else "" if v is None else v)
                             for k, v in row.items()})


def _read_rows(out: Path) -> list[dict]:
    try:
        with open(out / "trials.csv", newline="") as fh:
            return list(csv.DictReader(fh))
    except OSError:
        return []


def _read_best(out: Path) -> dict | None:
    try:
        return json.loads((out / "best.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _best(spec: TuneSpec, rows: list[dict], out: Path) -> dict | None:
    """best.json (and best_config.json): the best last score of the trials that trained their
    whole budget, or of all trials if none did; None (no file) if no trial has a score."""
    scored = [r for r in rows if r["last_score"] is not None and math.isfinite(r["last_score"])]
    pool = [r for r in scored if r["status"] == "done"] or scored
    complete = len(rows) == spec.num_samples and all(r["status"] in ("done", "stopped") for r in rows)
    if not pool:
        return None
    sign = 1.0 if spec.mode == "max" else -1.0
    row = max(pool, key=lambda r: sign * r["last_score"])
    params = json.loads((out / row["run_dir"] / PARAMS_FILE).read_text())
    best = {"trial": row["trial"], "metric": spec.metric, "mode": spec.mode, "score": row["last_score"],
            "steps": row["steps"], "status": row["status"], "algo": spec.algo, "task": spec.task,
            "tuning_seeds": spec.tuning_seeds, "run_dirs": [f"{row['run_dir']}/s{s}" for s in spec.seeds],
            "params": params["params"], "config": params["config"],
            "trials": len(rows), "complete": complete}
    (out / "best.json").write_text(json.dumps(best, indent=2))
    doc = (f"slidercrank tune {spec.name}: trial {row['trial']}, {spec.metric} {row['last_score']:.6g} on the tuning "
           f"episodes (seeds {spec.tuning_seeds[0]}..{spec.tuning_seeds[-1]}) after {spec.total_timesteps} steps")
    (out / "best_config.json").write_text(json.dumps({"_doc": doc, spec.task: params["config"]}, indent=2))
    return best


# ----- CLI ---------------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = __doc__[__doc__.index("SPEC ("):__doc__.index("Ray and Optuna are imported")]
    parser.add_argument("spec", metavar="SPEC.json", help="the search (see below; examples in agents/configs/tune)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster to join, e.g. 'auto' or HOST:6379 (default: $RAY_ADDRESS, else a local Ray)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the study in its folder (Tune's experiment state and the trials' checkpoints)")
    parser.add_argument("--out", default=None, help="study folder (default runs/tune/NAME)")


def run(args: argparse.Namespace) -> int:
    spec = TuneSpec.load(args.spec)
    out = Path(args.out or Path("runs") / "tune" / spec.name)
    started = time.time()
    result = run_study(spec, out, address=args.address, resume=args.resume)
    if result.finished_before:
        print(f"the study in {out} is finished ({result.best['trials']} trials): nothing to resume")
    else:
        counts = {s: sum(r["status"] == s for r in result.rows) for s in ("done", "stopped", "error", "unfinished")}
        print(f"{len(result.rows)} trials in {time.time() - started:.1f} s ({counts['done']} trained their budget, "
              f"{counts['stopped']} stopped early, {counts['error']} failed, {counts['unfinished']} unfinished) "
              f"-> {out}/trials.csv")
        if counts["unfinished"] or len(result.rows) < spec.num_samples:
            print(f"the study is not finished ({len(result.rows)}/{spec.num_samples} trials started): continue it with "
                  f"slidercrank tune {args.spec} --out {out} --resume")
        for row in result.rows:
            if row["status"] == "error":
                print(f"  {row['trial']}: {row['error']}")
    best = result.best
    if best is None:
        print("no trial reported a score: no best config")
        return 1
    print(f"best: trial {best['trial']}, {best['metric']} {best['score']:.6g} ({best['status']}, {best['steps']} steps) "
          f"-> {out}/best.json")
    print(json.dumps(best["config"], indent=2))
    return 0 if best["complete"] else 1
