"""The overestimation bias, measured: the critics' estimates at the states the greedy policy
visits, against the discounted return it then obtains from them."""

from __future__ import annotations

import torch

from flockrl.algos import MATD3
from flockrl.config import FlockingConfig
from flockrl.envs.flocking import FlockingEnv


@torch.no_grad()
def measure_bias(learner: MATD3, env_cfg: FlockingConfig, worlds: int, seed: int,
                 device: str | torch.device = "cpu", tail: int = 100,
                 env_class: type[FlockingEnv] = FlockingEnv) -> dict[str, list[float]]:
    """Per agent: mean critic estimate Q_i^1(x, mu(x)) (and, as 'q_min', the value the TD target
    bootstraps from: the min over critics, ``learner.target_value``) at the
    states the deterministic policy visits in an episode, against the discounted return
    actually obtained from those states. The episode is run ``tail`` steps longer so the
    Monte Carlo return of every visited state is complete up to gamma**tail.

    ``env_class``: the run's flocking env (a subclass has its own reward).
    Returns lists of length N under 'q', 'q_min', 'mc_return', 'bias' (= q - mc_return).
    """
    gamma = learner.config.gamma
    env = env_class(env_cfg.replace(max_steps=env_cfg.max_steps + tail), num_envs=worlds, device=device)
    obs = env.reset(seed=seed)
    t_eval = env_cfg.max_steps
    qs, qmins, rewards = [], [], []
    for t in range(t_eval + tail):
        act = learner.act(obs)
        if t < t_eval:
            q = learner.q_values(obs, act)  # (K, N, E)
            qs.append(q[0])
            qmins.append(learner.target_value(q))  # what the TD target bootstraps from
        obs, r, _, _, _ = env.step(act)
        rewards.append(r)
    r = torch.stack(rewards)  # (T, E, N)
    ret = torch.zeros_like(r[0])
    returns = []
    for t in range(r.shape[0] - 1, -1, -1):
        ret = r[t] + gamma * ret
        if t < t_eval:
            returns.append(ret)
    mc = torch.stack(returns[::-1]).mean((0, 1))  # (N,)
    q = torch.stack(qs).mean((0, 2))
    qmin = torch.stack(qmins).mean((0, 2))
    return {"q": q.tolist(), "q_min": qmin.tolist(), "mc_return": mc.tolist(), "bias": (q - mc).tolist()}
