"""Aggregate statistics for RL comparisons (Agarwal et al. 2021, "Deep RL at the Edge of the
Statistical Precipice", the protocol the paper uses): interquartile mean, stratified bootstrap
confidence intervals and the probability of improvement. Implemented with numpy only.

Scores are arrays of shape ``(num_runs, num_tasks)``: one row per seed, one column per game.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = [
    "iqm",
    "probability_of_improvement",
    "stratified_bootstrap_ci",
]


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all entries: the mean of the middle 50 % (25 % trimmed each side).

    Like ``scipy.stats.trim_mean(scores.ravel(), 0.25)``: ``floor(0.25 n)`` entries are cut
    from each end of the sorted values.
    """
    x = np.sort(np.asarray(scores, dtype=float).ravel())
    n = x.size
    if n == 0:
        raise ValueError("scores is empty")
    cut = int(0.25 * n)
    return float(x[cut : n - cut].mean())


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """``P(X > Y)``: for each task the probability that a run of X beats a run of Y (ties count
    one half; the Mann-Whitney U statistic over ``M N``), averaged over tasks.

    Args:
        x: ``(M, T)`` scores of algorithm X.
        y: ``(N, T)`` scores of algorithm Y on the same ``T`` tasks.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"need (runs, tasks) arrays with equal tasks, got {x.shape}, {y.shape}")
    per_task = []
    for t in range(x.shape[1]):
        diff = x[:, t, None] - y[None, :, t]
        per_task.append(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)
    return float(np.mean(per_task))


def _resample(scores: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    runs, tasks = scores.shape
    idx = rng.integers(0, runs, size=(runs, tasks))
    return np.take_along_axis(scores, idx, axis=0)


def stratified_bootstrap_ci(
    statistic: Callable[..., float],
    *score_sets: np.ndarray,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Point estimate and percentile confidence interval of ``statistic(*score_sets)``.

    Each bootstrap replicate resamples runs with replacement independently within each task
    (the strata) and within each score set, as rliable does.

    Returns:
        ``(estimate, low, high)``.
    """
    sets = [np.asarray(s, dtype=float) for s in score_sets]
    for s in sets:
        if s.ndim != 2:
            raise ValueError(f"scores must be (runs, tasks), got shape {s.shape}")
    rng = np.random.default_rng(seed)
    point = statistic(*sets)
    boots = np.array([statistic(*(_resample(s, rng) for s in sets)) for _ in range(reps)])
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(boots, [alpha, 1.0 - alpha])
    return float(point), float(low), float(high)
