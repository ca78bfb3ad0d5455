"""Random replay batches for the learner tests (importable: ``pythonpath`` holds ``tests``)."""

from __future__ import annotations

from collections import namedtuple

import torch

# Same fields as flockrl.buffers.ReplaySample (kept local: no dependency on the buffer).
Sample = namedtuple("Sample", "indices weights obs actions rewards next_obs terminated")


def random_batch(n: int, b: int, o: int, a: int, *, seed: int = 0,
                 terminal_rate: float | None = None, device: str | torch.device = "cpu") -> Sample:
    """A random batch with ``ReplaySample``'s shapes: ``obs (N, B, N, O)``, ``actions
    (N, B, N, A)`` in [-1, 1], ``weights (N, B)`` in [0.5, 1.5], ``indices (N, B)`` < 100.

    ``terminal_rate``: the fraction of terminal rows, drawn; ``None`` marks two fixed ones
    (agent 0's row 1 and the last agent's last row), so the mask matters in a tiny batch.
    Drawn on the CPU and then moved, so a seed gives the same batch on every device.
    """
    g = torch.Generator().manual_seed(seed)
    indices = torch.randint(0, 100, (n, b), generator=g)
    weights = torch.rand(n, b, generator=g) + 0.5
    obs = torch.randn(n, b, n, o, generator=g)
    actions = torch.rand(n, b, n, a, generator=g) * 2 - 1
    rewards = torch.randn(n, b, generator=g)
    next_obs = torch.randn(n, b, n, o, generator=g)
    if terminal_rate is None:
        terminated = torch.zeros(n, b)
        terminated[0, 1] = terminated[-1, -1] = 1.0
    else:
        terminated = (torch.rand(n, b, generator=g) < terminal_rate).float()
    s = Sample(indices, weights, obs, actions, rewards, next_obs, terminated)
    return Sample(*(t.to(device) for t in s))
