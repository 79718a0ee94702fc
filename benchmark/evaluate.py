"""``slidercrank evaluate``: one policy (a baseline or a trained agent) on the seed protocol.

Prints a table of the metrics (mean ± 95 % CI over the episodes) and writes, under
``--out``: ``summary.csv``, ``episodes.csv``, ``evaluation.json`` (protocol, command,
per-episode metrics), ``trajectories.npz``, ``time_histories.png`` (w(l/2), crank speed,
V, tau) and ``phase_plane.png`` (q_1). Stable-baselines3 and torch are imported only when
the policy is a trained agent.

    slidercrank evaluate --policy fl --env SliderCrank-v0 --episodes 5 --ideal-actuators
    slidercrank evaluate --policy agents/trained/ppo-v0/model.zip --episodes 20
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from slidercrank_env.envs.config import TASK_IDS, task_id

ENV_IDS = TASK_IDS
#: Keyword arguments of ``gym.make`` itself (wrappers), not of the task.
GYM_MAKE_KWARGS = ("max_episode_steps", "autoreset", "apply_api_compatibility", "disable_env_checker")
short_id = task_id


def is_agent_spec(spec: str) -> bool:
    """A trained agent (a .zip, a run folder holding model.zip, or a folder of seed runs)
    rather than a baseline name."""
    from agents.policy import seed_runs

    p = Path(spec)
    return spec.endswith(".zip") or (p.is_dir() and ((p / "model.zip").is_file() or bool(seed_runs(p))))


def _shipped_hint(spec: str) -> str:
    from agents.catalog import TRAINED

    return f"; the shipped agent is agents/trained/{spec}" if (TRAINED / spec).is_dir() else ""


def default_env(spec: str) -> str:
    """The task a baseline was designed for (SMC and the exact oracles: constant speed), else SliderCrank-v0."""
    constant_speed = spec.startswith("smc") or spec in ("optimum", "best-return")
    return "SliderCrankConstantSpeed-v0" if constant_speed else "SliderCrank-v0"


#: The options that describe the distribution of episodes, in groups that set one thing: a
#: group the user gives replaces the agent's saved options of that group.
EPISODE_GROUPS = (("omega_ref", "omega_ref_range"), ("randomize",), ("obs_noise",), ("action_delay",))


def episode_kwargs(saved: dict, given: dict) -> dict:
    """An agent's saved env kwargs updated by the user's: for the :data:`EPISODE_GROUPS`
    that ``given`` names, the saved keys of the group are dropped first (a speed asked for
    replaces a saved speed range).

    >>> episode_kwargs({"omega_ref_range": [0.1, 0.45], "obs_noise": 0.01}, {"omega_ref": 0.25})
    {'obs_noise': 0.01, 'omega_ref': 0.25}
    """
    out = dict(saved)
    for group in EPISODE_GROUPS:
        if any(key in given for key in group):
            for key in group:
                out.pop(key, None)
    return {**out, **given}


def load_policy(spec: str, env_id: str | None = None, env_kwargs: dict | None = None,
                options: dict | None = None, own_kwargs: bool = True):
    """Resolve a policy spec to ``(policy, name, env_id, env_kwargs)``.

    Baseline names go to :func:`baselines.make` (``options`` to its constructor); an agent
    (``PATH.zip`` or its folder) is loaded with :func:`agents.policy.load_agent`, which
    normalizes observations with the saved VecNormalize statistics; its env id and kwargs
    come from its ``meta.json`` unless given (``env_kwargs`` update them,
    :func:`episode_kwargs`; with ``own_kwargs=False`` they replace them)."""
    if is_agent_spec(spec):
        from agents.policy import find_model_dir, load_agent

        if options:
            raise ValueError("options: controller options apply to baselines, not to trained agents")
        folder = find_model_dir(spec)
        if not (folder / "model.zip").is_file() or not (folder / "meta.json").is_file():
            raise ValueError(f"policy: {spec} needs model.zip and meta.json (env_id, algo, env_kwargs) in {folder}")
        agent = load_agent(spec)
        kwargs = episode_kwargs(agent.env_kwargs if own_kwargs else {}, dict(env_kwargs or {}))
        return agent, agent.name, short_id(env_id or agent.env_id), kwargs
    import baselines

    if spec not in baselines.BASELINES:
        raise ValueError(f"policy must be one of {sorted(baselines.BASELINES)}, a run folder, an agent folder of "
                         f"seed runs (agents/trained/NAME) or a PATH.zip, got {spec!r}{_shipped_hint(spec)}")
    env_id = env_id or default_env(spec)
    kwargs = dict(env_kwargs or {})
    return baselines.make(spec, env_id, kwargs, **dict(options or {})), spec, env_id, kwargs


def json_arg(text: str | None, name: str) -> dict:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{name} must be a JSON object: {exc}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be a JSON object, got {text!r}")
    return value


def add_protocol_args(parser: argparse.ArgumentParser) -> None:
    """Options shared with ``slidercrank compare``."""
    parser.add_argument("--episodes", type=int, default=10, help="episodes per policy (default 10)")
    parser.add_argument("--seed-start", type=int, default=1000,
                        help="first seed; episode i uses seed-start + i (default 1000)")
    parser.add_argument("--env-kwargs", default=None, metavar="JSON",
                        help='extra gym.make kwargs, e.g. \'{"params": {"n_modes": 2}}\'')
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True,
                        help="a baseline (fl | smc-sign | smc-eq | smc-bl | pi-dvf | open-loop | mpc) or oracle "
                             "(optimum | best-return | reference), or a trained agent (PATH.zip, its run folder "
                             "or a folder of seed runs)")
    parser.add_argument("--env", default=None, metavar="ID",
                        help="env id (default: the constant-speed task for smc-*, SliderCrank-v0 otherwise, "
                             "the agent's own env for a .zip)")
    parser.add_argument("--ideal-actuators", action="store_true",
                        help="the paper's unlimited actuators (action box 1000x the limits)")
    parser.add_argument("--options", default=None, metavar="JSON",
                        help='baseline constructor options, e.g. \'{"k1_q": 50, "nominal_params": {"EI": 0.25}}\'')
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default results/evaluate/POLICY_ENV_ACTUATORS)")
    parser.add_argument("--no-gap", action="store_true",
                        help="skip the gaps (by default the yardsticks that apply, best-return and optimum at "
                             "constant speed, reference on SliderCrank-v0, run on the same episodes and "
                             "return_gap_pct and rms_gap_pct are filled in)")
    add_protocol_args(parser)


def run(args: argparse.Namespace) -> int:
    """Run the sub-command (bad input raises ValueError; the CLI reports it with status 2)."""
    from slidercrank_env import evaluation as E

    from . import reporting as R

    env_kwargs = json_arg(args.env_kwargs, "--env-kwargs")
    if args.ideal_actuators:
        env_kwargs["ideal_actuators"] = True
    policy, name, env_id, env_kwargs = load_policy(args.policy, args.env, env_kwargs,
                                                   json_arg(args.options, "--options"))
    seeds = E.default_seeds(args.episodes, args.seed_start)
    ev = E.evaluate(policy, env_id, env_kwargs, seeds=seeds, name=name, progress=not args.no_progress)
    if not args.no_gap:
        E.add_optimality_gaps([ev, *hidden_floors([ev], seeds, not args.no_progress)])
    act = "ideal" if ev.ideal else "real"
    out = args.out or Path("results") / "evaluate" / f"{Path(name).stem}_{short_id(env_id)}_{act}"
    out.mkdir(parents=True, exist_ok=True)
    print(f"\n{name} on {env_id} ({act} actuators), {len(seeds)} episodes, seeds {seeds[0]}..{seeds[-1]}; "
          f"mean ± 95 % CI\n")
    print(R.text_table([ev]))
    command = "slidercrank " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    R.write_csv([ev], out / "summary.csv")
    R.write_csv([ev], out / "episodes.csv", per_episode=True)
    R.write_json([ev], out / "evaluation.json", extra={"command": command, "seeds": seeds})
    R.save_trajectories([ev], out / "trajectories.npz")
    R.plot_time_histories([ev], out / "time_histories.png", title=f"{name} on {short_id(env_id)} ({act})")
    R.plot_phase_plane([ev], out / "phase_plane.png")
    print(f"\nwrote {out}/: summary.csv episodes.csv evaluation.json trajectories.npz "
          f"time_histories.png phase_plane.png")
    return 0


def hidden_floors(evaluations: list, seeds: list[int], progress: bool) -> list:
    """The yardsticks (:data:`slidercrank_env.evaluation.GAPS`: ``best-return``, ``reference``,
    ``optimum``) on the episodes of every evaluation that no row of theirs shares (an agent
    run on its own training config, a speed range, a delay...), where they apply: used for
    the gaps only, not shown as rows. Each set of episodes is solved once."""
    import baselines
    from slidercrank_env import evaluation as E

    extra: list = []
    names = dict.fromkeys(name for floor_names, _metric, _better in E.GAPS.values() for name in floor_names)
    for name in names:
        floors = [ev for ev in evaluations if ev.name == name]
        for ev in evaluations:
            if any(E.same_episodes(ev, f) for f in floors):
                continue
            task = {k: v for k, v in ev.env_kwargs.items() if k not in GYM_MAKE_KWARGS}
            if not baselines.BASELINES[name][0].applies(ev.env_id, task):
                continue
            floors.append(E.evaluate(baselines.make(name, ev.env_id, ev.env_kwargs), ev.env_id, ev.env_kwargs,
                                     seeds=seeds, name=name, progress=progress))
            extra.append(floors[-1])
    return extra


def main(argv: list[str] | None = None) -> int:
    from .cli import main as cli

    return cli(["evaluate", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
