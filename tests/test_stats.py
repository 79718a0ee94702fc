"""Statistics over seeds: IQM, stratified-bootstrap intervals and performance profiles against
hand-checkable cases and the rliable package; seed folders and the median seed."""

from __future__ import annotations

import functools
import inspect
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from benchmark import stats
from slidercrank_env.evaluation import Evaluation

KNOWN = np.random.default_rng(7).gamma(2.0, 1.5, size=(5, 10))  # 5 seeds x 10 episodes


def test_iqm_by_hand():
    assert stats.iqm(np.arange(1, 9)) == 4.5  # mean of 3, 4, 5, 6
    assert stats.iqm([[1, 100], [2, 3], [4, -50], [5, 6]]) == 3.5  # -50, 1 | 2, 3, 4, 5 | 6, 100
    assert stats.iqm([7.0]) == 7.0
    assert stats.iqm([0, 0, 0, 1000]) == 0.0  # one outlier is trimmed


def test_interval_of_constant_scores_is_a_point():
    est = stats.interval_estimate(np.full((5, 4), 3.25), reps=500)
    assert (est.point, est.lo, est.hi) == (3.25, 3.25, 3.25)
    assert (est.n_runs, est.n_strata, est.estimator) == (5, 4, "iqm")


def test_one_run_per_stratum_has_no_seed_uncertainty():
    # with a single run the stratified bootstrap can only redraw that run: a zero-width interval
    est = stats.interval_estimate([[1.0, 5.0, 2.0, 9.0]], "mean", reps=200)
    assert est.point == est.lo == est.hi == 4.25


def test_bootstrap_is_seeded_and_brackets_the_estimate():
    a = stats.interval_estimate(KNOWN, reps=3000, seed=1)
    b = stats.interval_estimate(KNOWN, reps=3000, seed=1)
    c = stats.interval_estimate(KNOWN, reps=3000, seed=2)
    assert a == b and (a.lo, a.hi) != (c.lo, c.hi)
    assert a.lo < a.point < a.hi
    wider = stats.interval_estimate(KNOWN, reps=3000, seed=1, confidence=0.99)
    assert wider.lo <= a.lo and wider.hi >= a.hi


def test_resampling_is_stratified_by_column():
    # column 0 is always 0 and column 1 always 10: every replicate keeps one 0 and one 10 per row,
    # so the mean never moves off 5 (an unstratified bootstrap of the 6 entries would)
    x = np.array([[0.0, 10.0], [0.0, 10.0], [0.0, 10.0]])
    est = stats.interval_estimate(x, "mean", reps=1000)
    assert est.lo == est.hi == 5.0
    y = np.array([[0.0, 10.0], [1.0, 10.0], [2.0, 10.0]])  # runs differ in column 0 only
    est = stats.interval_estimate(y, "mean", reps=4000)
    assert 5.0 <= est.lo < 5.5 < est.hi <= 6.0  # column mean of 0..2 resampled: [0, 2] / 2 + 5


@pytest.fixture(scope="module")
def rliable_library():
    """rliable.library, importable with pandas >= 3 too: rliable pins arch < 8, whose import calls
    pandas' private deprecate_kwarg with the pre-3.0 signature; the shim lasts for the import."""
    pytest.importorskip("rliable")
    import pandas.util._decorators as decorators

    original = decorators.deprecate_kwarg
    if "klass" in inspect.signature(original).parameters:
        decorators.deprecate_kwarg = functools.partial(original, FutureWarning)
    try:
        from rliable import library
    finally:
        decorators.deprecate_kwarg = original
    return library


def test_bootstrap_matches_the_exact_stratified_distribution():
    # 2 runs x 2 strata: each column redraws its 2 rows (4 equally likely ordered draws), 16 resamples
    x = np.array([[0.0, 10.0], [4.0, 30.0]])
    exact = [np.mean([x[i, 0], x[j, 0], x[k, 1], x[m, 1]]) for i, j, k, m in itertools.product(range(2), repeat=4)]
    est = stats.interval_estimate(x, "mean", reps=200_000, confidence=0.8)
    assert est.lo == pytest.approx(np.percentile(exact, 10), abs=0.01)
    assert est.hi == pytest.approx(np.percentile(exact, 90), abs=0.01)


def test_against_rliable_on_a_known_matrix(rliable_library):
    from rliable import metrics as rly_metrics

    rly_library = rliable_library
    np.random.seed(0)  # rliable draws from NumPy's global state
    points, intervals = rly_library.get_interval_estimates(
        {"a": KNOWN}, lambda s: np.array([rly_metrics.aggregate_iqm(s), rly_metrics.aggregate_mean(s),
                                          rly_metrics.aggregate_median(s)]), reps=4000)
    for i, name in enumerate(stats.ESTIMATORS):
        ours = stats.interval_estimate(KNOWN, name, reps=20_000, seed=3)
        assert ours.point == pytest.approx(points["a"][i], rel=1e-12)
        width = intervals["a"][1, i] - intervals["a"][0, i]
        assert abs(ours.lo - intervals["a"][0, i]) < 0.1 * width, name  # Monte-Carlo agreement
        assert abs(ours.hi - intervals["a"][1, i]) < 0.1 * width, name


def test_performance_profile_against_rliable_and_by_hand(rliable_library):
    rly_library = rliable_library
    taus = np.linspace(0.0, 8.0, 9)
    np.random.seed(0)
    rly_point, rly_ci = rly_library.create_performance_profile({"a": KNOWN}, taus, reps=2000)
    ours = stats.performance_profile(KNOWN, taus, reps=4000)
    assert np.array_equal(ours.fraction, rly_point["a"])
    assert np.allclose(ours.lo, rly_ci["a"][0], atol=0.05) and np.allclose(ours.hi, rly_ci["a"][1], atol=0.05)
    assert np.all(np.diff(ours.fraction) <= 0) and np.all(ours.lo <= ours.fraction) and np.all(ours.fraction <= ours.hi)
    hand = stats.performance_profile([[1.0, 2.0], [3.0, 4.0]], [0.5, 2.0, 3.5, 4.0], reps=10)
    assert hand.fraction.tolist() == [1.0, 0.5, 0.25, 0.0]  # strictly above tau
    lower = stats.performance_profile([[1.0, 2.0], [3.0, 4.0]], [0.5, 2.0, 3.5, 4.5], higher_is_better=False, reps=10)
    assert lower.fraction.tolist() == [0.0, 0.25, 0.75, 1.0]  # strictly below tau


def _evaluation(values: list[float], seeds=(1000, 1001, 1002)) -> Evaluation:
    metrics = [{"rms_w_mm": v, "return": -10 * v} for v in values]
    return Evaluation(name="x", env_id="SliderCrank-v0", env_kwargs={}, seeds=list(seeds), trajectories=[],
                      metrics=metrics)


def test_across_seeds_builds_the_seed_by_episode_matrix():
    evaluations = [_evaluation([1.0, 2.0, 3.0]), _evaluation([4.0, 5.0, 6.0]), _evaluation([7.0, 8.0, 9.0])]
    matrix = stats.score_matrix(evaluations, "rms_w_mm")
    assert matrix.shape == (3, 3) and matrix[1].tolist() == [4.0, 5.0, 6.0]
    out = stats.across_seeds(evaluations, reps=2000)
    assert set(out) == {"rms_w_mm", "return"}
    assert out["rms_w_mm"].point == pytest.approx(5.0)  # middle 50 % of 1..9 (trim 2 each end): 3..7
    assert out["return"].point == pytest.approx(-50.0)
    assert out["rms_w_mm"].lo < 5.0 < out["rms_w_mm"].hi
    assert out["rms_w_mm"].to_dict()["n_runs"] == 3
    with pytest.raises(ValueError, match="episode seeds"):
        stats.score_matrix([evaluations[0], _evaluation([1.0, 2.0, 3.0], seeds=(1, 2, 3))], "rms_w_mm")
    with pytest.raises(ValueError, match="metric"):
        stats.score_matrix(evaluations, "rms")


def test_non_finite_scores_give_nan_and_bad_arguments_raise():
    assert np.isnan(stats.interval_estimate([[1.0, np.nan]], reps=10).point)
    with pytest.raises(ValueError, match="estimator"):
        stats.interval_estimate(KNOWN, "trimmed")
    with pytest.raises(ValueError, match="reps"):
        stats.interval_estimate(KNOWN, reps=0)
    with pytest.raises(ValueError, match="confidence"):
        stats.interval_estimate(KNOWN, confidence=95)
    with pytest.raises(ValueError, match="scores"):
        stats.interval_estimate(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="taus"):
        stats.performance_profile(KNOWN, [])


def test_profile_figure(tmp_path):
    taus = stats.tau_grid([KNOWN, KNOWN + 1], n=17)
    assert taus[0] == KNOWN.min() and taus[-1] == KNOWN.max() + 1
    with pytest.raises(ValueError, match="finite"):
        stats.tau_grid([[np.nan]])
    profiles = {"a": stats.performance_profile(KNOWN, taus, reps=200),
                "b": stats.performance_profile(KNOWN + 1, taus, reps=200)}
    path = stats.plot_performance_profiles(profiles, tmp_path / "fig" / "profile.png", xlabel="score")
    assert path.is_file() and path.stat().st_size > 5000
    assert json.loads(json.dumps(profiles["a"].to_dict()))["fraction"][0] == 1 - 1 / KNOWN.size  # the minimum is not above itself


def _run_folder(root: Path, name: str, seed: int) -> Path:
    run = root / name
    run.mkdir(parents=True)
    (run / "model.zip").write_bytes(b"")
    (run / "meta.json").write_text(json.dumps({"algo": "ppo", "seed": seed}))
    return run


def test_seed_runs_and_median_seed(tmp_path):
    for seed in (3, 0, 10, 1, 2):
        _run_folder(tmp_path, f"seed{seed}", seed)
    (tmp_path / "notes").mkdir()  # not a run folder
    runs = stats.seed_runs(tmp_path)
    assert [r.name for r in runs] == ["seed0", "seed1", "seed2", "seed3", "seed10"]
    scores = {"seed0": 5.0, "seed1": 1.0, "seed2": 4.0, "seed3": 2.0, "seed10": 3.0}
    assert stats.median_seed(tmp_path, scores).name == "seed10"
    assert stats.median_seed(runs[:4], lambda r: scores[r.name]).name == "seed3"  # lower median of 1, 2, 4, 5
    assert stats.seed_runs(tmp_path / "seed0") == [] and stats.seed_runs(tmp_path / "absent") == []
    with pytest.raises(ValueError, match="seed10"):
        stats.median_seed(tmp_path, {k: v for k, v in scores.items() if k != "seed10"})
    with pytest.raises(ValueError, match="at least one"):
        stats.median_seed([], scores)
    with pytest.raises(ValueError, match="finite"):
        stats.median_seed(tmp_path, {**scores, "seed1": float("nan")})
