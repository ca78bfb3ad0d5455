"""flockrl report: helpers, figures and report.md from fake run folders, and one real end-to-end."""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
import yaml

from flockrl.config import FlockingConfig
from flockrl.evaluate import EVAL_KEYS
from flockrl.report import (
    algorithm_pairs,
    group_runs,
    higher_is_better,
    improvement_table,
    make_report,
    seed_band,
    seed_table,
    seeded_pairs,
    t975,
    windowed,
)
from flockrl.train import METRIC_COLUMNS, TrainConfig, config_to_dict

TINY_ENV = {"n_agents": 3, "n_obstacles": 2, "max_steps": 10}
EVAL_EPISODES = 20
FIGURES = ["reward_goal.png", "reward_comm.png", "reward_obstacle.png", "reward_separation.png",
           "reward_total.png", "rates.png", "success.png", "overestimation.png", "losses.png"]


def _write_csv(path: Path, header: list[str], rows: list[list[float]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def fake_run(root: Path, algo: str, seed: int, episodes: int = 200, n_agents: int = 3,
             eval_episodes: int = EVAL_EPISODES, logs: bool = True, env: dict | None = None,
             **train_over) -> Path:
    """A run folder as flockrl.train writes it, with synthetic logs and an eval.json; ``env``
    overrides FlockingConfig fields."""
    over = {**train_over, **(env or {})}
    run = root / f"{algo}-s{seed}-{'-'.join(f'{k}{v}' for k, v in over.items())}"
    run.mkdir(parents=True)
    cfg = TrainConfig(algo=algo, seed=seed, episodes=episodes, **train_over)
    env = FlockingConfig(**{**TINY_ENV, "n_agents": n_agents, **(env or {})})
    (run / "config.yaml").write_text(yaml.safe_dump(config_to_dict(cfg, env), sort_keys=False))
    (run / "wall_time.txt").write_text("75.0\n")
    if not logs:
        return run
    rng = np.random.default_rng(seed + (0 if algo == "matd3" else 100))
    off = 0.0 if algo == "matd3" else -10.0
    rows = []
    for e in range(1, episodes + 1):
        goal, comm, obst, sep = -30 + e * 0.1 + off + rng.normal(), -5 + rng.normal(), -2.0, -1.0
        rows.append([e, e * 10, goal + comm + obst + sep, goal, comm, obst, sep,
                     float(rng.integers(0, 2)), float(rng.integers(0, 2)), float(rng.integers(0, 3)),
                     1.0, 1.5, float(rng.random() < e / episodes * (1 + off / 20)),
                     float(rng.random() < e / episodes * (0.8 + off / 20))])
    _write_csv(run / "metrics.csv", METRIC_COLUMNS, rows)
    n = n_agents
    ucols = ["update", "env_steps", "episode"] + [
        f"{k}_{i}" for k in ("critic_loss", "actor_loss", "q_mean", "target_mean") for i in range(n)]
    g = 1.0 if algo == "matd3" else 3.0
    urows = [[u * 100, u * 2000, u * 10] + [g / u] * n + [-float(u)] * n + [-g * u] * n
             + [-g * u] * n for u in range(1, 11)]
    _write_csv(run / "updates.csv", ucols, urows)
    bcols = ["episode", "env_steps"] + [f"{k}_{i}" for k in ("q", "q_min", "mc_return", "bias")
                                        for i in range(n)]
    brows = []
    for k in range(1, 11):
        q = -20.0 + (5.0 if algo == "maddpg" else 0.5) * k
        qmin, mc = (q - 1.0 if algo == "matd3" else q), -20.0 - 0.2 * k
        brows.append([k * 20, k * 200] + [q] * n + [qmin] * n + [mc] * n + [q - mc] * n)
    _write_csv(run / "bias.csv", bcols, brows)
    res = {k: {"mean": 0.5 + seed, "ci95": [0.25, 0.75 + seed]} for k in EVAL_KEYS}
    res.update(episodes=eval_episodes, seed=10_000, policy="learned", run=str(run),
               env=dict(TINY_ENV))
    (run / "eval.json").write_text(json.dumps(res))
    return run


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: torch's thread pool only costs time on a shared 2-core machine (10x here)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------------------------- helpers
def test_windowed_hand_computed() -> None:
    c, m = windowed([1, 2, 3, 4, 5, 6, 7], 3)  # last incomplete window dropped
    np.testing.assert_allclose(c, [2.0, 5.0])
    np.testing.assert_allclose(m, [2.0, 5.0])
    c, m = windowed([0.0, 10.0, math.nan, 4.0], 2)  # NaN ignored inside a window
    np.testing.assert_allclose(c, [1.5, 3.5])
    np.testing.assert_allclose(m, [5.0, 4.0])
    c, m = windowed([1.0, 3.0], 5)  # shorter than a window: one window of everything
    np.testing.assert_allclose(c, [1.5])
    np.testing.assert_allclose(m, [2.0])
    c, m = windowed([4.0, 8.0], 1)
    np.testing.assert_allclose(c, [1.0, 2.0])
    np.testing.assert_allclose(m, [4.0, 8.0])
    assert windowed([], 3)[0].size == 0
    with pytest.raises(ValueError):
        windowed([1.0], 0)


def test_seed_band_hand_computed() -> None:
    mean, lo, hi = seed_band([[1.0, 2.0], [3.0, 2.0], [5.0, 2.0]])
    # column 0: mean 3, sd 2, n 3 -> half width t_{.975,2} * 2 / sqrt(3)
    half = 4.302653 * 2.0 / math.sqrt(3)
    np.testing.assert_allclose(mean, [3.0, 2.0])
    np.testing.assert_allclose(lo, [3.0 - half, 2.0])
    np.testing.assert_allclose(hi, [3.0 + half, 2.0])
    # one seed: no band; NaN seeds are left out point by point
    mean, lo, hi = seed_band([[1.0, 2.0]])
    np.testing.assert_allclose(lo, hi)
    mean, lo, hi = seed_band([[1.0, math.nan], [3.0, 7.0]])
    np.testing.assert_allclose(mean, [2.0, 7.0])
    assert lo[1] == hi[1] == 7.0 and lo[0] < 2.0 < hi[0]


def test_t_quantiles_match_scipy() -> None:
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 3, 4, 9, 30, 31, 45, 100, 500):
        assert t975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=1e-4)


def test_group_runs_groups_seeds_and_separates_algos(tmp_path: Path) -> None:
    runs = [fake_run(tmp_path, a, s, logs=False) for a in ("maddpg", "matd3") for s in (1, 0)]
    g = group_runs(runs)
    assert list(g) == ["MADDPG", "MATD3"]
    assert [p.name for p in g["MATD3"]] == ["matd3-s0-", "matd3-s1-"]  # sorted by seed
    assert all("maddpg" in p.name for p in g["MADDPG"])
    # device / progress / tensorboard do not split a group; another hyper-parameter does
    other = fake_run(tmp_path, "matd3", 2, logs=False, device="cuda", progress=False)
    lr = fake_run(tmp_path, "matd3", 0, logs=False, lr_actor=0.001)
    g = group_runs([*runs, other, lr])
    assert set(g) == {"MADDPG", "MATD3 (lr_actor=0.01)", "MATD3 (lr_actor=0.001)"}
    assert len(g["MATD3 (lr_actor=0.01)"]) == 3 and g["MATD3 (lr_actor=0.001)"] == [lr]
    # three or more groups (an ablation): each is named only where it departs from the rest
    no_per = fake_run(tmp_path, "matd3", 0, logs=False, per=False)
    both = fake_run(tmp_path, "matd3", 0, logs=False, per=False, lr_actor=0.001)
    g = group_runs([*runs, lr, no_per, both])
    assert set(g) == {"MADDPG", "MATD3", "MATD3 (lr_actor=0.001)", "MATD3 (per=False)",
                      "MATD3 (lr_actor=0.001, per=False)"}
    assert g["MATD3 (per=False)"] == [no_per] and len(g["MATD3"]) == 2


def test_older_config_files_and_bookkeeping_fields_group_with_the_rest(tmp_path: Path) -> None:
    new = fake_run(tmp_path, "matd3", 0, logs=False)
    old = fake_run(tmp_path, "matd3", 1, logs=False, keep_checkpoints=True, checkpoint_every=10,
                   log_updates_every=7)
    cfg = yaml.safe_load((old / "config.yaml").read_text())
    del cfg["train"]["compile_env"], cfg["env"]["observed_obstacles"]  # written before they existed
    (old / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert group_runs([new, old]) == {"MATD3": [new, old]}
    # a config without action_reg trained without the regulariser (LEGACY_DEFAULTS): apart
    legacy = fake_run(tmp_path, "matd3", 2, logs=False, bias_worlds=7)
    cfg = yaml.safe_load((legacy / "config.yaml").read_text())
    del cfg["train"]["action_reg"]
    cfg["train"]["bias_worlds"] = TrainConfig().bias_worlds
    (legacy / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert group_runs([new, old, legacy]) == {"MATD3 (action_reg=0.001)": [new, old],
                                              "MATD3 (action_reg=0)": [legacy]}


def test_seed_table_hand_computed() -> None:
    evals = [{"return": {"mean": v}, "success_rate": {"mean": v / 10}} for v in (1.0, 2.0, 4.0)]
    table = seed_table({"A": evals, "B": evals[:1]}, ["return", "success_rate"]).splitlines()
    # mean 7/3, sd sqrt(7/3), t_{0.975, 2} = 4.303: 2.333 +- 3.795; fractions cut at 0
    assert table[0] == "| metric | A (3 seeds) | B (1 seed) |"
    assert table[2] == "| return | 2.33 [-1.46, 6.13] | 1 |"
    assert table[3] == "| success_rate | 0.233 [0, 0.613] | 0.1 |"
    big = [{"collisions_per_1000": {"mean": v}} for v in (5288.4, 2600.0)]
    assert seed_table({"A": big}, ["collisions_per_1000"]).splitlines()[2] == \
        "| collisions_per_1000 | 3944 [0, 21024] |"  # 3944.2 + 12.706 * 1900.8 / sqrt(2)


def test_improvement_table_hand_computed() -> None:
    def evals(*values: float) -> list[dict]:
        return [{"return": {"mean": v}, "collisions_per_1000": {"mean": v}} for v in values]

    groups = {"A": evals(3.0, 4.0), "B": evals(1.0, 2.0), "C": evals(2.0, 5.0)}
    table = improvement_table([("A", "B"), ("A", "C")], groups,
                              ["return", "collisions_per_1000"]).splitlines()
    assert table[0] == "| metric | P(A better than B) | P(A better than C) |"
    # A's seeds beat B's in every pair on the return (so does every resample), and lose every
    # pair on collisions, where fewer is better; against C: 3 > 2, 3 < 5, 4 > 2, 4 < 5
    # (p: 2 of the 6 ways to split four runs into two pairs separate them completely)
    assert table[2].startswith("| return | 1.00 [1.00, 1.00], p = 0.33 | 0.50 [")
    assert table[3].startswith("| collisions_per_1000 | 0.00 [0.00, 0.00], p = 0.33 | 0.50 [")
    assert table[2].endswith("], p = 1 |")
    # a pair is compared only where both sides have two seeds or more
    groups["D"] = evals(7.0)
    pairs = [("A", "B"), ("A", "D"), ("C", "E")]
    assert seeded_pairs(pairs, groups) == [("A", "B")]
    assert seeded_pairs(pairs, groups, min_seeds=1) == [("A", "B"), ("A", "D")]
    assert [k for k in EVAL_KEYS if higher_is_better(k)] == [
        "success_rate", "in_formation_rate", "return", "reward_goal", "reward_comm",
        "reward_obstacle", "reward_separation"]


def test_algorithm_pairs_are_the_same_experiment_with_another_algorithm(tmp_path: Path) -> None:
    runs = [fake_run(tmp_path, a, s, logs=False) for a in ("matd3", "maddpg") for s in (0, 1)]
    lr = fake_run(tmp_path, "matd3", 0, logs=False, lr_actor=0.001)
    g = group_runs([*runs, lr])
    assert algorithm_pairs(g) == [("MATD3 (lr_actor=0.01)", "MADDPG")]
    # curriculum stages pair with the same stage of the other algorithm only, although their
    # own configs (stages 2 and 3 here) are equal
    stages = []
    for algo in ("matd3", "maddpg"):
        s1 = fake_run(tmp_path / "st1", algo, 1, logs=False, env={"penalty_value": 1.0})
        s2 = fake_run(tmp_path / "st2", algo, 1, logs=False, init_from=str(s1))
        s3 = fake_run(tmp_path / "st3", algo, 1, logs=False, init_from=str(s2))
        stages += [s1, s2, s3]
    # in stage order, and the default algorithm (MATD3) first, whatever the order of the runs
    for order in (stages[::-1], stages):
        assert algorithm_pairs(group_runs(order)) == [
            ("MATD3 (penalty_value=1)", "MADDPG (penalty_value=1)"),
            ("MATD3 (stage 2)", "MADDPG (stage 2)"), ("MATD3 (stage 3)", "MADDPG (stage 3)")]
    # the algorithm may differ at any stage: MADDPG fine-tuning MATD3's first stage pairs with
    # MATD3's own second stage; a stage started from elsewhere pairs with nothing
    mixed = fake_run(tmp_path / "mixed", "maddpg", 1, logs=False, init_from=str(stages[0]))
    assert algorithm_pairs(group_runs([stages[1], mixed])) == [("MATD3", "MADDPG")]
    other = fake_run(tmp_path / "other", "maddpg", 1, logs=False, init_from=str(lr))
    assert algorithm_pairs(group_runs([stages[1], other])) == []


def test_compare_by_fields_together_pairs_groups_that_differ_in_several(tmp_path: Path) -> None:
    """Shared networks of another width against own networks differ in two fields: no
    one-field pairing finds them, the two fields joined by '+' do, own networks (the
    defaults) first, seed against seed as for one field."""
    from flockrl.report.compare import compare_runs
    from flockrl.report.groups import config_fields

    runs = [fake_run(tmp_path, "matd3", s, **over)
            for over in ({"share_params": True, "num_units": 128}, {}) for s in (0, 1, 2)]
    for one in ("share_params", "num_units"):
        assert "Seed against seed" not in compare_runs(runs, ["return"], by=[one])
    text = compare_runs(runs, ["return"], by=["share_params+num_units"])
    assert "differ only in `share_params` and `num_units` together" in text
    shared, own = list(group_runs(runs))
    assert "share_params=False" in own and f"| P({own} better than {shared}) |" in text
    with pytest.raises(ValueError, match="a field name is missing around"):
        config_fields("share_params+")
    with pytest.raises(ValueError, match="names a field twice"):
        config_fields("per+train.per")
    with pytest.raises(ValueError, match="no config field 'nope'"):
        compare_runs(runs, ["return"], by=["per+nope"])


def test_compare_critic_bias_from_bias_csv(tmp_path: Path) -> None:
    from flockrl.report.compare import compare_runs
    from flockrl.report.runs import run_critic_bias, tail_mean

    runs = [fake_run(tmp_path, a, s) for a in ("matd3", "maddpg") for s in (0, 1)]
    # fake_run's bias: (0.7 k) for MATD3 and (5.2 k) for MADDPG at measurements k = 1..10; the
    # last quarter is k = 9, 10
    assert run_critic_bias(runs[0]) == pytest.approx(0.7 * 9.5)
    assert run_critic_bias(runs[2]) == pytest.approx(5.2 * 9.5)
    assert tail_mean([1.0, 2.0, 3.0]) == 3.0 and tail_mean([np.nan, 1.0, 2.0, 3.0, 5.0]) == 5.0
    assert math.isnan(tail_mean([]))
    text = compare_runs(runs, ["critic_bias"])
    assert "| MATD3 (2 seeds) | 6.65 [6.65, 6.65] |" in text
    # nearer zero is better, whichever side of it: flip MATD3's sign and it still wins
    for r in runs[:2]:
        bias = (r / "bias.csv").read_text().splitlines()
        head = bias[0].split(",")
        rows = [[(f"{-float(v)}" if h.startswith("bias_") else v) for h, v in zip(head, row.split(","))]
                for row in bias[1:]]
        (r / "bias.csv").write_text("\n".join([bias[0], *map(",".join, rows)]) + "\n")
    text = compare_runs(runs, ["critic_bias"])
    assert "| MATD3 (2 seeds) | -6.65 [-6.65, -6.65] |" in text
    assert "| P(MATD3 better than MADDPG) | 1.00 [1.00, 1.00], p = 0.33 |" in text
    with pytest.raises(ValueError, match="not to best.pt"):
        compare_runs(runs, ["critic_bias"], best=True)
    (runs[3] / "bias.csv").unlink()
    with pytest.raises(ValueError, match="bias.csv holds no bias measurement"):
        compare_runs(runs, ["critic_bias"])
    compare_runs(runs, ["return"])  # other metrics do not need it


def test_pairs_by_any_field(tmp_path: Path) -> None:
    from flockrl.report.groups import config_field, config_fields, pairs_by

    # an ablation: each variant pairs with the full method, which comes first in the pair
    # (it has the default), and not with another variant
    runs = [fake_run(tmp_path, "matd3", s, logs=False, **over)
            for over in ({"per": False}, {"policy_delay": 1}, {}) for s in (0, 1)]
    g = group_runs(runs)
    assert pairs_by(g, config_field("per")) == [("MATD3", "MATD3 (per=False)")]
    assert pairs_by(g, config_field("train.policy_delay")) == [("MATD3", "MATD3 (policy_delay=1)")]
    assert pairs_by(g, config_field("algo")) == pairs_by(g, config_field("lr_actor")) == []
    # fields together: every two groups whose configs differ only there, the defaults first
    assert pairs_by(g, config_fields("per+policy_delay")) == [
        ("MATD3 (per=False)", "MATD3 (policy_delay=1)"), ("MATD3", "MATD3 (per=False)"),
        ("MATD3", "MATD3 (policy_delay=1)")]
    assert pairs_by(g, config_fields("per")) == pairs_by(g, config_field("per"))
    # two curricula whose first stages differ in an env field pair stage by stage, although
    # their later stages' own configs are equal; neither has the default (10) at every stage,
    # so the order of the groups decides
    chains = []
    for value in (3.0, 1.0):
        s1 = fake_run(tmp_path / f"c{value}", "matd3", 1, logs=False, env={"penalty_value": value})
        s2 = fake_run(tmp_path / f"c{value}" / "2", "matd3", 1, logs=False, init_from=str(s1))
        chains += [s1, s2]
    g = group_runs(chains)
    labels = list(g)
    # the two second stages' own configs are equal: their labels name the stage behind them
    # where they differ, not a folder
    assert labels == ["MATD3 (penalty_value=3)", "MATD3 (stage 2) [stage 1: penalty_value=3]",
                      "MATD3 (penalty_value=1)", "MATD3 (stage 2) [stage 1: penalty_value=1]"]
    assert pairs_by(g, config_field("env.penalty_value")) == [(labels[0], labels[2]),
                                                             (labels[1], labels[3])]
    assert pairs_by(g, config_field("algo")) == []
    # names that are not fields, or do not make experiments differ, are refused
    with pytest.raises(ValueError, match="no config field 'pre'; the fields are .*per"):
        config_field("pre")
    with pytest.raises(ValueError, match="no config field 'env.per'"):
        config_field("env.per")
    with pytest.raises(ValueError, match="'seed' does not make two runs different"):
        config_field("seed")
    with pytest.raises(ValueError, match="'init_from' does not make"):
        config_field("init_from")


def test_missing_config_names_the_folder(tmp_path: Path) -> None:
    good = fake_run(tmp_path, "matd3", 0, logs=False)
    bad = tmp_path / "not-a-run"
    bad.mkdir()
    with pytest.raises(FileNotFoundError, match="not-a-run"):
        group_runs([good, bad])
    with pytest.raises(FileNotFoundError, match="not-a-run"):
        make_report([good, bad], tmp_path / "rep", episodes=EVAL_EPISODES, gifs=False)
    with pytest.raises(ValueError, match="no config field 'pr'"):  # before any evaluation
        make_report([good], tmp_path / "rep2", episodes=EVAL_EPISODES, gifs=False, by=["pr"])
    assert not (tmp_path / "rep2").exists()


# ---------------------------------------------------------------------------------- make_report
def _check_png(path: Path) -> None:
    assert path.is_file(), path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300, (path, img.shape)
    assert img.std() > 0.01, f"{path} looks blank"


def test_make_report_from_fake_runs(tmp_path: Path) -> None:
    runs = [fake_run(tmp_path, a, s) for a in ("matd3", "maddpg") for s in (0, 1)]
    before = {r: (r / "eval.json").read_text() for r in runs}
    out = tmp_path / "report"
    md_path = make_report(runs, out, episodes=EVAL_EPISODES, gifs=False)
    assert md_path == out / "report.md"
    md = md_path.read_text()
    assert md.splitlines()[0] == "# flockrl report: MATD3 vs MADDPG"  # the algorithms it holds
    for f in FIGURES:
        _check_png(out / f)
        assert f"]({f})" in md, f
    assert "skipped" not in md
    # the runs' eval.json were up to date: reused, not recomputed
    assert {r: (r / "eval.json").read_text() for r in runs} == before
    # baseline and random really ran, on the runs' env config and seeds
    for p in ("baseline", "random"):
        res = json.loads((out / f"eval_{p}.json").read_text())
        assert res["episodes"] == EVAL_EPISODES and res["seed"] == 10_000
        assert res["env"]["n_agents"] == 3 and res["env"]["max_steps"] == 10
    header = next(line for line in md.splitlines() if line.startswith("| metric |"))
    assert header == "| metric | MATD3 s0 | MATD3 s1 | MADDPG s0 | MADDPG s1 | baseline | random |"
    for k in EVAL_KEYS:
        assert f"| {k} |" in md
    assert "bootstrap" in md and "n_obstacles: 2" in md and "1.2 min" in md
    assert "200 / 200" in md  # episodes trained / configured
    # system.json: fake runs have none ('-'), so no note about different machines
    assert "| 1.2 min) | - |" not in md and "75 s (1.2 min) | - |" in md
    assert "more than one machine" not in md
    assert "MADDPG: mean bias" in md and "MATD3: mean bias" in md
    # the fake MATD3 bias is Q - MC = 0.7 k at measurement k on both seeds: the last 2 of 10
    # give 0.7 * 9.5 = 6.65, with a zero-width interval over the two seeds
    assert "MATD3: mean bias (Q - MC return) over the last 2 of 10 measurements = +6.65 [95% " \
           "t-interval over 2 seeds: +6.65, +6.65; per seed: +6.65, +6.65]" in md
    assert not list(out.glob("*.gif")) and not list(out.glob(".*tmp"))
    # over seeds: each run's eval mean is 0.5 + seed, so seeds 0 and 1 give mean 1 and the
    # t-interval 1 +- 12.706 * sd(0.5, 1.5) / sqrt(2) = 1 +- 6.353, cut to [0, 1] for fractions
    assert "| metric | MATD3 (2 seeds) | MADDPG (2 seeds) |" in md
    assert "| return | 1 [-5.35, 7.35] | 1 [-5.35, 7.35] |" in md
    assert "| success_rate | 1 [0, 1] | 1 [0, 1] |" in md
    assert "| collisions_per_1000 | 1 [0, 7.35] | 1 [0, 7.35] |" in md
    # the two algorithms' seeds score alike (0.5 and 1.5 each): a probability of improvement
    # of (0 + 1/2 + 1 + 1/2) / 4 on every metric
    assert "| metric | P(MATD3 better than MADDPG) |" in md
    assert "| return | 0.50 [" in md and "| collisions_per_1000 | 0.50 [" in md
    # the critics' bias from bias.csv too (fake_run: 6.65 for MATD3, 49.4 for MADDPG), every
    # MATD3 seed nearer zero
    assert "| critic_bias | 6.65 [6.65, 6.65] | 49.4 [49.4, 49.4] |" in md
    assert "| critic_bias | 1.00 [1.00, 1.00], p = 0.33 |" in md


def test_report_command_reads_a_folder_of_runs(tmp_path: Path, capsys) -> None:
    """`flockrl report DIR` with DIR holding run folders (as docs/results/*/runs do) reports
    every run in it, as `flockrl compare` reads them; a folder without runs is named."""
    from flockrl.cli import main

    for a, s in (("matd3", 0), ("maddpg", 1)):
        fake_run(tmp_path / "runs", a, s)
    out = tmp_path / "rep"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out),
                 "--episodes", str(EVAL_EPISODES), "--no-gif"]) == 0
    header = next(line for line in (out / "report.md").read_text().splitlines()
                  if line.startswith("| metric |"))
    assert header == "| metric | MADDPG s1 | MATD3 s0 | baseline | random |"
    (tmp_path / "empty").mkdir()
    capsys.readouterr()
    assert main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "rep2")]) != 0
    assert "empty is not a run folder, a sweep folder or a folder of runs" in capsys.readouterr().err


def test_report_names_the_machines_of_each_run(tmp_path: Path) -> None:
    """The Runs table says, from system.json, where each run was computed, a resume on another
    machine too, and the report warns when the runs' machines or kernels differ."""
    from flockrl.machine import machine_info, record_start

    runs = [fake_run(tmp_path, "matd3", s) for s in (0, 1)]
    record_start(runs[0] / "system.json", 0, machine_info("cpu"))
    record_start(runs[0] / "system.json", 100, machine_info("cpu"))  # a resume on the same machine
    other = {"episode": 0, **machine_info("cpu"), "cpu": "Other CPU"}
    (runs[1] / "system.json").write_text(json.dumps(
        [other, {**other, "episode": 100, "gpu": "NVIDIA H100"}, "junk"]))
    md = make_report(runs, tmp_path / "report", episodes=EVAL_EPISODES, gifs=False).read_text()
    rows = [line for line in md.splitlines() if line.startswith("| MATD3 |")]
    mine = rows[0].split(" | ")[-1]
    assert mine.count(" thread") == 1 and "then" not in mine  # one stretch, one label
    assert "Other CPU (" in rows[1] and " then NVIDIA H100, " in rows[1]
    assert "more than one machine" in md


def _checkpoint(run: Path) -> None:
    """An untrained learner's final.pt, as flockrl.train would save it."""
    import torch

    from flockrl.algos import make_learner
    from flockrl.runlog import save_checkpoint
    from flockrl.train import learner_overrides, load_run_config

    torch.manual_seed(0)
    cfg, env = load_run_config(run)
    learner = make_learner(cfg.algo, env.n_agents, env.obs_dim, 2, "cpu", **learner_overrides(cfg))
    save_checkpoint(run / "checkpoints" / "final.pt",
                    {"format": 1, "algo": cfg.algo, "learner": learner.state_dict()})


def test_a_report_on_other_episodes_keeps_the_runs_own_evaluation(tmp_path: Path) -> None:
    """A run's current eval.json on 999 episodes is what compare and sweep summaries read; a
    report asked for 8 evaluates beside it (eval_8ep_seed10000.json), and reuses that file
    the next time, instead of writing over the run's own evaluation."""
    a = fake_run(tmp_path, "matd3", 0)
    _checkpoint(a)
    res = json.loads((a / "eval.json").read_text())
    res["episodes"] = 999
    (a / "eval.json").write_text(json.dumps(res))  # after the checkpoint: current
    own = (a / "eval.json").read_text()
    make_report([a], tmp_path / "rep", episodes=8, gifs=False)
    assert (a / "eval.json").read_text() == own
    beside = a / "eval_8ep_seed10000.json"
    assert json.loads(beside.read_text())["episodes"] == 8
    stamp = beside.stat().st_mtime_ns
    make_report([a], tmp_path / "rep2", episodes=8, gifs=False)
    assert beside.stat().st_mtime_ns == stamp  # reused


def test_make_report_missing_logs_and_stale_eval(tmp_path: Path) -> None:
    """Missing / empty CSVs skip their figures with a note; a stale eval.json is recomputed; a
    run without a checkpoint becomes a note, not a crash (GIFs: see test_make_report_real_runs)."""
    a = fake_run(tmp_path, "matd3", 0, eval_episodes=999)  # stale eval.json
    (a / "bias.csv").unlink()
    (a / "updates.csv").write_text("update,env_steps,episode\n")
    _checkpoint(a)
    c = fake_run(tmp_path, "maddpg", 1, logs=False)  # no logs, no eval.json, no checkpoint
    out = tmp_path / "rep"
    with pytest.warns(UserWarning, match="replacing an evaluation of 999 episodes from seed 10000 "
                                         "with one of 8"):  # said, as the stale file goes
        md = make_report([a, c], out, episodes=8, gifs=False).read_text()
    assert "overestimation.png: skipped" in md and "losses.png: skipped" in md
    assert not (out / "overestimation.png").exists() and not (out / "losses.png").exists()
    _check_png(out / "reward_total.png")  # MATD3 still has metrics
    assert f"`{c}` has no rows in metrics.csv" in md
    res = json.loads((a / "eval.json").read_text())
    assert res["episodes"] == 8 and res["seed"] == 10_000 and res["policy"] == "learned"
    assert not (c / "eval.json").exists()
    assert f"`{c}`: not evaluated" in md and "checkpoint not found" in md
    assert "| metric | MATD3 s0 | baseline | random |" in md
    assert not list(out.glob("*.gif"))
    umask = os.umask(0)
    os.umask(umask)
    for f in ("report.md", "reward_total.png"):  # not the private 0600 of a temporary file
        assert (out / f).stat().st_mode & 0o777 == 0o666 & ~umask, f


def test_make_report_real_runs(tmp_path: Path) -> None:
    """Two real tiny training runs -> report with GIFs and a freshly computed evaluation."""
    from flockrl.train import resolve_config, train

    runs = []
    for algo in ("matd3", "maddpg"):
        cfg, env = resolve_config(None, {
            "algo": algo, "episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
            "learning_starts": 20, "train_every": 4, "progress": False, "tensorboard": False,
            "bias_every": 4, "bias_worlds": 2, "num_units": 16, "log_updates_every": 1}, TINY_ENV)
        train(cfg, env, tmp_path / algo)
        runs.append(tmp_path / algo)
    out = tmp_path / "report"
    md = make_report(runs, out, episodes=8, gifs=True).read_text()
    for r in runs:
        assert json.loads((r / "eval.json").read_text())["episodes"] == 8
    for f in FIGURES:
        _check_png(out / f)
        assert f"]({f})" in md
    for g in ("MATD3-s0.gif", "MADDPG-s0.gif", "baseline.gif"):
        assert (out / g).stat().st_size > 1000 and f"]({g})" in md
    assert "| metric | MATD3 s0 | MADDPG s0 | baseline | random |" in md


def test_group_runs_names_every_value_of_a_grid(tmp_path: Path) -> None:
    """A grid's values are equally common: the default value is the unnamed one, and where the
    default is not in the grid, every group is named (none is the plain algorithm)."""
    runs = {m: fake_run(tmp_path, "matd3", 0, logs=False, env={"n_obstacles": m}) for m in (0, 3, 10)}
    g = group_runs(list(runs.values()))
    assert g == {"MATD3 (n_obstacles=0)": [runs[0]], "MATD3 (n_obstacles=3)": [runs[3]],
                 "MATD3": [runs[10]]}  # 10 is FlockingConfig's default
    lrs = [fake_run(tmp_path, "matd3", 0, logs=False, lr_actor=lr) for lr in (0.1, 0.2, 0.3)]
    assert list(group_runs(lrs)) == [f"MATD3 (lr_actor={lr})" for lr in (0.1, 0.2, 0.3)]


def test_group_runs_groups_curriculum_stages_across_seeds(tmp_path: Path) -> None:
    """Stages started with init_from group across seeds (their init_from paths differ per seed)
    and apart from each other, even where their configs are equal (stages 2 and 3)."""
    runs: dict[tuple[int, int], Path] = {}
    for seed in (1, 2):
        s1 = fake_run(tmp_path / "st1", "matd3", seed, logs=False, env={"penalty_value": 1.0})
        s2 = fake_run(tmp_path / "st2", "matd3", seed, logs=False, init_from=str(s1))
        s3 = fake_run(tmp_path / "st3", "matd3", seed, logs=False,
                      init_from=str(s2 / "checkpoints" / "final.pt"))  # a checkpoint file
        runs.update({(1, seed): s1, (2, seed): s2, (3, seed): s3})
    g = group_runs(list(runs.values()))
    assert g == {"MATD3 (penalty_value=1)": [runs[1, 1], runs[1, 2]],
                 "MATD3 (stage 2)": [runs[2, 1], runs[2, 2]],
                 "MATD3 (stage 3)": [runs[3, 1], runs[3, 2]]}
    # two groups name both by every difference
    assert list(group_runs([runs[1, 1], runs[2, 1]])) == [
        "MATD3 (penalty_value=1, stage 1)", "MATD3 (penalty_value=10, stage 2)"]
    # a stage whose source is gone keeps its path: its seeds no longer group
    lost = [fake_run(tmp_path / "lost", "matd3", s, logs=False, init_from=str(tmp_path / f"gone{s}"))
            for s in (1, 2)]
    assert len(group_runs(lost)) == 2


def test_curriculum_stages_group_after_the_sweep_folder_moved(tmp_path: Path) -> None:
    """A sweep's trials copied elsewhere (as into docs/results/) keep their stages: each stage's
    init_from names a path that is gone, and the trial of that name beside it is its source."""
    import shutil

    trials = tmp_path / "sweep" / "trials"

    def trial(name: str, seed: int, init_from: str = "", **env: float) -> Path:
        made = fake_run(tmp_path / "made" / name, "matd3", seed, logs=False, env=env or None)
        cfg = yaml.safe_load((made / "config.yaml").read_text())
        cfg["train"]["init_from"] = init_from
        (made / "config.yaml").write_text(yaml.safe_dump(cfg))
        trials.mkdir(parents=True, exist_ok=True)
        return Path(shutil.move(str(made), str(trials / name)))

    for seed in (1, 2):
        s1 = trial(f"soft-s{seed}", seed, penalty_value=1.0)
        s2 = trial(f"paper-s{seed}", seed, init_from=str(s1))
        trial(f"more-s{seed}", seed, init_from=str(s2 / "checkpoints" / "final.pt"))
    stages = {"MATD3 (penalty_value=1)": ["soft-s1", "soft-s2"],
              "MATD3 (stage 2)": ["paper-s1", "paper-s2"], "MATD3 (stage 3)": ["more-s1", "more-s2"]}
    assert {k: [p.name for p in v] for k, v in group_runs(sorted(trials.iterdir())).items()} == stages
    moved = tmp_path / "docs" / "trials"
    shutil.move(str(trials), str(moved))
    assert {k: [p.name for p in v] for k, v in group_runs(sorted(moved.iterdir())).items()} == stages
    # a source found neither where init_from says nor beside the run: not a stage
    shutil.rmtree(moved / "soft-s1")
    g = {k: [p.name for p in v] for k, v in group_runs(sorted(moved.iterdir())).items()}
    assert sorted(n for names in g.values() for n in names) == sorted(p.name for p in moved.iterdir())
    # seed 1's stage 3 is now the second stage of a first one (its stage 2, whose source is
    # gone), so it is "stage 2" as seed 2's stage 2 is; both labels name the stage behind them
    # where they differ
    assert g["MATD3 (stage 2) [stage 1: penalty_value=10]"] == ["more-s1"]
    assert g["MATD3 (stage 2) [stage 1: penalty_value=1]"] == ["paper-s2"]
    assert g["MATD3 (stage 3)"] == ["more-s2"]


def test_equal_labels_fall_back_to_the_folder(tmp_path: Path) -> None:
    """Two second stages whose first stages differ only where no label can say (one of them
    started from a run that is gone): the later names its folder."""
    s1 = fake_run(tmp_path / "a", "matd3", 1, logs=False)
    a2 = fake_run(tmp_path / "a2", "matd3", 1, logs=False, init_from=str(s1))
    orphan = fake_run(tmp_path / "b", "matd3", 1, logs=False, init_from=str(tmp_path / "gone"))
    b2 = fake_run(tmp_path / "b2", "matd3", 1, logs=False, init_from=str(orphan))
    g = group_runs([a2, b2])
    assert list(g) == ["MATD3 (stage 2)", f"MATD3 (stage 2) [{b2.name}]"]


def test_env_headings_name_what_differs() -> None:
    """A report's evaluation sections are titled by N, M and any other env field in which
    its runs' env configs differ (a curriculum's stages differ only in their penalties)."""
    from flockrl.report.groups import _env_heading

    soft, paper = FlockingConfig(penalty_value=1.0), FlockingConfig()
    three = FlockingConfig(n_obstacles=3)
    assert _env_heading(soft, [soft, paper]) == "N = 5 agents, M = 10 obstacles, penalty_value = 1"
    assert _env_heading(paper, [soft, paper]) == "N = 5 agents, M = 10 obstacles, penalty_value = 10"
    assert _env_heading(three, [three, paper]) == "N = 5 agents, M = 3 obstacles"


def test_long_legends_go_beside_the_axes(tmp_path: Path) -> None:
    """A sweep's many groups would hide the curves under the legend: past LEGEND_INSIDE_MAX
    entries it goes beside the axes and the saved figure grows to hold it."""
    import imageio.v3 as iio

    from flockrl.report.plotting import DPI, LEGEND_INSIDE_MAX, _legend, _new_figure, _save

    widths = {}
    for n in (3, LEGEND_INSIDE_MAX + 4):
        fig, (ax,) = _new_figure(1, (7.5, 4.0))
        for i in range(n):
            ax.plot([0, 1], [i, i + 1], label=f"group {i}: Q - MC (mean of 4 seeds)")
        _legend(ax)
        _save(fig, tmp_path / f"{n}.png")
        widths[n] = iio.imread(tmp_path / f"{n}.png").shape[1]
    assert widths[3] == round(7.5 * DPI)  # short legend: inside, fixed size
    assert widths[LEGEND_INSIDE_MAX + 4] > widths[3] * 1.2  # long legend: beside the axes


def test_curriculum_reports_plot_each_stages_evaluation(tmp_path: Path) -> None:
    """A report over a curriculum's stages draws stages.png: per stage, the mean over seeds of
    the evaluations with a t-interval, at the episodes trained in all; a report without stages
    draws none."""
    from flockrl.report.runs import _load_runs
    from flockrl.report.stages import _stage_parents, _stage_points

    runs = []
    for algo in ("matd3", "maddpg"):
        for seed in (1, 2):
            prev = None
            for stage in (1, 2, 3):
                over = {"init_from": str(prev)} if prev else {}
                env = {"penalty_value": 1.0} if stage == 1 else None
                run = fake_run(tmp_path / f"st{stage}", algo, seed, episodes=50 * stage, env=env,
                               **over)
                res = json.loads((run / "eval.json").read_text())
                for k in EVAL_KEYS:  # MATD3's stage 3: 0.95 and 1.0, an interval beyond 1
                    res[k]["mean"] = 0.3 * stage + 0.05 * seed - (0.2 if algo == "maddpg" else 0)
                (run / "eval.json").write_text(json.dumps(res))
                runs.append(run)
                prev = run
    groups = group_runs(runs)
    loaded = _load_runs(groups)
    for r in loaded:
        r.eval = json.loads((r.path / "eval.json").read_text())
    parents = _stage_parents(loaded)
    first = {a: f"{a} (penalty_value=1, episodes=50)" for a in ("MATD3", "MADDPG")}
    assert parents == {**{lab: None for lab in first.values()},
                       **{f"{a} (episodes=100, stage 2)": first[a] for a in first},
                       **{f"{a} (episodes=150, stage 3)": f"{a} (episodes=100, stage 2)"
                          for a in first}}
    points = _stage_points(loaded, list(groups))
    x, values, n = points["MATD3 (episodes=150, stage 3)"]
    assert x == 50 + 100 + 150 and n == 2  # the episodes of the stage and of those before it
    a, b = 0.9 + 0.05, 0.9 + 0.1
    half = t975(1) * abs(a - b) / math.sqrt(2) / math.sqrt(2)  # t * sd / sqrt(n), n = 2
    m, lo, hi = values["return"]
    assert m == pytest.approx((a + b) / 2) and lo == pytest.approx(m - half)
    assert hi == pytest.approx(m + half)
    assert values["success_rate"][2] == 1.0 and values["success_rate"][1] == pytest.approx(m - half)
    assert points[first["MADDPG"]][0] == 50
    assert points[first["MADDPG"]][1]["collisions_per_1000"][0] == pytest.approx(0.3 + 0.075 - 0.2)

    out = tmp_path / "report"
    md = make_report(runs, out, episodes=EVAL_EPISODES, gifs=False).read_text()
    _check_png(out / "stages.png")
    assert "](stages.png)" in md and "### Along the curriculum" in md
    plain = tmp_path / "plain"
    md = make_report([runs[0], runs[3]], plain, episodes=EVAL_EPISODES, gifs=False).read_text()
    assert not (plain / "stages.png").exists() and "stages.png" not in md  # two stage-1 runs


def test_compare_reads_the_runs_evaluations(tmp_path: Path, capsys) -> None:
    from flockrl.cli import main
    from flockrl.report.compare import compare_runs

    runs = [fake_run(tmp_path, a, s) for a in ("matd3", "maddpg") for s in (0, 1)]
    # fake_run's eval.json: every metric 0.5 + seed; make MATD3's return beat MADDPG's
    for r in runs[:2]:
        res = json.loads((r / "eval.json").read_text())
        res["return"]["mean"] += 10.0
        (r / "eval.json").write_text(json.dumps(res))
    text = compare_runs(runs, ["return", "collisions_per_1000"])
    # a row per group and a column per metric
    assert "| group | return | collisions_per_1000 |" in text
    assert "| MATD3 (2 seeds) | 11 [4.65, 17.4] | 1 [0, 7.35] |" in text
    assert "| MADDPG (2 seeds) | 1 [-5.35, 7.35] | 1 [0, 7.35] |" in text
    # every MATD3 seed ahead on the return; alike on collisions
    assert "| P(MATD3 better than MADDPG) | 1.00 [1.00, 1.00], p = 0.33 | 0.50 [" in text
    assert "Not evaluated" not in text and "not comparable" not in text
    # a run without eval.json, and one evaluated on other episodes, are named
    fresh = fake_run(tmp_path, "matd3", 2)
    (fresh / "eval.json").unlink()
    res = json.loads((runs[3] / "eval.json").read_text())
    (runs[3] / "eval.json").write_text(json.dumps({**res, "episodes": 50}))
    text = compare_runs([*runs, fresh], ["return"])
    assert f"Not evaluated (no eval.json): `{fresh}`; `flockrl evaluate RUN` makes it." in text
    # a PettingZoo env's run is evaluated too (its return), so it is told the same
    saved = (fresh / "config.yaml").read_text()
    cfg = yaml.safe_load(saved)
    cfg["train"]["env"] = "flockrl.envs:parallel_env"
    (fresh / "config.yaml").write_text(yaml.safe_dump(cfg))
    text = compare_runs([*runs, fresh], ["return"])
    assert f"Not evaluated (no eval.json): `{fresh}`; `flockrl evaluate RUN` makes it." in text
    (fresh / "config.yaml").write_text(saved)
    assert f"so not comparable: `{runs[3]}` (50 from 10000)" in text
    assert "No run has eval_best.json." in compare_runs(runs, best=True)
    with pytest.raises(ValueError, match="unknown metric.*'retrun'"):
        compare_runs(runs, ["retrun"])
    (runs[0] / "eval.json").write_text("{}")
    with pytest.raises(ValueError, match="is not a flockrl evaluation"):
        compare_runs(runs, ["return"])
    # the command: sweep folders, folders of runs and run folders, like flockrl status
    (runs[0] / "eval.json").write_text(json.dumps(res))
    assert main(["compare", str(tmp_path), "--metrics", "return,success_rate"]) == 0
    out = capsys.readouterr().out
    assert "| success_rate |" in out and "| collisions_per_1000 |" not in out
    assert main(["compare", str(runs[1]), "--metrics", "nope"]) == 2
    assert "unknown metric" in capsys.readouterr().err
    # --by: pairs for other fields, one table per field; the explanation once
    for s in (0, 1):
        fake_run(tmp_path / "abl", "matd3", s, per=False)
    assert main(["compare", str(tmp_path), str(tmp_path / "abl"), "--metrics", "return",
                 "--by", "algo,per"]) == 0
    out = capsys.readouterr().out
    assert out.count("Seed against seed") == 1 and "differ only in the field named above" in out
    assert "Differing only in the algorithm:" in out and "Differing only in `per`:" in out
    # MATD3's returns are 1.5 and 11.5 now (seed 0 got MADDPG seed 1's file above), without
    # PER 0.5 and 1.5: three wins and a tie in four pairs
    assert "| P(MATD3 (per=True) better than MATD3 (per=False)) | 0.88 [" in out
    assert main(["compare", str(tmp_path), "--by", "sede"]) == 2
    assert "no config field 'sede'" in capsys.readouterr().err


def test_each_curriculum_chain_names_its_own_seed_count() -> None:
    """The stages figure's legend gives each chain the seeds of its own stages: a chain of 3
    seeds beside one of 4 reads 3, not the report's largest count."""
    from flockrl.report.stages import chain_seed_counts, seeds_note

    parent = {"a2": "a1", "a3": "a2", "b2": "b1"}

    def root(lab: str) -> str:
        while lab in parent:
            lab = parent[lab]
        return lab

    counts = chain_seed_counts({"a1": 3, "a2": 3, "a3": 3, "b1": 4, "b2": 4}, root)
    assert counts == {"a1": {3}, "b1": {4}}
    assert seeds_note(counts["a1"]) == " (mean of 3 seeds)"
    assert seeds_note({2, 4}) == " (mean of 2–4 seeds)"  # a chain whose later stages have more
    assert seeds_note({1}) == "" and seeds_note(set()) == ""


def test_the_interval_over_seeds_covers_95_percent_with_few_seeds() -> None:
    """seed_interval (the sweep summary's, compare's and the reports' interval over seeds) on
    2000 draws of 3 seeds from N(0, 1): it holds the true mean in 95% of them (a percentile
    bootstrap of the 3 seeds does in about 75%)."""
    from flockrl.report.stats import seed_interval

    rng = np.random.default_rng(3)
    hits = [lo <= 0.0 <= hi for _, lo, hi in (seed_interval(x, "return") for x in rng.normal(size=(2000, 3)))]
    assert 0.93 <= np.mean(hits) <= 0.97


def test_the_bias_headline_takes_each_seeds_own_last_quarter(tmp_path: Path) -> None:
    """A seed with fewer measurements (a run still training) gives its own last quarter, as the
    critic_bias row does, not the last quarter of the measurements all seeds share; and a
    bias.csv without q_min (hand-made) draws no min-critic line instead of failing."""
    from flockrl.report.figures import _bias_figure
    from flockrl.report.runs import _load_runs

    runs = [fake_run(tmp_path, "matd3", s) for s in (0, 1)]
    lines = (runs[1] / "bias.csv").read_text().splitlines()
    head = lines[0].split(",")
    keep = [i for i, h in enumerate(head) if not h.startswith("q_min")]
    (runs[1] / "bias.csv").write_text("\n".join(",".join(row.split(",")[i] for i in keep)
                                                for row in lines[:7]) + "\n")  # 6 measurements
    loaded = _load_runs({"MATD3": runs})
    summary: list[str] = []
    _bias_figure(loaded, ["MATD3"], {"MATD3": "tab:blue"}, tmp_path, summary)
    # fake_run's bias is 0.7 k at measurement k: seed 0's last 2 of 10 give 6.65, seed 1's
    # last 1 of 6 gives 4.2
    half = 12.706205 * 2.45 / 2 ** 0.5 / 2 ** 0.5  # t_{.975, 1} * sd(6.65, 4.2) / sqrt(2)
    assert summary == [("MATD3: mean bias (Q - MC return) over the last quarter of each seed's "
                        "measurements (1 of 6, 2 of 10) = +5.42 [95% t-interval over 2 seeds: "
                        f"{5.425 - half:+.3g}, {5.425 + half:+.3g}; per seed: +6.65, +4.2]")]


def test_the_best_pt_marker_is_the_validation_best_pt_records(tmp_path: Path) -> None:
    """After a resume val.csv loses the rows past the checkpoint, but a best.pt written in that
    stretch stays: the marker follows best.pt's own record, not val.csv's last best row, and
    is left out where that validation's row is gone."""
    from flockrl.report.figures import _best_row
    from flockrl.report.runs import _load_runs

    run = fake_run(tmp_path, "matd3", 0)
    (run / "val.csv").write_text("episode,reward_total,success,best\n5,-9,0,1\n10,-7,0,1\n"
                                 "15,-5,0,1\n20,-6,0,0\n")

    def marker(best_episode: int | None) -> int | None:
        path = run / "checkpoints" / "best.pt"
        path.parent.mkdir(exist_ok=True)
        if best_episode is None:
            path.unlink(missing_ok=True)
        else:
            torch.save({"best": {"episode": best_episode, "score": [0.0, -7.0]}}, path)
        return _best_row(_load_runs({"MATD3": [run]})[0])

    assert marker(10) == 1  # best.pt is the one of episode 10, though 15 was marked after it
    assert marker(30) is None  # a validation the resume threw away: no marker
    assert marker(None) == 2  # no best.pt (a copied run folder): the last row marked best


def test_stages_from_different_checkpoints_of_one_source_are_apart(tmp_path: Path) -> None:
    """Warm starts from a source's final learner, its best.pt and an ep checkpoint are three
    experiments, not three seeds of one; a stage from ep0000100.pt of a 1000-episode source
    has trained 100 + 500 episodes in all, not 1500."""
    from flockrl.report.groups import load_config
    from flockrl.report.stages import _episodes_in_all

    def run(name: str, seed: int, episodes: int, init_from: str = "") -> Path:
        d = tmp_path / name
        d.mkdir()
        (d / "config.yaml").write_text(yaml.safe_dump(
            {"train": {"algo": "matd3", "seed": seed, "episodes": episodes, "init_from": init_from},
             "env": {}}))
        return d

    runs = []
    for s in (0, 1):
        src = run(f"src-s{s}", s, 1000)
        runs.append(src)
        for kind, init in (("final", str(src)), ("ep100", str(src / "checkpoints" / "ep0000100.pt")),
                           ("best", str(src / "checkpoints" / "best.pt"))):
            runs.append(run(f"ft-{kind}-s{s}", s, 500, init))
    groups = group_runs(runs)
    members = sorted(sorted(p.name for p in paths) for paths in groups.values())
    assert members == [["ft-best-s0", "ft-best-s1"], ["ft-ep100-s0", "ft-ep100-s1"],
                       ["ft-final-s0", "ft-final-s1"], ["src-s0", "src-s1"]]
    assert _episodes_in_all(load_config(tmp_path / "ft-ep100-s0")) == 600
    assert _episodes_in_all(load_config(tmp_path / "ft-final-s0")) == 1500
    # best.pt's own record says how far it had come
    (tmp_path / "src-s0" / "checkpoints").mkdir()
    torch.save({"best": {"episode": 700, "score": [0.0, -1.0]}, "counters": {"episodes": 900}},
               tmp_path / "src-s0" / "checkpoints" / "best.pt")
    assert _episodes_in_all(load_config(tmp_path / "ft-best-s0")) == 1200


def test_an_int_written_for_a_float_field_groups_with_the_float(tmp_path: Path) -> None:
    """YAML reads `gamma: 1` as an int; the run trained with 1.0, so it is the same experiment
    as a run whose config.yaml says 1.0."""
    runs = []
    for seed, gamma in ((0, 1), (1, 1.0)):
        d = tmp_path / f"r{seed}"
        d.mkdir()
        (d / "config.yaml").write_text(yaml.safe_dump(
            {"train": {"algo": "matd3", "seed": seed, "gamma": gamma}, "env": {"dt": 1}}))
        runs.append(d)
    assert list(group_runs(runs).values()) == [runs]


def test_report_by_an_env_field_compares_across_the_env_sections(tmp_path: Path) -> None:
    """Groups that differ in an env field sit in different env sections, each of which only
    compares its own groups: the pairs of --by penalty_value are compared after them."""
    runs = [fake_run(tmp_path, "matd3", s, logs=False, env={"penalty_value": pv})
            for pv in (10.0, 3.0) for s in (0, 1)]
    for r in runs:
        ev = {k: {"mean": 1.0 if "penalty_value3" in r.name else 0.0, "ci95": [0, 0]} for k in EVAL_KEYS}
        (r / "eval.json").write_text(json.dumps({**ev, "episodes": 4, "seed": 10_000}))
    md = make_report(runs, tmp_path / "rep", episodes=4, gifs=False, by=["penalty_value"]).read_text()
    assert "### Across environments" in md
    after = md.split("### Across environments")[1]
    assert "| metric | P(MATD3 (penalty_value=10) better than MATD3 (penalty_value=3)) |" in after
    assert "| return | 0.00 [0.00, 0.00], p = 0.33 |" in after


def test_report_paired_pairs_runs_by_seed_across_env_sections_and_names_a_seed_run_twice(
        tmp_path: Path) -> None:
    """--paired in the report: the pairs of --by penalty_value (in different env sections)
    paired by training seed, as compare --paired does; a copy of one run (seed 2 twice in its
    group) takes that seed out of the pairing and is named, seeds 0 and 1 are paired."""
    import shutil

    runs = [fake_run(tmp_path, "matd3", s, logs=False, env={"penalty_value": pv})
            for pv in (10.0, 3.0) for s in (0, 1, 2)]
    for r in runs:
        ret = (1.0 if "penalty_value3" in r.name else 0.0) + 0.1 * float(r.name[len("matd3-s")])
        ev = {k: {"mean": ret, "ci95": [0, 0]} for k in EVAL_KEYS}
        (r / "eval.json").write_text(json.dumps({**ev, "episodes": 4, "seed": 10_000}))
    copy = tmp_path / "copy-of-s2"
    shutil.copytree(runs[-1], copy)
    plain = make_report([*runs, copy], tmp_path / "rep", episodes=4, gifs=False,
                        by=["penalty_value"]).read_text()
    assert "Paired by training seed" not in plain
    md = make_report([*runs, copy], tmp_path / "rep2", episodes=4, gifs=False,
                     by=["penalty_value"], paired=True).read_text()
    after = md.split("### Across environments")[1]
    # every seed's difference is -1 (penalty 10 scores 0 + 0.1 s, penalty 3 1 + 0.1 s)
    row = "| MATD3 (penalty_value=10) − MATD3 (penalty_value=3) (2 seeds) |"
    cells = next(line for line in after.splitlines() if line.startswith(row))
    assert "| return | " not in cells and cells.count("-1 [-1, -1], p = 0.5") == len(EVAL_KEYS), cells
    assert f"its runs `{copy}`, `{runs[-1]}` share that training seed" in after
    # each env section holds one group: nothing to pair there, so nothing said
    assert md.count("Paired by training seed") == 1 and md.count("Left out of the paired") == 1


def test_seeds_on_other_schedules_are_interpolated_not_matched_by_position() -> None:
    """Validations every 300 and every 700 episodes share no x value: the second run is read
    at the first run's episodes inside both ranges, not its k-th value at the first's k-th."""
    from flockrl.report.figures import _aligned

    a = {"episode": np.array([300.0, 600.0, 900.0, 1200.0, 1500.0]), "v": np.array([1.0, 2.0, 3.0, 4.0, 5.0])}
    b = {"episode": np.array([700.0, 1400.0]), "v": np.array([10.0, 24.0])}
    x, ys = _aligned([a, b], lambda r: r, "episode", "v", per_agent=False)
    assert x.tolist() == [900.0, 1200.0]
    assert ys[0].tolist() == [3.0, 4.0] and ys[1].tolist() == pytest.approx([14.0, 20.0])
    # shared x values: matched exactly, as before
    x, ys = _aligned([a, {"episode": np.array([600.0, 900.0]), "v": np.array([7.0, 8.0])}],
                     lambda r: r, "episode", "v", per_agent=False)
    assert x.tolist() == [600.0, 900.0] and ys[1].tolist() == [7.0, 8.0]
