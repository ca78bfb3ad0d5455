"""flockrl status: episodes, state, speed and time left from run folders, against hand-made ones."""

import json
import os
import time
from pathlib import Path

import pytest
import torch
import yaml

from flockrl.cli import main
from flockrl.status import find_runs, format_status, pending_trials, run_status
from flockrl.train import METRIC_COLUMNS


def _run(root: Path, name: str, logged: int, configured: int = 1000) -> Path:
    """A run folder with config.yaml and ``logged`` rows of metrics.csv (return = -episode)."""
    run = root / name
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.yaml").write_text(yaml.safe_dump({"train": {"algo": "matd3", "seed": 3,
                                                               "episodes": configured}, "env": {}}))
    rows = [",".join(METRIC_COLUMNS)]
    for e in range(1, logged + 1):
        cells = {c: "0" for c in METRIC_COLUMNS} | {"episode": str(e), "reward_total": str(-e)}
        rows.append(",".join(cells[c] for c in METRIC_COLUMNS))
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    return run


def _checkpoint(run: Path, name: str, episodes: int, mtime: float) -> None:
    path = run / "checkpoints" / name
    torch.save({"counters": {"episodes": episodes, "env_steps": 0, "updates": 0}}, path)
    os.utime(path, (mtime, mtime))


def test_a_training_run_gets_its_speed_and_time_left(tmp_path: Path) -> None:
    run = _run(tmp_path, "a", logged=3000, configured=9000)
    t = (run / "metrics.csv").stat().st_mtime
    _checkpoint(run, "ep0001000.pt", 1000, t - 600)
    _checkpoint(run, "latest.pt", 2000, t - 120)  # the newest: 1000 episodes in the last 2 min
    s = run_status(run, now=t + 5)
    assert s["state"] == "training" and s["episodes"] == 3000 and s["configured"] == 9000
    assert s["episodes_per_min"] == pytest.approx(500.0)
    assert s["minutes_left"] == pytest.approx(12.0)  # 6000 episodes at 500 a minute
    # the return is the mean over the rows in the file's last 16 kB, which end at episode 3000
    n = s["recent_episodes"]
    assert 10 < n < 3000 and s["recent_return"] == pytest.approx(-(3000 + 3001 - n) / 2)
    assert s["algo"] == "matd3" and s["seed"] == 3
    # a checkpoint written seconds ago is not a base for the speed: the one before it is
    _checkpoint(run, "latest.pt", 2990, t - 2)
    _checkpoint(run, "ep0002000.pt", 2000, t - 120)
    assert run_status(run, now=t + 5)["episodes_per_min"] == pytest.approx(500.0)


def test_stopped_and_done_runs(tmp_path: Path) -> None:
    run = _run(tmp_path, "b", logged=50)
    t = (run / "metrics.csv").stat().st_mtime
    _checkpoint(run, "latest.pt", 40, t - 10)
    stopped = run_status(run, now=t + 3600)
    assert stopped["state"] == "stopped" and stopped["episodes_per_min"] is None
    _checkpoint(run, "final.pt", 50, t)
    assert run_status(run, now=t + 1)["state"] == "done"
    empty = _run(tmp_path, "c", logged=0)
    s = run_status(empty, now=t)
    assert s["episodes"] == 0 and s["recent_return"] is None and s["minutes_left"] is None


def test_a_checkpoint_being_written_gives_no_speed_and_no_error(tmp_path: Path) -> None:
    run = _run(tmp_path, "d", logged=100)
    t = (run / "metrics.csv").stat().st_mtime
    (run / "checkpoints" / "latest.pt").write_bytes(b"half a file")
    s = run_status(run, now=t)
    assert s["state"] == "training" and s["episodes_per_min"] is None


def test_paths_and_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = _run(tmp_path / "runs", "a", 10), _run(tmp_path / "runs", "b", 20)
    assert find_runs([tmp_path / "runs"]) == [a, b]
    assert find_runs([b]) == [b]
    with pytest.raises(FileNotFoundError, match="not a run folder"):
        find_runs([tmp_path / "nothing"])
    assert main(["status", str(tmp_path / "runs")]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:5] == ["run", "algo", "seed", "episodes", "state"]
    assert "10/1000" in table[1] and "20/1000" in table[2]
    assert main(["status", str(b), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 20
    assert main(["status", str(tmp_path / "nothing")]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert format_status([]) .startswith("run")


def test_a_sweeps_trials_not_started_yet_are_pending(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "sweep.yaml").write_text(yaml.safe_dump({
        "name": "s", "algos": ["matd3", "maddpg"], "seeds": [1, 2], "train": {"episodes": 50},
        "stages": [{"name": "a"}, {"name": "b"}]}))
    started = _run(sweep / "trials", "matd3-a-s1", 10, configured=50)
    assert find_runs([sweep]) == [started]
    pending = pending_trials([sweep, started])  # a run folder among the paths adds nothing
    assert [Path(r["run"]).name for r in pending] == [
        "matd3-b-s1", "matd3-a-s2", "matd3-b-s2", "maddpg-a-s1", "maddpg-b-s1", "maddpg-a-s2",
        "maddpg-b-s2"]
    assert all(r["state"] == "pending" and r["episodes"] == 0 and r["configured"] == 50
               for r in pending)
    assert (pending[0]["algo"], pending[0]["seed"]) == ("matd3", 1)
    assert (pending[-1]["algo"], pending[-1]["seed"]) == ("maddpg", 2)
    assert main(["status", str(sweep)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 1 + 1 + 7 and "10/50" in table[1]
    assert table[2].split()[1:5] == ["matd3", "1", "0/50", "pending"]


def test_speed_base_time_left_and_state_boundaries_by_hand(tmp_path: Path) -> None:
    """The arithmetic of the speed and time left against hand computations, where the
    checkpoint to measure from is not the obvious one."""
    run = _run(tmp_path, "e", logged=3000, configured=9000)
    t = (run / "metrics.csv").stat().st_mtime
    # no checkpoint a minute older than the last row: the oldest one is the base, 600 episodes
    # in 50 s = 720 a minute (the newest would give 300 in 20 s = 900), 6000 left: 8.33 min
    _checkpoint(run, "ep0002400.pt", 2400, t - 50)
    _checkpoint(run, "latest.pt", 2700, t - 20)
    s = run_status(run, now=t + 1)
    assert s["episodes_per_min"] == pytest.approx(720.0)
    assert s["minutes_left"] == pytest.approx(6000 / 720)
    # several a minute older: the newest of them (2000 at t - 100: 1000 in 100 s = 600 a minute)
    _checkpoint(run, "ep0001000.pt", 1000, t - 400)
    _checkpoint(run, "ep0002000.pt", 2000, t - 100)
    assert run_status(run, now=t + 1)["episodes_per_min"] == pytest.approx(600.0)
    # the state: training up to ACTIVE_S (120 s) after the last write, stopped after, with no
    # speed and no time left
    assert run_status(run, now=t + 120.0)["state"] == "training"
    late = run_status(run, now=t + 120.5)
    assert late["state"] == "stopped" and late["episodes_per_min"] is None
    assert late["minutes_left"] is None and late["episodes"] == 3000
    # a run past its configured episodes (config edited, say): no time left, not a negative one
    over = _run(tmp_path, "f", logged=3000, configured=2500)
    t = (over / "metrics.csv").stat().st_mtime
    _checkpoint(over, "latest.pt", 2000, t - 100)
    s = run_status(over, now=t)
    assert s["episodes_per_min"] == pytest.approx(600.0) and s["minutes_left"] == 0.0
    # no speed from a base under a second before the last row, or one with no fewer episodes
    for name, (episodes, age) in {"g": (2900, 0.5), "h": (3000, 100.0)}.items():
        r = _run(tmp_path, name, logged=3000)
        t = (r / "metrics.csv").stat().st_mtime
        _checkpoint(r, "latest.pt", episodes, t - age)
        s = run_status(r, now=t)
        assert s["state"] == "training" and s["episodes_per_min"] is None, name
        assert s["minutes_left"] is None, name


def test_after_a_resume_the_speed_is_measured_from_the_resume(tmp_path: Path) -> None:
    """Checkpoints written before the last start (system.json) are not a base: the hours a run
    stood stopped are not training time, and a best.pt from the stretch the resume threw away
    counts episodes of another history. Until a checkpoint of the resumed stretch is a minute
    old, the start itself is the base."""
    import datetime as dt

    run = _run(tmp_path, "r", logged=3000, configured=9000)
    t = (run / "metrics.csv").stat().st_mtime
    _checkpoint(run, "latest.pt", 2000, t - 7200 - 60)  # the resume went back to it, 2 h later
    _checkpoint(run, "best.pt", 2500, t - 7200)  # written before the kill, after latest.pt
    started = dt.datetime.fromtimestamp(t - 100, dt.UTC).isoformat(timespec="seconds")
    (run / "system.json").write_text(json.dumps([
        {"started": "2026-01-01T00:00:00+00:00", "episode": 0},
        {"started": started, "episode": 2000}]))
    start = dt.datetime.fromisoformat(started).timestamp()  # whole seconds
    s = run_status(run, now=t + 1)
    assert s["episodes_per_min"] == pytest.approx(1000 / (t - start) * 60)  # about 600, not 8
    assert s["minutes_left"] == pytest.approx(6000 / s["episodes_per_min"])
    # once the resumed stretch has a checkpoint a minute old, that one is the base
    _checkpoint(run, "latest.pt", 2400, t - 80)
    assert run_status(run, now=t + 1)["episodes_per_min"] == pytest.approx(600 / 80 * 60)


def test_recent_return_and_the_validation_kept_as_best_by_hand(tmp_path: Path) -> None:
    from flockrl.train import VAL_COLUMNS

    # a metrics.csv under 16 kB is read whole: returns -1 ... -50, mean -25.5, header left out
    run = _run(tmp_path, "v", logged=50)
    assert (run / "metrics.csv").stat().st_size < 16384
    s = run_status(run)
    assert s["recent_episodes"] == 50 and s["recent_return"] == pytest.approx(-25.5)
    assert s["best_value"] is None and s["best_episode"] is None

    # best.pt is the last validation marked best, on the run's best_metric
    def val(rows: list[dict[str, float]]) -> None:
        lines = [",".join(VAL_COLUMNS)]
        for r in rows:
            cells = {c: "0" for c in VAL_COLUMNS} | {c: str(v) for c, v in r.items()}
            lines.append(",".join(cells[c] for c in VAL_COLUMNS))
        (run / "val.csv").write_text("\n".join(lines) + "\n")

    val([{"episode": 10, "success": 0.5, "in_formation": 0.9, "reward_total": -300, "best": 1},
         {"episode": 20, "success": 0.8, "in_formation": 0.7, "reward_total": -200, "best": 1},
         {"episode": 30, "success": 0.6, "in_formation": 0.95, "reward_total": -150, "best": 0}])
    s = run_status(run)
    assert (s["best_metric"], s["best_value"], s["best_episode"], s["best_return"]) == (
        "success", 0.8, 20, -200.0)
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    cfg["train"]["best_metric"] = "in_formation"
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    s = run_status(run)
    assert (s["best_metric"], s["best_value"], s["best_episode"]) == ("in_formation", 0.7, 20)


def _long_tiny_run():
    """A tiny run configured for far more episodes than a test trains of it."""
    from flockrl.train import resolve_config

    return resolve_config(None, {
        "episodes": 400, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
        "learning_starts": 40, "train_every": 10, "tensorboard": False, "progress": False,
        "num_units": 8, "val_episodes": 0, "checkpoint_every": 8},
        {"n_agents": 2, "n_obstacles": 0, "max_steps": 10})


def test_a_run_stopped_by_a_signal_is_stopped_at_once(tmp_path: Path) -> None:
    """The trainer marks its start in system.json as ended, however it ends: a run stopped by
    SIGINT or SIGTERM a second ago is 'stopped', not 'training' for two minutes; a resume
    starts a new, unmarked, entry. A start without the mark (a run killed outright) is still
    judged by the age of its logs."""
    import signal

    from flockrl.machine import read_starts
    from flockrl.train import Trainer

    cfg, env_cfg = _long_tiny_run()
    run = tmp_path / "run"
    t = Trainer(cfg, env_cfg, run)
    calls = []

    def stop_after_first_checkpoint(metrics: dict) -> None:
        calls.append(metrics)
        os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt, match="stopped by signal"):
        t.run(stop_after_first_checkpoint)
    starts = read_starts(run / "system.json")
    assert len(starts) == 1 and starts[0]["stopped_episode"] == t.episodes
    s = run_status(run)  # the logs were written just now
    assert s["state"] == "stopped" and s["episodes"] == t.episodes < 400
    resumed = Trainer(cfg, env_cfg, run, resume=True)
    assert "stopped" not in read_starts(run / "system.json")[-1]
    assert run_status(run)["state"] == "training"  # unmarked, logs fresh
    resumed.run()
    assert run_status(run)["state"] == "done"
    assert [("stopped" in e) for e in read_starts(run / "system.json")] == [True, True]


def test_an_unreadable_run_shows_dashes_not_none(tmp_path: Path) -> None:
    run = tmp_path / "bad"
    run.mkdir()
    (run / "config.yaml").write_text("train: [unclosed\n")
    row = run_status(run)
    assert row["state"] == "unreadable" and row["error"]
    line = format_status([row]).splitlines()[1]
    assert "None" not in line and line.split()[1:4] == ["-", "-", "-"]


def test_a_run_on_this_machine_is_judged_by_its_lock_not_the_age_of_its_logs(tmp_path: Path) -> None:
    """A start recorded on this host is training exactly while a process holds its
    .train.lock: killed outright a second ago (lock gone, start not marked, logs fresh) it is
    stopped at once, and training with logs an hour old it is training. A start on another
    host, or from before hosts were recorded, is still judged by the age of its logs."""
    import json

    from flockrl.runlog import folder_lock
    from flockrl.train import Trainer

    cfg, env_cfg = _long_tiny_run()
    run = tmp_path / "run"
    t = Trainer(cfg, env_cfg, run)
    while t.episodes < 8:
        t.step()
    t.metrics.flush()
    assert run_status(run)["state"] == "training"  # held by t
    later = time.time() + 3600  # the logs an hour old: still training, the lock says so
    assert run_status(run, now=later)["state"] == "training"
    t._lock.close()  # killed outright: the kernel drops the lock, nothing marks the start
    assert "stopped" not in json.loads((run / "system.json").read_text())[-1]
    assert run_status(run)["state"] == "stopped"
    # the probe does not get in a starting trainer's way
    with folder_lock(run, ".train.lock", "busy"):
        assert run_status(run, now=later)["state"] == "training"
    # another host's start: only its logs' age tells
    starts = json.loads((run / "system.json").read_text())
    for host in ("another-machine", None):
        if host is None:
            del starts[-1]["host"]
        else:
            starts[-1]["host"] = host
        (run / "system.json").write_text(json.dumps(starts))
        assert run_status(run)["state"] == "training"
        assert run_status(run, now=later)["state"] == "stopped"
    t.close()
