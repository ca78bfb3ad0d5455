"""Diamond formation geometry: slot offsets and the links between neighbouring slots.

The rule (documented with pictures in ``docs/environment.md``):

* ``N = k*k`` with ``k >= 2``: a k-by-k square lattice turned 45 degrees, standing on a
  vertex (N=4, 9, 16, 25, ...). Every slot is ``spacing`` from its lattice neighbours.
* any other N: the axis-aligned square lattice filled shell by shell in Manhattan distance
  from the centre, so complete shells (N = 5, 13, 41, ...) are diamonds ``|x| + |y| <= r``.
  Inside the last, incomplete shell, slots are taken in symmetric groups (the axis tips
  first, in opposite pairs, then the groups nearest the axes), so the shape stays balanced.

N=5 is therefore the centre plus the four points at ``±spacing`` on each axis.
Offsets are centred on their mean so the formation's centre is the destination.
"""

from __future__ import annotations

import math

import torch


def _rotated_square(k: int, spacing: float) -> list[tuple[float, float]]:
    """k*k lattice turned by 45 degrees, centred on the origin, one vertex pointing up."""
    c = (k - 1) / 2.0
    h = spacing / math.sqrt(2.0)
    pts = []
    for u in range(k):
        for v in range(k):
            a, b = u - c, v - c
            pts.append(((a - b) * h, (a + b) * h))
    # order: top to bottom, then left to right, so agent indices read like text
    pts.sort(key=lambda p: (-round(p[1], 9), round(p[0], 9)))
    return pts


def _manhattan_shells(n: int, spacing: float) -> list[tuple[float, float]]:
    pts: list[tuple[int, int]] = [(0, 0)]
    r = 1
    while len(pts) < n:
        shell = [(i, j) for i in range(-r, r + 1) for j in range(-r, r + 1) if abs(i) + abs(j) == r]

        def key(p: tuple[int, int]) -> tuple[int, int, float]:
            i, j = p
            # distance from the nearest axis groups symmetric orbits; opposite points next to
            # each other keep partial shells mirror-symmetric (right, left, top, bottom, ...)
            ang = math.atan2(j, i) % math.pi
            sign = 0 if (i > 0 or (i == 0 and j > 0)) else 1
            return (min(abs(i), abs(j)), round(ang * 1e6), sign)

        shell.sort(key=key)
        pts.extend(shell[: n - len(pts)])
        r += 1
    return [(i * spacing, j * spacing) for i, j in pts]


def diamond_offsets(n_agents: int, spacing: float = 0.45) -> torch.Tensor:
    """Slot offsets of the diamond formation.

    Args:
        n_agents: number of slots N >= 2.
        spacing: nearest-neighbour distance between slots (arena units).

    Returns:
        float32 tensor (N, 2), centred on the origin.
    """
    if n_agents < 2:
        raise ValueError(f"n_agents must be >= 2, got {n_agents}")
    k = math.isqrt(n_agents)
    if k * k == n_agents:
        pts = _rotated_square(k, spacing)
    else:
        pts = _manhattan_shells(n_agents, spacing)
    off = torch.tensor(pts, dtype=torch.float64)
    off = off - off.mean(dim=0, keepdim=True)
    return off.to(torch.float32)


def formation_links(offsets: torch.Tensor, spacing: float, tol: float = 1e-4) -> torch.Tensor:
    """Pairs of slots at the nearest-neighbour spacing: the links that must stay connected.

    Args:
        offsets: (N, 2) slot offsets.
        spacing: the lattice spacing the offsets were built with.

    Returns:
        bool adjacency (N, N), symmetric, False on the diagonal.
    """
    d = torch.cdist(offsets.double(), offsets.double())
    adj = (d - spacing).abs() < tol * max(spacing, 1.0)
    adj.fill_diagonal_(False)
    return adj


def link_pairs(adjacency: torch.Tensor) -> torch.Tensor:
    """(L, 2) long index pairs i < j of the links in an adjacency matrix."""
    return torch.triu(adjacency, diagonal=1).nonzero()


def formation_extent(offsets: torch.Tensor) -> float:
    """Largest distance of a slot from the formation centre along either axis."""
    return float(offsets.abs().max())
