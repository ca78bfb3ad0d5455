"""MADDPG (Lowe et al., 2017) as a special case of :class:`~flockrl.algos.matd3.MATD3`.

Like Stable-Baselines3's DDPG (= TD3 with one critic, no delay, no target
smoothing), MADDPG here is MATD3 with ``n_critics=1`` (the TD target uses the
single target critic, the min over one critic is the identity), ``policy_delay=1``
(actors and targets every update) and ``target_noise=0`` (raw target-policy
actions). Everything else -- networks, centralised critics, Adam, per-network
gradient clipping, Polyak targets -- is shared code.
"""

from __future__ import annotations

from typing import Any

from flockrl.algos.matd3 import MATD3, MATD3Config

__all__ = ["MADDPG", "MADDPG_DEFAULTS", "maddpg_config"]

MADDPG_DEFAULTS: dict[str, Any] = {"n_critics": 1, "policy_delay": 1, "target_noise": 0.0}
"""The three fields in which MADDPG differs from MATD3 (paper Table I; rest as MATD3Config)."""


def maddpg_config(**overrides: Any) -> MATD3Config:
    """A :class:`MATD3Config` with MADDPG's defaults; ``overrides`` replace any field."""
    return MATD3Config(**{**MADDPG_DEFAULTS, **overrides})


class MADDPG(MATD3):
    """MADDPG learner: :class:`MATD3` whose default config is :func:`maddpg_config`."""

    default_config = staticmethod(maddpg_config)
