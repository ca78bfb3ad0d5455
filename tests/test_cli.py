"""The flockrl command line: train with overrides, resume, evaluate, render, demo, errors."""

import json
import shutil
from pathlib import Path

import pytest
import yaml

from flockrl.cli import main

TINY = ["--episodes", "8", "--num-envs", "4", "--batch-size", "16", "--buffer-size", "500",
        "--learning-starts", "40", "--train-every", "10", "--no-progress", "--no-tensorboard",
        "--bias-every", "8", "--bias-worlds", "2", "--num-units", "16",
        "--agents", "3", "--obstacles", "2", "--max-steps", "10"]


def test_train_saves_resolved_config_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    assert main(["train", "--algo", "maddpg", "--preset", "quick", *TINY, "--lr-actor", "0.003",
                 "--penalty", "linear", "--no-per", "--out", str(out)]) == 0
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["train"]["algo"] == "maddpg" and cfg["train"]["lr_actor"] == 0.003
    assert cfg["train"]["per"] is False and cfg["train"]["buffer_size"] == 500
    assert cfg["env"]["n_agents"] == 3 and cfg["env"]["penalty"] == "linear"
    # a finished run refuses a second start into the same folder, and resumes cleanly
    assert main(["train", *TINY, "--out", str(out)]) == 2
    starts = len(json.loads((out / "system.json").read_text()))
    capsys.readouterr()
    assert main(["train", "--resume", str(out)]) == 0  # finished: says so, starts nothing
    assert "--episodes N (more than" in capsys.readouterr().err
    assert len(json.loads((out / "system.json").read_text())) == starts
    # --episodes trains a finished run further, to that many episodes in all (a copy: the
    # run itself is compared below with one started from its config)
    longer = tmp_path / "longer"
    shutil.copytree(out, longer)
    done = yaml.safe_load((out / "config.yaml").read_text())["train"]["episodes"]
    assert main(["train", "--resume", str(longer), "--episodes", str(done + 2)]) == 0
    assert yaml.safe_load((longer / "config.yaml").read_text())["train"]["episodes"] == done + 2
    assert (longer / "checkpoints" / "final.pt").is_file()
    assert main(["train", "--resume", str(longer), "--episodes", str(done)]) == 2  # fewer than trained
    assert "TrainConfig.episodes" in capsys.readouterr().err
    # --resume takes --device (to go on elsewhere), --episodes, --[no-]progress and nothing else
    assert main(["train", "--resume", str(out), "--lr-actor", "0.1"]) == 2
    assert main(["train", "--resume", str(out), "--device", "cpu", "--no-progress"]) == 0
    # the saved config restarts a new run
    assert main(["train", "--config", str(out / "config.yaml"), "--out", str(tmp_path / "again")]) == 0
    # a preset beside a full config.yaml changes nothing: said in one line, not silently
    capsys.readouterr()
    assert main(["train", "--config", str(out / "config.yaml"), "--preset", "paper-matd3",
                 "--out", str(tmp_path / "third")]) == 0
    err = capsys.readouterr().err
    assert "flockrl: warning: --config" in err and "over --preset paper-matd3's values" in err
    assert (tmp_path / "again" / "metrics.csv").read_text() == (out / "metrics.csv").read_text()


def test_bad_option_values_give_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for bad, says in (("{bad json", "not valid JSON"), ("[1, 2]", "expected a JSON object")):
        with pytest.raises(SystemExit):
            main(["train", *TINY, "--env-kwargs", bad, "--out", str(tmp_path / "j")])
        assert says in capsys.readouterr().err
    for bad in ("0", "-1"):
        with pytest.raises(SystemExit):
            main(["sweep", "s.yaml", "--out", str(tmp_path / "w"), "--max-concurrent", bad])
        assert "must be at least 1" in capsys.readouterr().err
    assert main(["train", *TINY, "--comm-range", "-1", "--out", str(tmp_path / "x")]) == 2
    assert "comm_range" in capsys.readouterr().err
    assert main(["train", *TINY, "--batch-size", "0", "--out", str(tmp_path / "y")]) == 2
    assert "batch_size" in capsys.readouterr().err
    # a learner rule (lr_actor > 0) is checked with the others, before the run folder exists
    assert main(["train", *TINY, "--lr-actor", "-1", "--out", str(tmp_path / "z")]) == 2
    assert "lr_actor" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()
    # an env that cannot be built leaves no run folder either
    assert main(["train", *TINY, "--env", "no_such_package:env", "--out", str(tmp_path / "w")]) == 2
    assert "no_such_package" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()
    with pytest.raises(SystemExit):
        main(["train", "--penalty", "quadratic"])


def test_evaluate_baseline_and_missing_run(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--policy", "baseline", "--episodes", "20", "--obstacles", "3",
                 "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["policy"] == "baseline" and res["env"]["n_obstacles"] == 3
    assert "success_rate" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "nope")]) == 2
    assert "config.yaml" in capsys.readouterr().err


def test_render_and_demo_write_gifs(tmp_path: Path) -> None:
    import imageio.v3 as iio

    gif = tmp_path / "b.gif"
    assert main(["render", "--policy", "baseline", "--out", str(gif), "--obstacles", "2"]) == 0
    assert iio.imread(gif, index=None).shape[0] == 51
    assert main(["demo", "--out", str(tmp_path / "demo"), "--obstacles", "4"]) == 0
    assert (tmp_path / "demo" / "demo.gif").stat().st_size > 1000


def test_a_replay_buffer_that_does_not_fit_is_a_clear_error(
        tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    from flockrl.buffers import memory

    monkeypatch.setattr(memory, "available_bytes", lambda device: 1 << 20)  # 1 MiB free
    out = tmp_path / "big"
    assert main(["train", *TINY, "--buffer-size", "100000", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "100,000 joint transitions of 3 agents" in err and "--buffer-size" in err
    assert not out.exists()  # no run folder left behind


def test_train_help_documents_every_field_with_its_default(capsys: pytest.CaptureFixture) -> None:
    import dataclasses

    from flockrl.cli import field_docs
    from flockrl.config import FlockingConfig
    from flockrl.train import TrainConfig

    for cls in (TrainConfig, FlockingConfig):
        docs = field_docs(cls)
        assert set(docs) == {f.name for f in dataclasses.fields(cls)}, cls  # every field has one
    assert field_docs(FlockingConfig)["n_agents"].startswith("Number of UAVs N")
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--val-episodes INT Episodes per validation; 0 switches validation and best.pt off." in text
    assert "(default: 100)" in text and "--comm-range FLOAT rho_c:" in text


def test_system_prints_the_machine_and_names_a_bad_kernel_variable(
        capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    assert main(["system", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["torch"] == torch.__version__ and info["kernels"]["fp32_matmul_route"] in (
        "default", "onednn")
    assert main(["system", "--precision", "bf16"]) == 0
    assert "kernel bf16:" in capsys.readouterr().out
    monkeypatch.setenv("FLOCKRL_FP32_MATMUL", "fastest")
    assert main(["system"]) == 2
    assert "FLOCKRL_FP32_MATMUL='fastest'" in capsys.readouterr().err


def test_audit_of_the_config_layer(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The cases of a read-only audit of the config layer (2026-12-24), each of which was
    accepted, silently ignored or a raw traceback before."""
    out = tmp_path / "run"
    assert main(["train", *TINY, "--out", str(out)]) == 0
    capsys.readouterr()
    # --resume keeps the run's folder and config: --out, --config and --preset are refused
    for extra in (["--out", str(tmp_path / "elsewhere")], ["--preset", "quick"],
                  ["--config", str(out / "config.yaml")]):
        assert main(["train", "--resume", str(out), *extra]) == 2
        assert f"(got {extra[0]})" in capsys.readouterr().err
    assert not (tmp_path / "elsewhere").exists()
    # values refused with the config, naming the field, before a run folder exists
    for flag, value, field in (("--val-seed", "-3", "val_seed"), ("--per-alpha", "-1", "per_alpha"),
                               ("--per-alpha", "nan", "per_alpha"), ("--per-eps", "0", "per_eps"),
                               ("--noise-std", "inf", "noise_std"),
                               ("--target-noise", "nan", "target_noise")):
        assert main(["train", *TINY, flag, value, "--out", str(tmp_path / "bad")]) == 2
        assert f"TrainConfig.{field}:" in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()
    # prioritized replay and parameter sharing can be set either way over a --config file
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    cfg["train"].update(per=False, share_params=True)
    no_per = tmp_path / "no-per.yaml"
    no_per.write_text(yaml.safe_dump(cfg))
    assert main(["train", "--config", str(no_per), "--per", "--no-share-params",
                 "--out", str(tmp_path / "per")]) == 0
    again = yaml.safe_load((tmp_path / "per" / "config.yaml").read_text())["train"]
    assert again["per"] is True and again["share_params"] is False
    # an old run's config.yaml (saved before action_reg existed) re-runs without the
    # regulariser, as resuming it does; a hand-written --config naming a few fields is not one
    del cfg["train"]["action_reg"]
    old = tmp_path / "old.yaml"
    old.write_text(yaml.safe_dump(cfg))
    assert main(["train", "--config", str(old), "--out", str(tmp_path / "old")]) == 0
    assert yaml.safe_load((tmp_path / "old" / "config.yaml").read_text())["train"]["action_reg"] == 0.0
    few = tmp_path / "few.yaml"
    few.write_text(yaml.safe_dump({"train": {"episodes": 8, "num_envs": 4, "batch_size": 16,
                                             "buffer_size": 500, "learning_starts": 40}}))
    assert main(["train", "--config", str(few), "--out", str(tmp_path / "few"), "--no-progress"]) == 0
    assert yaml.safe_load((tmp_path / "few" / "config.yaml").read_text())["train"]["action_reg"] > 0
    # a --config file's bad value names the file; odd keys are named, not a TypeError
    bad = tmp_path / "typo.yaml"
    bad.write_text(yaml.safe_dump({"train": {"lr_actr": 0.1}}))
    capsys.readouterr()
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert "lr_actr" in err and str(bad) in err
    bad.write_text("train: {1: 2, foo: 3}\n")
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "t")]) == 2
    assert "not words: [1]" in capsys.readouterr().err
    # a run's config.yaml without its env section is not read as the default world
    saved = yaml.safe_load((out / "config.yaml").read_text())
    (out / "config.yaml").write_text(yaml.safe_dump({"train": saved["train"]}))
    assert main(["evaluate", str(out), "--episodes", "2"]) == 2
    assert "no 'env' section" in capsys.readouterr().err
    (out / "config.yaml").write_text(yaml.safe_dump({"train": None, "env": saved["env"]}))
    assert main(["train", "--resume", str(out)]) == 2
    assert "no 'train' section" in capsys.readouterr().err
    # built-in algorithm names in any case are one name in folders and reports
    assert main(["train", *TINY, "--algo", "MADDPG", "--out", str(tmp_path / "upper")]) == 0
    assert yaml.safe_load((tmp_path / "upper" / "config.yaml").read_text())["train"]["algo"] == "maddpg"
    # no shortened flags: '--noise' is not --noise-std
    with pytest.raises(SystemExit):
        main(["train", *TINY, "--noise", "0.3", "--out", str(tmp_path / "abbrev")])
    assert "unrecognized arguments: --noise" in capsys.readouterr().err


@pytest.mark.parametrize("spec, error", [("nomodule", "env must be 'flocking' or 'module:attr'"),
                                         ("nosuchmodule:Env", "cannot import 'nosuchmodule'"),
                                         ("flockrl.envs:NoSuchEnv", "'flockrl.envs' has no 'NoSuchEnv'")])
def test_train_names_an_env_that_does_not_import_before_it_starts(
        spec: str, error: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    train_only = TINY[:TINY.index("--agents")]  # flocking-env options would be refused first
    assert main(["train", *train_only, "--env", spec, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert error in err and "training" not in err
    assert not out.exists()
