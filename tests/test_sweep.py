"""Sweeps: grid expansion, the seed statistics, a local Ray Tune sweep end to end, resume."""

import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from flockrl.report.stats import metric_range
from flockrl.stats import format_number, iqm, stratified_bootstrap_ci
from flockrl.sweep import expand, load_spec, summary, summary_markdown


def test_grid_expansion_routes_fields_and_names_trials() -> None:
    spec = {"preset": "quick", "algos": ["matd3", "maddpg"], "seeds": [0, 1, 2],
            "grid": {"lr_actor": [0.01, 0.001], "agents": [5, 9], "per": [True, False]},
            "train": {"episodes": 10}, "env": {"obstacles": 3}}
    trials = expand(spec)
    assert len(trials) == 2 * 2 * 2 * 2 * 3
    t = trials[0]
    assert t.name == "matd3-lr_actor=0.01-n_agents=5-per=True-s0"
    assert t.config_name == "matd3-lr_actor=0.01-n_agents=5-per=True"
    assert t.train["lr_actor"] == 0.01 and t.train["per"] is True and t.train["seed"] == 0
    assert t.train["episodes"] == 10 and t.train["algo"] == "matd3"
    assert t.env == {"n_agents": 5, "n_obstacles": 3}
    assert len({x.config_name for x in trials}) == 16  # seeds share a config name
    assert {x.train["algo"] for x in trials} == {"matd3", "maddpg"}


def test_variants_are_one_factor_at_a_time_and_combine_with_the_grid() -> None:
    spec = {"preset": "quick", "algos": ["matd3"], "seeds": [0, 1],
            "variants": [{}, {"per": False}, {"target_noise": 0.0, "obstacles": 2}],
            "grid": {"lr_actor": [0.01, 0.001]}}
    trials = expand(spec)
    assert len(trials) == 3 * 2 * 2
    names = sorted({t.config_name for t in trials})
    assert names == sorted(["matd3-lr_actor=0.01", "matd3-lr_actor=0.001",
                            "matd3-per=False-lr_actor=0.01", "matd3-per=False-lr_actor=0.001",
                            "matd3-target_noise=0.0-n_obstacles=2-lr_actor=0.01",
                            "matd3-target_noise=0.0-n_obstacles=2-lr_actor=0.001"])
    by_name = {t.name: t for t in trials}
    base = by_name["matd3-lr_actor=0.01-s0"]
    assert "per" not in base.train and base.env == {}  # the unchanged configuration
    assert by_name["matd3-per=False-lr_actor=0.01-s1"].train["per"] is False
    assert by_name["matd3-target_noise=0.0-n_obstacles=2-lr_actor=0.001-s0"].env == {"n_obstacles": 2}
    with pytest.raises(ValueError, match="variants"):
        expand({"variants": {"per": False}})
    with pytest.raises(ValueError, match="bogus"):
        expand({"variants": [{"bogus": 1}]})


def test_bad_sweep_specs_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="bogus"):
        expand({"grid": {"bogus": [1]}})
    with pytest.raises(ValueError, match="non-empty list"):
        expand({"grid": {"lr_actor": 0.1}})
    with pytest.raises(ValueError, match="duplicate"):
        expand({"seeds": [0, 0]})
    p = tmp_path / "s.yaml"
    p.write_text("algoz: [matd3]\n")
    with pytest.raises(ValueError, match="algoz"):
        load_spec(p)


@pytest.mark.parametrize("spec, match", [
    ({"train": {"seed": 7}}, "'seed'.*'seeds' list"),
    ({"grid": {"seed": [1, 2]}}, "'seed'.*'seeds' list"),
    ({"variants": [{}, {"seed": 3}]}, "'seed'.*'seeds' list"),
    ({"stages": [{"name": "a"}, {"name": "b", "seed": 1}]}, "'seed'.*'seeds' list"),
    ({"env": {"agents": 5, "n_agents": 9}}, "field 'n_agents' twice"),
    ({"grid": {"obstacles": [1], "n_obstacles": [2]}}, "field 'n_obstacles' twice"),
])
def test_a_seed_outside_seeds_or_a_field_named_twice_is_refused(spec, match) -> None:
    """Each trial's seed comes from ``seeds`` and overwrote any other; two configurations
    differing only there were the same run twice. ``agents`` beside ``n_agents`` kept one of
    the two values silently."""
    with pytest.raises(ValueError, match=match):
        expand({"algos": ["matd3"], "seeds": [0], **spec})


def test_trial_resources_relative_paths_and_the_concurrency_default(tmp_path: Path, monkeypatch) -> None:
    """A CUDA trial reserves a GPU (a cluster then places it on a node with one); a relative
    init_from is made absolute on the driver, as Ray runs each trial in its own working folder;
    without --max-concurrent the limit is left to Ray's resources, not the driver's cores."""
    from flockrl.sweep import Trial, _trial_config, trial_resources

    def bundles(device: str | None) -> list:
        train = {} if device is None else {"device": device}
        return trial_resources({"trial": {"train": train}}).bundles

    assert bundles(None) == bundles("cpu") == [{"CPU": 1}]
    assert bundles("cuda") == bundles("cuda:1") == [{"CPU": 1, "GPU": 1}]
    monkeypatch.chdir(tmp_path)
    cfg = _trial_config(Trial("t-s0", "t", {"init_from": "runs/src"}), tmp_path / "sw")
    assert cfg["train"]["init_from"] == str(tmp_path.resolve() / "runs" / "src")
    chained = _trial_config(Trial("t-b-s0", "t-b", {}, after="t-a-s0"), tmp_path / "sw")
    assert chained["train"]["init_from"] == str(tmp_path / "sw" / "trials" / "t-a-s0")

    import sys

    import flockrl.sweep as sweep_mod
    from flockrl.sweep import run_sweep

    tune = _FakeTune()
    inits: list = []
    ray = SimpleNamespace(tune=tune, is_initialized=lambda: False, init=lambda **kw: inits.append(kw))
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setitem(sys.modules, "ray.tune", tune)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(sweep_mod, "run_trial", lambda config: _fake_eval(Path(config["trial"]["dir"]), 1.0))
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"algos": ["matd3"], "seeds": [0, 1]}))
    run_sweep(spec, tmp_path / "out")
    assert tune.experiments[0]["max_concurrent"] is None and tune.resources == [trial_resources]
    assert inits[0]["address"] == "local"  # its own Ray, not a `ray start` cluster of the machine


def test_a_stage_stopped_without_errors_does_not_start_the_next(tmp_path: Path, monkeypatch) -> None:
    """Ctrl+C reaches only Ray's driver; Tune then returns its stopped trials without errors.
    The next stage must not start from the unfinished trial's latest.pt: the sweep stops,
    naming it, and a resume finishes it first."""
    import sys

    import flockrl.sweep as sweep_mod
    from flockrl.sweep import TrialsFailed, run_sweep

    tune = _FakeTune()
    ray = SimpleNamespace(tune=tune, is_initialized=lambda: True, init=lambda **kw: None)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setitem(sys.modules, "ray.tune", tune)
    started: list[str] = []

    def stopped(config: dict) -> dict:  # stage a's seed 1 stops at a checkpoint; the rest finish
        t = config["trial"]
        started.append(t["name"])
        if t["name"] == "matd3-a-s1":
            (Path(t["dir"]) / "checkpoints").mkdir(parents=True)
            (Path(t["dir"]) / "checkpoints" / "latest.pt").write_bytes(b"")
        else:
            _fake_eval(Path(t["dir"]), 1.0)
        return {}

    monkeypatch.setattr(sweep_mod, "run_trial", stopped)
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"algos": ["matd3"], "seeds": [0, 1],
                                    "stages": [{"name": "a"}, {"name": "b"}]}))
    with pytest.raises(TrialsFailed, match=r"stage 1 stopped with trials not finished: \['matd3-a-s1'\]"):
        run_sweep(spec, tmp_path / "sw")
    assert started == ["matd3-a-s0", "matd3-a-s1"]  # stage b never started


def test_an_evaluated_sweep_keeps_its_evaluate_block(tmp_path: Path) -> None:
    """A spec that adds a seed but evaluates otherwise would put evaluations of 1000 episodes
    and of 10 into one summary row: refused once any trial has its eval.json (not before)."""
    from flockrl.sweep import _check_extends

    base = {"algos": ["matd3"], "seeds": [0], "evaluate": {"episodes": 1000}}
    other = {**base, "seeds": [0, 1], "evaluate": {"episodes": 10, "seed": 0}}
    (tmp_path / "trials" / "matd3-s0" / "checkpoints").mkdir(parents=True)
    (tmp_path / "trials" / "matd3-s0" / "checkpoints" / "latest.pt").write_bytes(b"")
    _check_extends(base, other, tmp_path)  # started, not evaluated: nothing to mix yet
    _fake_eval(tmp_path / "trials" / "matd3-s0", 1.0)
    with pytest.raises(ValueError, match=r"evaluates with \{'episodes': 10, 'seed': 0\}.*mix"):
        _check_extends(base, other, tmp_path)
    _check_extends(base, {**base, "seeds": [0, 1], "evaluate": {"episodes": 1000, "seed": 10000}},
                   tmp_path)  # the defaults spelled out are the same evaluation


def test_shipped_sweep_files_expand() -> None:
    root = Path(__file__).resolve().parents[1] / "sweeps"
    sizes = {name: len(expand(load_spec(root / f"{name}.yaml"))) for name in ("paper", "ablation", "ablation-quick", "quick", "curriculum")}
    assert sizes == {"paper": 10, "ablation": 24, "ablation-quick": 18, "quick": 4, "curriculum": 6}
    for path in root.glob("*.yaml"):  # every shipped sweep is valid
        assert expand(load_spec(path)), path.name


def test_iqm_and_stratified_bootstrap_against_hand_values() -> None:
    assert iqm([1, 2, 3, 4]) == pytest.approx(2.5)  # middle two of four
    assert iqm([5, 1, 100, 2, 3, 4, -50, 6]) == pytest.approx(3.5)  # (2+3+4+5)/4
    assert iqm([1, 2, 30]) == pytest.approx(11.0)  # 3 values: int(0.75) = 0 trimmed
    lo, hi = stratified_bootstrap_ci({"a": [2.0, 2.0, 2.0]}, np.mean)
    assert lo == hi == 2.0
    # strata keep their sizes: task b's single run is in every resample, so the pooled mean
    # of a={0,0,0,1} and b={10} lies in [10/5, 14/5]
    lo, hi = stratified_bootstrap_ci({"a": [0, 0, 0, 1], "b": [10]}, np.mean, n_boot=500)
    assert 2.0 <= lo <= hi <= 2.8
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 1.0, 200)
    lo, hi = stratified_bootstrap_ci({"t": x}, np.mean)
    assert lo < x.mean() < hi
    # the normal interval of a mean, +- 1.96 s / sqrt(n), to within the resampling noise
    # (measured 0.5%)
    assert hi - lo == pytest.approx(2 * 1.959964 * x.std(ddof=1) / 200 ** 0.5, rel=0.05)
    # two strata of 100: resampled within each, the pooled mean varies by
    # sqrt(100 var_a + 100 var_b) / 200 only (measured 1.7% off); resampling the pooled 200
    # would add the spread between the strata (means 0 and 10) and double the width
    a, b = rng.normal(0.0, 1.0, 100), rng.normal(10.0, 3.0, 100)
    lo, hi = stratified_bootstrap_ci({"a": a, "b": b}, np.mean)
    sd = np.sqrt(100 * a.var(ddof=1) + 100 * b.var(ddof=1)) / 200
    assert hi - lo == pytest.approx(2 * 1.959964 * sd, rel=0.06)


def test_summary_aggregates_seeds(tmp_path: Path) -> None:
    spec = {"algos": ["matd3"], "seeds": [0, 1, 2], "grid": {"lr_actor": [0.01, 0.001]}}
    (tmp_path / "sweep.yaml").write_text(yaml.safe_dump(spec))
    import json

    from flockrl.evaluate import EVAL_KEYS

    for t in expand(spec):
        d = tmp_path / "trials" / t.name
        d.mkdir(parents=True)
        base = 1.0 if t.train["lr_actor"] == 0.01 else -1.0
        ev = {k: {"mean": base + t.train["seed"], "ci95": [0, 0]} for k in EVAL_KEYS}
        (d / "eval.json").write_text(json.dumps(ev))
    text = summary(tmp_path)
    agg = json.loads((tmp_path / "summary.json").read_text())
    assert agg["ranked"] == ["matd3-lr_actor=0.01", "matd3-lr_actor=0.001"]
    r = agg["configs"]["matd3-lr_actor=0.01"]["return"]
    assert r["mean"] == pytest.approx(2.0) and r["iqm"] == pytest.approx(2.0)
    half = 4.302653 / np.sqrt(3)  # t_{0.975, 2} * sd(1, 2, 3) / sqrt(3): wider than the seeds
    assert r["ci95"] == pytest.approx([2.0 - half, 2.0 + half], rel=1e-4)
    assert "| 1 | matd3-lr_actor=0.01 | 3 |" in text
    assert "best" not in agg and "best.pt" not in text  # no trial validated

    # trials with a best.pt: a second table over their eval_best.json, in the first one's order
    for t in expand(spec):
        base = 5.0 if t.train["lr_actor"] == 0.001 else 0.0
        ev = {k: {"mean": base + t.train["seed"], "ci95": [0, 0]} for k in EVAL_KEYS}
        (tmp_path / "trials" / t.name / "eval_best.json").write_text(json.dumps(ev))
    text = summary(tmp_path)
    agg = json.loads((tmp_path / "summary.json").read_text())
    assert agg["best"]["matd3-lr_actor=0.001"]["return"]["mean"] == pytest.approx(6.0)
    assert agg["configs"]["matd3-lr_actor=0.001"]["return"]["mean"] == pytest.approx(0.0)
    final_table, best_table = text.split("best.pt")
    assert "| 1 | matd3-lr_actor=0.01 | 3 |" in final_table
    assert best_table.index("| 1 | matd3-lr_actor=0.01 | 3 | 1 [") < best_table.index("| 2 | matd3-lr_actor=0.001 | 3 | 6 [")
    # summary.md renders again from summary.json alone (how committed summaries are redone)
    assert summary_markdown(agg) == text == (tmp_path / "summary.md").read_text()
    del agg["best"]
    assert "best.pt" not in summary_markdown(agg)


TINY = {"episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500, "learning_starts": 40,
        "train_every": 10, "tensorboard": False, "bias_every": 8, "bias_worlds": 2, "num_units": 16,
        "checkpoint_every": 4}


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    # address="local": a cluster of its own, even where `ray start` runs one on this machine
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    yield ray
    ray.shutdown()


def test_local_sweep_end_to_end_and_resume(tmp_path: Path, ray_local) -> None:
    from flockrl.sweep import run_sweep
    from flockrl.train import Trainer, resolve_config

    env = {"n_agents": 3, "n_obstacles": 2, "max_steps": 10}
    spec = {"algos": ["matd3"], "seeds": [0, 1], "train": TINY, "env": env, "evaluate": {"episodes": 8}}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "sweep"
    # trial s1 was interrupted earlier: checkpoint at episode 4, rows up to 6 written after it
    cfg, env_cfg = resolve_config(None, {**TINY, "seed": 1, "progress": False}, env)
    t = Trainer(cfg, env_cfg, out / "trials" / "matd3-s1")
    while t.episodes < 4:
        t.step()
    t.save("latest")
    while t.episodes < 6:
        t.step()
    t.metrics.flush()
    t._lock.close()  # killed: the process and its lock are gone, the logs stay as they are
    out.mkdir(exist_ok=True)
    (out / "sweep.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))

    dirs = run_sweep(None, out, max_concurrent=2, resume=True)
    assert [d.name for d in dirs] == ["matd3-s0", "matd3-s1"]
    for d in dirs:
        assert (d / "checkpoints" / "final.pt").exists() and (d / "eval.json").exists()
        best = json.loads((d / "eval_best.json").read_text())  # the validated best.pt, too
        assert best["checkpoint"].endswith("best.pt") and best["episodes"] == 8
        eps = [int(line.split(",")[0]) for line in (d / "metrics.csv").read_text().splitlines()[1:]]
        assert eps == list(range(1, 9)), d.name  # every episode once, the resumed trial too
    assert "matd3" in (out / "summary.md").read_text()

    # a finished sweep resumes to nothing: no trial is recomputed
    stamps = [(d / "metrics.csv").stat().st_mtime_ns for d in dirs]
    run_sweep(None, out, resume=True)
    assert [(d / "metrics.csv").stat().st_mtime_ns for d in dirs] == stamps


def test_fresh_sweep_refuses_a_different_sweep_folder(tmp_path: Path) -> None:
    from flockrl.sweep import run_sweep

    out = tmp_path / "sw"
    out.mkdir()
    (out / "sweep.yaml").write_text(yaml.safe_dump({"seeds": [0]}))
    _fake_eval(out / "trials" / "matd3-s0", 1.0)  # its trial ran: it may not be dropped
    p = tmp_path / "other.yaml"
    p.write_text(yaml.safe_dump({"seeds": [1]}))
    with pytest.raises(ValueError, match="different sweep"):
        run_sweep(p, out)


def test_a_sweep_folder_can_be_extended_but_not_changed(tmp_path: Path) -> None:
    from flockrl.sweep import _check_extends

    base = {"algos": ["matd3"], "seeds": [1, 2], "train": {"episodes": 100},
            "stages": [{"name": "soft", "penalty_value": 1.0}, {"name": "paper"}]}
    more = {**base, "algos": ["matd3", "maddpg"], "seeds": [1, 2, 3],
            "stages": [*base["stages"], {"name": "longer", "episodes": 200}]}
    for t in expand(base):  # every trial has started (a trial still new may change)
        (tmp_path / "trials" / t.name / "checkpoints").mkdir(parents=True)
        (tmp_path / "trials" / t.name / "checkpoints" / "latest.pt").write_bytes(b"")
    _check_extends(base, more, tmp_path)  # only adds trials: accepted
    with pytest.raises(ValueError, match="trial 'matd3-soft-s2' is not in the new spec"):
        _check_extends(base, {**base, "seeds": [1]}, tmp_path)
    # more episodes for the first stage: its next stage has started from it as it was
    with pytest.raises(ValueError, match="trial 'matd3-soft-s1' further, but its next stage "
                                         "'matd3-paper-s1' has started"):
        _check_extends(base, {**base, "train": {"episodes": 200}}, tmp_path)
    # more for the last stage alone: those trials are trained further
    _check_extends(base, {**base, "stages": [base["stages"][0],
                                             {"name": "paper", "episodes": 300}]}, tmp_path)
    with pytest.raises(ValueError, match="trains its trial 'matd3-paper-s1' for 50 episodes, the "
                                         "sweep for 100"):
        _check_extends(base, {**base, "stages": [base["stages"][0],
                                                 {"name": "paper", "episodes": 50}]}, tmp_path)
    # episodes and anything else at once is a change, not an extension
    with pytest.raises(ValueError, match="changes the settings of its trial 'matd3-paper-s1'"):
        _check_extends(base, {**base, "stages": [base["stages"][0], {
            "name": "paper", "episodes": 300, "lr_actor": 0.001}]}, tmp_path)
    # a stage inserted before an existing one changes where that one starts from
    inserted = {**base, "stages": [base["stages"][0], {"name": "mid"}, base["stages"][1]]}
    with pytest.raises(ValueError, match="changes the settings of its trial 'matd3-paper-s1'"):
        _check_extends(base, inserted, tmp_path)


def test_dry_run_lists_each_trials_state_and_writes_nothing(tmp_path: Path, capsys) -> None:
    from flockrl.cli import main
    from flockrl.sweep import plan

    spec = {"algos": ["matd3"], "seeds": [1, 2], "stages": [{"name": "a"}, {"name": "b"}]}
    out = tmp_path / "sw"
    (out / "trials" / "matd3-a-s1" / "checkpoints").mkdir(parents=True)
    (out / "trials" / "matd3-a-s1" / "checkpoints" / "final.pt").write_bytes(b"")
    (out / "trials" / "matd3-a-s1" / "eval.json").write_text("{}")
    (out / "trials" / "matd3-b-s1" / "checkpoints").mkdir(parents=True)
    (out / "trials" / "matd3-b-s1" / "checkpoints" / "latest.pt").write_bytes(b"")
    (out / "trials" / "matd3-a-s2" / "checkpoints").mkdir(parents=True)  # trained, not evaluated
    (out / "trials" / "matd3-a-s2" / "checkpoints" / "final.pt").write_bytes(b"")
    (out / "sweep.yaml").write_text(yaml.safe_dump(spec))
    bigger = tmp_path / "bigger.yaml"
    bigger.write_text(yaml.safe_dump({**spec, "seeds": [1, 2, 3]}))
    states = {t.name: state for t, state in plan(bigger, out)}
    assert states == {"matd3-a-s1": "done", "matd3-b-s1": "resume", "matd3-a-s2": "resume",
                      "matd3-b-s2": "new", "matd3-a-s3": "new", "matd3-b-s3": "new"}
    assert main(["sweep", str(bigger), "--out", str(out), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "resume  stage 2  matd3-b-s1" in printed and "3 new, 2 to resume, 1 done" in printed
    assert yaml.safe_load((out / "sweep.yaml").read_text()) == spec  # nothing written
    narrower = tmp_path / "narrower.yaml"
    narrower.write_text(yaml.safe_dump({**spec, "seeds": [2]}))
    with pytest.raises(ValueError, match="trial 'matd3-a-s1' is not in the new spec"):
        plan(narrower, out)


def test_only_selects_trials_with_the_stages_they_start_from(tmp_path: Path, capsys) -> None:
    from flockrl.cli import main
    from flockrl.sweep import plan

    spec = {"algos": ["matd3", "maddpg"], "seeds": [1, 2], "stages": [{"name": "a"}, {"name": "b"}]}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "sw"

    def chosen(*only: str) -> list[str]:
        return [t.name for t, _ in plan(path, out, only=list(only))]

    assert chosen("*-s2") == ["matd3-a-s2", "matd3-b-s2", "maddpg-a-s2", "maddpg-b-s2"]
    # a later stage brings the stage it starts from; the order stays the sweep's
    assert chosen("maddpg-b-s1", "matd3-a-*") == ["matd3-a-s1", "matd3-a-s2", "maddpg-a-s1",
                                                 "maddpg-b-s1"]
    assert len(chosen()) == 8  # no pattern: every trial
    with pytest.raises(ValueError, match=r"--only 'td3-\*' matches no trial of this sweep; "
                                         "its trials are matd3-a-s1, matd3-b-s1"):
        chosen("td3-*")
    assert main(["sweep", str(path), "--out", str(out), "--dry-run", "--only", "*-b-s1"]) == 0
    printed = capsys.readouterr().out
    assert "new     stage 2  maddpg-b-s1" in printed and "matd3-a-s2" not in printed
    assert "4 trials selected by --only in" in printed
    assert not out.exists()


def test_sweep_and_report_from_the_command_line(tmp_path: Path, ray_local) -> None:
    from flockrl.cli import main

    spec = {"algos": ["matd3", "maddpg"], "seeds": [0], "train": TINY,
            "env": {"n_agents": 3, "n_obstacles": 2, "max_steps": 10}, "evaluate": {"episodes": 8}}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "sweep"
    # part of the sweep first (--only), then the rest into the same folder
    assert main(["sweep", str(path), "--out", str(out), "--only", "matd3-*"]) == 0
    assert sorted(p.name for p in (out / "trials").iterdir()) == ["matd3-s0"]
    stamp = (out / "trials" / "matd3-s0" / "metrics.csv").stat().st_mtime_ns
    assert main(["sweep", str(path), "--out", str(out), "--max-concurrent", "2"]) == 0
    assert (out / "trials" / "maddpg-s0" / "eval.json").exists()
    assert (out / "trials" / "matd3-s0" / "metrics.csv").stat().st_mtime_ns == stamp  # kept
    assert main(["report", str(out), "--out", str(tmp_path / "rep"), "--episodes", "8", "--no-gif"]) == 0
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "Sweep summary" in text and "maddpg" in text and "reward_total.png" in text
    assert main(["sweep"]) == 2  # neither a sweep file nor --resume


def test_stages_chain_each_config_and_seed() -> None:
    spec = {"algos": ["matd3"], "seeds": [1, 2], "grid": {"lr_actor": [0.01, 0.001]},
            "env": {"obstacles": 3},
            "stages": [{"name": "soft", "penalty_value": 1.0, "episodes": 100}, {}]}
    trials = expand(spec)
    assert len(trials) == 2 * 2 * 2
    by_name = {t.name: t for t in trials}
    soft = by_name["matd3-lr_actor=0.01-soft-s1"]
    paper = by_name["matd3-lr_actor=0.01-stage2-s1"]
    assert soft.stage == 0 and soft.after is None and soft.config_name == "matd3-lr_actor=0.01-soft"
    assert soft.env == {"n_obstacles": 3, "penalty_value": 1.0} and soft.train["episodes"] == 100
    assert paper.stage == 1 and paper.after == soft.name  # same config, same seed
    assert paper.env == {"n_obstacles": 3} and "episodes" not in paper.train
    assert by_name["matd3-lr_actor=0.001-stage2-s2"].after == "matd3-lr_actor=0.001-soft-s2"
    # every stage comes after the stage it starts from
    order = [t.name for t in trials]
    assert all(order.index(t.after) < order.index(t.name) for t in trials if t.after)
    assert [t.name for t in expand({"seeds": [0]})] == ["matd3-s0"]  # no stages: as before


@pytest.mark.parametrize(("stages", "match"), [
    ({"name": "a"}, "non-empty list"),
    ([], "non-empty list"),
    ([{"name": "a b"}], "name must be"),
    ([{"name": "a"}, {"name": "a"}], "distinct names"),
    ([{"init_from": "runs/x"}], "init_from is set by the sweep"),
    ([{"bogus": 1}], "bogus"),
])
def test_bad_stages_name_the_problem(stages, match) -> None:
    with pytest.raises(ValueError, match=match):
        expand({"stages": stages})


def test_staged_sweep_starts_each_stage_from_the_previous_one(tmp_path: Path, ray_local) -> None:
    from flockrl.report import group_runs
    from flockrl.sweep import run_sweep
    from flockrl.train import load_run_config

    env = {"n_agents": 3, "n_obstacles": 2, "max_steps": 10}
    spec = {"algos": ["matd3"], "seeds": [0], "train": TINY, "env": env, "evaluate": {"episodes": 8},
            "stages": [{"name": "soft", "penalty_value": 1.0}, {"name": "paper"}]}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "sweep"
    dirs = run_sweep(path, out, max_concurrent=2)
    assert [d.name for d in dirs] == ["matd3-soft-s0", "matd3-paper-s0"]
    soft_cfg, soft_env = load_run_config(dirs[0])
    paper_cfg, paper_env = load_run_config(dirs[1])
    assert soft_cfg.init_from == "" and soft_env.penalty_value == 1.0
    assert Path(paper_cfg.init_from) == out.resolve() / "trials" / "matd3-soft-s0"
    assert paper_env.penalty_value == 10.0
    text = (out / "summary.md").read_text()
    assert "matd3-soft" in text and "matd3-paper" in text
    assert list(group_runs(dirs)) == ["MATD3 (penalty_value=1, stage 1)",
                                      "MATD3 (penalty_value=10, stage 2)"]


def test_expansion_order_names_precedence_and_chaining_against_nested_loops() -> None:
    """Oracle: the documented expansion written out as plain nested loops, algorithms ×
    variants × grid points × seeds × stages, each layer's settings over the one before
    (preset < train < algorithm < variant < grid point < stage), the seed from ``seeds``
    (set anywhere else it is refused)."""
    spec = {"preset": "quick", "algos": ["matd3", "maddpg"], "seeds": [3, 1],
            "variants": [{}, {"per": False, "obstacles": 4}],
            "grid": {"lr_actor": [0.01, 0.001], "agents": [5, 7]},
            "train": {"episodes": 200, "batch_size": 64},
            "env": {"obstacles": 2, "max_steps": 50},
            "stages": [{"name": "soft", "penalty_value": 1.0, "episodes": 100, "obstacles": 0},
                       {"name": "paper", "batch_size": 32, "lr_actor": 0.5}]}
    preset = {"episodes": 5000, "checkpoint_every": 1000, "bias_worlds": 16}  # PRESETS["quick"]
    variants = [("", {}, {}), ("-per=False-n_obstacles=4", {"per": False}, {"n_obstacles": 4})]
    stages = [("soft", {"episodes": 100}, {"penalty_value": 1.0, "n_obstacles": 0}),
              ("paper", {"batch_size": 32, "lr_actor": 0.5}, {})]
    want = []
    for algo in ("matd3", "maddpg"):
        for v_name, v_train, v_env in variants:
            for lr in (0.01, 0.001):
                for agents in (5, 7):
                    config = f"{algo}{v_name}-lr_actor={lr}-n_agents={agents}"
                    for seed in (3, 1):
                        for k, (stage, s_train, s_env) in enumerate(stages):
                            train = {**preset, **spec["train"], "algo": algo, **v_train,
                                     "lr_actor": lr, **s_train, "seed": seed}
                            env = {"n_obstacles": 2, "max_steps": 50, **v_env, "n_agents": agents,
                                   **s_env}
                            after = None if k == 0 else f"{config}-soft-s{seed}"
                            want.append((f"{config}-{stage}-s{seed}", f"{config}-{stage}", k,
                                         after, train, env))
    got = [(t.name, t.config_name, t.stage, t.after, t.train, t.env) for t in expand(spec)]
    assert len(got) == 2 * 2 * 4 * 2 * 2
    assert [g[0] for g in got] == [w[0] for w in want]  # the order first, for a readable diff
    assert got == want


class _FakeTune:
    """Just enough of ``ray.tune`` for :func:`run_sweep`: ``Tuner.fit`` runs the trainable on
    each grid value in turn, in-process, and records what each Tune experiment was given.

    The trials named in ``fail`` do not run: their results carry the exception given, as Ray's
    Result of a trial that raised before it reported anything (no metrics, so no config; the
    trial's Ray folder with its params.json and error.txt). With ``reverse`` the results come
    back last trial first: Ray's result grid promises no order."""

    def __init__(self, fail: dict[str, Exception] | None = None, reverse: bool = False) -> None:
        self.experiments: list[dict] = []
        self.fail = fail or {}
        self.reverse = reverse
        tune = self

        class Tuner:
            def __init__(self, trainable, param_space, tune_config, run_config) -> None:
                self.trainable, self.space, self.run_config = trainable, param_space, run_config
                self.tune_config = tune_config

            def fit(self) -> list:
                trials = self.space["trial"]["grid_search"]
                tune.experiments.append({"name": self.run_config.name,
                                         "storage": self.run_config.storage_path,
                                         "trials": [t["name"] for t in trials],
                                         "max_concurrent": self.tune_config.max_concurrent_trials})
                results = []
                for i, t in enumerate(trials):
                    config = {"trial": t, "evaluate": self.space["evaluate"]}
                    if t["name"] not in tune.fail:
                        self.trainable(config)
                        results.append(SimpleNamespace(error=None, config=config))
                        continue
                    d = Path(self.run_config.storage_path) / self.run_config.name / f"run_trial_{i:05d}"
                    d.mkdir(parents=True)
                    (d / "params.json").write_text(json.dumps(config))
                    (d / "error.txt").write_text(str(tune.fail[t["name"]]))
                    results.append(SimpleNamespace(error=tune.fail[t["name"]], config=None, path=str(d)))
                return results[::-1] if tune.reverse else results

        self.Tuner = Tuner
        self.resources: list = []
        self.with_resources = lambda fn, resources: (self.resources.append(resources), fn)[1]
        self.grid_search = lambda values: {"grid_search": list(values)}
        self.TuneConfig = lambda **kw: SimpleNamespace(**kw)
        self.RunConfig = lambda **kw: SimpleNamespace(**kw)


def _fake_eval(d: Path, value: float) -> None:
    from flockrl.evaluate import EVAL_KEYS

    (d / "checkpoints").mkdir(parents=True, exist_ok=True)
    (d / "checkpoints" / "final.pt").write_bytes(b"")
    (d / "eval.json").write_text(json.dumps({k: {"mean": value, "ci95": [value, value]}
                                             for k in EVAL_KEYS}))


def test_run_sweep_runs_stage_after_stage_and_skips_what_is_done(tmp_path: Path, monkeypatch) -> None:
    """The schedule of a resumed, then extended, two-stage sweep against a hand-made one:
    which trials each Tune experiment gets (done ones never), in which stage, and where each
    stage-2 trial starts from (its own seed's stage-1 trial, finished by then). Ray is replaced
    by an in-process stand-in and run_trial by one that records its calls and marks the trial
    done, so nothing trains."""
    import sys

    import flockrl.sweep as sweep_mod
    from flockrl.sweep import run_sweep

    tune = _FakeTune()
    ray = SimpleNamespace(tune=tune, is_initialized=lambda: True, init=lambda **kw: None)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setitem(sys.modules, "ray.tune", tune)
    out = (tmp_path / "sw").resolve()
    calls: list[dict] = []

    def fake_trial(config: dict) -> dict:
        t = config["trial"]
        src = t["train"].get("init_from")
        calls.append({"name": t["name"], "dir": t["dir"], "init_from": src,
                      "source_done": src is not None and (Path(src) / "eval.json").is_file()
                      and (Path(src) / "checkpoints" / "final.pt").is_file(),
                      "evaluate": config["evaluate"], "seed": t["train"]["seed"]})
        stage_value = {"a": 10.0, "b": 20.0}[t["name"].split("-")[1]]
        _fake_eval(Path(t["dir"]), stage_value + t["train"]["seed"])
        return {}

    monkeypatch.setattr(sweep_mod, "run_trial", fake_trial)
    spec = {"algos": ["matd3"], "seeds": [1, 2], "stages": [{"name": "a"}, {"name": "b"}],
            "evaluate": {"episodes": 7, "seed": 5}}
    (out / "trials").mkdir(parents=True)
    (out / "sweep.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    _fake_eval(out / "trials" / "matd3-a-s1", 11.0)  # done
    (out / "trials" / "matd3-b-s1" / "checkpoints").mkdir(parents=True)  # interrupted: resume
    (out / "trials" / "matd3-b-s1" / "checkpoints" / "latest.pt").write_bytes(b"")
    (out / "trials" / "matd3-a-s2" / "checkpoints").mkdir(parents=True)  # trained, not evaluated
    (out / "trials" / "matd3-a-s2" / "checkpoints" / "final.pt").write_bytes(b"")

    dirs = run_sweep(None, out, resume=True)
    trials = out / "trials"
    assert dirs == [trials / n for n in ("matd3-a-s1", "matd3-b-s1", "matd3-a-s2", "matd3-b-s2")]
    assert [(e["name"].rsplit("-", 1)[1], e["trials"]) for e in tune.experiments] == [
        ("stage1", ["matd3-a-s2"]), ("stage2", ["matd3-b-s1", "matd3-b-s2"])]
    assert all(e["storage"] == str(out / "ray") for e in tune.experiments)
    assert [(c["name"], c["init_from"], c["seed"]) for c in calls] == [
        ("matd3-a-s2", None, 2),
        ("matd3-b-s1", str(trials / "matd3-a-s1"), 1),
        ("matd3-b-s2", str(trials / "matd3-a-s2"), 2)]
    assert [c["source_done"] for c in calls[1:]] == [True, True]
    assert all(c["evaluate"] == {"episodes": 7, "seed": 5} and c["dir"] == str(trials / c["name"])
               for c in calls)
    agg = json.loads((out / "summary.json").read_text())
    assert agg["ranked"] == ["matd3-b", "matd3-a"]  # stage b's returns 21, 22; a's 11, 12
    assert agg["configs"]["matd3-a"]["return"]["mean"] == pytest.approx(11.5)
    assert agg["configs"]["matd3-b"]["return"]["mean"] == pytest.approx(21.5)

    # resuming a finished sweep starts no Tune experiment at all
    tune.experiments.clear()
    calls.clear()
    run_sweep(None, out, resume=True)
    assert tune.experiments == [] and calls == []

    # extended by a seed: only its two trials run, stage by stage
    bigger = tmp_path / "bigger.yaml"
    bigger.write_text(yaml.safe_dump({**spec, "seeds": [1, 2, 3]}))
    dirs = run_sweep(bigger, out)
    assert len(dirs) == 6
    assert [e["trials"] for e in tune.experiments] == [["matd3-a-s3"], ["matd3-b-s3"]]
    assert [(c["name"], c["init_from"]) for c in calls] == [
        ("matd3-a-s3", None), ("matd3-b-s3", str(trials / "matd3-a-s3"))]
    assert yaml.safe_load((out / "sweep.yaml").read_text())["seeds"] == [1, 2, 3]


def test_a_trial_trained_further_is_evaluated_again_not_summarised_stale(tmp_path: Path) -> None:
    """A trial folder extended after its evaluation (``flockrl train --resume --episodes``)
    holds a final.pt newer than its eval.json: the sweep resumes it (to evaluate it again) and
    its summary leaves the old evaluation out, with a warning naming it."""
    import os

    from flockrl.evaluate import EVAL_KEYS
    from flockrl.sweep import _trial_state

    spec = {"algos": ["matd3"], "seeds": [0, 1]}
    (tmp_path / "sweep.yaml").write_text(yaml.safe_dump(spec))
    dirs = []
    for t in expand(spec):
        d = tmp_path / "trials" / t.name
        (d / "checkpoints").mkdir(parents=True)
        (d / "checkpoints" / "final.pt").write_bytes(b"")
        (d / "eval.json").write_text(json.dumps(
            {k: {"mean": float(t.train["seed"]), "ci95": [0, 0]} for k in EVAL_KEYS}))
        dirs.append(d)
    assert [_trial_state(d) for d in dirs] == ["done", "done"]
    later = (dirs[1] / "eval.json").stat().st_mtime + 10
    os.utime(dirs[1] / "checkpoints" / "final.pt", (later, later))  # trained on since
    assert [_trial_state(d) for d in dirs] == ["done", "resume"]
    with pytest.warns(RuntimeWarning, match=rf"older than the checkpoints.*{dirs[1].name}/eval.json"):
        summary(tmp_path)
    agg = json.loads((tmp_path / "summary.json").read_text())
    assert agg["configs"]["matd3"]["seeds"] == 1
    assert agg["configs"]["matd3"]["return"]["mean"] == pytest.approx(0.0)  # seed 0's alone


def test_a_sweep_with_more_episodes_trains_its_trials_further(tmp_path: Path, monkeypatch,
                                                              capsys) -> None:
    """A finished sweep given again with more episodes: the dry run lists its trials as to
    resume, each trial goes on from its final checkpoint (the schedule counters, the episodes
    logged once, the old final policy kept under its episode's name) and is evaluated again,
    and the summary is redone from the new evaluations. Ray is the in-process stand-in; the
    trials really train and evaluate."""
    import sys

    import torch

    from flockrl.cli import main
    from flockrl.sweep import run_sweep

    tune = _FakeTune()
    monkeypatch.setitem(sys.modules, "ray", SimpleNamespace(
        tune=tune, is_initialized=lambda: True, init=lambda **kw: None))
    monkeypatch.setitem(sys.modules, "ray.tune", tune)
    env = {"n_agents": 2, "n_obstacles": 0, "max_steps": 10}
    spec = {"algos": ["matd3"], "seeds": [0, 1], "train": TINY, "env": env,
            "evaluate": {"episodes": 4}}
    out = (tmp_path / "sw").resolve()
    first, longer = tmp_path / "a.yaml", tmp_path / "b.yaml"
    first.write_text(yaml.safe_dump(spec))
    longer.write_text(yaml.safe_dump({**spec, "train": {**TINY, "episodes": 12}}))
    dirs = run_sweep(first, out)
    stamps = [(d / "eval.json").stat().st_mtime_ns for d in dirs]

    assert main(["sweep", str(longer), "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert re.findall(r"^longer  stage 1  (\S+)$", text, re.MULTILINE) == ["matd3-s0", "matd3-s1"]
    assert "2 trials in" in text and "0 new, 0 to resume, 2 to train further, 0 done" in text
    tune.experiments.clear()
    assert run_sweep(longer, out) == dirs
    assert [e["trials"] for e in tune.experiments] == [["matd3-s0", "matd3-s1"]]
    for d, stamp in zip(dirs, stamps, strict=True):
        eps = [int(line.split(",")[0]) for line in (d / "metrics.csv").read_text().splitlines()[1:]]
        assert eps == list(range(1, 13)), d.name
        assert yaml.safe_load((d / "config.yaml").read_text())["train"]["episodes"] == 12
        ck = torch.load(d / "checkpoints" / "final.pt", weights_only=True)["counters"]
        assert (ck["episodes"], ck["schedule_episodes"], ck["beta_from"][0]) == (12, 12, 8)
        assert (d / "checkpoints" / "ep0000008.pt").is_file()  # the old final policy
        assert (d / "eval.json").stat().st_mtime_ns > stamp
    agg = json.loads((out / "summary.json").read_text())
    assert agg["configs"]["matd3"]["seeds"] == 2
    assert yaml.safe_load((out / "sweep.yaml").read_text())["train"]["episodes"] == 12
    # done now, and the first spec would shorten it
    assert main(["sweep", str(longer), "--out", str(out), "--dry-run"]) == 0
    assert "0 new, 0 to resume, 2 done" in capsys.readouterr().out
    with pytest.raises(ValueError, match="for 8 episodes, the sweep for 12"):
        run_sweep(first, out)


def test_summary_per_config_and_stage_against_hand_and_scipy(tmp_path: Path) -> None:
    """summary.json's numbers for a two-stage sweep with a trial not evaluated yet: the seed
    count, the mean (by hand), the IQM (scipy's trim_mean(x, 0.25), rliable's), the 95%
    Student-t interval over seeds (scipy's t quantile), cut to the metric's range, of every
    metric, each from its own column, and the ranking by mean return (not by IQM, not by
    another metric)."""
    stats = pytest.importorskip("scipy.stats")
    from flockrl.evaluate import EVAL_KEYS

    spec = {"algos": ["matd3"], "seeds": [0, 1, 2, 3, 4], "stages": [{"name": "a"}, {"name": "b"}]}
    (tmp_path / "sweep.yaml").write_text(yaml.safe_dump(spec))
    # the return: a's mean 22 beats b's 21, but b's IQM 22 beats a's 3
    returns = {"a": [1.0, 2.0, 3.0, 4.0, 100.0], "b": [10.0, 30.0, 24.0, 20.0]}
    # every other metric: its own values (some above a rate's 1, which the interval is cut
    # to), and b ahead of a on each
    def value(key: str, stage: str, seed: int) -> float:
        if key == "return":
            return returns[stage][seed]
        return EVAL_KEYS.index(key) + (5.0 if stage == "b" else 0.0) + 0.1 * seed ** 2

    for t in expand(spec):
        stage, seed = t.config_name.split("-")[1], t.train["seed"]
        if (stage, seed) == ("b", 4):
            continue  # not evaluated yet: b has 4 seeds
        d = tmp_path / "trials" / t.name
        d.mkdir(parents=True)
        (d / "eval.json").write_text(json.dumps(
            {k: {"mean": value(k, stage, seed), "ci95": [0, 0]} for k in EVAL_KEYS}))

    text = summary(tmp_path)
    agg = json.loads((tmp_path / "summary.json").read_text())
    assert agg["ranked"] == ["matd3-a", "matd3-b"]
    assert {c: r["seeds"] for c, r in agg["configs"].items()} == {"matd3-a": 5, "matd3-b": 4}
    assert agg["configs"]["matd3-a"]["return"]["mean"] == pytest.approx(22.0)
    assert agg["configs"]["matd3-a"]["return"]["iqm"] == pytest.approx(3.0)  # (2 + 3 + 4) / 3
    assert agg["configs"]["matd3-b"]["return"]["mean"] == pytest.approx(21.0)
    assert agg["configs"]["matd3-b"]["return"]["iqm"] == pytest.approx(22.0)  # (20 + 24) / 2
    for stage, n in (("a", 5), ("b", 4)):
        for k in EVAL_KEYS:
            x = np.array([value(k, stage, s) for s in range(n)])
            half = stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / np.sqrt(n)
            low, high = metric_range(k)
            row = agg["configs"][f"matd3-{stage}"][k]
            assert row["mean"] == pytest.approx(float(np.mean(x))), (stage, k)
            assert row["iqm"] == pytest.approx(stats.trim_mean(x, 0.25)), (stage, k)
            want = np.clip([x.mean() - half, x.mean() + half], low, high)
            assert row["ci95"] == pytest.approx(list(want), rel=1e-4), (stage, k)
    # summary.md: the return cell of each row, "mean [lo, hi] (IQM)"
    lines = text.splitlines()
    for line, rank, stage, n, iqm_text in ((lines[-2], 1, "a", 5, "3"), (lines[-1], 2, "b", 4, "22")):
        lo, hi = agg["configs"][f"matd3-{stage}"]["return"]["ci95"]
        mean = {"a": "22", "b": "21"}[stage]
        assert line.startswith(f"| {rank} | matd3-{stage} | {n} | {mean} "
                               f"[{format_number(lo)}, {format_number(hi)}] ({iqm_text}) | "), line


def _install_fake_ray(monkeypatch, tune) -> None:
    """``ray`` and ``ray.tune`` replaced for :func:`run_sweep`; ``tune=None``: a ``ray`` whose
    every use fails the test (a sweep that must be refused before Ray starts)."""
    import sys

    if tune is None:
        def refuse(*args, **kwargs):
            raise AssertionError("the sweep started Ray; it should have been refused before")

        tune = SimpleNamespace(Tuner=refuse, with_resources=refuse, grid_search=refuse,
                               TuneConfig=refuse, RunConfig=refuse)
        ray = SimpleNamespace(tune=tune, is_initialized=lambda: False, init=refuse)
    else:
        ray = SimpleNamespace(tune=tune, is_initialized=lambda: True, init=lambda **kw: None)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setitem(sys.modules, "ray.tune", tune)


@pytest.mark.parametrize(("text", "trial", "match"), [
    # (the message after the trial's name is resolve_config's: only its field is checked here)
    ("train: {lr_actr: 0.1}", "matd3-s0", "'lr_actr'"),
    ("env: {n_agnts: 3}", "matd3-s0", "n_agnts"),
    ("train: {episodes: abc}", "matd3-s0", "episodes"),
    ("env: {n_agents: 1}", "matd3-s0", "n_agents"),
    ("algos: [ppo]", "ppo-s0", "algo.*'ppo'"),
    # every trial is checked, not only the first: here a later stage's value
    ("seeds: [0, 1]\nstages: [{name: a}, {name: b, n_agents: 1}]", "matd3-b-s0", "n_agents"),
])
def test_bad_trial_settings_are_refused_before_anything_is_written(
        tmp_path: Path, monkeypatch, capsys, text: str, trial: str, match: str) -> None:
    """Each trial's settings go through the training's own resolve_config up front: the
    dry run, and the run before it saves sweep.yaml or starts Ray, name the file, the trial and
    the field, and the command line prints that as one line."""
    from flockrl.cli import main
    from flockrl.sweep import plan, run_sweep

    path = tmp_path / "s.yaml"
    path.write_text(f"name: x\n{text}\n")
    out = tmp_path / "sw"
    want = rf"{re.escape(str(path))}: trial '{trial}': .*{match}"
    with pytest.raises(ValueError, match=want):
        plan(path, out)
    _install_fake_ray(monkeypatch, None)
    with pytest.raises(ValueError, match=want):
        run_sweep(path, out)
    assert not (out / "sweep.yaml").exists()
    assert main(["sweep", str(path), "--out", str(out), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert re.search(want, err) and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(("text", "match"), [
    ("evaluate: {episodes: abc}", r"evaluate\.episodes must be an int >= 1, got 'abc'"),
    ("evaluate: {episodes: 0}", r"evaluate\.episodes must be an int >= 1, got 0"),
    ("evaluate: {seed: 1.5}", r"evaluate\.seed must be an int >= 0, got 1\.5"),
    ("evaluate: {episods: 10}", r"unknown evaluate option\(s\) \['episods'\]"),
])
def test_a_bad_evaluate_block_is_refused_up_front(tmp_path: Path, monkeypatch, text: str,
                                                  match: str) -> None:
    from flockrl.sweep import plan, run_sweep

    path = tmp_path / "s.yaml"
    path.write_text(f"{text}\n")
    want = rf"{re.escape(str(path))}: {match}"
    with pytest.raises(ValueError, match=want):
        plan(path, tmp_path / "sw")
    _install_fake_ray(monkeypatch, None)
    with pytest.raises(ValueError, match=want):
        run_sweep(path, tmp_path / "sw")
    assert not (tmp_path / "sw").exists()


@pytest.mark.parametrize(("text", "match"), [
    ("algos: matd3", r"'algos' must be a non-empty list of algorithm names.*got 'matd3'"),
    ("algos: [matd3, 3]", r"'algos' must be a non-empty list of algorithm names"),
    ("algos: []", r"'algos' must be a non-empty list of algorithm names"),
    ("seeds: 3", r"'seeds' must be a non-empty list of ints.*got 3"),
    ("seeds: [a]", r"'seeds' must be a non-empty list of ints.*got \['a'\]"),
    ("seeds: [true]", r"'seeds' must be a non-empty list of ints"),
    ("grid: [lr_actor, 0.1]", r"'grid' must be a mapping of field names to lists of values"),
    ("train: [1]", r"'train' must be a mapping of TrainConfig fields to values.*got \[1\]"),
    ("env: 3", r"'env' must be a mapping of FlockingConfig fields to values"),
    ("evaluate: [1]", r"'evaluate' must be a mapping"),
    ("variants: {per: false}", r"'variants' needs a list of mappings"),
    ("variants: [[per]]", r"'variants' needs a list of mappings"),
    ("stages: {a: 1}", r"'stages' needs a non-empty list of mappings"),
    ("preset: [quick]", r"'preset' must be a preset name"),
    ("name: [x]", r"'name' must be a string"),
])
def test_spec_shapes_name_the_file_and_the_key(tmp_path: Path, text: str, match: str) -> None:
    """A key of the wrong shape is a ValueError naming the file, the key and what it must be,
    not a TypeError, AttributeError or (for ``algos: matd3``) five one-letter trials."""
    path = tmp_path / "s.yaml"
    path.write_text(f"{text}\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))}: .*{match}"):
        load_spec(path)
    with pytest.raises(ValueError, match=match):  # a spec given as a dict: the same check
        expand(yaml.safe_load(text))
    # null is the key left out
    assert [t.name for t in expand({"seeds": None, "train": None, "env": None, "grid": None})] == ["matd3-s0"]


def test_unreadable_sweep_files_name_the_file_and_line(tmp_path: Path) -> None:
    from flockrl.sweep import plan

    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nalgos: [matd3\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(bad))}: invalid YAML \(line \d+, column \d+\)"):
        plan(bad, tmp_path / "sw")
    with pytest.raises(ValueError, match="is a directory"):
        load_spec(tmp_path)
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        load_spec(tmp_path / "missing.yaml")
    # the saved spec of a sweep folder, damaged by hand: named when extending or resuming
    good = tmp_path / "good.yaml"
    good.write_text("seeds: [0]\n")
    out = (tmp_path / "sw").resolve()
    out.mkdir()
    saved = out / "sweep.yaml"
    saved.write_text("seeds: [0\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(saved))}: invalid YAML \(line"):
        plan(good, out)
    with pytest.raises(ValueError, match=rf"{re.escape(str(saved))}: invalid YAML \(line"):
        plan(None, out, resume=True)
    saved.write_text("- 1\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(saved))}: expected a mapping"):
        plan(good, out)
    with pytest.raises(ValueError, match=rf"{re.escape(str(saved))}: expected a mapping"):
        plan(None, out, resume=True)
    saved.unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(str(saved))):
        plan(None, out, resume=True)


def test_a_failed_start_does_not_block_the_corrected_file(tmp_path: Path, monkeypatch) -> None:
    """Trials that never started may change or go when a spec is run into a folder again;
    those that started may not."""
    import flockrl.sweep as sweep_mod
    from flockrl.sweep import _check_extends, plan, run_sweep

    # as an earlier version left a start that failed inside Ray: the bad spec saved, Ray's
    # folder, no trial trained
    out = (tmp_path / "sw").resolve()
    (out / "ray").mkdir(parents=True)
    (out / "sweep.yaml").write_text(yaml.safe_dump({"seeds": [0, 1], "train": {"lr_actr": 0.1}}))
    fixed = tmp_path / "fixed.yaml"
    fixed_spec = {"seeds": [0], "train": {"lr_actor": 0.1}}
    fixed.write_text(yaml.safe_dump(fixed_spec))
    assert [(t.name, state) for t, state in plan(fixed, out)] == [("matd3-s0", "new")]
    tune = _FakeTune()
    _install_fake_ray(monkeypatch, tune)
    monkeypatch.setattr(sweep_mod, "run_trial",
                        lambda config: _fake_eval(Path(config["trial"]["dir"]), 1.0))
    assert run_sweep(fixed, out) == [out / "trials" / "matd3-s0"]
    assert [e["trials"] for e in tune.experiments] == [["matd3-s0"]]
    assert yaml.safe_load((out / "sweep.yaml").read_text()) == fixed_spec
    # now it has run, its settings are kept
    changed = tmp_path / "changed.yaml"
    changed.write_text(yaml.safe_dump({**fixed_spec, "train": {"lr_actor": 0.2}}))
    with pytest.raises(ValueError, match="changes the settings of its trial 'matd3-s0'"):
        plan(changed, out)

    # one trial interrupted (a latest.pt), the other never started
    base = {"seeds": [1, 2], "train": {"episodes": 100}}
    folder = tmp_path / "two"
    (folder / "trials" / "matd3-s1" / "checkpoints").mkdir(parents=True)
    (folder / "trials" / "matd3-s1" / "checkpoints" / "latest.pt").write_bytes(b"")
    (folder / "trials" / "matd3-s2").mkdir()  # a folder, nothing trained: still new
    _check_extends(base, {**base, "seeds": [1]}, folder)  # matd3-s2 may go
    _check_extends(base, {**base, "seeds": [1, 2, 3]}, folder)
    _check_extends(base, {**base, "train": {"episodes": 200}}, folder)  # it will go on further
    with pytest.raises(ValueError, match="changes the settings of its trial 'matd3-s1'"):
        _check_extends(base, {**base, "train": {"episodes": 100, "lr_actor": 0.2}}, folder)
    with pytest.raises(ValueError, match="trial 'matd3-s1' is not in the new spec"):
        _check_extends(base, {**base, "seeds": [2]}, folder)

    # a saved spec that no longer expands (saved by a version that checked less): replaced
    # while none of the folder's trials has started, else named
    other = (tmp_path / "old").resolve()
    other.mkdir()
    (other / "sweep.yaml").write_text("seeds: 3\n")
    assert [t.name for t, _ in plan(fixed, other)] == ["matd3-s0"]
    (other / "trials" / "x-s3" / "checkpoints").mkdir(parents=True)
    (other / "trials" / "x-s3" / "checkpoints" / "final.pt").write_bytes(b"")
    with pytest.raises(ValueError, match=rf"{re.escape(str(other / 'sweep.yaml'))}: .*'seeds'"):
        plan(fixed, other)


class _RemoteError(Exception):
    """Shaped like Ray's RayTaskError: its text is the worker's whole traceback."""


_REMOTE_TRACEBACK = (
    "\x1b[36mray::ImplicitFunc.train()\x1b[39m (pid=24986, ip=192.0.2.2, repr=run_trial)\n"
    '  File "/x/ray/tune/trainable/function_trainable.py", line 249, in _trainable_func\n'
    "    output = fn()\n"
    "             ^^^^\n"
    '  File "/x/flockrl/train.py", line 400, in train\n'
    "    raise FloatingPointError(msg)\n"
    "FloatingPointError: critic loss is nan at episode 3\n")


def test_failed_trials_are_reported_in_one_short_line(tmp_path: Path, monkeypatch) -> None:
    """The failed trials' count and names, the first one's error (its last line) and where its
    whole log is, in the stage's trial order whatever order Ray returns them in; the trials
    that did not fail finish, and a resume runs the failed ones."""
    import flockrl.sweep as sweep_mod
    from flockrl.sweep import run_sweep

    tune = _FakeTune(fail={"matd3-s1": _RemoteError(_REMOTE_TRACEBACK),
                           "matd3-s2": _RemoteError("ray::ImplicitFunc.train()\nMemoryError")},
                     reverse=True)
    _install_fake_ray(monkeypatch, tune)
    monkeypatch.setattr(sweep_mod, "run_trial",
                        lambda config: _fake_eval(Path(config["trial"]["dir"]), 1.0))
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({"seeds": [0, 1, 2]}))
    out = (tmp_path / "sw").resolve()
    with pytest.raises(RuntimeError) as info:
        run_sweep(path, out)
    msg = str(info.value)
    error_file = next((out / "ray").glob("*/run_trial_00001/error.txt"))
    assert msg == ("2 sweep trial(s) failed: matd3-s1, matd3-s2; matd3-s1: FloatingPointError: "
                   f"critic loss is nan at episode 3 (full error in {error_file})")
    assert (out / "trials" / "matd3-s0" / "eval.json").is_file()
    tune.fail.clear()
    run_sweep(None, out, resume=True)
    assert tune.experiments[-1]["trials"] == ["matd3-s1", "matd3-s2"]


def test_resume_takes_no_spec_and_no_out(tmp_path: Path, capsys) -> None:
    """--resume continues the spec saved in its folder; a spec file or --out beside it was
    ignored without a word."""
    from flockrl.cli import main

    for extra in (["other.yaml"], ["--out", str(tmp_path / "elsewhere")]):
        assert main(["sweep", *extra, "--resume", str(tmp_path / "sw"), "--dry-run"]) == 2
        assert "give no SWEEP.yaml or --out" in capsys.readouterr().err


def test_a_second_sweep_into_a_running_sweeps_folder_is_refused(tmp_path: Path, monkeypatch) -> None:
    """While one flockrl sweep runs into a folder, a second one (which would see its running
    trials as 'resume' and resume them into the same logs) stops before starting anything;
    once the first has ended the folder is free again."""
    import sys

    import flockrl.sweep as sweep_mod
    from flockrl.sweep import _sweep_lock, run_sweep

    tune = _FakeTune()
    ray = SimpleNamespace(tune=tune, is_initialized=lambda: True, init=lambda **kw: None)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setitem(sys.modules, "ray.tune", tune)
    monkeypatch.setattr(sweep_mod, "run_trial", lambda config: _fake_eval(Path(config["trial"]["dir"]), 1.0))
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"algos": ["matd3"], "seeds": [0]}))
    out = (tmp_path / "sw").resolve()
    out.mkdir()
    # the first sweep, still running, holds the lock
    with _sweep_lock(out), pytest.raises(ValueError, match="another flockrl sweep is running"):
        run_sweep(spec, out)
    assert tune.experiments == []
    run_sweep(spec, out)
    assert [e["trials"] for e in tune.experiments] == [["matd3-s0"]]


def test_a_local_sweep_refuses_a_device_this_machine_lacks(tmp_path: Path, monkeypatch) -> None:
    """Without --address every trial runs here; Ray would queue a CUDA trial on a machine
    without a GPU for ever (printing a warning a minute). Refused before anything is written;
    with an address (a cluster whose nodes may have GPUs) it is Ray's to place."""
    import sys

    import flockrl.sweep as sweep_mod
    from flockrl.sweep import run_sweep

    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    tune = _FakeTune()
    ray = SimpleNamespace(tune=tune, is_initialized=lambda: True, init=lambda **kw: None)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setitem(sys.modules, "ray.tune", tune)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(sweep_mod, "run_trial", lambda config: _fake_eval(Path(config["trial"]["dir"]), 1.0))
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"algos": ["matd3"], "seeds": [0], "train": {"device": "cuda"}}))
    with pytest.raises(ValueError, match="trial 'matd3-s0': TrainConfig.device.*CUDA is not available.*--address"):
        run_sweep(spec, tmp_path / "sw")
    assert not (tmp_path / "sw").exists() and tune.experiments == []
    run_sweep(spec, tmp_path / "sw", address="ray://head:10001")
    assert [e["trials"] for e in tune.experiments] == [["matd3-s0"]]


def test_a_sweep_mixing_pettingzoo_and_flocking_trials_is_refused_before_anything_runs(
        tmp_path: Path) -> None:
    """A PettingZoo run's evaluation holds its return only, so one summary cannot rank both."""
    from flockrl.sweep import plan

    spec = tmp_path / "mixed.yaml"
    spec.write_text(yaml.safe_dump({"algos": ["matd3"], "seeds": [0],
                                    "grid": {"env": ["flocking", "flockrl.envs:parallel_env"]},
                                    "train": {"learning_starts": 40}}))
    with pytest.raises(ValueError, match=r"is on the flocking env and trial .* on a PettingZoo "
                                         r"env; their evaluations hold different metrics"):
        plan(spec, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_pettingzoo_sweeps_trials_are_evaluated_and_summarised(tmp_path: Path) -> None:
    """Each trial as Ray would run it (run_trial, here in this process), then the summary."""
    from flockrl.sweep import _trial_config, expand, plan, run_trial, summary

    spec = {"algos": ["matd3", "maddpg"], "seeds": [0, 1], "evaluate": {"episodes": 3, "seed": 50},
            "train": {"env": "flockrl.envs:parallel_env",
                      "env_kwargs": {"n_agents": 2, "n_obstacles": 0, "max_steps": 10},
                      "episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
                      "learning_starts": 40, "train_every": 10, "tensorboard": False,
                      "num_units": 8, "checkpoint_every": 4, "val_every": 4, "val_episodes": 2}}
    path = tmp_path / "pz.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "sw"
    assert [state for _, state in plan(path, out)] == ["new"] * 4
    out.mkdir()
    (out / "sweep.yaml").write_text(yaml.safe_dump(spec))
    for t in expand(spec):
        final = run_trial({"trial": _trial_config(t, out), "evaluate": spec["evaluate"]})
        assert set(final) == {"return", "episode_length"}
        assert (out / "trials" / t.name / "eval_best.json").is_file()
    text = summary(out)
    assert "| rank | config | seeds | return | episode_length |" in text
    assert "success_rate" not in text
    data = json.loads((out / "summary.json").read_text())
    assert sorted(data["configs"]) == ["maddpg", "matd3"] and data["configs"]["matd3"]["seeds"] == 2
    ev = [json.loads((out / "trials" / f"matd3-s{s}" / "eval.json").read_text())["return"]["mean"]
          for s in (0, 1)]
    assert data["configs"]["matd3"]["return"]["mean"] == pytest.approx(sum(ev) / 2)
