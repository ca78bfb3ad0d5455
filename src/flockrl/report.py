"""``flockrl report``: training curves, overestimation bias, evaluation table and GIFs of run folders.

:func:`make_report` reads the run folders written by :mod:`flockrl.train`, groups the runs that
differ only in their seed, draws the paper's section VI figures (per-reward-part training
curves, collision / obstacle-hit / lost-link rates per 1000 episodes, success) plus the measured
overestimation bias and the critic losses, evaluates every run and the two reference policies
(scripted baseline, random actions) on the same held-out seeds, and writes ``report.md``.

Curves are means over non-overlapping windows of episodes; a group with several seeds is drawn
as the mean over seeds with a 95% Student-t interval of that mean (shaded).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import re
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flockrl.algos import algo_label
from flockrl.envs.flocking import PARTS
from flockrl.runlog import atomic_write_bytes, read_csv

# fields of config.yaml that do not make two runs different experiments: the seed, where the
# run computed, and what it wrote besides its learning (progress, logs, checkpoints)
IGNORED_FIELDS = {("train", "seed"), ("train", "device"), ("train", "progress"),
                  ("train", "tensorboard"), ("train", "log_updates_every"),
                  ("train", "checkpoint_every"), ("train", "keep_checkpoints"),
                  ("train", "checkpoint_buffer"), ("train", "val_every"),
                  ("train", "val_episodes"), ("train", "val_seed"), ("train", "best_metric")}
ALGO_COLORS = {"matd3": "tab:blue", "maddpg": "tab:orange"}
PALETTE = ["tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
           "tab:cyan", "tab:gray"]
DPI = 120
BASELINE_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.0, "alpha": 0.7}

# two-sided 95% Student-t quantiles t_{0.975, df} for df <= 30 (scipy is not a runtime dependency)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t975(df: int) -> float:
    """t_{0.975, df}: tabulated up to df = 30, Cornish-Fisher expansion beyond (error < 1e-4)."""
    if df < 1:
        return math.nan
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)

# ---------------------------------------------------------------------------------- helpers
def metric_range(key: str) -> tuple[float, float]:
    """The possible range of an evaluation metric: [0, 1] for fractions, [0, inf) for counts
    and distances, unbounded for rewards."""
    if key.endswith("_rate") or key.startswith("episodes_with"):
        return 0.0, 1.0
    if key.endswith(("_per_1000", "distance")):
        return 0.0, math.inf
    return -math.inf, math.inf


def seed_table(groups: dict[str, list[dict[str, Any]]], keys: Sequence[str]) -> str:
    """A Markdown table over seeds: one column per group, one row per metric of ``keys``.

    Args:
        groups: label -> the eval.json results of the group's runs (one per training seed).
        keys: the metrics (each result's ``[k]["mean"]`` is the run's evaluation mean).

    Cells: the mean over seeds of the runs' evaluation means [95% Student-t interval of that
    mean over seeds (:func:`seed_band`), cut to the metric's :func:`metric_range`]; a group of
    one seed gets no interval.
    """
    names = list(groups)
    def head(n: str) -> str:
        k = len(groups[n])
        return f"{n} ({k} seed{'s' if k != 1 else ''})"

    lines = ["| metric | " + " | ".join(head(n) for n in names) + " |",
             "|---|" + "---|" * len(names)]
    for k in keys:
        cells = []
        for n in names:
            mean, lo, hi = seed_band(np.array([[e[k]["mean"]] for e in groups[n]], dtype=np.float64))
            low, high = metric_range(k)
            cells.append(f"{mean[0]:.3g}" if len(groups[n]) < 2 else
                         f"{mean[0]:.3g} [{np.clip(lo[0], low, high):.3g}, {np.clip(hi[0], low, high):.3g}]")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def windowed(x: Sequence[float] | np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Means of ``x`` over consecutive, non-overlapping windows of ``window`` items.

    ``x[k]`` is taken to be episode ``k + 1``. Returns ``(centers, means)``: the mean episode
    number and the mean value (NaNs ignored; NaN where a window is all NaN) of every complete
    window. An incomplete last window is dropped, unless there is no complete one: then the
    single window holds all of ``x``. Empty ``x`` gives two empty arrays.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        return np.empty(0), np.empty(0)
    n = a.size // window
    if n == 0:
        blocks = a[None, :]
        idx = np.arange(1, a.size + 1, dtype=float)[None, :]
    else:
        blocks = a[: n * window].reshape(n, window)
        idx = np.arange(1, n * window + 1, dtype=float).reshape(n, window)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows
        means = np.nanmean(blocks, axis=1)
    return idx.mean(1), means


def seed_band(curves: Sequence[Sequence[float]] | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds and its 95% Student-t interval, point by point.

    Args:
        curves: (S, T) values of S seeds (equal lengths; NaN = missing).

    Returns:
        ``(mean, lo, hi)``, each (T,): mean +- t_{0.975, n-1} * sd / sqrt(n) with n the seeds
        that have a value there (sd with ddof=1); lo = hi = mean where n < 2.
    """
    c = np.asarray(curves, dtype=float)
    if c.ndim == 1:
        c = c[None, :]
    if c.ndim != 2:
        raise ValueError(f"curves must be (seeds, points), got shape {c.shape}")
    n = np.sum(~np.isnan(c), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(c, axis=0)
        sd = np.where(n >= 2, np.nanstd(c, axis=0, ddof=1) if c.shape[0] >= 2 else 0.0, 0.0)
    t = np.array([t975(int(k) - 1) if k >= 2 else 0.0 for k in n])
    half = np.where(n >= 2, t * sd / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, mean - half, mean + half


def _load_config(run: Path) -> dict[str, Any]:
    path = Path(run) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"run folder {run} has no config.yaml (is it a flockrl run folder?)")
    data = yaml.safe_load(path.read_text())
    if not isinstance(data, dict) or not isinstance(data.get("train"), dict):
        raise ValueError(f"{path}: expected a mapping with 'train' (and 'env')")
    data.setdefault("env", {})
    return _with_defaults(data)


def _with_defaults(cfg: dict[str, Any]) -> dict[str, Any]:
    """``cfg`` with the fields its config.yaml lacks filled in as the run trained with them: a
    field added after the run was saved has the package default (or, for the few fields whose
    default has changed since, ``flockrl.train.LEGACY_DEFAULTS``), as ``load_run_config`` reads
    it. Runs saved before and after a field was added then group together."""
    from flockrl.config import FlockingConfig
    from flockrl.train import LEGACY_DEFAULTS, TrainConfig

    train = {**dataclasses.asdict(TrainConfig()), **LEGACY_DEFAULTS, **cfg["train"]}
    env = {**dataclasses.asdict(FlockingConfig()), **(cfg.get("env") or {})}
    return {**cfg, "train": train, "env": env}


def _flatten(cfg: dict[str, Any]) -> dict[tuple[str, str], Any]:
    out = {}
    for section in ("train", "env"):
        for k, v in (cfg.get(section) or {}).items():
            out[(section, k)] = v
    return out


def _defaults() -> dict[tuple[str, str], str]:
    """The package defaults of every config field, flattened like :func:`_flatten` and as JSON."""
    from flockrl.config import FlockingConfig
    from flockrl.train import TrainConfig

    cfg = {"train": dataclasses.asdict(TrainConfig()), "env": dataclasses.asdict(FlockingConfig())}
    return {f: json.dumps(v, default=str) for f, v in _flatten(cfg).items()}


def _reference_value(values: list[str], default: str | None) -> str | None:
    """The value a group is *not* labelled with (JSON strings): the strictly most common one;
    on a tie, the package default if it is among the tied; otherwise None (every group shows
    the field: a grid's values are equally common, and none is the plain algorithm)."""
    counts = {v: values.count(v) for v in values}
    top = max(counts.values())
    tied = [v for v, c in counts.items() if c == top]
    if len(tied) == 1:
        return tied[0]
    return default if default in tied else None


def _source_run(init_from: str) -> Path | None:
    """The run folder that a ``TrainConfig.init_from`` value names (a run folder or one of its
    checkpoints; relative paths as typed, i.e. from the working directory), if it has a
    config.yaml."""
    path = Path(init_from)
    if path.suffix == ".pt" and path.parent.name == "checkpoints":
        path = path.parent.parent
    return path if (path / "config.yaml").is_file() else None


def _source_config(cfg: dict[str, Any], depth: int) -> dict[str, Any] | None:
    """The config of the run whose learner ``cfg``'s run started from (``train.init_from``),
    or None when it has none, the source cannot be read, or ``depth`` links were followed
    already (32: a guard against a cycle of links)."""
    source = str(cfg["train"].get("init_from") or "")
    src = _source_run(source) if source and depth < 32 else None
    return None if src is None else _load_config(src)


def _with_lineage(cfg: dict[str, Any], depth: int = 0) -> dict[str, Any]:
    """``cfg`` with ``train.init_from`` replaced by ``{"stage": n, "from": <the source's group
    key>}`` when the source run can be read: the stages of a curriculum then group across seeds
    (their init_from paths differ per seed) and apart from each other (their configs may be
    equal). An unreadable source keeps the path."""
    source = _source_config(cfg, depth)
    if source is None:
        return cfg
    parent = _with_lineage(source, depth + 1)
    init = parent["train"].get("init_from")
    stage = (init["stage"] if isinstance(init, dict) else 1) + 1
    return {**cfg, "train": {**cfg["train"],
                             "init_from": {"stage": stage, "from": _group_key(parent)}}}


def _group_key(cfg: dict[str, Any]) -> str:
    flat = {f"{s}.{k}": v for (s, k), v in _flatten(cfg).items() if (s, k) not in IGNORED_FIELDS}
    return json.dumps(flat, sort_keys=True, default=str)


def _short(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _field_label(name: str, value: Any) -> str:
    """``name=value`` in a group label; ``init_from`` reads "stage N" (:func:`_with_lineage`),
    and "stage 1" where it is empty."""
    if isinstance(value, dict) and "stage" in value:
        return f"stage {value['stage']}"
    if name.endswith("init_from") and not value:
        return "stage 1"
    return f"{name}={_short(value)}"


def _env_heading(cfg: Any, all_cfgs: Sequence[Any]) -> str:
    """"N = 5 agents, M = 10 obstacles", plus every other FlockingConfig field in which the
    report's env configs differ (e.g. "penalty_value = 1" for a curriculum's soft stage)."""
    rows = [dataclasses.asdict(c) for c in all_cfgs]
    mine = dataclasses.asdict(cfg)
    other = [f"{f} = {_short(mine[f])}" for f in mine
             if f not in ("n_agents", "n_obstacles") and len({json.dumps(r[f]) for r in rows}) > 1]
    return ", ".join([f"N = {cfg.n_agents} agents, M = {cfg.n_obstacles} obstacles", *other])


def group_runs(run_dirs: Sequence[Path | str]) -> dict[str, list[Path]]:
    """Runs whose config.yaml agree except for the :data:`IGNORED_FIELDS` (seed, device, progress,
    logging and checkpointing), fields a config lacks counting as the package default.

    Labels are the algorithm in upper case ("MATD3"); when two groups share an algorithm, the
    fields on which they differ are appended, e.g. "MATD3 (lr_actor=0.001)"; with three or
    more, each group shows only the fields where it departs from the value most groups share,
    e.g. "MATD3" and "MATD3 (per=False)" in an ablation. Where values are equally common (a
    grid), the package default is the one left unnamed, and where no default is among them
    every group names the field. The stages of a curriculum (runs started with ``init_from``
    from another run's learner) group across seeds and are labelled "stage N". Groups keep the
    order of their first run; runs inside a group are sorted by seed.

    Raises:
        FileNotFoundError naming the folder when a run has no config.yaml.
    """
    groups: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
    seen: set[Path] = set()
    for r in run_dirs:
        run = Path(r)
        if run.resolve() in seen:
            continue
        seen.add(run.resolve())
        cfg = _with_lineage(_load_config(run))
        groups.setdefault(_group_key(cfg), []).append((run, cfg))

    by_algo: dict[str, list[str]] = {}
    for key, members in groups.items():
        by_algo.setdefault(str(members[0][1]["train"].get("algo", "?")), []).append(key)
    labels: dict[str, str] = {}
    for algo, keys in by_algo.items():
        if len(keys) == 1:
            labels[keys[0]] = algo_label(algo)
            continue
        flats = {k: _flatten(groups[k][0][1]) for k in keys}
        fields = sorted({f for fl in flats.values() for f in fl} - IGNORED_FIELDS)
        differing = [f for f in fields if len({json.dumps(fl.get(f), default=str)
                                                for fl in flats.values()}) > 1]
        names = {f: f[1] if sum(g[1] == f[1] for g in differing) == 1 else f"{f[0]}.{f[1]}"
                 for f in differing}
        # Two groups: name both by every field they differ in. More (an ablation, a grid):
        # name each group only by where it departs from a field's reference value
        # (_reference_value), so a one-at-a-time ablation reads "MATD3", "MATD3 (per=False)", ...
        # and a grid over n_obstacles "MATD3 (n_obstacles=0)", ..., "MATD3" for the default 10.
        common: dict[tuple[str, str], str | None] = {}
        if len(keys) > 2:
            defaults = _defaults()
            for f in differing:
                values = [json.dumps(flats[k].get(f), default=str) for k in keys]
                common[f] = _reference_value(values, defaults.get(f))
        for k in keys:
            shown = [f for f in differing
                     if common.get(f) != json.dumps(flats[k].get(f), default=str)]
            desc = ", ".join(_field_label(names[f], flats[k].get(f)) for f in shown)
            labels[k] = f"{algo_label(algo)} ({desc})" if desc else algo_label(algo)

    def seed_of(item: tuple[Path, dict[str, Any]]) -> tuple[Any, str]:
        s = item[1]["train"].get("seed", 0)
        return (s if isinstance(s, (int, float)) else 0, str(item[0]))

    return {labels[k]: [p for p, _ in sorted(m, key=seed_of)] for k, m in groups.items()}


def training_window(n_episodes: int) -> int:
    """Episodes per averaging window: 1000, fewer for short runs (about 20 points at least)."""
    return min(1000, max(1, n_episodes // 20))


# ---------------------------------------------------------------------------------- data
@dataclasses.dataclass
class Run:
    path: Path
    config: dict[str, Any]
    label: str
    metrics: dict[str, np.ndarray] | None
    updates: dict[str, np.ndarray] | None
    bias: dict[str, np.ndarray] | None
    val: dict[str, np.ndarray] | None = None
    eval: dict[str, Any] | None = None
    eval_note: str | None = None

    @property
    def algo(self) -> str:
        return str(self.config["train"].get("algo", "?"))

    @property
    def seed(self) -> Any:
        return self.config["train"].get("seed", "?")

    @property
    def name(self) -> str:
        return f"{self.label} s{self.seed}"

    @property
    def n_agents(self) -> int:
        return int(self.config["env"].get("n_agents", 0))

    def agent_mean(self, table: dict[str, np.ndarray] | None, prefix: str) -> np.ndarray | None:
        """Mean over agents of the columns ``<prefix>_<i>``."""
        if table is None:
            return None
        cols = sorted((int(k.rsplit("_", 1)[1]), v) for k, v in table.items()
                      if k.startswith(prefix + "_") and k[len(prefix) + 1:].isdigit())
        if not cols:
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(np.stack([v for _, v in cols]), axis=0)


def _read_table(path: Path) -> dict[str, np.ndarray] | None:
    """A run's CSV as arrays, or None when missing, unreadable or without rows."""
    if not path.is_file():
        return None
    try:
        cols = read_csv(path)
    except (StopIteration, ValueError, OSError):
        return None
    if not cols or not next(iter(cols.values())):
        return None
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def _load_runs(groups: dict[str, list[Path]]) -> list[Run]:
    runs = []
    for label, paths in groups.items():
        for p in paths:
            runs.append(Run(p, _load_config(p), label, _read_table(p / "metrics.csv"),
                            _read_table(p / "updates.csv"), _read_table(p / "bias.csv"),
                            _read_table(p / "val.csv")))
    return runs


def _colors(labels: Sequence[str], algos: dict[str, str]) -> dict[str, str]:
    """matd3 tab:blue, maddpg tab:orange (first group of each); the rest from PALETTE."""
    out: dict[str, str] = {}
    used: set[str] = set()
    spare = iter(PALETTE * (1 + len(labels) // len(PALETTE)))
    for lab in labels:
        c = ALGO_COLORS.get(algos[lab])
        if c is None or c in used:
            c = next(spare)
        out[lab] = c
        used.add(c)
    return out


# ---------------------------------------------------------------------------------- evaluation
def _eval_ok(res: dict[str, Any] | None, episodes: int, seed: int) -> bool:
    from flockrl.evaluate import EVAL_KEYS

    if not isinstance(res, dict):
        return False
    return (res.get("episodes") == episodes and res.get("seed", seed) == seed
            and all(k in res for k in EVAL_KEYS))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _env_class(run: Run) -> Any:
    """The flocking env class of a run (FlockingEnv or the subclass its config names), or None
    for a run on a PettingZoo env or on a class that cannot be imported here."""
    from flockrl.evaluate import env_class_of

    try:
        return env_class_of(run.config["train"].get("env", "flocking"))
    except ValueError:
        return None


def _run_eval(run: Run, episodes: int, seed: int) -> None:
    from flockrl.evaluate import evaluate

    path = run.path / "eval.json"
    res = _read_json(path) if path.is_file() else None
    if _eval_ok(res, episodes, seed):
        ck = [run.path / "checkpoints" / n for n in ("final.pt", "latest.pt")]
        newest = max((c.stat().st_mtime for c in ck if c.is_file()), default=-math.inf)
        if newest <= path.stat().st_mtime:  # not trained further since
            run.eval = res
            return
    if _env_class(run) is None:
        run.eval_note = (f"trained on {run.config['train']['env']!r}, which is not a flocking env "
                         "importable here: not evaluated")
        return
    try:
        run.eval = evaluate(run.path, episodes=episodes, seed=seed)
    except (FileNotFoundError, ValueError) as exc:
        run.eval_note = f"not evaluated: {exc}"


# ---------------------------------------------------------------------------------- figures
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
    "in the x-axis label.")
PART_TITLES = {"goal": "destination (goal) reward", "comm": "connection (comm) reward",
               "obstacle": "obstacle-avoidance reward", "separation": "collision-avoidance "
               "(separation) reward", "total": "cumulative (total) reward"}


@dataclasses.dataclass
class FigureEntry:
    file: str
    caption: str
    note: str | None = None  # set when skipped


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
    (with ``per_agent=False``, the column ``prefix`` itself)."""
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
    if common.size == 0:  # different schedules: fall back on position
        return rows[0][0], [y for _, y in rows]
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
    cap = ("Overestimation, measured: the critic's estimate Q_i(x, mu(x)) (solid; MATD3's min over its "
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
        _, qmin = _aligned(rs, tb, "episode", "q_min")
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
        # headline: mean bias over the last quarter of the measurements
        per_seed = np.stack(bias)  # (seeds, measurements)
        n_tail = max(1, per_seed.shape[1] // 4)
        tails = np.nanmean(per_seed[:, -n_tail:], axis=1)  # each seed's headline
        line = (f"{lab}: mean bias (Q - MC return) over the last {n_tail} of {per_seed.shape[1]} "
                f"measurements = {np.nanmean(tails):+.3g}")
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
    fig, axes = _new_figure(len(VAL_PANELS), (7.5, 8.5))
    drew = False
    for lab in labels:
        rs = [r for r in runs if r.label == lab and r.val is not None]
        for ax, (col, _, _, clip) in zip(axes, VAL_PANELS, strict=True):
            x, ys = _aligned(rs, lambda r: r.val, "episode", col, per_agent=False)
            drew |= _draw_band(ax, x, ys, colors[lab], lab, marker="o", clip=clip)
            for r in rs:  # the best.pt of each run
                assert r.val is not None
                if "best" in r.val and col in r.val and r.val["best"].any():
                    i = int(np.flatnonzero(r.val["best"] > 0)[-1])
                    ax.plot(r.val["episode"][i], r.val[col][i], marker="o", markersize=8,
                            markerfacecolor="none", color=colors[lab], linestyle="none")
    if not drew:
        fig.clear()
        return FigureEntry(file, cap, "skipped: no run has a val.csv with rows")
    for ax, (_, title, ylabel, clip) in zip(axes, VAL_PANELS, strict=True):
        if clip == (0.0, 1.0):
            ax.set_ylim(-0.03, 1.03)
        ax.set_title(title)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    _legend(axes[0])
    axes[-1].set_xlabel("training episode at validation")
    _save(fig, out / file)
    return FigureEntry(file, cap)


def _loss_figure(runs: list[Run], labels: list[str], colors: dict[str, str], out: Path) -> FigureEntry:
    file = "losses.png"
    nseeds = max((sum(r.label == lab and r.updates is not None for r in runs) for lab in labels), default=0)
    cap = ("Critic loss (TD error, importance-weighted, mean over agents; log scale when positive) and "
           "the critic's mean Q on the sampled minibatch, against the number of updates. "
           + _band_text(nseeds))
    fig, (ax, bx) = _new_figure(2, (7.5, 6.5))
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
    if not drew:
        fig.clear()
        return FigureEntry(file, cap, "skipped: no rows in any run's updates.csv")
    if positive:
        ax.set_yscale("log")
    ax.set_title("Critic loss")
    ax.set_ylabel("critic loss (squared return units)")
    bx.set_title("Mean Q on the minibatch")
    bx.set_ylabel("Q (return units)")
    bx.set_xlabel("update (gradient steps per agent)")
    for a in (ax, bx):
        a.grid(alpha=0.3)
        _legend(a)
    _save(fig, out / file)
    return FigureEntry(file, cap)


# ---------------------------------------------------------------------------------- stages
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
    """Episodes configured for a run plus those of the runs its learner was started from
    (``init_from``, followed on disk); a source that cannot be read adds nothing."""
    own = float(cfg["train"].get("episodes") or 0)
    source = _source_config(cfg, depth)
    return own if source is None else own + _episodes_in_all(source, depth + 1)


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

    # one colour and one legend entry per chain: the algorithm's where it has one chain
    algo_of = {r.label: r.algo for r in runs}
    chain_algos = [algo_of[t] for t in roots]
    unique = {t: chain_algos.count(algo_of[t]) == 1 for t in roots}
    chain_color = {t: ALGO_COLORS.get(algo_of[t], colors[t]) if unique[t] else colors[t]
                   for t in roots}
    chain_name = {t: (algo_label(algo_of[t]) if unique[t] else t)
                  + (f" (mean of {nseeds} seeds)" if nseeds > 1 else "") for t in roots}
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
    axes[-1].set_xlabel("episodes trained in all, this stage and the stages before it"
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


# ---------------------------------------------------------------------------------- GIFs
def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", name).strip("_")


def _gifs(runs: list[Run], envs: list[tuple[Any, Any]], out: Path, seed: int, notes: list[str]
          ) -> list[tuple[str, str]]:
    """One GIF per run and one of the baseline per ``(env class, FlockingConfig)`` of ``envs``."""
    from flockrl.evaluate import load_learner, make_policy
    from flockrl.render import record_episode

    gifs: list[tuple[str, str]] = []
    for r in runs:
        if (env_class := _env_class(r)) is None:
            continue
        name = f"{_safe(r.label)}-s{r.seed}.gif"
        try:
            learner, env_cfg, _, _ = load_learner(r.path)
            m = record_episode(env_class(env_cfg, num_envs=1), make_policy("learned", env_cfg, learner),
                               out / name, seed=seed)
        except (FileNotFoundError, ValueError) as exc:
            notes.append(f"no GIF for `{r.path}`: {exc}")
            continue
        gifs.append((name, (f"{r.name}: one deterministic evaluation episode (seed {seed}); "
                            f"return {m['return']:.1f}, {m['collisions']} collisions, "
                            f"{m['obstacle_hits']} obstacle hits, {m['agents_in_slot']}/"
                            f"{env_cfg.n_agents} agents in their slot at the end.")))
    for k, (env_class, env_cfg) in enumerate(envs):
        name = "baseline.gif" if len(envs) == 1 else f"baseline-{k + 1}.gif"
        m = record_episode(env_class(env_cfg, num_envs=1), make_policy("baseline", env_cfg),
                           out / name, seed=seed)
        gifs.append((name, (f"Scripted potential-field baseline (N = {env_cfg.n_agents}, M = "
                            f"{env_cfg.n_obstacles}), same seed {seed}; "
                            f"return {m['return']:.1f}, {m['collisions']} collisions, "
                            f"{m['obstacle_hits']} obstacle hits.")))
    return gifs


# ---------------------------------------------------------------------------------- report
def _wall_time(run: Path) -> str:
    p = run / "wall_time.txt"
    try:
        s = float(p.read_text().strip())
    except (OSError, ValueError):
        return "-"
    return f"{s:.0f} s ({s / 60:.1f} min)" if s >= 60 else f"{s:.1f} s"


def _episodes_trained(r: Run) -> str:
    want = r.config["train"].get("episodes", "?")
    got = 0
    if r.metrics is not None and "episode" in r.metrics and len(r.metrics["episode"]):
        got = int(np.nanmax(r.metrics["episode"]))
    elif r.eval is not None and "episodes" in r.eval.get("trained", {}):
        got = int(r.eval["trained"]["episodes"])  # a folder kept without its metrics.csv
    return f"{got} / {want}"


def make_report(runs: Sequence[Path | str], out: Path | str, episodes: int = 1000, gifs: bool = True,
                eval_seed: int = 10_000) -> Path:
    """Figures, evaluation table and GIFs of ``runs`` in ``out``; returns ``out/report.md``.

    Args:
        runs: run folders of :func:`flockrl.train.train`.
        out: the report folder (created).
        episodes: evaluation episodes per policy; a run's eval.json is recomputed when it was
            made with another number of episodes or seed, or before the run's last checkpoint.
        gifs: also write one GIF per run and one of the scripted baseline.
        eval_seed: first evaluation seed (training uses small seeds).

    Raises:
        FileNotFoundError naming the folder when a run has no config.yaml.
    """
    from flockrl.evaluate import EVAL_KEYS, evaluate, format_table
    from flockrl.train import load_run_config

    if not runs:
        raise ValueError("make_report needs at least one run folder")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups = group_runs(runs)
    labels = list(groups)
    loaded = _load_runs(groups)
    algos = {r.label: r.algo for r in loaded}
    colors = _colors(labels, algos)
    notes: list[str] = []

    # ---- evaluation: every run, and the references once per distinct env config
    for r in loaded:
        _run_eval(r, episodes, eval_seed)
        if r.eval_note:
            notes.append(f"`{r.path}`: {r.eval_note}")
    envs: list[tuple[Any, Any]] = []  # distinct (env class, FlockingConfig) of the runs
    run_env: dict[int, int] = {}
    for i, r in enumerate(loaded):
        if (env_class := _env_class(r)) is None:
            continue
        key = (env_class, load_run_config(r.path)[1])
        if key not in envs:
            envs.append(key)
        run_env[i] = envs.index(key)
    env_cfgs = [cfg for _, cfg in envs]
    refs: list[dict[str, dict[str, Any]]] = []
    for k, (env_class, cfg) in enumerate(envs):
        suffix = "" if len(envs) == 1 else f"_{k + 1}"
        refs.append({p: evaluate(None, policy=p, env_cfg=cfg, env_class=env_class, episodes=episodes,
                                 seed=eval_seed, out=out / f"eval_{p}{suffix}.json")
                     for p in ("baseline", "random")})
    baseline_ref = refs[0]["baseline"] if len(refs) == 1 else None

    # ---- figures
    figures = _training_figures(loaded, labels, colors, out, baseline_ref, notes)
    bias_summary: list[str] = []
    figures.append(_bias_figure(loaded, labels, colors, out, bias_summary))
    figures.append(_loss_figure(loaded, labels, colors, out))
    if (val_fig := _validation_figure(loaded, labels, colors, out)) is not None:
        figures.append(val_fig)
    baseline_of: dict[str, dict[str, Any]] = {}  # a group's env is its first run's
    for i, e in run_env.items():
        baseline_of.setdefault(loaded[i].label, refs[e]["baseline"])
    stages = _stages_figure(loaded, labels, colors, out, baseline_of)
    gif_list = _gifs(loaded, envs, out, eval_seed, notes) if gifs else []

    # ---- report.md
    md: list[str] = ["# flockrl report: MATD3 vs MADDPG flocking", ""]
    md += ["## Runs", "", "| group | algo | seed | path | episodes trained / configured | wall time |",
           "|---|---|---|---|---|---|"]
    for r in loaded:
        md.append(f"| {r.label} | {r.algo} | {r.seed} | `{r.path}` | {_episodes_trained(r)} | "
                  f"{_wall_time(r.path)} |")
    md.append("")
    if len(labels) > 1 or any(len(v) > 1 for v in groups.values()):
        ignored = ", ".join(k for s, k in sorted(IGNORED_FIELDS) if k != "seed")
        md.append("Runs with equal config.yaml except for `train.seed` (and the bookkeeping fields "
                  f"{ignored}) form one group, a field missing from an older config.yaml counting "
                  "as the value that run trained with; the figures show one line per group.")
        md.append("")

    md += ["## Training curves", "", BAND_EXPLAINED, ""]
    sections = {"overestimation.png": "## Overestimation bias", "losses.png": "## Critic training",
                "validation.png": "## Validation during training"}
    for f in figures:
        if f.file in sections:
            md += [sections[f.file], ""]
            if f.file == "overestimation.png" and bias_summary and f.note is None:
                md += [f"- {s}" for s in bias_summary] + [""]
        if f.note is None:
            md += [f"![{f.file[:-4]}]({f.file})", "", f"*{f.caption}*", ""]
        else:
            md += [f"*{f.file}: {f.note}.* {f.caption}", ""]

    md += ["## Evaluation", ""]
    if stages is not None:
        md += ["### Along the curriculum", "", f"![{stages.file[:-4]}]({stages.file})", "",
               f"*{stages.caption}*", ""]
    md.append(f"Every policy is run for {episodes} episodes on the same held-out seeds (from "
              f"{eval_seed}); learned policies act without exploration noise. Columns: each run "
              "(group label and training seed), the scripted potential-field baseline, and "
              "uniformly random actions. Cells: mean over evaluation episodes [95% percentile-"
              "bootstrap confidence interval over evaluation episodes]. Rates are per 1000 "
              "episodes; rewards are summed over an episode and averaged over agents; success = "
              "every agent in its slot at the end with no collision and no obstacle hit.")
    md.append("")
    for k, cfg in enumerate(env_cfgs):
        cols: dict[str, Any] = {}
        for i, e in run_env.items():
            if e == k and loaded[i].eval is not None:
                name = loaded[i].name
                cols[name if name not in cols else f"{name} ({loaded[i].path.name})"] = loaded[i].eval
        cols.update(refs[k])
        if len(env_cfgs) > 1:
            named = len({c for c, _ in envs}) > 1  # runs on more than one env class
            md += [f"### {_env_heading(cfg, env_cfgs)}"
                   + (f", env {envs[k][0].__module__}:{envs[k][0].__name__}" if named else ""), ""]
        md += [format_table(cols), ""]  # type: ignore[arg-type]
        seeded: dict[str, list[dict[str, Any]]] = {}
        for i, e in run_env.items():
            if e == k and loaded[i].eval is not None:
                seeded.setdefault(loaded[i].label, []).append(loaded[i].eval)  # type: ignore[arg-type]
        if any(len(v) > 1 for v in seeded.values()):
            md += [("Over seeds: the mean over training seeds of each run's evaluation mean [95% "
                    "Student-t interval of that mean over seeds, cut to the metric's range]. With "
                    "few seeds the interval is wide by construction (t = 12.7 for 2 seeds, 4.30 "
                    "for 3)."), "",
                   seed_table(seeded, EVAL_KEYS), ""]
    if not env_cfgs:
        md += ["*No flocking-env run: nothing evaluated.*", ""]

    if gif_list:
        md += ["## Episodes", ""]
        for name, cap in gif_list:
            md += [f"![{name[:-4]}]({name})", "", f"*{cap}*", ""]

    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]

    md += ["## Configuration", ""]
    for k, cfg in enumerate(env_cfgs):
        title = "Environment" if len(env_cfgs) == 1 else f"Environment {k + 1}"
        md += [f"{title} (also of the baseline and random evaluations):", "", "```yaml",
               yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False).rstrip(), "```", ""]
    for lab, paths in groups.items():
        train_cfg = {k: v for k, v in _load_config(paths[0])["train"].items()
                     if ("train", k) not in IGNORED_FIELDS}
        md += [(f"Training config of {lab} (seeds: "
                f"{', '.join(str(_load_config(p)['train'].get('seed')) for p in paths)}):"), "",
               "```yaml", yaml.safe_dump(train_cfg, sort_keys=False).rstrip(), "```", ""]

    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(md).encode())
    return path
