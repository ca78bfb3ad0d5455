"""The overestimation bias, measured: the critics' estimates at the states the greedy policy
visits, against the discounted return it then obtains from them."""

from __future__ import annotations

import math
from typing import Any

import torch

from flockrl.algos import MATD3
from flockrl.config import FlockingConfig
from flockrl.envs.flocking import FlockingEnv
from flockrl.envs.vector import PettingZooVecEnv


def bias_tail(gamma: float) -> int:
    """Steps to run beyond the evaluated ones so that every visited state's discounted return is
    complete to within gamma**tail <= 1% of its remainder: 100 at the paper's gamma = 0.95
    (0.6%), 459 at 0.99, at most 10,000 (gamma >= 0.99954, gamma = 1 included, stays short)."""
    if gamma <= 0.0:
        return 100
    if gamma >= 1.0:
        return 10_000
    return min(10_000, max(100, math.ceil(math.log(0.01) / math.log(gamma))))


@torch.no_grad()
def measure_bias(learner: MATD3, env_cfg: FlockingConfig, worlds: int, seed: int,
                 device: str | torch.device = "cpu", tail: int | None = None,
                 env_class: type[FlockingEnv] = FlockingEnv) -> dict[str, list[float]]:
    """Per agent: mean critic estimate Q_i^1(x, mu(x)) (and, as 'q_min', the value the TD target
    bootstraps from: the min over critics, ``learner.target_value``) at the
    states the deterministic policy visits in an episode, against the discounted return
    actually obtained from those states. The episode is run ``tail`` steps longer
    (:func:`bias_tail` of the learner's gamma by default) so the Monte Carlo return of every
    visited state is complete up to gamma**tail, as the TD target bootstraps through the time
    limit.

    A world that terminates (``terminate_on_success``) ends its return there, as the TD target
    does (1 - done), and the states after it (the next episode, after the reset) are left out
    of both means.

    ``env_class``: the run's flocking env (a subclass has its own reward).
    Returns lists of length N under 'q', 'q_min', 'mc_return', 'bias' (= q - mc_return).
    """
    gamma = learner.config.gamma
    tail = bias_tail(gamma) if tail is None else tail
    env = env_class(env_cfg.replace(max_steps=env_cfg.max_steps + tail), num_envs=worlds, device=device)
    return _roll_out(learner, env, env.reset(seed=seed), env_cfg.max_steps, tail)


@torch.no_grad()
def measure_bias_pettingzoo(learner: MATD3, env: PettingZooVecEnv, steps: int, seed: int,
                            tail: int | None = None) -> dict[str, list[float]]:
    """:func:`measure_bias` in a PettingZoo env: ``env`` is a vector env of the run's env whose
    episodes last ``steps + tail`` steps (:func:`flockrl.envs.vector.longer_episodes` makes its
    worlds), so the returns of the states visited in the run's ``steps`` are complete up to
    gamma**tail. World ``k`` is reset with ``seed + k``; a world where an agent terminates ends
    every agent's return there (the world's episode ends), and its next episode is left out.

    Raises:
        ValueError: ``env``'s episodes do not last ``steps + tail`` steps.
    """
    tail = bias_tail(learner.config.gamma) if tail is None else tail
    if env.max_steps != steps + tail:
        raise ValueError(f"the bias measurement's env runs {env.max_steps} steps an episode, not "
                         f"the run's {steps} + {tail} (its tail)")
    return _roll_out(learner, env, env.reset(seed=seed), steps, tail)


def _roll_out(learner: MATD3, env: Any, obs: torch.Tensor, t_eval: int, tail: int
              ) -> dict[str, list[float]]:
    """Run the greedy policy ``t_eval + tail`` steps from ``obs`` (E, N, O), recording the
    critics at the first ``t_eval``; the means of :func:`measure_bias`."""
    qs, qmins, rewards, ends = [], [], [], []
    for t in range(t_eval + tail):
        act = learner.act(obs)
        if t < t_eval:
            q = learner.q_values(obs, act)  # (K, N, E)
            qs.append(q[0])
            # what the TD target bootstraps from (shape-checked where the learner is a MATD3)
            qmins.append(getattr(learner, "bootstrap_value", learner.target_value)(q))
        obs, r, terminated, _, _ = env.step(act)
        rewards.append(r)
        ends.append(terminated)
    return bias_means(torch.stack(qs), torch.stack(qmins), torch.stack(rewards),
                      torch.stack(ends), learner.config.gamma)


def bias_means(q: torch.Tensor, q_min: torch.Tensor, rewards: torch.Tensor, ends: torch.Tensor,
               gamma: float) -> dict[str, list[float]]:
    """Per agent, the mean critic estimate and Monte Carlo discounted return over the states of
    each world's first episode among the first ``T_eval`` steps.

    Args:
        q, q_min: ``(T_eval, N, E)`` the first critic's and the bootstrapped value.
        rewards: ``(T, E, N)`` with ``T >= T_eval``: the rewards of every step run.
        ends: ``(T, E)`` bool, the world's episode ended (terminated) at this step.
        gamma: the discount.

    Returns:
        Lists of length N under 'q', 'q_min', 'mc_return', 'bias' (= q - mc_return).
    """
    t_eval = q.shape[0]
    done = ends.to(rewards.dtype)
    # the states of each world's first episode: no termination at an earlier step
    first = torch.cumsum(done, 0) - done == 0  # (T, E)
    ret = torch.zeros_like(rewards[0])
    returns = []
    for t in range(rewards.shape[0] - 1, -1, -1):
        ret = rewards[t] + gamma * (1.0 - done[t, :, None]) * ret
        if t < t_eval:
            returns.append(ret)
    w = first[:t_eval].to(rewards.dtype)  # (T_eval, E)
    count = w.sum()
    mc = (torch.stack(returns[::-1]) * w[:, :, None]).sum((0, 1)) / count  # (N,)
    qm = (q.to(rewards.dtype) * w[:, None, :]).sum((0, 2)) / count
    qmin = (q_min.to(rewards.dtype) * w[:, None, :]).sum((0, 2)) / count
    return {"q": qm.tolist(), "q_min": qmin.tolist(), "mc_return": mc.tolist(), "bias": (qm - mc).tolist()}
