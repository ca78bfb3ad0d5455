"""Files of a run folder: atomic writes, CSV logs that survive a kill, checkpoints.

A run folder holds ``config.yaml``, ``metrics.csv`` (one row per episode), ``updates.csv``,
``bias.csv``, ``tb/`` and ``checkpoints/{latest,final}.pt``. CSV rows are flushed when a
checkpoint is written; on resume every log is cut back to the rows the checkpoint knew of,
so after any kill each episode number appears exactly once.
"""

from __future__ import annotations

import csv
import io
import os
import pickle
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import torch


@contextmanager
def atomic_open(path: Path) -> Iterator[BinaryIO]:
    """A binary file to write that appears at ``path`` only when the block ends without an
    error: a temporary file beside it, synced and renamed (never half a file at ``path``; on an
    error, or a kill, the old file stays and the temporary one is removed or left hidden)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (never half a file)."""
    with atomic_open(path) as f:
        f.write(data)


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` atomically; the payload must hold only tensors and plain containers.
    Streamed to the temporary file, so a checkpoint holding the replay buffer does not need a
    second copy of it in memory."""
    with atomic_open(path) as f:
        torch.save(payload, f)


def keep_copy(src: Path, dst: Path) -> None:
    """Keep ``src``'s current content at ``dst``: a hard link (``src`` is later replaced by an
    atomic rename, which leaves the link alone), or an atomic copy where links are not
    supported."""
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        atomic_write_bytes(dst, src.read_bytes())


def run_checkpoint(run_dir: Path | str) -> Path:
    """A run folder's checkpoint to load by default: ``checkpoints/final.pt`` once the run has
    finished, else ``checkpoints/latest.pt`` (which may not exist yet)."""
    final = Path(run_dir) / "checkpoints" / "final.pt"
    return final if final.is_file() else final.with_name("latest.pt")


def named_checkpoint(run_dir: Path | str, checkpoint: Path | str) -> Path:
    """The checkpoint a ``--checkpoint`` value names: a file path as given, or a bare name such
    as ``best``, ``final``, ``latest`` or ``ep0050000`` for ``run_dir/checkpoints/<name>.pt``."""
    path = Path(checkpoint)
    if path.is_file() or len(path.parts) != 1 or path.suffix == ".pt":
        return path
    return Path(run_dir) / "checkpoints" / f"{path.name}.pt"


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint safely (``weights_only=True``: no arbitrary unpickling).

    Raises:
        FileNotFoundError / ValueError naming the file when it is missing or unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's own text suggests weights_only=False, which would run arbitrary code from
        # the file: say what happened instead, with the unpickler's own reason
        raise ValueError(
            f"cannot read checkpoint {path}: it is not a torch file, or it holds objects other "
            f"than tensors and plain containers, which flockrl refuses to unpickle{_refusal(exc)}"
        ) from exc
    except Exception as exc:  # corrupt, truncated, or not a torch file
        raise ValueError(f"cannot read checkpoint {path} (truncated or corrupt?): "
                         f"{type(exc).__name__}: {_first_line(exc)}") from exc


def _refusal(exc: BaseException) -> str:
    """The reason torch's weights-only unpickler gives (e.g. ``unsupported GLOBAL posix.system``),
    without its boilerplate (which suggests ``weights_only=False``)."""
    boilerplate = ("Weights only load failed", "Check the documentation", "Please file an issue")
    for para in str(exc).split("\n\n"):
        line = para.strip().splitlines()[0].strip() if para.strip() else ""
        line = line.removeprefix("WeightsUnpickler error:").strip()
        if line and not line.startswith(boilerplate):
            return f" ({line})"
    return ""


def _first_line(exc: BaseException) -> str:
    """The first sentence of the cause (torch's zip reader appends a paragraph of advice)."""
    text = str(exc).strip()
    return text.splitlines()[0].split(". ")[0] if text else type(exc).__name__


class CsvLog:
    """Append-only CSV with a fixed header; ``flush()`` makes the rows durable.

    Args:
        path: the CSV file.
        columns: header, in order.
        resume_key, resume_limit: on resume keep only rows whose ``resume_key`` column is
            ``<= resume_limit`` (the rest were written after the last checkpoint). A file whose
            header lacks some of ``columns`` (written by an older version) keeps its rows with
            those cells empty; one with columns that ``columns`` lacks is refused.
    """

    def __init__(self, path: Path, columns: list[str], resume_key: str | None = None,
                 resume_limit: float | None = None) -> None:
        self.path = Path(path)
        self.columns = columns
        kept: list[list[str]] = []
        if resume_key is not None and self.path.exists():
            with self.path.open(newline="") as f:
                reader = csv.reader(f)
                header = next(reader, None)
                if header is not None and resume_key in header:
                    if header != columns and not set(header) <= set(columns):
                        raise ValueError(f"{self.path}: header {header} differs from {columns}")
                    k = header.index(resume_key)
                    # a log written before columns were added: its rows get them empty
                    at = [header.index(c) if c in header else None for c in columns]
                    for row in reader:
                        if len(row) == len(header) and row[k] and float(row[k]) <= (resume_limit or 0):
                            kept.append([row[j] if j is not None else "" for j in at])
        text = io.StringIO()
        w = csv.writer(text)
        w.writerow(columns)
        w.writerows(kept)
        atomic_write_bytes(self.path, text.getvalue().encode())
        self._file = self.path.open("a", newline="")
        self._writer = csv.writer(self._file)

    def write(self, rows: list[list[Any]]) -> None:
        self._writer.writerows(rows)

    def flush(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()


def read_csv(path: Path) -> dict[str, list[float]]:
    """Columns of a numeric CSV as lists of floats (empty cells become NaN)."""
    with Path(path).open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        cols: dict[str, list[float]] = {h: [] for h in header}
        for row in reader:
            if len(row) != len(header):
                continue
            for h, v in zip(header, row, strict=True):
                cols[h].append(float(v) if v != "" else float("nan"))
    return cols
