"""Interval estimates over seeds for RL comparisons (Agarwal et al., 2021, "Deep RL at the
edge of the statistical precipice"): the interquartile mean (IQM), stratified-bootstrap
confidence intervals, and the probability of improvement.

Scores are arrays ``[runs]`` (one task) or ``[runs, tasks]``; the stratified bootstrap
resamples runs independently within each task, as ``rliable`` does. ``scipy.stats`` gives
the trimmed mean and the Mann-Whitney statistic.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from scipy import stats

Aggregate = Callable[[np.ndarray], float]


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean over all runs and tasks (mean of the middle 50 %).

    Examples:
        >>> iqm(np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]))
        0.35
    """
    return float(stats.trim_mean(np.asarray(scores, dtype=float).reshape(-1), 0.25))


def _as_2d(scores: np.ndarray) -> np.ndarray:
    a = np.asarray(scores, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] == 0:
        raise ValueError(f"scores must be [runs] or [runs, tasks] with at least one run, got shape {a.shape}.")
    return a


def stratified_bootstrap_ci(
    scores: np.ndarray,
    aggregate: Aggregate = iqm,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(point, low, high)``: ``aggregate(scores)`` and its percentile interval from
    ``reps`` stratified bootstrap resamples (runs resampled within each task).

    Examples:
        >>> point, low, high = stratified_bootstrap_ci(np.array([0.2, 0.4, 0.6, 0.8]), np.mean)
        >>> round(point, 2), low < point < high
        (0.5, True)
    """
    a = _as_2d(scores)
    n, tasks = a.shape
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(reps, n, tasks))
    resampled = np.take_along_axis(a[None].repeat(reps, 0), idx, axis=1)
    values = np.array([aggregate(r) for r in resampled])
    alpha = (1 - confidence) / 2
    low, high = np.quantile(values, [alpha, 1 - alpha])
    return float(aggregate(a)), float(low), float(high)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """``P(X > Y)`` for a run of X and a run of Y drawn at random (ties count one half),
    averaged over tasks: the normalised Mann-Whitney U statistic.

    Examples:
        >>> probability_of_improvement(np.array([0.9, 0.8]), np.array([0.1, 0.85]))
        0.75
    """
    a, b = _as_2d(x), _as_2d(y)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"x and y need the same tasks, got {a.shape[1]} and {b.shape[1]} columns.")
    per_task = [
        stats.mannwhitneyu(a[:, k], b[:, k], alternative="two-sided").statistic / (len(a) * len(b))
        for k in range(a.shape[1])
    ]
    return float(np.mean(per_task))


def probability_of_improvement_ci(
    x: np.ndarray, y: np.ndarray, *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """``P(X > Y)`` with a stratified bootstrap interval (X and Y resampled independently)."""
    a, b = _as_2d(x), _as_2d(y)
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(reps):
        ra = np.take_along_axis(a, rng.integers(0, len(a), size=a.shape), axis=0)
        rb = np.take_along_axis(b, rng.integers(0, len(b), size=b.shape), axis=0)
        values.append(probability_of_improvement(ra, rb))
    alpha = (1 - confidence) / 2
    low, high = np.quantile(values, [alpha, 1 - alpha])
    return probability_of_improvement(a, b), float(low), float(high)


def interval_table(
    scores: Mapping[str, np.ndarray], *, aggregate: Aggregate = iqm, reps: int = 2000, seed: int = 0
) -> list[dict[str, float | str | int]]:
    """One row per method: ``method``, ``runs``, ``point``, ``low``, ``high`` (see
    :func:`stratified_bootstrap_ci`), in the order of ``scores``.

    Examples:
        >>> rows = interval_table({"her": np.array([0.5, 0.6, 0.7]), "hcg": np.array([0.1, 0.2, 0.3])},
        ...                       aggregate=np.mean)
        >>> [(r["method"], r["runs"], round(r["point"], 2)) for r in rows]
        [('her', 3, 0.6), ('hcg', 3, 0.2)]
    """
    rows = []
    for method, s in scores.items():
        point, low, high = stratified_bootstrap_ci(s, aggregate, reps=reps, seed=seed)
        rows.append({"method": method, "runs": int(_as_2d(s).shape[0]), "point": point, "low": low, "high": high})
    return rows
