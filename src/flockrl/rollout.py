"""Batched episode roll-outs and the per-episode metrics every report is built from."""

from __future__ import annotations

from collections.abc import Callable

import torch

from flockrl.config import FlockingConfig
from flockrl.envs.flocking import PARTS, FlockingEnv

Policy = Callable[[torch.Tensor], torch.Tensor]
"""obs (E, N, obs_dim) -> actions (E, N, 2)."""

EPISODE_KEYS = ("return", *(f"reward_{p}" for p in PARTS), "collisions", "obstacle_hits",
                "lost_links", "agents_in_slot", "final_slot_distance", "in_formation", "success")


def episode_metrics(episode: dict[str, torch.Tensor], n_agents: int) -> dict[str, torch.Tensor]:
    """Per-episode metrics from the env's ``info["episode"]`` totals, each (E,).

    Rewards are summed over the episode and averaged over agents. ``in_formation``: every agent
    within rho_g of its slot at the last step; ``success``: that, and no agent-agent collision and
    no obstacle hit during the episode.
    """
    parts = episode["reward_parts"].mean(1)  # (E, 4)
    out = {"return": parts.sum(-1)}
    for k, name in enumerate(PARTS):
        out[f"reward_{name}"] = parts[:, k]
    for key in ("collisions", "obstacle_hits", "lost_links", "agents_in_slot"):
        out[key] = episode[key].float()
    out["final_slot_distance"] = episode["final_slot_distance"]
    in_form = episode["agents_in_slot"] == n_agents
    out["in_formation"] = in_form.float()
    out["success"] = (in_form & (episode["collisions"] == 0) & (episode["obstacle_hits"] == 0)).float()
    return out


def whole_episodes(cfg: FlockingConfig) -> FlockingConfig:
    """The config an evaluation episode runs in: ``cfg`` with ``terminate_on_success`` off, so
    every episode lasts ``max_steps`` and success is judged at its last step. Validation,
    ``flockrl evaluate``, ``flockrl render`` and the report's GIFs all run their episodes in
    it, whatever the run trained with."""
    return cfg.replace(terminate_on_success=False)


@torch.no_grad()
def run_episodes(env: FlockingEnv, policy: Policy, n_episodes: int, seed: int | None = None
                 ) -> dict[str, torch.Tensor]:
    """Run ``n_episodes`` whole episodes: rounds of ``env.num_envs`` worlds, as many as cover
    them, keeping the first ``n_episodes`` (the last round's extra worlds are dropped).

    Returns a dict of (n_episodes,) tensors, keys ``EPISODE_KEYS``. Needs fixed-length
    episodes (``terminate_on_success=False``, :func:`whole_episodes`) so that every world
    finishes together.
    """
    if env.config.terminate_on_success:
        raise ValueError("run_episodes needs fixed-length episodes: terminate_on_success=False")
    obs = env.reset(seed=seed)
    rows: list[dict[str, torch.Tensor]] = []
    done_eps = 0
    while done_eps < n_episodes:
        info: dict = {}
        for _ in range(env.config.max_steps):
            obs, _, _, _, info = env.step(policy(obs))
        rows.append(episode_metrics(info["episode"], env.n_agents))
        done_eps += env.num_envs
    return {k: torch.cat([r[k] for r in rows])[:n_episodes] for k in EPISODE_KEYS}
