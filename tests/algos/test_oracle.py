"""Whole updates against an independent learner (``tests/oracle_learner.py``): one module and
one Adam per network, a loop over agents, float64. Unlike the hand computations of
``test_matd3.py`` (the first update's targets, from the learner's own weights) this follows the
weights through several updates, targets and optimiser states included, so it tells target
networks from online ones, Adam from SGD, its betas, the learning rates and how the gradient
norm is clipped (an audit's mutations of each passed every other test)."""

from __future__ import annotations

import pytest
import torch
from oracle_learner import Oracle, draw_noise

from flockrl.algos import make_learner
from flockrl.buffers import ReplayBuffer


def _compare(algo: str, share: bool, updates: int = 4, n: int = 3, obs: int = 5, batch: int = 64,
             own_first: bool = False):
    torch.manual_seed(0)
    learner = make_learner(algo, n, obs, 2, share_params=share, num_units=32, action_reg=1e-3,
                           own_first=own_first)
    oracle = Oracle(learner)
    cap = 400
    g = torch.Generator().manual_seed(1)
    buf = ReplayBuffer(cap, n, obs, 2)
    buf.add(torch.randn(cap, n, obs, generator=g), torch.rand(cap, n, 2, generator=g) * 2 - 1,
            torch.randn(cap, n, generator=g) * 3, torch.randn(cap, n, obs, generator=g),
            (torch.rand(cap, n, generator=g) < 0.1).float())
    sample_gen = torch.Generator().manual_seed(2)
    actor_updates = 0
    for u in range(updates):
        b = buf.sample(batch, 0.4 + 0.1 * u, sample_gen)
        noise = draw_noise(learner, batch)  # the draw the learner's next update makes
        copy = type(b)(*(t.clone() if t is not None else None for t in b))
        got = learner.update(b)
        exp = oracle.update(copy, noise)
        buf.update_priorities(b.indices, got["td_abs"])
        assert got["actor_updated"] == exp["actor_updated"], u
        actor_updates += bool(got["actor_updated"])
        for key in ("critic_loss", "q_mean", "target_mean", "td_abs"):
            torch.testing.assert_close(got[key].double(), exp[key], rtol=1e-4, atol=1e-5,
                                       msg=lambda m, k=key, u=u: f"update {u + 1}, {k}: {m}")
        if got["actor_updated"]:
            torch.testing.assert_close(got["actor_loss"].double(), exp["actor_loss"], rtol=1e-4,
                                       atol=1e-5)
        for net, diff in oracle.param_diff(learner).items():
            assert diff < 1e-4, f"update {u + 1}: {net} differs from the oracle's by {diff:.2e}"
    return actor_updates


@pytest.mark.parametrize("algo,share", [("matd3", False), ("maddpg", False), ("matd3", True)])
def test_updates_follow_an_independent_per_agent_learner(algo: str, share: bool) -> None:
    actor_updates = _compare(algo, share)
    assert actor_updates == (2 if algo == "matd3" else 4)  # the policy delay: 2 and 1


@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
def test_shared_critics_reading_their_own_agent_first_follow_the_oracle(algo: str) -> None:
    """own_first: the oracle builds agent i's input as [o_i, o_others | a_i, a_others | id]
    itself; four agents, so the others' order (ascending, i left out) is checked too."""
    _compare(algo, True, n=4, own_first=True)
