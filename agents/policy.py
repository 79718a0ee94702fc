"""Load a trained agent as a policy with the stable-baselines3 ``predict`` protocol.

A run folder holds ``model.zip``, ``vecnormalize.pkl`` (observation statistics) and
``meta.json`` (algorithm, env id, env kwargs, seed). A shipped agent ``agents/trained/NAME/``
is either one run folder or a folder of seed runs ``NAME/seed0 .. NAME/seedK`` (the same
training with K + 1 seeds); where one model stands for the folder, it is the *median seed*
(:func:`shipped_run`): the run whose final training evaluation (the last mean return in its
``evaluations.npz``) is the median over the seeds. :func:`load_agent` returns a :class:`NormalizedPolicy` that normalizes raw
environment observations exactly as during training, so the generic evaluator can run it
beside the baselines. A residual agent (``meta.json`` holds a ``"residual"`` spec, see
:mod:`agents.residual`) comes back as a :class:`~agents.residual.ResidualPolicy`: the base
controller rebuilt from the spec plus the agent's correction; a time-feature agent
(``meta.json``'s ``"time_feature"``, :mod:`agents.time_feature`) counts its episode's steps.
"""

from __future__ import annotations

import importlib
import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: The learning algorithms: name -> ``module:class``. A name here plus ``agents/configs/NAME.json``
#: is all :mod:`agents.train` and :func:`load_agent` need.
ALGORITHMS = {
    "ppo": "stable_baselines3:PPO",
    "sac": "stable_baselines3:SAC",
    "tqc": "sb3_contrib:TQC",
    "crossq": "sb3_contrib:CrossQ",
}
ALGOS = tuple(ALGORITHMS)


def algorithm_class(name: str) -> type:
    """The stable-baselines3 (or sb3-contrib) class registered as ``name``."""
    if name not in ALGORITHMS:
        raise ValueError(f"algo must be one of {list(ALGOS)}, got {name!r}")
    module_name, class_name = ALGORITHMS[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ImportError(f"algo {name!r} needs {module_name}: pip install -e \".[rl]\"") from err
    return getattr(module, class_name)


#: A channel whose squared deviations from its mean summed over all of training (``VecNormalize``'s
#: running variance times its count) stay below this never moved: it is held (see NormalizedPolicy).
HELD_CHANNEL_SUM_SQ = 1e-3


@dataclass
class NormalizedPolicy:
    """An SB3 model plus its frozen observation normalization.

    ``held`` marks the channels that were constant in training (the crank speed at a
    prescribed speed, ω_ref for a one-speed agent): they normalize to their training
    value, 0. ``VecNormalize`` divides such a channel by its floor standard deviation
    sqrt(epsilon) = 1e-4, so sensor noise of 0.001 on it would reach the network 10⁴ times
    larger (clipped to ``clip_obs``), and another speed would read as far out of range: the
    policy learned nothing from the channel, so its deviations are not passed on.
    """

    model: Any
    obs_mean: np.ndarray | None
    obs_var: np.ndarray | None
    clip_obs: float
    epsilon: float
    meta: dict
    held: np.ndarray | None = None

    @classmethod
    def from_vec_normalize(cls, model: Any, vecnorm: Any, meta: dict) -> NormalizedPolicy:
        """The policy of ``model`` with the statistics of a ``VecNormalize`` (or none)."""
        if vecnorm is None:
            return cls(model, None, None, 10.0, 1e-8, meta)
        mean = var = held = None
        if vecnorm.norm_obs:
            rms = vecnorm.obs_rms
            mean, var = rms.mean.astype(np.float32).copy(), rms.var.astype(np.float32).copy()
            held = np.asarray(rms.var * rms.count < HELD_CHANNEL_SUM_SQ)
        return cls(model, mean, var, float(vecnorm.clip_obs), float(vecnorm.epsilon), meta, held)

    @property
    def env_id(self) -> str:
        return self.meta["env_id"]

    @property
    def env_kwargs(self) -> dict:
        return dict(self.meta.get("env_kwargs", {}))

    @property
    def name(self) -> str:
        return self.meta.get("name", f"{self.meta['algo']}")

    def normalize(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float32)
        if self.obs_mean is None:
            return obs
        out = (obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon)
        if self.held is not None:
            out = np.where(self.held, np.float32(0.0), out)
        return np.clip(out, -self.clip_obs, self.clip_obs).astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.model.predict(self.normalize(observation), state=state, episode_start=episode_start,
                                  deterministic=deterministic)


class AgentWrapper:
    """A policy built around a loaded agent (``self.agent``): it answers for the agent's
    ``meta``, ``env_id``, ``env_kwargs`` and ``name``."""

    agent: Any

    @property
    def meta(self) -> dict:
        return self.agent.meta

    @property
    def env_id(self) -> str:
        return self.agent.env_id

    @property
    def env_kwargs(self) -> dict:
        return self.agent.env_kwargs

    @property
    def name(self) -> str:
        return self.agent.name


def seed_runs(folder: str | Path) -> list[Path]:
    """The run folders (model.zip + meta.json) directly inside ``folder``, sorted by their
    training seed (meta.json's ``seed``); empty if ``folder`` holds no seed runs."""
    base = Path(folder)
    if not base.is_dir():
        return []
    runs = [p for p in base.iterdir() if (p / "model.zip").is_file() and (p / "meta.json").is_file()]
    return sorted(runs, key=lambda p: (int(json.loads((p / "meta.json").read_text())["seed"]), p.name))


def final_eval_return(run: str | Path) -> float:
    """The last mean return of a run's periodic training evaluation (``evaluations.npz``)."""
    path = Path(run) / "evaluations.npz"
    if not path.is_file():
        raise ValueError(f"no evaluations.npz in {run}: the median seed is chosen by the final evaluation")
    with np.load(path) as data:
        return float(np.mean(data["results"][-1]))


def shipped_run(folder: str | Path) -> Path:
    """The run that stands for an agent folder: the folder itself if it is a run, else its
    median seed by :func:`final_eval_return` (the lower median for an even count)."""
    p = Path(folder)
    if (p / "model.zip").is_file():
        return p
    runs = seed_runs(p)
    if not runs:
        raise ValueError(f"no model.zip in {p} nor in seed subfolders (expected a run folder or agents/trained/NAME)")
    order = sorted(range(len(runs)), key=lambda i: (final_eval_return(runs[i]), i))
    return runs[order[(len(runs) - 1) // 2]]


def find_model_dir(path: str | Path) -> Path:
    """Accept a run folder, the path of its model.zip, or a folder of seed runs (its median seed)."""
    p = Path(path)
    if p.suffix == ".zip":
        p = p.parent
    return shipped_run(p)


def load_agent(path: str | Path):
    """Load ``model.zip`` + ``vecnormalize.pkl`` + ``meta.json`` from a run or agent folder:
    a :class:`NormalizedPolicy`, or for a residual agent a
    :class:`~agents.residual.ResidualPolicy` around one."""
    folder = find_model_dir(path)
    meta = json.loads((folder / "meta.json").read_text())
    algo = meta.get("algo")
    if algo not in ALGOS:
        raise ValueError(f"meta.json algo must be one of {list(ALGOS)}, got {algo!r}")
    import torch

    torch.set_num_threads(1)
    model = algorithm_class(algo).load(folder / "model.zip", device="cpu")
    vecnorm = None
    norm_path = folder / "vecnormalize.pkl"
    if norm_path.is_file():
        with open(norm_path, "rb") as fh:
            vecnorm = pickle.load(fh)
    given = Path(path).parent if Path(path).suffix == ".zip" else Path(path)
    meta.setdefault("name", given.name if given != folder else folder.name)
    return as_policy(NormalizedPolicy.from_vec_normalize(model, vecnorm, meta))


def as_policy(agent: NormalizedPolicy):
    """The policy on the env's observations that ``agent`` (trained as its ``meta`` says) is
    part of: itself, with its episode's step count for a time-feature agent, inside the
    base controller for a residual agent."""
    meta = agent.meta
    if meta.get("time_feature"):
        from .time_feature import TimeFeaturePolicy

        agent = TimeFeaturePolicy(agent)
    if meta.get("residual") is None:
        return agent
    from .residual import ResidualPolicy, ResidualSpec

    spec = ResidualSpec.from_dict(meta["residual"])
    return ResidualPolicy(agent, spec.controller(meta["env_id"], meta.get("env_kwargs", {})), spec)


def shipped_agents(root: str | Path | None = None) -> list[Path]:
    """Folders of the agents shipped in ``agents/trained`` (run folders or folders of seed runs)."""
    base = Path(root) if root is not None else Path(__file__).parent / "trained"
    return sorted(p for p in base.glob("*") if ((p / "model.zip").is_file() and (p / "meta.json").is_file())
                  or seed_runs(p))
