"""``slidercrank frequency-response``: steady-state RMS and peak w(l/2) of every policy
against the crank speed Omega = omega_ref / omega_1 (the closed-loop counterpart of the
paper's frequency-response figure).

Protocol (:class:`SteadyState`). Every speed of the grid is one env, made with
``gym.make_vec(env_id, num_envs=1, vectorization_mode="vector_entry_point",
omega_ref=Omega, max_episode_steps=None)`` and reset with one seed; the envs of all
speeds run in lockstep, so that the policy gets one batch of observations (one row per
speed) per control step. Each run lasts the settling time plus the longest measurement
window; the metrics are taken over the last whole crank periods of each speed's run:

* settling: the rod's free transient decays as exp(-zeta omega_1 t); ``settle_decays``
  time constants 1/(zeta omega_1) leave exp(-settle_decays) of it (5: under 1 %; on
  the paper rod zeta omega_1 = 0.31 1/s, 16 s). Feedback that damps the rod only
  shortens the transient; the envs start on the open-loop orbit ("at_speed").
* window: the fewest whole crank periods 2 pi / omega_ref covering ``min_window_s``,
  rounded to control steps, ending at the last step.
* metrics: ``rms_w_mm`` and ``peak_w_mm`` over the window, ``return_per_episode`` (the mean
  reward per step over the window times the default episode's 500 steps: the steady-state
  return); on ``SliderCrank-v0`` also the RMS speed error (theta_dot - omega_ref) /
  omega_ref [%] and the mean speed / omega_ref.
* gaps: ``return_gap_pct``, % below the periodic best return at that speed, and
  ``rms_gap_pct``, % above the periodic RMS floor (where those references were computed).
* failures: an env that terminates (|w| > l/10 or divergence) stops there; its metrics
  are taken over the window before and including the failing step, it is flagged
  ``failed`` (a cross on the figure) and kept in every output.

Reference curves: ``open-loop (rod)``, the steady response of the rod itself at the
imposed crank speed and zero voltage, integrated with the compiled model over the same
settling time and window with no failure bound (so the resonance peaks show, beyond the
env's l/10 limit); the periodic optimum (``baselines.optimum.periodic_optimum``), the
least steady-state RMS any voltage sequence reaches (the RMS floor); and the periodic best
return (the same problem on the task's reward: vibration, effort and rate), the floor of
the return gap. The oracles themselves, which plan one episode on the true state, are not
run as policies here: these curves are their steady-state counterparts. On
``SliderCrank-v0`` the x-axis is the *reference* speed and the references are those of
the same rod at the imposed speed.

Writes under ``--out`` (default ``results/frequency_response``): ``frequency_response.csv``
(one row per policy and speed), ``frequency_response.json`` (protocol, command, notices,
curves) and ``frequency_response.png``.

    slidercrank frequency-response
    slidercrank frequency-response --env SliderCrank-v0 --policies pi-dvf fl --speeds 0.1:0.6:0.05
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from slidercrank_env.envs.config import (
    CONSTANT_SPEED,
    DEFAULT_EPISODE_STEPS,
    W_FAIL_PER_LENGTH,
    W_SCALE_PER_LENGTH,
    env_config,
    nominal_params,
    task_id,
)

from .evaluate import json_arg
from .policy_sets import PolicyEntry, add_sweep_args, batched, select, task_kwargs
from .reporting import software_versions

OPEN_LOOP_REFERENCE = "open-loop (rod)"
OPTIMUM_REFERENCE = "periodic optimum"
BEST_RETURN_REFERENCE = "periodic best return"
#: The free crank's yardstick of the return gap: the reference oracle's steady state.
FREE_CRANK_REFERENCE = "reference"
#: Bottom of the figure's deflection axes [mm]; the exact values are in the CSV and JSON.
PLOT_FLOOR_MM = 0.01
COLUMNS = ("policy", "kind", "env", "omega_ratio", "omega_ref_rad_s", "return_per_episode", "return_gap_pct",
           "rms_w_mm", "rms_gap_pct", "peak_w_mm", "failed", "failure_time_s", "window_s", "periods", "speed_err_pct",
           "mean_speed_ratio")


def default_speeds() -> np.ndarray:
    """0.1 .. 1.1 in steps of 0.05, with steps of 0.01 over the resonances near 1/2
    (0.40-0.60) and 1 (0.88-1.10)."""
    grid = np.concatenate([np.arange(0.10, 1.1001, 0.05), np.arange(0.40, 0.6001, 0.01),
                           np.arange(0.88, 1.1001, 0.01)])
    return np.unique(np.round(grid, 4))


def parse_speeds(text: str) -> np.ndarray:
    """``"LO:HI:STEP"`` (HI included) or a comma list ``"0.2,0.4"`` of Omega values."""
    try:
        if ":" in text:
            lo, hi, step = (float(x) for x in text.split(":"))
            if not step > 0 or hi < lo:
                raise ValueError
            values = np.arange(lo, hi + step * 1e-6, step)
        else:
            values = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise ValueError(f"speeds must be LO:HI:STEP with STEP > 0 and HI >= LO, or a comma list, got {text!r}") from None
    values = np.unique(np.round(values, 6))
    if values.size == 0 or not np.all(np.isfinite(values)) or values.min() <= 0 or values.max() > 5:
        raise ValueError(f"speeds must lie in (0, 5] (Omega = omega_ref / omega_1), got {text!r}")
    return values


@dataclass(frozen=True)
class SteadyState:
    """How long each speed runs and over which window it is measured (module docstring).

    ``settle_decays``: settling time in rod time constants 1/(zeta omega_1);
    ``max_settle_s``: its cap (an undamped rod never settles); ``min_window_s``: the window
    covers whole crank periods, at least this long; ``seed``: the reset seed of every env."""

    settle_decays: float = 5.0
    max_settle_s: float = 60.0
    min_window_s: float = 4.0
    seed: int = 1000

    def __post_init__(self):
        for name in ("settle_decays", "max_settle_s", "min_window_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")

    def settle_s(self, zeta: float, omega_1: float) -> float:
        decay = zeta * omega_1
        return min(self.settle_decays / decay, self.max_settle_s) if decay > 0 else self.max_settle_s

    def windows(self, omegas: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(window steps, whole crank periods) per speed omegas [rad/s]."""
        period = 2 * math.pi / np.asarray(omegas, dtype=np.float64)
        periods = np.ceil(self.min_window_s / period - 1e-9)
        return np.maximum(1, np.round(periods * period / dt)).astype(int), periods.astype(int)


#: The per-speed arrays of a :class:`Curve`, in its field order.
CURVE_ARRAYS = ("omega_ratio", "rms_w_mm", "peak_w_mm", "failed", "failure_time_s", "speed_err_pct",
                "mean_speed_ratio", "return_per_episode")


@dataclass
class Curve:
    """One policy's (or reference's) metrics over the speed grid (arrays over speeds)."""

    name: str
    kind: str
    omega_ratio: np.ndarray
    rms_w_mm: np.ndarray
    peak_w_mm: np.ndarray
    failed: np.ndarray
    failure_time_s: np.ndarray
    speed_err_pct: np.ndarray
    mean_speed_ratio: np.ndarray
    return_per_episode: np.ndarray
    note: str = ""
    return_gap_pct: np.ndarray | None = None
    rms_gap_pct: np.ndarray | None = None

    def add_gaps(self, best_return: Curve | None, rms_floor: Curve | None) -> None:
        """The gaps to the references at the speeds both curves have (NaN elsewhere)."""
        from slidercrank_env.evaluation import gap_pct

        for attr, ref, metric, higher in (("return_gap_pct", best_return, "return_per_episode", True),
                                          ("rms_gap_pct", rms_floor, "rms_w_mm", False)):
            gaps = np.full(len(self.omega_ratio), np.nan)
            if ref is not None:
                best = dict(zip(np.round(ref.omega_ratio, 6), getattr(ref, metric)))
                for i, om in enumerate(np.round(self.omega_ratio, 6)):
                    if om in best and not self.failed[i]:
                        gaps[i] = gap_pct(float(getattr(self, metric)[i]), float(best[om]), higher)
            setattr(self, attr, gaps)

    def rows(self, env_id: str, omega_1: float, window_s: np.ndarray, periods: np.ndarray) -> list[dict]:
        nan = np.full(len(self.omega_ratio), np.nan)
        gaps = {k: nan if getattr(self, k) is None else getattr(self, k) for k in ("return_gap_pct", "rms_gap_pct")}
        return [{"policy": self.name, "kind": self.kind, "env": env_id, "omega_ratio": float(om),
                 "omega_ref_rad_s": float(om * omega_1), "return_per_episode": float(self.return_per_episode[i]),
                 "return_gap_pct": float(gaps["return_gap_pct"][i]), "rms_gap_pct": float(gaps["rms_gap_pct"][i]),
                 "rms_w_mm": float(self.rms_w_mm[i]),
                 "peak_w_mm": float(self.peak_w_mm[i]), "failed": int(self.failed[i]),
                 "failure_time_s": float(self.failure_time_s[i]), "window_s": float(window_s[i]),
                 "periods": int(periods[i]), "speed_err_pct": float(self.speed_err_pct[i]),
                 "mean_speed_ratio": float(self.mean_speed_ratio[i])} for i, om in enumerate(self.omega_ratio)]


# ----- the closed-loop sweep ------------------------------------------------------------------
def _make_envs(env_id: str, env_kwargs: dict, ratios: np.ndarray) -> list:
    import gymnasium as gym

    import slidercrank_env  # noqa: F401  (registers the ids)

    return [gym.make_vec(env_id, num_envs=1, vectorization_mode="vector_entry_point", max_episode_steps=None,
                         **{**env_kwargs, "omega_ref": float(om)}) for om in ratios]


def sweep_policy(policy, env_id: str, env_kwargs: dict, ratios: np.ndarray, protocol: SteadyState,
                 name: str = "policy", kind: str = "policy", bar=None) -> Curve:
    """Run ``policy`` at every speed of ``ratios`` in lockstep; its steady-state :class:`Curve`."""
    envs = _make_envs(env_id, env_kwargs, ratios)
    try:
        core = envs[0].unwrapped
        p, dt = core.params, float(core.dt)
        omegas = np.asarray(ratios, dtype=np.float64) * p.omega_1
        window, _periods = protocol.windows(omegas, dt)
        total = math.ceil(protocol.settle_s(p.zeta, p.omega_1) / dt) + int(window.max())
        w, speed, reward, end = _lockstep(policy, envs, total, protocol.seed, bar)
    finally:
        for env in envs:
            env.close()
    return _measure(name, kind, ratios, omegas, w, speed, end, window, dt, task_id(env_id) != CONSTANT_SPEED, reward)


def _lockstep(policy, envs: list, total: int, seed: int, bar):
    """Step the envs together for ``total`` steps (an env stops at its termination);
    returns w_mid, theta_dot and the reward (total, K) and each env's number of steps run."""
    K = len(envs)
    obs = np.concatenate([env.reset(seed=seed)[0] for env in envs])
    policy = batched(policy, obs)
    w, speed, reward = np.full((total, K), np.nan), np.full((total, K), np.nan), np.full((total, K), np.nan)
    end = np.full(K, total)
    alive = list(range(K))
    state, start = None, np.ones(K, dtype=bool)
    for k in range(total):
        action, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
        action = np.asarray(action, dtype=np.float32).reshape(K, -1)
        start = np.zeros(K, dtype=bool)
        still = []
        for b in alive:
            o, r, terminated, _truncated, info = envs[b].step(action[b:b + 1])
            obs[b] = o[0]
            w[k, b], speed[k, b], reward[k, b] = info["w_mid"][0], info["theta_dot"][0], r[0]
            if terminated[0]:
                end[b] = k + 1
            else:
                still.append(b)
        alive = still
        if bar is not None and (k + 1) % 50 == 0:
            bar.update(50)
        if not alive:
            break
    return w, speed, reward, end


def _measure(name, kind, ratios, omegas, w, speed, end, window, dt, free_crank: bool, reward=None) -> Curve:
    K = len(ratios)
    out = {key: np.full(K, np.nan) for key in ("rms", "peak", "err", "mean", "return")}
    for b in range(K):
        stop = int(end[b])
        seg = slice(max(0, stop - int(window[b])), stop)
        wb = w[seg, b] * 1e3
        out["rms"][b] = math.sqrt(float(np.mean(wb**2)))
        out["peak"][b] = float(np.max(np.abs(wb)))
        if reward is not None:
            out["return"][b] = DEFAULT_EPISODE_STEPS * float(np.mean(reward[seg, b]))
        if free_crank:
            err = speed[seg, b] - omegas[b]
            out["err"][b] = 100 * math.sqrt(float(np.mean(err**2))) / omegas[b]
            out["mean"][b] = float(np.mean(speed[seg, b])) / omegas[b]
        else:
            out["err"][b], out["mean"][b] = 0.0, 1.0
    failed = end < w.shape[0]
    fail_t = np.where(failed, end * dt, np.nan)
    return Curve(name, kind, np.asarray(ratios, dtype=np.float64), out["rms"], out["peak"], failed, fail_t,
                 out["err"], out["mean"], out["return"])


# ----- reference curves ----------------------------------------------------------------------
def open_loop_reference(env_id: str, env_kwargs: dict, ratios: np.ndarray, protocol: SteadyState) -> Curve:
    """The rod's steady response at imposed crank speeds and zero voltage, from a straight
    rod at theta = 0, with the compiled model (no failure bound; a run whose deflection
    exceeds the rod length is marked diverged: ``failed`` with NaN metrics)."""
    from slidercrank_env.physics import SliderCrankModel, advance, substeps

    cfg = env_config(env_id, **env_kwargs)
    p = nominal_params(cfg)
    model, dt = SliderCrankModel(p), cfg["dt"]
    omegas = np.asarray(ratios, dtype=np.float64) * p.omega_1
    window, _ = protocol.windows(omegas, dt)
    total = math.ceil(protocol.settle_s(p.zeta, p.omega_1) / dt) + int(window.max())
    N, K = p.n_modes + 1, len(ratios)
    Y = np.zeros((2 * N, K))
    Y[N] = omegas
    zero, torque = np.zeros(K), np.empty(K)
    n_sub = max(substeps(model, dt), math.ceil(omegas.max() * dt / 0.15 - 1e-9))
    w = np.empty((total, K))
    for k in range(total):
        advance(model, Y, zero, zero, dt, n_sub, True, torque)
        w[k] = p.midspan_shape @ Y[1:N]
    diverged = ~np.all(np.isfinite(w), axis=0) | (np.nanmax(np.abs(w), axis=0) > p.l)
    w[:, diverged] = np.nan
    curve = _measure(OPEN_LOOP_REFERENCE, "reference", ratios, omegas, w, w, np.full(K, total), window, dt, False)
    if task_id(env_id) == CONSTANT_SPEED:  # zero voltage: the vibration term alone
        w_scale_mm = 1e3 * W_SCALE_PER_LENGTH * p.l
        curve.return_per_episode = (-cfg["reward_weights"]["vibration"] * (curve.rms_w_mm / w_scale_mm) ** 2
                                    * DEFAULT_EPISODE_STEPS)
    curve.failed = diverged
    curve.speed_err_pct[:] = np.nan
    curve.mean_speed_ratio[:] = np.nan
    curve.note = "prescribed crank speed, zero voltage, no failure bound (compiled model)"
    return curve


def optimum_speeds(ratios: np.ndarray, step: float) -> np.ndarray:
    """The speeds of ``ratios`` that are multiples of ``step`` (all of them for step 0, or
    when none is)."""
    if not (math.isfinite(step) and step >= 0):
        raise ValueError(f"optimum_step must be a non-negative number, got {step!r}")
    if step == 0:
        return np.asarray(ratios)
    k = np.asarray(ratios) / step
    chosen = np.asarray(ratios)[np.abs(k - np.round(k)) < 1e-6]
    return chosen if chosen.size else np.asarray(ratios)


def optimum_reference(env_id: str, env_kwargs: dict, ratios: np.ndarray,
                      progress: bool = False) -> tuple[list[Curve], str]:
    """The periodic RMS floor and the periodic best return per speed
    (``baselines.optimum.periodic_optimum`` with each objective) at the imposed crank speed,
    or a notice why they are missing. On ``SliderCrank-v0`` they are those of the same rod at
    the imposed speed."""
    from tqdm.auto import tqdm

    from baselines.optimum import PERIODIC_KEYS, PERIODIC_MAX_STEPS, periodic_optimum

    K = len(ratios)
    found = {name: {key: np.full(K, np.nan) for key in ("rms_w_mm", "peak_w_mm", "return_per_episode")}
             for name in (OPTIMUM_REFERENCE, BEST_RETURN_REFERENCE)}
    kwargs = {k: v for k, v in env_kwargs.items() if k in PERIODIC_KEYS}
    if task_id(env_id) != CONSTANT_SPEED:
        kwargs.pop("reward_weights", None)  # the free crank's tracking term has no imposed-speed counterpart
    try:
        for i, om in enumerate(tqdm(ratios, desc="periodic optima", unit="speed", disable=not progress)):
            for name, objective in ((OPTIMUM_REFERENCE, "rms"), (BEST_RETURN_REFERENCE, "return")):
                result = periodic_optimum(float(om), kwargs, max_steps=PERIODIC_MAX_STEPS, objective=objective)
                for key, values in found[name].items():
                    values[i] = float(result[key])
    except ValueError as err:
        return [], f"{OPTIMUM_REFERENCE}: not defined here ({err}), curves skipped"
    note = "imposed crank speed" + ("" if task_id(env_id) == CONSTANT_SPEED else " (the free crank's rod)")
    curves = []
    for name, values in found.items():
        nan = np.full(K, np.nan)
        curves.append(Curve(name, "reference", np.asarray(ratios, dtype=np.float64), values["rms_w_mm"],
                            values["peak_w_mm"], np.zeros(K, dtype=bool), nan, nan.copy(), nan.copy(),
                            values["return_per_episode"], note=note))
    return curves, ""


def free_crank_reference(env_id: str, env_kwargs: dict, ratios: np.ndarray, protocol: SteadyState,
                         progress: bool = False) -> Curve:
    """The reference oracle's (:mod:`baselines.reference`) steady state on the free crank, one
    speed at a time: its MPC on the sweep's plant with a horizon of two crank periods of that
    speed, endless (``episode_end=False``)."""
    from tqdm.auto import tqdm

    from baselines.reference import Reference

    parts = []
    for om in tqdm(ratios, desc=FREE_CRANK_REFERENCE, unit="speed", disable=not progress):
        planner = Reference(env_id, {**env_kwargs, "omega_ref": float(om)}).planner(episode_end=False)
        parts.append(sweep_policy(planner, env_id, env_kwargs, np.array([om]), protocol, FREE_CRANK_REFERENCE,
                                  "reference"))
    curve = Curve(FREE_CRANK_REFERENCE, "reference", *(np.concatenate([getattr(c, f) for c in parts]) for f in
                                                        CURVE_ARRAYS))
    curve.note = "the oracle-model MPC with a horizon of two crank periods at each speed"
    return curve


# ----- outputs -------------------------------------------------------------------------------
def write_outputs(curves: list[Curve], env_id: str, env_kwargs: dict, ratios: np.ndarray, protocol: SteadyState,
                  out: Path, notices: list[str], command: str) -> list[Path]:
    cfg = env_config(env_id, **env_kwargs)
    p = nominal_params(cfg)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for c in curves:
        window, periods = protocol.windows(c.omega_ratio * p.omega_1, cfg["dt"])
        rows += c.rows(task_id(env_id), p.omega_1, window * cfg["dt"], periods)
    csv_path, json_path, png_path = (out / f"frequency_response.{ext}" for ext in ("csv", "json", "png"))
    with open(csv_path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    settle = protocol.settle_s(p.zeta, p.omega_1)
    data = {"command": command, "software": software_versions(), "env": task_id(env_id), "env_kwargs": env_kwargs,
            "omega_1_rad_s": p.omega_1,
            "protocol": {**asdict(protocol), "settle_s": settle, "dt": cfg["dt"],
                         "definition": "RMS and peak |w(l/2)| over the last whole crank periods (at least "
                                       "min_window_s) after settle_s = settle_decays / (zeta omega_1); a failed "
                                       "run is measured over the window ending at its failure"},
            "notices": notices, "omega_ratio": [float(x) for x in ratios],
            "curves": [{"name": c.name, "kind": c.kind, "note": c.note,
                        **{k: _listed(getattr(c, k)) for k in ("omega_ratio", "return_per_episode", "rms_w_mm",
                                                               "peak_w_mm", "failed", "failure_time_s",
                                                               "speed_err_pct", "mean_speed_ratio")},
                        **{k: _listed(getattr(c, k)) for k in ("return_gap_pct", "rms_gap_pct")
                           if getattr(c, k) is not None}}
                       for c in curves]}
    json_path.write_text(json.dumps(data, indent=2))
    plot(curves, png_path, env_id, p.l * 1e3)
    return [csv_path, json_path, png_path]


def _listed(a: np.ndarray) -> list:
    return [None if isinstance(x, float) and not math.isfinite(x) else x for x in np.asarray(a).tolist()]


def plot(curves: list[Curve], path: Path, env_id: str, rod_mm: float) -> Path:
    """RMS and peak w(l/2) against Omega (and the speed error on SliderCrank-v0); failed
    runs are crosses at the value measured up to the failure; speeds at which the rod
    reference diverged are triangles at the rod length ``rod_mm``. The deflection axes are
    logarithmic from :data:`PLOT_FLOOR_MM` (smaller values are drawn on it) to twice the rod
    length."""
    fail_mm = W_FAIL_PER_LENGTH * rod_mm
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    free = task_id(env_id) != CONSTANT_SPEED
    panels = [("rms_w_mm", "RMS w(l/2) [mm]"), ("peak_w_mm", "peak |w(l/2)| [mm]")]
    if free:
        panels.append(("speed_err_pct", "RMS speed error [%]"))
    else:
        panels.insert(0, ("cost", "steady-state cost per episode\n(- return over 500 steps)"))
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 3.3 * len(panels)), sharex=True)
    styles = {OPEN_LOOP_REFERENCE: dict(color="k", ls="--", lw=1.2), OPTIMUM_REFERENCE: dict(color="k", ls=":", lw=1.6),
              BEST_RETURN_REFERENCE: dict(color="m", ls="-", lw=2.0, alpha=0.6),
              FREE_CRANK_REFERENCE: dict(color="m", ls="-", lw=2.0, alpha=0.6, marker="s", ms=3)}
    policy_index = 0
    for c in curves:
        if c.kind == "reference":
            style = styles.get(c.name, dict(color="grey", ls="-."))
        else:
            style = dict(color=f"C{policy_index % 10}", ls="-", lw=1.1, marker="o", ms=2.5)
            policy_index += 1
        for ax, (key, _label) in zip(axes, panels):
            if key == "cost":
                y = np.maximum(-c.return_per_episode, PLOT_FLOOR_MM)
            else:
                y = getattr(c, key)
                y = y if key == "speed_err_pct" else np.maximum(y, PLOT_FLOOR_MM)
            if key == "speed_err_pct" and not np.isfinite(y).any():
                continue
            ax.plot(c.omega_ratio, np.where(c.failed, np.nan, y), label=c.name, **style)
            if c.kind != "reference" and c.failed.any():
                ax.plot(c.omega_ratio[c.failed], y[c.failed], "x", color=style["color"], ms=7, mew=1.6)
        if c.kind == "reference" and c.failed.any():
            axes[0].plot(c.omega_ratio[c.failed], np.full(int(c.failed.sum()), rod_mm), "^", color="k", ms=5,
                         label=f"{c.name}: diverged (> l)")
    peak_ax = axes[[key for key, _ in panels].index("peak_w_mm")]
    peak_ax.axhline(fail_mm, color="r", lw=0.8, alpha=0.6)
    peak_ax.text(peak_ax.get_xlim()[0], fail_mm, " failure bound l/10", color="r", fontsize=7, va="bottom")
    for ax, (key, label) in zip(axes, panels):
        ax.set_ylabel(label)
        if key == "cost":
            ax.set_yscale("log")
        elif key != "speed_err_pct":
            ax.set_yscale("log")
            ax.set_ylim(PLOT_FLOOR_MM * 0.8, 2 * rod_mm)
        ax.grid(alpha=0.3, which="both")
    axes[-1].set_xlabel("Omega = omega_ref / omega_1" + (" (reference speed)" if free else ""))
    axes[0].legend(fontsize=7, ncol=3, loc="upper left")
    axes[0].set_title(f"steady-state frequency response, {task_id(env_id)} (x: failed, value up to the failure)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ----- CLI -----------------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_sweep_args(parser, "results/frequency_response",
                   'task kwargs for the baselines, e.g. \'{"ideal_actuators": true}\' (omega_ref is the grid); on '
                   'SliderCrank-v0 the x-axis is the reference speed')
    parser.add_argument("--speeds", default=None, metavar="LO:HI:STEP",
                        help="Omega grid, LO:HI:STEP or a comma list (default 0.1-1.1 by 0.05, by 0.01 over "
                             "0.40-0.60 and 0.88-1.10)")
    parser.add_argument("--settle-decays", type=float, default=SteadyState.settle_decays,
                        help="settling time in rod time constants 1/(zeta omega_1) (default 5)")
    parser.add_argument("--window", type=float, default=SteadyState.min_window_s,
                        help="shortest measurement window [s], rounded up to whole crank periods (default 4)")
    parser.add_argument("--optimum-step", type=float, default=0.05, metavar="STEP",
                        help="the periodic RMS floor and best return (a large least-squares problem per speed) at "
                             "the grid speeds that are multiples of STEP (default 0.05; 0: every speed)")
    parser.add_argument("--no-references", action="store_true",
                        help="skip the open-loop, RMS-floor and best-return curves")
    parser.add_argument("--readme", type=Path, default=None, metavar="PATH",
                        help="also write the speed-range table into this README, between its speed-range markers")


def run(args: argparse.Namespace) -> int:
    """Run the sub-command (bad input raises ValueError; the CLI reports it with status 2)."""
    env_id = task_id(args.env)
    env_kwargs = json_arg(args.env_kwargs, "--env-kwargs")
    ratios = default_speeds() if args.speeds is None else parse_speeds(args.speeds)
    protocol = SteadyState(settle_decays=args.settle_decays, min_window_s=args.window)
    entries, notices = select(args.policies, env_id, env_kwargs, oracles="never", exclude=args.exclude)
    curves = sweep_entries(entries, env_id, ratios, protocol, task_kwargs(env_kwargs), progress=not args.no_progress)
    if not args.no_references:
        curves.append(open_loop_reference(env_id, task_kwargs(env_kwargs), ratios, protocol))
        optima, notice = optimum_reference(env_id, task_kwargs(env_kwargs), optimum_speeds(ratios, args.optimum_step),
                                           not args.no_progress)
        curves += optima
        if notice:
            notices.append(notice)
        if env_id != CONSTANT_SPEED:
            speeds = optimum_speeds(ratios, args.optimum_step)
            speeds = speeds[in_range(speeds)]
            if speeds.size:
                curves.append(free_crank_reference(env_id, task_kwargs(env_kwargs), speeds, protocol,
                                                   not args.no_progress))
        add_gaps(curves, env_id)
    command = "slidercrank " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    paths = write_outputs(curves, env_id, env_kwargs, ratios, protocol, args.out, notices, command)
    yardstick = return_yardstick(env_id)
    table = speed_range_markdown(curves, yardstick)
    if table:
        (args.out / "speed_range.md").write_text(
            f"# Over the speed range Ω ∈ [{SPEED_RANGE[0]:g}, {SPEED_RANGE[1]:g}]\n\nCommand: `{command}`\n\n"
            f"Steady-state return gaps to the {yardstick} at each speed of the grid where it was computed; "
            f"where its return per episode is above {SMALL_RETURN:g} the shortfall is given in absolute return "
            f"instead.\n\n{table}\n")
        paths.append(args.out / "speed_range.md")
        if args.readme is not None:
            from .reporting import replace_readme_block

            block = "speed range" if env_id == CONSTANT_SPEED else "free-crank speed range"
            args.readme.write_text(replace_readme_block(args.readme.read_text(), table, block))
    for notice in notices:
        print(f"notice: {notice}")
    print(summary_text(curves))
    print(f"\nwrote {', '.join(str(p) for p in paths)}")
    return 0


def return_yardstick(env_id: str) -> str:
    """The reference curve of the return gap: the periodic best return at constant speed; on
    the free crank the reference oracle's steady state (its reward's tracking term has no
    imposed-speed counterpart, so the periodic best return does not bound it)."""
    return BEST_RETURN_REFERENCE if task_id(env_id) == CONSTANT_SPEED else FREE_CRANK_REFERENCE


def add_gaps(curves: list[Curve], env_id: str) -> None:
    """Every policy curve's gaps to the reference curves among ``curves``: the return gap
    to :func:`return_yardstick`'s curve, the RMS gap to the periodic optimum."""
    by_name = {c.name: c for c in curves if c.kind == "reference"}
    best = by_name.get(return_yardstick(env_id))
    for c in curves:
        if c.kind != "reference":
            c.add_gaps(best, by_name.get(OPTIMUM_REFERENCE))


def sweep_entries(entries: list[PolicyEntry], env_id: str, ratios: np.ndarray, protocol: SteadyState,
                  env_kwargs: dict | None = None, progress: bool = True) -> list[Curve]:
    """Every policy's :class:`Curve`, one progress bar over policies x control steps."""
    from tqdm.auto import tqdm

    cfg = env_config(env_id, **dict(env_kwargs or {}))
    p = nominal_params(cfg)
    window, _ = protocol.windows(np.asarray(ratios) * p.omega_1, cfg["dt"])
    steps = math.ceil(protocol.settle_s(p.zeta, p.omega_1) / cfg["dt"]) + int(window.max())
    curves = []
    with tqdm(total=steps * len(entries), desc="frequency response", unit="step", disable=not progress,
              mininterval=1.0) as bar:
        for entry in entries:
            bar.set_postfix_str(entry.name)
            done = bar.n
            policy = entry.build(env_id, endless=True)  # the sweep's envs have no time limit
            curve = sweep_policy(policy, env_id, entry.env_kwargs, ratios, protocol, entry.name, entry.kind, bar)
            curve.note = entry.note
            bar.n = done + steps
            bar.refresh()
            curves.append(curve)
    return curves


#: The speed range of the generalists' training (and of the README's speed-range table), in omega_1.
SPEED_RANGE = (0.1, 0.45)


def in_range(ratios: np.ndarray, lo: float = SPEED_RANGE[0], hi: float = SPEED_RANGE[1]) -> np.ndarray:
    """Mask of the speeds of ``ratios`` in [lo, hi] (ends included, to rounding)."""
    ratios = np.asarray(ratios)
    return (ratios >= lo - 1e-9) & (ratios <= hi + 1e-9)


#: Below this best steady-state return the gap is read in %, above it in absolute return.
SMALL_RETURN = -3.0


def speed_range_markdown(curves: list[Curve], yardstick: str = BEST_RETURN_REFERENCE, lo: float = SPEED_RANGE[0],
                         hi: float = SPEED_RANGE[1]) -> str:
    """Per policy over the speeds in [lo, hi] where the ``yardstick`` curve was computed:
    its mean and worst return gap [%] where the yardstick's return is below
    :data:`SMALL_RETURN`, its worst shortfall in absolute return where it is above, and its
    failed speeds."""
    best = next((c for c in curves if c.name == yardstick), None)
    if best is None:
        return ""
    inside = in_range(best.omega_ratio, lo, hi) & np.isfinite(best.return_per_episode)
    speeds = dict(zip(np.round(best.omega_ratio[inside], 6), best.return_per_episode[inside]))
    lines = [f"| policy | mean return gap [%] | worst return gap [%] (at Ω) | worst shortfall where R* > {SMALL_RETURN:g} "
             f"| failed speeds |", "|---|---|---|---|---|"]
    rows = []
    for c in curves:
        if c.kind == "reference":
            continue
        at = [i for i, om in enumerate(np.round(c.omega_ratio, 6)) if om in speeds]
        large = [i for i in at if speeds[round(float(c.omega_ratio[i]), 6)] <= SMALL_RETURN]
        small = [i for i in at if i not in large]
        gaps = c.return_gap_pct[large] if c.return_gap_pct is not None else np.array([])
        worst = int(np.nanargmax(gaps)) if np.isfinite(gaps).any() else None
        shortfall = [speeds[round(float(c.omega_ratio[i]), 6)] - c.return_per_episode[i] for i in small]
        rows.append((float(np.nanmean(gaps)) if np.isfinite(gaps).any() else np.inf, c.name,
                     f"{np.nanmean(gaps):.2f}" if worst is not None else "n/a",
                     f"{gaps[worst]:.2f} ({c.omega_ratio[large[worst]]:g})" if worst is not None else "n/a",
                     f"{max(shortfall):.3f}" if shortfall else "n/a", str(int(c.failed[at].sum()))))
    for _key, *cells in sorted(rows):
        lines.append("| `" + cells[0] + "` | " + " | ".join(cells[1:]) + " |")
    return "\n".join(lines)


def summary_text(curves: list[Curve]) -> str:
    """One line per curve: mean RMS over the grid, its worst speed, failures."""
    lines = [f"{'policy':<28} {'mean RMS [mm]':>13} {'max RMS [mm]':>12} {'at Omega':>8} {'failed':>6}"]
    for c in curves:
        ok = np.isfinite(c.rms_w_mm) & ~c.failed
        mean = float(np.mean(c.rms_w_mm[ok])) if ok.any() else math.nan
        i = int(np.nanargmax(c.rms_w_mm)) if np.isfinite(c.rms_w_mm).any() else 0
        lines.append(f"{c.name:<28} {mean:>13.3f} {c.rms_w_mm[i]:>12.3f} {c.omega_ratio[i]:>8.3f} "
                     f"{int(c.failed.sum()):>3}/{len(c.failed)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from .cli import main as cli

    return cli(["frequency-response", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
