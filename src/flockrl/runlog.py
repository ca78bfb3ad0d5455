"""Files of a run folder: atomic writes, CSV logs that survive a kill, checkpoints.

A run folder holds ``config.yaml``, ``metrics.csv`` (one row per episode), ``updates.csv``,
``bias.csv``, ``tb/`` and ``checkpoints/{latest,final}.pt``. CSV rows are flushed when a
checkpoint is written; on resume every log is cut back to the rows the checkpoint knew of,
so after any kill each episode number appears exactly once.
"""

from __future__ import annotations

import csv
import io
import math
import os
import pickle
import tempfile
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import torch


@contextmanager
def atomic_open(path: Path) -> Iterator[BinaryIO]:
    """A binary file to write that appears at ``path`` only when the block ends without an
    error: a temporary file beside it, synced and renamed (never half a file at ``path``; on an
    error, or a kill, the old file stays and the temporary one is removed or left hidden).
    ValueError when ``path`` is a directory (an ``--out`` that names a folder)."""
    if path.is_dir():
        raise ValueError(f"{path} is a directory: give the name of the file to write")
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
    _sync_dir(path.parent)


@contextmanager
def folder_lock(folder: Path, name: str, busy: str) -> Iterator[None]:
    """Hold ``folder/name`` (an advisory ``flock``) while the block runs; if another process
    holds it, ValueError(``f"{folder}: {busy}"``) before the block starts. The lock goes with
    the process however it ends (a kill included), so nothing stale is left to clear. Without
    ``fcntl`` (Windows) nothing is locked. Shared file systems (NFS) may not honour ``flock``
    between machines."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(folder / name, "a+b") as fh:
        for attempt in range(4):  # a moment's grace: folder_locked() probes with a shared lock
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if attempt == 3:
                    raise ValueError(f"{folder}: {busy}") from None
                time.sleep(0.05)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def folder_locked(folder: Path, name: str) -> bool | None:
    """Whether a process holds ``folder/name`` (:func:`folder_lock`) now, asked of this
    machine's kernel with a non-blocking shared lock taken and dropped at once; None where
    that cannot be asked (no such file, no ``fcntl``, a file that cannot be opened)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return None
    try:
        fh = open(folder / name, "rb")  # noqa: SIM115 - closed below
    except OSError:
        return None
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:
            return None
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        return False


def _sync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (a power cut after ``os.replace`` could otherwise
    lose it); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_yaml(path: Path | str, what: str = "file") -> dict[str, Any]:
    """A YAML file that must hold a mapping (an empty file is ``{}``).

    Raises:
        FileNotFoundError: naming ``what`` and the path, when it is missing.
        ValueError: naming the path, for a directory, undecodable bytes, invalid YAML (with
            the line and column) or a document that is not a mapping.
    """
    import yaml

    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a directory, not a YAML file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {path} does not exist") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file ({exc.reason} at byte {exc.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ValueError(f"{path}: invalid YAML{where}: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of names to values, got a "
                         f"{type(data).__name__}")
    return data


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (never half a file)."""
    with atomic_open(path) as f:
        f.write(data)


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` atomically; the payload must hold only tensors and plain containers.
    Streamed to the temporary file, so a checkpoint holding the replay buffer does not need a
    second copy of it in memory. A write that fails (a full disk: torch's zip writer reports
    it as a RuntimeError, with the OSError as its context) raises OSError naming the file and
    the cause; the checkpoint that was there stays."""
    try:
        with atomic_open(path) as f:
            torch.save(payload, f)
    except (OSError, RuntimeError) as exc:
        cause: BaseException | None = exc
        while cause is not None and not isinstance(cause, OSError):
            cause = cause.__cause__ or cause.__context__
        if cause is None:
            raise
        kept = " (the one there before is kept)" if path.exists() else ""
        raise OSError(cause.errno, f"cannot write checkpoint {path}{kept}: "
                      f"{cause.strerror or cause}") from exc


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


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu",
                    require: tuple[str, ...] = ()) -> dict[str, Any]:
    """Load a checkpoint safely (``weights_only=True``: no arbitrary unpickling); ``require``
    names the keys it must hold (:data:`CHECKPOINT_KEYS` for a learner's checkpoint).

    Raises:
        FileNotFoundError / ValueError naming the file when it is missing or unreadable, or
        when it lacks a key of ``require`` (a torch file, but not a flockrl checkpoint).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with warnings.catch_warnings():  # torch's advice on a plain pickle ("file an issue")
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            ck = torch.load(path, map_location=map_location, weights_only=True)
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
    missing = [k for k in require if not isinstance(ck, dict) or k not in ck]
    if missing:
        what = f"a {type(ck).__name__}" if not isinstance(ck, dict) else f"no {missing}"
        raise ValueError(f"{path} is a torch file but not a flockrl checkpoint ({what}; a "
                         f"checkpoint holds {list(require)})")
    return ck


def peek_checkpoint(path: Path) -> dict[str, Any] | None:
    """A checkpoint's contents, memory-mapped (its counters or ``best`` record are read without
    loading the weights), or None where it is missing, being written or not a torch file: for
    the readers that only describe a run (status, reports), which must not fail on one."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except (OSError, RuntimeError, TypeError, ValueError, EOFError, pickle.UnpicklingError):
        return None
    return ck if isinstance(ck, dict) else None


CHECKPOINT_KEYS = ("format", "algo", "learner")
"""What every flockrl checkpoint holds (``Trainer.save``); :func:`load_checkpoint` checks it
where it is passed as ``require`` (a resume, a warm start, an evaluation)."""


def _refusal(exc: BaseException) -> str:
    """The reason torch's weights-only unpickler gives (e.g. ``unsupported GLOBAL posix.system``),
    without its boilerplate (which suggests ``weights_only=False``)."""
    boilerplate = ("Weights only load failed", "Check the documentation", "Please file an issue")
    for para in str(exc).split("\n\n"):
        line = para.strip().splitlines()[0].strip() if para.strip() else ""
        line = line.removeprefix("WeightsUnpickler error:").strip()
        if line.startswith("Unsupported operand"):  # a pickle opcode torch.save never writes
            return f" (a plain pickle, not written by torch.save: {line})"
        if line and not line.startswith(boilerplate):
            return f" ({line})"
    return ""


def _first_line(exc: BaseException) -> str:
    """The first sentence of the cause (torch's zip reader appends a paragraph of advice)."""
    text = str(exc).strip()
    return text.splitlines()[0].split(". ")[0] if text else type(exc).__name__


def _number(cell: str) -> float:
    """A key cell's value; inf for an empty or unreadable one (a row cut off by a kill, or
    garbled: it is past any limit, so a resume drops it)."""
    try:
        return float(cell)
    except ValueError:
        return float("inf")


class CsvLog:
    """Append-only CSV with a fixed header; ``flush()`` makes the rows durable.

    On resume a byte-order mark before the header is read past (a spreadsheet's "CSV UTF-8"),
    and a header without ``resume_key`` raises ValueError naming the file (the kept rows could
    not be told apart). ``kept_rows`` is how many rows a resume kept.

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
            # utf-8-sig: a spreadsheet that saved the log put a byte-order mark before its header
            with self.path.open(newline="", encoding="utf-8-sig", errors="replace") as f:
                reader = csv.reader(f)
                header = next(reader, None)
                if header is not None and resume_key not in header:
                    # cutting back needs the key; rewriting the header alone would drop every row
                    raise ValueError(
                        f"{self.path}: its first line {header} has no {resume_key!r} column, so "
                        "the rows a resume keeps cannot be told apart; restore the header (the "
                        f"columns are {columns}) or move the file away to start the log anew")
                if header is not None:
                    if header != columns and not set(header) <= set(columns):
                        raise ValueError(f"{self.path}: header {header} differs from {columns}")
                    k = header.index(resume_key)
                    # a log written before columns were added: its rows get them empty
                    at = [header.index(c) if c in header else None for c in columns]
                    for row in reader:
                        if len(row) == len(header) and _number(row[k]) <= (resume_limit or 0):
                            kept.append([row[j] if j is not None else "" for j in at])
        text = io.StringIO()
        w = csv.writer(text)
        w.writerow(columns)
        w.writerows(kept)
        self.kept_rows = len(kept)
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


def evaluated_since(run: Path, path: Path, best: bool = False) -> bool:
    """Whether the evaluation file ``path`` (eval.json, or eval_best.json with ``best``) of the
    run folder ``run`` is no older than the checkpoint it evaluates: the newest of final.pt and
    latest.pt (best.pt), i.e. the run has not trained (or validated a new best) since."""
    names = ("best.pt",) if best else ("final.pt", "latest.pt")
    ck = [run / "checkpoints" / n for n in names]
    newest = max((c.stat().st_mtime for c in ck if c.is_file()), default=-math.inf)
    return newest <= path.stat().st_mtime
