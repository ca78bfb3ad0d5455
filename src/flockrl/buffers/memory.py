"""Large preallocated CPU tensors backed by transparent huge pages where the OS allows it.

Replay sampling gathers ~5000 random rows from a >1 GB storage per update. With 4 KiB pages
nearly every row costs a TLB miss; with 2 MiB pages a 5120-row gather from a (1e6, 5, 34) float
storage ran 1.4-2.6x faster here (Linux, ``transparent_hugepage=madvise``, torch 2.13).
Linux only asks for huge pages on request (``madvise(MADV_HUGEPAGE)``) on such systems, so this
module asks, before the memory is first touched. Anywhere else (other OSes, GPUs, small
tensors, a refused call) it is a plain ``torch.zeros``: the advice changes speed, never values.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from pathlib import Path

import torch

__all__ = ["available_bytes", "check_fits", "zeros"]

NO_CHECK_ENV = "FLOCKRL_NO_MEMORY_CHECK"
"""Set to 1 to skip :func:`check_fits` (where the reading of free memory is wrong)."""

HUGE_MIN_BYTES = 32 << 20
"""Tensors smaller than this are allocated normally."""

_MADV_HUGEPAGE = 14  # <sys/mman.h> on Linux
_PAGE = 4096
_libc = None


def _madvise_huge(t: torch.Tensor) -> bool:
    """Advise the kernel to back ``t``'s memory with huge pages; False where it cannot."""
    global _libc
    if not sys.platform.startswith("linux"):
        return False
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        addr, size = t.data_ptr(), t.numel() * t.element_size()
        start = -(-addr // _PAGE) * _PAGE  # madvise needs a page-aligned start
        length = (addr + size - start) // _PAGE * _PAGE
        if length <= 0:
            return False
        return _libc.madvise(ctypes.c_void_p(start), ctypes.c_size_t(length), _MADV_HUGEPAGE) == 0
    except (OSError, AttributeError):
        return False


def zeros(shape: tuple[int, ...], dtype: torch.dtype = torch.float32,
          device: torch.device | str = "cpu") -> torch.Tensor:
    """``torch.zeros(shape, dtype, device)``, on huge pages when large, on CPU and on Linux."""
    device = torch.device(device)
    t = torch.empty(shape, dtype=dtype, device=device)
    if device.type == "cpu" and t.numel() * t.element_size() >= HUGE_MIN_BYTES:
        _madvise_huge(t)  # before the first touch, so the zeroing faults in huge pages
    return t.zero_()


def _meminfo_available(text: str) -> int | None:
    """``MemAvailable`` of a ``/proc/meminfo`` text, in bytes (None if absent)."""
    for line in text.splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024  # the kernel writes kB (KiB)
    return None


def _cgroup_available(limit: str, usage: str) -> int | None:
    """Room left under a cgroup v2 memory limit (``memory.max``, ``memory.current``)."""
    limit = limit.strip()
    if limit in ("", "max"):
        return None
    return max(int(limit) - int(usage.strip()), 0)


def available_bytes(device: torch.device | str = "cpu") -> int | None:
    """Memory a new allocation on ``device`` can still get, in bytes; None where unknown.

    CPU on Linux: ``MemAvailable`` of ``/proc/meminfo``, lowered to the room left under this
    process's cgroup v2 limit when it has one (containers). CUDA: the driver's free memory.
    Anything else (other OSes, other devices): None.
    """
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0]) if torch.cuda.is_available() else None
    if device.type != "cpu" or not sys.platform.startswith("linux"):
        return None
    try:
        free = _meminfo_available(Path("/proc/meminfo").read_text())
    except OSError:
        return None
    cg = Path("/sys/fs/cgroup")
    try:
        room = _cgroup_available((cg / "memory.max").read_text(), (cg / "memory.current").read_text())
    except (OSError, ValueError):
        room = None
    if free is None:
        return room
    return free if room is None else min(free, room)


def check_fits(nbytes: int, device: torch.device | str, what: str, remedy: str) -> None:
    """Raise ``MemoryError`` naming ``what`` and ``remedy`` when ``nbytes`` exceed
    :func:`available_bytes` on ``device`` (before anything is allocated: on Linux an
    oversized buffer would otherwise be killed by the OOM killer while it is zeroed).
    Skipped where free memory is unknown, or with ``FLOCKRL_NO_MEMORY_CHECK=1``.
    """
    if os.environ.get(NO_CHECK_ENV, "") not in ("", "0"):
        return
    free = available_bytes(device)
    if free is not None and nbytes > free:
        gib = 1 << 30
        raise MemoryError(
            f"{what} needs {nbytes / gib:.2f} GiB on {torch.device(device)}, but only "
            f"{free / gib:.2f} GiB is available: {remedy} "
            f"(set {NO_CHECK_ENV}=1 to skip this check)"
        )
