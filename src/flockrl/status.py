"""Where runs stand: episodes logged of those configured, finished or not, speed and time left.

``flockrl status PATH ...`` takes run folders, sweep folders (their trials) and folders of run
folders (``runs/``). A sweep's trials that have not started yet (a later stage, a seed still
queued) are listed as ``pending``. For each run it reads only what is cheap to read while the
run trains:

* the episodes logged, from the last line of ``metrics.csv`` (read from the end of the file);
* the episodes configured, from ``config.yaml``;
* the state: ``done`` (``checkpoints/final.pt``), ``stopped`` (the trainer marked its last
  start in ``system.json`` as ended: a signal, an error; ``flockrl train --resume RUN``
  continues it), ``training`` or ``stopped`` for a start not marked as ended: where it runs
  on this machine (its ``host``), by whether a process holds the run's ``.train.lock``, so a
  run killed outright shows as stopped at once; for a start on another machine (a cluster's
  trial) or one recorded before hosts were, ``training`` while ``metrics.csv`` was written in
  the last ``active_s`` seconds; or ``unreadable`` (a ``config.yaml`` or ``sweep.yaml`` that
  cannot be read, with the reason);
* the validation kept as ``checkpoints/best.pt``, from its own record (its episode, the value
  of the run's ``best_metric`` and the return), or from ``val.csv`` while it is being written;
* the speed, in episodes per minute between the newest checkpoint at least a minute older than
  the newest log row and that row (the checkpoint's own counters, read memory-mapped, so a
  checkpoint holding the replay buffer costs nothing to look at), and the time left at it.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from flockrl.machine import read_starts
from flockrl.runlog import folder_locked, peek_checkpoint

__all__ = ["best_cell", "find_runs", "format_status", "pending_trials", "run_status"]

ACTIVE_S = 120.0
"""A run whose metrics.csv changed within this many seconds counts as training."""


def find_runs(paths: Iterable[Path | str], strict: bool = True) -> list[Path]:
    """Run folders under ``paths``: a run folder itself, a sweep folder's trials, or the run
    folders one level inside a folder. FileNotFoundError naming a path that holds none.

    A sweep folder whose ``sweep.yaml`` cannot be read raises its ValueError, unless
    ``strict`` is False (``flockrl status``): its trial folders on disk are then listed, in
    name order, and :func:`pending_trials` reports the sweep as ``unreadable``."""
    runs: list[Path] = []
    for p in map(Path, paths):
        if (p / "config.yaml").is_file():
            runs.append(p)
        elif (p / "sweep.yaml").is_file():
            from flockrl.sweep import trial_dirs

            try:
                runs.extend(trial_dirs(p))
            except ValueError:
                if strict:
                    raise
                runs.extend(_run_folders_in(p / "trials"))
        else:
            inside = _run_folders_in(p)
            if not inside:
                raise FileNotFoundError(f"{p} is not a run folder, a sweep folder or a folder of runs")
            runs.extend(inside)
    return runs


def _run_folders_in(folder: Path) -> list[Path]:
    """The run folders (holding a config.yaml) directly inside ``folder``, by name."""
    return sorted(d for d in folder.iterdir() if (d / "config.yaml").is_file()) if folder.is_dir() else []


def pending_trials(paths: Iterable[Path | str]) -> list[dict[str, Any]]:
    """Rows like :func:`run_status`'s, state ``pending``, for the trials of each sweep folder
    among ``paths`` that have no run folder yet, in the sweep's order; a sweep folder whose
    ``sweep.yaml`` cannot be read is one row, state ``unreadable``, with the reason in
    ``error``."""
    from flockrl.run_config import TrainConfig
    from flockrl.sweep import expand, load_spec

    rows = []
    for p in map(Path, paths):
        if (p / "config.yaml").is_file() or not (p / "sweep.yaml").is_file():
            continue
        try:
            trials = expand(load_spec(p / "sweep.yaml"))
        except (OSError, ValueError) as exc:
            rows.append(_row(p, None, None, None, "unreadable", error=str(exc)))
            continue
        for trial in trials:
            if not (run := p / "trials" / trial.name).exists():
                rows.append(_row(run, trial.train.get("algo"), trial.train.get("seed"),
                                 trial.train.get("episodes", TrainConfig().episodes), "pending"))
    return rows


def _row(run: Path, algo: Any, seed: Any, configured: Any, state: str, **known: Any) -> dict[str, Any]:
    """A row of :func:`run_status`: the given values, and None (0 episodes) for the others."""
    row = {"run": str(run), "algo": algo, "seed": seed, "episodes": 0, "configured": configured,
           "state": state, "episodes_per_min": None, "minutes_left": None, "recent_return": None,
           "recent_episodes": 0, "best_metric": None, "best_value": None, "best_episode": None,
           "best_return": None, "error": None}
    unknown = set(known) - set(row)
    if unknown:
        raise TypeError(f"not a status field: {sorted(unknown)}")
    return row | known


def _tail_rows(path: Path, block: int = 16384) -> list[dict[str, str]]:
    """The complete rows in the last ``block`` bytes of a CSV file, as {column: text}."""
    try:
        with path.open("rb") as f:
            header = f.readline().decode("utf-8-sig", errors="replace").strip().split(",")
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - block))
            # from the start, the header comes again, after any byte-order mark
            lines = f.read().decode("utf-8-sig" if size <= block else "utf-8",
                                    errors="replace").splitlines()
    except OSError:
        return []
    rows = []
    for line in lines[1:] if size > block else lines:  # the first line may be cut
        cells = line.split(",")
        if len(cells) == len(header) and cells != header:
            rows.append(dict(zip(header, cells, strict=True)))
    return rows


def _last_start(run: Path) -> tuple[float, float] | None:
    """(time, episodes) of the run's last start or resume, from system.json's last entry;
    None when it does not say."""
    try:
        last = read_starts(run / "system.json")[-1]
        started = dt.datetime.fromisoformat(last["started"]).timestamp()
        return started, float(last["episode"])
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None


def _checkpoint_point(run: Path, until: float, span_s: float = 60.0) -> tuple[float, float] | None:
    """(time, episodes) to measure the speed from: the newest checkpoint written at least
    ``span_s`` seconds before ``until`` since the run's last start (system.json), else that
    start itself, else the oldest checkpoint; None when none reads.

    Checkpoints from before the last start are not used: the time a run stood stopped is not
    training time, and a ``best.pt`` written after the checkpoint a resume went back to
    belongs to episodes the resume threw away. Measured from the start, the speed includes
    the replay buffer's refill when the checkpoint did not hold the buffer (no updates: faster
    than training, for ``learning_starts / (num_envs * max_steps)`` vector steps)."""
    folder = run / "checkpoints"
    start = _last_start(run)
    # (mtime, path), newest first: each file is stat'ed once
    cks = sorted(((p.stat().st_mtime, p) for p in folder.glob("*.pt") if p.is_file()), reverse=True) \
        if folder.is_dir() else []
    if start is not None:
        cks = [c for c in cks if c[0] >= start[0]]
    old_enough = [c for c in cks if until - c[0] >= span_s]
    if not old_enough and start is not None:
        return start
    for mtime, path in old_enough[:1] or cks[-1:]:
        try:  # being written, or not a flockrl checkpoint: no speed, and no error
            return mtime, float((peek_checkpoint(path) or {})["counters"]["episodes"])
        except (KeyError, TypeError, ValueError):
            return None
    return None


def _stop_recorded(starts: list[dict[str, Any]]) -> bool:
    """Whether the last of a run's starts (its system.json) is marked as ended
    (:func:`flockrl.machine.record_stop`); False for a start still running, one killed
    outright, and runs without the file."""
    return bool(starts) and "stopped" in starts[-1]


def _lock_held_here(run: Path, starts: list[dict[str, Any]]) -> bool | None:
    """Whether the trainer of the run's last start (``starts``: its system.json) holds
    ``.train.lock``, where that start runs on this machine (its ``host``); None where this
    machine cannot tell (another host, a start recorded before hosts were, no lock file)."""
    import platform

    if not starts or starts[-1].get("host") != platform.node():
        return None
    return folder_locked(run, ".train.lock")


def run_status(run: Path | str, now: float | None = None, active_s: float = ACTIVE_S) -> dict[str, Any]:
    """The state of one run folder (see the module docstring).

    Returns ``{"run", "algo", "seed", "episodes", "configured", "state", "episodes_per_min",
    "minutes_left", "recent_return", "recent_episodes", "best_metric", "best_value",
    "best_episode", "best_return", "error"}``: ``recent_return`` is the mean return of the last ``recent_episodes``
    logged episodes (those in the file's last 16 kB); ``best_*`` describe the validation kept as
    best.pt; numbers are None where they cannot be known yet. A run whose config.yaml cannot
    be read is state ``unreadable``, with the reason in ``error`` (None otherwise).
    """
    from flockrl.runlog import read_yaml

    run = Path(run)
    now = time.time() if now is None else now
    try:
        cfg = read_yaml(run / "config.yaml", "config")
    except (OSError, ValueError) as exc:  # one bad run does not hide the others
        return _row(run, None, None, None, "unreadable", error=str(exc))
    section = cfg.get("train")
    train: dict[str, Any] = section if isinstance(section, dict) else {}
    metrics = run / "metrics.csv"
    logged_at = metrics.stat().st_mtime if metrics.is_file() else None
    tail = _tail_rows(metrics) if logged_at is not None else []
    episodes = int(float(tail[-1]["episode"])) if tail else 0
    configured = train.get("episodes")
    if (run / "checkpoints" / "final.pt").is_file():
        state = "done"
    elif _stop_recorded(starts := read_starts(run / "system.json")):  # marked as ended
        state = "stopped"
    elif (held := _lock_held_here(run, starts)) is not None:  # this machine knows: no guessing
        state = "training" if held else "stopped"
    elif logged_at is not None and now - logged_at <= active_s:
        state = "training"
    else:
        state = "stopped"
    rate = left = None
    point = _checkpoint_point(run, logged_at) if state == "training" and logged_at is not None else None
    if point is not None and logged_at is not None:
        dt = logged_at - point[0]
        if dt > 1.0 and episodes > point[1]:
            rate = (episodes - point[1]) / dt * 60.0
            if isinstance(configured, (int, float)):
                left = max(0.0, configured - episodes) / rate
    metric, value, at, ret = _best_validation(run, train)
    returns = [float(r["reward_total"]) for r in tail if r.get("reward_total")]
    recent = float(sum(returns) / len(returns)) if returns else math.nan
    return _row(run, train.get("algo"), train.get("seed"), configured, state, episodes=episodes,
                episodes_per_min=rate, minutes_left=left,
                recent_return=None if math.isnan(recent) else recent, recent_episodes=len(returns),
                best_metric=metric, best_value=value, best_episode=at, best_return=ret)


def _best_validation(run: Path, train: dict[str, Any]) -> tuple[str, float | None, int | None,
                                                                  float | None]:
    """``(metric, value, episode, return)`` of the validation best.pt holds: from best.pt's own
    record, which says what it scored (after a kill, val.csv may have lost the row that made it:
    the resume cuts the log back to its checkpoint); from val.csv's last ``best`` row while
    best.pt cannot be read (being written)."""
    metric = str(train.get("best_metric", "success"))
    ck = peek_checkpoint(run / "checkpoints" / "best.pt")
    record = ck.get("best") if ck is not None else None
    if isinstance(record, dict) and isinstance(record.get("score"), (list, tuple)):
        value, ret = (float(v) for v in record["score"][:2])
        from flockrl.run_config import names_flocking_env

        if not names_flocking_env(str(train.get("env", "flocking"))):
            metric = "reward_total"  # a PettingZoo run's best.pt maximises the return
        return metric, value, int(record["episode"]), ret
    rows = [r for r in _tail_rows(run / "val.csv") if r.get("best") == "1" and r.get(metric)]
    if not rows:
        return metric, None, None, None
    if math.isnan(float(rows[-1][metric])):  # a PettingZoo run: only the return is known
        metric = "reward_total"
    return (metric, float(rows[-1][metric]), int(float(rows[-1]["episode"])),
            float(rows[-1]["reward_total"]))


def best_cell(r: dict[str, Any]) -> str:
    """'success 0.98 (return 141.2) at 50000', or '-' before the first validation."""
    if r.get("best_value") is None:
        return "-"
    ret = "" if r["best_metric"] == "reward_total" else f" (return {r['best_return']:.1f})"
    return f"{r['best_metric']} {r['best_value']:.3g}{ret} at {r['best_episode']}"


def format_status(rows: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of :func:`run_status` rows."""
    def cell(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    head = ["run", "algo", "seed", "episodes", "state", "ep/min", "left", "recent return",
            "best.pt (validation)"]
    def text(v: Any) -> str:
        return "-" if v is None else str(v)

    body = [[r["run"], text(r["algo"]), text(r["seed"]),
             f"{r['episodes']}/{text(r['configured'])}" if r["configured"] is not None or r["episodes"]
             else "-", r["state"],
             cell(r["episodes_per_min"], ".0f"),
             "-" if r["minutes_left"] is None else f"{r['minutes_left']:.0f} min",
             cell(r["recent_return"], ".1f"),
             best_cell(r)] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]
    lines = ["  ".join(x.ljust(w) for x, w in zip(line, widths, strict=True)).rstrip()
             for line in [head, *body]]
    return "\n".join(lines + [f"{r['run']}: {r['error']}" for r in rows if r.get("error")])
