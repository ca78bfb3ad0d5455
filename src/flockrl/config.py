"""Frozen, validated configuration of the flocking world.

Every constant of the environment lives here, with the paper's value as the default
(arena units: 1 unit = 1 km). A bad value raises ``ValueError`` naming the field.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass
from typing import Any, Literal

FIELD_ALIASES = {"agents": "n_agents", "obstacles": "n_obstacles"}
"""Short names of FlockingConfig fields accepted by the CLI and sweep files."""

def check_field_types(obj: Any) -> None:
    """Every field of the dataclass ``obj`` has its annotated type: a bool is True or False (a
    YAML ``"false"`` is a string, and truthy), an int a Python int that is no bool, a float a
    Python int or float, a ``Literal`` one of its values, a dict a ``dict``. numpy scalars are
    refused (a config is saved as YAML, which cannot write them). Raises ValueError naming the
    field."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        want, v = hints[f.name], getattr(obj, f.name)
        origin, args = typing.get_origin(want), typing.get_args(want)
        if want is bool:
            ok, kind = isinstance(v, bool), "true or false"
        elif want is int:
            ok, kind = isinstance(v, int) and not isinstance(v, bool), "an integer (a Python int)"
        elif want is float:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            kind = "a number (a Python int or float)"
        elif want is str:
            ok, kind = isinstance(v, str), "a string"
        elif origin is Literal:
            ok, kind = v in args and type(v) is type(args[0]), f"one of {list(args)}"
        elif origin is dict:
            ok, kind = isinstance(v, dict), "a mapping"
        else:
            continue
        if not ok:
            hint = ""
            if want is float and isinstance(v, str) and re.fullmatch(r"[-+]?\d+[eE][-+]?\d+", v):
                hint = f" (YAML 1.1 reads {v} as a string: write it with a point, e.g. 1.0e-3)"
            raise ValueError(f"{type(obj).__name__}.{f.name}: must be {kind}, got {v!r}{hint}")


PenaltyMode = Literal["constant", "linear"]
ObstacleLayout = Literal["band", "uniform"]


@dataclass(frozen=True)
class FlockingConfig:
    """Constants of the flocking world (paper section V; choices documented in docs/environment.md)."""

    n_agents: int = 5
    """Number of UAVs N (>= 2). The paper uses 5 and 9."""
    n_obstacles: int = 10
    """Number of static obstacles M (>= 0)."""
    max_steps: int = 50
    """Episode length in steps; the episode is truncated (not terminated) after it."""
    penalty: PenaltyMode = "constant"
    """'constant': each violation costs -penalty_value (the paper's text and its results);
    'linear': the paper's formulas, a cost proportional to the violation."""

    arena_width: float = 5.5
    """Arena size along x (5500 m)."""
    arena_height: float = 3.0
    """Arena size along y (3000 m)."""
    agent_radius: float = 0.1
    """Agent radius (size 0.2); agents' centres are kept this far inside the walls."""
    obstacle_radius: float = 0.1
    """Obstacle radius (for drawing; hits are judged by obstacle_zone on centres)."""
    formation_spacing: float = 0.45
    """Nearest-neighbour distance of the diamond's slots; must lie in (separation_zone, comm_range]."""

    dt: float = 0.1
    """Integration step (s)."""
    damping: float = 0.25
    """Velocity damping per step: v <- v * (1 - damping) + force_scale * a * dt."""
    force_scale: float = 5.0
    """Force gain of an action a in [-1, 1]^2."""
    max_speed: float = 1.0
    """Speed cap; faster velocities are rescaled to this norm."""

    goal_radius: float = 0.1
    """rho_g: an agent within this distance of its goal slot is in its slot."""
    comm_range: float = 0.5
    """rho_c: a formation link longer than this is a lost connection."""
    obstacle_zone: float = 0.4
    """rho_o: an obstacle centre closer than this to an agent centre is a hit."""
    separation_zone: float = 0.4
    """rho_n: two agents closer than this collide."""

    r_goal: float = 4.0
    """Reward for being in the goal slot (the only positive term)."""
    penalty_value: float = 10.0
    """Magnitude of a constant penalty per violation."""
    w_goal: float = 1.5
    """omega_g."""
    w_comm: float = 0.315
    """omega_c."""
    w_obstacle: float = 2.588
    """omega_o."""
    w_separation: float = 1.187
    """omega_s."""

    obstacle_layout: ObstacleLayout = "band"
    """'band': obstacles between start and destination; 'uniform': anywhere in the arena."""
    obstacle_band: float = 1.0
    """Largest lateral distance of an obstacle centre from the start->goal segment."""
    obstacle_band_start: float = 0.15
    """Obstacles project onto the segment no earlier than this fraction of its length..."""
    obstacle_band_end: float = 0.85
    """...and no later than this fraction."""
    obstacle_near_segment: float = 0.3
    """At least one obstacle lies within this distance of the segment, so the flock meets it."""
    obstacle_min_separation: float = 0.9
    """Minimum distance between obstacle centres. Above 2 * obstacle_zone an agent fits between
    any two obstacles; at the 0.3 first specified, overlapping critical zones form walls across
    the band that no flock can cross without hits (see docs/environment.md)."""
    obstacle_slot_clearance: float = 0.6
    """Minimum distance of an obstacle centre from every start and goal slot."""
    min_goal_distance: float = 2.0
    """Minimum start->destination distance (the paper: 'a distance sufficient for training');
    lowered automatically to what the inset arena allows when larger than that."""
    terminate_on_success: bool = False
    """End the episode (terminated=True) once every agent is in its slot. The paper runs fixed
    50-step episodes. With the paper's goal reward (+4 x 1.5 per step in the slot) such a
    terminal forgoes about 120 of discounted return per agent, so a critic learns that finishing
    is worse than hovering beside the slot: use it with a reward that pays for finishing."""
    observed_obstacles: int = -1
    """How many obstacles an agent observes, nearest first: -1 (the paper) all M; K in [0, M]
    the K nearest, so that the observation size, 6 + 2 (N - 1) + 2 K, does not depend on M and
    a policy trained with one number of obstacles runs with another."""

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, msg: str) -> None:
            if not ok:
                raise ValueError(f"FlockingConfig.{name}: {msg} (got {getattr(self, name)!r})")

        check_field_types(self)  # the types, and penalty's and obstacle_layout's values

        need(isinstance(self.n_agents, int) and self.n_agents >= 2, "n_agents", "must be an int >= 2")
        need(isinstance(self.n_obstacles, int) and self.n_obstacles >= 0, "n_obstacles", "must be an int >= 0")
        need(isinstance(self.max_steps, int) and self.max_steps >= 1, "max_steps", "must be an int >= 1")
        need(isinstance(self.observed_obstacles, int) and not isinstance(self.observed_obstacles, bool)
             and -1 <= self.observed_obstacles <= self.n_obstacles, "observed_obstacles",
             f"must be -1 (all) or an int in [0, n_obstacles={self.n_obstacles}]")
        for name in ("arena_width", "arena_height", "agent_radius", "formation_spacing", "dt",
                     "force_scale", "max_speed", "goal_radius", "comm_range", "obstacle_zone",
                     "separation_zone"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, name, "must be a finite number > 0")
        for name in ("obstacle_radius", "r_goal", "penalty_value", "w_goal", "w_comm", "w_obstacle",
                     "w_separation", "obstacle_band", "obstacle_near_segment",
                     "obstacle_min_separation", "obstacle_slot_clearance", "min_goal_distance"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, name, "must be a finite number >= 0")
        need(0.0 <= self.damping < 1.0, "damping", "must be in [0, 1)")
        need(0.0 <= self.obstacle_band_start < self.obstacle_band_end <= 1.0, "obstacle_band_start",
             "need 0 <= obstacle_band_start < obstacle_band_end <= 1")
        need(self.formation_spacing > self.separation_zone, "formation_spacing",
             f"must exceed separation_zone={self.separation_zone}, or agents in formation collide")
        need(self.formation_spacing <= self.comm_range, "formation_spacing",
             f"must be <= comm_range={self.comm_range}, or the formation's own links are lost")
        # the formation (plus the agents' bodies) must fit in the arena with room to travel
        from flockrl.envs.formation import diamond_offsets, formation_extent

        ext = formation_extent(diamond_offsets(self.n_agents, self.formation_spacing)) + self.agent_radius
        need(2 * ext < min(self.arena_width, self.arena_height) - 1e-9, "arena_width" if
             self.arena_width <= self.arena_height else "arena_height",
             f"arena too small for a {self.n_agents}-agent formation of half-extent {ext:.3f}")

    @property
    def n_observed_obstacles(self) -> int:
        """K: the number of obstacle vectors in an observation (M unless observed_obstacles >= 0)."""
        return self.n_obstacles if self.observed_obstacles < 0 else self.observed_obstacles

    @property
    def obs_dim(self) -> int:
        """6 + 2 (N - 1) + 2 K: own velocity, own position, vector to own slot, others, the K
        nearest obstacles (K = M by default)."""
        return 6 + 2 * (self.n_agents - 1) + 2 * self.n_observed_obstacles

    def replace(self, **changes: Any) -> FlockingConfig:
        """A copy with some fields changed (validated again)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"FlockingConfig has no field(s) {sorted(unknown, key=str)}")
        return dataclasses.replace(self, **changes)
