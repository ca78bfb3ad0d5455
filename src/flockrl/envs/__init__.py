"""Flocking environments: the batched torch world and its PettingZoo adapter."""

from flockrl.config import FlockingConfig
from flockrl.envs.flocking import EVENTS, PARTS, FlockingEnv, Frame, WorldState
from flockrl.envs.formation import diamond_offsets, formation_links
from flockrl.envs.spec import flocking_class

__all__ = ["EVENTS", "PARTS", "FlockingConfig", "FlockingEnv", "Frame", "WorldState",
           "diamond_offsets", "flocking_class", "formation_links", "parallel_env"]


def parallel_env(render_mode: str | None = None, **config: object):
    """A PettingZoo ``ParallelEnv`` over one world; keyword arguments are FlockingConfig fields."""
    from flockrl.envs.pettingzoo import FlockingParallelEnv

    return FlockingParallelEnv(FlockingConfig(**config), render_mode=render_mode)  # type: ignore[arg-type]
