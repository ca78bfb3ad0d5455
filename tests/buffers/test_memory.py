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
