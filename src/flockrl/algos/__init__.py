"""Learners: MATD3 and MADDPG (one batched implementation, see :mod:`flockrl.algos.matd3`)."""

from __future__ import annotations

from typing import Any, Literal

import torch

from flockrl.algos.maddpg import MADDPG, maddpg_config
from flockrl.algos.matd3 import MATD3, MATD3Config

__all__ = ["MADDPG", "MATD3", "MATD3Config", "learner_config", "maddpg_config", "make_learner"]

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
    cls = MADDPG if algo.lower() == "maddpg" else MATD3
    return cls(n_agents, obs_dim, act_dim, learner_config(algo, **overrides), device)


def learner_config(algo: Algo | str, **overrides: Any) -> MATD3Config:
    """``algo``'s default config with ``overrides`` replacing fields (validated on creation).

    Raises:
        ValueError: unknown ``algo`` or an invalid config value.
    """
    name = algo.lower()
    if name == "matd3":
        return MATD3Config(**overrides)
    if name == "maddpg":
        return maddpg_config(**overrides)
    raise ValueError(f"algo must be 'matd3' or 'maddpg', got {algo!r}")
