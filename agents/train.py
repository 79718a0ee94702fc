"""``slidercrank train``: train a PPO or SAC agent with stable-baselines3.

Hyperparameters are data: ``agents/configs/{ppo,sac}.json`` hold a ``default`` block and one
block per env id; a ``--config FILE`` (JSON) is merged on top, then the command-line flags.
Each run folder keeps everything needed to redo or audit the run: ``config.json`` (resolved),
``command.txt``, ``meta.json`` (algo, env, seed, package version, git commit, wall time),
``model.zip``, ``vecnormalize.pkl``, ``checkpoints/``, ``evaluations.npz`` and the learning
curve (``learning_curve.csv`` and ``.png``).

Residual RL (``--residual NAME``, :mod:`agents.residual`): the agent learns a correction
added to the baseline NAME's action; the spec (base, scale, observation of the base action)
is stored as ``"residual"`` in ``config.json`` and ``meta.json``, from which
:func:`agents.policy.load_agent` rebuilds the base controller.
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from slidercrank_env.envs.config import task_id

CONFIG_DIR = Path(__file__).parent / "configs"
ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu")


# ----- configuration -----------------------------------------------------------------------
def deep_merge(base: dict, update: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def resolve_config(algo: str, env_id: str, config_file: str | Path | None = None,
                   overrides: dict | None = None) -> dict:
    """default block <- env-id block <- config file <- overrides (all plain JSON data)."""
    if algo not in ("ppo", "sac"):
        raise ValueError(f"algo must be 'ppo' or 'sac', got {algo!r}")
    table = json.loads((CONFIG_DIR / f"{algo}.json").read_text())
    short_id = task_id(env_id)
    cfg = deep_merge(table["default"], table.get(short_id, {}))
    if config_file is not None:
        extra = json.loads(Path(config_file).read_text())
        if "default" in extra or short_id in extra:  # same shape as agents/configs/ALGO.json
            extra = deep_merge(extra.get("default", {}), extra.get(short_id, {}))
        cfg = deep_merge(cfg, extra)
    cfg = deep_merge(cfg, overrides or {})
    cfg["algo"] = algo
    cfg["env_id"] = f"slidercrank_env:{short_id}"
    _check_config(cfg)
    return cfg


def _check_config(cfg: dict) -> None:
    known = {"algo", "env_id", "n_envs", "total_timesteps", "normalize", "env_kwargs", "eval",
             "checkpoint_freq", "hyperparams", "seed", "residual", "_doc"}
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown}; valid: {sorted(known)}")
    act = cfg["hyperparams"].get("policy_kwargs", {}).get("activation_fn")
    if act is not None and act not in ACTIVATIONS:
        raise ValueError(f"policy_kwargs.activation_fn must be one of {ACTIVATIONS}, got {act!r}")
    for key in ("n_envs", "total_timesteps"):
        if not isinstance(cfg[key], int) or cfg[key] < 1:
            raise ValueError(f"{key} must be a positive integer, got {cfg[key]!r}")
    if cfg.get("residual") is not None:
        _check_residual(cfg)


def _check_residual(cfg: dict) -> None:
    import baselines

    from .residual import ResidualSpec

    spec = ResidualSpec.from_dict(cfg["residual"])
    names = baselines.applicable(cfg["env_id"], cfg["env_kwargs"])
    if spec.base not in names:
        raise ValueError(f"residual: the baseline {spec.base!r} does not apply to {cfg['env_id']}; "
                         f"applicable: {names}")
    cfg["residual"] = spec.to_dict()


def _policy_kwargs(raw: dict) -> dict:
    import torch.nn as nn

    kwargs = dict(raw)
    names = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
    if "activation_fn" in kwargs:
        kwargs["activation_fn"] = names[kwargs["activation_fn"]]
    return kwargs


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
def make_envs(cfg: dict, seed: int, n_envs: int, training: bool):
    """SB3 VecEnv of ``n_envs`` monitored envs (each in a residual wrapper if the config
    has a ``residual`` spec), wrapped in VecNormalize."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    wrapper = {}
    if cfg.get("residual") is not None:
        from .residual import ResidualActionWrapper

        wrapper = {"wrapper_class": ResidualActionWrapper, "wrapper_kwargs": dict(cfg["residual"])}
    venv = make_vec_env(cfg["env_id"], n_envs=n_envs, seed=seed, env_kwargs=cfg["env_kwargs"], **wrapper)
    norm = dict(cfg["normalize"])
    if not training:
        norm["norm_reward"] = False
    venv = VecNormalize(venv, training=training, **norm)
    return venv


# ----- callbacks ---------------------------------------------------------------------------
def _callbacks(cfg: dict, run_dir: Path, eval_env, total: int, quiet: bool):
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback

    class TqdmCallback(BaseCallback):
        def _on_training_start(self) -> None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=f"{cfg['algo']} {cfg['env_id'].split(':')[-1]}", unit="step",
                            disable=quiet, mininterval=1.0)

        def _on_step(self) -> bool:
            self.bar.n = self.num_timesteps
            self.bar.refresh() if self.n_calls % 200 == 0 else None
            return True

        def _on_training_end(self) -> None:
            self.bar.n = self.num_timesteps
            self.bar.close()

    class SyncNormalization(BaseCallback):
        """Copy the training VecNormalize statistics into the eval env before each evaluation."""

        def _on_step(self) -> bool:
            eval_env.obs_rms = copy.deepcopy(self.training_env.obs_rms)
            return True

    n_envs = cfg["n_envs"]
    eval_freq = max(1, cfg["eval"]["freq"] // n_envs)
    evaluator = EvalCallback(eval_env, n_eval_episodes=cfg["eval"]["episodes"], eval_freq=eval_freq,
                             log_path=str(run_dir), best_model_save_path=None, deterministic=True, verbose=0,
                             warn=False)
    sync = SyncNormalization()
    checkpoints = CheckpointCallback(save_freq=max(1, cfg["checkpoint_freq"] // n_envs),
                                     save_path=str(run_dir / "checkpoints"), name_prefix="model",
                                     save_vecnormalize=True)
    return CallbackList([sync, evaluator, checkpoints, TqdmCallback()])


# ----- training ----------------------------------------------------------------------------
def train(algo: str, env_id: str, out_dir: str | Path, seed: int = 0, timesteps: int | None = None,
          n_envs: int | None = None, config_file: str | Path | None = None, torch_threads: int = 1,
          quiet: bool = False, command: str | None = None, overrides: dict | None = None,
          residual: dict | None = None) -> Path:
    """Train one agent; returns the run folder.

    ``overrides`` (config data, merged over ``config_file``) comes before ``timesteps`` and
    ``n_envs``, which win. ``residual`` (a :class:`~agents.residual.ResidualSpec` dict, e.g.
    ``{"base": "fl", "scale": 0.5}``) trains a residual agent on top of that baseline."""
    overrides = deep_merge({}, overrides or {})
    if residual is not None:
        overrides["residual"] = dict(residual)
    if timesteps is not None:
        overrides["total_timesteps"] = int(timesteps)
    if n_envs is not None:
        overrides["n_envs"] = int(n_envs)
    cfg = resolve_config(algo, env_id, config_file, overrides)
    cfg["seed"] = int(seed)

    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(int(torch_threads))
    set_random_seed(seed)
    run_dir = Path(out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))
    (run_dir / "command.txt").write_text((command or shlex.join(sys.argv)) + "\n")

    train_env = make_envs(cfg, seed, cfg["n_envs"], training=True)
    eval_env = make_envs(cfg, seed + 10_000, 1, training=False)
    hyper = dict(cfg["hyperparams"])
    policy = hyper.pop("policy")
    hyper["policy_kwargs"] = _policy_kwargs(hyper.get("policy_kwargs", {}))
    cls = {"ppo": PPO, "sac": SAC}[algo]
    model = cls(policy, train_env, seed=seed, device="cpu", verbose=0, **hyper)
    started = time.time()
    model.learn(total_timesteps=cfg["total_timesteps"],
                callback=_callbacks(cfg, run_dir, eval_env, cfg["total_timesteps"], quiet))
    wall = time.time() - started
    model.save(run_dir / "model.zip")
    train_env.save(str(run_dir / "vecnormalize.pkl"))
    meta = {"algo": algo, "env_id": cfg["env_id"], "env_kwargs": cfg["env_kwargs"], "seed": seed,
            "total_timesteps": cfg["total_timesteps"], "wall_time_s": round(wall, 1),
            "torch_threads": torch_threads, "package_version": package_version(), "git_commit": git_commit(),
            "python": sys.version.split()[0], "torch": torch.__version__,
            "stable_baselines3": __import__("stable_baselines3").__version__}
    if cfg.get("residual") is not None:
        meta["residual"] = cfg["residual"]
    (run_dir / "meta.json").write_text(json.dumps(meta, indent=2))
    write_learning_curve(run_dir)
    train_env.close()
    eval_env.close()
    return run_dir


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
    parser.add_argument("--algo", choices=["ppo", "sac"], required=True, help="learning algorithm")
    parser.add_argument("--env", default="SliderCrankConstantSpeed-v0",
                        help="env id: SliderCrank-v0 or SliderCrankConstantSpeed-v0 (default)")
    parser.add_argument("--timesteps", type=int, default=None, help="total env steps (default: from the config)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--n-envs", type=int, default=None, help="parallel envs (default: from the config)")
    parser.add_argument("--config", default=None, help="JSON file merged over agents/configs/ALGO.json")
    parser.add_argument("--out", default=None, help="run folder (default runs/ENV_ALGO_sSEED)")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads (default 1: fastest for small MLPs)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--residual", default=None, metavar="NAME",
                        help="residual RL: learn a correction added to the action of this baseline "
                             "(e.g. fl, pi-dvf; see agents/residual.py)")
    parser.add_argument("--residual-scale", type=float, default=None, metavar="S",
                        help="with --residual: the correction's authority in action units (default 0.5)")


def run(args: argparse.Namespace) -> int:
    short_id = task_id(args.env)
    residual = _residual_arg(args)
    tag = f"_residual-{residual['base']}" if residual else ""
    out = args.out or f"runs/{short_id}_{args.algo}{tag}_s{args.seed}"
    command = "slidercrank train " + shlex.join(sys.argv[2:]) if len(sys.argv) > 2 else None
    run_dir = train(args.algo, args.env, out, seed=args.seed, timesteps=args.timesteps, n_envs=args.n_envs,
                    config_file=args.config, torch_threads=args.torch_threads, quiet=args.quiet, command=command,
                    residual=residual)
    meta = json.loads((run_dir / "meta.json").read_text())
    print(f"trained {args.algo} on {short_id} for {meta['total_timesteps']} steps in {meta['wall_time_s']} s -> {run_dir}")
    return 0
