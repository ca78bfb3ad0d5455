import math

import pytest
import torch

from flockrl.config import FlockingConfig
from flockrl.envs.formation import diamond_offsets, formation_extent, formation_links


def _connected(adj: torch.Tensor) -> bool:
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in adj[i].nonzero().flatten().tolist():
            if j not in seen:
                seen.add(j)
                todo.append(j)
    return len(seen) == adj.shape[0]


@pytest.mark.parametrize("n", [2, 3, 4, 5, 9, 16])
def test_spacing_links_and_symmetry(n: int) -> None:
    s = 0.45
    off = diamond_offsets(n, s).double()
    assert off.shape == (n, 2)
    assert torch.allclose(off.mean(0), torch.zeros(2, dtype=torch.float64), atol=1e-6)
    d = torch.cdist(off, off) + torch.eye(n, dtype=torch.float64) * 1e9
    # nearest-neighbour spacing is exactly s: no pair closer (no collision in formation)
    assert d.min().item() == pytest.approx(s, abs=1e-5)
    adj = formation_links(off.float(), s)
    assert torch.equal(adj, adj.T) and not adj.diagonal().any()
    assert _connected(adj), "formation links must connect every slot"
    # every link is within the communication range of the default config
    assert (torch.cdist(off, off)[adj] <= FlockingConfig().comm_range).all()
    # mirror symmetric about the x axis (the formation's heading axis): a set equality
    mirrored = off * torch.tensor([1.0, -1.0], dtype=torch.float64)
    dm = torch.cdist(mirrored, off).min(1).values
    assert dm.max() < 1e-5


def test_paper_five_agent_diamond() -> None:
    off = diamond_offsets(5, 0.45)
    expected = torch.tensor([[0, 0], [0.45, 0], [-0.45, 0], [0, 0.45], [0, -0.45]])
    assert torch.allclose(off, expected, atol=1e-6)
    adj = formation_links(off, 0.45)
    assert adj.sum().item() == 8  # four spokes to the centre, each counted twice
    assert adj[0, 1:].all()


def test_nine_agents_form_a_diamond_standing_on_a_vertex() -> None:
    off = diamond_offsets(9, 0.45).double()
    # the convex hull is a square turned 45 degrees: |x| + |y| is the same for the 8 outer slots
    l1 = off.abs().sum(1)
    outer = l1 > 1e-6
    assert outer.sum() == 8
    assert torch.allclose(l1[outer].max(), torch.tensor(0.45 * math.sqrt(2), dtype=torch.float64))
    # its vertices lie on the axes
    assert ((off[:, 0].abs() < 1e-6) & (off[:, 1].abs() > 0.6)).sum() == 2
    assert formation_extent(off) == pytest.approx(0.45 * math.sqrt(2), abs=1e-6)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 9, 16])
def test_slots_inside_arena_for_every_goal(n: int) -> None:
    from flockrl.envs.flocking import FlockingEnv

    env = FlockingEnv(FlockingConfig(n_agents=n, n_obstacles=0), num_envs=256)
    env.reset(seed=3)
    slots = env.goal_slots
    half = torch.tensor([5.5 / 2, 3.0 / 2]) - env.config.agent_radius
    assert (slots.abs() <= half + 1e-5).all()
    # start formation inside too
    assert (env.state.positions.abs() <= half + 1e-5).all()


def test_too_small_n_rejected() -> None:
    with pytest.raises(ValueError, match="n_agents"):
        diamond_offsets(1)
