"""Aggregate statistics across training seeds, following rliable's recommendations
(Agarwal et al., 2021): the interquartile mean and stratified-bootstrap confidence intervals."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np


def iqm(x: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the values (25% trimmed each side).

    Fractional trimming as in rliable's ``scipy.stats.trim_mean(x, 0.25)``: whole values are
    dropped at each end, so it equals the median for 3 values and the mean of the middle two of 4.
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
