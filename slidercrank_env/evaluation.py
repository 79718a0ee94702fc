"""The evaluation protocol: seeded rollouts of any policy, per-episode metrics, aggregates.

Any object with stable-baselines3's ``predict(observation, state, episode_start,
deterministic) -> (action, state)`` can be evaluated: the baselines, a trained SB3 model,
or a wrapper that normalizes observations before calling a model (``agents.policy``
provides one for VecNormalize statistics), so this module needs no RL library.

Protocol. One single (non-vector) environment, made once with ``gym.make(env_id,
**env_kwargs)``; episode ``i`` starts from ``env.reset(seed=seeds[i])`` with the default
seed list ``1000, 1001, ...`` (:func:`default_seeds`), so every policy sees the same
initial conditions and per-episode randomization. The policy gets single observations,
its state carried between steps and ``episode_start=[True]`` on the first step. Every
step's ``info`` is recorded (:class:`Trajectory`, SI units). The action goes to the env as
float32 (what SB3 policies return), or as float64 where the policy returns float64.

Oracle hook. A policy with a ``bind_episode(env)`` method is handed the env it is about
to step (as made by ``gym.make``: ``env.unwrapped`` holds the true state and the episode's
parameters) right after every reset, before its first ``predict``: that is how the
``optimum`` oracle (:mod:`baselines.optimum`) reads the episode it plans. Other policies
see only observations.

Metrics per episode (:data:`METRICS`); ``w`` is the mid-span deflection w(l/2):

* ``rms_w_mm``, ``peak_w_mm``: RMS and peak |w| over the episode [mm].
* ``settling_s``: the time just after the last sample with |w| above the band
  ``settle_fraction`` (5 %) of the task's vibration scale l/15 (the reward's w_scale:
  1 mm on the paper rod, whose open loop peaks near 20 mm); 0 if |w| never leaves it, the
  episode length if it is outside the band at the end (not settled).
* ``speed_err_pct``: RMS of theta_dot - omega_ref as a percentage of omega_ref (zero on
  the constant-speed task, where the speed is imposed).
* ``energy_torque``, ``energy_voltage``: integral of tau^2 dt [N^2 m^2 s] and of V^2 dt
  [V^2 s] over the applied inputs (on the constant-speed task tau is the torque the
  drive needed to impose the speed).
* ``saturation``: fraction of steps at which an actuated channel was saturated: the env
  clipped the action (``info["saturated"]``) or the policy's action lay on the bound of
  the action space (a policy that clips its own output, as the baselines and SB3 do,
  hands the env an action on the bound, which the env does not count).
* ``over_limit``: fraction of steps at which an applied input exceeded the real actuator
  limit (torque_limit, voltage_limit): with ideal actuators, how often the policy needed
  more than the real hardware has; always 0 with the real limits.
* ``chattering``: mean |u_k - u_(k-1)| per step divided by the actuator limit, the larger
  over the actuated channels (the voltage alone at constant speed); 2.0 would be
  bang-bang from limit to limit at every step.
* ``return``: the episode return; ``failed``: 1 if the episode terminated (failure or
  divergence) before its time limit.
* ``decision_us``: the cost of a decision, the mean wall time of the policy's ``predict``
  calls over the episode (``time.perf_counter`` around each call) [microseconds]; an
  oracle's planning, done in its first call, counts, and so does any one-time cost paid
  inside ``predict`` (a numba compilation on a cold cache).
* ``fallbacks``: decisions of the episode at which the policy's solver failed and it
  applied its fallback (a policy that reports them has ``fallback_count(state)``, as the
  ``mpc`` baseline does); 0 for the others.
* ``return_gap_pct``: the return gap, 100 (R* - R) / |R*| [%], R* the return of the
  yardstick on the same episode: the ``best-return`` oracle at constant speed (the exact
  best return under the limits), the ``reference`` on the free crank (the strongest plan
  the project computes, not a proven optimum).
* ``rms_gap_pct``: the RMS gap, 100 (rms_w / rms_w of the ``optimum`` oracle on the same
  episode - 1) [%] (the floor of the RMS deflection alone, whatever the voltage costs).

  Both need the yardstick's evaluation of the same seeds: :func:`add_optimality_gaps`
  fills them in; NaN until then (and where no yardstick applies).

Aggregates: mean and the half-width of the 95 % confidence interval of the mean from the
t-distribution with n - 1 degrees of freedom (NaN for a single episode).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

DEFAULT_SEED_START = 1000

METRICS: dict[str, tuple[str, str]] = {
    "rms_w_mm": ("mm", "RMS mid-span deflection"),
    "peak_w_mm": ("mm", "peak |mid-span deflection|"),
    "settling_s": ("s", "settling time (band 5 % of l/15)"),
    "speed_err_pct": ("%", "RMS crank-speed error / omega_ref"),
    "energy_torque": ("N^2 m^2 s", "integral of tau^2 dt"),
    "energy_voltage": ("V^2 s", "integral of V^2 dt"),
    "saturation": ("1", "fraction of steps saturated"),
    "over_limit": ("1", "fraction of steps beyond the real limits"),
    "chattering": ("1", "mean |du| per step / limit"),
    "return": ("1", "episode return"),
    "failed": ("1", "terminated early (failure/divergence)"),
    "decision_us": ("us", "mean wall time per decision (predict call)"),
    "fallbacks": ("1", "decisions where the solver failed (fallback plan)"),
    "return_gap_pct": ("%", "return below the best return (reference on SliderCrank-v0), same episodes"),
    "rms_gap_pct": ("%", "RMS w above the RMS optimum's, same episodes"),
}

#: The gaps and their yardsticks: metric -> (the names of the evaluations that set the floor,
#: the metric compared, whether higher is better).
GAPS: dict[str, tuple[tuple[str, ...], str, bool]] = {
    "return_gap_pct": (("best-return", "reference"), "return", True),
    "rms_gap_pct": (("optimum",), "rms_w_mm", False),
}

#: The config entries that decide an episode's dynamics: two evaluations whose configs agree on
#: them, on the same seeds, run the same episodes (the optimum's floor holds for both).
DYNAMICS_KEYS = ("params", "omega_ref", "omega_ref_range", "ideal_actuators", "randomize", "action_delay",
                 "start", "initial_deflection", "dt")


def default_seeds(n_episodes: int, start: int = DEFAULT_SEED_START) -> list[int]:
    """The fixed seed list ``start, start + 1, ..., start + n_episodes - 1``.

    >>> default_seeds(3)
    [1000, 1001, 1002]
    """
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    return list(range(int(start), int(start) + int(n_episodes)))


@dataclass
class Trajectory:
    """One episode, sampled after every control step (SI units, arrays over steps);
    ``decision_seconds`` holds the wall time of each ``predict`` call."""

    seed: int
    t: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    q: np.ndarray
    q_dot: np.ndarray
    w_mid: np.ndarray
    torque: np.ndarray
    voltage: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    reward_terms: dict[str, np.ndarray]
    saturated: np.ndarray
    omega_ref: np.ndarray
    terminated: bool
    truncated: bool
    decision_seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fallbacks: int = 0

    @property
    def length(self) -> int:
        return int(self.t.shape[0])

    def arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Flat name -> array view (for ``np.savez``)."""
        out = {f"{prefix}{k}": np.asarray(getattr(self, k)) for k in
               ("t", "theta", "theta_dot", "q", "q_dot", "w_mid", "torque", "voltage", "action",
                "reward", "saturated", "omega_ref", "decision_seconds")}
        out.update({f"{prefix}reward_{k}": v for k, v in self.reward_terms.items()})
        return out


@dataclass
class Evaluation:
    """Result of :func:`evaluate`: the trajectories, their metrics and the protocol used."""

    name: str
    env_id: str
    env_kwargs: dict
    seeds: list[int]
    trajectories: list[Trajectory]
    metrics: list[dict[str, float]]
    config: dict = field(default_factory=dict)

    @property
    def ideal(self) -> bool:
        return bool(self.config.get("ideal_actuators", self.env_kwargs.get("ideal_actuators", False)))

    def summary(self) -> dict[str, dict[str, float]]:
        """Metric -> {"mean", "ci95", "std", "n"} over the episodes."""
        return {k: aggregate([m[k] for m in self.metrics]) for k in METRICS}

    def to_dict(self) -> dict:
        return {"name": self.name, "env_id": self.env_id, "env_kwargs": self.env_kwargs,
                "config": self.config, "seeds": self.seeds, "summary": self.summary(),
                "episodes": [{"seed": s, **m} for s, m in zip(self.seeds, self.metrics)],
                "metric_units": {k: u for k, (u, _d) in METRICS.items()}}


def aggregate(values: Sequence[float]) -> dict[str, float]:
    """Mean, sample std and 95 % CI half-width (t-distribution) of finite values.

    >>> out = aggregate([1.0, 2.0, 3.0])
    >>> out["mean"], out["std"], round(out["ci95"], 4)
    (2.0, 1.0, 2.4841)
    """
    x = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return {"mean": math.nan, "ci95": math.nan, "std": math.nan, "n": 0}
    mean = float(x.mean())
    if n == 1:
        return {"mean": mean, "ci95": math.nan, "std": math.nan, "n": 1}
    from scipy.stats import t as student_t

    std = float(x.std(ddof=1))
    return {"mean": mean, "ci95": float(student_t.ppf(0.975, n - 1) * std / math.sqrt(n)), "std": std, "n": n}


# ----- rollouts ----------------------------------------------------------------------------
def evaluate(policy, env_id: str, env_kwargs: Mapping[str, Any] | None = None, *,
             seeds: Iterable[int] | None = None, n_episodes: int = 10, deterministic: bool = True,
             name: str | None = None, progress: bool = False, settle_fraction: float = 0.05) -> Evaluation:
    """Roll ``policy`` out on ``env_id`` for every seed; returns an :class:`Evaluation`.

    ``seeds`` defaults to :func:`default_seeds` (``n_episodes`` of them)."""
    import gymnasium as gym

    import slidercrank_env  # noqa: F401  (registers the ids)

    if not callable(getattr(policy, "predict", None)):
        raise ValueError(f"policy must have a predict(observation, state, episode_start, deterministic) "
                         f"method, got {type(policy).__name__}")
    seeds = default_seeds(n_episodes) if seeds is None else [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    if not 0 < settle_fraction < 1:
        raise ValueError(f"settle_fraction must lie in (0, 1), got {settle_fraction!r}")
    kwargs = dict(env_kwargs or {})
    name = name or getattr(policy, "name", type(policy).__name__)
    env = gym.make(env_id, **kwargs)
    try:
        scale = MetricScale.of(env, settle_fraction)
        iterator = seeds
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(seeds, desc=name, unit="ep", leave=False)
        trajectories = [rollout(policy, env, seed, deterministic) for seed in iterator]
        config = dict(getattr(env.unwrapped, "config", {}))
    finally:
        env.close()
    metrics = [episode_metrics(tr, scale) for tr in trajectories]
    return Evaluation(name=name, env_id=env_id, env_kwargs=kwargs, seeds=seeds, trajectories=trajectories,
                      metrics=metrics, config=jsonable(config))


def rollout(policy, env, seed: int, deterministic: bool = True) -> Trajectory:
    """One episode from ``env.reset(seed=seed)`` until terminated or truncated."""
    obs, _info = env.reset(seed=int(seed))
    bind = getattr(policy, "bind_episode", None)
    if callable(bind):
        bind(env)
    state, start = None, np.ones(1, dtype=bool)
    rows: list[dict] = []
    rewards: list[float] = []
    actions: list[np.ndarray] = []
    seconds: list[float] = []
    shape = env.action_space.shape
    terminated = truncated = False
    clock = time.perf_counter
    while not (terminated or truncated):
        t0 = clock()
        action, state = policy.predict(obs, state=state, episode_start=start, deterministic=deterministic)
        seconds.append(clock() - t0)
        action = np.asarray(action)
        action = (action if action.dtype == np.float64 else action.astype(np.float32)).reshape(shape)
        obs, reward, terminated, truncated, info = env.step(action)
        start = np.zeros(1, dtype=bool)
        rows.append(info)
        rewards.append(float(reward))
        actions.append(action)
    tr = _trajectory(seed, rows, rewards, actions, bool(terminated), bool(truncated))
    tr.decision_seconds = np.asarray(seconds)
    count = getattr(policy, "fallback_count", None)
    tr.fallbacks = int(count(state)) if callable(count) and state is not None else 0
    return tr


def _trajectory(seed, rows, rewards, actions, terminated, truncated) -> Trajectory:
    def col(key, dtype=np.float64):
        return np.asarray([r[key] for r in rows], dtype=dtype)

    terms = sorted(rows[0].get("reward_terms", {}))
    return Trajectory(
        seed=int(seed), t=col("t"), theta=col("theta"), theta_dot=col("theta_dot"),
        q=col("q").reshape(len(rows), -1), q_dot=col("q_dot").reshape(len(rows), -1), w_mid=col("w_mid"),
        torque=col("torque"), voltage=col("voltage"), action=np.asarray(actions, dtype=np.float64),
        reward=np.asarray(rewards), reward_terms={k: np.asarray([r["reward_terms"][k] for r in rows],
                                                                dtype=np.float64) for k in terms},
        saturated=col("saturated", bool), omega_ref=col("omega_ref"), terminated=terminated,
        truncated=truncated)


# ----- metrics -----------------------------------------------------------------------------
@dataclass(frozen=True)
class MetricScale:
    """The env constants the metrics need: control period, limits, action bound, band."""

    dt: float
    torque_limit: float
    voltage_limit: float
    action_bound: np.ndarray
    prescribed: bool
    settle_band: float

    @classmethod
    def of(cls, env, settle_fraction: float = 0.05) -> MetricScale:
        from slidercrank_env.envs.config import W_SCALE_PER_LENGTH

        u = env.unwrapped
        p = u.params
        return cls(dt=float(u.dt), torque_limit=p.torque_limit, voltage_limit=p.voltage_limit,
                   action_bound=np.asarray(env.action_space.high, dtype=np.float64).reshape(-1),
                   prescribed=bool(u.layout.prescribed), settle_band=settle_fraction * W_SCALE_PER_LENGTH * p.l)


def settling_time(t: np.ndarray, w: np.ndarray, band: float) -> float:
    """Time just after the last sample with |w| > band (0 if none; the last t plus one
    step if the last sample is outside the band)."""
    a = np.abs(np.asarray(w, dtype=np.float64))
    above = np.flatnonzero(a > band)
    if above.size == 0:
        return 0.0
    k = int(above[-1])
    if k + 1 < t.size:
        return float(t[k + 1])
    return float(t[k] + (t[1] - t[0] if t.size > 1 else t[k]))


def chattering_index(u: np.ndarray, limit: float) -> float:
    """Mean |u_k - u_(k-1)| over the episode divided by the actuator limit."""
    u = np.asarray(u, dtype=np.float64)
    return float(np.mean(np.abs(np.diff(u))) / limit) if u.size > 1 else 0.0


def episode_metrics(tr: Trajectory, scale: MetricScale) -> dict[str, float]:
    """The :data:`METRICS` of one trajectory (see the module docstring for definitions)."""
    w_mm = tr.w_mid * 1e3
    on_bound = np.any(np.abs(tr.action) >= scale.action_bound * (1 - 1e-6), axis=1)
    over = np.abs(tr.voltage) > scale.voltage_limit * (1 + 1e-9)
    chatter = chattering_index(tr.voltage, scale.voltage_limit)
    if not scale.prescribed:
        over |= np.abs(tr.torque) > scale.torque_limit * (1 + 1e-9)
        chatter = max(chatter, chattering_index(tr.torque, scale.torque_limit))
    speed_err = tr.theta_dot - tr.omega_ref
    return {
        "rms_w_mm": float(np.sqrt(np.mean(w_mm**2))),
        "peak_w_mm": float(np.max(np.abs(w_mm))),
        "settling_s": settling_time(tr.t, tr.w_mid, scale.settle_band),
        "speed_err_pct": float(100 * np.sqrt(np.mean(speed_err**2)) / np.mean(np.abs(tr.omega_ref))),
        "energy_torque": float(np.sum(tr.torque**2) * scale.dt),
        "energy_voltage": float(np.sum(tr.voltage**2) * scale.dt),
        "saturation": float(np.mean(tr.saturated | on_bound)),
        "over_limit": float(np.mean(over)),
        "chattering": chatter,
        "return": float(np.sum(tr.reward)),
        "failed": float(tr.terminated),
        "decision_us": float(1e6 * np.mean(tr.decision_seconds)) if tr.decision_seconds.size else math.nan,
        "fallbacks": float(tr.fallbacks),
        **{gap: math.nan for gap in GAPS},
    }


def same_episodes(a: Evaluation, b: Evaluation) -> bool:
    """Whether two evaluations ran the same episodes: same task, seeds, time limit and
    dynamics config (:data:`DYNAMICS_KEYS`)."""
    from slidercrank_env.envs.config import task_id

    return (task_id(a.env_id) == task_id(b.env_id) and list(a.seeds) == list(b.seeds)
            and a.env_kwargs.get("max_episode_steps") == b.env_kwargs.get("max_episode_steps")
            and all(a.config.get(k) == b.config.get(k) for k in DYNAMICS_KEYS))


def add_optimality_gaps(evaluations: Sequence[Evaluation]) -> None:
    """Fill in the :data:`GAPS` of every evaluation that ran the same episodes as a
    yardstick's evaluation (:func:`same_episodes`), per episode. The yardstick's own rows
    get 0; the others keep NaN."""
    for gap, (names, metric, higher_is_better) in GAPS.items():
        floors = [ev for ev in evaluations if ev.name in names]
        for ev in evaluations:
            floor = next((f for f in floors if same_episodes(ev, f)), None)
            if floor is None:
                continue
            for m, fm in zip(ev.metrics, floor.metrics):
                m[gap] = gap_pct(m[metric], fm[metric], higher_is_better)


def gap_pct(value: float, best: float, higher_is_better: bool) -> float:
    """How far ``value`` falls short of ``best``, in % of |best| (NaN where best is 0).

    >>> gap_pct(-66.0, -60.0, True), gap_pct(6.5, 5.0, False)
    (10.0, 30.0)
    """
    if not (math.isfinite(best) and best != 0.0):
        return math.nan
    shortfall = best - value if higher_is_better else value - best
    return 100.0 * shortfall / abs(best)


def jsonable(obj):
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj
