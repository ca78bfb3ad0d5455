"""flockrl compare's tables against scipy: the Student-t intervals over seeds (cut to each
metric's range), and the probability of improvement and its Mann-Whitney p-value with ties,
the metric oriented as the metric says (higher, lower, nearer zero is better)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from flockrl.report.compare import compare_runs
from flockrl.report.stats import seed_band

stats = pytest.importorskip("scipy.stats")


def _t_interval(values: np.ndarray) -> tuple[float, float, float]:
    """scipy's 95% Student-t interval of the mean of ``values``: (mean, lo, hi)."""
    m = float(np.mean(values))
    lo, hi = stats.t.interval(0.95, values.size - 1, loc=m, scale=stats.sem(values))
    return m, float(lo), float(hi)


def test_seed_band_matches_scipy_with_a_seed_count_per_point() -> None:
    """Each point's interval over the seeds that have a value there (NaN: missing), with
    t_{0.975, n - 1} for its own n: 2, 3, 7, 30 and 31 seeds (either side of the tabulated
    quantiles), and 40."""
    rng = np.random.default_rng(3)
    counts = [2, 3, 7, 30, 31, 40]
    curves = rng.normal(5.0, 2.0, (40, len(counts)))
    for j, n in enumerate(counts):
        curves[rng.permutation(40)[: 40 - n], j] = np.nan  # missing seeds, not the last ones
    mean, lo, hi = seed_band(curves)
    for j, n in enumerate(counts):
        col = curves[:, j][~np.isnan(curves[:, j])]
        assert col.size == n
        m, want_lo, want_hi = _t_interval(col)
        # the tabulated quantiles have 3 decimals: 2.5e-4 of the half-width at most; one
        # degree of freedom more or less moves it 8e-4 (39 vs 38) to 35% (2 vs 3)
        assert mean[j] == pytest.approx(m, rel=1e-12), n
        assert hi[j] - mean[j] == pytest.approx(want_hi - m, rel=5e-4), n
        assert mean[j] - lo[j] == pytest.approx(m - want_lo, rel=5e-4), n


# seeds' evaluation means: MATD3 3 seeds, MADDPG 4, with ties across the groups
VALUES = {
    "success_rate": {"matd3": [0.9, 0.99, 1.0], "maddpg": [0.0, 0.02, 0.1, 0.9]},
    "collisions_per_1000": {"matd3": [0.0, 0.0, 50.0], "maddpg": [10.0, 50.0, 50.0, 20.0]},
    "final_slot_distance": {"matd3": [0.1, 0.2, 0.9], "maddpg": [0.3, 0.05, 0.6, 0.2]},
    "return": {"matd3": [-100.0, -200.0, -150.0], "maddpg": [-300.0, -120.0, -200.0, -400.0]},
    "critic_bias": {"matd3": [-1.0, 2.0, 0.5], "maddpg": [1.0, -3.0, -0.5, 4.0]},
}
KEYS = list(VALUES)
RANGE = {"success_rate": (0.0, 1.0), "collisions_per_1000": (0.0, math.inf),
         "final_slot_distance": (0.0, math.inf), "return": (-math.inf, math.inf),
         "critic_bias": (-math.inf, math.inf)}


def _runs(root: Path) -> list[Path]:
    """Run folders with config.yaml, eval.json and bias.csv (one measurement: the run's bias)."""
    from flockrl.evaluate import EVAL_KEYS

    runs = []
    for algo in ("matd3", "maddpg"):
        for seed in range(len(VALUES["return"][algo])):
            run = root / f"{algo}-s{seed}"
            run.mkdir(parents=True)
            (run / "config.yaml").write_text(yaml.safe_dump({"train": {"algo": algo, "seed": seed},
                                                             "env": {}}))
            ev = {k: {"mean": VALUES[k][algo][seed] if k in VALUES else 0.0, "ci95": [0, 0]}
                  for k in EVAL_KEYS}
            (run / "eval.json").write_text(json.dumps({**ev, "episodes": 100, "seed": 10_000}))
            (run / "bias.csv").write_text(f"episode,bias_0\n8,{VALUES['critic_bias'][algo][seed]}\n")
            runs.append(run)
    return runs


def _cells(text: str, first: str) -> list[str]:
    """The cells after the first of the table row that starts with ``| first |``."""
    rows = [line for line in text.splitlines() if line.startswith(f"| {first} |")]
    assert len(rows) == 1, (first, text)
    return [c.strip() for c in rows[0].strip("|").split("|")[1:]]


def _numbers(cell: str) -> list[float]:
    return [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?(?:e[-+]\d+)?", cell)]


def test_compare_seed_table_is_scipys_t_interval_cut_to_the_metric_range(tmp_path: Path) -> None:
    text = compare_runs(_runs(tmp_path), KEYS)
    assert "| group | " + " | ".join(KEYS) + " |" in text
    for algo, label in (("matd3", "MATD3 (3 seeds)"), ("maddpg", "MADDPG (4 seeds)")):
        for k, cell in zip(KEYS, _cells(text, label), strict=True):
            m, lo, hi = _t_interval(np.array(VALUES[k][algo]))
            low, high = RANGE[k]
            want = [m, min(max(lo, low), high), min(max(hi, low), high)]
            # the cells have 3 significant digits
            assert _numbers(cell) == pytest.approx(want, rel=6e-3, abs=1e-12), (label, k, cell, want)
    # the cuts this data makes: MATD3's success rate above 1, collisions below 0
    assert _cells(text, "MATD3 (3 seeds)")[0].endswith(", 1]")
    assert _cells(text, "MATD3 (3 seeds)")[1].startswith("16.7 [0, ")


def test_compare_probability_of_improvement_and_p_value_match_scipy(tmp_path: Path) -> None:
    """P(a MATD3 seed does better than a MADDPG seed), ties one half, is scipy's Mann-Whitney
    U over m n with each metric turned so that higher is better: the success rate and the
    return as they are, collisions and the distance negated, the critic bias as -|bias|; the
    p-value is scipy's exact permutation test of |P - 1/2| over every split of the 7 seeds."""
    text = compare_runs(_runs(tmp_path), KEYS)
    turn = {"success_rate": lambda v: v, "return": lambda v: v,
            "collisions_per_1000": lambda v: -v, "final_slot_distance": lambda v: -v,
            "critic_bias": lambda v: -np.abs(v)}
    cells = _cells(text, "P(MATD3 better than MADDPG)")
    for k, cell in zip(KEYS, cells, strict=True):
        a, b = (turn[k](np.array(VALUES[k][algo])) for algo in ("matd3", "maddpg"))
        poi = stats.mannwhitneyu(a, b).statistic / (a.size * b.size)
        p = stats.permutation_test(
            (a, b), lambda x, y: abs(stats.mannwhitneyu(x, y).statistic / (x.size * y.size) - 0.5),
            permutation_type="independent", n_resamples=np.inf, alternative="greater",
            vectorized=False).pvalue
        head, tail = cell.split(", p = ")
        assert head.startswith(f"{poi:.2f} ["), (k, cell, poi)
        assert tail == f"{p:.2g}", (k, cell, p)
        lo, hi = _numbers(head)[1:]
        assert 0.0 <= lo <= round(poi, 2) <= hi <= 1.0, (k, cell)
    # by hand, the critic bias: MATD3's |bias| 1, 2, 0.5 against 1, 3, 0.5, 4 wins
    # 2.5 + 2 + 3.5 of the 12 pairs (two ties); nearer zero is not lower, nor higher (6 of 12)
    assert cells[KEYS.index("critic_bias")].startswith("0.67 [")
    # and the return: -100 beats all four, -150 three, -200 two and ties one: 9.5 of 12
    assert cells[KEYS.index("return")].startswith("0.79 [")


def test_compare_paired_is_the_mean_difference_over_shared_seeds_with_scipys_tests(tmp_path: Path) -> None:
    """--paired: over the seeds both groups ran (0-2; MADDPG's seed 3 has no partner), the mean
    of MATD3 - MADDPG in the metric's units, scipy's t-interval of it (a rate's cut to +-1) and
    scipy's exact sign-flip permutation test of the mean; without the flag, no such table."""
    from flockrl.stats import paired_sign_flip_p

    runs = _runs(tmp_path)
    assert "Paired by training seed" not in compare_runs(runs, KEYS)
    text = compare_runs(runs, KEYS, paired=True)
    assert "Paired by training seed" in text
    cells = _cells(text, "MATD3 − MADDPG (3 seeds)")
    for k, cell in zip(KEYS, cells, strict=True):
        d = np.array(VALUES[k]["matd3"][:3]) - np.array(VALUES[k]["maddpg"][:3])
        m, lo, hi = _t_interval(d)
        span = RANGE[k][1] - RANGE[k][0]
        want = [m, max(lo, -span), min(hi, span)]
        head, tail = cell.split(", p = ")
        assert _numbers(head) == pytest.approx(want, rel=6e-3, abs=1e-12), (k, cell, want)
        p = stats.permutation_test((d,), lambda x: abs(np.mean(x)), permutation_type="samples",
                                   n_resamples=np.inf, alternative="greater").pvalue
        assert tail == f"{p:.2g}", (k, cell, p)
    # the success rates differ by 0.9, 0.97, 0.9: the interval is cut at 1, p = 2/8
    assert cells[0].endswith("1], p = 0.25")
    # and seed by seed, the differences themselves, three significant digits
    per_seed = text.split("Seed by seed, MATD3 − MADDPG:")[1]
    for seed in range(3):
        want = [VALUES[k]["matd3"][seed] - VALUES[k]["maddpg"][seed] for k in KEYS]
        assert _numbers(" ".join(_cells(per_seed, str(seed)))) == pytest.approx(want, rel=5e-3), seed
    assert "| 3 |" not in per_seed  # MADDPG's seed 3 has no partner
    # the test alone: 4 differences of one sign give its smallest value, 2/16; zeros flip to
    # themselves; random flips beyond max_exact estimate it
    assert paired_sign_flip_p([1.0, 2.0, 0.5, 3.0]) == 0.125
    assert paired_sign_flip_p([0.0, 0.0]) == 1.0 and math.isnan(paired_sign_flip_p([]))
    rng = np.random.default_rng(0)
    d = rng.normal(0.3, 1.0, 12)
    assert paired_sign_flip_p(d, max_exact=5, n_flip=200_000) == pytest.approx(paired_sign_flip_p(d), abs=0.005)


def test_compare_paired_says_when_no_groups_share_seeds(tmp_path: Path) -> None:
    runs = _runs(tmp_path)
    maddpg = [r for r in runs if r.name.startswith("maddpg")]
    for i, run in enumerate(maddpg):  # MADDPG on seeds 10-13, MATD3 on 0-2
        cfg = yaml.safe_load((run / "config.yaml").read_text())
        cfg["train"]["seed"] = 10 + i
        (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    text = compare_runs(runs, ["return"], paired=True)
    assert "no two groups compared above share two training seeds" in text


def test_compare_paired_leaves_out_and_names_a_seed_run_twice_in_a_group(tmp_path: Path) -> None:
    """Two runs of one training seed in a group (MADDPG's seed-3 run relabelled seed 0): the
    pairing cannot choose between them, so that seed leaves it (seeds 1-2 are paired), both
    runs are named, and the unpaired tables still count all four runs."""
    runs = _runs(tmp_path)
    cfg = yaml.safe_load((tmp_path / "maddpg-s3" / "config.yaml").read_text())
    cfg["train"]["seed"] = 0
    (tmp_path / "maddpg-s3" / "config.yaml").write_text(yaml.safe_dump(cfg))
    text = compare_runs(runs, ["return"], paired=True)
    (cell,) = _cells(text, "MATD3 − MADDPG (2 seeds)")
    d = np.array(VALUES["return"]["matd3"][1:3]) - np.array(VALUES["return"]["maddpg"][1:3])
    assert _numbers(cell.split(", p = ")[0])[0] == pytest.approx(d.mean(), rel=6e-3)
    named = [line for line in text.splitlines() if line.startswith("Left out of the paired")]
    assert named == [(f"Left out of the paired tables, MADDPG's seed 0: its runs "
                     f"`{tmp_path / 'maddpg-s0'}`, `{tmp_path / 'maddpg-s3'}` share that training seed")]
    assert "MADDPG (4 seeds)" in text


def test_an_evaluation_older_than_its_checkpoint_is_left_out_and_named(tmp_path: Path) -> None:
    """compare evaluates nothing, so a run trained (or validated) further since its eval.json
    (eval_best.json) is named and left out of the tables, not counted as it stood."""
    import os

    runs = _runs(tmp_path)
    run = runs[0]
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "final.pt").write_bytes(b"")
    t = (run / "eval.json").stat().st_mtime
    os.utime(run / "checkpoints" / "final.pt", (t + 60, t + 60))
    text = compare_runs(runs, ["return"])
    assert "MATD3 (2 seeds)" in text and "MADDPG (4 seeds)" in text
    assert f"Left out, their eval.json older than the checkpoint it evaluates (trained further " \
           f"since): `{run}`" in text
    os.utime(run / "checkpoints" / "final.pt", (t - 60, t - 60))  # evaluated after: counted
    assert "MATD3 (3 seeds)" in compare_runs(runs, ["return"])
    # the best policy: eval_best.json against best.pt
    (run / "eval_best.json").write_text((run / "eval.json").read_text())
    (run / "checkpoints" / "best.pt").write_bytes(b"")
    tb = (run / "eval_best.json").stat().st_mtime
    os.utime(run / "checkpoints" / "best.pt", (tb + 5, tb + 5))
    assert "Left out, their eval_best.json older" in compare_runs(runs, ["return"], best=True)


def test_compare_best_names_a_group_whose_runs_chose_best_pt_differently(tmp_path: Path) -> None:
    runs = _runs(tmp_path)
    for i, run in enumerate(runs):
        cfg = yaml.safe_load((run / "config.yaml").read_text())
        cfg["train"]["best_metric"] = "return" if i == 0 else "success"
        (run / "config.yaml").write_text(yaml.safe_dump(cfg))
        (run / "eval_best.json").write_text((run / "eval.json").read_text())
    text = compare_runs(runs, ["return"], best=True)
    assert "MATD3: its runs chose best.pt differently (best_metric=return" in text
    assert "MADDPG: its runs chose" not in text
    assert "chose best.pt differently" not in compare_runs(runs, ["return"])
