"""Statistics across seeds and methods, in numpy only (scipy is used by the tests to check them).

- :func:`mean_stderr`: mean and standard error of the mean (sample standard deviation / sqrt(n)), the
  figure the CARE paper's tables report.
- :func:`iqm` and :func:`stratified_bootstrap_ci`: the interquartile mean of all (run, task) scores and
  its percentile confidence interval from a bootstrap that resamples runs independently within each task
  (Agarwal et al. 2021, "Deep RL at the Edge of the Statistical Precipice"; ``rliable``'s
  ``StratifiedBootstrap``).
- :func:`welch_ttest`: Welch's unequal-variance two-sided t-test (the paper's significance test).
- :func:`performance_profile`: the fraction of (run, task) scores above each threshold.
- :func:`final_and_best`: the "final" figure (mean over seeds of each seed's last evaluation) and the
  "best mean over training" (the maximum over evaluation points of the mean over seeds: the paper's
  reported number), always returned labelled, over every evaluation point and at each cadence of
  :data:`CADENCES` (:func:`best_over_training`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

SIGNIFICANCE_LEVEL = 0.05

PAPER_SEEDS = 10
"""Seeds behind every figure of the CARE paper's tables. A best over training taken over fewer seeds is
biased upward against the paper's: the maximum over evaluation points of a noisier mean is higher in
expectation."""
PAPER_CADENCE = 10_000
"""The paper's stated evaluation cadence: every 10,000 env steps per task."""
RELEASED_CADENCE = 30_000
"""The released code's effective cadence: its loop (facebookresearch/mtrl, ``mtrl/experiment/
multitask.py``, ``Experiment.run``) evaluates only at a step that starts an episode (``step %
max_episode_steps == 0``, 150 steps) and is a multiple of ``eval_freq`` (10,000): every lcm(150, 10,000)
= 30,000 steps per task."""
CADENCES = (PAPER_CADENCE, RELEASED_CADENCE)
"""The cadences every report gives the best over training at, besides every evaluation point."""
FEW_SEEDS = "†"
"""The mark beside a best over training taken over fewer than :data:`PAPER_SEEDS` seeds."""
FEW_SEEDS_NOTE = (
    f"{FEW_SEEDS} Best over training over fewer than {PAPER_SEEDS} seeds: biased upward against the CARE "
    f"paper's {PAPER_SEEDS}-seed figure (the maximum over evaluation points of a noisier mean is higher in "
    "expectation)."
)
"""What :data:`FEW_SEEDS` means, for the line under a table that has it."""
CADENCE_NAMES = {
    None: "every evaluation",
    PAPER_CADENCE: "every 10,000 steps (the paper's cadence)",
    RELEASED_CADENCE: "every 30,000 steps (the released loop's)",
}


def mean_stderr(values: ArrayLike) -> tuple[float, float]:
    """``(mean, standard error)``; the standard error uses ``ddof=1`` and is NaN for a single value."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0:
        raise ValueError("mean_stderr of no values")
    if x.size == 1:
        return float(x[0]), math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))


def iqm(scores: Any) -> float:
    """Interquartile mean: the mean of the middle 50% of all scores (``int(0.25 n)`` cut from each end,
    as ``scipy.stats.trim_mean(x, 0.25)`` does)."""
    x = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))
    if x.size == 0:
        raise ValueError("iqm of no values")
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


def _iqm_rows(samples: np.ndarray) -> np.ndarray:
    """:func:`iqm` of each row of a 2-d array."""
    x = np.sort(samples, axis=1)
    cut = int(0.25 * x.shape[1])
    return x[:, cut : x.shape[1] - cut].mean(axis=1)


def stratified_bootstrap(
    scores: Any,
    statistic: Callable[[np.ndarray], np.ndarray] | None = None,
    reps: int = 2000,
    seed: int = 0,
) -> np.ndarray:
    """``reps`` bootstrap replicates of ``statistic`` over a ``(runs, tasks)`` score matrix.

    Each replicate draws ``runs`` runs with replacement independently for every task (the stratified
    bootstrap). ``statistic`` maps an ``(reps, runs * tasks)`` array to ``(reps,)``; default: the IQM.
    """
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"scores must be a (runs, tasks) matrix, got shape {x.shape}")
    runs, tasks = x.shape
    rng = np.random.default_rng(seed)
    idx = rng.integers(runs, size=(reps, runs, tasks))
    samples = x[idx, np.arange(tasks)[None, None, :]].reshape(reps, runs * tasks)
    return (statistic or _iqm_rows)(samples)


def stratified_bootstrap_ci(
    scores: Any,
    statistic: Callable[[np.ndarray], np.ndarray] | None = None,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile confidence interval (default 95%) of ``statistic`` (default IQM), stratified bootstrap."""
    values = stratified_bootstrap(scores, statistic, reps, seed)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(values, [alpha, 1.0 - alpha])
    return float(low), float(high)


@dataclass(frozen=True)
class TTest:
    """Result of :func:`welch_ttest`."""

    statistic: float
    df: float
    pvalue: float

    def significant(self, level: float = SIGNIFICANCE_LEVEL) -> bool:
        return bool(self.pvalue < level)


def welch_ttest(a: Sequence[float], b: Sequence[float]) -> TTest:
    """Welch's two-sided t-test of equal means without assuming equal variances.

    ``t = (mean_a - mean_b) / sqrt(var_a / n_a + var_b / n_b)`` (sample variances), with the
    Welch-Satterthwaite degrees of freedom; ``p = 2 * P(T_df > |t|)``. Matches
    ``scipy.stats.ttest_ind(a, b, equal_var=False)``. Each sample needs two values. When both samples have
    zero variance the test is degenerate: equal means give ``p = 1``, different means ``p = 0``
    (``t = +-inf``), which is what a report needs (scipy gives NaN there).
    """
    x, y = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (a, b))
    if x.size < 2 or y.size < 2:
        raise ValueError(f"Welch's t-test needs at least 2 values per sample, got {x.size} and {y.size}")
    va, vb = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    diff = x.mean() - y.mean()
    if va + vb == 0.0:
        if diff == 0.0:
            return TTest(0.0, math.nan, 1.0)
        return TTest(math.copysign(math.inf, diff), math.nan, 0.0)
    t = diff / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (x.size - 1) + vb**2 / (y.size - 1))
    return TTest(float(t), float(df), float(student_t_two_sided_p(t, df)))


def student_t_two_sided_p(t: float, df: float) -> float:
    """``2 * P(T > |t|)`` for Student's t with ``df`` degrees of freedom: ``I_{df/(df+t^2)}(df/2, 1/2)``."""
    if math.isinf(t):
        return 0.0
    return float(min(1.0, _betainc(df / 2.0, 0.5, df / (df + t * t))))


def _betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta ``I_x(a, b)`` by its continued fraction (modified Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x > (a + 1.0) / (a + b + 2.0):  # the fraction converges fast on this side only
        return 1.0 - math.exp(log_front) * _beta_fraction(b, a, 1.0 - x) / b
    return math.exp(log_front) * _beta_fraction(a, b, x) / a


def _beta_fraction(a: float, b: float, x: float) -> float:
    tiny, eps = 1e-300, 1e-15
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        for num in (
            m * (b - m) * x / ((a + m2 - 1.0) * (a + m2)),
            -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1.0)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def performance_profile(scores: ArrayLike, taus: ArrayLike) -> np.ndarray:
    """Fraction of all (run, task) scores strictly above each threshold ``tau`` (Agarwal et al.'s score
    distribution)."""
    x = np.asarray(scores, dtype=np.float64).reshape(-1)
    return (x[None, :] > np.asarray(taus, dtype=np.float64)[:, None]).mean(axis=1)


def performance_profile_ci(
    scores: ArrayLike, taus: ArrayLike, reps: int = 1000, confidence: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise stratified-bootstrap confidence band of :func:`performance_profile`."""
    thresholds = np.asarray(taus, dtype=np.float64)
    values = stratified_bootstrap(
        scores, lambda s: (s[:, :, None] > thresholds[None, None, :]).mean(axis=1), reps, seed
    )
    alpha = (1.0 - confidence) / 2.0
    return np.quantile(values, alpha, axis=0), np.quantile(values, 1.0 - alpha, axis=0)


# -- across the records of one method -------------------------------------------------------------------


def score_matrix(records: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, list[str]]:
    """``(runs x tasks)`` final success rates of a method's records (one per seed), and the task order."""
    tasks = [t["task"] for t in records[0]["tasks"]]
    rows = []
    for rec in records:
        rates = {t["task"]: float(t["success_rate"]) for t in rec["tasks"]}
        if set(rates) != set(tasks):
            raise ValueError(
                f"records of method {rec.get('method')!r} cover different tasks: {sorted(rates)} vs "
                f"{sorted(tasks)}"
            )
        rows.append([rates[t] for t in tasks])
    return np.asarray(rows), tasks


def learning_curves(records: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray] | None:
    """``(steps, success[runs, points])`` on the evaluation points every record's time series shares, or
    None when a record has no time series (or they share no point)."""
    if not records or any(r.get("time_series") is None for r in records):
        return None
    series = [r["time_series"] for r in records]
    common = sorted(set.intersection(*(set(s["steps_per_task"]) for s in series)))
    if not common:
        return None
    rows = []
    for s in series:
        where = {step: i for i, step in enumerate(s["steps_per_task"])}
        rows.append([s["success"][where[step]] for step in common])
    return np.asarray(common), np.asarray(rows, dtype=np.float64)


def at_cadence(steps: Sequence[int], every: int) -> list[int]:
    """Indices of the evaluation points a run evaluated every ``every`` steps per task would have: for
    each multiple ``m`` of ``every`` up to the last point, the first point at or after ``m`` and before
    ``m + every`` (a trainer evaluates at the first episode boundary after each multiple: 10,050 for
    10,000 with 150-step episodes). Empty when some such interval holds no point (records made at a
    coarser cadence do not have that one)."""
    first: dict[int, int] = {}
    for i, step in enumerate(steps):
        first.setdefault(int(step) // every, i)
    if not first or sorted(first) != list(range(max(first) + 1)):
        return []
    return [first[m] for m in sorted(first)]


def best_over_training(
    records: Sequence[Mapping[str, Any]], every: int | None = None
) -> dict[str, Any] | None:
    """The maximum over evaluation points of the mean over seeds (the CARE paper's "best mean"), with the
    standard error over seeds there, the step it was reached, the seeds' values there and the points it
    was taken over (``steps``).

    ``every``: only the points at that cadence (:func:`at_cadence`); None: every point the records share.
    None when the records hold no shared time series, or (with ``every``) fewer than two points at that
    cadence: one point is no maximum over training."""
    curves = learning_curves(records)
    if curves is None:
        return None
    steps, success = curves
    if every is not None:
        keep = at_cadence(steps.tolist(), every)
        if len(keep) < 2:
            return None
        steps, success = steps[keep], success[:, keep]
    means = success.mean(axis=0)
    i = int(np.argmax(means))
    _, se = mean_stderr(success[:, i])
    return {
        "label": "best mean over training",
        "cadence": every,
        "mean": float(means[i]),
        "stderr": se,
        "steps_per_task": int(steps[i]),
        "n_seeds": len(records),
        "values": success[:, i].tolist(),
        "steps": steps.tolist(),
    }


def final_and_best(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The figures a method can be reported by, each labelled, over its records (one per seed).

    ``final``: mean +- standard error over seeds of each record's own (last) evaluation. ``best``: the
    best mean over training over every shared evaluation point; ``best_every``: ``{cadence: the same at
    that cadence}`` for each of :data:`CADENCES` (:func:`best_over_training`; None where the records do
    not support it).
    """
    finals = [float(r["overall"]["success_rate"]) for r in records]
    mean, se = mean_stderr(finals)
    return {
        "final": {"label": "final", "mean": mean, "stderr": se, "n_seeds": len(finals), "values": finals},
        "best": best_over_training(records),
        "best_every": {every: best_over_training(records, every) for every in CADENCES},
    }


def best_cadences(figures: Sequence[Mapping[str, Any]]) -> list[int | None]:
    """The best-over-training figures a table of rows with these :func:`final_and_best` figures shows, by
    cadence: each of :data:`CADENCES` that some row supports, after it every evaluation point (None)
    unless those are, in every row, the paper cadence's points."""
    shown: list[int | None] = [c for c in CADENCES if any(f["best_every"][c] for f in figures)]

    def points(f: Mapping[str, Any], every: int | None) -> list[int] | None:
        best = f["best"] if every is None else f["best_every"][every]
        return None if best is None else best["steps"]

    same = PAPER_CADENCE in shown and all(points(f, None) == points(f, PAPER_CADENCE) for f in figures)
    if any(f["best"] for f in figures) and not same:
        shown.append(None)
    return shown


def best_figure(figures: Mapping[str, Any], every: int | None) -> dict[str, Any] | None:
    """The best over training of :func:`final_and_best`'s ``figures`` at cadence ``every`` (None: every
    evaluation point)."""
    return figures["best"] if every is None else figures["best_every"][every]


def few_seeds(best: Mapping[str, Any] | None) -> bool:
    """Whether a best over training (:func:`best_over_training`) is over fewer seeds than the paper's."""
    return best is not None and best["n_seeds"] < PAPER_SEEDS
