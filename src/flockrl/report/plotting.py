"""Figure plumbing: fixed-margin figures, legends, PNG writes, and a mean line with its band
over seeds."""

from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from flockrl.report.stats import seed_band
from flockrl.runlog import atomic_write_bytes

DPI = 120
BASELINE_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.0, "alpha": 0.7}


def _new_figure(nrows: int, size: tuple[float, float]) -> tuple[Any, Any]:
    """A figure of ``nrows`` stacked axes sharing x, with fixed margins in inches (drawn once
    on save: a layout engine would draw every figure twice)."""
    from matplotlib.figure import Figure

    w, h = size
    fig = Figure(figsize=size, dpi=DPI)
    left, right, top, bottom, gap = 1.05, 0.2, 0.35, 0.55, 0.5  # inches
    axes_h = (h - top - bottom - gap * (nrows - 1)) / nrows
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        hspace=gap / axes_h)
    axes = fig.subplots(nrows, 1, squeeze=False, sharex=True)
    return fig, axes.ravel()


LEGEND_INSIDE_MAX = 8
"""Legends with more entries go beside the axes instead of over the curves."""


def _legend(ax: Any, fontsize: int = 8, ncol: int = 1) -> None:
    """The axes' legend: inside where it fits best, or beside the axes when it is long (a
    sweep's groups times Q, min-Q and MC lines would cover the data)."""
    n = len(ax.get_legend_handles_labels()[1])
    if n == 0:  # nothing labelled on these axes (matplotlib would warn, and draw an empty box)
        return
    if n <= LEGEND_INSIDE_MAX:
        ax.legend(fontsize=fontsize, loc="best", ncol=ncol)
        return
    leg = ax.legend(fontsize=fontsize, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                    borderaxespad=0.0, ncol=1 if n <= 3 * LEGEND_INSIDE_MAX else 2)
    leg.flockrl_outside = True  # _save then grows the figure to hold it


def _save(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    outside = any(getattr(a.get_legend(), "flockrl_outside", False) for a in fig.axes)
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight" if outside else None)
    atomic_write_bytes(path, buf.getvalue())
    fig.clear()


def _stack(curves: list[np.ndarray]) -> np.ndarray:
    """(S, T) of curves truncated to the shortest (runs still in progress are shorter)."""
    t = min(len(c) for c in curves)
    return np.stack([c[:t] for c in curves])


def _draw_band(ax: Any, x: np.ndarray, curves: list[np.ndarray], color: str, label: str,
               linestyle: str = "-", marker: str | None = None,
               clip: tuple[float, float] = (-math.inf, math.inf)) -> bool:
    """Mean line (and 95% band with >= 2 seeds, cut to the quantity's possible range ``clip``);
    False when there is nothing finite to draw."""
    if not curves:
        return False
    ys = _stack(curves)
    x = x[: ys.shape[1]]
    if not np.isfinite(ys).any():
        return False
    mean, lo, hi = seed_band(ys)
    n = ys.shape[0]
    lab = f"{label} (mean of {n} seeds)" if n > 1 else label
    ax.plot(x, mean, color=color, linestyle=linestyle, marker=marker, markersize=3,
            linewidth=1.5, label=lab)
    if n > 1:
        ax.fill_between(x, np.clip(lo, *clip), np.clip(hi, *clip), color=color, alpha=0.2,
                        linewidth=0)
    return True


def _band_text(n_seeds: int) -> str:
    if n_seeds > 1:
        return "Lines: mean over seeds; shaded: 95% t-interval of that mean over seeds."
    return "One seed per group: no interval over seeds."


BAND_EXPLAINED = (
    "How to read the curves: one line per group of runs that differ only in their seed. With "
    "several seeds the line is the mean over seeds and the shaded band its 95% Student-t "
    "interval, mean +- t_{0.975, n-1} * sd / sqrt(n) over the n seeds at each point (counts and "
    "fractions cut to their possible range); with 2 seeds t = 12.7, so the band is wide by "
    "construction. Training curves average non-overlapping windows of episodes; the window is "
    "in the x-axis label. A group's curves end where its shortest seed's log ends (a run still "
    "training shortens them all).")
PART_TITLES = {"goal": "destination (goal) reward", "comm": "connection (comm) reward",
               "obstacle": "obstacle-avoidance reward", "separation": "collision-avoidance "
               "(separation) reward", "total": "cumulative (total) reward"}


@dataclasses.dataclass
class FigureEntry:
    file: str
    caption: str
    note: str | None = None  # set when skipped


