"""Statistics over training seeds: rliable's interquartile mean, stratified-bootstrap intervals
and performance profiles (Agarwal et al., "Deep RL at the edge of the statistical precipice",
NeurIPS 2021).

Score matrix. One policy trained with several seeds, each seed evaluated on the fixed episode
protocol (:func:`slidercrank_env.evaluation.evaluate`: the same episode seeds 1000, 1001, ...
for every training seed), gives a matrix ``scores[run, stratum]``:

* rows (rliable's *runs*) are the training seeds;
* columns (rliable's *tasks*, the bootstrap strata) are the evaluation episodes, i.e. the
  fixed initial conditions shared by every seed and every policy.

The interquartile mean (IQM) is the mean of the middle 50 % of all ``runs x strata`` scores
(``scipy.stats.trim_mean(scores, 0.25, axis=None)``, as ``rliable.metrics.aggregate_iqm``).
Its confidence interval is the percentile interval of the stratified bootstrap: each
replicate draws, for every column independently, as many rows as there are with
replacement (``rliable.library.StratifiedBootstrap`` with ``task_bootstrap=False``). The
interval therefore measures the uncertainty from the choice of training seeds on this fixed
set of initial conditions. A performance profile is the fraction of all scores beyond a
threshold tau, for a grid of tau, with the same bootstrap's pointwise bands.

This module reimplements rliable's estimators vectorized over replicates with a seeded
``numpy.random.Generator`` (rliable draws from NumPy's global random state and loops over
replicates in Python); ``tests/test_stats.py`` checks it against the ``rliable`` package.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.stats

ESTIMATORS = ("iqm", "mean", "median")
LOWER_IS_BETTER = ("rms_w_mm", "peak_w_mm", "settling_s", "speed_err_pct", "energy_torque", "energy_voltage",
                   "saturation", "over_limit", "chattering", "failed")
_CHUNK = 4096


# ----- estimators ----------------------------------------------------------------------------
def _matrix(scores) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"scores must be a (runs x strata) matrix, got shape {np.shape(scores)}")
    return x


def iqm(scores) -> float:
    """Interquartile mean of all entries (25 % trimmed from each end, as scipy's trim_mean).

    >>> iqm([1, 2, 3, 4, 5, 6, 7, 8])  # mean of 3, 4, 5, 6
    4.5
    """
    return float(scipy.stats.trim_mean(_matrix(scores), 0.25, axis=None))


def _batched(name: str) -> Callable[[np.ndarray], np.ndarray]:
    """Estimator over replicates: (reps, runs, strata) -> (reps,)."""
    if name == "iqm":
        return lambda x: scipy.stats.trim_mean(x.reshape(x.shape[0], -1), 0.25, axis=1)
    if name == "mean":
        return lambda x: x.mean(axis=(1, 2))
    if name == "median":  # rliable's aggregate_median: the median of the per-stratum means
        return lambda x: np.median(x.mean(axis=1), axis=1)
    raise ValueError(f"estimator must be one of {ESTIMATORS}, got {name!r}")


def _replicates(x: np.ndarray, reps: int, rng: np.random.Generator):
    """Stratified bootstrap replicates of ``x`` in chunks: rows resampled within each column."""
    n_runs, n_strata = x.shape
    cols = np.arange(n_strata)[None, None, :]
    for start in range(0, reps, _CHUNK):
        size = min(_CHUNK, reps - start)
        rows = rng.integers(0, n_runs, size=(size, n_runs, n_strata))
        yield x[rows, cols]


def _check_bootstrap(reps: int, confidence: float) -> None:
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise ValueError(f"reps must be a positive integer, got {reps!r}")
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")


@dataclass(frozen=True)
class IntervalEstimate:
    """A point estimate over a (runs x strata) score matrix and its bootstrap interval
    [``lo``, ``hi``] at level ``confidence``."""

    estimator: str
    point: float
    lo: float
    hi: float
    n_runs: int
    n_strata: int
    confidence: float

    def to_dict(self) -> dict:
        return asdict(self)


def interval_estimate(scores, estimator: str = "iqm", *, reps: int = 20_000, confidence: float = 0.95,
                      seed: int = 0) -> IntervalEstimate:
    """``estimator`` ("iqm", "mean" or "median") of ``scores`` (runs x strata; a 1-D array is
    one stratum) with its stratified-bootstrap percentile interval; NaN if any score is not finite."""
    func = _batched(estimator)
    _check_bootstrap(reps, confidence)
    x = _matrix(scores)
    if not np.isfinite(x).all():
        return IntervalEstimate(estimator, math.nan, math.nan, math.nan, *x.shape, float(confidence))
    point = float(func(x[None])[0])
    values = np.concatenate([func(r) for r in _replicates(x, reps, np.random.default_rng(seed))])
    alpha = 100 * (1 - confidence) / 2
    lo, hi = np.percentile(values, [alpha, 100 - alpha])
    return IntervalEstimate(estimator, point, float(lo), float(hi), *x.shape, float(confidence))


# ----- performance profiles ------------------------------------------------------------------
@dataclass(frozen=True)
class PerformanceProfile:
    """Fraction of all (run, stratum) scores beyond each threshold in ``taus`` (above them if
    ``higher_is_better``, below them otherwise), with pointwise bootstrap bands."""

    taus: np.ndarray
    fraction: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    higher_is_better: bool

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(self).items()}


def performance_profile(scores, taus: Sequence[float], *, higher_is_better: bool = True, reps: int = 2000,
                        confidence: float = 0.95, seed: int = 0) -> PerformanceProfile:
    """rliable's score distribution (``create_performance_profile``) for one score matrix."""
    _check_bootstrap(reps, confidence)
    x = _matrix(scores)
    t = np.asarray(taus, dtype=np.float64).ravel()
    if t.size < 1 or not np.isfinite(t).all():
        raise ValueError(f"taus must be a non-empty list of finite thresholds, got {taus!r}")
    sign = 1.0 if higher_is_better else -1.0

    def fraction(batch: np.ndarray) -> np.ndarray:  # (reps, runs, strata) -> (reps, taus)
        flat = sign * batch.reshape(batch.shape[0], -1)
        return (flat[:, :, None] > sign * t[None, None, :]).mean(axis=1)

    point = fraction(x[None])[0]
    values = np.concatenate([fraction(r) for r in _replicates(x, reps, np.random.default_rng(seed))])
    alpha = 100 * (1 - confidence) / 2
    lo, hi = np.percentile(values, [alpha, 100 - alpha], axis=0)
    return PerformanceProfile(t, point, lo, hi, bool(higher_is_better))


def tau_grid(matrices: Sequence, n: int = 41) -> np.ndarray:
    """``n`` thresholds evenly spaced from the lowest to the highest finite score of all
    ``matrices`` (the x axis shared by the profiles of several policies).

    >>> tau_grid([[[1.0, 2.0]], [[3.0, np.nan]]], n=3).tolist()
    [1.0, 2.0, 3.0]
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    values = np.concatenate([np.asarray(m, dtype=np.float64).ravel() for m in matrices]) if len(matrices) else np.array([])
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError("matrices must hold at least one finite score")
    return np.linspace(values.min(), values.max(), int(n))


def plot_performance_profiles(profiles: Mapping[str, PerformanceProfile], path: str | Path, *, xlabel: str,
                              title: str | None = None) -> Path:
    """One figure: every profile as a line with its band; written to ``path`` (PNG, SVG, ...)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    for name, profile in profiles.items():
        (line,) = ax.plot(profile.taus, profile.fraction, label=name)
        ax.fill_between(profile.taus, profile.lo, profile.hi, color=line.get_color(), alpha=0.2, lw=0)
    directions = {p.higher_is_better for p in profiles.values()}
    ax.set_xlabel(xlabel)
    ax.set_ylabel({True: "fraction of runs > tau", False: "fraction of runs < tau"}.get(
        directions.pop() if len(directions) == 1 else None, "fraction of runs beyond tau"))
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


# ----- evaluations over seeds ----------------------------------------------------------------
def score_matrix(evaluations: Sequence, metric: str) -> np.ndarray:
    """(seeds x episodes) matrix of ``metric`` from one Evaluation per training seed.

    Every evaluation must have run the same episode seeds (the protocol's strata)."""
    if not evaluations:
        raise ValueError("evaluations must hold at least one Evaluation (one per training seed)")
    episodes = list(evaluations[0].seeds)
    for evaluation in evaluations[1:]:
        if list(evaluation.seeds) != episodes:
            raise ValueError(f"evaluations must share their episode seeds: {episodes} vs {list(evaluation.seeds)}")
    if metric not in evaluations[0].metrics[0]:
        raise ValueError(f"metric must be one of {sorted(evaluations[0].metrics[0])}, got {metric!r}")
    return np.array([[m[metric] for m in evaluation.metrics] for evaluation in evaluations], dtype=np.float64)


def across_seeds(evaluations: Sequence, metrics: Sequence[str] | None = None, *, reps: int = 20_000,
                 confidence: float = 0.95, seed: int = 0) -> dict[str, IntervalEstimate]:
    """Metric -> IQM with its stratified-bootstrap interval over the (seeds x episodes) matrix
    of ``evaluations`` (one :class:`~slidercrank_env.evaluation.Evaluation` per training seed)."""
    names = list(metrics) if metrics is not None else list(evaluations[0].metrics[0]) if evaluations else []
    return {name: interval_estimate(score_matrix(evaluations, name), "iqm", reps=reps, confidence=confidence,
                                    seed=seed) for name in names}


# ----- seed folders --------------------------------------------------------------------------
def seed_runs(folder: str | Path) -> list[Path]:
    """The seed runs of an agent folder, sorted by training seed (:func:`agents.policy.seed_runs`)."""
    from agents.policy import seed_runs as runs_of

    return runs_of(folder)


def median_seed(runs: str | Path | Sequence[Path], score: Mapping[str, float] | Callable[[Path], float]) -> Path:
    """The run with the median ``score``: runs sorted by score (ties: by seed order), the one at
    index (n - 1) // 2, i.e. the lower median for an even count.

    ``runs`` is a folder of seed subfolders or a list of run folders; ``score`` maps a run's
    folder name to its score or is a function of the run folder."""
    runs = seed_runs(runs) if isinstance(runs, (str, Path)) else [Path(r) for r in runs]
    if not runs:
        raise ValueError("runs must hold at least one run folder")
    if callable(score):
        values = [float(score(r)) for r in runs]
    else:
        missing = [r.name for r in runs if r.name not in score]
        if missing:
            raise ValueError(f"score has no entry for run(s) {missing}")
        values = [float(score[r.name]) for r in runs]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"scores must be finite, got {dict(zip([r.name for r in runs], values))}")
    order = sorted(range(len(runs)), key=lambda i: (values[i], i))
    return runs[order[(len(runs) - 1) // 2]]
