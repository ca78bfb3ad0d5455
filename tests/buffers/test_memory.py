"""Huge-page backed allocation: same values as torch.zeros, whatever the OS says."""

import sys

import pytest
import torch

from flockrl.buffers import memory


@pytest.mark.parametrize("min_bytes", [1, 1 << 40])  # advised / not advised
def test_zeros_is_torch_zeros(monkeypatch: pytest.MonkeyPatch, min_bytes: int) -> None:
    monkeypatch.setattr(memory, "HUGE_MIN_BYTES", min_bytes)
    for shape, dtype in [((3, 4), torch.float32), ((70_000, 5, 3), torch.float64), ((0, 2), torch.float32)]:
        t = memory.zeros(shape, dtype)
        assert t.shape == shape and t.dtype == dtype and t.device.type == "cpu"
        assert t.is_contiguous() and not t.any()
        t += 1  # writable, like any tensor
        assert bool((t == 1).all())


def test_madvise_reports_success_or_refusal() -> None:
    t = torch.empty(1 << 22)  # 16 MiB
    ok = memory._madvise_huge(t)
    assert isinstance(ok, bool)
    if not sys.platform.startswith("linux"):
        assert ok is False
    assert memory._madvise_huge(torch.empty(0)) is False  # nothing to advise


MEMINFO = "MemTotal:       24683540 kB\nMemFree:  1 kB\nMemAvailable:   19638252 kB\nBuffers: 2 kB\n"


def test_free_memory_is_read_from_meminfo_and_the_cgroup_limit() -> None:
    assert memory._meminfo_available(MEMINFO) == 19638252 * 1024
    assert memory._meminfo_available("MemTotal: 5 kB\n") is None
    assert memory._cgroup_available("max\n", "123\n") is None  # no limit
    assert memory._cgroup_available("1000\n", "300\n") == 700
    assert memory._cgroup_available("1000\n", "1300\n") == 0  # over the limit: no room
    free = memory.available_bytes("cpu")
    if sys.platform.startswith("linux"):
        assert isinstance(free, int) and free > 0
    assert memory.available_bytes("meta") is None


def test_check_fits_refuses_what_does_not_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(memory, "available_bytes", lambda device: 3 << 30)
    memory.check_fits(2 << 30, "cpu", "a thing", "make it smaller")  # fits: no error
    with pytest.raises(MemoryError, match=r"a thing needs 4.00 GiB on cpu, but only 3.00 GiB is "
                                          r"available: make it smaller \(set FLOCKRL_NO_MEMORY_CHECK"):
        memory.check_fits(4 << 30, "cpu", "a thing", "make it smaller")
    monkeypatch.setenv(memory.NO_CHECK_ENV, "1")
    memory.check_fits(4 << 30, "cpu", "a thing", "make it smaller")  # skipped on request
    monkeypatch.setattr(memory, "available_bytes", lambda device: None)
    monkeypatch.delenv(memory.NO_CHECK_ENV)
    memory.check_fits(1 << 60, "cpu", "a thing", "make it smaller")  # unknown: not checked
