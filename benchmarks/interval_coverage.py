"""How often an interval over a few training seeds holds the true mean: the percentile
bootstrap over seeds (what sweep summaries gave before 2026-12-22) against the Student-t
interval flockrl gives now (``flockrl.report.stats.seed_interval``), on draws from N(0, 1).

    python benchmarks/interval_coverage.py [--seeds 2 3 4 5 10] [--draws 2000] [--resamples 2000]

Prints one line per seed count and, with ``--json``, one JSON object {seeds: {bootstrap, t}}.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from flockrl.report.stats import seed_interval


def coverage(n: int, draws: int, resamples: int, seed: int = 1) -> dict[str, float]:
    """Fractions of ``draws`` samples of ``n`` seeds whose 95% interval holds 0."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(draws, n))
    idx = rng.integers(0, n, (draws, resamples, n))
    means = np.take_along_axis(np.repeat(x[:, None, :], resamples, 1), idx, 2).mean(2)
    lo, hi = np.quantile(means, [0.025, 0.975], axis=1)
    t = [lo_ <= 0.0 <= hi_ for _, lo_, hi_ in (seed_interval(row, "return") for row in x)]
    return {"bootstrap": float(np.mean((lo <= 0) & (hi >= 0))), "t": float(np.mean(t))}


def main(argv: list[str] | None = None) -> dict[int, dict[str, float]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[2, 3, 4, 5, 10])
    p.add_argument("--draws", type=int, default=2000)
    p.add_argument("--resamples", type=int, default=2000)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    res = {n: coverage(n, a.draws, a.resamples) for n in a.seeds}
    for n, r in res.items():
        print(f"{n} seeds: percentile bootstrap {r['bootstrap']:.1%}, Student-t {r['t']:.1%}")
    if a.json:
        print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
