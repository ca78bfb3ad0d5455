"""Aggregate statistics across training seeds, following rliable's recommendations
(Agarwal et al., 2021): the interquartile mean, stratified-bootstrap confidence intervals and
the probability of improvement of one algorithm over another."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np


def iqm(x: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the values (25% trimmed each side).

    Trimming as rliable's ``scipy.stats.trim_mean(x, 0.25)`` does: ``int(0.25 * n)`` whole values
    are dropped at each end, so fewer than 4 values are not trimmed at all (the plain mean) and
    4 give the mean of the middle two.
    """
    a = np.sort(np.asarray(x, dtype=np.float64).ravel())
    if a.size == 0:
        return math.nan
    cut = int(0.25 * a.size)
    return float(a[cut:a.size - cut].mean())


def stratified_bootstrap_ci(scores: Mapping[str, Sequence[float] | np.ndarray], statistic: Callable[[np.ndarray], float],
                            n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile interval of ``statistic`` over the pooled scores, resampling runs with
    replacement *within* each stratum (task) so every task keeps its number of runs.

    Args:
        scores: task name -> scores of the independent runs (seeds) on that task.
        statistic: pooled scores (1-D) -> a number, e.g. ``np.mean`` or :func:`iqm`.
    """
    rng = np.random.default_rng(seed)
    strata = [np.asarray(v, dtype=np.float64) for v in scores.values() if len(v)]
    if not strata:
        return math.nan, math.nan
    stats = np.empty(n_boot)
    for b in range(n_boot):
        pooled = np.concatenate([s[rng.integers(0, s.size, s.size)] for s in strata])
        stats[b] = statistic(pooled)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def probability_of_improvement(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """P(X > Y): the chance that a run drawn from ``x`` scores higher than one drawn from ``y``,
    ties counting one half (the Mann-Whitney U statistic over ``len(x) * len(y)``, rliable's
    "probability of improvement" on one task). NaN when either side has no run.

    Args:
        x, y: one score per independent run (training seed) of each algorithm.
    """
    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    if a.size == 0 or b.size == 0:
        return math.nan
    return float(_poi(a[None, :], b[None, :])[0])


def _poi(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a (R, m)``, ``b (R, n)`` -> ``(R,)``: P(X > Y) of each row pair, ties counting 1/2."""
    d = a[:, :, None] - b[:, None, :]  # (R, m, n)
    return ((d > 0).mean((1, 2)) + 0.5 * (d == 0).mean((1, 2)))


def probability_of_improvement_ci(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray,
                                  n_boot: int = 2000, level: float = 0.95, seed: int = 0
                                  ) -> tuple[float, float]:
    """Percentile interval of :func:`probability_of_improvement`, resampling the runs of ``x``
    and of ``y`` with replacement, each side separately (a bootstrap stratified by algorithm).

    With two or three seeds a side the interval says little: it is wide where the seeds
    disagree, and it collapses to the point 0 or 1 where every pair of seeds agrees, which with
    2 seeds a side happens by chance in 1 of 3 cases when the algorithms are alike.
    """
    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    if a.size == 0 or b.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    stats = _poi(a[rng.integers(0, a.size, (n_boot, a.size))],
                 b[rng.integers(0, b.size, (n_boot, b.size))])
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)
