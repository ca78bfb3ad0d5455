"""An independent roll-out of a learner in flockrl's own ParallelEnv, one plain env per episode,
against which the PettingZoo vector env's validation and evaluation are checked."""

import numpy as np
import torch

from flockrl.envs import parallel_env


def hand_returns(act, env_kwargs: dict, seeds) -> np.ndarray:
    """``(len(seeds), N)``: each agent's summed reward in the episode seeded ``s``, ``act``
    mapping ``(N, O)`` observations to ``(N, A)`` actions (the adapter's Box is [-1, 1])."""
    out = []
    for s in seeds:
        env = parallel_env(**env_kwargs)
        obs, _ = env.reset(seed=s)
        total = np.zeros(len(env.possible_agents))
        while env.agents:
            o = torch.as_tensor(np.stack([obs[a] for a in env.possible_agents]), dtype=torch.float32)
            a = act(o).numpy()
            obs, rew, _, _, _ = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
            total += [rew[ag] for ag in env.possible_agents]
        out.append(total)
    return np.array(out)
