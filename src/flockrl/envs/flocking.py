"""Batched UAV flocking world: ``num_envs`` independent worlds stepped by one call.

Every tensor is shaped (num_envs, n_agents, ...) on one device; there is no Python loop
over agents or worlds on the step path. The constants and every decision the paper
leaves open are in :class:`flockrl.config.FlockingConfig` and ``docs/environment.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from flockrl.config import FlockingConfig
from flockrl.envs.formation import diamond_offsets, formation_extent, formation_links

PARTS = ("goal", "comm", "obstacle", "separation")
"""Order of the reward parts in ``info["reward_parts"]``."""
EVENTS = ("collisions", "obstacle_hits", "lost_links", "agents_in_slot")
"""Keys of ``info["events"]``: per-world counts of the step."""


@dataclass
class WorldState:
    """The complete state of a batch of worlds (E = num_envs, N agents, M obstacles).

    positions, velocities: (E, N, 2); obstacles: (E, M, 2) centres;
    goal: (E, 2) the destination (formation centre); step: (E,) long, steps taken this episode.
    Goal slots are ``goal[:, None] + offsets`` and are derived, not stored.
    """

    positions: torch.Tensor
    velocities: torch.Tensor
    obstacles: torch.Tensor
    goal: torch.Tensor
    step: torch.Tensor

    def clone(self) -> WorldState:
        return WorldState(**{f.name: getattr(self, f.name).clone() for f in fields(self)})


class FlockingEnv:
    """Vectorised flocking environment (VMAS style: one call steps every world).

    Args:
        config: the world's constants.
        num_envs: number E of independent worlds.
        device: torch device of every tensor.

    ``reset(seed) -> obs`` and ``step(actions) -> (obs, rewards, terminated, truncated, info)``
    with obs (E, N, obs_dim), actions (E, N, 2), rewards (E, N), terminated/truncated (E,).
    A world whose episode ends is reset inside the same step: ``obs`` is then its new first
    observation and ``info["final_obs"]`` (E, N, obs_dim) holds the last one of the ended episode.
    ``info["reward_parts"]`` (E, N, 4): weighted goal, comm, obstacle, separation terms;
    ``info["events"]``: dict of (E,) long counts this step (entries into critical zones,
    links breaking, agents in their slot); ``info["episode"]``, present only on steps where
    some world's episode ended: per-world totals of that episode (valid where
    ``terminated | truncated``): reward_parts (E, N, 4) summed, collisions, obstacle_hits,
    lost_links (E,) event counts, agents_in_slot (E,) at the last step,
    final_slot_distance (E,) mean over agents, length (E,).
    """

    act_dim = 2

    def __init__(self, config: FlockingConfig | None = None, num_envs: int = 1,
                 device: str | torch.device = "cpu") -> None:
        self.config = config if config is not None else FlockingConfig()
        if not isinstance(self.config, FlockingConfig):
            raise TypeError(f"config must be a FlockingConfig, got {type(self.config).__name__}")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.num_envs = num_envs
        self.device = torch.device(device)
        c = self.config
        self.n_agents, self.n_obstacles = c.n_agents, c.n_obstacles
        self.obs_dim = c.obs_dim
        self.offsets = diamond_offsets(c.n_agents, c.formation_spacing).to(self.device)  # (N, 2)
        self.adjacency = formation_links(self.offsets.cpu(), c.formation_spacing).to(self.device)
        self._triu = torch.triu(torch.ones(c.n_agents, c.n_agents, dtype=torch.bool,
                                           device=self.device), diagonal=1)
        self._half = torch.tensor([c.arena_width / 2, c.arena_height / 2], device=self.device)
        self._wall = self._half - c.agent_radius
        extent = formation_extent(self.offsets.cpu())
        self._goal_box = self._half - (extent + c.agent_radius)  # goal centre lies on this box
        box = self._goal_box.tolist()
        self._min_goal_distance = min(c.min_goal_distance, 0.95 * math.hypot(*box))
        # index of the N-1 others of each agent, in increasing order (fixed observation order)
        self._off_diag = ~torch.eye(c.n_agents, dtype=torch.bool, device=self.device)
        self._others_flat = self._off_diag.flatten().nonzero().squeeze(1)  # (N (N - 1),)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(0)

        high = np.full(self.obs_dim, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.act_dim,), dtype=np.float32)
        self.state = self._new_state(torch.ones(num_envs, dtype=torch.bool, device=self.device))
        self._init_tracking(torch.ones(num_envs, dtype=torch.bool, device=self.device))

    # ------------------------------------------------------------------ episode generation
    def _uniform(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.generator, device=self.device)

    def _sample_goals(self, n: int, k: int = 16) -> torch.Tensor:
        """(n, 2) destinations uniform on the inset boundary, at least min_goal_distance away."""
        bx, by = self._goal_box.tolist()
        perim = 4 * (bx + by)
        s = self._uniform(n, k) * perim
        # walk the rectangle's perimeter: bottom, right, top, left edges
        x = torch.where(s < 2 * bx, s - bx, torch.where(s < 2 * bx + 2 * by, torch.full_like(s, bx),
                        torch.where(s < 4 * bx + 2 * by, bx - (s - 2 * bx - 2 * by), torch.full_like(s, -bx))))
        y = torch.where(s < 2 * bx, torch.full_like(s, -by), torch.where(s < 2 * bx + 2 * by,
                        s - 2 * bx - by, torch.where(s < 4 * bx + 2 * by, torch.full_like(s, by),
                                                     by - (s - 4 * bx - 2 * by))))
        cand = torch.stack([x, y], dim=-1)  # (n, k, 2)
        dist = cand.norm(dim=-1)
        ok = dist >= self._min_goal_distance
        # first acceptable candidate; if none (probability ~1e-4), the farthest one
        score = ok.float() * 2 + dist / (dist.max() + 1e-9) * (~ok).float()
        first = torch.where(ok.any(1), ok.float().argmax(1), score.argmax(1))
        return cand[torch.arange(n, device=self.device), first]

    def _sample_obstacles(self, goal: torch.Tensor, k_near: int = 32, k_band: int = 96,
                          k_spill: int = 128) -> torch.Tensor:
        """(n, M, 2) obstacle centres, placed greedily from one candidate pool per world.

        The pool holds ``k_near`` candidates close to the start->goal segment (the first
        obstacle is taken from these, so the flock meets it), ``k_band`` in the band and
        ``k_spill`` anywhere in the arena, in that order. Each obstacle takes the first unused
        candidate that keeps the slot clearance and the minimum separation: the band fills up
        to its capacity and later obstacles spill over the arena. Where no candidate fits,
        the one that breaks the rules least is taken. The pool's order is random, so "first fit"
        is a uniform draw among the candidates that fit.
        """
        c = self.config
        n, m = goal.shape[0], c.n_obstacles
        if m == 0:
            return torch.zeros(n, 0, 2, device=self.device)
        lim = self._half - c.obstacle_radius
        spill = (self._uniform(n, k_spill, 2) * 2 - 1) * lim
        if c.obstacle_layout == "uniform":
            cand = torch.cat([(self._uniform(n, k_near + k_band, 2) * 2 - 1) * lim, spill], dim=1)
        else:
            length = goal.norm(dim=-1, keepdim=True).clamp_min(1e-6)  # the start is the origin
            u = goal / length  # (n, 2)
            nrm = torch.stack([-u[:, 1], u[:, 0]], dim=-1)
            t = c.obstacle_band_start + (c.obstacle_band_end - c.obstacle_band_start) * self._uniform(
                n, k_near + k_band)
            lat = (self._uniform(n, k_near + k_band) * 2 - 1) * c.obstacle_band
            lat[:, :k_near] *= c.obstacle_near_segment / max(c.obstacle_band, 1e-9)
            band = (t * length)[..., None] * u[:, None] + lat[..., None] * nrm[:, None]
            cand = torch.cat([torch.maximum(torch.minimum(band, lim), -lim), spill], dim=1)
        # planar, contiguous coordinates and squared distances: this loop is the reset's cost
        cx, cy = cand[..., 0].contiguous(), cand[..., 1].contiguous()  # (n, K)
        # squared distance to the nearest start slot (offsets o_i around the origin) and goal
        # slot (g + o_i), over candidates q: min_i |q - o_i|^2
        ox, oy = self.offsets[:, 0], self.offsets[:, 1]  # (N,)

        def nearest_slot_sq(qx: torch.Tensor, qy: torch.Tensor) -> torch.Tensor:
            # (n, N, K) with K innermost: the min over the N slots runs along contiguous
            # rows, about 2.5x faster than a min over a trailing axis of size N
            return ((qx[:, None] - ox[:, None]).square_()
                    + (qy[:, None] - oy[:, None]).square_()).amin(1)

        clear_sq = torch.minimum(nearest_slot_sq(cx, cy),
                                 nearest_slot_sq(cx - goal[:, 0:1], cy - goal[:, 1:2]))
        # violations in squared units: only their sign and order matter
        base = (c.obstacle_slot_clearance ** 2 - clear_sq).clamp_min_(0)
        big = 1e6
        base_near = base.clone()
        base_near[:, k_near:] = big
        nearest_sq = torch.full_like(base, float("inf"))  # to the closest placed obstacle
        rows = torch.arange(n, device=self.device)
        k_all = cand.shape[1]
        order = torch.arange(k_all, device=self.device, dtype=base.dtype).expand(n, -1)
        sep_sq = c.obstacle_min_separation ** 2
        placed = torch.empty(n, m, 2, device=self.device)
        for j in range(m):  # M greedy rounds, vectorised over worlds and candidates
            deficit = (base_near if j == 0 else base) + (sep_sq - nearest_sq).clamp_min_(0)
            # the first candidate that fits, else the least violating one, in one argmin
            pick = torch.where(deficit <= 0, order, k_all + deficit).argmin(1)
            px, py = cx[rows, pick], cy[rows, pick]  # (n,)
            placed[:, j, 0], placed[:, j, 1] = px, py
            base[rows, pick] = big  # used
            torch.minimum(nearest_sq, (cx - px[:, None]).square_() + (cy - py[:, None]).square_(),
                          out=nearest_sq)
        return placed

    def _new_state(self, mask: torch.Tensor) -> WorldState:
        n = int(mask.sum())
        goal = self._sample_goals(n)
        return WorldState(
            positions=self.offsets.expand(n, -1, -1).clone(),
            velocities=torch.zeros(n, self.n_agents, 2, device=self.device),
            obstacles=self._sample_obstacles(goal),
            goal=goal,
            step=torch.zeros(n, dtype=torch.long, device=self.device),
        )

    def _init_tracking(self, mask: torch.Tensor) -> None:
        """(Re)start the zone flags and episode totals of the worlds in ``mask``."""
        e, n, m = self.num_envs, self.n_agents, self.n_obstacles
        if not hasattr(self, "_ep_parts"):
            self._ep_parts = torch.zeros(e, n, 4, device=self.device)
            self._ep_events = torch.zeros(e, 3, dtype=torch.long, device=self.device)
            self._in_sep = torch.zeros(e, n, n, dtype=torch.bool, device=self.device)
            self._in_obs = torch.zeros(e, n, m, dtype=torch.bool, device=self.device)
            self._broken = torch.zeros(e, n, n, dtype=torch.bool, device=self.device)
        geo = self._geometry(self.state)
        self._ep_parts[mask] = 0
        self._ep_events[mask] = 0
        self._in_sep[mask] = geo["in_sep"][mask]
        self._in_obs[mask] = geo["in_obs"][mask]
        self._broken[mask] = geo["broken"][mask]

    # ------------------------------------------------------------------ public API
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start a new episode in every world; returns obs (E, N, obs_dim)."""
        if seed is not None:
            self.generator.manual_seed(int(seed))
        everyone = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self.state = self._new_state(everyone)
        self._init_tracking(everyone)
        return self._observe(self.state)

    def set_state(self, state: WorldState) -> torch.Tensor:
        """Place every world exactly (for tests and users); returns the observation."""
        e, n, m = self.num_envs, self.n_agents, self.n_obstacles
        want = {"positions": (e, n, 2), "velocities": (e, n, 2), "obstacles": (e, m, 2),
                "goal": (e, 2), "step": (e,)}
        new = {}
        for name, shape in want.items():
            t = torch.as_tensor(getattr(state, name), device=self.device)
            if tuple(t.shape) != shape:
                raise ValueError(f"set_state: {name} must have shape {shape}, got {tuple(t.shape)}")
            new[name] = t.long() if name == "step" else t.float()
        self.state = WorldState(**new).clone()
        self._init_tracking(torch.ones(e, dtype=torch.bool, device=self.device))
        return self._observe(self.state)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Everything needed to continue exactly where the worlds are (tensors only)."""
        out = {f"state.{f.name}": getattr(self.state, f.name).clone() for f in fields(WorldState)}
        out.update(ep_parts=self._ep_parts.clone(), ep_events=self._ep_events.clone(),
                   in_sep=self._in_sep.clone(), in_obs=self._in_obs.clone(),
                   broken=self._broken.clone(), generator=self.generator.get_state())
        return out

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> None:
        """Restore a :meth:`state_dict` of an env with the same config and num_envs."""
        if tuple(d["ep_parts"].shape) != tuple(self._ep_parts.shape):
            raise ValueError(f"env state is for shape {tuple(d['ep_parts'].shape)} "
                             f"(num_envs, n_agents, 4), this env has {tuple(self._ep_parts.shape)}")
        self.state = WorldState(**{f.name: d[f"state.{f.name}"].to(self.device).clone()
                                   for f in fields(WorldState)})
        for name in ("ep_parts", "ep_events", "in_sep", "in_obs", "broken"):
            setattr(self, f"_{name}", d[name].to(self.device).clone())
        self.generator.set_state(d["generator"])

    @property
    def goal_slots(self) -> torch.Tensor:
        """(E, N, 2) each agent's target position."""
        return self.state.goal[:, None] + self.offsets

    def _check_actions(self, actions: Any) -> torch.Tensor:
        a = torch.as_tensor(actions, device=self.device)
        want = (self.num_envs, self.n_agents, self.act_dim)
        if tuple(a.shape) != want:
            raise ValueError(f"actions must have shape (num_envs, n_agents, 2) = {want}, "
                             f"got {tuple(a.shape)}")
        if not torch.is_floating_point(a):
            a = a.float()
        if not bool(torch.isfinite(a).all()):
            raise ValueError("actions contain NaN or inf")
        return a.float().clamp(-1.0, 1.0)

    def step(self, actions: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """Advance every world one step. See the class docstring for shapes."""
        c = self.config
        a = self._check_actions(actions)
        s = self.state
        vel = s.velocities * (1.0 - c.damping) + (c.force_scale * c.dt) * a
        speed = vel.norm(dim=-1, keepdim=True)
        vel = vel * (c.max_speed / speed.clamp_min(c.max_speed))
        pos = s.positions + vel * c.dt
        clamped = pos.clamp(-self._wall, self._wall)
        vel = torch.where(clamped != pos, torch.zeros_like(vel), vel)  # a wall stops the normal motion
        s.positions, s.velocities, s.step = clamped, vel, s.step + 1

        geo = self._geometry(s)
        parts = self._reward_parts(geo)  # (E, N, 4), weighted
        rewards = parts.sum(-1)
        events = {
            "collisions": (geo["in_sep"] & ~self._in_sep & self._triu).sum((1, 2)),
            "obstacle_hits": (geo["in_obs"] & ~self._in_obs).sum((1, 2)),
            "lost_links": (geo["broken"] & ~self._broken & self._triu).sum((1, 2)),
            "agents_in_slot": geo["in_slot"].sum(1),
        }
        self._in_sep, self._in_obs, self._broken = geo["in_sep"], geo["in_obs"], geo["broken"]
        self._ep_parts += parts
        self._ep_events += torch.stack([events["collisions"], events["obstacle_hits"],
                                        events["lost_links"]], dim=1)

        all_in = geo["in_slot"].all(1)
        terminated = all_in if c.terminate_on_success else torch.zeros_like(all_in)
        truncated = (s.step >= c.max_steps) & ~terminated
        obs = self._observe(s, geo, order=self._nearest_first(geo["d_obs"]))
        info: dict[str, Any] = {"reward_parts": parts, "events": events, "final_obs": obs}
        done = terminated | truncated
        if bool(done.any()):
            # totals of the finished episodes, read before their worlds are reset
            info["episode"] = {
                "reward_parts": self._ep_parts.clone(),
                "collisions": self._ep_events[:, 0].clone(),
                "obstacle_hits": self._ep_events[:, 1].clone(),
                "lost_links": self._ep_events[:, 2].clone(),
                "agents_in_slot": events["agents_in_slot"],
                "final_slot_distance": geo["slot_dist"].mean(1),
                "length": s.step.clone(),
            }
            obs = self._reset_done(done, obs)
        return obs, rewards, terminated, truncated, info

    def _reset_done(self, done: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        fresh = self._new_state(done)
        for f in fields(WorldState):
            getattr(self.state, f.name)[done] = getattr(fresh, f.name)
        self._init_tracking(done)
        obs = obs.clone()
        obs[done] = self._observe(fresh)
        return obs

    # ------------------------------------------------------------------ geometry, reward, obs
    def _geometry(self, s: WorldState) -> dict[str, torch.Tensor]:
        """Distances and zone flags of a state. Coordinates are split into x and y planes
        (E, N, ...) because reductions over a trailing size-2 axis are slow on CPU."""
        c = self.config
        px, py = s.positions.unbind(-1)  # (E, N)
        gx = s.goal[:, 0:1] + self.offsets[:, 0]
        gy = s.goal[:, 1:2] + self.offsets[:, 1]
        sx, sy = gx - px, gy - py  # to own slot, (E, N)
        slot_dist = torch.hypot(sx, sy)
        ax = px[:, None, :] - px[:, :, None]  # (E, N, N): [e, i, j] = x_j - x_i
        ay = py[:, None, :] - py[:, :, None]
        d_agents = torch.hypot(ax, ay)
        ox, oy = s.obstacles.unbind(-1)  # (E, M)
        bx = ox[:, None, :] - px[:, :, None]  # (E, N, M)
        by = oy[:, None, :] - py[:, :, None]
        d_obs = torch.hypot(bx, by)
        return {
            "sx": sx, "sy": sy, "slot_dist": slot_dist, "ax": ax, "ay": ay, "d_agents": d_agents,
            "bx": bx, "by": by, "d_obs": d_obs,
            "in_slot": slot_dist <= c.goal_radius,
            "in_sep": (d_agents < c.separation_zone) & self._off_diag,
            "in_obs": d_obs < c.obstacle_zone,
            "broken": (d_agents > c.comm_range) & self.adjacency,
        }

    def _reward_parts(self, g: dict[str, torch.Tensor]) -> torch.Tensor:
        """(E, N, 4) weighted reward terms: goal, comm, obstacle, separation."""
        c = self.config
        r_goal = torch.where(g["in_slot"], torch.full_like(g["slot_dist"], c.r_goal), -g["slot_dist"])
        if c.penalty == "constant":
            p = -c.penalty_value
            r_comm = p * g["broken"].sum(-1)
            r_obs = p * g["in_obs"].sum(-1)
            r_sep = p * g["in_sep"].sum(-1)
        else:
            r_comm = -((g["d_agents"] - c.comm_range) * g["broken"]).sum(-1)
            r_obs = -((c.obstacle_zone - g["d_obs"]) * g["in_obs"]).sum(-1)
            r_sep = -((c.separation_zone - g["d_agents"]) * g["in_sep"]).sum(-1)
        w = (c.w_goal, c.w_comm, c.w_obstacle, c.w_separation)
        return torch.stack([w[0] * r_goal, w[1] * r_comm, w[2] * r_obs, w[3] * r_sep], dim=-1)

    def _nearest_first(self, d_obs: torch.Tensor) -> torch.Tensor:
        """Obstacle order (E, N, M), nearest first, re-sorting only the rows that changed.

        Obstacles are static and agents move at most max_speed * dt per step, so from one step
        to the next most rows keep their order: the last order is checked, and only rows that
        are no longer sorted are sorted again (argsort of small rows dominates the step).
        """
        order = getattr(self, "_order", None)
        if order is None or order.shape != d_obs.shape:
            order = d_obs.argsort(dim=-1)
        else:
            d = d_obs.gather(-1, order)
            stale = (d[..., 1:] < d[..., :-1]).any(-1).flatten().nonzero().squeeze(1)
            if stale.numel():
                flat = order.view(-1, order.shape[-1])
                flat.index_copy_(0, stale, d_obs.view(-1, order.shape[-1]).index_select(0, stale).argsort(-1))
        self._order = order
        return order

    def _observe(self, s: WorldState, g: dict[str, torch.Tensor] | None = None,
                 order: torch.Tensor | None = None) -> torch.Tensor:
        """(E, N, obs_dim): own velocity, own position, vector to own slot, vectors to the
        other agents (increasing index), vectors to the obstacles (nearest first)."""
        if g is None:
            g = self._geometry(s)
        e, n, m = s.positions.shape[0], self.n_agents, self.n_obstacles
        # off-diagonal entries of the row-major (N, N) grid are exactly "the others, in order"
        ox = g["ax"].reshape(e, n * n).index_select(1, self._others_flat).view(e, n, n - 1)
        oy = g["ay"].reshape(e, n * n).index_select(1, self._others_flat).view(e, n, n - 1)
        parts = [s.velocities, s.positions, torch.stack([g["sx"], g["sy"]], -1),
                 torch.stack([ox, oy], -1).view(e, n, 2 * (n - 1))]
        if m:
            if order is None:
                order = g["d_obs"].argsort(dim=-1)
            near = torch.stack([g["bx"].gather(2, order), g["by"].gather(2, order)], -1)
            parts.append(near.view(e, n, 2 * m))
        return torch.cat(parts, dim=-1)
