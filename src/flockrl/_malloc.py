"""Keep freed memory in the process heap instead of returning it to the kernel (glibc only).

An update allocates and frees tens of megabytes of temporaries (batches, activations,
gradients) every call. With glibc's defaults, blocks above its dynamic mmap threshold, and
free space above its trim threshold at the top of the heap, go back to the kernel on free, so
the next update takes thousands of page faults (each page is zeroed again): about 2,500 per
MADDPG update at the paper's shapes, against about 25 with the settings below
(benchmarks/update_throughput.py measures the effect on time). Blocks of 32 MiB and more (the
replay buffer) are still mapped and unmapped on their own.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20
"""Allocations from this size on get their own mapping (glibc's largest dynamic threshold)."""
TRIM_THRESHOLD = 1 << 30
"""Free space at the top of the heap kept before it is given back to the kernel."""


def tune_malloc() -> bool:
    """Apply the thresholds above; True when they were set. A no-op (False) off Linux/glibc,
    or when ``FLOCKRL_MALLOC_TUNING=0``."""
    if os.environ.get("FLOCKRL_MALLOC_TUNING", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other libcs have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
