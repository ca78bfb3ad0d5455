"""The overestimation measurement against hand-computed Monte Carlo returns."""

import types
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from gymnasium import spaces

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


# ---------------------------------------------------------------------- PettingZoo envs
class Countdown:
    """A ParallelEnv taking ``max_cycles``: the episode seeded ``s`` pays agent ``i``
    ``s + i`` per step; for even ``s`` agent 'a' terminates at step ``2 + s % 3`` (agent 'b'
    is cut off there), for odd ``s`` it runs to ``max_cycles``."""

    possible_agents: ClassVar[list[str]] = ["a", "b"]

    def __init__(self, max_cycles: int = 4) -> None:
        self.max_cycles = max_cycles
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, (2,), np.float32)

    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        self.seed, self.t, self.agents = int(seed or 0), 0, list(self.possible_agents)
        return {a: np.array([0.0, self.seed], np.float32) for a in self.agents}, {}

    def step(self, actions: dict) -> tuple[dict, ...]:
        self.t += 1
        rew = {a: float(self.seed + i) for i, a in enumerate(self.agents)}
        obs = {a: np.array([self.t, self.seed], np.float32) for a in self.agents}
        term = {"a": self.seed % 2 == 0 and self.t == 2 + self.seed % 3, "b": False}
        trunc = dict.fromkeys(self.agents, self.t >= self.max_cycles)
        if any(term.values()) or self.t >= self.max_cycles:
            self.agents = []
        return obs, rew, term, trunc, {}


def hand_bias(q: np.ndarray, rewards: np.ndarray, ends: np.ndarray, t_eval: int, gamma: float) -> tuple:
    """Per agent the mean of ``q (E, T_eval, N)`` and of the forward discounted sums of
    ``rewards (E, T, N)`` over each world's states before its first end (``ends (E,)``: the
    step count of its first episode), in float64."""
    qs, mcs = [], []
    for e in range(rewards.shape[0]):
        end = int(ends[e])
        for t in range(min(t_eval, end)):
            qs.append(q[e, t])
            mcs.append(sum(gamma ** (j - t) * rewards[e, j] for j in range(t, end)))
    return np.mean(qs, 0), np.mean(mcs, 0)


def test_a_pettingzoo_measurement_matches_a_hand_roll_out_of_the_learner() -> None:
    """A real MATD3's critics on flockrl's own ParallelEnv run 6 + 4 steps, against each world
    rolled out by hand in a plain env (seeded seed + k) and the returns summed forward."""
    from pz_oracle import hand_episode

    from flockrl.algos import make_learner
    from flockrl.bias import measure_bias_pettingzoo
    from flockrl.envs.vector import PettingZooVecEnv, longer_episodes

    torch.manual_seed(0)
    kw = {"n_agents": 2, "n_obstacles": 2, "max_steps": 6}
    t_eval, tail, worlds, seed = 6, 4, 3, 50
    make = longer_episodes("flockrl.envs:parallel_env", kw, t_eval + tail)
    env = PettingZooVecEnv(make, worlds)
    learner = make_learner("matd3", env.n_agents, env.obs_dim, env.act_dim, "cpu", num_units=16)
    row = measure_bias_pettingzoo(learner, env, t_eval, seed, tail=tail)
    q, qmin, rew = [], [], []
    for k in range(worlds):
        obs, r = hand_episode(lambda o: learner.act(o[None])[0], {**kw, "max_steps": t_eval + tail},
                              seed + k)
        both = learner.q_values(obs[:t_eval], learner.act(obs[:t_eval])).double().numpy()  # (K, N, T)
        q.append(both[0].T), qmin.append(both.min(0).T), rew.append(r)
    ends = np.full(worlds, t_eval + tail)
    q_hand, mc_hand = hand_bias(np.array(q), np.array(rew), ends, t_eval, 0.95)
    qmin_hand, _ = hand_bias(np.array(qmin), np.array(rew), ends, t_eval, 0.95)
    np.testing.assert_allclose(row["mc_return"], mc_hand, rtol=1e-5)
    np.testing.assert_allclose(row["q"], q_hand, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(row["q_min"], qmin_hand, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(row["bias"], q_hand - mc_hand, rtol=1e-5, atol=1e-5)
    assert mc_hand.std() > 0 and abs(np.subtract(q_hand, qmin_hand)).max() > 0  # not trivially equal


def test_a_pettingzoo_termination_ends_every_agents_return_and_drops_the_next_episode() -> None:
    """Countdown's even seeds end at step 2 + s % 3 (agent 'b' cut off with them), odd ones
    at max_cycles: the returns of each world's first episode, and its states only."""
    from flockrl.bias import measure_bias_pettingzoo
    from flockrl.envs.vector import PettingZooVecEnv, longer_episodes

    t_eval, tail, worlds, seed, gamma = 4, 3, 6, 10, 0.9
    make = longer_episodes("test_bias:Countdown", None, t_eval + tail)
    assert make is not None and make().max_cycles == 7
    row = measure_bias_pettingzoo(Stub(gamma, 1.0), PettingZooVecEnv(make, worlds), t_eval, seed, tail=tail)
    seeds = np.arange(seed, seed + worlds)
    ends = np.where(seeds % 2 == 0, 2 + seeds % 3, t_eval + tail)  # 12: 2, 14: 4, 10: 3
    rew = np.broadcast_to(np.stack([seeds, seeds + 1], 1)[:, None, :], (worlds, t_eval + tail, 2))
    q_hand, mc_hand = hand_bias(np.ones((worlds, t_eval, 2)), rew.astype(np.float64), ends, t_eval, gamma)
    np.testing.assert_allclose(row["mc_return"], mc_hand, rtol=1e-6)
    assert row["q"] == pytest.approx(q_hand.tolist()) == row["q_min"]
    with pytest.raises(ValueError, match="runs 7 steps an episode, not the run's 4 \\+ 5"):
        measure_bias_pettingzoo(Stub(gamma, 1.0), PettingZooVecEnv(make, 1), t_eval, seed, tail=5)


class Fixed(Countdown):
    """Takes any keyword and keeps its own 4 steps."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__()


def test_longer_episodes_goes_through_the_keyword_the_env_takes() -> None:
    from flockrl.envs.vector import episode_length, longer_episodes

    make = longer_episodes("flockrl.envs:parallel_env", {"n_agents": 2}, 30)
    assert make is not None and episode_length(make()) == 30 and make().config.n_agents == 2
    assert episode_length(longer_episodes("test_bias:Countdown", {}, 9)()) == 9  # type: ignore[misc]
    assert longer_episodes("test_bias:Fixed", {}, 9) is None  # ignores it
    assert longer_episodes("test_bias:Stub", {}, 9) is None  # takes neither keyword
