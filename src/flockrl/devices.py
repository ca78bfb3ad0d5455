"""Device names from users (``--device``, ``TrainConfig.device``), checked before anything is
built on them, so that ``gpu`` or ``cuda`` on a CPU-only torch is one clear message rather than
an assertion from deep inside torch."""

from __future__ import annotations

import torch

__all__ = ["check_device"]


def check_device(name: str | torch.device, what: str = "device", here: bool = True) -> torch.device:
    """``name`` as a :class:`torch.device` that this torch can use.

    Args:
        name: e.g. ``'cpu'``, ``'cuda'``, ``'cuda:1'``.
        what: the option the name came from, for the message (e.g. ``'TrainConfig.device'``).
        here: also check that this machine has it. A config is checked with ``here=False``
            (the name only): a sweep's driver on a CPU-only head node plans trials for GPU
            workers; the trainer checks the device where it runs.

    Raises:
        ValueError: naming ``what``, for a value that is neither a string nor a device, a
            string that is no device, a device type other than cpu, cuda and mps, and (with
            ``here``) a CUDA or MPS device this torch or machine does not have, or a CUDA index
            beyond the GPUs present.
    """
    if isinstance(name, torch.device):
        dev = name
    else:
        if not isinstance(name, str):
            raise ValueError(f"{what}: expected a device name such as 'cpu' or 'cuda', got "
                             f"{name!r}")
        try:
            dev = torch.device(name)
        except RuntimeError:
            raise ValueError(f"{what}: {name!r} is not a device name (cpu, cuda, cuda:1, ...)") from None
    if dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{what}: {str(dev)!r}: flockrl runs on 'cpu' or 'cuda' (or 'mps')")
    if not here:
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build of torch" if torch.version.cuda is None else "no GPU found"
            raise ValueError(f"{what}: {str(dev)!r} requested but CUDA is not available ({build})")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{what}: {str(dev)!r} requested but only {torch.cuda.device_count()} "
                             "GPU(s) are present")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{what}: 'mps' requested but this torch or machine has no MPS")
    return dev
