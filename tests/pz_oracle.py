"""An independent roll-out of a learner in flockrl's own ParallelEnv, one plain env per episode,
against which the PettingZoo vector env's validation, evaluation and bias measurement are
checked."""

import numpy as np
import torch

from flockrl.envs import parallel_env


def hand_episode(act, env_kwargs: dict, seed: int) -> tuple[torch.Tensor, np.ndarray]:
    """The episode seeded ``seed`` in a plain env, ``act`` mapping ``(N, O)`` observations to
    ``(N, A)`` actions (the adapter's Box is [-1, 1]): the observations each step acted on
    ``(T, N, O)`` and each agent's rewards ``(T, N)``."""
    env = parallel_env(**env_kwargs)
    obs, _ = env.reset(seed=seed)
    seen, rewards = [], []
    while env.agents:
        o = torch.as_tensor(np.stack([obs[a] for a in env.possible_agents]), dtype=torch.float32)
        a = act(o).numpy()
        obs, rew, _, _, _ = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
        seen.append(o)
        rewards.append([rew[ag] for ag in env.possible_agents])
    return torch.stack(seen), np.array(rewards, dtype=np.float64)


def hand_returns(act, env_kwargs: dict, seeds) -> np.ndarray:
    """``(len(seeds), N)``: each agent's summed reward in the episode seeded ``s``."""
    return np.array([hand_episode(act, env_kwargs, s)[1].sum(0) for s in seeds])
