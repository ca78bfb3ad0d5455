"""The draws of fresh episodes (flockrl.envs.episodes) against plain Python oracles."""

from __future__ import annotations

import math

import pytest
import torch

from flockrl.envs import FlockingConfig, FlockingEnv
from flockrl.envs.episodes import (
    GOAL_CANDIDATES,
    draw_words,
    episode_bits,
    goal_floats,
    goals_from_unit,
    split_draws,
    unit_floats,
)


def test_unit_floats_are_the_low_24_bits_of_each_half_word() -> None:
    words = [0, -1, 0x0123456789ABCDEF, -0x7FEDCBA987654321, 2 ** 62 + 12345]
    got = unit_floats(torch.tensor([words], dtype=torch.int64))[0].tolist()
    want = []
    for w in words:
        u = w % 2 ** 64  # the word's bits, little-endian halves: low first
        want += [(u & 0xFFFFFF) / 2 ** 24, ((u >> 32) & 0xFFFFFF) / 2 ** 24]
    assert got == want


def test_unit_floats_are_uniform_on_the_unit_interval() -> None:
    g = torch.Generator().manual_seed(0)
    u = unit_floats(episode_bits(2000, 100, g, torch.device("cpu"))).double()
    assert u.shape == (2000, 200) and u.min() >= 0 and u.max() < 1
    assert abs(u.mean().item() - 0.5) < 2e-3 and abs(u.var().item() - 1 / 12) < 2e-3
    # the two halves of a word are independent
    assert abs(torch.corrcoef(torch.stack([u[:, 0], u[:, 1]]))[0, 1].item()) < 0.05


def test_split_draws_layout() -> None:
    k_pool, k_spill = 6, 4
    w = draw_words(3, k_pool, k_spill)
    assert 2 * w == GOAL_CANDIDATES + 2 * k_spill + 2 * k_pool and draw_words(0, k_pool, k_spill) == 8
    bits = torch.arange(2 * w, dtype=torch.int64).reshape(2, w) * 0x0001000000010001
    goal = goal_floats(bits)
    assert goal.shape == (2, GOAL_CANDIDATES)
    assert torch.equal(goal, unit_floats(bits)[:, :GOAL_CANDIDATES])
    u = torch.arange(2 * 2 * w, dtype=torch.float32).reshape(2, 2 * w)
    spill, band = split_draws(u, k_pool, k_spill, uniform_layout=False)
    assert spill.shape == (2, k_spill, 2)
    assert spill[0, 1].tolist() == [GOAL_CANDIDATES + 2, GOAL_CANDIDATES + 3]
    along, lateral = band
    assert along[0, 0] == GOAL_CANDIDATES + 2 * k_spill and lateral[0, 0] == along[0, -1] + 1
    (pairs,) = split_draws(u, k_pool, k_spill, uniform_layout=True)[1]
    assert pairs.shape == (2, k_pool, 2) and pairs[1, -1, 1] == u[1, -1]


def _goal_oracle(u: list[float], bx: float, by: float, min_distance: float) -> tuple[float, float]:
    """Walk the box's perimeter from (-bx, -by) counter-clockwise; first point far enough."""
    points = []
    for v in u:
        s = v * 4 * (bx + by)
        for length, start, step in ((2 * bx, (-bx, -by), (1, 0)), (2 * by, (bx, -by), (0, 1)),
                                    (2 * bx, (bx, by), (-1, 0)), (2 * by, (-bx, by), (0, -1))):
            if s < length:
                points.append((start[0] + step[0] * s, start[1] + step[1] * s))
                break
            s -= length
    far = [p for p in points if math.hypot(*p) >= min_distance]
    return far[0] if far else max(points, key=lambda p: math.hypot(*p))


@pytest.mark.parametrize("min_distance", [2.0, 2.9])
def test_goals_walk_the_box_and_keep_their_distance(min_distance: float) -> None:
    """At 2.9 most worlds have no candidate far enough on a 2.5 x 1.2 box (corners reach
    2.77), so the farthest is taken."""
    g = torch.Generator().manual_seed(1)
    u = torch.rand(64, GOAL_CANDIDATES, generator=g)
    got = goals_from_unit(u, (2.5, 1.2), min_distance)
    for w in range(64):
        want = _goal_oracle(u[w].double().tolist(), 2.5, 1.2, min_distance)
        assert got[w].tolist() == pytest.approx(want, abs=2e-6)
    too_near = (got.norm(dim=1) < min_distance).float().mean().item()
    assert too_near == 0 if min_distance == 2.0 else too_near > 0.5


def test_a_reset_takes_one_generator_draw() -> None:
    """A reset's randomness is one block of words: the generator moves by the same amount
    as one episode_bits call of that size."""
    env = FlockingEnv(FlockingConfig(), num_envs=8)
    env.reset(seed=3)
    after_reset = env.generator.get_state()
    g = torch.Generator().manual_seed(3)
    episode_bits(8, env._draw_words, g, torch.device("cpu"))
    assert torch.equal(after_reset, g.get_state())
