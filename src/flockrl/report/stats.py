"""Seed statistics of the report: Student-t intervals over seeds, the table over seeds, the
probability-of-improvement table of two algorithms, and the windows training curves are
averaged over."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flockrl.stats import (
    format_interval,
    format_number,
    improvement_p_value,
    paired_sign_flip_p,
    probability_of_improvement,
    probability_of_improvement_ci,
)

# two-sided 95% Student-t quantiles t_{0.975, df} for df <= 30 (scipy is not a runtime dependency)
_T975 = (12.706205, 4.302653, 3.182446, 2.776445, 2.570582, 2.446912, 2.364624, 2.306004,
         2.262157, 2.228139, 2.200985, 2.178813, 2.160369, 2.144787, 2.131450, 2.119905,
         2.109816, 2.100922, 2.093024, 2.085963, 2.079614, 2.073873, 2.068658, 2.063899,
         2.059539, 2.055529, 2.051831, 2.048407, 2.045230, 2.042272)


def t975(df: int) -> float:
    """t_{0.975, df}: tabulated up to df = 30, Cornish-Fisher expansion beyond (error < 1e-4)."""
    if df < 1:
        return math.nan
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)

# ---------------------------------------------------------------------------------- helpers
def metric_range(key: str) -> tuple[float, float]:
    """The possible range of an evaluation metric: [0, 1] for fractions, [0, inf) for counts
    and distances, unbounded for rewards."""
    if key.endswith("_rate") or key.startswith("episodes_with"):
        return 0.0, 1.0
    if key.endswith(("_per_1000", "distance")):
        return 0.0, math.inf
    return -math.inf, math.inf


def _markdown(corner: str, rows: Sequence[str], cols: Sequence[str], cells: list[list[str]],
              transpose: bool = False) -> str:
    """A Markdown table of ``cells[i][j]`` (row ``rows[i]``, column ``cols[j]``), or of its
    transpose (``corner`` names the first column either way)."""
    if transpose:
        rows, cols, cells = cols, rows, [list(c) for c in zip(*cells, strict=True)]
    lines = [f"| {corner} | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    lines += [f"| {r} | " + " | ".join(c) + " |" for r, c in zip(rows, cells, strict=True)]
    return "\n".join(lines)


def seed_table(groups: dict[str, list[dict[str, Any]]], keys: Sequence[str],
               transpose: bool = False) -> str:
    """A Markdown table over seeds: one column per group, one row per metric of ``keys`` (with
    ``transpose``, one row per group and one column per metric).

    Args:
        groups: label -> the eval.json results of the group's runs (one per training seed).
        keys: the metrics (each result's ``[k]["mean"]`` is the run's evaluation mean).

    Cells: the mean over seeds of the runs' evaluation means [95% Student-t interval of that
    mean over seeds (:func:`seed_band`), cut to the metric's :func:`metric_range`]; a group of
    one seed gets no interval.
    """
    names = list(groups)
    def head(n: str) -> str:
        k = len(groups[n])
        return f"{n} ({k} seed{'s' if k != 1 else ''})"

    cells = []
    for k in keys:
        row = []
        for n in names:
            mean, lo, hi = seed_interval([e[k]["mean"] for e in groups[n]], k)
            row.append(format_number(mean) if len(groups[n]) < 2 else format_interval(mean, lo, hi))
        cells.append(row)
    return _markdown("group" if transpose else "metric", list(keys), [head(n) for n in names],
                     cells, transpose)


def higher_is_better(key: str) -> bool:
    """Whether a larger value of an evaluation metric is the better one: rewards, the return
    and the success and in-formation rates; not counts, distances or episodes with an event."""
    return key == "return" or key.startswith("reward_") or key in ("success_rate",
                                                                    "in_formation_rate")


BIAS_KEY = "critic_bias"
"""The one metric not read from an evaluation: the critics' bias, Q - Monte Carlo return, from
``bias.csv`` (:func:`~flockrl.report.runs.critic_bias`)."""

NEARER_ZERO = frozenset({BIAS_KEY})
"""Metrics whose better value is the one nearer zero: a critic's bias, either way."""


def _oriented(key: str, values: Sequence[float]) -> list[float]:
    """``values`` turned so that higher is better on ``key``."""
    if key in NEARER_ZERO:
        return [-abs(v) for v in values]
    return [v if higher_is_better(key) else -v for v in values]


def improvement_explained(what: str = "the algorithm") -> str:
    """How to read :func:`improvement_table` for groups that differ only in ``what`` (the
    report and ``flockrl compare`` print it above the table)."""
    return (
        f"Seed against seed, for groups that differ only in {what} (at any curriculum stage "
        "behind them too): the probability that a run of the first does better than a run of "
        "the second on the metric (higher rewards, return, success and in-formation rates; fewer "
        "events, a smaller distance, a critic bias nearer zero), over every pair of their "
        "training seeds, ties counting one half (rliable's probability of improvement, Agarwal "
        "et al. 2021) [95% bootstrap interval, each side's seeds resampled separately], and p: "
        "how often a split of the pooled seeds into two such groups, all splits equally likely, "
        "lies at least as far from 0.5 (the exact two-sided Mann-Whitney test). 0.5 is a tie. "
        "The bootstrap interval collapses to 0 or 1 where every pair of seeds agrees; p says how "
        "often that happens by chance: 2 seeds a side never give p below 0.33, 3 a side 0.1, "
        "4 a side 0.029.")


def seeded_pairs(pairs: Sequence[tuple[str, str]], groups: Mapping[str, Sequence[Any]],
                 min_seeds: int = 2) -> list[tuple[str, str]]:
    """The pairs of ``pairs`` whose two groups both have ``min_seeds`` or more evaluated runs
    in ``groups`` (label -> results): with one seed a side, seed against seed says nothing."""
    return [(a, b) for a, b in pairs
            if len(groups.get(a, ())) >= min_seeds and len(groups.get(b, ())) >= min_seeds]


def improvement_table(pairs: Sequence[tuple[str, str]], groups: dict[str, list[dict[str, Any]]],
                      keys: Sequence[str], n_boot: int = 2000, seed: int = 0,
                      transpose: bool = False) -> str:
    """A Markdown table of the probability of improvement over seeds: one column per pair
    ``(A, B)``, one row per metric of ``keys`` (with ``transpose``, one row per pair).

    Args:
        pairs: the groups to compare, ``A`` against ``B`` (e.g. :func:`~flockrl.report.groups.
            algorithm_pairs`).
        groups: label -> the eval.json results of the group's runs (one per training seed).
        keys: the metrics (each result's ``[k]["mean"]`` is the run's evaluation mean).

    Cells: P(a run of A does better than a run of B) over all pairs of their seeds, ties
    counting one half, "better" meaning higher or lower as :func:`higher_is_better` says,
    or nearer zero for :data:`NEARER_ZERO` metrics (a critic's bias)
    (:func:`flockrl.stats.probability_of_improvement`) [95% bootstrap interval, each side's
    seeds resampled separately], and the two-sided permutation p-value of that probability
    against 1/2 (:func:`flockrl.stats.improvement_p_value`).
    """
    cells = []
    for k in keys:
        row = []
        for a, b in pairs:
            x, y = (_oriented(k, [e[k]["mean"] for e in groups[g]]) for g in (a, b))
            lo, hi = probability_of_improvement_ci(x, y, n_boot=n_boot, seed=seed)
            row.append(f"{probability_of_improvement(x, y):.2f} [{lo:.2f}, {hi:.2f}], "
                       f"p = {improvement_p_value(x, y):.2g}")
        cells.append(row)
    return _markdown("pair" if transpose else "metric", list(keys),
                     [f"P({a} better than {b})" for a, b in pairs], cells, transpose)


def matched_seeds(pairs: Sequence[tuple[str, str]], by_seed: Mapping[str, Mapping[int, Any]],
                  min_seeds: int = 2) -> list[tuple[str, str]]:
    """The pairs of ``pairs`` whose two groups share ``min_seeds`` or more training seeds in
    ``by_seed`` (label -> training seed -> result)."""
    return [(a, b) for a, b in pairs
            if len(set(by_seed.get(a, {})) & set(by_seed.get(b, {}))) >= min_seeds]


def paired_explained() -> str:
    """How to read :func:`paired_table` (``flockrl compare --paired`` prints it above)."""
    return (
        "Paired by training seed, for the same groups: the mean over the seeds both groups ran "
        "of (first − second), in the metric's own units [95% Student-t interval over those "
        "seeds], and p: the exact two-sided sign-flip test of that mean against 0. Two runs of "
        "one seed share its seeded streams (the training worlds, the exploration noise), not "
        "their networks, so pairing takes out what a seed's draws do to both. The smallest p "
        "that n seeds can give is 2 / 2^n: 0.5 for 2, 0.25 for 3, 0.125 for 4, 0.0625 for 5.")


def paired_differences(a: str, b: str, by_seed: Mapping[str, Mapping[Any, dict[str, Any]]],
                       keys: Sequence[str]) -> tuple[list[Any], list[np.ndarray]]:
    """The training seeds groups ``a`` and ``b`` both ran (sorted) and, per metric of ``keys``,
    the differences ``a - b`` of their runs' evaluation means on those seeds, shape (seeds,)."""
    seeds = sorted(set(by_seed[a]) & set(by_seed[b]))
    return seeds, [np.array([by_seed[a][s][k]["mean"] - by_seed[b][s][k]["mean"] for s in seeds],
                            dtype=np.float64) for k in keys]


def per_seed_table(a: str, b: str, by_seed: Mapping[str, Mapping[Any, dict[str, Any]]],
                   keys: Sequence[str]) -> str:
    """A Markdown table of ``a - b`` seed by seed (:func:`paired_differences`): one row per
    training seed both groups ran, one column per metric, so the signs behind
    :func:`paired_table`'s sign-flip p can be read."""
    seeds, diffs = paired_differences(a, b, by_seed, keys)
    cells = [[format_number(float(d[i])) for d in diffs] for i in range(len(seeds))]
    return _markdown("seed", [str(s) for s in seeds], list(keys), cells)


def paired_table(pairs: Sequence[tuple[str, str]], by_seed: Mapping[str, Mapping[int, dict[str, Any]]],
                 keys: Sequence[str]) -> str:
    """A Markdown table, one row per pair ``(A, B)`` and one column per metric of ``keys``:
    the mean over the training seeds both groups ran of ``A - B`` (each run's evaluation mean)
    [95% Student-t interval over those seeds, cut to the differences the metric's range allows:
    within +-1 for a rate] and the two-sided sign-flip p-value of that mean
    (:func:`flockrl.stats.paired_sign_flip_p`), with the number of seeds paired.

    Args:
        pairs: the groups to compare (e.g. :func:`~flockrl.report.groups.pairs_by`).
        by_seed: label -> training seed -> the run's eval.json result.
        keys: the metrics (each result's ``[k]["mean"]``).
    """
    cells, rows = [], []
    for a, b in pairs:
        seeds, diffs = paired_differences(a, b, by_seed, keys)
        rows.append(f"{a} − {b} ({len(seeds)} seeds)")
        row = []
        for k, d in zip(keys, diffs, strict=True):
            mean = float(d.mean())
            half = t975(d.size - 1) * float(d.std(ddof=1)) / math.sqrt(d.size)
            lo, hi = metric_range(k)  # a difference of two values in [lo, hi]
            span = hi - lo
            row.append(f"{format_interval(mean, max(mean - half, -span), min(mean + half, span))}"
                       f", p = {paired_sign_flip_p(d):.2g}")
        cells.append(row)
    return _markdown("pair", rows, list(keys), cells)


def windowed(x: Sequence[float] | np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Means of ``x`` over consecutive, non-overlapping windows of ``window`` items.

    ``x[k]`` is taken to be episode ``k + 1``. Returns ``(centers, means)``: the mean episode
    number and the mean value (NaNs ignored; NaN where a window is all NaN) of every complete
    window. An incomplete last window is dropped, unless there is no complete one: then the
    single window holds all of ``x``. Empty ``x`` gives two empty arrays.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        return np.empty(0), np.empty(0)
    n = a.size // window
    if n == 0:
        blocks = a[None, :]
        idx = np.arange(1, a.size + 1, dtype=float)[None, :]
    else:
        blocks = a[: n * window].reshape(n, window)
        idx = np.arange(1, n * window + 1, dtype=float).reshape(n, window)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows
        means = np.nanmean(blocks, axis=1)
    return idx.mean(1), means


def seed_band(curves: Sequence[Sequence[float]] | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds and its 95% Student-t interval, point by point.

    Args:
        curves: (S, T) values of S seeds (equal lengths; NaN = missing).

    Returns:
        ``(mean, lo, hi)``, each (T,): mean +- t_{0.975, n-1} * sd / sqrt(n) with n the seeds
        that have a value there (sd with ddof=1); lo = hi = mean where n < 2.
    """
    c = np.asarray(curves, dtype=float)
    if c.ndim == 1:
        c = c[None, :]
    if c.ndim != 2:
        raise ValueError(f"curves must be (seeds, points), got shape {c.shape}")
    n = np.sum(~np.isnan(c), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(c, axis=0)
        sd = np.where(n >= 2, np.nanstd(c, axis=0, ddof=1) if c.shape[0] >= 2 else 0.0, 0.0)
    t = np.array([t975(int(k) - 1) if k >= 2 else 0.0 for k in n])
    half = np.where(n >= 2, t * sd / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, mean - half, mean + half



def seed_interval(values: Sequence[float] | np.ndarray, key: str) -> tuple[float, float, float]:
    """One metric over seeds: ``(mean, lo, hi)``, the mean of the seeds' values and its 95%
    Student-t interval (:func:`seed_band`) cut to the metric's :func:`metric_range`; lo = hi =
    mean for one seed.

    Student-t, not a bootstrap over seeds: with 2-5 seeds a percentile bootstrap of the mean
    covers far less than 95% (about 50% at 2 seeds, 80% at 3-5, for normal data), as its
    resamples never spread wider than the seeds themselves."""
    mean, lo, hi = seed_band(np.asarray(values, dtype=np.float64)[:, None])
    low, high = metric_range(key)
    return float(mean[0]), float(np.clip(lo[0], low, high)), float(np.clip(hi[0], low, high))


def training_window(n_episodes: int) -> int:
    """Episodes per averaging window: 1000, fewer for short runs (about 20 points at least)."""
    return min(1000, max(1, n_episodes // 20))


