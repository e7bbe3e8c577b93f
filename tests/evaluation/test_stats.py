"""bcmdp.evaluation.stats against values worked out by hand and against scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from bcmdp.evaluation import stats


def test_mean_and_standard_error_by_hand() -> None:
    # values 1, 2, 3, 4: mean 2.5, sample variance 5/3, standard error sqrt(5/3)/2
    mean, se = stats.mean_stderr([1, 2, 3, 4])
    assert mean == 2.5
    assert se == pytest.approx(math.sqrt(5 / 3) / 2, rel=1e-12)
    assert se == pytest.approx(sps.sem([1, 2, 3, 4]), rel=1e-12)
    one = stats.mean_stderr([0.7])
    assert one[0] == 0.7 and math.isnan(one[1])
    with pytest.raises(ValueError):
        stats.mean_stderr([])


def test_iqm_by_hand_and_against_scipy_trim_mean() -> None:
    assert stats.iqm([8, 1, 7, 2, 6, 3, 5, 4]) == 4.5  # middle of 1..8: (3 + 4 + 5 + 6) / 4
    assert stats.iqm([0, 0, 1, 100]) == 0.5  # the outlier and the low end are cut
    assert stats.iqm([[1, 2, 3], [4, 5, 100]]) == pytest.approx((2 + 3 + 4 + 5) / 4)  # a matrix: all scores
    rng = np.random.default_rng(0)
    for n in (1, 3, 4, 10, 37, 200):
        x = rng.normal(size=n)
        assert stats.iqm(x) == pytest.approx(sps.trim_mean(x, 0.25), rel=1e-12)


def test_welch_ttest_by_hand() -> None:
    a, b = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0]
    # mean 2.5 vs 6; var/n: (5/3)/4 = 5/12 and 10/5 = 2; t = -3.5 / sqrt(29/12)
    va, vb = 5 / 12, 2.0
    t = -3.5 / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 4)
    test = stats.welch_ttest(a, b)
    assert test.statistic == pytest.approx(t, rel=1e-12)
    assert test.df == pytest.approx(df, rel=1e-12)
    assert test.df == pytest.approx(5.5208, abs=1e-4)  # 5.8403 / 1.0579
    ref = sps.ttest_ind(a, b, equal_var=False)
    assert test.pvalue == pytest.approx(ref.pvalue, rel=1e-9)
    assert test.pvalue == pytest.approx(0.069134, abs=1e-6)
    assert not test.significant()  # p = 0.069 > 0.05
    assert stats.welch_ttest([0.9, 0.95, 1.0], [0.1, 0.2, 0.15]).significant()
    assert not stats.welch_ttest([0.5, 0.6, 0.7], [0.55, 0.65, 0.6]).significant()


def test_welch_ttest_matches_scipy_on_random_samples() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        na, nb = rng.integers(2, 15, size=2)
        a = rng.normal(rng.normal(), rng.uniform(0.01, 3), size=na)
        b = rng.normal(rng.normal(), rng.uniform(0.01, 3), size=nb)
        ours = stats.welch_ttest(a, b)
        ref = sps.ttest_ind(a, b, equal_var=False)
        assert ours.statistic == pytest.approx(ref.statistic, rel=1e-9)
        assert ours.pvalue == pytest.approx(ref.pvalue, rel=1e-7, abs=1e-14)


def test_student_t_tail_matches_scipy() -> None:
    for df in (1, 1.5, 2, 3.7, 9, 30, 200, 5000):
        for t in (0.0, 0.1, 0.7, 1.96, 2.5, 4.0, 12.0, 40.0):
            expect = 2 * sps.t.sf(abs(t), df)
            assert stats.student_t_two_sided_p(t, df) == pytest.approx(expect, rel=1e-8, abs=1e-15)


def test_welch_degenerate_and_too_small_samples() -> None:
    assert stats.welch_ttest([1, 1, 1], [1, 1]).pvalue == 1.0
    same = stats.welch_ttest([1, 1, 1], [0, 0])
    assert same.pvalue == 0.0 and same.statistic == math.inf and same.significant()
    with pytest.raises(ValueError, match="at least 2 values"):
        stats.welch_ttest([1.0], [1.0, 2.0])


def test_stratified_bootstrap_resamples_runs_within_each_task() -> None:
    # every run has the same score on a task: any within-task resample gives the same matrix, so the IQM
    # never moves; a bootstrap that mixed tasks would move it
    scores = np.tile([0.0, 0.2, 0.5, 0.9, 1.0], (6, 1))
    low, high = stats.stratified_bootstrap_ci(scores, reps=500)
    assert low == high == pytest.approx(stats.iqm(scores))
    # and each replicate keeps every task's column count: the mean of task 0's resampled runs stays 0
    reps = stats.stratified_bootstrap(
        np.column_stack([np.zeros(6), np.arange(6.0)]), statistic=lambda s: s[:, 0::2].max(axis=1), reps=50
    )
    np.testing.assert_array_equal(reps, 0.0)


def test_bootstrap_ci_contains_the_estimate_and_shrinks_with_more_runs() -> None:
    rng = np.random.default_rng(2)
    small = rng.uniform(size=(5, 10))
    big = rng.uniform(size=(80, 10))
    ci_small = stats.stratified_bootstrap_ci(small, seed=0)
    ci_big = stats.stratified_bootstrap_ci(big, seed=0)
    assert ci_small[0] <= stats.iqm(small) <= ci_small[1]
    assert ci_big[1] - ci_big[0] < ci_small[1] - ci_small[0]
    assert stats.stratified_bootstrap_ci(small, seed=0) == ci_small  # seeded
    # coverage check: the 95% interval of a mean contains the true mean most of the time
    mean_stat = lambda s: s.mean(axis=1)  # noqa: E731
    hits = 0
    for k in range(60):
        x = np.random.default_rng(100 + k).normal(0.5, 0.2, size=(12, 3))
        lo, hi = stats.stratified_bootstrap_ci(x, statistic=mean_stat, reps=400, seed=k)
        hits += lo <= 0.5 <= hi
    assert hits >= 50


def test_performance_profile_by_hand() -> None:
    scores = [[0.0, 0.5], [1.0, 0.5]]
    np.testing.assert_allclose(
        stats.performance_profile(scores, [-0.1, 0.0, 0.4, 0.5, 0.99, 1.0]),
        [1.0, 0.75, 0.75, 0.25, 0.25, 0.0],
    )


def _record(seed: float, final: float, series: list[tuple[int, float]] | None) -> dict:
    return {
        "seed": seed,
        "method": "m",
        "overall": {"success_rate": final},
        "tasks": [{"task": "a", "success_rate": final}],
        "time_series": None
        if series is None
        else {"steps_per_task": [s for s, _ in series], "success": [v for _, v in series]},
    }


def test_final_and_best_mean_over_training_by_hand() -> None:
    records = [
        _record(0, 0.4, [(10, 0.2), (20, 0.8), (30, 0.4)]),
        _record(1, 0.6, [(10, 0.4), (20, 0.6), (30, 0.6)]),
        _record(2, 0.5, [(10, 0.0), (20, 0.7), (30, 0.5), (40, 0.9)]),  # an extra point the others lack
    ]
    out = stats.final_and_best(records)
    assert out["final"]["label"] == "final"
    assert out["final"]["mean"] == pytest.approx(0.5)
    assert out["final"]["stderr"] == pytest.approx(0.1 / math.sqrt(3))
    best = out["best"]
    assert best["label"] == "best mean over training"
    assert best["steps_per_task"] == 20  # means over seeds: 0.2, 0.7, 0.5 on the shared points
    assert best["mean"] == pytest.approx(0.7)
    assert best["stderr"] == pytest.approx(sps.sem([0.8, 0.6, 0.7]))
    # best is the max of the MEAN curve, not the mean of each seed's max (0.8, 0.6, 0.9)
    assert best["mean"] < np.mean([0.8, 0.6, 0.9])
    assert stats.final_and_best([_record(0, 0.4, None), _record(1, 0.5, None)])["best"] is None


MT10_STEPS = [0, 10050, 20100, 30000, 40050, 50100, 60000, 70050]
"""Where a 150-step-episode trainer evaluating every 10,000 steps per task records."""


def test_best_over_training_at_the_papers_and_the_released_loops_cadence_by_hand() -> None:
    curves = [
        [0.0, 0.1, 0.3, 0.2, 0.9, 0.4, 0.5, 0.3],
        [0.1, 0.1, 0.2, 0.4, 0.7, 0.5, 0.5, 0.4],
    ]  # mean: 0.05 0.1 0.25 0.3 0.8 0.45 0.5 0.35
    records = [_record(i, c[-1], list(zip(MT10_STEPS, c))) for i, c in enumerate(curves)]
    out = stats.final_and_best(records)
    paper, released = out["best_every"][10_000], out["best_every"][30_000]
    assert (paper["steps_per_task"], paper["mean"]) == (40050, pytest.approx(0.8))
    assert paper["steps"] == MT10_STEPS and paper["values"] == [0.9, 0.7]
    # the released loop evaluates at 0, 30,000 and 60,000 only: its best is 0.5, at 60,000
    assert released["steps"] == [0, 30000, 60000]
    assert (released["steps_per_task"], released["mean"]) == (60000, pytest.approx(0.5))
    assert released["stderr"] == pytest.approx(sps.sem([0.5, 0.5]))
    assert out["best"]["mean"] == pytest.approx(0.8) and stats.few_seeds(paper)
    assert not stats.few_seeds({**paper, "n_seeds": stats.PAPER_SEEDS})
    # the same points as the paper's cadence: no third column
    assert stats.best_cadences([out]) == [10_000, 30_000]


def test_cadences_a_record_cannot_support_give_no_figure() -> None:
    toy = [_record(i, 0.5, [(s, 0.1 * i + s / 4000) for s in range(0, 2001, 100)]) for i in range(3)]
    out = stats.final_and_best(toy)
    assert out["best_every"] == {10_000: None, 30_000: None}  # one point (step 0) at either cadence
    assert out["best"]["steps_per_task"] == 2000 and stats.best_cadences([out]) == [None]
    coarse = [_record(0, 0.5, [(0, 0.1), (20_000, 0.4), (40_000, 0.3)])]
    assert stats.at_cadence([0, 20_000, 40_000], 10_000) == []  # no point in (10,000, 20,000)
    assert stats.final_and_best(coarse)["best_every"][10_000] is None
    fine = [_record(0, 0.5, [(s, 0.9 if s == 5_000 else 0.1) for s in range(0, 60_001, 5_000)])]
    out = stats.final_and_best(fine)
    assert out["best"]["mean"] == 0.9 and out["best_every"][10_000]["mean"] == pytest.approx(0.1)
    assert stats.best_cadences([out]) == [10_000, 30_000, None]
