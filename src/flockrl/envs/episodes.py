"""The random draws of fresh episodes, and the pure arithmetic that turns them into
destinations and candidate obstacle positions.

A reset takes all its random numbers in one generator call, as 64-bit words
(:func:`episode_bits`), and everything after that is a deterministic function of those words.
The eager path (:class:`flockrl.envs.FlockingEnv`) and the compiled one
(:mod:`flockrl.envs.fused`) call the same functions here, so a seed gives the same goals and
obstacles in both, bit for bit: the ops are exactly rounded in both (``+ - * /``, comparisons
and selections; no ``hypot`` or ``norm``). The one ``sqrt``, in :func:`segment`, always runs
eagerly: the compiled CPU ``sqrt`` is off by one ulp for some inputs.

Per world the words hold, as uniform floats in [0, 1) (:func:`unit_floats`, two per word):
``GOAL_CANDIDATES`` positions along the goal box's perimeter, then ``k_spill`` (x, y) pairs
anywhere in the arena, then the ``k_pool`` main candidates: (x, y) pairs for the uniform
layout, or ``k_pool`` positions along the start->goal segment followed by ``k_pool`` lateral
offsets for the band layout.
"""

from __future__ import annotations

import torch

__all__ = ["GOAL_CANDIDATES", "draw_words", "episode_bits", "goal_floats", "goals_from_unit", "segment",
           "split_draws", "unit_floats"]

GOAL_CANDIDATES = 16
"""Destination candidates per world; the first one far enough from the start is taken."""


def draw_words(n_obstacles: int, k_pool: int, k_spill: int) -> int:
    """64-bit words of randomness per fresh episode (two floats each)."""
    floats = GOAL_CANDIDATES + (2 * (k_spill + k_pool) if n_obstacles else 0)
    return floats // 2


def episode_bits(n: int, words: int, generator: torch.Generator, device: torch.device) -> torch.Tensor:
    """(n, words) int64 random words from one call of ``generator``, on ``device`` (about 2x
    faster than drawing the same number of floats with ``torch.rand`` on CPU, whose cost is per
    element). They are drawn on the generator's device and copied to ``device`` when it is
    another: a CPU generator gives the same words for every ``device``."""
    bits = torch.empty(n, words, dtype=torch.int64, device=generator.device).random_(generator=generator)
    return bits.to(device)


def unit_floats(bits: torch.Tensor) -> torch.Tensor:
    """(n, w) int64 -> (n, 2w) float32 in [0, 1): the low 24 bits of each 32-bit half,
    times 2^-24 (the resolution of ``torch.rand``'s float32)."""
    return (bits.view(torch.int32) & 0xFFFFFF).float() * 2.0 ** -24


def goal_floats(bits: torch.Tensor) -> torch.Tensor:
    """(n, GOAL_CANDIDATES) uniform floats of the destination draws, from a reset's words
    (n, w): the first ``GOAL_CANDIDATES // 2`` words."""
    return unit_floats(bits[:, :GOAL_CANDIDATES // 2])


def split_draws(u: torch.Tensor, k_pool: int, k_spill: int,
                uniform_layout: bool) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """The obstacle parts of a reset's floats u (n, 2w) (the goal's come first, see
    :func:`goal_floats`): spill (n, k_spill, 2), and the main pool: ((n, k_pool, 2),) for
    the uniform layout, or (along (n, k_pool), lateral (n, k_pool)) for the band."""
    n = u.shape[0]
    a = GOAL_CANDIDATES + 2 * k_spill
    spill = u[:, GOAL_CANDIDATES:a].reshape(n, k_spill, 2)
    if uniform_layout:
        return spill, (u[:, a:a + 2 * k_pool].reshape(n, k_pool, 2),)
    return spill, (u[:, a:a + k_pool], u[:, a + k_pool:a + 2 * k_pool])


def goals_from_unit(u: torch.Tensor, box: tuple[float, float], min_distance: float) -> torch.Tensor:
    """(n, 2) destinations from u (n, k) uniform floats: k points uniform on the perimeter of
    the box [-bx, bx] x [-by, by], and the first one at least ``min_distance`` from the
    origin (the start), or the farthest one where none is (probability about 1e-4)."""
    bx, by = box
    s = u * (4 * (bx + by))
    # walk the rectangle's perimeter: bottom, right, top, left edges
    bottom, right, top = s < 2 * bx, s < 2 * bx + 2 * by, s < 4 * bx + 2 * by
    x = torch.where(bottom, s - bx, torch.where(right, bx, torch.where(top, bx - (s - 2 * bx - 2 * by), -bx)))
    y = torch.where(bottom, -by, torch.where(right, s - 2 * bx - by, torch.where(top, by, by - (s - 4 * bx - 2 * by))))
    d2 = x * x + y * y
    ok = d2 >= min_distance ** 2
    first = torch.where(ok.any(1), ok.float().argmax(1), d2.argmax(1))[:, None]
    return torch.cat([x.gather(1, first), y.gather(1, first)], 1)


def segment(goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Length (n, 1) and unit direction (n, 2) of each start->goal segment (the start is the
    origin), from goals (n, 2)."""
    gx, gy = goal[:, 0:1], goal[:, 1:2]
    length = (gx * gx + gy * gy).sqrt().clamp_min(1e-6)
    return length, goal / length
