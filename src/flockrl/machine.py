"""What a run was computed on: the software, the CPU or GPU, and the kernels flockrl picked.

Float rounding depends on the kernels, and :mod:`flockrl.nets` picks some of them by the CPU
(:func:`~flockrl.nets.narrow_kernel`, :func:`~flockrl.nets.fp32_matmul_route`, oneDNN's bf16
switch), so a seeded run is bit-reproducible only on the same kind of machine. Training
records :func:`machine_info` in the run folder's ``system.json``, one entry per start or
resume, so a reader can tell which machines (and kernels) produced a run.
"""

from __future__ import annotations

import datetime as dt
import functools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

import flockrl
from flockrl.devices import check_device
from flockrl.nets import cpuinfo_field, update_kernels
from flockrl.runlog import atomic_write_bytes

__all__ = ["cpu_model", "machine_info", "record_start", "source_revision"]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``)."""
    return cpuinfo_field("model name") or platform.processor() or "unknown CPU"


def source_revision(package_dir: Path | None = None) -> dict[str, Any] | None:
    """The git commit of the source a run imports flockrl from, where it is a git checkout.

    Returns ``{"commit": sha, "dirty": bool}`` (``dirty``: the package's tracked files differ
    from that commit), or None where ``package_dir`` (default: flockrl's own) is not tracked by
    git (a wheel in site-packages, even one inside a checkout) or git is not installed.
    flockrl's own is asked once per process, at the first call: a process runs the code it
    imported, whatever the checkout holds later.
    """
    if package_dir is None:  # flockrl's own: asked once per process (three git calls)
        own = _own_source()
        return dict(own) if own is not None else None
    pkg = Path(package_dir)

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(pkg), *args], capture_output=True, text=True,
                                 timeout=10, check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    if git("ls-files", "--error-unmatch", "__init__.py") is None:
        return None
    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no", "--", ".")
    if commit is None or status is None:
        return None
    return {"commit": commit, "dirty": bool(status)}


@functools.cache
def _own_source() -> dict[str, Any] | None:
    """:func:`source_revision` of the package this process imported, at its first asking (the
    code a process runs is what it imported, whatever the checkout holds later)."""
    return source_revision(Path(flockrl.__file__).parent)


def machine_info(device: torch.device | str = "cpu", precision: str = "fp32") -> dict[str, Any]:
    """The software versions (and ``source``, :func:`source_revision`), the machine and the
    update's kernels for ``device``.

    ``kernels`` holds what a learner of this ``precision`` uses there: the narrow layers'
    kernel and the float32 matmul route on the CPU, and how bf16 products are made
    ('onednn-switch', 'autocast', or 'autocast-emulated' where the CPU has no bf16).
    """
    device = check_device(device, "device")
    info: dict[str, Any] = {
        "flockrl": flockrl.__version__,
        "source": source_revision(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "device": str(device),
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    info["kernels"] = update_kernels(device, precision).as_dict()
    return info


def read_starts(path: Path) -> list[dict[str, Any]]:
    """The entries of a run's ``system.json`` (:func:`record_start`), each a dict; empty where the
    file is missing or unreadable (runs from before it, or a file edited by hand)."""
    try:
        starts = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return []
    return [s for s in starts if isinstance(s, dict)] if isinstance(starts, list) else []


def record_start(path: Path, episode: int, info: dict[str, Any]) -> list[dict[str, Any]]:
    """Append this start's :func:`machine_info` ``info`` (with the time and the episode it starts
    at) to the JSON list in ``path``, written atomically; returns the list. Training reads
    ``info`` before it makes the run folder, so a bad kernel variable fails before anything is
    written.

    An unreadable file (cut off by a crash before atomic writes, edited by hand) is kept as
    ``path.corrupt`` and the list starts again, rather than stopping the run.
    """
    starts: list[dict[str, Any]] = []
    if path.is_file():
        try:
            loaded = json.loads(path.read_text())
            if not isinstance(loaded, list):
                raise ValueError("not a list")
            starts = loaded
        except (ValueError, UnicodeDecodeError) as exc:
            print(f"{path}: unreadable ({exc}); kept as {path.name}.corrupt, starting a new list",
                  file=sys.stderr)
            path.replace(path.with_name(path.name + ".corrupt"))
    # host: where the start runs, so status can ask that machine's kernel whether it still does
    entry = {"started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
             "episode": episode, "host": platform.node(), **info}
    starts.append(entry)
    atomic_write_bytes(path, (json.dumps(starts, indent=1) + "\n").encode())
    return starts


def record_stop(path: Path, episode: int) -> None:
    """Mark the last start in ``path`` (:func:`record_start`) as ended, however it ended (done,
    a signal, an error), with the time and the episode it stopped at, so ``flockrl status``
    can tell a stopped run from a running one at once. A run killed outright (SIGKILL, a
    crash of the machine) leaves its start unmarked; status then judges by the logs' age."""
    starts = read_starts(path)
    if not starts or "stopped" in starts[-1]:
        return
    starts[-1].update(stopped=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                      stopped_episode=int(episode))
    atomic_write_bytes(path, (json.dumps(starts, indent=1) + "\n").encode())


def main(argv: list[str] | None = None) -> None:
    """``python -m flockrl.machine [--device D] [--precision P]``: print :func:`machine_info`
    as one JSON line (what a bug report or a benchmark's machine line should carry)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m flockrl.machine", description=main.__doc__)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    args = p.parse_args(argv)
    print(json.dumps(machine_info(args.device, args.precision)))


if __name__ == "__main__":
    main()
