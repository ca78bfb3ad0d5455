"""The overestimation measurement against hand-computed Monte Carlo returns."""

import types

import pytest
import torch

from flockrl.bias import bias_tail, measure_bias
from flockrl.config import FlockingConfig
from flockrl.envs.flocking import FlockingEnv


class AtGoal(FlockingEnv):
    """Every world starts with its formation in its slots: with no obstacles and zero actions,
    every agent earns the slot reward (+4, weight 1.5) at every step and nothing else."""

    def _new_state(self, n):
        s = super()._new_state(n)
        s.goal = torch.zeros_like(s.goal)
        return s


class Stub:
    """A learner that stays put, with critics that say ``value`` everywhere."""

    def __init__(self, gamma: float, value: float) -> None:
        self.config = types.SimpleNamespace(gamma=gamma)
        self.value = value

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.zeros(*obs.shape[:2], 2)

    def q_values(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.full((2, obs.shape[1], obs.shape[0]), self.value)  # (K, N, E)

    def target_value(self, q: torch.Tensor) -> torch.Tensor:
        return q.amin(0)


def test_the_return_runs_through_the_time_limit_with_its_tail() -> None:
    """Without terminals: the discounted return of a constant +6 per step over the remaining
    max_steps - t + tail steps, averaged over t, as a hand sum."""
    gamma, T, tail = 0.9, 7, 5
    cfg = FlockingConfig(n_agents=3, n_obstacles=0, max_steps=T)
    row = measure_bias(Stub(gamma, 1.0), cfg, worlds=2, seed=0, tail=tail, env_class=AtGoal)
    hand = sum(sum(6.0 * gamma**k for k in range(T + tail - t)) for t in range(T)) / T
    assert row["mc_return"] == pytest.approx([hand] * 3, rel=1e-5)
    assert row["bias"] == pytest.approx([1.0 - hand] * 3, rel=1e-5)
    assert row["q"] == row["q_min"] == [1.0] * 3


def test_a_terminal_ends_the_return_and_the_next_episode_is_left_out() -> None:
    """With terminate_on_success every world ends after its first step (+6), as the TD target
    sees it: a critic saying 6 is exact. Before, the return ran on into the worlds' next
    episodes (about 120) and the states after the reset were averaged in."""
    cfg = FlockingConfig(n_agents=5, n_obstacles=0, max_steps=20, terminate_on_success=True)
    row = measure_bias(Stub(0.95, 6.0), cfg, worlds=2, seed=0, env_class=AtGoal)
    assert row["mc_return"] == pytest.approx([6.0] * 5)
    assert row["bias"] == pytest.approx([0.0] * 5, abs=1e-5)


def test_the_tail_grows_with_gamma() -> None:
    assert bias_tail(0.95) == 100  # the paper's: 0.95**100 = 0.006
    assert bias_tail(0.5) == bias_tail(0.0) == 100
    assert bias_tail(0.99) == 459 and 0.99**459 <= 0.01 < 0.99**458
    assert bias_tail(1.0) == bias_tail(0.99999) == 10_000
