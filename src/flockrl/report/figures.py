"""The training figures: per reward part, rates and success; the measured overestimation bias;
the critic losses; and the validation curves."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flockrl.envs.flocking import PARTS
from flockrl.report.plotting import (
    BASELINE_STYLE,
    PART_TITLES,
    FigureEntry,
    _band_text,
    _draw_band,
    _legend,
    _new_figure,
    _save,
    _stack,
)
from flockrl.report.runs import Run, critic_bias, tail_length
from flockrl.report.stats import seed_band, training_window, windowed


def _training_figures(runs: list[Run], labels: list[str], colors: dict[str, str], out: Path,
                      baseline: dict[str, Any] | None, notes: list[str]) -> list[FigureEntry]:
    figs: list[FigureEntry] = []
    with_metrics = [r for r in runs if r.metrics is not None and "episode" in r.metrics]
    for r in runs:
        if r not in with_metrics:
            notes.append(f"`{r.path}` has no rows in metrics.csv: left out of the training curves.")
    max_seeds = max((sum(r.label == lab for r in with_metrics) for lab in labels), default=0)
    band = _band_text(max_seeds)
    if not with_metrics:
        for f in [*(f"reward_{p}.png" for p in PARTS), "reward_total.png", "rates.png", "success.png"]:
            figs.append(FigureEntry(f, "", "skipped: no run has rows in metrics.csv"))
        return figs
    n_min = min(len(r.metrics["episode"]) for r in with_metrics)  # type: ignore[index]
    window = training_window(n_min)
    wtxt = f"mean over windows of {window} episode{'s' if window > 1 else ''}"

    def curves(lab: str, col: str, scale: float = 1.0) -> tuple[np.ndarray, list[np.ndarray]]:
        rs = [r for r in with_metrics if r.label == lab and col in r.metrics]  # type: ignore[operator]
        ys, x = [], np.empty(0)
        for r in rs:
            _, ep = windowed(r.metrics["episode"], window)  # type: ignore[index]
            _, y = windowed(r.metrics[col], window)  # type: ignore[index]
            ys.append(y * scale)
            if len(ep) > len(x):
                x = ep
        return x, ys

    def panel(ax: Any, col: str, ylabel: str, title: str, scale: float = 1.0,
              ref: float | None = None, clip: tuple[float, float] = (-math.inf, math.inf)) -> bool:
        drew = False
        for lab in labels:
            x, ys = curves(lab, col, scale)
            drew |= _draw_band(ax, x, ys, colors[lab], lab, clip=clip)
        if drew and ref is not None and math.isfinite(ref):
            ax.axhline(ref, **BASELINE_STYLE, label="scripted baseline (evaluation mean)")
        ax.set_title(title)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if drew:
            _legend(ax)
        return drew

    def ref(key: str) -> float | None:
        return None if baseline is None else float(baseline[key]["mean"])

    for part in [*PARTS, "total"]:
        file = f"reward_{part}.png"
        fig, (ax,) = _new_figure(1, (7.5, 4.0))
        name = PART_TITLES[part]
        ok = panel(ax, f"reward_{part}", "reward per episode\n(sum over steps, mean over agents)",
                   f"Training: {name}", ref=ref("return" if part == "total" else f"reward_{part}"))
        ax.set_xlabel(f"episode ({wtxt})")
        cap = (f"{name[0].upper() + name[1:]} per training episode "
               f"(summed over the episode's steps, averaged over agents; {wtxt}). {band}"
               + (" Dashed black: the scripted baseline's mean on the evaluation seeds."
                  if baseline else ""))
        if ok:
            _save(fig, out / file)
            figs.append(FigureEntry(file, cap))
        else:
            figs.append(FigureEntry(file, cap, f"skipped: no finite reward_{part} values in metrics.csv"))

    fig, axes = _new_figure(3, (7.5, 8.5))
    ok = False
    for ax, (col, title, key) in zip(axes, [
            ("collisions", "Agent-agent collisions", "collisions_per_1000"),
            ("obstacle_hits", "Agent-obstacle hits", "obstacle_hits_per_1000"),
            ("lost_links", "Lost formation links", "lost_links_per_1000")], strict=True):
        ok |= panel(ax, col, "events per 1000 episodes", title, scale=1000.0, ref=ref(key),
                    clip=(0.0, math.inf))
    axes[-1].set_xlabel(f"episode ({wtxt})")
    cap = (f"Collisions, obstacle hits and lost links per 1000 training episodes (window mean of the "
           f"per-episode count x 1000; {wtxt}). {band}"
           + (" Dashed black: scripted baseline on the evaluation seeds." if baseline else ""))
    if ok:
        _save(fig, out / "rates.png")
        figs.append(FigureEntry("rates.png", cap))
    else:
        figs.append(FigureEntry("rates.png", cap, "skipped: no event counts in metrics.csv"))

    fig, axes = _new_figure(2, (7.5, 6.2))
    ok = panel(axes[0], "success", "fraction of episodes", "Success (in formation, no collision, no hit)",
               ref=ref("success_rate"), clip=(0.0, 1.0))
    ok |= panel(axes[1], "in_formation", "fraction of episodes", "In formation at the last step",
                ref=ref("in_formation_rate"), clip=(0.0, 1.0))
    for ax in axes:
        ax.set_ylim(-0.03, 1.03)
    axes[-1].set_xlabel(f"episode ({wtxt})")
    cap = (f"Fraction of training episodes ending with every agent in its slot and no collision or "
           f"obstacle hit (success), and with every agent in its slot (in formation); {wtxt}. {band}")
    if ok:
        _save(fig, out / "success.png")
        figs.append(FigureEntry("success.png", cap))
    else:
        figs.append(FigureEntry("success.png", cap, "skipped: no success / in_formation values in metrics.csv"))
    return figs


def _aligned(rs: list[Run], table: Callable[[Run], dict[str, np.ndarray] | None], xcol: str,
             prefix: str, per_agent: bool = True) -> tuple[np.ndarray, list[np.ndarray]]:
    """x values common to all runs of a group and each run's agent-mean of ``prefix`` there
    (with ``per_agent=False``, the column ``prefix`` itself). Where the runs share no x value
    (validations on different schedules), each run is interpolated linearly onto the first
    run's x values inside the range every run covers, rather than matched by position."""
    rows: list[tuple[np.ndarray, np.ndarray]] = []
    for r in rs:
        t = table(r)
        if t is None or xcol not in t:
            continue
        y = r.agent_mean(t, prefix) if per_agent else t.get(prefix)
        if y is not None:
            rows.append((t[xcol], y))
    if not rows:
        return np.empty(0), []
    common = rows[0][0]
    for x, _ in rows[1:]:
        common = np.intersect1d(common, x)
    if common.size == 0:  # different schedules: interpolate where every run has values
        lo, hi = max(float(x.min()) for x, _ in rows), min(float(x.max()) for x, _ in rows)
        grid = rows[0][0][(rows[0][0] >= lo) & (rows[0][0] <= hi)]
        out = []
        for x, y in rows:
            order = np.argsort(x, kind="stable")
            out.append(np.interp(grid, x[order], np.asarray(y, dtype=float)[order]))
        return grid, out
    ys = []
    for x, y in rows:
        _, first = np.unique(x, return_index=True)
        lookup = dict(zip(x[first], y[first], strict=True))
        ys.append(np.array([lookup[v] for v in common]))
    return common, ys


def _bias_figure(runs: list[Run], labels: list[str], colors: dict[str, str], out: Path,
                 summary: list[str]) -> FigureEntry:
    file = "overestimation.png"
    algos = {r.label: r.algo for r in runs}
    nseeds = max((sum(r.label == lab and r.bias is not None for r in runs) for lab in labels), default=0)
    cap = ("Overestimation, measured: the critic's estimate Q_i(x, mu(x)) (solid; for MATD3 its first "
           "critic, which the headline below uses; MATD3's min over its "
           "two critics, or a custom learner's bootstrapped value, dashed) against the discounted Monte Carlo return actually obtained from the "
           "same states by the deterministic policy (dotted), both averaged over agents and visited "
           "states; lower panel: bias = Q - MC return (above zero = overestimation; MATD3's "
           f"min-critic bias dashed). {_band_text(nseeds)}")
    fig, (ax, bx) = _new_figure(2, (7.5, 7.0))
    drew = False
    for lab in labels:
        rs = [r for r in runs if r.label == lab]
        tb = lambda r: r.bias
        x, q = _aligned(rs, tb, "episode", "q")
        xq, qmin = _aligned(rs, tb, "episode", "q_min")
        if list(xq) != list(x):  # a bias.csv without q_min (hand-made): no min-critic lines
            qmin = []
        _, mc = _aligned(rs, tb, "episode", "mc_return")
        if not q or not mc:
            continue
        c = colors[lab]
        drew |= _draw_band(ax, x, q, c, f"{lab}: Q", marker="o")
        twin = algos[lab] == "matd3" or (qmin and not np.allclose(_stack(qmin), _stack(q), equal_nan=True))
        # q_min logs what the TD target bootstraps from: the min over critics, or a custom
        # learner's own target_value
        tq = "bootstrapped Q" if ":" in algos[lab] else "min-critic Q"
        if twin and qmin:
            _draw_band(ax, x, qmin, c, f"{lab}: {tq}", linestyle="--")
        _draw_band(ax, x, mc, c, f"{lab}: MC return", linestyle=":", marker="s")
        qs, ms = _stack(q), _stack(mc)
        t = min(qs.shape[1], ms.shape[1])
        bias = [b for b in qs[:, :t] - ms[:, :t]]
        _draw_band(bx, x, bias, c, f"{lab}: Q - MC", marker="o")
        if twin and qmin:
            qm = _stack(qmin)
            t2 = min(t, qm.shape[1])
            _draw_band(bx, x, [b for b in qm[:, :t2] - ms[:, :t2]], c, f"{lab}: {tq} - MC",
                       linestyle="--")
        # headline: each seed's mean bias over the last quarter of its own measurements, as
        # the evaluation table's critic_bias row and compare take it (the curves above stop
        # at the shortest seed)
        own = [(r.bias, len(r.bias["episode"])) for r in rs
               if r.bias is not None and len(r.bias.get("episode", ())) > 0]
        tails = np.array([critic_bias(b) for b, _ in own], dtype=float)
        counts = sorted({n for _, n in own})
        span = (f"the last {tail_length(counts[0])} of {counts[0]} measurements" if len(counts) == 1
                else "the last quarter of each seed's measurements (" + ", ".join(
                    f"{tail_length(n)} of {n}" for n in counts) + ")")
        line = f"{lab}: mean bias (Q - MC return) over {span} = {np.nanmean(tails):+.3g}"
        if len(tails) > 1:
            _, lo, hi = seed_band(tails[:, None])
            line += (f" [95% t-interval over {len(tails)} seeds: {lo[0]:+.3g}, {hi[0]:+.3g}; "
                     "per seed: " + ", ".join(f"{v:+.3g}" for v in tails) + "]")
        summary.append(line)
    if not drew:
        fig.clear()
        return FigureEntry(file, cap, "skipped: no rows in any run's bias.csv")
    for a in (ax, bx):
        a.axhline(0.0, color="gray", linewidth=0.8)
        a.grid(alpha=0.3)
        _legend(a, fontsize=7, ncol=2)
    ax.set_title("Critic estimate vs Monte Carlo return")
    ax.set_ylabel("discounted return\n(mean over agents and states)")
    bx.set_title("Bias = Q - MC return (> 0: overestimation)")
    bx.set_ylabel("bias (return units)")
    bx.set_xlabel("training episode at measurement")
    _save(fig, out / file)
    return FigureEntry(file, cap)


VAL_PANELS = (
    # (val.csv column, panel title, y label, clip)
    ("success", "Success (in formation, no collision, no hit)", "fraction of episodes", (0.0, 1.0)),
    ("in_formation", "In formation at the goal", "fraction of episodes", (0.0, 1.0)),
    ("reward_total", "Return", "reward per episode\n(sum over steps, mean over agents)",
     (-math.inf, math.inf)),
)


def _best_row(run: Run) -> int | None:
    """The val.csv row of the validation run's best.pt records: where a best.pt exists, the row
    of its own episode (None when a resume threw that validation's row away, with the stretch
    it was in); else the last row marked best (a run whose best.pt is gone)."""
    val = run.val
    if val is None or "episode" not in val:
        return None
    if run.best_episode is not None:
        rows = np.flatnonzero(val["episode"] == run.best_episode)
        return int(rows[-1]) if rows.size else None
    if "best" in val and val["best"].any():
        return int(np.flatnonzero(val["best"] > 0)[-1])
    return None


def _validation_figure(runs: list[Run], labels: list[str], colors: dict[str, str], out: Path
                       ) -> FigureEntry | None:
    """The val.csv curves; None (no section) when no run has one (runs made before validation,
    or with ``val_episodes=0``)."""
    if all(r.val is None for r in runs):
        return None
    file = "validation.png"
    nseeds = max((sum(r.label == lab and r.val is not None for r in runs) for lab in labels), default=0)
    cap = ("The greedy policy (no exploration noise) on the same validation episodes at every "
           "validation (val.csv; seed val_seed, not the evaluation's), against the training "
           "episodes so far; open circles: the validation each run kept as checkpoints/best.pt. "
           + _band_text(nseeds))
    # the panels some run has values for: a PettingZoo run validates its return only
    panels = [p for p in VAL_PANELS
              if any(r.val is not None and p[0] in r.val and np.isfinite(r.val[p[0]]).any() for r in runs)]
    if not panels:
        return FigureEntry(file, cap, "skipped: no run has a val.csv with rows")
    fig, axes = _new_figure(len(panels), (7.5, max(3.2, 8.5 * len(panels) / len(VAL_PANELS))))
    drew = False
    for lab in labels:
        rs = [r for r in runs if r.label == lab and r.val is not None]
        for ax, (col, _, _, clip) in zip(axes, panels, strict=True):
            x, ys = _aligned(rs, lambda r: r.val, "episode", col, per_agent=False)
            drew |= _draw_band(ax, x, ys, colors[lab], lab, marker="o", clip=clip)
            for r in rs:  # the best.pt of each run, at the validation it records
                assert r.val is not None
                i = _best_row(r)
                if i is not None and col in r.val:
                    ax.plot(r.val["episode"][i], r.val[col][i], marker="o", markersize=8,
                            markerfacecolor="none", color=colors[lab], linestyle="none")
    if not drew:
        fig.clear()
        return FigureEntry(file, cap, "skipped: no run has a val.csv with rows")
    for ax, (_, title, ylabel, clip) in zip(axes, panels, strict=True):
        if clip == (0.0, 1.0):
            ax.set_ylim(-0.03, 1.03)
        ax.set_title(title)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    _legend(axes[0])
    axes[-1].set_xlabel("training episode at validation")
    _save(fig, out / file)
    return FigureEntry(file, cap)


def _has_spread(r: Run) -> bool:
    """Whether a run logged its target critics' spread with more than one critic (runs made
    before it was logged have no, or empty, ``target_spread_*`` columns; MADDPG's is 0)."""
    y = r.agent_mean(r.updates, "target_spread")
    return y is not None and bool(np.isfinite(y).any() and np.nanmax(y) > 0)


def _loss_figure(runs: list[Run], labels: list[str], colors: dict[str, str], out: Path) -> FigureEntry:
    file = "losses.png"
    nseeds = max((sum(r.label == lab and r.updates is not None for r in runs) for lab in labels), default=0)
    spread = any(_has_spread(r) for r in runs)
    cap = ("Critic loss (TD error, importance-weighted, mean over agents; MATD3's is the sum over its "
           "two critics, so about twice a MADDPG critic's at equal errors; log scale when positive) and "
           "the critic's mean Q on the sampled minibatch"
           + ("; bottom: how far the target critics disagree where the TD target bootstraps, "
              "max_k Q'_k - min_k Q'_k at (x', a') averaged over the minibatch and the agents (the "
              "most the minimum can lower a target below the other critics)" if spread else "")
           + ", against the number of updates. " + _band_text(nseeds))
    fig, axes = _new_figure(3 if spread else 2, (7.5, 9.0 if spread else 6.5))
    ax, bx = axes[0], axes[1]
    drew = False
    positive = True
    for lab in labels:
        rs = [r for r in runs if r.label == lab]
        tu = lambda r: r.updates
        x, loss = _aligned(rs, tu, "update", "critic_loss")
        if loss:
            drew |= _draw_band(ax, x, loss, colors[lab], lab)
            positive &= bool(np.nanmin(_stack(loss)) > 0)
        x, q = _aligned(rs, tu, "update", "q_mean")
        if q:
            drew |= _draw_band(bx, x, q, colors[lab], lab)
        twin = [r for r in rs if _has_spread(r)]
        if spread and twin:
            x, sp = _aligned(twin, tu, "update", "target_spread")
            _draw_band(axes[2], x, sp, colors[lab], lab, clip=(0.0, math.inf))
    if not drew:
        fig.clear()
        return FigureEntry(file, cap, "skipped: no rows in any run's updates.csv")
    if positive:
        ax.set_yscale("log")
    ax.set_title("Critic loss")
    ax.set_ylabel("critic loss (squared return units)")
    bx.set_title("Mean Q on the minibatch")
    bx.set_ylabel("Q (return units)")
    if spread:
        axes[2].set_title("Target critics' spread at the TD targets")
        axes[2].set_ylabel("max - min over critics\n(return units)")
    axes[-1].set_xlabel("update (gradient steps per agent)")
    for a in axes:
        a.grid(alpha=0.3)
        _legend(a)
    _save(fig, out / file)
    return FigureEntry(file, cap)


