"""Which policies a benchmark sweep runs, with which env kwargs, and how each is built.

Shared by ``slidercrank frequency-response`` and ``slidercrank robustness``. A spec is a
baseline name (``baselines.BASELINES``) or a trained agent: a run folder holding ``model.zip`` + ``meta.json``,
or a folder of seed runs ``NAME/seed0 .. NAME/seedK`` (multi-seed training), of which the
median seed is run (:func:`agent_run`, through :func:`agents.policy.shipped_run`).

A sweep varies the operating point or the plant itself, so the keys that describe a
*training distribution* (:data:`DISTRIBUTION_KEYS`) are removed from an agent's recorded
env kwargs; the rest (actuators, observation, modes...) define the task it was trained
for and are kept.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines import ORACLES
from slidercrank_env.envs.config import task_id

from .evaluate import EPISODE_GROUPS, is_agent_spec

#: gym.make kwargs that describe the distribution of episodes, not the task.
DISTRIBUTION_KEYS = tuple(key for group in EPISODE_GROUPS for key in group)


def add_sweep_args(parser, out: str, env_kwargs_help: str) -> None:
    """The options ``slidercrank frequency-response`` and ``slidercrank robustness`` share."""
    from slidercrank_env.envs.config import CONSTANT_SPEED, TASK_IDS

    parser.add_argument("--policies", nargs="+", default=None, metavar="SPEC",
                        help="baseline names and/or agent folders (a run folder, or a folder of seed runs: its "
                             "median seed); default: every applicable baseline and the shipped agents of the task")
    parser.add_argument("--exclude", nargs="+", default=[], metavar="NAME",
                        help="leave these out of the policies (names as shown, e.g. mpc)")
    parser.add_argument("--env", default=CONSTANT_SPEED, choices=TASK_IDS, metavar="ID",
                        help=f"env id (default {CONSTANT_SPEED})")
    parser.add_argument("--env-kwargs", default=None, metavar="JSON", help=env_kwargs_help)
    parser.add_argument("--out", type=Path, default=Path(out), help=f"output folder (default {out})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def task_kwargs(env_kwargs: dict | None) -> dict:
    """``env_kwargs`` without the :data:`DISTRIBUTION_KEYS`."""
    return {k: v for k, v in dict(env_kwargs or {}).items() if k not in DISTRIBUTION_KEYS}


def agent_run(folder: str | Path) -> tuple[Path, str]:
    """(run folder to evaluate, how it was chosen) for an agent spec: a run folder itself,
    or the median seed of a folder of seed runs (:func:`agents.policy.shipped_run`)."""
    from agents.policy import shipped_run

    p = Path(folder)
    if p.suffix == ".zip":
        p = p.parent
    run = shipped_run(p)
    return run, "run folder" if run == p else "median seed"


@dataclass
class PolicyEntry:
    """One policy of a sweep: its display name, spec, env kwargs and how it was chosen."""

    name: str
    spec: str
    kind: str                         # "baseline" or "agent"
    env_kwargs: dict = field(default_factory=dict)
    note: str = ""

    def build(self, env_id: str, env_kwargs: dict | None = None, endless: bool = False):
        """The policy object (a baseline planned on the nominal plant of ``env_kwargs``,
        default this entry's own, or the loaded agent). ``endless``: for episodes without a
        time limit (a baseline that plans to the episode's end, ``plans_to_episode_end``, is
        told there is none)."""
        kwargs = self.env_kwargs if env_kwargs is None else env_kwargs
        if self.kind == "baseline":
            import baselines

            cls = baselines.BASELINES[self.spec][0]
            options = {"episode_end": False} if endless and getattr(cls, "plans_to_episode_end", False) else {}
            return baselines.make(self.spec, env_id, kwargs, **options)
        from agents.policy import load_agent

        return load_agent(self.spec)


def _agent_entry(spec: str, env_id: str, common: dict, explicit: bool) -> PolicyEntry | None:
    run, how = agent_run(spec)
    meta = json.loads((run / "meta.json").read_text())
    if task_id(meta["env_id"]) != task_id(env_id):
        if explicit:
            raise ValueError(f"policies: {spec} was trained on {task_id(meta['env_id'])}, not {task_id(env_id)}")
        return None
    own = task_kwargs(meta.get("env_kwargs"))
    if own != common and not explicit:
        return None
    folder = Path(spec).parent if spec.endswith(".zip") else Path(spec)
    note = how if run == folder else f"{how}: {run.name}"
    # one seed of a shipped agent (…/ppo_constant_speed/seed2) is named with its agent
    name = f"{folder.parent.name}_{folder.name}" if re.fullmatch(r"seed\d+", folder.name) else folder.name
    return PolicyEntry(name=name, spec=str(run), kind="agent", env_kwargs=own, note=note)


def select(specs: list[str] | None, env_id: str, env_kwargs: dict | None = None,
           agents_root: Path | None = None, oracles: str = "explicit",
           exclude: tuple[str, ...] | list[str] = ()) -> tuple[list[PolicyEntry], list[str]]:
    """The policies of a sweep and the notices about specs left out.

    ``specs=None``: every baseline applicable to ``env_id`` and every shipped agent
    (``agents/trained``) trained on that task with the same task kwargs. An unknown name
    or an agent of another task raises ``ValueError``. The oracles (``baselines.ORACLES``:
    they read the true episode) run when named (``oracles="explicit"``), never
    (``"never"``: the sweep shows them another way), and are left out of the default
    list. ``exclude``: names (as shown) to leave out."""
    import baselines

    common = task_kwargs(env_kwargs)
    applicable = baselines.applicable(env_id, common)
    notices: list[str] = []
    entries: list[PolicyEntry] = []
    explicit = specs is not None
    if specs is None:
        from agents.policy import shipped_agents

        specs = applicable + [str(p) for p in shipped_agents(agents_root)]
    for spec in specs:
        if spec in ORACLES and (oracles == "never" or not explicit):
            notices.append(f"{spec}: an oracle (reads the true episode), not run as a policy here")
            continue
        if is_agent_spec(spec):
            entry = _agent_entry(spec, env_id, common, explicit)
            if entry is not None:
                entries.append(entry)
        elif spec in applicable or (spec in ORACLES and spec in _applicable_oracles(env_id, common)):
            entries.append(PolicyEntry(name=spec, spec=spec, kind="baseline", env_kwargs=common))
        elif spec in baselines.BASELINES:
            raise ValueError(f"policies: the baseline {spec!r} does not apply to {task_id(env_id)}")
        else:
            raise ValueError(f"policies: unknown {spec!r}; baselines are {sorted(baselines.BASELINES)} "
                             f"or give an agent folder")
    missing = sorted(set(exclude) - {e.name for e in entries})
    if missing:
        notices.append(f"exclude: {missing} are not among the policies")
    entries = [e for e in entries if e.name not in set(exclude)]
    if not entries:
        raise ValueError(f"policies: none of {specs} applies to {task_id(env_id)} (after exclude={list(exclude)})")
    return entries, notices


def _applicable_oracles(env_id: str, env_kwargs: dict) -> list[str]:
    import baselines

    try:
        return baselines.applicable(env_id, env_kwargs, oracles=True)
    except TypeError:  # a registry without oracles
        return []


class RowwisePolicy:
    """Batched ``predict`` for a policy that only takes single observations: one call per
    row, each row with its own state."""

    def __init__(self, policy: Any):
        self.policy = policy
        self.name = getattr(policy, "name", type(policy).__name__)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        rows = obs.shape[0]
        states = [None] * rows if state is None else list(state)
        starts = np.ones(rows, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool)
        actions = []
        for i in range(rows):
            action, states[i] = self.policy.predict(obs[i], state=states[i], episode_start=starts[i:i + 1],
                                                    deterministic=deterministic)
            actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        return np.stack(actions), states


def batched(policy: Any, observation: np.ndarray):
    """``policy`` if its ``predict`` takes the batch ``observation`` (B, size) and returns
    (B, n_actions), else a :class:`RowwisePolicy` around it."""
    try:
        action, _state = policy.predict(observation, state=None, episode_start=np.ones(len(observation), dtype=bool),
                                        deterministic=True)
        if np.shape(action)[0] == len(observation) and np.ndim(action) == 2:
            return policy
    except (ValueError, TypeError, IndexError):
        pass
    return RowwisePolicy(policy)
