"""A curriculum's stages: each stage's held-out evaluation against the episodes trained in all."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flockrl.algos import algo_label
from flockrl.report.groups import _group_key, _source_config, _with_lineage, source_checkpoint
from flockrl.report.plotting import FigureEntry, _new_figure, _save
from flockrl.report.runs import ALGO_COLORS, Run
from flockrl.report.stats import seed_band
from flockrl.runlog import peek_checkpoint

STAGE_PANELS = (
    # (eval key, panel title, y label, clip)
    ("success_rate", "Success (in formation, no collision, no hit)", "fraction of episodes",
     (0.0, 1.0)),
    ("in_formation_rate", "In formation at the goal", "fraction of episodes", (0.0, 1.0)),
    ("obstacle_hits_per_1000", "Agent-obstacle hits", "events per 1000 episodes",
     (0.0, math.inf)),
    ("collisions_per_1000", "Agent-agent collisions", "events per 1000 episodes",
     (0.0, math.inf)),
    ("return", "Return", "reward per episode\n(sum over steps, mean over agents)",
     (-math.inf, math.inf)),
)


def _episodes_in_all(cfg: dict[str, Any], depth: int = 0) -> float:
    """Episodes configured for a run plus those its learner had trained when it was started
    from another run (``init_from``, followed on disk): the source's own total when it started
    from its final checkpoint, else as far as the checkpoint it named had come
    (:func:`_checkpoint_episodes`); a source that cannot be read adds nothing."""
    own = float(cfg["train"].get("episodes") or 0)
    source = _source_config(cfg, depth)
    if source is None:
        return own
    before = _episodes_in_all(source, depth + 1)
    checkpoint = source_checkpoint(str(cfg["train"].get("init_from") or ""))
    if checkpoint is not None:
        trained = _checkpoint_episodes(Path(str(cfg["train"]["init_from"])))
        if trained is not None:  # the source's stretch up to that checkpoint
            before += trained - float(source["train"].get("episodes") or 0)
    return own + before


def _checkpoint_episodes(path: Path) -> float | None:
    """The training episodes a checkpoint file had come to: its ``epNNNNNNN`` name, else its
    counters (best.pt: the validation it records); None when it cannot be read."""
    if path.stem.startswith("ep") and path.stem[2:].isdigit():
        return float(path.stem[2:])
    ck = peek_checkpoint(path) or {}
    try:
        best = ck.get("best")
        return float(best["episode"] if isinstance(best, dict) else ck["counters"]["episodes"])
    except (KeyError, TypeError, ValueError):
        return None


def _stage_parents(runs: list[Run]) -> dict[str, str | None]:
    """Each group label's parent group (the group its runs' learners were started from), or
    None when it starts from scratch or its source group is not in the report."""
    key_label: dict[str, str] = {}
    parent_key: dict[str, str | None] = {}
    for r in runs:
        cfg = _with_lineage(r.config)
        key_label[_group_key(cfg)] = r.label
        init = cfg["train"].get("init_from")
        parent_key.setdefault(r.label, init["from"] if isinstance(init, dict) else None)
    return {lab: key_label.get(k) if k is not None else None for lab, k in parent_key.items()}


def _stage_points(runs: list[Run], labels: list[str]
                  ) -> dict[str, tuple[float, dict[str, tuple[float, float, float]], int]]:
    """Per group with evaluated runs: the episodes trained in all, each STAGE_PANELS metric as
    (mean over seeds of the runs' evaluation means, 95% t-interval low, high; cut to the
    metric's range) and the number of seeds."""
    out = {}
    for lab in labels:
        rs = [r for r in runs if r.label == lab and r.eval is not None]
        if not rs:
            continue
        values = {}
        for key, *_, clip in STAGE_PANELS:
            vals = np.array([[float(r.eval[key]["mean"])] for r in rs])  # type: ignore[index]
            mean, lo, hi = seed_band(vals)
            values[key] = (float(mean[0]), float(np.clip(lo[0], *clip)),
                           float(np.clip(hi[0], *clip)))
        out[lab] = (_episodes_in_all(rs[0].config), values, len(rs))
    return out


def chain_seed_counts(seeds: dict[str, int], root: Callable[[str], str]) -> dict[str, set[int]]:
    """{chain root label: the seed counts of its stages}, from {group label: its seeds} and
    ``root(label)``, the first stage of a group's chain."""
    out: dict[str, set[int]] = {}
    for lab, n in seeds.items():
        out.setdefault(root(lab), set()).add(n)
    return out


def seeds_note(counts: set[int]) -> str:
    """A chain's legend suffix: " (mean of 3 seeds)", " (mean of 2–4 seeds)" where its stages
    differ, nothing for single runs."""
    if not counts or max(counts) <= 1:
        return ""
    lo, hi = min(counts), max(counts)
    return f" (mean of {lo} seeds)" if lo == hi else f" (mean of {lo}–{hi} seeds)"


def _stages_figure(runs: list[Run], labels: list[str], colors: dict[str, str], out: Path,
                   baseline_of: dict[str, dict[str, Any]]) -> FigureEntry | None:
    """Held-out evaluation after each stage of a curriculum against the episodes trained in
    all: one point per group (mean over seeds, 95% t-interval bars), joined to the point of
    the stage it started from; black crosses are the scripted baseline on each stage's env.
    None when no group in the report starts from another group of the report."""
    parents = _stage_parents(runs)
    stage_points = _stage_points(runs, labels)
    if not stage_points or not any(p is not None for p in parents.values()):
        return None

    def root(lab: str) -> str:
        seen = {lab}
        while (p := parents.get(lab)) is not None and p not in seen:
            seen.add(p)
            lab = p
        return lab

    roots = list(dict.fromkeys(root(lab) for lab in labels))
    points = {lab: v for lab, (_, v, _) in stage_points.items()}
    x0_of = {lab: x for lab, (x, _, _) in stage_points.items()}
    # spread the chains a little along x so that their bars do not overlap
    x_of = {lab: x * (1.0 + 0.012 * (roots.index(root(lab)) - (len(roots) - 1) / 2))
            for lab, x in x0_of.items()}
    nseeds = max(n for _, _, n in stage_points.values())
    seeds_of = chain_seed_counts({lab: n for lab, (_, _, n) in stage_points.items()}, root)

    # one colour and one legend entry per chain: the algorithm's where it has one chain
    algo_of = {r.label: r.algo for r in runs}
    chain_algos = [algo_of[t] for t in roots]
    unique = {t: chain_algos.count(algo_of[t]) == 1 for t in roots}
    chain_color = {t: ALGO_COLORS.get(algo_of[t], colors[t]) if unique[t] else colors[t]
                   for t in roots}
    chain_name = {t: (algo_label(algo_of[t]) if unique[t] else t)
                  + seeds_note(seeds_of.get(t, set())) for t in roots}
    scale = 1000.0 if max(x0_of.values()) >= 5000 else 1.0

    file = "stages.png"
    fig, axes = _new_figure(len(STAGE_PANELS), (7.5, 2.3 * len(STAGE_PANELS) + 0.9))
    for ax, (key, title, ylabel, _) in zip(axes, STAGE_PANELS, strict=True):
        named: set[str] = set()
        for lab, pts in points.items():
            top = root(lab)
            m, lo, hi = pts[key]
            ax.errorbar([x_of[lab] / scale], [m], yerr=[[max(m - lo, 0.0)], [max(hi - m, 0.0)]],
                        color=chain_color[top], marker="o", markersize=4, capsize=3, linewidth=0,
                        elinewidth=1.2, label=None if top in named else chain_name[top])
            named.add(top)
            p = parents.get(lab)
            if p in points:
                ax.plot([x_of[p] / scale, x_of[lab] / scale], [points[p][key][0], m],
                        color=chain_color[top], linewidth=1.2)
        crosses = {(x0_of[lab] / scale, float(baseline_of[lab][key]["mean"]))
                   for lab in points if lab in baseline_of}
        if crosses:
            xs, ys = zip(*sorted(crosses), strict=True)
            ax.plot(xs, ys, linestyle="none", marker="x", color="black", markersize=6,
                    label="scripted baseline")
        ax.set_title(title)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if key.endswith("_rate"):
            ax.set_ylim(-0.03, 1.03)
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("episodes trained in all (as configured), this stage and the stages before it"
                        + (" (thousands)" if scale > 1 else ""))
    _save(fig, out / file)
    cap = ("Held-out evaluation after each stage of the curriculum, against the episodes "
           "trained in all. Points: the mean over seeds of each run's evaluation mean; "
           + ("bars: 95% t-interval of that mean over seeds; " if nseeds > 1 else
              "one seed per stage: no interval; ")
           + "lines join a stage to the stage it started from. Black crosses: the scripted "
           "baseline on the same evaluation episodes of that stage's environment. A stage "
           "with another reward (a softer penalty) has returns on its own scale.")
    return FigureEntry(file, cap)


