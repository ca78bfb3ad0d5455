"""Aggregate statistics across training seeds, following rliable's recommendations
(Agarwal et al., 2021): the interquartile mean, stratified-bootstrap confidence intervals and
the probability of improvement of one algorithm over another."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np


def format_number(v: float) -> str:
    """Three significant digits, and whole numbers from 1000 on, never an exponent below 1e7:
    0.0871, 11, 469, 5288, -1320. The tables of evaluations, sweeps and reports use it. (From
    999.5 on, which three significant digits would round to ``1e+03``.)"""
    return f"{v:.0f}" if 999.5 <= abs(v) < 1e7 else f"{v:.3g}"


def format_interval(mean: float, lo: float, hi: float) -> str:
    """"mean [lo, hi]" with :func:`format_number`: the cells of every table of estimates."""
    return f"{format_number(mean)} [{format_number(lo)}, {format_number(hi)}]"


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


def improvement_p_value(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray,
                        max_exact: int = 200_000, n_perm: int = 100_000, seed: int = 0) -> float:
    """Two-sided permutation p-value of :func:`probability_of_improvement` against 1/2: the
    share of the ways to split the pooled runs into groups of ``len(x)`` and ``len(y)`` whose
    probability of improvement is at least as far from 1/2 as the observed one (the exact
    Mann-Whitney test, ties kept as they fall).

    Every split is enumerated while there are at most ``max_exact`` of them (up to 10 runs a
    side); beyond that ``n_perm`` random splits estimate it, counting the observed one. Four
    runs a side that separate completely give 2/70 = 0.029, three a side 2/20 = 0.1, two a
    side 2/6 = 0.33: with two seeds no outcome is significant. NaN when a side has no run.
    """
    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    m, n = a.size, b.size
    if m == 0 or n == 0:
        return math.nan
    # P(X > Y) + P(X = Y) / 2 = (rank sum of x - m (m + 1) / 2) / (m n), with midranks for ties
    _, inverse, counts = np.unique(np.concatenate([a, b]), return_inverse=True, return_counts=True)
    ranks = (np.cumsum(counts) - (counts - 1) / 2)[inverse]
    def distance(x_runs: np.ndarray) -> np.ndarray:  # (S, m) indices of x's runs -> (S,)
        return np.abs((ranks[x_runs].sum(1) - m * (m + 1) / 2) / (m * n) - 0.5)

    observed = distance(np.arange(m)[None, :])[0]
    if math.comb(m + n, m) <= max_exact:
        splits = np.array(list(itertools.combinations(range(m + n), m)), dtype=np.int64)
        extra = 0
    else:
        rng = np.random.default_rng(seed)
        splits = rng.permuted(np.tile(np.arange(m + n), (n_perm, 1)), axis=1)[:, :m]
        extra = 1  # the observed split counts among the random ones
    far = distance(splits) >= observed - 1e-12
    return float((far.sum() + extra) / (len(splits) + extra))


def paired_sign_flip_p(d: Sequence[float] | np.ndarray, max_exact: int = 20, n_flip: int = 100_000,
                       seed: int = 0) -> float:
    """Two-sided p-value of the mean of paired differences ``d`` against 0: the share of the
    ``2**n`` ways to flip the differences' signs whose mean is at least as far from 0 as the
    observed one (a permutation test that assumes only that, with no effect, each difference
    is as likely negative as positive; no normality, unlike the paired t-test).

    Exact up to ``max_exact`` pairs; beyond, ``n_flip`` random flips estimate it, counting the
    observed one. Its smallest value is ``2 / 2**n``: 0.5 for two pairs, 0.25 for three, 0.125
    for four, 0.0625 for five, whatever the differences. NaN without a pair.
    """
    a = np.asarray(d, dtype=np.float64).ravel()
    n = a.size
    if n == 0:
        return math.nan
    observed = abs(a.mean())
    if n <= max_exact:
        signs = 1 - 2 * ((np.arange(2**n)[:, None] >> np.arange(n)) & 1)  # (2**n, n) of +-1
        extra = 0
    else:
        signs = np.random.default_rng(seed).choice([-1, 1], size=(n_flip, n))
        extra = 1
    far = np.abs((signs * a).mean(1)) >= observed - 1e-12 * max(1.0, observed)
    return float((far.sum() + extra) / (len(signs) + extra))

