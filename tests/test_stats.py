"""flockrl.stats' probability of improvement and its permutation p-value against brute-force
counts over pairs of runs and over every split of the pooled runs."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from flockrl.stats import (
    improvement_p_value,
    probability_of_improvement,
    probability_of_improvement_ci,
)


def _pairs_oracle(x: list[float], y: list[float]) -> float:
    """P(X > Y) by counting every pair of runs one by one, ties counting one half."""
    score = {True: 1.0, False: 0.0}
    total = sum(score[a > b] + 0.5 * (a == b) for a, b in itertools.product(x, y))
    return total / (len(x) * len(y))


def test_probability_of_improvement_hand_computed() -> None:
    assert probability_of_improvement([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert probability_of_improvement([1.0, 2.0], [3.0, 4.0]) == 0.0
    assert probability_of_improvement([2.0, 2.0], [2.0]) == 0.5  # all ties
    # 1 beats neither of (2, 4), 3 beats 2, 5 beats both: (0 + 1 + 2) / 6
    assert probability_of_improvement([1.0, 3.0, 5.0], [2.0, 4.0]) == pytest.approx(0.5)
    # 2 beats 1 and ties 2, 3 beats both: (1 + 0.5 + 1 + 1) / 4
    assert probability_of_improvement([2.0, 3.0], [1.0, 2.0]) == pytest.approx(0.875)
    assert math.isnan(probability_of_improvement([], [1.0]))


def test_probability_of_improvement_matches_pair_counting() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        m, n = rng.integers(1, 7, 2)
        x = rng.integers(0, 4, m).astype(float).tolist()  # small integers: many ties
        y = rng.integers(0, 4, n).astype(float).tolist()
        assert probability_of_improvement(x, y) == pytest.approx(_pairs_oracle(x, y))
        # swapping the sides gives the complement
        assert probability_of_improvement(y, x) == pytest.approx(1.0 - _pairs_oracle(x, y))


def test_probability_of_improvement_interval() -> None:
    # every run of x beats every run of y: every resample says so too
    assert probability_of_improvement_ci([5.0, 6.0, 7.0], [1.0, 2.0, 3.0]) == (1.0, 1.0)
    # overlapping seeds: the interval holds the estimate and stays in [0, 1]
    x, y = [1.0, 3.0, 5.0], [2.0, 4.0, 0.0]
    lo, hi = probability_of_improvement_ci(x, y, n_boot=4000)
    p = probability_of_improvement(x, y)
    assert 0.0 <= lo < p < hi <= 1.0
    # the same seed gives the same interval; another seed may not
    assert probability_of_improvement_ci(x, y, seed=3) == probability_of_improvement_ci(x, y, seed=3)
    # resampling each side separately: with one run a side there is nothing to resample
    assert probability_of_improvement_ci([2.0], [1.0]) == (1.0, 1.0)
    assert all(math.isnan(v) for v in probability_of_improvement_ci([1.0], []))


def test_bootstrap_resamples_each_side_separately() -> None:
    """Oracle for the interval: the same resampling written as a loop, one draw at a time."""
    x, y = [0.0, 1.0, 2.0, 3.0], [1.5, 0.5]
    n_boot = 300
    rng = np.random.default_rng(7)
    ix = rng.integers(0, len(x), (n_boot, len(x)))
    iy = rng.integers(0, len(y), (n_boot, len(y)))
    stats = [_pairs_oracle([x[i] for i in ix[b]], [y[j] for j in iy[b]]) for b in range(n_boot)]
    want = tuple(float(v) for v in np.quantile(stats, [0.025, 0.975]))
    assert probability_of_improvement_ci(x, y, n_boot=n_boot, seed=7) == pytest.approx(want)


def _p_value_oracle(x: list[float], y: list[float]) -> float:
    """Every split of the pooled runs into len(x) and len(y), one by one, scored by pair counting."""
    pooled, m = x + y, len(x)
    observed = abs(_pairs_oracle(x, y) - 0.5)
    far = total = 0
    for chosen in itertools.combinations(range(len(pooled)), m):
        xs = [pooled[i] for i in chosen]
        ys = [pooled[i] for i in range(len(pooled)) if i not in chosen]
        far += abs(_pairs_oracle(xs, ys) - 0.5) >= observed - 1e-12
        total += 1
    return far / total


def test_p_value_hand_computed() -> None:
    # a complete separation: 2 of the C(8, 4) = 70 splits (this one and its mirror)
    assert improvement_p_value([5.0, 6.0, 7.0, 8.0], [1.0, 2.0, 3.0, 4.0]) == pytest.approx(2 / 70)
    assert improvement_p_value([3.0, 4.0, 5.0], [0.0, 1.0, 2.0]) == pytest.approx(2 / 20)
    assert improvement_p_value([2.0, 3.0], [0.0, 1.0]) == pytest.approx(2 / 6)
    assert improvement_p_value([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 1.0
    assert math.isnan(improvement_p_value([1.0], []))


def test_p_value_matches_every_split_with_ties() -> None:
    rng = np.random.default_rng(1)
    for _ in range(30):
        m, n = rng.integers(1, 6, 2)
        x = rng.integers(0, 4, m).astype(float).tolist()
        y = rng.integers(0, 4, n).astype(float).tolist()
        assert improvement_p_value(x, y) == pytest.approx(_p_value_oracle(x, y))


def test_p_value_matches_scipy_and_its_monte_carlo_estimate() -> None:
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(2)
    for m, n in ((3, 4), (6, 5), (8, 8)):
        x, y = rng.normal(size=m), rng.normal(size=n) + 1.0  # no ties: scipy's exact test
        assert improvement_p_value(x, y) == pytest.approx(
            stats.mannwhitneyu(x, y, method="exact").pvalue)
    # past max_exact, random splits estimate the same p-value
    x, y = rng.normal(size=8), rng.normal(size=8) + 0.8
    exact = improvement_p_value(x, y)
    estimate = improvement_p_value(x, y, max_exact=100, n_perm=40_000)
    assert estimate == pytest.approx(exact, abs=0.01)
    assert improvement_p_value(x, y, max_exact=100, seed=5) == improvement_p_value(
        x, y, max_exact=100, seed=5)


def test_format_number_has_no_exponent_in_a_table_range() -> None:
    from flockrl.stats import format_number

    assert [format_number(v) for v in (0.0871, 11.0, 469.2, -999.4, 5288.4, -1320.0, 0.0)] == [
        "0.0871", "11", "469", "-999", "5288", "-1320", "0"]
    assert format_number(1.5e8) == "1.5e+08" and format_number(2.5e-5) == "2.5e-05"
    # just under 1000 rounds up to a whole 1000, never to 1e+03
    assert [format_number(v) for v in (999.4, 999.5, 999.96, -999.7)] == ["999", "1000", "1000", "-1000"]
    from flockrl.stats import format_interval

    assert format_interval(5288.4, 0.0871, -1320.0) == "5288 [0.0871, -1320]"
