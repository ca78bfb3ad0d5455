"""Batched UAV flocking world: ``num_envs`` independent worlds stepped by one call.

The public tensors are shaped (num_envs, n_agents, ...) on one device; there is no Python
loop over agents or worlds on the step path. Internally a step works worlds-last: every
tensor has the world axis E innermost, after only the (x, y) pair of a 2-d vector:
(N, E, 2), (N, M, E), ..., so that every elementwise op and reduction runs over long
contiguous rows (broadcasts over a short trailing axis of size N or M are several times
slower on CPU). A vector's (x, y) pair is moved as one 8-byte unit (an int64 view) where
vectors are only placed, not computed: sorting the obstacles into the observation and its
final transpose to (E, N, obs_dim). The constants and every decision the paper
leaves open are in :class:`flockrl.config.FlockingConfig` and ``docs/environment.md``.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import types
from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np
import torch
from gymnasium import spaces

from flockrl.config import FlockingConfig
from flockrl.devices import check_device
from flockrl.envs.episodes import (
    draw_words,
    episode_bits,
    goal_floats,
    goals_from_unit,
    segment,
    split_draws,
    unit_floats,
)
from flockrl.envs.formation import diamond_offsets, formation_extent, formation_links
from flockrl.envs.fused import IN_ZONE, NOT_ELIGIBLE, FusedStep, even_parallel_loops
from flockrl.rng import restore_generator

PARTS = ("goal", "comm", "obstacle", "separation")
"""Order of the reward parts in ``info["reward_parts"]``."""
EVENTS = ("collisions", "obstacle_hits", "lost_links", "agents_in_slot")
"""Keys of ``info["events"]``: per-world counts of the step."""
K_NEAR, K_BAND, K_SPILL = 32, 96, 128
"""Obstacle candidates per world: near the start->goal segment, in the band, over the arena."""
FALLBACK_CHUNK = 128
"""Worlds per call of the compiled placement with the least-violating fallback."""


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


class Frame(NamedTuple):
    """Geometry of a batch of E worlds, worlds-last (E is the innermost axis, after only
    the (x, y) pair of a vector).

    pos, vel, slot: (N, E, 2) positions, velocities and vectors to the own goal slot;
    slot_dist: (N, E); rel_agents: (N, N, E, 2), ``[i, j] = p_j - p_i``; d2_agents
    (N, N, E) squared distances; rel_obs: (N, M, E, 2), ``[i, m] = o_m - p_i``;
    d2_obs: (N, M, E).
    Zone flags are float 0/1 (float comparisons and sums are several times faster than bool
    ones on CPU): in_sep (N, N, E) zero on the diagonal, in_obs (N, M, E), broken (N, N, E)
    only on formation links; in_slot (N, E) is bool.
    """

    pos: torch.Tensor
    vel: torch.Tensor
    slot: torch.Tensor
    slot_dist: torch.Tensor
    rel_agents: torch.Tensor
    d2_agents: torch.Tensor
    rel_obs: torch.Tensor
    d2_obs: torch.Tensor
    in_slot: torch.Tensor
    in_sep: torch.Tensor
    in_obs: torch.Tensor
    broken: torch.Tensor


def worlds_last(x: torch.Tensor) -> torch.Tensor:
    """(E, K, 2) -> (K, E, 2) contiguous; its own inverse."""
    return x.transpose(0, 1).contiguous()


worlds_first = worlds_last


def _compiled_call(fn: Any, *args: Any) -> Any:
    """``fn(*args)`` for a ``torch.compile``d function. Its first call compiles it, inside
    :func:`~flockrl.envs.fused.even_parallel_loops`; a failed compilation is re-raised as a
    RuntimeError that says how to do without it. Later calls go straight to ``fn``."""
    if getattr(fn, "_flockrl_compiled", False):
        return fn(*args)
    from torch._dynamo.exc import BackendCompilerFailed
    from torch._inductor.exc import InductorError

    try:
        with even_parallel_loops():
            out = fn(*args)
    except (BackendCompilerFailed, InductorError) as e:
        raise RuntimeError(f"FlockingEnv(compile=True): torch.compile failed ({type(e).__name__}); "
                           "on CPU it needs a C++ compiler. Use compile=False for the eager "
                           "step.") from e
    fn._flockrl_compiled = True
    return out


def _planar(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(E, K, 2) -> two contiguous (K, E) coordinate arrays."""
    return x[..., 0].t().contiguous(), x[..., 1].t().contiguous()


def _sq_norm(v: torch.Tensor) -> torch.Tensor:
    """(..., 2) -> (...): x^2 + y^2."""
    return v[..., 0].square().add_(v[..., 1].square())


def _pairs(x: torch.Tensor) -> torch.Tensor:
    """(..., 2) float32 -> (...) int64: each (x, y) pair as one 8-byte unit (a bit view)."""
    return x.view(torch.int64).squeeze(-1)


def _flag(cond_fn: Any, x: torch.Tensor, threshold: float) -> torch.Tensor:
    """Float 0/1 ``cond_fn(x, threshold)`` (a float output is ~4x faster than a bool one)."""
    return cond_fn(x, threshold, out=torch.empty_like(x))


class FlockingEnv:
    """Vectorised flocking environment (VMAS style: one call steps every world).

    Args:
        config: the world's constants.
        num_envs: number E of independent worlds.
        device: torch device of every tensor.
        compile: step with the compiled kernels of :mod:`flockrl.envs.fused` (see below).

    ``reset(seed) -> obs`` and ``step(actions) -> (obs, rewards, terminated, truncated, info)``
    with obs (E, N, obs_dim), actions (E, N, 2), rewards (E, N), terminated/truncated (E,).
    A world whose episode ends is reset inside the same step: ``obs`` is then its new first
    observation and ``info["final_obs"]`` (E, N, obs_dim) holds the last one of the ended episode.
    With ``compile=True`` the step runs as one ``torch.compile``d kernel and whole-batch
    resets draw goals and obstacles with others (:mod:`flockrl.envs.fused`; a C++ compiler
    is needed on CPU, and the first step and reset compile for some seconds): the same
    results up to float32 rounding (goals and obstacles bit for bit), about 2x the eager
    speed from 64 worlds up on the 2-core development CPU (10.7 M agent-steps/s at 4096).
    ``info["reward_parts"]`` (E, N, 4): weighted goal, comm, obstacle, separation terms;
    ``info["events"]``: dict of (E,) long counts this step (entries into critical zones,
    links breaking, agents in their slot); ``info["episode"]``, present only on steps where
    some world's episode ended: per-world totals of that episode (valid where
    ``terminated | truncated``): reward_parts (E, N, 4) summed, collisions, obstacle_hits,
    lost_links (E,) event counts, agents_in_slot (E,) at the last step,
    final_slot_distance (E,) mean over agents, length (E,).

    Another reward: subclass and override :meth:`reward_parts`, then train with
    ``TrainConfig.env = 'module:Class'`` (``flockrl train --env mypkg.envs:MyFlocking``);
    ``evaluate``, ``report``, ``render`` and the bias measurement build the run's class.
    """

    act_dim = 2

    def __init__(self, config: FlockingConfig | None = None, num_envs: int = 1,
                 device: str | torch.device = "cpu", compile: bool = False) -> None:
        self.config = config if config is not None else FlockingConfig()
        if not isinstance(self.config, FlockingConfig):
            raise TypeError(f"config must be a FlockingConfig, got {type(self.config).__name__}")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.num_envs = num_envs
        self.device = check_device(device, "FlockingEnv device")
        c = self.config
        n = c.n_agents
        self.n_agents, self.n_obstacles = n, c.n_obstacles
        self.obs_dim = c.obs_dim
        self.offsets = diamond_offsets(n, c.formation_spacing).to(self.device)  # (N, 2)
        self.adjacency = formation_links(self.offsets.cpu(), c.formation_spacing).to(self.device)
        self._half = torch.tensor([c.arena_width / 2, c.arena_height / 2], device=self.device)
        self._wall = self._half - c.agent_radius
        extent = formation_extent(self.offsets.cpu())
        self._goal_box = self._half - (extent + c.agent_radius)  # goal centre lies on this box
        box = self._goal_box.tolist()
        self._goal_box_xy = (box[0], box[1])
        self._min_goal_distance = min(c.min_goal_distance, 0.95 * math.hypot(*box))
        self._draw_words = draw_words(c.n_obstacles, K_NEAR + K_BAND, K_SPILL)
        # worlds-last constants: (N, 1, 2) offsets, (N, N, 1) float masks
        self._offsets_wl = self.offsets[:, None].contiguous()
        eye = torch.eye(n, dtype=torch.bool, device=self.device)
        self._off_diag_wl = (~eye).float()[:, :, None]
        self._adjacency_wl = self.adjacency.float()[:, :, None]
        self._triu_wl = torch.ones(n, n, device=self.device).triu_(1)[:, :, None]
        # the N-1 others of each agent, in increasing order (fixed observation order): the
        # off-diagonal entries of the row-major (N, N) grid
        self._others_flat = (~eye).flatten().nonzero().squeeze(1)  # (N (N - 1),)
        self._wl_cache: dict[str, tuple[torch.Tensor, int, Any]] = {}
        # Episodes are drawn on the CPU on every device, so a seed gives the same goals and
        # obstacles on a GPU as here (held-out evaluation episodes included); the words of a
        # reset are then copied to the device (a few hundred bytes per world).
        self.generator = torch.Generator()
        self.generator.manual_seed(0)

        high = np.full(self.obs_dim, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.act_dim,), dtype=np.float32)
        if not isinstance(compile, bool):
            raise TypeError(f"compile must be a bool, got {compile!r}")
        if compile and type(self).reward_parts is not FlockingEnv.reward_parts:
            raise ValueError(f"{type(self).__name__} overrides reward_parts, which the compiled "
                             "step does not call (it has its own copy of the paper's reward); "
                             "use compile=False")
        self._fused: Any = None
        self._fused_goals: Any = None
        self._fused_place: Any = None
        self._fused_place_fallback: Any = None
        self._fallback_chunk = min(FALLBACK_CHUNK, num_envs)
        with self._memory_named():
            self.state = self._new_state(num_envs)
            self._start_tracking()
        if compile:
            from flockrl.envs.fused import make_fused_goals, make_fused_placement, make_fused_step

            def build(fn: Any) -> Any:
                # a copy with its own code object: dynamo keeps the compiled versions of a
                # function per code object, at most 8, and fails beyond that with
                # fullgraph=True; every env's kernels would share one list otherwise
                own = types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__,
                                         fn.__defaults__, fn.__closure__)
                return torch.compile(own, dynamic=False, fullgraph=True)

            pools = {"k_near": K_NEAR, "k_pool": K_NEAR + K_BAND, "k_spill": K_SPILL}
            self._fused = build(make_fused_step(self))
            self._fused_goals = build(make_fused_goals(self))
            self._fused_place = build(make_fused_placement(self, **pools, fallback=False))
            self._fused_place_fallback = build(make_fused_placement(self, **pools, fallback=True))

    # ------------------------------------------------------------------ episode generation
    def _new_state(self, n: int) -> WorldState:
        """A fresh episode for n worlds (start formation at the centre, new goal, obstacles),
        from one draw of random words (:mod:`flockrl.envs.episodes`)."""
        bits = episode_bits(n, self._draw_words, self.generator, self.device)
        if self._fused is not None and n == self.num_envs:  # whole-batch resets
            goal, obstacles = self._fused_new_episodes(bits)
        else:
            goal, obstacles = self._episodes(bits)
        return WorldState(
            positions=self.offsets.expand(n, -1, -1).clone(),
            velocities=torch.zeros(n, self.n_agents, 2, device=self.device),
            obstacles=obstacles,
            goal=goal,
            step=torch.zeros(n, dtype=torch.long, device=self.device),
        )

    def _episodes(self, bits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Goals (n, 2) and obstacles (n, M, 2) of fresh episodes from their words (n, w).

        Each world has one candidate pool: ``K_NEAR`` candidates close to the start->goal
        segment (the first obstacle is taken from these, so the flock meets it), ``K_BAND``
        in the band and ``K_SPILL`` anywhere in the arena, in that order. Each obstacle takes
        the first unused candidate that keeps the slot clearance and the minimum separation:
        the band fills up to its capacity and later obstacles spill over the arena. Where no
        candidate fits, the one that breaks the rules least is taken (:meth:`_least_violating`).
        The pool's order is random within each part, so "first fit" is a uniform draw among
        the candidates that fit in the first part that has one (the near-segment candidates
        come first).
        """
        c = self.config
        goal = goals_from_unit(goal_floats(bits), self._goal_box_xy, self._min_goal_distance)
        if c.n_obstacles == 0:
            return goal, torch.zeros(goal.shape[0], 0, 2, device=self.device)
        spill, pool = split_draws(unit_floats(bits), K_NEAR + K_BAND, K_SPILL,
                                  c.obstacle_layout == "uniform")
        return goal, self._place_obstacles(self._candidates(spill, pool, goal, K_NEAR), goal, K_NEAR)

    def _fused_new_episodes(self, bits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_episodes` for the whole batch with the compiled kernels: the goals, then
        the placement without the least-violating fallback for every world, then the one with
        it, in chunks of a fixed size (one compiled shape), for the worlds that needed it."""
        goal = _compiled_call(self._fused_goals, bits)
        if self.n_obstacles == 0:
            return goal, torch.zeros(goal.shape[0], 0, 2, device=self.device)
        length, direction = segment(goal)  # eager: its sqrt is exactly rounded
        obstacles, stuck = _compiled_call(self._fused_place, bits, goal, length, direction)
        redo = stuck.nonzero().squeeze(1)
        chunk = self._fallback_chunk
        for part in redo.split(chunk) if redo.numel() else ():
            rows = torch.cat([part, part[:1].expand(chunk - part.numel())])  # padded with a repeat
            fixed, _ = _compiled_call(self._fused_place_fallback, bits[rows], goal[rows], length[rows],
                                      direction[rows])
            obstacles[part] = fixed[:part.numel()]
        return goal, obstacles

    def _candidates(self, spill: torch.Tensor, pool: tuple[torch.Tensor, ...], goal: torch.Tensor,
                    k_near: int) -> torch.Tensor:
        """(n, K, 2) candidate pool for goals (n, 2) from the uniform draws of
        :func:`~flockrl.envs.episodes.split_draws`: the main pool, then the spill."""
        c = self.config
        lim = self._half - c.obstacle_radius
        spill = (spill * 2 - 1) * lim
        if c.obstacle_layout == "uniform":
            return torch.cat([(pool[0] * 2 - 1) * lim, spill], dim=1)
        length, u = segment(goal)
        nrm = torch.stack([-u[:, 1], u[:, 0]], dim=-1)
        t = c.obstacle_band_start + (c.obstacle_band_end - c.obstacle_band_start) * pool[0]
        lat = (pool[1] * 2 - 1) * c.obstacle_band
        lat[:, :k_near] *= c.obstacle_near_segment / max(c.obstacle_band, 1e-9)
        band = (t * length)[..., None] * u[:, None] + lat[..., None] * nrm[:, None]
        return torch.cat([torch.maximum(torch.minimum(band, lim), -lim), spill], dim=1)

    def _place_obstacles(self, cand: torch.Tensor, goal: torch.Tensor, k_near: int) -> torch.Tensor:
        """(n, M, 2) obstacles chosen greedily from candidates (n, K, 2) for goals (n, 2):
        each takes the first unused candidate that keeps ``obstacle_slot_clearance`` from
        every start and goal slot and ``obstacle_min_separation`` from the obstacles placed
        before it (the first one only among the first ``k_near``); where none does, the one
        with the smallest total violation (squared units), the first on ties."""
        c = self.config
        n, m = goal.shape[0], c.n_obstacles
        # planar, contiguous (n, K) coordinates and squared distances
        cx, cy = cand[..., 0].contiguous(), cand[..., 1].contiguous()
        ox, oy = self.offsets[:, 0], self.offsets[:, 1]  # (N,)

        def nearest_slot_sq(qx: torch.Tensor, qy: torch.Tensor) -> torch.Tensor:
            """(n, K) squared distance to the nearest slot o_i: min_i |q - o_i|^2, reduced
            over an (n, N, K) tensor with candidates innermost."""
            return ((qx[:, None] - ox[:, None]).square_()
                    + (qy[:, None] - oy[:, None]).square_()).amin(1)

        # clearance from the start slots (around the origin) and the goal slots (g + o_i)
        clear_sq = torch.minimum(nearest_slot_sq(cx, cy),
                                 nearest_slot_sq(cx - goal[:, 0:1], cy - goal[:, 1:2]))
        # violations in squared units: only their sign and order matter
        base = (c.obstacle_slot_clearance ** 2 - clear_sq).clamp_min_(0)
        k_all = cand.shape[1]
        sep_sq = c.obstacle_min_separation ** 2
        # A candidate fits when it keeps the clearance and is at least the minimum separation
        # from every placed obstacle. key = index + k_all * (number of broken rules), so its
        # minimum over the pool (amin, ~30x faster than argmin) is the first candidate that
        # fits, and key >= k_all says that none does.
        index = torch.arange(k_all, device=self.device, dtype=base.dtype)
        key = torch.add(index, (base > 0).float(), alpha=k_all)
        rows = torch.arange(n, device=self.device)
        placed = torch.empty(n, m, 2, device=self.device)
        for j in range(m):  # M greedy rounds, vectorised over worlds and candidates
            if j == 0:  # the first obstacle comes from the candidates near the segment
                best = key[:, :k_near].amin(1)
            else:
                best = key.amin(1)
            pick = best.long()
            none_fit = (best >= k_all).nonzero().squeeze(1)
            if none_fit.numel():
                pick[none_fit] = self._least_violating(cx[none_fit], cy[none_fit], base[none_fit],
                                                       placed[none_fit, :j], k_near if j == 0 else k_all)
            px, py = cx[rows, pick], cy[rows, pick]  # (n,)
            placed[:, j, 0], placed[:, j, 1] = px, py
            key[rows, pick] += k_all  # used
            if j + 1 < m:
                d2 = (cx - px[:, None]).square_() + (cy - py[:, None]).square_()
                key.add_(torch.lt(d2, sep_sq, out=d2), alpha=k_all)
        return placed

    def _least_violating(self, cx: torch.Tensor, cy: torch.Tensor, base: torch.Tensor,
                         placed: torch.Tensor, k_pool: int) -> torch.Tensor:
        """(w,) index of the candidate that breaks the rules least, for the w worlds where
        none fits: the smallest clearance deficit plus separation deficit (squared units),
        the first on ties; used candidates (already placed, hence at distance 0) never win.

        A candidate with a start or goal slot inside its ``obstacle_zone`` would start an
        agent inside the zone (penalised, but never counted as a hit) or rule out a clean
        success, so it comes last (``IN_ZONE`` added); for the first obstacle, a candidate
        beyond the first ``k_pool`` (those near the path) comes before such a one. At nine
        agents the near candidates rarely keep the clearance, and before this rule the first
        obstacle covered a slot in about one world in ten.

        cx, cy, base: (w, K); placed: (w, j, 2) obstacles placed so far.
        """
        c = self.config
        deficit = base.clone()
        if placed.shape[1]:
            near_sq = ((cx[:, None] - placed[..., 0:1]).square_()
                       + (cy[:, None] - placed[..., 1:2]).square_()).amin(1)  # (w, K)
            deficit += (c.obstacle_min_separation ** 2 - near_sq).clamp_min_(0)
        deficit += IN_ZONE * (base > c.obstacle_slot_clearance ** 2 - c.obstacle_zone ** 2).float()
        deficit[:, k_pool:] += IN_ZONE / 2
        if placed.shape[1]:
            deficit[near_sq == 0] = NOT_ELIGIBLE  # a placed obstacle's own candidate
        return (deficit + base.shape[1]).argmin(1)  # the pool size added, as ties round

    def _start_tracking(self) -> Frame:
        """Start the zone flags and episode totals of every world from the current state;
        returns the state's frame."""
        e, n = self.num_envs, self.n_agents
        frame = self._frame(self.state)
        self._ep_parts = torch.zeros(4, n, e, device=self.device)  # worlds-last episode sums
        self._ep_events = torch.zeros(3, e, dtype=torch.long, device=self.device)
        self._in_sep, self._in_obs, self._broken = frame.in_sep, frame.in_obs, frame.broken
        return frame

    def _begin_episodes(self) -> torch.Tensor:
        """Start the tracking of fresh episodes in every world (:meth:`_start_tracking`);
        returns their first observation (E, N, obs_dim).

        Compiled, this is one call of the step kernel with zero actions: from rest at the
        start slots (inside the walls) nothing moves, so its zone flags and observation are
        those of the state itself.
        """
        if self._fused is None:
            return self._observe(self._start_tracking())
        s, e, n = self.state, self.num_envs, self.n_agents
        # actions and velocities, per coordinate: separate tensors (inputs that alias each
        # other would compile a second version of the kernel)
        ax, ay, vx, vy = (torch.zeros(n, e, device=self.device) for _ in range(4))
        px, py = _planar(s.positions)
        out = self._run_fused(ax, ay, vx, vy, px, py)
        self._wl_cache["positions_planar"] = (s.positions, s.positions._version, (px, py))
        self._wl_cache["velocities_planar"] = (s.velocities, s.velocities._version, (vx, vy))
        self._in_sep, self._in_obs, self._broken = out.in_sep, out.in_obs, out.broken
        self._ep_parts = torch.zeros(4, n, e, device=self.device)
        self._ep_events = torch.zeros(3, e, dtype=torch.long, device=self.device)
        return out.obs

    # ------------------------------------------------------------------ public API
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start a new episode in every world; returns obs (E, N, obs_dim)."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed < 2**64:
                raise ValueError(f"seed must be an int in [0, 2**64), got {seed!r}")
            self.generator.manual_seed(int(seed))
        with self._memory_named():
            self.state = self._new_state(self.num_envs)
            return self._begin_episodes()

    @contextlib.contextmanager
    def _memory_named(self) -> Iterator[None]:
        """torch's allocation failure (or CUDA's OutOfMemoryError) as a MemoryError naming
        ``num_envs``, the number a user picked."""
        try:
            yield
        except RuntimeError as exc:
            if not isinstance(exc, torch.OutOfMemoryError) and "allocate" not in str(exc):
                raise
            raise MemoryError(f"FlockingEnv: {self.num_envs} worlds do not fit in memory on "
                              f"{self.device}: use fewer num_envs") from None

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
        return self._observe(self._start_tracking())

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Everything needed to continue exactly where the worlds are (tensors only).

        The zone flags and totals are stored worlds-first, (E, ...), whatever the internal
        layout, so checkpoints stay readable across versions.
        """
        out = {f"state.{f.name}": getattr(self.state, f.name).clone() for f in fields(WorldState)}
        out.update(ep_parts=self._ep_parts.permute(2, 1, 0).contiguous(),
                   ep_events=self._ep_events.t().contiguous(),
                   in_sep=self._in_sep.permute(2, 0, 1).bool(),
                   in_obs=self._in_obs.permute(2, 0, 1).bool(),
                   broken=self._broken.permute(2, 0, 1).bool(),
                   generator=self.generator.get_state())
        return out

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> bool:
        """Restore a :meth:`state_dict` of an env with the same config and num_envs, saved on
        any device.

        Returns:
            whether the episode generator continues its saved stream exactly (False for a
            state saved on another kind of device, see :func:`flockrl.rng.restore_generator`).
        """
        want = (self.num_envs, self.n_agents, 4)
        if tuple(d["ep_parts"].shape) != want:
            raise ValueError(f"env state is for shape {tuple(d['ep_parts'].shape)} "
                             f"(num_envs, n_agents, 4), this env has {want}")
        self.state = WorldState(**{f.name: d[f"state.{f.name}"].to(self.device).clone()
                                   for f in fields(WorldState)})
        self._ep_parts = d["ep_parts"].to(self.device).float().permute(2, 1, 0).contiguous()
        self._ep_events = d["ep_events"].to(self.device).long().t().contiguous()
        for name in ("in_sep", "in_obs", "broken"):
            setattr(self, f"_{name}", d[name].to(self.device).float().permute(1, 2, 0).contiguous())
        return restore_generator(self.generator, d["generator"], "env.generator")

    @property
    def compiled(self) -> bool:
        """Whether steps and whole-batch resets run the compiled kernels (``compile=True``)."""
        return self._fused is not None

    @property
    def goal_slots(self) -> torch.Tensor:
        """(E, N, 2) each agent's target position."""
        return self.state.goal[:, None] + self.offsets

    def _as_actions(self, actions: Any) -> torch.Tensor:
        """Float32 actions (E, N, 2) of the right shape, not yet checked for finiteness."""
        a = torch.as_tensor(actions, device=self.device)
        want = (self.num_envs, self.n_agents, self.act_dim)
        if tuple(a.shape) != want:
            raise ValueError(f"actions must have shape (num_envs, n_agents, 2) = {want}, "
                             f"got {tuple(a.shape)}")
        if a.dtype == torch.bool or a.is_complex():
            raise ValueError(f"actions must be real numbers, got dtype {a.dtype}")
        return a.float()

    def _check_actions(self, actions: Any) -> torch.Tensor:
        """Validated float32 actions (E, N, 2), not yet clipped."""
        a = self._as_actions(actions)
        if not bool(torch.isfinite(a).all()):
            raise ValueError("actions contain NaN or inf")
        return a

    def _wl(self, name: str, t: torch.Tensor, layout: Any = None) -> Any:
        """Worlds-last copy of a state tensor (or ``layout(t)``), cached until the tensor is
        replaced or modified in place (its version counter moves): static obstacles are
        transposed once per episode, and the positions and velocities a step writes are not
        transposed back."""
        hit = self._wl_cache.get(name)
        if hit is not None and hit[0] is t and hit[1] == t._version:
            return hit[2]
        out = (layout or worlds_last)(t)
        self._wl_cache[name] = (t, t._version, out)
        return out

    def step(self, actions: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """Advance every world one step. See the class docstring for shapes."""
        if self._fused is not None:
            return self._fused_step(self._as_actions(actions))
        a = self._check_actions(actions)  # (E, N, 2)
        obs, rewards, parts, parts_wl, events, all_in, slot_dist = self._eager_step(a)
        c, s = self.config, self.state
        self._ep_parts += parts_wl
        self._ep_events += torch.stack([events["collisions"], events["obstacle_hits"],
                                        events["lost_links"]])
        terminated = all_in if c.terminate_on_success else torch.zeros_like(all_in)
        truncated = (s.step >= c.max_steps) & ~terminated
        return self._finish(obs, rewards, terminated, truncated, parts, events, slot_dist,
                            bool((terminated | truncated).any()))

    def _finish(self, obs: torch.Tensor, rewards: torch.Tensor, terminated: torch.Tensor,
                truncated: torch.Tensor, parts: torch.Tensor, events: dict[str, torch.Tensor],
                slot_dist: torch.Tensor, any_done: bool) -> tuple[Any, ...]:
        """The step's info, and the reset of the worlds whose episode ended."""
        s = self.state
        info: dict[str, Any] = {"reward_parts": parts, "events": events, "final_obs": obs}
        if any_done:
            # totals of the finished episodes, read before their worlds are reset
            info["episode"] = {
                "reward_parts": self._ep_parts.permute(2, 1, 0).contiguous(),
                "collisions": self._ep_events[0].clone(),
                "obstacle_hits": self._ep_events[1].clone(),
                "lost_links": self._ep_events[2].clone(),
                "agents_in_slot": events["agents_in_slot"],
                "final_slot_distance": slot_dist,
                "length": s.step.clone(),
            }
            obs = self._reset_done(terminated | truncated, obs)
        return obs, rewards, terminated, truncated, info

    def _run_fused(self, ax: torch.Tensor, ay: torch.Tensor, vx: torch.Tensor, vy: torch.Tensor,
                   px: torch.Tensor, py: torch.Tensor) -> FusedStep:
        """One call of the step kernel from actions, velocities and positions (N, E) per
        coordinate, with the env's obstacles, goals, zone flags, episode sums and step
        counter; nothing is committed here."""
        s = self.state
        ox, oy = self._wl("obstacles_planar", s.obstacles, _planar)  # (M, E) each, cached
        return FusedStep(*_compiled_call(self._fused, ax, ay, vx, vy, px, py, ox, oy, s.goal,
                                         self._in_sep, self._in_obs, self._broken,
                                         self._ep_parts, self._ep_events, s.step))

    def _fused_step(self, a: torch.Tensor) -> tuple[Any, ...]:
        """:meth:`step` with the compiled kernel: every tensor op of the step is in it, the
        finite-actions check and the "did an episode end" flag come back in one sync."""
        s = self.state
        px, py = self._wl("positions_planar", s.positions, _planar)  # the last step's own
        vx, vy = self._wl("velocities_planar", s.velocities, _planar)
        ax, ay = _planar(a)
        out = self._run_fused(ax, ay, vx, vy, px, py)
        bad, any_done = out.status.tolist()
        if bad:  # nothing was committed
            raise ValueError("actions contain NaN or inf")
        s.positions, s.velocities, s.step = out.positions, out.velocities, out.step
        self._wl_cache["positions_planar"] = (s.positions, s.positions._version, (out.px, out.py))
        self._wl_cache["velocities_planar"] = (s.velocities, s.velocities._version, (out.vx, out.vy))
        self._in_sep, self._in_obs, self._broken = out.in_sep, out.in_obs, out.broken
        self._ep_parts, self._ep_events = out.ep_parts, out.ep_events
        ev = out.events
        events = {"collisions": ev[0], "obstacle_hits": ev[1], "lost_links": ev[2],
                  "agents_in_slot": ev[3]}
        return self._finish(out.obs, out.rewards, out.terminated, out.truncated, out.parts, events,
                            out.slot_dist_mean, bool(any_done))

    def _eager_step(self, actions: torch.Tensor) -> tuple[Any, ...]:
        """The step's arithmetic as eager ops, worlds-last; returns what :meth:`step` reads."""
        c = self.config
        # out of place: with one world the worlds-last view is the caller's own array
        a = worlds_last(actions).clamp(-1.0, 1.0)  # (N, E, 2)
        s = self.state
        vel = self._wl("velocities", s.velocities).mul(1.0 - c.damping).add_(a, alpha=c.force_scale * c.dt)
        speed = _sq_norm(vel).sqrt_()  # (N, E)
        vel.mul_(speed.clamp_min_(c.max_speed).reciprocal_().mul_(c.max_speed)[..., None])
        pos = self._wl("positions", s.positions) + vel * c.dt
        clamped = pos.clamp(-self._wall, self._wall)
        vel.masked_fill_(clamped != pos, 0.0)  # a wall stops the normal motion
        s.positions, s.velocities, s.step = worlds_first(clamped), worlds_first(vel), s.step + 1
        self._wl_cache["positions"] = (s.positions, s.positions._version, clamped)
        self._wl_cache["velocities"] = (s.velocities, s.velocities._version, vel)

        frame = self._frame(s, clamped, vel)
        parts_wl = self.reward_parts(frame)  # (4, N, E), weighted
        if type(self).reward_parts is not FlockingEnv.reward_parts:  # a subclass's reward
            want = (len(PARTS), self.n_agents, self.num_envs)
            if tuple(parts_wl.shape) != want:
                raise ValueError(f"{type(self).__name__}.reward_parts: expected shape {want} "
                                 f"(parts, agents, worlds), got {tuple(parts_wl.shape)}")
        events = {
            "collisions": self._entries(frame.in_sep, self._in_sep, self._triu_wl),
            "obstacle_hits": self._entries(frame.in_obs, self._in_obs),
            "lost_links": self._entries(frame.broken, self._broken, self._triu_wl),
            "agents_in_slot": frame.in_slot.sum(0),
        }
        self._in_sep, self._in_obs, self._broken = frame.in_sep, frame.in_obs, frame.broken
        rewards = parts_wl.sum(0).t().contiguous()  # (E, N)
        parts = parts_wl.permute(2, 1, 0).contiguous()  # (E, N, 4)
        return (self._observe(frame), rewards, parts, parts_wl, events, frame.in_slot.all(0),
                frame.slot_dist.t().mean(1))

    @staticmethod
    def _entries(now: torch.Tensor, before: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """(E,) long count of flags that switched on (0 -> 1), over the leading axes."""
        new = torch.gt(now, before, out=torch.empty_like(now))
        if mask is not None:
            new.mul_(mask)
        return new.sum((0, 1)).long()

    def _reset_done(self, done: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        idx = done.nonzero().squeeze(1)
        fresh = self._new_state(int(idx.numel()))
        if idx.numel() == self.num_envs:  # every world at once (they truncate together)
            self.state = fresh
            return self._begin_episodes()
        for f in fields(WorldState):
            getattr(self.state, f.name)[idx] = getattr(fresh, f.name)
        frame = self._frame(fresh)
        self._ep_parts[..., idx] = 0
        self._ep_events[:, idx] = 0
        self._in_sep[..., idx] = frame.in_sep
        self._in_obs[..., idx] = frame.in_obs
        self._broken[..., idx] = frame.broken
        obs = obs.clone()
        obs[idx] = self._observe(frame)
        return obs

    # ------------------------------------------------------------------ geometry, reward, obs
    def _frame(self, s: WorldState, pos: torch.Tensor | None = None,
               vel: torch.Tensor | None = None) -> Frame:
        """Worlds-last geometry and zone flags of a state (see :class:`Frame`); pos and vel
        may be passed already worlds-last."""
        c = self.config
        # the env's own obstacles are transposed once per episode (cached); fresh states' always
        cached = s is self.state
        if pos is None or vel is None:
            pos, vel = worlds_last(s.positions), worlds_last(s.velocities)
        slot = (s.goal + self._offsets_wl).sub_(pos)  # (N, E, 2)
        slot_dist = torch.hypot(slot[..., 0], slot[..., 1])
        rel_agents = pos[None] - pos[:, None]  # (N, N, E, 2)
        d2_agents = _sq_norm(rel_agents)
        obstacles = self._wl("obstacles", s.obstacles) if cached else worlds_last(s.obstacles)
        rel_obs = obstacles[None] - pos[:, None]  # (N, M, E, 2)
        d2_obs = _sq_norm(rel_obs)
        return Frame(
            pos=pos, vel=vel, slot=slot, slot_dist=slot_dist, rel_agents=rel_agents,
            d2_agents=d2_agents, rel_obs=rel_obs, d2_obs=d2_obs,
            in_slot=slot_dist <= c.goal_radius,
            in_sep=_flag(torch.lt, d2_agents, c.separation_zone ** 2).mul_(self._off_diag_wl),
            in_obs=_flag(torch.lt, d2_obs, c.obstacle_zone ** 2),
            broken=_flag(torch.gt, d2_agents, c.comm_range ** 2).mul_(self._adjacency_wl),
        )

    def reward_parts(self, f: Frame) -> torch.Tensor:
        """(4, N, E) weighted reward terms of this step: goal, comm, obstacle, separation
        (:data:`PARTS`); each agent's reward is their sum over the first axis.

        ``f`` is the step's geometry after the move, worlds-last (:class:`Frame`). A subclass
        may override this for another reward: any tensor ops on ``f`` and ``self.config``
        that return the four terms in this shape (fold a new term into one of them, or return
        zeros for a term it drops); the logs, the evaluation and the bias measurement then use
        it. The compiled step (``compile=True``) has its own copy of this reward and refuses
        a class that overrides it.
        """
        c = self.config
        r_goal = torch.where(f.in_slot, torch.full_like(f.slot_dist, c.r_goal), -f.slot_dist)
        if c.penalty == "constant":
            p = -c.penalty_value
            r_comm = p * f.broken.sum(1)
            r_obs = p * f.in_obs.sum(1)
            r_sep = p * f.in_sep.sum(1)
        else:  # proportional to the violation, in distance units
            d_agents = f.d2_agents.sqrt()
            d_obs = f.d2_obs.sqrt()
            r_comm = -((d_agents - c.comm_range) * f.broken).sum(1)
            r_obs = -((c.obstacle_zone - d_obs) * f.in_obs).sum(1)
            r_sep = -((c.separation_zone - d_agents) * f.in_sep).sum(1)
        w = (c.w_goal, c.w_comm, c.w_obstacle, c.w_separation)
        return torch.stack([w[0] * r_goal, w[1] * r_comm, w[2] * r_obs, w[3] * r_sep])

    @staticmethod
    def _nearest_rank(d2: torch.Tensor) -> torch.Tensor:
        """(N, M, E) long rank of each obstacle by distance, nearest 0, ties by index.

        Counting, for each obstacle, the obstacles strictly nearer takes one (N, M, M, E)
        comparison and a sum, without a sort or a gather (both several times slower over
        20k rows of 10 on CPU). Ties (equal distances, where these counts repeat) are rare
        and are broken by index over the whole batch: nearer, or as near and lower index.
        """
        m = d2.shape[1]
        nearer = torch.lt(d2[:, None], d2[:, :, None], out=d2.new_empty(d2.shape[0], m, m, d2.shape[2]))
        rank = nearer.sum(2)  # [i, k] = #{l : d_l < d_k}
        if bool((rank.sum(1) != m * (m - 1) // 2).any()):  # some ranks repeat: a tie
            below = torch.ones(m, m, device=d2.device).tril_(-1)[:, :, None]  # [k, l] = l < k
            as_near = torch.eq(d2[:, None], d2[:, :, None], out=torch.empty_like(nearer))
            rank = nearer.add_(as_near.mul_(below)).sum(2)
        return rank.long()

    def _observe(self, f: Frame) -> torch.Tensor:
        """(E, N, obs_dim): own velocity, own position, vector to own slot, vectors to the
        other agents (increasing index), vectors to the K nearest obstacles (nearest first;
        K = M unless ``observed_obstacles`` says otherwise)."""
        n, m, e = self.n_agents, self.n_obstacles, f.pos.shape[1]
        # worlds-last, one int64 per (x, y) pair: (N, obs_dim / 2 + M - K, E); the M - K
        # farthest obstacles land in the extra pairs, which are cut off below
        pairs = self.obs_dim // 2 + m - self.config.n_observed_obstacles
        out = torch.empty(n, pairs, e, dtype=torch.int64, device=self.device)
        out[:, 0] = _pairs(f.vel)
        out[:, 1] = _pairs(f.pos)
        out[:, 2] = _pairs(f.slot)
        k = 3 + (n - 1)
        out[:, 3:k] = _pairs(f.rel_agents).view(n * n, e).index_select(0, self._others_flat).view(n, n - 1, e)
        if m:
            out.scatter_(1, self._nearest_rank(f.d2_obs).add_(k), _pairs(f.rel_obs))
        if pairs > self.obs_dim // 2:  # observed_obstacles < M
            out = out[:, : self.obs_dim // 2]
        return out.permute(2, 0, 1).contiguous().view(torch.float32)
