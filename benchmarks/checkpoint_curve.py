"""Held-out evaluation of many checkpoints of one or more runs: a JSON table and a figure.

One checkpoint is a noisy estimate of where a run stands (avoidance swings from one to the
next), so this evaluates every saved copy of a run's checkpoints on the same held-out
episodes and plots the metrics against the episodes trained.

    python benchmarks/checkpoint_curve.py RUN_DIR [RUN_DIR ...] --out DIR [--episodes 1000]

Checkpoints are taken from RUN_DIR/checkpoints/ep*.pt (kept by ``flockrl train
--keep-checkpoints``), RUN_DIR/snapshots/*.pt (copies of ``latest.pt`` made by hand while the
run trained) and RUN_DIR/checkpoints/final.pt; rows are keyed by the episodes each was
trained. Writes DIR/checkpoints.json and DIR/checkpoints.png.

Run again into the same DIR (same --episodes and --seed), it evaluates only the checkpoints
that are new or changed since (by file size and mtime) and keeps the rows of the others, so it
can follow a run while it trains and finish quickly when the run does.

``--also FILE`` (repeatable) draws the curves of an earlier checkpoints.json beside them, e.g.
other seeds whose run folders are gone; it must have been made with the same --episodes and
--seed. Its rows are drawn, not copied into DIR/checkpoints.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from flockrl.evaluate import evaluate
from flockrl.runlog import atomic_write_bytes, peek_checkpoint

PANELS = (("return", "return per episode"), ("collisions_per_1000", "collisions / 1000 episodes"),
          ("obstacle_hits_per_1000", "obstacle hits / 1000 episodes"),
          ("final_slot_distance", "final distance to own slot (km)"))


def checkpoints(run: Path) -> list[Path]:
    """The kept checkpoints of ``run``, then ``final.pt`` unless a kept one is of the same
    episode (the last periodic checkpoint of a run is its final policy: evaluated once)."""
    paths = sorted((run / "checkpoints").glob("ep*.pt")) + sorted((run / "snapshots").glob("*.pt"))
    final = run / "checkpoints" / "final.pt"
    if not final.exists():
        return paths
    ck = peek_checkpoint(final)
    episodes = ck.get("counters", {}).get("episodes") if ck is not None else None
    if episodes is not None and (run / "checkpoints" / f"ep{int(episodes):07d}.pt").exists():
        return paths
    return [*paths, final]


def _stamp(ck: Path) -> str:
    """What identifies one version of a checkpoint file: its size and modification time."""
    st = ck.stat()
    return f"{st.st_size}-{st.st_mtime_ns}"


def curve(run: Path, episodes: int, seed: int,
          known: list[dict] | None = None) -> tuple[list[dict], list[dict]]:
    """The evaluation of every checkpoint of ``run``, and of those the rows of the curve: one
    per episodes trained (the last checkpoint found wins), in that order. A row of ``known``
    (an earlier evaluation with the same episodes and seed) is reused if its file is unchanged."""
    reuse = {(r.get("path"), r.get("stamp")): r for r in known or []}
    every: list[dict] = []
    rows: dict[int, dict] = {}
    for ck in checkpoints(run):
        rel, stamp = str(ck.relative_to(run)), _stamp(ck)
        row = reuse.get((rel, stamp))
        if row is None:
            res = evaluate(run, episodes=episodes, seed=seed, checkpoint=ck)
            trained = res["trained"]["episodes"]
            row = {"episodes_trained": trained, "checkpoint": ck.name, "path": rel, "stamp": stamp,
                   **{k: res[k]["mean"] for k, _ in PANELS},
                   "in_formation_rate": res["in_formation_rate"]["mean"],
                   "success_rate": res["success_rate"]["mean"]}
            print(f"{run.name} {trained:>7} " + " ".join(f"{k}={row[k]:.4g}" for k, _ in PANELS),
                  flush=True)
        every.append(row)
        rows[row["episodes_trained"]] = row
    return [rows[k] for k in sorted(rows)], every


def _earlier(out: Path, episodes: int, seed: int) -> dict[str, list[dict]]:
    """Every checkpoint evaluated by an earlier ``checkpoints.json`` in ``out`` made with the
    same episodes and seed, by run ({} if there is none)."""
    path = out / "checkpoints.json"
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    if old.get("episodes") != episodes or old.get("seed") != seed:
        return {}
    return old.get("evaluated", {})


def _styles(runs: list[Path]) -> dict[str, dict]:
    """A colour per group of runs that differ only in their seed (``group_runs``), a line style
    and a marker per run inside its group, by run: the runs of one config read as one family
    of curves, and up to 12 runs of a family apart (4 dashes, 6 markers)."""
    from flockrl.report.groups import group_runs

    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    dashes = ("-", "--", ":", "-.")
    markers = ("o", "s", "^", "D", "v", "P")
    return {str(run): {"color": colours[g % len(colours)], "linestyle": dashes[i % len(dashes)],
                       "marker": markers[i % len(markers)]}
            for g, paths in enumerate(group_runs(runs).values()) for i, run in enumerate(paths)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--also", type=Path, action="append", default=[], metavar="FILE",
                   help="an earlier checkpoints.json whose curves are drawn too (same episodes and seed)")
    a = p.parse_args()
    drawn_too: dict[str, list[dict]] = {}
    for path in a.also:
        old = json.loads(path.read_text())
        if (old.get("episodes"), old.get("seed")) != (a.episodes, a.seed):
            raise SystemExit(f"--also {path}: made with --episodes {old.get('episodes')} --seed "
                             f"{old.get('seed')}, not {a.episodes} and {a.seed}")
        drawn_too.update(old["runs"])
    torch.set_num_threads(1)
    a.out.mkdir(parents=True, exist_ok=True)
    earlier = _earlier(a.out, a.episodes, a.seed)
    curves = {str(r): curve(r, a.episodes, a.seed, earlier.get(str(r))) for r in a.runs}
    table = {run: rows for run, (rows, _) in curves.items()}
    atomic_write_bytes(a.out / "checkpoints.json", json.dumps(
        {"episodes": a.episodes, "seed": a.seed, "runs": table,
         "evaluated": {run: every for run, (_, every) in curves.items()}}, indent=1).encode())
    drawn = (*PANELS, ("in_formation_rate", "in formation at the goal"))
    fig, axes = plt.subplots(1, len(drawn), figsize=(3.6 * len(drawn), 3.2))
    styles = _styles(a.runs)
    for run, rows in {**drawn_too, **table}.items():
        x = [r["episodes_trained"] / 1000 for r in rows]
        for ax, (k, _) in zip(axes, drawn, strict=True):  # files of before in_formation: NaN
            ax.plot(x, [r.get(k, float("nan")) for r in rows], label=Path(run).name,
                    markersize=3.5, **styles.get(run, {"marker": "."}))
    for ax, (_, title) in zip(axes, drawn, strict=True):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("episodes trained (thousands)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"each checkpoint on the same {a.episodes} held-out episodes (seed {a.seed})", fontsize=9)
    fig.tight_layout()
    fig.savefig(a.out / "checkpoints.png", dpi=110)
    print(f"wrote {a.out / 'checkpoints.json'} and {a.out / 'checkpoints.png'}")


if __name__ == "__main__":
    main()
