"""Learners: MATD3 and MADDPG (one batched implementation, see :mod:`flockrl.algos.matd3`)."""

from __future__ import annotations

from typing import Any, Literal

import torch

from flockrl.algos.maddpg import MADDPG, maddpg_config
from flockrl.algos.matd3 import MATD3, MATD3Config

__all__ = ["MADDPG", "MATD3", "MATD3Config", "maddpg_config", "make_learner"]

Algo = Literal["matd3", "maddpg"]


def make_learner(
    algo: Algo | str,
    n_agents: int,
    obs_dim: int,
    act_dim: int,
    device: torch.device | str = "cpu",
    **overrides: Any,
) -> MATD3:
    """Build ``algo``'s learner; ``overrides`` replace fields of that algorithm's default config.

    Example: ``make_learner("maddpg", 5, 34, 2, lr_actor=1e-3)``.

    Raises:
        ValueError: unknown ``algo`` or an invalid config value.
    """
    name = algo.lower()
    if name == "matd3":
        return MATD3(n_agents, obs_dim, act_dim, MATD3Config(**overrides), device)
    if name == "maddpg":
        return MADDPG(n_agents, obs_dim, act_dim, maddpg_config(**overrides), device)
    raise ValueError(f"algo must be 'matd3' or 'maddpg', got {algo!r}")
