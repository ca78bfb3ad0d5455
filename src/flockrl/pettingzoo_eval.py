"""Held-out evaluation of a run trained on a PettingZoo env: its return, with intervals, and
an episode of it as a GIF.

A PettingZoo env reports rewards and nothing else flockrl knows how to count, so the result
holds the return (summed over an episode, averaged over agents), each agent's return and the
episode length, each a mean with a 95% percentile-bootstrap interval over episodes, in the
same ``{"mean", "ci95"}`` entries as the flocking env's ``eval.json`` (``flockrl compare
--metrics return`` reads them).

Episode ``k`` of an evaluation from ``seed`` is the one its world was reset with ``seed + k``
(:attr:`~flockrl.envs.vector.PettingZooVecEnv.episode_seeds`), whatever the number of worlds
and however long the episodes are, so two policies meet the same episodes.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flockrl.envs.vector import PettingZooVecEnv

PZ_EVAL_KEYS = ("return", "episode_length")
"""The metrics of a PettingZoo run's evaluation (besides ``return_per_agent``)."""

PolicyFn = Callable[[torch.Tensor], torch.Tensor]


def run_seeded_episodes(env: PettingZooVecEnv, policy: PolicyFn, episodes: int, seed: int,
                        max_steps: int = 1_000_000) -> dict[str, torch.Tensor]:
    """Episodes ``seed .. seed + episodes - 1`` of ``env`` under ``policy``.

    Args:
        env: the vector env (its worlds are reset here).
        policy: ``obs (E, N, O)`` -> actions ``(E, N, A)`` in [-1, 1].
        episodes: how many (>= 1).
        seed: the first episode's seed.
        max_steps: vector steps after which a run whose episodes do not end is refused.

    Returns:
        ``return (episodes, N)`` each agent's summed reward and ``length (episodes,)``, row
        ``k`` the episode seeded ``seed + k``.

    Raises:
        RuntimeError: the episodes did not all end within ``max_steps`` steps.
    """
    returns = torch.full((episodes, env.n_agents), float("nan"))
    length = torch.zeros(episodes, dtype=torch.long)
    done_count = 0
    obs = env.reset(seed=seed)
    for _ in range(max_steps):
        running = list(env.episode_seeds)  # the episodes this step may end
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if "episode" in info:
            ended = (terminated | truncated).cpu().tolist()
            for k, (end, s) in enumerate(zip(ended, running, strict=True)):
                if end and s is not None and seed <= s < seed + episodes:
                    returns[s - seed] = info["episode"]["reward"][k].cpu()
                    length[s - seed] = int(info["episode"]["length"][k])
                    done_count += 1
        if done_count == episodes:
            return {"return": returns, "length": length}
    raise RuntimeError(f"{episodes - done_count} of {episodes} evaluation episodes did not end "
                       f"within {max_steps} steps")


class UniformPolicy:
    """Uniform random actions in [-1, 1] (the whole Box, once the vector env maps them), from
    its own generator on the CPU."""

    def __init__(self, act_dim: int, seed: int) -> None:
        self.act_dim = act_dim
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        shape = (*obs.shape[:-1], self.act_dim)
        return (torch.rand(shape, generator=self.generator) * 2 - 1).to(obs.device)


def summarize_returns(ep: dict[str, torch.Tensor], agents: list[str], seed: int = 0
                      ) -> dict[str, Any]:
    """:func:`run_seeded_episodes`'s output -> eval.json's metric entries."""
    from flockrl.evaluate import bootstrap_ci

    def entry(x: torch.Tensor) -> dict[str, Any]:
        x = x.double()
        lo, hi = bootstrap_ci(x, seed=seed)
        return {"mean": float(x.mean()), "ci95": [lo, hi]}

    return {"return": entry(ep["return"].mean(1)), "episode_length": entry(ep["length"]),
            "return_per_agent": {a: entry(ep["return"][:, i]) for i, a in enumerate(agents)}}


def record_pettingzoo_episode(make_env: Callable[[], Any], policy: PolicyFn, path: str | os.PathLike,
                              seed: int, fps: int = 10) -> dict[str, Any]:
    """One episode of the ParallelEnv ``make_env`` builds (with ``render_mode='rgb_array'``),
    seeded ``seed``, written as a GIF of ``env.render()`` before the first step and after each.

    The actions are mapped onto the Box as in training (:class:`PettingZooVecEnv`), and the
    episode ends where a vector env's world ends: at the first step where an agent terminates
    or truncates, or no agent is left.

    Returns:
        ``length``, ``return`` (the mean over agents of their summed rewards), ``returns`` (per
        agent), ``frames`` and ``path``.

    Raises:
        ValueError: ``path`` does not end in ``.gif``, or the env does not render frames.
    """
    if Path(path).suffix.lower() != ".gif":
        raise ValueError(f"{path}: the episode is written as a GIF: give a name ending in .gif")
    # checks the spaces; its one world is the one recorded
    with PettingZooVecEnv(make_env, 1) as vec:
        env = vec.envs[0]
        obs, _ = env.reset(seed=seed)
        first = env.render()
        if not isinstance(first, np.ndarray) or first.ndim != 3:
            raise ValueError(f"{type(env).__name__} gave no RGB frame from render() with "
                             f"render_mode='rgb_array' (got {type(first).__name__})")
        frames = [first]
        total = np.zeros(vec.n_agents)
        length = 0
        while env.agents:
            with torch.no_grad():
                a = policy(vec.observations(obs)[None])[0]
            obs, rew, term, trunc, _ = env.step(vec.env_actions(a))
            frames.append(env.render())
            total += [float(rew.get(ag, 0.0)) for ag in vec.agents]
            length += 1
            if any(term.get(ag, False) or trunc.get(ag, False) for ag in vec.agents):
                break

    import imageio.v3 as iio

    from flockrl.runlog import atomic_write_bytes

    gif = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    atomic_write_bytes(Path(path), gif)
    return {"length": length, "return": float(total.mean()), "returns": total.tolist(),
            "frames": len(frames), "path": os.fspath(path)}


def render_pettingzoo_run(run_dir: str | os.PathLike, path: str | os.PathLike, seed: int,
                          policy: str = "learned", checkpoint: str | os.PathLike | None = None
                          ) -> dict[str, Any]:
    """:func:`record_pettingzoo_episode` of a run folder trained on a PettingZoo env: its final
    policy (or ``checkpoint``), or random actions (``policy='random'``), in the env the run
    names with ``render_mode='rgb_array'`` added to its kwargs.

    Raises:
        ValueError: another policy, a checkpoint with random actions, a checkpoint that does not
            fit, or an env that does not take ``render_mode`` or gives no frames.
    """
    from flockrl.algos import make_learner
    from flockrl.envs.vector import pettingzoo_factory
    from flockrl.evaluate import restore_learner
    from flockrl.rng import stream_seed
    from flockrl.run_config import learner_overrides, load_run_config

    if policy not in ("learned", "random"):
        raise ValueError(f"{run_dir}: a PettingZoo env's run is drawn with policy 'learned' or "
                         f"'random', got {policy!r}")
    cfg, _ = load_run_config(Path(run_dir))
    with PettingZooVecEnv(pettingzoo_factory(cfg.env, cfg.env_kwargs), 1) as probe:
        n_agents, obs_dim, act_dim = probe.n_agents, probe.obs_dim, probe.act_dim
    act: PolicyFn
    if policy == "learned":
        learner = make_learner(cfg.algo, n_agents, obs_dim, act_dim, "cpu",
                               **learner_overrides(cfg))
        restore_learner(learner, Path(run_dir), None if checkpoint is None else os.fspath(checkpoint))
        act = learner.act
    elif checkpoint is not None:
        raise ValueError("a checkpoint is drawn with policy 'learned'")
    else:
        act = UniformPolicy(act_dim, stream_seed(seed, "random_policy"))
    make = pettingzoo_factory(cfg.env, {**cfg.env_kwargs, "render_mode": "rgb_array"})
    return record_pettingzoo_episode(make, act, path, seed=seed)
