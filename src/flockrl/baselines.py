"""Scripted classical controllers: the reference every learned policy is compared with.

``PotentialFieldController`` is a batched virtual-structure potential field working from the
observations alone (what a learned actor sees) plus the formation's slot offsets:

* formation motion: each agent reconstructs every agent's vector to its slot from its own
  vector and the relative positions it observes, and the flock moves along their mean, so all
  agents travel together and the diamond keeps its shape on the way;
* slot attraction: a proportional pull of each agent onto its own place in that moving diamond;
* obstacle repulsion: a push away from obstacles inside an influence radius a little larger
  than the critical zone, with a tangential part that slides the agent around the obstacle
  instead of stopping in front of it;
* separation: a push apart from neighbours inside the critical zone.

The desired velocity is tracked by the double-integrator: each step's force closes a fixed
fraction of the gap between the agent's velocity and the desired one (``velocity_gain``),
clipped to the action box.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from flockrl.config import FlockingConfig
from flockrl.envs.formation import diamond_offsets


@dataclass(frozen=True)
class PotentialFieldGains:
    """Gains of the potential-field controller (arena units per second).

    Defaults from a random search on training seeds (success rate on the default config).
    """

    cruise_speed: float = 0.5
    """Speed of the formation along its path."""
    approach_gain: float = 2.0
    """Formation speed near the goal: min(cruise_speed, approach_gain * remaining distance)."""
    slot_gain: float = 0.94
    """Pull onto the own place in the moving formation."""
    obstacle_gain: float = 3.97
    """Strength of the obstacle repulsion at the critical zone."""
    own_gain: float = 0.21
    """Weight of the agent's own obstacle repulsion."""
    flock_gain: float = 0.0
    """Weight of the flock's mean obstacle repulsion, which steers the whole diamond."""
    obstacle_influence: float = 0.69
    """Obstacles closer than this (centre to centre) repel."""
    tangential: float = 1.2
    """Tangential (sliding) part of the obstacle repulsion, relative to the radial part."""
    separation_gain: float = 3.4
    """Strength of the push apart inside the separation radius."""
    separation_radius: float = 0.5
    """Neighbours closer than this repel (a little above the 0.45 spacing, so a squeezed
    formation opens up before the 0.4 critical zone is reached)."""
    max_speed: float = 1.0
    """Cap on the desired speed."""
    velocity_gain: float = 0.9
    """Fraction of the gap between the velocity and the desired one that one step's force
    closes, in (0, 1]. At 1 (closing it in one step, as until 2026-12-24) the slot pull and
    the separation push, which balance near the 0.5 link range, set each linked pair
    oscillating across that range with a period of two steps, so every link broke on every
    second step; 0.9 (picked on training seeds, docs/environment.md) damps it out."""

    def __post_init__(self) -> None:
        if not 0.0 < self.velocity_gain <= 1.0:
            raise ValueError(f"PotentialFieldGains.velocity_gain: must be in (0, 1], "
                             f"got {self.velocity_gain!r}")


class PotentialFieldController:
    """Batched potential-field policy: obs (..., N, obs_dim) -> actions (..., N, 2) in [-1, 1].

    Args:
        config: the environment's config (slot offsets, dynamics, ranges).
        gains: controller gains.
        device: device of the offsets.
    """

    def __init__(self, config: FlockingConfig, gains: PotentialFieldGains | None = None,
                 device: str | torch.device = "cpu") -> None:
        self.config = config
        self.gains = gains or PotentialFieldGains()
        n = config.n_agents
        off = diamond_offsets(n, config.formation_spacing).to(device)
        self.offsets = off
        idx = torch.arange(n)
        self._others = torch.stack([torch.cat([idx[:i], idx[i + 1:]]) for i in range(n)]).to(device)
        # offset of each other agent relative to the own slot: off_j - off_i, (N, N-1, 2)
        self._off_rel = off[self._others] - off[:, None]

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        c, g = self.config, self.gains
        n, m = c.n_agents, c.n_observed_obstacles
        vel, to_slot = obs[..., 0:2], obs[..., 4:6]
        rel = obs[..., 6:6 + 2 * (n - 1)].unflatten(-1, (n - 1, 2))  # vectors to the others
        # each other's vector to its own slot, seen from agent i: to_slot_i - rel_ij + off_j - off_i
        others_to_slot = to_slot.unsqueeze(-2) - rel + self._off_rel
        shared = (to_slot + others_to_slot.sum(-2)) / n  # (.., N, 2) the flock's remaining travel
        dist = shared.norm(dim=-1, keepdim=True)
        speed = torch.clamp(g.approach_gain * dist, max=g.cruise_speed)
        v_des = shared / dist.clamp_min(1e-6) * speed
        v_des = v_des + g.slot_gain * (to_slot - shared)

        if m:
            ob = obs[..., 6 + 2 * (n - 1):].unflatten(-1, (m, 2))  # (.., N, M, 2) to the obstacles
            heading = shared  # one heading for all: each agent slides forward, on its own side
            own = self._repulsion(ob, heading)  # (.., N, 2)
            # every other agent's obstacle vectors follow from the own ones and its relative
            # position, so each agent can steer the whole diamond around what the flock faces
            ob_others = ob.unsqueeze(-3) - rel.unsqueeze(-2)  # (.., N, N-1, M, 2)
            flock = (own + self._repulsion(ob_others, heading.unsqueeze(-2)).sum(-2)) / n
            v_des = v_des + g.flock_gain * flock + g.own_gain * own

        dn = rel.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        ws = (g.separation_radius - dn).clamp_min(0) / g.separation_radius
        v_des = v_des - g.separation_gain * (ws * rel / dn).sum(-2)

        vn = v_des.norm(dim=-1, keepdim=True)
        v_des = v_des * (g.max_speed / vn.clamp_min(g.max_speed))
        # one double-integrator step, v' = (1 - damping) v + force_scale dt a, towards
        # v' = v + velocity_gain (v_des - v)
        v_next = vel + g.velocity_gain * (v_des - vel)
        a = (v_next - (1.0 - c.damping) * vel) / (c.force_scale * c.dt)
        return a.clamp(-1.0, 1.0)


    def _repulsion(self, ob: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
        """Push (.., 2) from obstacle vectors ob (.., M, 2), sliding around them along heading (.., 2)."""
        c, g = self.config, self.gains
        d = ob.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        away = -ob / d
        # grows quadratically from the influence radius and reaches 1 at the critical zone
        w = ((g.obstacle_influence - d).clamp_min(0) / (g.obstacle_influence - c.obstacle_zone)) ** 2
        tang = torch.stack([-away[..., 1], away[..., 0]], dim=-1)
        side = torch.sign((tang * heading.unsqueeze(-2)).sum(-1, keepdim=True) + 1e-9)
        return (g.obstacle_gain * w * (away + g.tangential * side * tang)).sum(-2)


class RandomController:
    """Uniform random actions in [-1, 1]^2, reproducible through its generator: drawn on the
    CPU and copied to the observations' device, so a seed acts alike on every device."""

    def __init__(self, seed: int = 0) -> None:
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        shape = (*obs.shape[:-1], 2)
        return (torch.rand(shape, generator=self.generator) * 2 - 1).to(obs.device)
