"""Load a trained agent as a policy with the stable-baselines3 ``predict`` protocol.

A run folder (or a shipped agent under ``agents/trained/NAME/``) holds ``model.zip``,
``vecnormalize.pkl`` (observation statistics) and ``meta.json`` (algorithm, env id, env
kwargs). :func:`load_agent` returns a :class:`NormalizedPolicy` that normalizes raw
environment observations exactly as during training, so the generic evaluator can run it
beside the baselines. A residual agent (``meta.json`` holds a ``"residual"`` spec, see
:mod:`agents.residual`) comes back as a :class:`~agents.residual.ResidualPolicy`: the base
controller rebuilt from the spec plus the agent's correction.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ALGOS = ("ppo", "sac")


@dataclass
class NormalizedPolicy:
    """An SB3 model plus its frozen observation normalization."""

    model: Any
    obs_mean: np.ndarray | None
    obs_var: np.ndarray | None
    clip_obs: float
    epsilon: float
    meta: dict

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
        return np.clip(out, -self.clip_obs, self.clip_obs).astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.model.predict(self.normalize(observation), state=state, episode_start=episode_start,
                                  deterministic=deterministic)


def find_model_dir(path: str | Path) -> Path:
    """Accept a run/agent folder or the path of its model.zip."""
    p = Path(path)
    if p.suffix == ".zip":
        p = p.parent
    if not (p / "model.zip").is_file():
        raise ValueError(f"no model.zip in {p} (expected a run folder or agents/trained/NAME)")
    return p


def load_agent(path: str | Path):
    """Load ``model.zip`` + ``vecnormalize.pkl`` + ``meta.json`` from a run or agent folder:
    a :class:`NormalizedPolicy`, or for a residual agent a
    :class:`~agents.residual.ResidualPolicy` around one."""
    folder = find_model_dir(path)
    meta = json.loads((folder / "meta.json").read_text())
    algo = meta.get("algo")
    if algo not in ALGOS:
        raise ValueError(f"meta.json algo must be one of {ALGOS}, got {algo!r}")
    import torch
    from stable_baselines3 import PPO, SAC

    torch.set_num_threads(1)
    model = {"ppo": PPO, "sac": SAC}[algo].load(folder / "model.zip", device="cpu")
    mean = var = None
    clip, eps = 10.0, 1e-8
    norm_path = folder / "vecnormalize.pkl"
    if norm_path.is_file():
        with open(norm_path, "rb") as fh:
            vecnorm = pickle.load(fh)
        if vecnorm.norm_obs:
            mean = vecnorm.obs_rms.mean.astype(np.float32)
            var = vecnorm.obs_rms.var.astype(np.float32)
        clip, eps = float(vecnorm.clip_obs), float(vecnorm.epsilon)
    meta.setdefault("name", folder.name)
    agent = NormalizedPolicy(model, mean, var, clip, eps, meta)
    if meta.get("residual") is None:
        return agent
    from .residual import ResidualPolicy, ResidualSpec

    spec = ResidualSpec.from_dict(meta["residual"])
    return ResidualPolicy(agent, spec.controller(meta["env_id"], meta.get("env_kwargs", {})), spec)


def shipped_agents(root: str | Path | None = None) -> list[Path]:
    """Folders of the agents shipped in ``agents/trained``."""
    base = Path(root) if root is not None else Path(__file__).parent / "trained"
    return sorted(p for p in base.glob("*") if (p / "model.zip").is_file() and (p / "meta.json").is_file())
