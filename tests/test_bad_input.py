"""Bad input gets a message that names it, and never costs data: the cases of a read-only
audit of the CLI and the API (files edited by hand or by a spreadsheet, YAML typos and
types, devices, a torch file that is no checkpoint, a new run over an old one)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from flockrl.runlog import CsvLog, atomic_write_bytes, load_checkpoint, read_csv, read_yaml
from flockrl.train import Trainer, resolve_config, train

TINY = {"episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500, "learning_starts": 40,
        "train_every": 10, "checkpoint_every": 4, "progress": False, "tensorboard": False,
        "num_units": 8, "bias_every": 10**6, "val_episodes": 0}
ENV = {"n_agents": 2, "n_obstacles": 1, "max_steps": 5}


def _cfg(**over):
    return resolve_config(None, {**TINY, **over}, ENV)


# ------------------------------------------------------------------ logs and run folders
def test_a_log_saved_with_a_byte_order_mark_keeps_its_rows_on_resume(tmp_path: Path) -> None:
    """A spreadsheet's "CSV UTF-8" puts a BOM before the header; the resume used to find no
    key column there and rewrite the file with its header alone."""
    path = tmp_path / "metrics.csv"
    path.write_bytes("\ufeffepisode,x\n1,0.5\n2,0.25\n3,0.125\n".encode())
    log = CsvLog(path, ["episode", "x"], "episode", 2)
    log.close()
    assert path.read_text() == "episode,x\n1,0.5\n2,0.25\n"


def test_a_log_whose_header_lost_its_key_is_refused_not_emptied(tmp_path: Path) -> None:
    path = tmp_path / "metrics.csv"
    text = "epsiode,x\n1,0.5\n2,0.25\n"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"metrics.csv: its first line .* has no 'episode' column"):
        CsvLog(path, ["episode", "x"], "episode", 2)
    assert path.read_text() == text  # untouched


def test_a_garbled_key_cell_drops_that_row_only(tmp_path: Path) -> None:
    path = tmp_path / "m.csv"
    path.write_text("episode,x\n1,0.5\nabc,0.3\n2,0.25\n")
    CsvLog(path, ["episode", "x"], "episode", 5).close()
    assert read_csv(path)["episode"] == [1.0, 2.0]


def test_a_new_run_is_refused_over_a_finished_one(tmp_path: Path) -> None:
    """A finished run whose latest.pt was deleted (to save space) still holds final.pt and its
    evaluation: a new run there would replace its logs and inherit its eval.json."""
    cfg, env = _cfg()
    run = tmp_path / "run"
    train(cfg, env, run)
    (run / "checkpoints" / "latest.pt").unlink()
    before = (run / "metrics.csv").read_text()
    with pytest.raises(ValueError, match=r"already holds a run \(final.pt\): resume it with --resume"):
        Trainer(cfg, env, run)
    (run / "checkpoints" / "final.pt").unlink()
    (run / "eval.json").write_text("{}")
    with pytest.raises(ValueError, match=r"already holds a run \(eval.json\)"):
        Trainer(cfg, env, run)
    assert (run / "metrics.csv").read_text() == before


def test_a_new_run_replaces_what_a_run_killed_before_its_first_checkpoint_left(tmp_path: Path) -> None:
    """No checkpoint to resume from: the new run starts there, and what the old one left (a
    best.pt of its own validation, tb/, system.json) does not pass as the new run's."""
    cfg, env = _cfg()
    run = tmp_path / "run"
    train(cfg, env, run)
    for name in ("latest.pt", "final.pt"):
        (run / "checkpoints" / name).unlink()
    (run / "checkpoints" / "best.pt").write_bytes(b"the old run's")
    (run / "tb").mkdir()
    (run / "tb" / "events").write_text("old")
    (run / "val.csv").write_text("episode,success,best\n8,0.0,1\n")  # the old run's validation
    t = Trainer(dataclasses.replace(cfg, val_episodes=0), env, run)  # one that never validates
    assert not (run / "checkpoints" / "best.pt").exists() and not (run / "tb").exists()
    assert not (run / "val.csv").exists()  # the old run's validations are not this one's
    assert len(json.loads((run / "system.json").read_text())) == 1  # this start's entry only
    assert t.episodes == 0


def test_a_folder_that_is_no_run_is_left_as_it_is(tmp_path: Path) -> None:
    (tmp_path / "tb").mkdir()
    (tmp_path / "system.json").write_text("mine")
    Trainer(*_cfg(), tmp_path)
    assert (tmp_path / "tb").is_dir()


def test_wall_time_sums_the_starts_of_a_resumed_run(tmp_path: Path, monkeypatch) -> None:
    """wall_time.txt held only the last process's seconds; a resumed run now counts every
    start, as far as its checkpoints saw (a stretch a kill cut off is redone, counted once)."""
    import flockrl.train as tr

    now = [0.0]  # a clock that moves only when the test says
    monkeypatch.setattr(tr.time, "perf_counter", lambda: now[0])
    cfg, env = _cfg(episodes=8)
    run = tmp_path / "run"
    t = Trainer(cfg, env, run)
    now[0] = 1000.0
    t.save("latest")  # 1000 s in, then killed: 500 more s that the resume redoes
    t.close()
    now[0] = 1500.0
    assert load_checkpoint(run / "checkpoints" / "latest.pt")["counters"]["wall_s"] == 1000.0
    resumed = Trainer(cfg, env, run, resume=True)
    assert resumed.wall_before == 1000.0
    resumed.close()
    now[0] = 1800.0  # 300 s more at the next start, then killed without a checkpoint
    train(cfg, env, run, resume=True)  # this start takes no time on the clock
    assert float((run / "wall_time.txt").read_text()) == 1000.0  # the checkpoints' count
    final = load_checkpoint(run / "checkpoints" / "final.pt")["counters"]["wall_s"]
    assert final == 1000.0


# ------------------------------------------------------------------ config files and values
def test_yaml_files_are_read_with_their_problem_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {episodes: [1,\n")
    with pytest.raises(ValueError, match=r"bad.yaml: invalid YAML \(line \d+, column \d+\)"):
        read_yaml(bad)
    bad.write_text("a: 1\nb: x: y\n")  # the problem is on the second line, in column 5
    with pytest.raises(ValueError, match=r"bad.yaml: invalid YAML \(line 2, column 5\)"):
        read_yaml(bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="bad.yaml: expected a mapping of names to values, got a list"):
        read_yaml(bad)
    with pytest.raises(ValueError, match="is a directory"):
        read_yaml(tmp_path)
    with pytest.raises(FileNotFoundError, match="--config .*nope.yaml does not exist"):
        read_yaml(tmp_path / "nope.yaml", "--config")
    bad.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not a text file"):
        read_yaml(bad)
    bad.write_text("")
    assert read_yaml(bad) == {}


def test_a_run_config_that_was_edited_badly_names_its_file(tmp_path: Path) -> None:
    from flockrl.train import load_run_config

    run = tmp_path / "run"
    Trainer(*_cfg(), run)
    good = (run / "config.yaml").read_text()
    (run / "config.yaml").write_text(good.replace("env:\n", "env:\n  wind_speed: 0.3\n"))
    with pytest.raises(ValueError, match=r"config.yaml: unknown env option\(s\): \['wind_speed'\]"):
        load_run_config(run)
    (run / "config.yaml").write_text(good + "trian: {}\n")
    with pytest.raises(ValueError, match=r"config.yaml: unknown section\(s\) \['trian'\]"):
        load_run_config(run)
    (run / "config.yaml").write_text("train: [1, 2]\n")
    with pytest.raises(ValueError, match="'train' must be a mapping"):
        load_run_config(run)


@pytest.mark.parametrize("train, env, message", [
    ({"per": "false"}, {}, "TrainConfig.per: must be true or false, got 'false'"),
    ({"tensorboard": 0}, {}, "TrainConfig.tensorboard: must be true or false"),
    ({"lr_actor": "1e-3"}, {}, r"TrainConfig.lr_actor: must be a number \(a Python int or float\), got '1e-3' \(YAML 1.1 reads"),
    ({"noise_std": "abc"}, {}, r"TrainConfig.noise_std: must be a number \(a Python int or float\), got 'abc'$"),
    ({"seed": 1.5}, {}, r"TrainConfig.seed: must be an integer \(a Python int\), got 1.5"),
    ({"episodes": "abc"}, {}, "TrainConfig.episodes: must be an integer"),
    ({"env_kwargs": [1]}, {}, "TrainConfig.env_kwargs: must be a mapping"),
    ({"n_critics": -1}, {}, "TrainConfig.n_critics: must be >= 0"),
    ({"policy_delay": -2}, {}, "TrainConfig.policy_delay: must be >= 0"),
    ({"device": "gpu"}, {}, r"TrainConfig.device: 'gpu' is not a device name"),
    ({"env_kwargs": {"n_agents": 9}}, {}, "TrainConfig.env_kwargs: applies to PettingZoo envs only"),
    ({}, {"n_agnts": 3}, r"unknown env option\(s\): \['n_agnts'\]"),
    ({}, {"agents": 3, "n_agents": 4}, "'agents' and 'n_agents' name one field"),
    ({}, {"terminate_on_success": "no"}, "FlockingConfig.terminate_on_success: must be true or false"),
    ({}, {"n_obstacles": True}, r"FlockingConfig.n_obstacles: must be an integer \(a Python int\), got True"),
    ({}, {"damping": "0.1"}, r"FlockingConfig.damping: must be a number \(a Python int or float\), got '0.1'$"),
])
def test_a_value_of_the_wrong_type_is_refused_by_name(train: dict, env: dict, message: str) -> None:
    """YAML hands over strings and bools as they are written: a "false" string is truthy,
    and a sweep grid of ["false"] trained with PER while its trial was named per=false."""
    with pytest.raises(ValueError, match=message):
        resolve_config(None, train, env)


def test_env_aliases_resolve_as_on_the_command_line() -> None:
    _, env = resolve_config(None, {}, {"agents": 3, "obstacles": 2})
    assert (env.n_agents, env.n_obstacles) == (3, 2)


def test_devices_that_are_not_here_are_named() -> None:
    from flockrl.devices import check_device
    from flockrl.envs import FlockingConfig, FlockingEnv
    from flockrl.evaluate import evaluate
    from flockrl.machine import machine_info

    with pytest.raises(ValueError, match="device: 'gpu' is not a device name"):
        machine_info("gpu")
    with pytest.raises(ValueError, match="flockrl runs on 'cpu' or 'cuda'"):
        check_device("meta")
    with pytest.raises(ValueError, match="expected a device name"):
        check_device(3)  # type: ignore[arg-type]
    assert check_device("cpu") == torch.device("cpu")
    assert check_device("cuda:7", here=False) == torch.device("cuda:7")  # a name, not a GPU
    if torch.cuda.is_available():  # the messages for a GPU that is not here
        with pytest.raises(ValueError, match="GPU\\(s\\) are present"):
            check_device(f"cuda:{torch.cuda.device_count()}")
        return
    with pytest.raises(ValueError, match="--device: 'cuda' requested but CUDA is not available"):
        evaluate(policy="baseline", episodes=2, device="cuda")
    with pytest.raises(ValueError, match="FlockingEnv device: 'cuda:0' requested"):
        FlockingEnv(FlockingConfig(), device="cuda:0")
    # a config names a device for the machine that trains it: a sweep's CPU-only driver plans
    # trials for GPU workers, so the config passes here and the trainer refuses it here
    cfg, env = _cfg(device="cuda")
    with pytest.raises(ValueError, match="TrainConfig.device: 'cuda' requested but CUDA"):
        Trainer(cfg, env, Path("/nonexistent/never-made"))


def test_train_on_a_missing_gpu_stops_before_it_says_it_trains(tmp_path: Path, capsys) -> None:
    from flockrl.cli import main

    if torch.cuda.is_available():
        pytest.skip("a GPU is here")
    rc = main(["train", "--preset", "quick", "--device", "cuda", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc != 0 and "TrainConfig.device: 'cuda' requested but CUDA is not available" in err
    assert "training" not in err and "Traceback" not in err and not (tmp_path / "r").exists()


def test_evaluate_names_its_own_options() -> None:
    from flockrl.evaluate import evaluate

    with pytest.raises(ValueError, match="--episodes: must be an int >= 1, got 0"):
        evaluate(policy="baseline", episodes=0)
    with pytest.raises(ValueError, match="--seed: must be below 2\\*\\*63"):
        evaluate(policy="baseline", episodes=2, seed=10**20)


def test_the_env_refuses_actions_and_seeds_that_are_no_numbers() -> None:
    from flockrl.envs import FlockingConfig, FlockingEnv

    env = FlockingEnv(FlockingConfig(n_agents=2, n_obstacles=0), num_envs=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="actions must be real numbers, got dtype torch.bool"):
        env.step(torch.ones(2, 2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="actions must be real numbers, got dtype torch.complex64"):
        env.step(torch.ones(2, 2, 2, dtype=torch.complex64))
    for seed in (1.5, "3", -1, True):
        with pytest.raises(ValueError, match="seed must be an int"):
            env.reset(seed=seed)
    import numpy as np

    env.reset(seed=np.int64(3))  # numpy's ints are ints


# ------------------------------------------------------------------ files that are not ours
def test_a_torch_file_that_is_no_checkpoint_is_named(tmp_path: Path) -> None:
    from flockrl.evaluate import evaluate
    from flockrl.runlog import CHECKPOINT_KEYS

    path = tmp_path / "t.pt"
    torch.save(torch.zeros(3), path)
    with pytest.raises(ValueError, match=r"t.pt is a torch file but not a flockrl checkpoint \(a Tensor"):
        load_checkpoint(path, require=CHECKPOINT_KEYS)
    torch.save({"format": 1, "algo": "matd3"}, path)
    with pytest.raises(ValueError, match=r"not a flockrl checkpoint \(no \['learner'\]"):
        load_checkpoint(path, require=CHECKPOINT_KEYS)
    assert load_checkpoint(path) == {"format": 1, "algo": "matd3"}  # any safe torch file
    run = tmp_path / "run"
    Trainer(*_cfg(), run)
    with pytest.raises(ValueError, match="t.pt is a torch file but not a flockrl checkpoint"):
        evaluate(run, episodes=2, checkpoint=path)


def test_a_resume_from_a_checkpoint_without_a_part_names_the_file_and_the_part(tmp_path: Path) -> None:
    cfg, env = _cfg()
    run = tmp_path / "run"
    t = Trainer(cfg, env, run)
    t.save("latest")
    t.close()
    ck = load_checkpoint(run / "checkpoints" / "latest.pt")
    del ck["rng"]
    torch.save(ck, run / "checkpoints" / "latest.pt")
    with pytest.raises(ValueError, match=r"cannot resume from .*latest.pt: it holds no 'rng'"):
        Trainer(cfg, env, run, resume=True)


def test_an_output_path_that_is_a_folder_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="is a directory: give the name of the file to write"):
        atomic_write_bytes(tmp_path, b"x")


def test_a_pettingzoo_factory_that_refuses_its_kwargs_is_named() -> None:
    from flockrl.envs.vector import pettingzoo_factory

    with pytest.raises(ValueError, match=r"env 'flockrl.envs:parallel_env' refused env_kwargs \{'bogus': 1\}"):
        pettingzoo_factory("flockrl.envs:parallel_env", {"bogus": 1})()
    with pytest.raises(ValueError, match="made a str, not a PettingZoo ParallelEnv"):
        pettingzoo_factory("json:dumps", {"obj": 1})()


def test_the_cli_says_a_run_diverged_in_one_line(tmp_path: Path, capsys) -> None:
    from flockrl.cli import main

    rc = main(["train", "--preset", "quick", "--agents", "2", "--obstacles", "0", "--episodes", "200",
               "--num-envs", "4", "--batch-size", "16", "--learning-starts", "40",
               "--lr-critic", "1e30", "--lr-actor", "1e30", "--grad-clip", "1e30",
               "--no-progress", "--no-tensorboard", "--val-episodes", "0", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 1 and "flockrl train: stopped:" in err and "last good checkpoint" in err
    assert "Traceback" not in err


def test_status_lists_every_run_and_names_the_one_it_cannot_read(tmp_path: Path) -> None:
    """A monitoring command: one run's broken config.yaml (or a sweep's broken sweep.yaml)
    is a row with its reason, not the end of the listing."""
    from flockrl.status import format_status, pending_trials, run_status

    good, bad = tmp_path / "good", tmp_path / "bad"
    Trainer(*_cfg(), good)
    Trainer(*_cfg(), bad)
    (bad / "config.yaml").write_text("train: {episodes: [1,\n")
    rows = [run_status(good), run_status(bad)]
    assert rows[0]["state"] in ("training", "stopped") and rows[0]["error"] is None
    assert rows[1]["state"] == "unreadable" and "invalid YAML (line" in rows[1]["error"]
    text = format_status(rows)
    assert text.splitlines()[-1].startswith(f"{bad}: {bad / 'config.yaml'}: invalid YAML")
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "sweep.yaml").write_text("seeds: 3\n")
    (row,) = pending_trials([sweep])
    assert row["state"] == "unreadable" and "'seeds' must be a non-empty list" in row["error"]


def test_the_report_names_a_broken_config(tmp_path: Path) -> None:
    from flockrl.report import make_report

    run = tmp_path / "run"
    Trainer(*_cfg(), run)
    (run / "config.yaml").write_text("train: {episodes: [1,\n")
    with pytest.raises(ValueError, match=r"config.yaml: invalid YAML \(line"):
        make_report([run], tmp_path / "rep", episodes=2, gifs=False)


def test_output_names_that_would_mislead_are_refused(tmp_path: Path) -> None:
    """GIF bytes under a .png name, and a report over a file."""
    from flockrl.baselines import PotentialFieldController
    from flockrl.envs import FlockingConfig, FlockingEnv
    from flockrl.render import record_episode
    from flockrl.report import make_report

    cfg = FlockingConfig(n_agents=2, n_obstacles=0)
    with pytest.raises(ValueError, match="x.png: the episode is written as a GIF"):
        record_episode(FlockingEnv(cfg), PotentialFieldController(cfg), tmp_path / "x.png", seed=0)
    assert not (tmp_path / "x.png").exists()
    (tmp_path / "rep").write_text("notes")
    with pytest.raises(ValueError, match="rep is a file: the report is a folder"):
        make_report([tmp_path], tmp_path / "rep", gifs=False)


def test_a_resume_says_when_the_log_lost_episodes(tmp_path: Path) -> None:
    cfg, env = _cfg()
    run = tmp_path / "run"
    t = Trainer(cfg, env, run)
    while t.episodes < 4:
        t.step()
    t.save("latest")
    t.close()
    lines = (run / "metrics.csv").read_text().splitlines()
    (run / "metrics.csv").write_text("\n".join(lines[:1] + lines[2:]) + "\n")  # episode 1 gone
    with pytest.warns(RuntimeWarning, match=rf"holds {t.episodes - 1} of the {t.episodes} episodes"):
        Trainer(cfg, env, run, resume=True)


def test_more_worlds_than_memory_holds_is_a_memory_error_naming_num_envs() -> None:
    from flockrl.envs import FlockingConfig, FlockingEnv

    with pytest.raises(MemoryError, match="10000000000 worlds do not fit in memory on cpu"):
        FlockingEnv(FlockingConfig(), num_envs=10**10)  # ~21 TB of random words for the worlds
    env = FlockingEnv(FlockingConfig(), num_envs=2)
    env.num_envs = 10**10  # as if the worlds had fitted once: the reset names it too
    with pytest.raises(MemoryError, match="10000000000 worlds do not fit in memory on cpu"):
        env.reset(seed=0)


def test_a_null_evaluate_block_is_the_default_evaluation(tmp_path: Path, monkeypatch) -> None:
    """`evaluate: null` passed the checks as "left out", then reached every trial as None."""
    import sys
    from types import SimpleNamespace

    import yaml
    from test_sweep import _FakeTune

    import flockrl.sweep as sweep_mod

    tune = _FakeTune()
    monkeypatch.setitem(sys.modules, "ray", SimpleNamespace(tune=tune, is_initialized=lambda: True,
                                                             init=lambda **kw: None))
    monkeypatch.setitem(sys.modules, "ray.tune", tune)
    seen = []

    def fake_trial(config: dict) -> dict:
        seen.append(config["evaluate"])
        d = Path(config["trial"]["dir"])
        (d / "checkpoints").mkdir(parents=True)
        (d / "checkpoints" / "final.pt").write_bytes(b"")
        (d / "eval.json").write_text("{}")
        return {}

    monkeypatch.setattr(sweep_mod, "run_trial", fake_trial)
    monkeypatch.setattr(sweep_mod, "summary", lambda out: None)
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"algos": ["matd3"], "seeds": [0], "evaluate": None}))
    sweep_mod.run_sweep(spec, tmp_path / "out")
    assert seen == [{}]


def test_status_of_a_sweep_whose_spec_broke_lists_its_trials_and_says_why(tmp_path: Path,
                                                                        capsys) -> None:
    from flockrl.cli import main

    sweep = tmp_path / "sweep"
    Trainer(*_cfg(), sweep / "trials" / "matd3-s0")
    (sweep / "sweep.yaml").write_text("algos: matd3\n")  # a string: refused since today
    assert main(["status", str(sweep)]) == 0
    out = capsys.readouterr().out
    assert "trials/matd3-s0" in out and "unreadable" in out and "'algos' must be a non-empty list" in out


def test_trust_env_reaches_the_onnx_loader_from_evaluate_and_the_cli(tmp_path: Path, capsys) -> None:
    pytest.importorskip("onnxruntime")
    import onnx

    from flockrl.cli import main
    from flockrl.evaluate import evaluate
    from flockrl.export import export_run

    run = tmp_path / "run"
    train(*_cfg(), run)
    path = tmp_path / "p.onnx"
    export_run(run, path)
    model = onnx.load(path)
    for p in model.metadata_props:
        if p.key == "flockrl.env":
            p.value = "json:JSONDecoder"
    onnx.save(model, path)
    with pytest.raises(ValueError, match="not one of flockrl's"):
        evaluate(onnx=path, episodes=2)
    with pytest.raises(ValueError, match="has a flocking env config but names 'json:JSONDecoder'"):
        evaluate(onnx=path, episodes=2, trust_env=True)  # trusted: imported, then no flocking env
    assert main(["evaluate", "--onnx", str(path), "--episodes", "2"]) == 2
    assert "not one of flockrl's" in capsys.readouterr().err
    assert main(["evaluate", "--onnx", str(path), "--episodes", "2", "--trust-env"]) == 2
    assert "not a flocking env class" in capsys.readouterr().err


def test_status_reads_a_log_saved_with_a_byte_order_mark(tmp_path: Path) -> None:
    from flockrl.status import run_status

    run = tmp_path / "run"
    train(*_cfg(), run)
    text = (run / "metrics.csv").read_text()
    (run / "metrics.csv").write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert run_status(run)["episodes"] == 8


@pytest.mark.parametrize("block, message", [
    ({"episodes": True}, "evaluate.episodes must be an int >= 1, got True"),
    ({"seed": -1}, "evaluate.seed must be an int >= 0"),
    ({"episdes": 5}, r"unknown evaluate option\(s\) \['episdes'\]"),
])
def test_a_sweeps_evaluate_block_is_checked(tmp_path: Path, block: dict, message: str) -> None:
    import yaml

    from flockrl.sweep import plan

    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"algos": ["matd3"], "seeds": [0], "evaluate": block}))
    with pytest.raises(ValueError, match=message):
        plan(spec, tmp_path / "out")


def test_a_plain_pickle_is_refused_in_words_and_without_torchs_advice(tmp_path: Path) -> None:
    import os
    import pickle
    import warnings

    path = tmp_path / "plain.pt"
    path.write_bytes(pickle.dumps({"run": os.system}, protocol=4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's "please file an issue" warning is not shown
        with pytest.raises(ValueError, match=r"plain.pt: .*refuses to unpickle \(a plain pickle, "
                                             r"not written by torch.save"):
            load_checkpoint(path)


def test_evaluate_says_when_it_replaces_a_larger_evaluation(tmp_path: Path) -> None:
    """A quick 2-episode check written over the run's own eval.json changes what the sweep
    summary, compare and reports read: it is said."""
    import warnings

    from flockrl.evaluate import evaluate

    run = tmp_path / "run"
    train(*_cfg(), run)
    evaluate(run, episodes=4)
    with pytest.warns(UserWarning, match=r"eval.json: replacing an evaluation of 4 episodes from "
                                          r"seed 10000 with one of 2 from seed 10000"):
        evaluate(run, episodes=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evaluate(run, episodes=2)  # the same again: nothing to say
        evaluate(run, episodes=3)  # more episodes: nothing lost


# ------------------------------------------------------------------ one process per run folder
def test_a_second_trainer_on_a_running_runs_folder_is_refused(tmp_path: Path) -> None:
    """Two flockrl train processes on one run folder (a resume typed while the run still
    trains, a sweep trial resumed by hand) would both write metrics.csv and latest.pt; the
    second one's resume would first cut the running one's logs back to its last checkpoint.
    The running trainer holds RUN/.train.lock: a second one, new or resuming, stops before it
    touches anything, and once the first has ended the folder is free again."""
    cfg, env = _cfg()
    run = tmp_path / "run"
    first = Trainer(cfg, env, run)
    first.save("latest")
    before = {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    for resume in (False, True):
        with pytest.raises(ValueError, match=r"run: a flockrl train is running in this run folder"):
            Trainer(cfg, env, run, resume=resume)
    assert {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    first.run()  # ends, and frees the folder
    resumed = Trainer(cfg, env, run, resume=True)
    assert resumed.episodes == cfg.episodes
    resumed.close()
    resumed.close()  # idempotent
    Trainer(cfg, env, run, resume=True).close()


def test_a_trainer_that_fails_to_start_frees_its_folder(tmp_path: Path) -> None:
    cfg, env = _cfg()
    run = tmp_path / "run"
    train(cfg, env, run)
    with pytest.raises(ValueError, match="already holds a run"):
        Trainer(cfg, env, run)  # refused under the lock, which it lets go
    Trainer(cfg, env, run, resume=True).close()


# ------------------------------------------------------------------ kills, from a read-only audit
def test_a_kill_between_best_pt_and_the_next_checkpoint_keeps_val_csv_and_status_right(
        tmp_path: Path) -> None:
    """Killed after a validation wrote best.pt but before the next latest.pt, an exact resume
    (--checkpoint-buffer) replays that validation and scores it again: it is still the best,
    so val.csv reads as the uninterrupted run's (it said best=0 before), and status names the
    validation best.pt holds."""
    from flockrl.status import run_status

    cfg, env = _cfg(checkpoint_buffer=True, val_episodes=2, val_every=6, checkpoint_every=4)
    train(cfg, env, tmp_path / "a")

    class Killed(Exception):
        pass

    b = Trainer(cfg, env, tmp_path / "b")
    real, val_log = b.validate, b.val_log

    def validate():
        real()
        val_log.flush()
        raise Killed  # after best.pt, before the checkpoint of the same episode

    b.validate = validate
    with pytest.raises(Killed):
        b.run()
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "latest.pt")["counters"]["episodes"] == 4
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "best.pt")["best"]["episode"] == 8
    train(cfg, env, tmp_path / "b", resume=True)
    assert (tmp_path / "b" / "val.csv").read_bytes() == (tmp_path / "a" / "val.csv").read_bytes()
    # status reads best.pt's own record: right even where val.csv lost the row that made it
    (tmp_path / "b" / "val.csv").write_text((tmp_path / "b" / "val.csv").read_text().splitlines()[0] + "\n")
    st = run_status(tmp_path / "b")
    record = load_checkpoint(tmp_path / "b" / "checkpoints" / "best.pt")["best"]
    assert (st["best_episode"], st["best_value"], st["best_return"]) == (
        record["episode"], pytest.approx(record["score"][0]), pytest.approx(record["score"][1]))


def test_a_run_killed_before_its_first_checkpoint_starts_again_on_resume(tmp_path: Path) -> None:
    """'Continues a run killed at any moment': before its first checkpoint (5000 episodes into
    a paper run) there is nothing to continue from, and --resume said only 'checkpoint not
    found'; it now starts the run again in its folder, every episode logged once."""
    cfg, env = _cfg(episodes=8, checkpoint_every=8)
    run = tmp_path / "run"
    t = Trainer(cfg, env, run)
    while t.episodes < 4:
        t.step()
    t.close()  # killed
    assert not (run / "checkpoints" / "latest.pt").exists() and (run / "metrics.csv").is_file()
    with pytest.warns(RuntimeWarning, match="no checkpoint yet .* starts again from episode 0"):
        train(cfg, env, run, resume=True)
    assert [int(float(e)) for e in read_csv(run / "metrics.csv")["episode"]] == list(range(1, 9))
    assert len(json.loads((run / "system.json").read_text())) == 1


def test_the_temporary_files_of_writes_a_kill_cut_off_are_removed_on_the_next_start(
        tmp_path: Path) -> None:
    cfg, env = _cfg()
    run = tmp_path / "run"
    t = Trainer(cfg, env, run)
    t.save("latest")
    t.close()
    cut = [run / "checkpoints" / ".latest.pt.k2j4.tmp", run / ".config.yaml.x1.tmp",
           run / ".system.json.q.tmp"]
    others = [run / ".eval.json.e7.tmp", run / "checkpoints" / "notes.tmp"]  # not the trainer's
    for p in (*cut, *others):
        p.write_bytes(b"half a file")
    Trainer(cfg, env, run, resume=True).close()
    assert not any(p.exists() for p in cut) and all(p.exists() for p in others)


def test_a_checkpoint_that_cannot_be_written_names_the_file_and_the_cause(
        tmp_path: Path, monkeypatch, capsys) -> None:
    """A full disk: torch's zip writer raises RuntimeError('[enforce fail at
    inline_container.cc] ... unexpected pos'), with the OSError only as its context."""
    import errno

    from flockrl import cli, runlog
    from flockrl.runlog import save_checkpoint

    path = tmp_path / "latest.pt"
    save_checkpoint(path, {"x": torch.zeros(2)})
    before = path.read_bytes()

    def full(payload, f):
        f.write(b"PK")
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 36") from None

    monkeypatch.setattr(runlog.torch, "save", full)
    with pytest.raises(OSError, match=r"cannot write checkpoint .*latest.pt \(the one there before "
                                      r"is kept\): No space left on device") as info:
        save_checkpoint(path, {"x": torch.ones(2)})
    assert info.value.errno == errno.ENOSPC
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]
    # the CLI says it in one line, not with a traceback
    monkeypatch.setattr(cli, "_train", lambda ns: save_checkpoint(path, {}))
    assert cli.main(["train"]) == 1
    assert capsys.readouterr().err.strip().splitlines() == [
        (f"flockrl train: error: cannot write checkpoint {path} (the one there before is kept): "
         "No space left on device")]


@pytest.mark.parametrize("gain", [0.0, -0.5, 1.5, float("nan")])
def test_baseline_velocity_gain_out_of_range_is_refused(gain: float) -> None:
    from flockrl.baselines import PotentialFieldGains

    with pytest.raises(ValueError, match=r"PotentialFieldGains.velocity_gain: must be in \(0, 1\]"):
        PotentialFieldGains(velocity_gain=gain)


def test_own_first_without_shared_networks_is_refused_by_name(tmp_path: Path) -> None:
    """--own-first reorders a shared critic's input; with own networks it would change nothing
    and is refused before any run folder exists, naming the field and what it needs."""
    from flockrl.cli import main

    out = tmp_path / "run"
    assert main(["train", "--preset", "quick", "--own-first", "--out", str(out)]) == 2
    assert not out.exists()
    with pytest.raises(ValueError, match=r"TrainConfig: own_first must be False without share_params"):
        resolve_config("quick", {"own_first": True}, {})
