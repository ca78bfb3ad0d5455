"""The arithmetic of one :class:`~flockrl.envs.FlockingEnv` step, and the goals and obstacle
placement of its resets, as fused kernels.

``FlockingEnv(..., compile=True)`` steps with the functions built here, compiled once by
``torch.compile`` (inductor: generated C++ with OpenMP on CPU, Triton on CUDA). Eager PyTorch
runs a step as about 70 separate ops, each a pass over memory; the compiled function does the
same arithmetic in a few fused loops. It is a second implementation of the eager step in
:mod:`flockrl.envs.flocking`, written for the compiler rather than for eager kernels, and the
oracle test checks both against the same float64 reference (``tests/envs/test_flocking_oracle.py``).

Written for the compiler means:

* **planar, worlds-last**: every quantity is an ``(N, E)``, ``(N, M, E)`` or ``(N, N, E)``
  array of one coordinate, so the generated loops vectorise over the E worlds with
  contiguous loads (with interleaved (x, y) pairs the compiled step took 3.3 ms instead of
  1.0 ms at 4096 worlds);
* **nearest-first order by counting and selecting**: each obstacle's rank is the number of
  obstacles nearer (ties by index), and slot r of the observation is the sum over obstacles
  of ``[rank == r] * vector``: exact, since one term is non-zero, and branch-free;
* inputs and outputs are planar too (a kernel that read the (E, N, 2) state itself took 12 ms:
  the strided loads were repeated inside the obstacle-order loops), except the observation,
  which the kernel writes in its public (E, N, obs_dim) layout.

The zone flags and episode sums it carries between steps have the eager step's layouts
(worlds-last float flags, ``(4, N, E)`` parts, ``(3, E)`` events), so the two paths share
:meth:`FlockingEnv.state_dict`, resets and checkpoints.

Rounding: the generated code's vectorised ``sqrt``/``hypot`` and its order of summation can
differ from the eager kernels in the last bit of a float32 value, so a zone test or an obstacle
order can flip where a distance is within about 1e-7 of its threshold or of another distance.
Both paths are exact to the float64 reference away from such edges. The goals and the
placement compute the same float32 values as the eager code (inductor does not contract
``a * b + c`` into a fused multiply-add by default, and the one ``sqrt`` of a reset, the
segment's length, is computed eagerly), and are tested to give the eager goals and obstacles
bit for bit.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, NamedTuple

import torch

from flockrl.envs.episodes import goal_floats, goals_from_unit, split_draws, unit_floats

if TYPE_CHECKING:
    from flockrl.envs.flocking import FlockingEnv

__all__ = ["IN_ZONE", "NOT_ELIGIBLE", "FusedStep", "even_parallel_loops", "make_fused_goals",
           "make_fused_placement", "make_fused_step"]

NOT_ELIGIBLE = 1e6
"""The deficit given to a candidate that may not be taken in the least-violating fallback
(eager: ``FlockingEnv._least_violating``; fused: :func:`make_fused_placement`)."""
IN_ZONE = 1e3
"""Added to the violation of a candidate with a start or goal slot inside its obstacle zone,
so that the least-violating fallback takes one only where every candidate has a slot there
(violations in squared units are at most a few)."""


@contextlib.contextmanager
def even_parallel_loops() -> Iterator[None]:
    """While inductor compiles inside the block, its C++ loop nests are parallelised over
    enough outer loops for the work to split evenly over the threads.

    Inductor parallelises the outermost loops until there are at least twice as many
    iterations as threads. The kernels here have the agents outermost, so with N = 5 and 2
    threads a loop nest ran as 3 agents on one thread and 2 on the other. Going on until the
    iteration count is a multiple of the threads (or at least 8 per thread) takes the step
    kernel from 1.44 ms to 1.28 ms at 4096 worlds on the 2-core development CPU. This wraps
    inductor's own decision (an internal method); where that method is not there or behaves
    differently, the block changes nothing. The block also names the generated kernels after
    inductor's nodes (``cpp.descriptive_names``): that option is part of inductor's cache key,
    so a kernel compiled without this heuristic is not taken from the cache instead.
    """
    try:
        from torch._inductor import config as inductor_config
        from torch._inductor.codegen import cpp
        from torch._inductor.virtualized import V

        kernel_cls, parallel_depth = cpp.CppKernel, cpp.ParallelDepth
        stock = kernel_cls.decide_parallel_depth
        names = inductor_config.patch({"cpp.descriptive_names": "inductor_node"})
    except (ImportError, AttributeError, RuntimeError):
        yield
        return

    def decide(self: Any, max_parallel_depth: Any, threads: int) -> Any:
        chosen = stock(self, max_parallel_depth, threads)
        if threads < 2:
            return chosen
        try:
            start, depth = chosen.start_depth, chosen.parallel_depth
            if depth == 0:
                return chosen
            ranges = self.call_ranges[start:start + max_parallel_depth.parallel_depth]
            sizes = [int(V.graph.sizevars.optimization_hint(r, fallback=8192)) for r in ranges]
            par = math.prod(sizes[:depth])
            while depth < len(sizes) and par % threads and par < 8 * threads:
                par *= sizes[depth]
                depth += 1
            return parallel_depth(parallel_depth=depth, start_depth=start)
        except Exception:  # noqa: BLE001 -- internals changed: inductor's own choice
            return chosen

    kernel_cls.decide_parallel_depth = decide  # type: ignore[method-assign]
    try:
        with names:
            yield
    finally:
        kernel_cls.decide_parallel_depth = stock  # type: ignore[method-assign]


def worlds_first(x: torch.Tensor) -> torch.Tensor:
    """(K, E) -> (E, K) contiguous: the kernels' outputs that are worlds-first are written as
    such 2-d transposes of planar rows, which inductor tiles and vectorises (7% off the step
    at 4096 worlds against permutes that end in an (x, y) pair)."""
    return x.t().contiguous()


class FusedStep(NamedTuple):
    """Outputs of one fused step (E worlds, N agents, M obstacles).

    px, py, vx, vy: (N, E) the new positions and velocities, per coordinate; positions,
    velocities: the same, (E, N, 2); step: (E,) long steps taken this episode;
    obs: (E, N, obs_dim); rewards: (E, N); parts: (E, N, 4) weighted reward parts;
    in_sep (N, N, E), in_obs (N, M, E), broken (N, N, E): float 0/1 zone flags;
    events: (4, E) long: collisions, obstacle hits, lost links (entries this step) and
    agents in their slot; ep_parts (4, N, E), ep_events (3, E) long: the episode sums with
    this step; terminated, truncated: (E,) bool; slot_dist_mean: (E,) mean distance to the own
    slot; status: (2,) long, [some action was not finite, some episode ended].
    """

    px: torch.Tensor
    py: torch.Tensor
    vx: torch.Tensor
    vy: torch.Tensor
    positions: torch.Tensor
    velocities: torch.Tensor
    step: torch.Tensor
    obs: torch.Tensor
    rewards: torch.Tensor
    parts: torch.Tensor
    in_sep: torch.Tensor
    in_obs: torch.Tensor
    broken: torch.Tensor
    events: torch.Tensor
    ep_parts: torch.Tensor
    ep_events: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    slot_dist_mean: torch.Tensor
    status: torch.Tensor


def make_fused_step(env: FlockingEnv) -> Callable[..., tuple[torch.Tensor, ...]]:
    """The step arithmetic of ``env`` as a pure function (not yet compiled).

    Its constants and masks are the env's own (read once here; the function keeps no
    reference to the env): the config as Python numbers, the slot offsets, the worlds-last
    off-diagonal, formation-link and upper-triangle masks, the others' order and the wall.

    Returns:
        ``step(ax, ay, vx, vy, px, py, obstacles_x, obstacles_y, goal, in_sep, in_obs,
        broken, ep_parts, ep_events, step) -> tuple`` in the field order of
        :class:`FusedStep`, with actions, velocities and positions (N, E) and obstacle
        centres (M, E) per coordinate, goal (E, 2), the previous step's flags, the episode
        sums so far and the step counter. Actions are clipped here; whether they were finite
        comes back in ``status`` (the caller must not keep the outputs otherwise).
    """
    c = env.config
    n, m = c.n_agents, c.n_obstacles
    dev = env.device
    off_x, off_y = env.offsets[:, 0:1].clone(), env.offsets[:, 1:2].clone()  # (N, 1)
    off_diag, links = env._off_diag_wl, env._adjacency_wl  # (N, N, 1) float masks
    upper = env._triu_wl  # each pair counted once
    others = env._others_flat  # (N (N - 1),) the others, in index order
    below = torch.ones(m, m, device=dev).tril_(-1)[:, :, None]  # [k, l] = 1 if l < k
    k_obs = c.n_observed_obstacles  # the K nearest obstacles are observed
    slots = torch.arange(k_obs, device=dev, dtype=torch.float32)[None, :, None, None]
    wall_x, wall_y = env._wall.tolist()
    damp, push = 1.0 - c.damping, c.force_scale * c.dt
    sep2, obs2, comm2 = c.separation_zone ** 2, c.obstacle_zone ** 2, c.comm_range ** 2
    weights = (c.w_goal, c.w_comm, c.w_obstacle, c.w_separation)

    def step(ax: torch.Tensor, ay: torch.Tensor, vx: torch.Tensor, vy: torch.Tensor,
             px: torch.Tensor, py: torch.Tensor, obstacles_x: torch.Tensor,
             obstacles_y: torch.Tensor, goal: torch.Tensor, in_sep_before: torch.Tensor,
             in_obs_before: torch.Tensor, broken_before: torch.Tensor, ep_parts: torch.Tensor,
             ep_events: torch.Tensor, steps: torch.Tensor) -> tuple[Any, ...]:
        finite = torch.isfinite(ax).all() & torch.isfinite(ay).all()
        # dynamics, (N, E) per coordinate
        vx = vx * damp + ax.clamp(-1.0, 1.0) * push
        vy = vy * damp + ay.clamp(-1.0, 1.0) * push
        cap = c.max_speed / (vx * vx + vy * vy).sqrt().clamp_min(c.max_speed)
        vx, vy = vx * cap, vy * cap
        qx = px + vx * c.dt
        qy = py + vy * c.dt
        px, py = qx.clamp(-wall_x, wall_x), qy.clamp(-wall_y, wall_y)
        vx = torch.where(px != qx, 0.0, vx)  # a wall stops the normal motion
        vy = torch.where(py != qy, 0.0, vy)

        # geometry: own slot, the others ([i, j] = p_j - p_i), the obstacles ([i, k] = o_k - p_i)
        sx, sy = (goal[:, 0] + off_x) - px, (goal[:, 1] + off_y) - py
        slot_dist = torch.hypot(sx, sy)
        ax_, ay_ = px[None] - px[:, None], py[None] - py[:, None]  # (N, N, E)
        d2_agents = ax_ * ax_ + ay_ * ay_
        in_slot = slot_dist <= c.goal_radius
        in_sep = (d2_agents < sep2).float() * off_diag
        broken = (d2_agents > comm2).float() * links
        if m:
            ox_, oy_ = obstacles_x[None] - px[:, None], obstacles_y[None] - py[:, None]  # (N, M, E)
            d2_obs = ox_ * ox_ + oy_ * oy_
            in_obs = (d2_obs < obs2).float()
        else:
            ox_ = oy_ = d2_obs = in_obs = px.new_zeros(n, 0, px.shape[1])

        # reward parts, (4, N, E)
        r_goal = torch.where(in_slot, c.r_goal, -slot_dist)
        if c.penalty == "constant":
            r_comm = -c.penalty_value * broken.sum(1)
            r_obs = -c.penalty_value * in_obs.sum(1)
            r_sep = -c.penalty_value * in_sep.sum(1)
        else:
            d_agents = d2_agents.sqrt()
            r_comm = -((d_agents - c.comm_range) * broken).sum(1)
            r_obs = -((c.obstacle_zone - d2_obs.sqrt()) * in_obs).sum(1)
            r_sep = -((c.separation_zone - d_agents) * in_sep).sum(1)
        parts = torch.stack([weights[0] * r_goal, weights[1] * r_comm,
                             weights[2] * r_obs, weights[3] * r_sep])
        events = torch.stack([
            ((in_sep > in_sep_before).float() * upper).sum((0, 1)),
            (in_obs > in_obs_before).float().sum((0, 1)),
            ((broken > broken_before).float() * upper).sum((0, 1)),
            in_slot.float().sum(0),
        ]).long()

        # observation: own velocity, position, slot vector, the others, obstacles nearest first
        oth_x = ax_.reshape(n * n, -1)[others].reshape(n, n - 1, -1)
        oth_y = ay_.reshape(n * n, -1)[others].reshape(n, n - 1, -1)
        cols_x = [vx[:, None], px[:, None], sx[:, None], oth_x]
        cols_y = [vy[:, None], py[:, None], sy[:, None], oth_y]
        if k_obs:
            d_l, d_k = d2_obs[:, None], d2_obs[:, :, None]  # [i, k, l]
            rank = ((d_l < d_k).float() + (d_l == d_k).float() * below).sum(2)  # (N, M, E)
            pick = (rank[:, None] == slots).float()  # (N, slot r, obstacle k, E)
            cols_x.append((pick * ox_[:, None]).sum(2))
            cols_y.append((pick * oy_[:, None]).sum(2))
        # (N, D/2, 2, E) -> (E, N, D): written as one 2-d transpose, which inductor tiles and
        # vectorises (a permute of (N, D/2, E, 2) is copied element by element)
        e = px.shape[1]
        obs = torch.stack([torch.cat(cols_x, 1), torch.cat(cols_y, 1)], 2)
        obs = worlds_first(obs.reshape(-1, e)).reshape(e, n, -1)
        all_in = in_slot.all(0)
        terminated = all_in if c.terminate_on_success else torch.zeros_like(all_in)
        steps = steps + 1
        truncated = (steps >= c.max_steps) & ~terminated
        status = torch.stack([~finite, (terminated | truncated).any()]).long()
        return (
            px, py, vx, vy,
            worlds_first(torch.stack([px, py], 1).reshape(2 * n, e)).reshape(e, n, 2),
            worlds_first(torch.stack([vx, vy], 1).reshape(2 * n, e)).reshape(e, n, 2),
            steps,
            obs,
            worlds_first(parts.sum(0)),
            worlds_first(parts.transpose(0, 1).reshape(4 * n, e)).reshape(e, n, 4),
            in_sep.contiguous(),  # carried to the next step: keep them contiguous, worlds-last
            in_obs.contiguous(),
            broken.contiguous(),
            events,
            (ep_parts + parts).contiguous(),
            ep_events + events[:3],
            terminated,
            truncated,
            slot_dist.mean(0),
            status,
        )

    return step


def make_fused_goals(env: FlockingEnv) -> Callable[[torch.Tensor], torch.Tensor]:
    """``goals(bits) -> (n, 2)``: the destinations of fresh episodes from their words (n, w),
    by :func:`~flockrl.envs.episodes.goals_from_unit`, as in the eager code."""
    box, min_goal = tuple(env._goal_box.tolist()), env._min_goal_distance

    def goals(bits: torch.Tensor) -> torch.Tensor:
        return goals_from_unit(goal_floats(bits), box, min_goal)

    return goals


def make_fused_placement(env: FlockingEnv, k_near: int, k_pool: int, k_spill: int,
                         fallback: bool) -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
    """The candidate pool and greedy obstacle placement of fresh episodes
    (:meth:`FlockingEnv._candidates`, :meth:`FlockingEnv._place_obstacles`) as a pure
    function, the env's constants read once, as in :func:`make_fused_step`.

    The candidates come from the same words and the same exactly rounded arithmetic as in
    the eager code. The segment's length and direction are inputs, computed by the eager
    :func:`~flockrl.envs.episodes.segment`: the compiled ``sqrt`` is not exactly rounded.
    The M obstacles are placed greedily, each on the first unused candidate that fits, with
    the candidates worlds-last ``(K, n)`` so every round is one pass over the pool. Where no
    candidate fits, the eager code takes the one with the smallest total violation
    (:meth:`FlockingEnv._least_violating`):

    * ``fallback=True`` computes that choice in every round, from a running minimum of the
      distances to the obstacles placed so far (the same float32 values as the eager code's
      minimum over them). Its argmin is about half the kernel's time;
    * ``fallback=False`` leaves it out and flags the worlds that needed it (``stuck``), for
      the caller to redo with ``fallback=True`` (a few percent of the worlds at the paper's
      settings): the placement of the other worlds does not depend on it.

    Returns:
        ``place(bits, goal, length, direction) -> (obstacles (n, M, 2), stuck (n,) bool)``
        for words ``bits`` (n, w) int64 (:func:`~flockrl.envs.episodes.episode_bits`), goals
        (n, 2), segment lengths (n, 1) and directions (n, 2); ``stuck`` is all False with
        ``fallback=True``, and the obstacles of stuck worlds are not valid.
    """
    c = env.config
    m = c.n_obstacles
    ox, oy = env.offsets[:, 0].tolist(), env.offsets[:, 1].tolist()
    lim_x, lim_y = (env._half - c.obstacle_radius).tolist()  # largest |x|, |y| of an obstacle centre
    clear2, sep2 = c.obstacle_slot_clearance ** 2, c.obstacle_min_separation ** 2
    zone2 = c.obstacle_zone ** 2
    span = c.obstacle_band_end - c.obstacle_band_start
    near_scale = c.obstacle_near_segment / max(c.obstacle_band, 1e-9)
    uniform = c.obstacle_layout == "uniform"

    def nearest_slot_sq(qx: torch.Tensor, qy: torch.Tensor) -> torch.Tensor:
        best = (qx - ox[0]) ** 2 + (qy - oy[0]) ** 2
        for sx, sy in zip(ox[1:], oy[1:], strict=True):  # unrolled at trace time: the N slots
            best = torch.minimum(best, (qx - sx) ** 2 + (qy - sy) ** 2)
        return best

    def place(bits: torch.Tensor, goal: torch.Tensor, length: torch.Tensor,
              direction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        spill, pool = split_draws(unit_floats(bits), k_pool, k_spill, uniform)
        spill_x, spill_y = (spill[..., 0] * 2 - 1) * lim_x, (spill[..., 1] * 2 - 1) * lim_y
        if uniform:
            pool_x, pool_y = (pool[0][..., 0] * 2 - 1) * lim_x, (pool[0][..., 1] * 2 - 1) * lim_y
        else:
            ux, uy = direction[:, 0:1], direction[:, 1:2]
            t = c.obstacle_band_start + span * pool[0]
            lat = (pool[1] * 2 - 1) * c.obstacle_band
            near = torch.arange(k_pool, device=lat.device) < k_near
            lat = torch.where(near, lat * near_scale, lat)
            along = t * length
            pool_x = (along * ux + lat * -uy).clamp(-lim_x, lim_x)
            pool_y = (along * uy + lat * ux).clamp(-lim_y, lim_y)
        cx = torch.cat([pool_x, spill_x], 1).t()  # (K, n)
        cy = torch.cat([pool_y, spill_y], 1).t()
        k_all = cx.shape[0]
        gx, gy = goal[:, 0], goal[:, 1]
        clear_sq = torch.minimum(nearest_slot_sq(cx, cy), nearest_slot_sq(cx - gx, cy - gy))
        base = (clear2 - clear_sq).clamp_min(0.0)  # clearance deficit, squared units
        in_zone = (base > clear2 - zone2).to(cx.dtype)  # a slot inside the obstacle's zone
        index = torch.arange(k_all, device=cx.device, dtype=cx.dtype)[:, None]
        key = index + k_all * (base > 0).float()  # (K, n): index + K * rules broken
        near_sq = torch.full_like(cx, math.inf)  # squared distance to the nearest placed one
        stuck = torch.zeros_like(gx, dtype=torch.bool)
        xs, ys = [], []
        for j in range(m):  # unrolled: M rounds
            best = key[:k_near].amin(0) if j == 0 else key.amin(0)  # (n,)
            if fallback:  # nothing fits: the least violating candidate, as FlockingEnv._least_violating
                if j == 0:
                    deficit = base + IN_ZONE * in_zone
                    deficit = torch.where(index < k_near, deficit, deficit + IN_ZONE / 2)
                else:
                    deficit = base + (sep2 - near_sq).clamp_min(0.0)
                    deficit = deficit + IN_ZONE * in_zone
                    deficit = torch.where(near_sq == 0, NOT_ELIGIBLE, deficit)
                pick = torch.where(best < k_all, best, (deficit + k_all).argmin(0).to(cx.dtype))
            else:
                stuck = stuck | (best >= k_all)
                pick = best.clamp_max(k_all - 1)
            row = pick.long()[None]  # (1, n)
            px, py = cx.gather(0, row)[0], cy.gather(0, row)[0]
            xs.append(px)
            ys.append(py)
            if j + 1 < m:
                d2 = (cx - px) ** 2 + (cy - py) ** 2
                # too close to the new obstacle, which includes its own candidate (d2 = 0):
                # that marks it used, except with no minimum separation
                key = key + k_all * (d2 < sep2 if sep2 > 0 else (d2 < sep2) | (index == pick)).float()
                if fallback:
                    near_sq = torch.minimum(near_sq, d2)
        return torch.stack([torch.stack(xs, 1), torch.stack(ys, 1)], -1), stuck

    return place
