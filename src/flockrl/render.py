"""Paper-style frames and GIFs of a flocking world (matplotlib, Agg canvas, no pyplot).

A :class:`Renderer` builds its figure once and only moves its artists on each ``draw``, so
successive frames of one configuration are cheap. :func:`render_frame` is the one-call form;
:func:`record_episode` runs one episode of a :class:`FlockingEnv` and writes it as a GIF.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon, Rectangle

from flockrl.config import FlockingConfig
from flockrl.envs.flocking import PARTS, FlockingEnv, WorldState
from flockrl.envs.formation import link_pairs
from flockrl.rollout import episode_metrics

DEFAULT_SIZE = (800, 520)
"""Default frame size (W, H) in pixels: fits the 5.5 x 3 km arena, its axes and the legend."""
LINK_OK, LINK_LOST = "#2ca02c", "#d62728"
OBSTACLE = "#4a4a4a"
# tab20 without its greens, reds and greys (those mean links and obstacles): dark tones first
_TAB20 = ["#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf",
          "#aec7e8", "#ffbb78", "#c5b0d5", "#c49c94", "#f7b6d2", "#dbdb8d", "#9edae5"]


_PatchT = TypeVar("_PatchT", bound=Patch)


def _add_patch(ax: Axes, patch: _PatchT) -> _PatchT:
    """``ax.add_patch(patch)``, typed as the concrete patch (its stub only says ``Patch``)."""
    ax.add_patch(patch)
    return patch


def agent_colors(n: int) -> list[str]:
    """n distinct agent colours (hex), avoiding the link colours green and red: tab20's
    fourteen without them, then hues spread over blue to magenta and orange to yellow (the
    hue wheel less the bands around red, 0, and green, 1/3)."""
    if n <= len(_TAB20):
        return _TAB20[:n]
    from matplotlib.colors import hsv_to_rgb, to_hex

    bands = [(0.05, 0.17), (0.47, 0.9)]  # hue ranges that are neither red nor green
    width = sum(b - a for a, b in bands)
    out = []
    for i in range(n):
        t = (i + 0.5) / n * width
        for a, b in bands:
            if t <= b - a:
                hue = a + t
                break
            t -= b - a
        r, g, b = (float(v) for v in hsv_to_rgb((hue, 0.85, 0.9)))
        out.append(to_hex((r, g, b)))
    return out


def _ink(color: Any) -> str:
    """Black or white, whichever reads better on ``color``."""
    from matplotlib.colors import to_rgb

    r, g, b = to_rgb(color)
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.6 else "white"


def _hull(points: np.ndarray) -> np.ndarray:
    """(K, 2) convex hull of (N, 2) points, counter-clockwise (monotone chain)."""
    pts = sorted({(round(float(x), 9), round(float(y), 9)) for x, y in points})
    if len(pts) < 3:
        return np.asarray(pts)

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 1e-12:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.asarray(half(pts) + half(pts[::-1]))


def state_before_reset(before: WorldState, final_obs: torch.Tensor) -> WorldState:
    """The state right after a step and before the batched env's auto-reset.

    Args:
        before: a clone of ``env.state`` taken just before ``env.step``.
        final_obs: (E, N, obs_dim) ``info["final_obs"]`` of that step; its first four
            entries per agent are the agent's velocity and position, copied exactly.

    Returns:
        WorldState (E, ...) with the new positions and velocities, the episode's obstacles
        and goal, and ``step + 1``: exact for every world, whether its episode ended or not.
    """
    return WorldState(positions=final_obs[..., 2:4].clone(), velocities=final_obs[..., 0:2].clone(),
                      obstacles=before.obstacles, goal=before.goal, step=before.step + 1)


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class Renderer:
    """Reusable figure for one configuration.

    Args:
        config: the world's constants (arena, radii, zones, N, M).
        offsets: (N, 2) formation slot offsets (``env.offsets``).
        adjacency: (N, N) bool formation links (``env.adjacency``).
        size: frame size (W, H) in pixels.
    """

    def __init__(self, config: FlockingConfig, offsets: Any, adjacency: Any,
                 size: tuple[int, int] = DEFAULT_SIZE) -> None:
        c = self.config = config
        self.size = (int(size[0]), int(size[1]))
        w_px, h_px = self.size
        dpi = 100.0
        self.offsets = _np(offsets).astype(np.float64)
        self.pairs = _np(link_pairs(torch.as_tensor(_np(adjacency)).bool()))  # (L, 2)
        self._hull = _hull(self.offsets)
        n, m = c.n_agents, c.n_obstacles
        colors = agent_colors(n)
        fs = max(4.0, 9.0 * min(w_px / DEFAULT_SIZE[0], h_px / DEFAULT_SIZE[1]))

        self.fig = Figure(figsize=((w_px + 1e-3) / dpi, (h_px + 1e-3) / dpi), dpi=dpi,
                          facecolor="white")
        self.canvas = FigureCanvasAgg(self.fig)
        # fixed layout: title on top, axis labels, one legend row below the axes
        ax = self.ax = self.fig.add_axes((0.075, 0.2, 0.9, 0.72))
        hw, hh, pad = c.arena_width / 2, c.arena_height / 2, 0.05
        ax.set_xlim(-hw - pad, hw + pad)
        ax.set_ylim(-hh - pad, hh + pad)
        ax.set_aspect("equal", adjustable="box", anchor="C")
        ax.set_xlabel("x (km)", fontsize=fs)
        ax.set_ylabel("y (km)", fontsize=fs)
        ax.tick_params(labelsize=fs * 0.85, length=3)
        for side in ax.spines.values():
            side.set_visible(False)
        ax.grid(True, color="#e6e6e6", lw=0.6, zorder=0)
        ax.set_axisbelow(True)
        ax.add_patch(Rectangle((-hw, -hh), c.arena_width, c.arena_height, fill=False,
                               ec="black", lw=1.2, zorder=1))
        self.title = ax.set_title("", fontsize=fs * 1.1)

        self.zones = [_add_patch(ax, Circle((0, 0), c.obstacle_zone, fc=(0.3, 0.3, 0.3, 0.07),
                                            ec=(0.3, 0.3, 0.3, 0.45), lw=0.8, ls=":", zorder=2))
                      for _ in range(m)]
        self.obstacles = [_add_patch(ax, Circle((0, 0), c.obstacle_radius, fc=OBSTACLE,
                                                ec="none", zorder=3)) for _ in range(m)]
        self.outline = _add_patch(ax, Polygon(np.zeros((max(len(self._hull), 1), 2)), closed=True,
                                              fill=False, ec="#7f7f7f", lw=1.0, ls="--", zorder=2))
        self.goal_mark, = ax.plot([], [], marker="+", ms=fs, color="#7f7f7f", ls="none", zorder=2)
        self.slots = [_add_patch(ax, Circle((0, 0), c.goal_radius, fill=False, ec=col, lw=1.3,
                                            zorder=4)) for col in colors]
        self.trails = LineCollection([], colors=colors, lw=1.6, alpha=0.35, zorder=4,
                                     capstyle="round", joinstyle="round")
        ax.add_collection(self.trails)
        self.links = LineCollection([], lw=1.6, zorder=5)
        ax.add_collection(self.links)
        self.agents = [_add_patch(ax, Circle((0, 0), c.agent_radius, fc=col, ec="black", lw=0.6,
                                             zorder=6)) for col in colors]
        self.labels = [ax.text(0, 0, str(i), ha="center", va="center", color=_ink(col),
                               fontsize=fs * 0.7, fontweight="bold", zorder=7)
                       for i, col in enumerate(colors)] if n <= 20 else []

        # everything that moves is drawn over a cached background (blitting): the axes, ticks
        # and legend, which dominate the drawing time, are rasterised only once
        self._dynamic = [*self.zones, *self.obstacles, self.outline, self.goal_mark, *self.slots,
                         self.trails, self.links, *self.agents, *self.labels, self.title]
        self._dynamic.sort(key=lambda a: a.get_zorder())  # stable: drawing order as matplotlib's
        for a in self._dynamic:
            a.set_animated(True)
        self._background: Any = None

        def dot(**kw: Any) -> Line2D:
            return Line2D([], [], ls="none", marker="o", **kw)

        handles = [
            dot(mfc=colors[0], mec="black", mew=0.6, ms=fs), dot(mfc="none", mec=colors[0], ms=fs),
            Line2D([], [], color="#7f7f7f", ls="--", lw=1.0),
            dot(mfc=OBSTACLE, mec="none", ms=fs * 0.9),
            dot(mfc=(0.3, 0.3, 0.3, 0.07), mec=(0.3, 0.3, 0.3, 0.45), ms=fs * 1.6),
            Line2D([], [], color=LINK_OK, lw=1.6), Line2D([], [], color=LINK_LOST, lw=1.6),
            Line2D([], [], color=colors[0], lw=1.6, alpha=0.35)]
        names = ["UAV", "goal slot", "goal formation", "obstacle", "critical zone",
                 "link (connected)", "link (lost)", "trail"]
        self.fig.legend(handles, names, loc="lower center", ncol=4, fontsize=fs * 0.85,
                        frameon=False, handlelength=1.8, columnspacing=1.4, borderaxespad=0.3)

    def draw(self, state: WorldState, world: int = 0,
             trails: Sequence[Any] | None = None) -> np.ndarray:
        """Frame (H, W, 3) uint8 of world ``world`` of ``state`` (tensors (E, ...)).

        ``trails``: optional recent positions, a sequence of (N, 2) arrays, oldest first.
        """
        c = self.config
        pos = _np(state.positions[world]).astype(np.float64)  # (N, 2)
        goal = _np(state.goal[world]).astype(np.float64)  # (2,)
        obstacles = _np(state.obstacles[world]).astype(np.float64)  # (M, 2)
        step = int(state.step[world])
        for k, o in enumerate(obstacles):
            self.zones[k].set_center(o)
            self.obstacles[k].set_center(o)
        slots = goal + self.offsets
        for k, s in enumerate(slots):
            self.slots[k].set_center(s)
        self.outline.set_xy(goal + self._hull if len(self._hull) else goal[None])
        self.goal_mark.set_data([goal[0]], [goal[1]])
        for k, p in enumerate(pos):
            self.agents[k].set_center(p)
        for k, lab in enumerate(self.labels):
            lab.set_position(pos[k])
        if len(self.pairs):
            seg = pos[self.pairs]  # (L, 2, 2)
            ok = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=-1) <= c.comm_range
            self.links.set_segments(list(seg))
            self.links.set_colors([LINK_OK if o else LINK_LOST for o in ok])
        if trails is not None and len(trails) >= 2:
            tr = np.stack([_np(t) for t in trails], axis=1)  # (N, T, 2)
            self.trails.set_segments(list(tr))
        else:
            self.trails.set_segments([])
        self.title.set_text(f"UAV flocking  |  N = {c.n_agents}, M = {c.n_obstacles}  |  "
                            f"step {step} / {c.max_steps}")
        if self._background is None:
            self.canvas.draw()
            self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        self.canvas.restore_region(self._background)
        for a in self._dynamic:
            self.ax.draw_artist(a)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.fig.clear()


_CACHE: dict[tuple[FlockingConfig, tuple[int, int]], Renderer] = {}


def render_frame(state: WorldState, config: FlockingConfig, offsets: Any, adjacency: Any,
                 world: int = 0, size: tuple[int, int] = DEFAULT_SIZE,
                 trails: Sequence[Any] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 frame of one world; the figure is cached per (config, size).

    Args:
        state: WorldState with tensors (E, ...); offsets (N, 2); adjacency (N, N) bool.
        trails: optional list of (N, 2) recent positions, oldest first.
    """
    key = (config, (int(size[0]), int(size[1])))
    r = _CACHE.get(key)
    if r is None or not np.allclose(r.offsets, _np(offsets)):
        if len(_CACHE) >= 4:
            _CACHE.pop(next(iter(_CACHE))).close()
        r = _CACHE[key] = Renderer(config, offsets, adjacency, size)
    return r.draw(state, world, trails)


def record_episode(env: FlockingEnv, policy: Callable[[torch.Tensor], Any], path: str | os.PathLike,
                   seed: int | None, world: int = 0, fps: int = 10,
                   size: tuple[int, int] = DEFAULT_SIZE, trail_length: int = 12) -> dict[str, Any]:
    """Run one episode of ``env`` (all its worlds) and write world ``world`` as a GIF.

    Args:
        env: the batched env; it is reset with ``seed``.
        policy: obs (E, N, obs_dim) tensor -> actions (E, N, 2); called under ``no_grad``.
        path: the GIF's path, written atomically (``flockrl.runlog.atomic_write_bytes``); a
            name not ending in ``.gif`` is refused (ValueError) before the episode runs.

    The GIF has ``length + 1`` frames: the first observation's state, then the state after
    every step (the last one taken before the env's auto-reset), so ``max_steps + 1`` frames
    for a truncated episode.

    Returns:
        the episode of world ``world``: ``length``, ``return`` (per-agent return, averaged over
        agents), ``returns`` (per agent), ``reward_parts`` (part -> agent-averaged sum),
        ``collisions``, ``obstacle_hits``, ``lost_links``, ``agents_in_slot`` (at the end),
        ``final_slot_distance``, ``in_formation`` (every agent in its slot), ``success`` (in
        formation with no collision and no obstacle hit, as ``flockrl evaluate`` counts it),
        ``frames``, ``path``. These are the evaluation's numbers for an env built with
        ``terminate_on_success=False``, as ``flockrl evaluate``, ``flockrl render`` and the
        report's GIFs build it; with it on, the episode stops at its terminal step.
    """
    if Path(path).suffix.lower() != ".gif":
        raise ValueError(f"{path}: the episode is written as a GIF: give a name ending in .gif")
    renderer = Renderer(env.config, env.offsets, env.adjacency, size)
    trail: deque[np.ndarray] = deque(maxlen=max(trail_length, 1))
    try:
        obs = env.reset(seed=seed)
        trail.append(_np(env.state.positions[world]))
        frames = [renderer.draw(env.state, world, list(trail))]
        ep: dict[str, Any] | None = None
        for _ in range(env.config.max_steps):
            before = env.state.clone()
            with torch.no_grad():
                actions = policy(obs)
            obs, _, term, trunc, info = env.step(actions)
            shown = state_before_reset(before, info["final_obs"])
            trail.append(_np(shown.positions[world]))
            frames.append(renderer.draw(shown, world, list(trail)))
            if bool(term[world] | trunc[world]):
                ep = {k: v[world : world + 1] for k, v in info["episode"].items()}
                break
    finally:
        renderer.close()
    assert ep is not None, "episode did not end within max_steps"

    import imageio.v3 as iio

    from flockrl.runlog import atomic_write_bytes

    gif = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    path = os.fspath(path)
    atomic_write_bytes(Path(path), gif)

    parts = ep["reward_parts"][0]  # (N, 4) summed over the episode
    returns = parts.sum(-1)
    counted = episode_metrics(ep, env.config.n_agents)  # in formation and success, as evaluated
    return {
        "length": int(ep["length"]),
        "return": float(returns.mean()),
        "returns": returns.tolist(),
        "reward_parts": {p: float(parts[:, i].mean()) for i, p in enumerate(PARTS)},
        "collisions": int(ep["collisions"]),
        "obstacle_hits": int(ep["obstacle_hits"]),
        "lost_links": int(ep["lost_links"]),
        "agents_in_slot": int(ep["agents_in_slot"]),
        "final_slot_distance": float(ep["final_slot_distance"]),
        "in_formation": bool(counted["in_formation"][0]),
        "success": bool(counted["success"][0]),
        "frames": len(frames),
        "path": path,
    }
