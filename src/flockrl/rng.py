"""Random streams in checkpoints: putting a saved generator state back, on any device.

``torch.Generator.get_state()`` returns a CPU byte tensor, and ``set_state`` takes nothing else.
A checkpoint loaded with ``map_location='cuda'`` (as a resume on a GPU loads it) moves those
byte tensors to the GPU, where ``set_state`` refuses them. And the states of different kinds of
generator do not fit each other: a CPU generator's state is 5056 bytes (Mersenne Twister), a
CUDA one's 16 (Philox seed and offset), so a run trained on a GPU and evaluated or resumed on a
CPU cannot continue its streams exactly. :func:`restore_generator` handles both.

A run draws from several streams (network initialisation, the env's worlds, exploration, replay
sampling; the target smoothing noise is seeded from the first). :func:`stream_seed` gives each
its own seed from the run's seed and the stream's name, so no two streams of one run, nor of runs with neighbouring seeds, share
numbers (as ``seed``, ``seed + 1``, ... would: run 0's ``seed + 1`` stream is run 1's ``seed``).
"""

from __future__ import annotations

import hashlib

import torch

__all__ = ["restore_generator", "seed_from_state", "stream_seed"]


def _seed_of(data: bytes) -> int:
    """A 63-bit seed from BLAKE2b of ``data`` (torch and numpy take it)."""
    return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little") >> 1


def seed_from_state(state: torch.Tensor) -> int:
    """A 63-bit seed that depends on every byte of a generator state (BLAKE2b of its bytes)."""
    return _seed_of(state.detach().to("cpu", torch.uint8).contiguous().numpy().tobytes())


def stream_seed(seed: int, stream: str) -> int:
    """A 63-bit seed for the stream named ``stream`` of a run seeded ``seed`` (BLAKE2b).

    Different names, or different seeds, give unrelated seeds: ``stream_seed(0, 'explore')`` and
    ``stream_seed(1, 'torch')`` share nothing, whereas ``0 + 1`` and ``1`` would be one stream.
    TypeError for a seed that is not an int (a bool included).
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    return _seed_of(f"{seed}/{stream}".encode())


def restore_generator(gen: torch.Generator, state: torch.Tensor, name: str = "generator") -> bool:
    """Set ``gen`` to ``state``, saved by ``get_state()`` of a generator on any device.

    Args:
        gen: the generator to restore.
        state: the saved state, a uint8 tensor, on any device (it is brought to the CPU).
        name: what the state is, for the error message (e.g. ``'rng.explore'``).

    Returns:
        True when ``gen`` continues the saved stream exactly; False when the state came from
        another kind of generator (its size differs from ``gen``'s own state): ``gen`` is then
        seeded from the state's bytes, so the result is still determined by the checkpoint,
        but the stream is a different one.

    Raises:
        ValueError: naming ``name``, for a state that is not a byte tensor, or one of the right
            size that the generator refuses.
    """
    if not isinstance(state, torch.Tensor) or state.dtype != torch.uint8:
        kind = state.dtype if isinstance(state, torch.Tensor) else type(state).__name__
        raise ValueError(f"{name}: expected a generator state (a uint8 tensor), got {kind}")
    state = state.detach().to("cpu").contiguous()
    own = gen.get_state().numel()
    if state.numel() != own:
        gen.manual_seed(seed_from_state(state))
        return False
    try:
        gen.set_state(state)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{name}: the {gen.device} generator refuses this state: {exc}") from exc
    return True
