"""``slidercrank train``: train an agent (PPO, SAC, TQC, CrossQ) with stable-baselines3.

Hyperparameters are data: ``agents/configs/ALGO.json`` holds a ``default`` block and one
block per env id; a ``--config FILE`` (JSON, flat or of the same shape) is merged on top,
then the command-line flags. Every key is checked before an env is built: unknown keys at any
level, hyperparameters against the algorithm's constructor and ``policy_kwargs`` against its
policy class. An algorithm is a name in :data:`agents.policy.ALGORITHMS` plus its config file.

Environments (``"vec_env"``): ``"native"`` (default) steps the native vector env through
:class:`~agents.sb3_vec_env.SliderCrankSB3VecEnv`; ``"dummy"`` and ``"subproc"`` wrap
``n_envs`` Gymnasium envs in SB3's ``DummyVecEnv`` / ``SubprocVecEnv``. Evaluation runs its
``eval.episodes`` episodes in parallel, on the steps that are multiples of ``eval.freq``
(rounded to ``n_envs``), so a resumed run evaluates where an uninterrupted one does.

Each run folder keeps everything needed to redo, audit or continue the run: ``config.json``
(resolved), ``command.txt``, ``meta.json`` (algo, env, seed, steps/s, versions, git commit;
written last: the run is finished), ``model.zip``, ``vecnormalize.pkl``, ``checkpoints/``
(model with optimizer state, VecNormalize statistics and, for off-policy algorithms, the
replay buffer of the latest checkpoint), ``evaluations.npz``, the learning curve
(``learning_curve.csv`` and ``.png``) and TensorBoard event files in ``tb/``.

``--resume`` continues a run from its latest checkpoint (step counter, schedules, optimizer,
normalization, replay buffer, learning curve) to the same budget; the config must equal the
saved one. SIGINT or SIGTERM saves a checkpoint at the next rollout boundary and exits with
128 + the signal number.

Schedules: ``"learning_rate"`` and ``"clip_range"`` may be RL Zoo's ``"lin_X"``, X decayed
linearly to 0 over the run (SB3's ``LinearSchedule``).

Generalists over a speed range: ``"reward_scale": "best_return"`` trains on the reward in
units of the periodic best return at each episode's speed (:mod:`agents.reward_scale`); the
evaluations read the task's reward.

The time left: ``"time_feature": true`` appends the fraction of the episode left to the
agent's observation and makes the time limit terminal for the learner
(:mod:`agents.time_feature`); it is stored in ``meta.json``, and the loaded agent counts
its episode's steps itself.

Residual RL (``--residual NAME``, :mod:`agents.residual`): the agent learns a correction
added to the baseline NAME's action; the spec (base, scale, observation of the base action)
is stored as ``"residual"`` in ``config.json`` and ``meta.json``, from which
:func:`agents.policy.load_agent` rebuilds the base controller. On the native env the base
controller acts on all envs in one batched call (every baseline a residual can use, the
oracle ``optimum`` excluded, takes batched observations).
"""

from __future__ import annotations

import argparse
import copy
import inspect
import json
import os
import pickle
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from slidercrank_env.envs.config import DEFAULTS, TASK_IDS, task_id

from .policy import ALGOS, algorithm_class

CONFIG_DIR = Path(__file__).parent / "configs"
ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu")
VEC_ENVS = ("native", "dummy", "subproc")
TOP_KEYS = ("_doc", "algo", "env_id", "seed", "n_envs", "vec_env", "total_timesteps", "normalize", "env_kwargs",
            "eval", "checkpoint_freq", "hyperparams", "residual", "reward_scale", "time_feature")
#: set by the trainer, not by a config
OWN_ARGUMENTS = ("self", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")
POLICY_ARGUMENTS = ("self", "observation_space", "action_space", "lr_schedule")
#: hyperparameters that take RL Zoo's "lin_X" (X decayed linearly to 0 over the run)
SCHEDULABLE = ("learning_rate", "clip_range")
RUN_OUTPUTS = ("meta.json", "model.zip", "vecnormalize.pkl", "evaluations.npz", "checkpoints", "tb")


class ConfigError(ValueError):
    """A user's mistake in a config (one line, naming the file and the key)."""


class ResumeRefused(ConfigError):
    """``--resume`` on a folder that holds another run (or none)."""


class TrainingInterrupted(Exception):
    """A signal stopped the training after a checkpoint was saved."""

    def __init__(self, signum: int, steps: int):
        super().__init__(f"{signal.Signals(signum).name} at step {steps}")
        self.signum, self.steps = signum, steps


# ----- configuration -----------------------------------------------------------------------
def deep_merge(base: dict, update: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def read_json(path: str | Path):
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path}: invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}") from None


def _config_blocks(data, source: str, short_id: str) -> tuple[dict, list[tuple[str, dict]]]:
    """A config file's block for ``short_id`` and all its blocks (prefix, block) to check.
    The file is flat or of the shape of agents/configs/ALGO.json (default + env-id blocks)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a config must be a JSON object, got {type(data).__name__}")
    table_keys = ("_doc", "default", *TASK_IDS)
    if not set(data) & set(table_keys[1:]):
        return data, [("", data)]
    for key, block in data.items():
        if key not in table_keys:
            raise ConfigError(f"{source}: unknown key {key!r}; valid keys: {', '.join(table_keys)}")
        if key != "_doc" and not isinstance(block, dict):
            raise ConfigError(f"{source}: {key} must be a JSON object, got {block!r}")
    blocks = [(f"{key}.", block) for key, block in data.items() if key != "_doc"]
    return deep_merge(data.get("default", {}), data.get(short_id, {})), blocks


def _parameters(function, skip: tuple[str, ...]) -> list[str]:
    return [name for name, p in inspect.signature(function).parameters.items()
            if name not in skip and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def _schema(algo_class: type, policy_class: type) -> dict:
    """Valid keys: a dict per level (None: a leaf, any value)."""
    from stable_baselines3.common.vec_env import VecNormalize

    from slidercrank_env.physics import SliderCrankParams

    from .residual import ResidualSpec

    leaves = lambda names: dict.fromkeys(names)  # noqa: E731
    return {**leaves(TOP_KEYS),
            "normalize": leaves(_parameters(VecNormalize.__init__, ("self", "venv", "training"))),
            "eval": leaves(("freq", "episodes")),
            "env_kwargs": {**leaves(DEFAULTS), "params": leaves(f.name for f in fields(SliderCrankParams))},
            "hyperparams": {**leaves(_parameters(algo_class.__init__, OWN_ARGUMENTS)),
                            "policy_kwargs": leaves(_parameters(policy_class.__init__, POLICY_ARGUMENTS))},
            "residual": leaves(ResidualSpec.__dataclass_fields__)}


def _check_keys(block: dict, schema: dict, source: str, prefix: str) -> None:
    for key, value in block.items():
        if key not in schema:
            raise ConfigError(f"{source}: unknown key {prefix + key!r}; valid keys: {', '.join(schema)}")
        if schema[key] is None or (key in ("residual", "params") and value is None):
            continue
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: {prefix + key} must be a JSON object, got {value!r}")
        _check_keys(value, schema[key], source, f"{prefix}{key}.")


def _origins(block: dict, source: str, prefix: str = "", out: dict | None = None) -> dict:
    """Dotted key -> the source that set it last (for messages about values)."""
    out = {} if out is None else out
    for key, value in block.items():
        out[prefix + key] = source
        if isinstance(value, dict):
            _origins(value, source, f"{prefix}{key}.", out)
    return out


def resolve_config(algo: str, env_id: str, config_file: str | Path | Sequence[str | Path] | None = None,
                   overrides: dict | None = None) -> dict:
    """default block <- env-id block <- config file(s), in their order <- overrides (all plain
    JSON data), checked."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {list(ALGOS)}, got {algo!r}")
    short_id = task_id(env_id)
    shipped = CONFIG_DIR / f"{algo}.json"
    layers = [(str(shipped), *_config_blocks(read_json(shipped), str(shipped), short_id))]
    for path in _config_files(config_file):
        layers.append((str(path), *_config_blocks(read_json(path), str(path), short_id)))
    if overrides:
        layers.append(("overrides", *_config_blocks(overrides, "overrides", short_id)))
    cfg, origin = {}, {}
    for source, block, _ in layers:
        cfg = deep_merge(cfg, block)
        _origins(block, source, out=origin)
    algo_class = algorithm_class(algo)
    policy_class = _policy_class(algo_class, cfg, origin)
    schema = _schema(algo_class, policy_class)
    for source, _, blocks in layers:
        for prefix, block in blocks:
            _check_keys(block, schema, source, prefix)
    cfg["algo"] = algo
    cfg["env_id"] = f"slidercrank_env:{short_id}"
    cfg.setdefault("vec_env", "native")
    _check_values(cfg, lambda key: origin.get(key, "config"))
    return cfg


def _config_files(config_file: str | Path | Sequence[str | Path] | None) -> list[str | Path]:
    if config_file is None:
        return []
    return [config_file] if isinstance(config_file, (str, Path)) else list(config_file)


def _policy_class(algo_class: type, cfg: dict, origin: dict) -> type:
    hyper = cfg.get("hyperparams")
    if not isinstance(hyper, dict):
        raise ConfigError(f"{origin.get('hyperparams', 'config')}: hyperparams must be a JSON object, got {hyper!r}")
    policy = hyper.get("policy")
    if policy not in algo_class.policy_aliases:
        raise ConfigError(f"{origin.get('hyperparams.policy', 'config')}: hyperparams.policy must be one of "
                          f"{sorted(algo_class.policy_aliases)}, got {policy!r}")
    return algo_class.policy_aliases[policy]


def schedule_start(text: str) -> float:
    """X of RL Zoo's ``"lin_X"`` (a positive number), or ``ValueError``."""
    head, _, number = text.partition("_")
    try:
        start = float(number)
    except ValueError:
        start = float("nan")
    if head != "lin" or not np.isfinite(start) or start <= 0:
        raise ValueError(f"a schedule is 'lin_X' with X a positive number, got {text!r}")
    return start


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _check_values(cfg: dict, source) -> None:
    for key in ("n_envs", "total_timesteps", "checkpoint_freq", "eval.freq", "eval.episodes"):
        head, _, leaf = key.rpartition(".")
        value = (cfg[head] if head else cfg).get(leaf)
        if not _positive_int(value):
            raise ConfigError(f"{source(key)}: {key} must be a positive integer, got {value!r}")
    if cfg["vec_env"] not in VEC_ENVS:
        raise ConfigError(f"{source('vec_env')}: vec_env must be one of {list(VEC_ENVS)}, got {cfg['vec_env']!r}")
    for key in SCHEDULABLE:
        if isinstance(cfg["hyperparams"].get(key), str):
            try:
                schedule_start(cfg["hyperparams"][key])
            except ValueError as err:
                raise ConfigError(f"{source('hyperparams.' + key)}: hyperparams.{key}: {err}") from None
    act = cfg["hyperparams"].get("policy_kwargs", {}).get("activation_fn")
    if act is not None and act not in ACTIVATIONS:
        key = "hyperparams.policy_kwargs.activation_fn"
        raise ConfigError(f"{source(key)}: policy_kwargs.activation_fn must be one of {ACTIVATIONS}, got {act!r}")
    _check_env_kwargs(cfg, source("env_kwargs"))
    if cfg.get("residual") is not None:
        _check_residual(cfg, source("residual"))
    if cfg.get("reward_scale") is not None:
        from .reward_scale import check_reward_scale

        try:
            check_reward_scale(cfg["reward_scale"])
        except ValueError as err:
            raise ConfigError(f"{source('reward_scale')}: {err}") from None
    if not isinstance(cfg.get("time_feature", False), bool):
        raise ConfigError(f"{source('time_feature')}: time_feature must be true or false, "
                          f"got {cfg['time_feature']!r}")


def _check_env_kwargs(cfg: dict, source: str) -> None:
    from slidercrank_env.envs.config import env_config

    try:
        env_config(cfg["env_id"], **cfg["env_kwargs"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{source}: env_kwargs: {err}") from None


def _check_residual(cfg: dict, source: str) -> None:
    import baselines

    from .residual import ResidualSpec

    try:
        spec = ResidualSpec.from_dict(cfg["residual"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{source}: residual: {err}") from None
    names = baselines.applicable(cfg["env_id"], cfg["env_kwargs"])
    if spec.base not in names:
        raise ConfigError(f"{source}: residual: the baseline {spec.base!r} does not apply to {cfg['env_id']}; "
                          f"applicable: {names}")
    cfg["residual"] = spec.to_dict()


def _policy_kwargs(raw: dict) -> dict:
    import torch.nn as nn

    kwargs = dict(raw)
    names = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
    if "activation_fn" in kwargs:
        kwargs["activation_fn"] = names[kwargs["activation_fn"]]
    return kwargs


def differing_keys(saved, current, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two configs."""
    if not (isinstance(saved, dict) and isinstance(current, dict)):
        return [] if saved == current else [prefix.rstrip(".") or "(config)"]
    out = []
    for key in sorted(set(saved) | set(current)):
        if key == "_doc":
            continue
        out += differing_keys(saved.get(key), current.get(key), f"{prefix}{key}.")
    return out


# ----- provenance --------------------------------------------------------------------------
def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=Path(__file__).parent,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("slidercrank-env")
    except PackageNotFoundError:
        return "unknown"


# ----- environments ------------------------------------------------------------------------
def make_envs(cfg: dict, seed: int, n_envs: int, training: bool, vec_env: str | None = None):
    """SB3 VecEnv of ``n_envs`` monitored envs of ``vec_env`` kind (default the config's),
    with the residual action if the config has a ``residual`` spec, the time left if it asks
    for the ``time_feature`` and, for training, the config's ``reward_scale``
    (:mod:`agents.reward_scale`), in VecNormalize."""
    from .reward_scale import scaled_reward_vec_env

    kind = vec_env or cfg["vec_env"]
    venv = _native_envs(cfg, n_envs) if kind == "native" else _gym_envs(cfg, n_envs, seed, kind)
    if cfg.get("time_feature"):
        from .time_feature import time_feature_vec_env

        venv = time_feature_vec_env(venv)
    venv.seed(seed)
    return _normalized(scaled_reward_vec_env(venv, cfg, training), cfg, training)


def _normalized(venv, cfg: dict, training: bool):
    from stable_baselines3.common.vec_env import VecNormalize

    norm = dict(cfg["normalize"])
    if not training:
        norm["norm_reward"] = False
    return VecNormalize(venv, training=training, **norm)


def _native_envs(cfg: dict, n_envs: int):
    from stable_baselines3.common.vec_env import VecMonitor

    from .sb3_vec_env import SliderCrankSB3VecEnv

    venv = VecMonitor(SliderCrankSB3VecEnv(cfg["env_id"], num_envs=n_envs, **cfg["env_kwargs"]))
    if cfg.get("residual") is None:
        return venv
    from .residual import residual_vec_env

    return residual_vec_env(venv, cfg["env_id"], cfg["env_kwargs"], **cfg["residual"])


def _gym_envs(cfg: dict, n_envs: int, seed: int, kind: str):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    wrapper = {}
    if cfg.get("residual") is not None:
        from .residual import ResidualActionWrapper

        wrapper = {"wrapper_class": ResidualActionWrapper, "wrapper_kwargs": dict(cfg["residual"])}
    cls = DummyVecEnv if kind == "dummy" else SubprocVecEnv
    return make_vec_env(cfg["env_id"], n_envs=n_envs, seed=seed, env_kwargs=cfg["env_kwargs"], vec_env_cls=cls,
                        **wrapper)


# ----- checkpoints and resuming ------------------------------------------------------------
#: where stable-baselines3 keeps the gSDE exploration noise of the current rollout
NOISE_ATTRIBUTES = ("weights_dist", "exploration_mat", "exploration_matrices")


@dataclass(frozen=True)
class Checkpoint:
    steps: int
    folder: Path

    def path(self, kind: str = "", extension: str = "pkl") -> Path:
        return self.folder / f"model_{kind}{self.steps}_steps.{extension}"


def save_checkpoint(model, folder: Path, eval_env=None) -> Checkpoint:
    """Model (with optimizer state), VecNormalize statistics, off-policy the replay buffer and,
    where the envs pickle (not SubprocVecEnv), the envs and random generators, so that a
    resumed run continues exactly. Written aside and moved in place, model last: a kill
    leaves the previous checkpoint whole. Older replay buffers are deleted (they are large)."""
    point = Checkpoint(int(model.num_timesteps), folder)
    partial = folder / ".partial"
    partial.mkdir(parents=True, exist_ok=True)
    moves = []
    if getattr(model, "replay_buffer", None) is not None:
        model.save_replay_buffer(partial / "replay_buffer.pkl")
        moves.append((partial / "replay_buffer.pkl", point.path("replay_buffer_")))
    train_env = model.get_vec_normalize_env()
    train_env.save(str(partial / "vecnormalize.pkl"))
    moves.append((partial / "vecnormalize.pkl", point.path("vecnormalize_")))
    if eval_env is not None and _save_env_state(partial / "envs.pkl", model, train_env, eval_env):
        moves.append((partial / "envs.pkl", point.path("envs_")))
    model.save(partial / "model.zip")
    moves.append((partial / "model.zip", point.path(extension="zip")))
    for source, target in moves:
        os.replace(source, target)
    partial.rmdir()
    for old in folder.glob("model_replay_buffer_*_steps.pkl"):
        if old != point.path("replay_buffer_"):
            old.unlink()
    return point


def _save_env_state(path: Path, model, train_env, eval_env) -> bool:
    state = {"train": _env_state(train_env), "eval": _env_state(eval_env), "random": _random_state(model)}
    try:
        data = pickle.dumps(state)
    except (pickle.PicklingError, TypeError, AttributeError):  # SubprocVecEnv, an unpicklable controller
        return False
    path.write_bytes(data)
    return True


def _env_state(venv) -> tuple[list[dict], object]:
    """Each wrapper's attributes (the residual's base controller, a pure function of the
    observation up to caches, is rebuilt) and the innermost VecEnv."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    layers = []
    while isinstance(venv, VecEnvWrapper):
        layers.append({k: v for k, v in vars(venv).items() if k not in ("venv", "class_attributes", "controller")})
        venv = venv.venv
    return layers, venv


def _set_env_state(venv, state: tuple[list[dict], object]) -> None:
    """Put a saved :func:`_env_state` into a freshly built env of the same structure."""
    layers, base = state
    for saved in layers:
        vars(venv).update(saved)
        inner = venv
        venv = venv.venv
    inner.venv = base


def _noise_owner(model):
    """The module whose ``reset_noise`` the algorithm calls (actor off-policy, policy on-policy)."""
    return getattr(model, "actor", None) or model.policy


def _random_state(model) -> dict:
    import random

    import torch

    dist = _noise_owner(model).action_dist
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "action_space": model.action_space.np_random.bit_generator.state,
            "noise": {k: getattr(dist, k) for k in NOISE_ATTRIBUTES if hasattr(dist, k)}}


def _restore_random_state(model, state: dict) -> None:
    """The generators as at the checkpoint, which was taken at a rollout's start just after its
    gSDE noise was drawn: that noise is put back and the resumed rollout does not draw it again."""
    import random

    import torch

    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    model.action_space.np_random.bit_generator.state = state["action_space"]
    owner = _noise_owner(model)
    for key, value in state["noise"].items():
        setattr(owner.action_dist, key, value)
    if state["noise"]:
        def skip_once(n_envs: int = 1) -> None:
            del owner.reset_noise

        owner.reset_noise = skip_once


def latest_checkpoint(run_dir: Path) -> Checkpoint | None:
    folder = run_dir / "checkpoints"
    steps = [int(p.name.split("_")[1]) for p in folder.glob("model_*_steps.zip") if p.name.split("_")[1].isdigit()]
    return Checkpoint(max(steps), folder) if steps else None


@dataclass(frozen=True)
class ResumePoint:
    finished: bool
    checkpoint: Checkpoint | None

    @property
    def steps(self) -> int:
        return self.checkpoint.steps if self.checkpoint else 0


def resume_point(run_dir: Path, cfg: dict) -> ResumePoint:
    """Where ``--resume`` continues the run in ``run_dir`` (refused if its config differs)."""
    saved_path = run_dir / "config.json"
    if not saved_path.is_file():
        raise ResumeRefused(f"--resume: {run_dir} holds no config.json: there is no run to resume")
    try:
        saved = read_json(saved_path)
    except ConfigError as err:
        raise ResumeRefused(str(err)) from None
    diff = differing_keys(saved, json.loads(json.dumps(cfg)))
    if diff:
        raise ResumeRefused(f"{saved_path}: the run was started with another config; differing keys: "
                            f"{', '.join(diff)} (resume with the run's options, or train into a new --out)")
    return ResumePoint((run_dir / "meta.json").is_file(), latest_checkpoint(run_dir))


def _previous_evaluations(run_dir: Path, upto: int) -> dict[str, list]:
    """evaluations.npz entries up to step ``upto`` (a resumed run re-evaluates after it)."""
    path = run_dir / "evaluations.npz"
    if upto <= 0 or not path.is_file():
        return {"timesteps": [], "results": [], "ep_lengths": []}
    with np.load(path) as data:
        keep = data["timesteps"] <= upto
        return {key: list(data[key][keep]) for key in ("timesteps", "results", "ep_lengths")}


def _clear_outputs(run_dir: Path) -> None:
    """A fresh training removes a previous run's outputs, so --resume never mixes two runs."""
    for name in RUN_OUTPUTS:
        path = run_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


class _StopRequest:
    """SIGINT / SIGTERM set ``signum``; the training stops at a checkpoint. Handlers are
    installed only in the main thread (signal's rule) and restored on exit."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.signum = signum
        signal.signal(signum, self._previous[signum])  # a second signal is not deferred

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


# ----- callbacks ---------------------------------------------------------------------------
def _callbacks(cfg: dict, run_dir: Path, eval_env, start: int, stop: _StopRequest, quiet: bool):
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback

    total, n_envs = cfg["total_timesteps"], cfg["n_envs"]

    def next_multiple(steps: int, every: int) -> int:
        return (steps // every + 1) * every

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=start, desc=f"{cfg['algo']} {cfg['env_id'].split(':')[-1]}",
                            unit="step", disable=quiet, mininterval=1.0)

        def _on_step(self) -> bool:
            if self.n_calls % 200 == 0:
                self.bar.n = self.num_timesteps
                self.bar.refresh()
            return True

        def _on_training_end(self) -> None:
            self.bar.n = self.num_timesteps
            self.bar.close()

    class GridEvaluation(EvalCallback):
        """EvalCallback on the step grid (multiples of ``every``), continuing earlier evaluations."""

        def __init__(self, every: int):
            super().__init__(eval_env, n_eval_episodes=cfg["eval"]["episodes"], eval_freq=1, log_path=str(run_dir),
                             deterministic=True, verbose=0, warn=False)
            earlier = _previous_evaluations(run_dir, start)
            self.evaluations_timesteps, self.evaluations_results = earlier["timesteps"], earlier["results"]
            self.evaluations_length = earlier["ep_lengths"]
            self.every, self.next_eval = every, next_multiple(start, every)

        def _on_training_start(self) -> None:
            self.started = time.perf_counter()

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next_eval:
                return True
            self.next_eval = next_multiple(self.num_timesteps, self.every)
            rate = (self.num_timesteps - start) / max(time.perf_counter() - self.started, 1e-9)
            self.logger.record("time/steps_per_s", rate)
            return super()._on_step()

    class Checkpoints(BaseCallback):
        """Saves at the first rollout start past each multiple of ``every`` steps, and when a
        signal asks to stop (then stops): rollout boundaries hold no half-collected rollout."""

        def __init__(self, every: int):
            super().__init__()
            self.every, self.next_save = every, next_multiple(start, every)
            self.stopped_at: int | None = None

        def _on_rollout_start(self) -> None:
            if self.num_timesteps >= self.next_save or (stop.signum and self.stopped_at is None):
                save_checkpoint(self.model, run_dir / "checkpoints", eval_env)
                self.next_save = next_multiple(self.num_timesteps, self.every)
                if stop.signum:
                    self.stopped_at = self.num_timesteps

        def _on_step(self) -> bool:
            return self.stopped_at is None

    eval_every = max(1, cfg["eval"]["freq"] // n_envs) * n_envs
    checkpoints = Checkpoints(cfg["checkpoint_freq"])
    return CallbackList([GridEvaluation(eval_every), checkpoints, Progress()]), checkpoints


def _tensorboard_logger(run_dir: Path):
    from stable_baselines3.common.logger import configure

    try:
        import tensorboard  # noqa: F401
    except ImportError as err:
        raise ImportError('TensorBoard logging needs tensorboard: pip install -e ".[rl]"') from err
    return configure(str(run_dir / "tb"), ["tensorboard"])


# ----- training ----------------------------------------------------------------------------
def _merged_overrides(overrides, residual, timesteps, n_envs) -> dict:
    out = deep_merge({}, overrides or {})
    if residual is not None:
        out["residual"] = dict(residual)
    if timesteps is not None:
        out["total_timesteps"] = int(timesteps)
    if n_envs is not None:
        out["n_envs"] = int(n_envs)
    return out


def _envs(cfg: dict, seed: int, point: ResumePoint):
    """Training and evaluation envs, and the random state to restore (None: start afresh)."""
    train_env = make_envs(cfg, seed, cfg["n_envs"], training=True)
    eval_env = make_envs(cfg, seed + 10_000, cfg["eval"]["episodes"], training=False,
                         vec_env="dummy" if cfg["vec_env"] == "subproc" else None)
    if point.checkpoint is None:
        return train_env, eval_env, None
    envs_path = point.checkpoint.path("envs_")
    if not envs_path.is_file():
        from stable_baselines3.common.vec_env import VecNormalize

        return VecNormalize.load(str(point.checkpoint.path("vecnormalize_")), train_env.venv), eval_env, None
    with open(envs_path, "rb") as fh:
        state = pickle.load(fh)
    _set_env_state(train_env, state["train"])
    _set_env_state(eval_env, state["eval"])
    return train_env, eval_env, state["random"]


def _build_model(cfg: dict, train_env, point: ResumePoint, seed: int, random_state: dict | None):
    cls = algorithm_class(cfg["algo"])
    if point.checkpoint is None:
        hyper = dict(cfg["hyperparams"])
        policy = hyper.pop("policy")
        hyper["policy_kwargs"] = _policy_kwargs(hyper.get("policy_kwargs", {}))
        for key in SCHEDULABLE:
            if isinstance(hyper.get(key), str):
                from stable_baselines3.common.utils import LinearSchedule

                hyper[key] = LinearSchedule(schedule_start(hyper[key]), 0.0, 1.0)
        return cls(policy, train_env, seed=seed, device="cpu", verbose=0, **hyper)
    model = cls.load(point.checkpoint.path(extension="zip"), device="cpu")
    model.set_env(train_env, force_reset=random_state is None)
    if point.checkpoint.path("replay_buffer_").is_file():
        model.load_replay_buffer(point.checkpoint.path("replay_buffer_"))
    if random_state is not None:
        _restore_random_state(model, random_state)
    else:  # envs not saved (SubprocVecEnv): fresh episodes from a stream of their own
        model.set_random_seed(int(np.random.SeedSequence([seed, point.steps]).generate_state(1)[0]))
    return model


def _prepare_run_dir(run_dir: Path, cfg: dict, point: ResumePoint, command: str, resume: bool) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    if point.checkpoint is None:
        _clear_outputs(run_dir)
    (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))
    with open(run_dir / "command.txt", "a" if resume else "w") as fh:
        fh.write(command + "\n")


def train_continuing(algo: str, env_id: str, out_dir: str | Path, **kwargs) -> Path:
    """:func:`train` into ``out_dir``, continuing a partial run there of the same config (a
    folder of another config is trained afresh): how sweep and tune trials resume."""
    if Path(out_dir).exists():
        try:
            return train(algo, env_id, out_dir, resume=True, **kwargs)
        except ResumeRefused:
            shutil.rmtree(out_dir)
    return train(algo, env_id, out_dir, resume=False, **kwargs)


def train(algo: str, env_id: str, out_dir: str | Path, seed: int = 0, timesteps: int | None = None,
          n_envs: int | None = None, config_file: str | Path | Sequence[str | Path] | None = None,
          torch_threads: int = 1,
          quiet: bool = False, command: str | None = None, overrides: dict | None = None,
          residual: dict | None = None, resume: bool = False, callback=None) -> Path:
    """Train one agent (or with ``resume`` continue the run in ``out_dir``); returns the run folder.

    ``overrides`` (config data, merged over ``config_file``) comes before ``timesteps`` and
    ``n_envs``, which win. ``residual`` (a :class:`~agents.residual.ResidualSpec` dict, e.g.
    ``{"base": "fl", "scale": 0.5}``) trains a residual agent on top of that baseline.
    ``callback``: an SB3 callback run beside the trainer's own (e.g. to report or stop early).
    Raises :class:`TrainingInterrupted` after SIGINT / SIGTERM (a checkpoint saved)."""
    cfg = resolve_config(algo, env_id, config_file, _merged_overrides(overrides, residual, timesteps, n_envs))
    cfg["seed"] = int(seed)
    run_dir = Path(out_dir)
    point = resume_point(run_dir, cfg) if resume else ResumePoint(False, None)
    if point.finished:
        return run_dir

    import torch
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(int(torch_threads))
    set_random_seed(seed)
    _prepare_run_dir(run_dir, cfg, point, command or shlex.join(sys.argv), resume)
    logger = _tensorboard_logger(run_dir)
    train_env, eval_env, random_state = _envs(cfg, seed, point)
    model = _build_model(cfg, train_env, point, seed, random_state)
    model.set_logger(logger)
    with _StopRequest() as stop:
        callbacks, checkpoints = _callbacks(cfg, run_dir, eval_env, point.steps, stop, quiet)
        if callback is not None:
            callbacks.callbacks.append(callback)
        started = time.perf_counter()
        model.learn(total_timesteps=cfg["total_timesteps"] - point.steps, callback=callbacks,
                    reset_num_timesteps=point.checkpoint is None)
        wall = time.perf_counter() - started
    train_env.close()
    eval_env.close()
    if checkpoints.stopped_at is not None:
        raise TrainingInterrupted(stop.signum, checkpoints.stopped_at)
    _finish(run_dir, cfg, model, train_env, point, wall, torch_threads)
    return run_dir


def _finish(run_dir: Path, cfg: dict, model, train_env, point: ResumePoint, wall: float, torch_threads: int) -> None:
    import stable_baselines3
    import torch

    model.save(run_dir / "model.zip")
    train_env.save(str(run_dir / "vecnormalize.pkl"))
    trained = int(model.num_timesteps) - point.steps
    meta = {"algo": cfg["algo"], "env_id": cfg["env_id"], "env_kwargs": cfg["env_kwargs"], "seed": cfg["seed"],
            "total_timesteps": cfg["total_timesteps"], "num_timesteps": int(model.num_timesteps),
            "vec_env": cfg["vec_env"], "wall_time_s": round(wall, 1), "steps_per_s": round(trained / wall, 1),
            "torch_threads": torch_threads, "package_version": package_version(), "git_commit": git_commit(),
            "python": sys.version.split()[0], "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__}
    if point.checkpoint is not None:
        meta["resumed_from_step"] = point.steps  # wall_time_s and steps_per_s: the last part only
    if cfg.get("residual") is not None:
        meta["residual"] = cfg["residual"]
    if cfg.get("time_feature"):
        meta["time_feature"] = True
    write_learning_curve(run_dir)
    (run_dir / "meta.json").write_text(json.dumps(meta, indent=2))


def write_learning_curve(run_dir: Path) -> None:
    """evaluations.npz (EvalCallback) -> learning_curve.csv and learning_curve.png."""
    path = run_dir / "evaluations.npz"
    if not path.is_file():
        return
    data = np.load(path)
    steps, results = data["timesteps"], data["results"]
    mean, std = results.mean(axis=1), results.std(axis=1)
    rows = ["timesteps,mean_return,std_return"] + [f"{s},{m:.6g},{d:.6g}" for s, m, d in zip(steps, mean, std)]
    (run_dir / "learning_curve.csv").write_text("\n".join(rows) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta_cfg = json.loads((run_dir / "config.json").read_text())
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, mean, marker="o", ms=3)
    ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (deterministic)")
    ax.set_title(f"{meta_cfg['algo'].upper()} on {meta_cfg['env_id'].split(':')[-1]}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(run_dir / "learning_curve.png", dpi=120)
    plt.close(fig)


def _residual_arg(args: argparse.Namespace) -> dict | None:
    if args.residual is None:
        if args.residual_scale is not None:
            raise ValueError("--residual-scale needs --residual NAME")
        return None
    spec = {"base": args.residual}
    if args.residual_scale is not None:
        spec["scale"] = args.residual_scale
    return spec


# ----- CLI ---------------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--algo", choices=list(ALGOS), required=True, help="learning algorithm")
    parser.add_argument("--env", default="SliderCrankConstantSpeed-v0",
                        help="env id: SliderCrank-v0 or SliderCrankConstantSpeed-v0 (default)")
    parser.add_argument("--timesteps", type=int, default=None, help="total env steps (default: from the config)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--n-envs", type=int, default=None, help="parallel envs (default: from the config)")
    parser.add_argument("--config", action="append", default=None, metavar="FILE",
                        help="JSON file merged over agents/configs/ALGO.json; repeat to merge several in order "
                             "(e.g. a residual recipe, then generalist.json)")
    parser.add_argument("--out", default=None, help="run folder (default runs/ENV_ALGO_sSEED)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its latest checkpoint (same options as the run)")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads (default 1: fastest for small MLPs)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--residual", default=None, metavar="NAME",
                        help="residual RL: learn a correction added to the action of this baseline "
                             "(e.g. fl, pi-dvf; see agents/residual.py)")
    parser.add_argument("--residual-scale", type=float, default=None, metavar="S",
                        help="with --residual: the correction's authority in action units (default 0.5)")


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ConfigError as err:
        print(f"slidercrank train: error: {err}", file=sys.stderr)
        return 2
    except TrainingInterrupted as stop:
        print(f"slidercrank train: interrupted ({stop}); checkpoint saved, continue with --resume", file=sys.stderr)
        return 128 + stop.signum


def _run(args: argparse.Namespace) -> int:
    short_id = task_id(args.env)
    residual = _residual_arg(args)
    tag = f"_residual-{residual['base']}" if residual else ""
    out = Path(args.out or f"runs/{short_id}_{args.algo}{tag}_s{args.seed}")
    if args.resume:
        cfg = resolve_config(args.algo, args.env, args.config, _merged_overrides(None, residual, args.timesteps,
                                                                               args.n_envs))
        if resume_point(out, {**cfg, "seed": args.seed}).finished:
            print(f"{out} is finished ({cfg['total_timesteps']} steps): nothing to resume")
            return 0
    command = "slidercrank train " + shlex.join(sys.argv[2:]) if len(sys.argv) > 2 else None
    run_dir = train(args.algo, args.env, out, seed=args.seed, timesteps=args.timesteps, n_envs=args.n_envs,
                    config_file=args.config, torch_threads=args.torch_threads, quiet=args.quiet, command=command,
                    residual=residual, resume=args.resume)
    meta = json.loads((run_dir / "meta.json").read_text())
    print(f"trained {args.algo} on {short_id} for {meta['num_timesteps']} steps in {meta['wall_time_s']} s "
          f"({meta['steps_per_s']} steps/s) -> {run_dir}")
    return 0
