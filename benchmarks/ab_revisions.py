"""Before/after timing of a change: one benchmark run alternately on two git revisions.

    python benchmarks/ab_revisions.py REF [--new REV] [--rounds 4] [--script update_throughput.py]
        [-- extra args for the script]

This development VM's speed drifts by 10-15% over minutes (other tenants), so timings taken
in separate runs cannot tell a 10% change from noise. Here each revision's ``src/`` is
exported with ``git archive`` into a temporary folder, and the benchmark script of the
*working tree* (the same script for both sides) runs ``--rounds`` times on each revision in
turn (ref, new, ref, new, ...), each in a fresh process with ``PYTHONPATH`` pointing at that
revision's sources. The median of every numeric JSON key is printed per side with the ratio
new / ref. ``--new WORKTREE`` uses the working tree's ``src/`` (uncommitted changes included).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling suite.py, also when imported
from suite import run_json

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ARGS = ["--no-agilerl", "--no-buffer", "--train-transitions", "0", "--precisions", "fp32"]


def export_src(rev: str, dest: Path) -> Path:
    """``src/`` of ``rev`` unpacked under ``dest``; returns the folder to put on PYTHONPATH."""
    dest.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "src"],
                             capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"git archive {rev} failed: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest / "src"


def run_once(src: Path, script: str, args: list[str]) -> dict[str, float]:
    """The script's numeric JSON figures, run with ``src`` (a revision's sources) importable."""
    res = run_json(script, *args, env_extra={"PYTHONPATH": str(src)})
    flat = dict(res)
    for k, v in res.items():  # one level of nesting, e.g. buffer_throughput's per-mode figures
        if isinstance(v, dict):
            flat.update({f"{k}.{sub}": x for sub, x in v.items()})
    return {k: float(v) for k, v in flat.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)}


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1:]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ref", help="the 'before' revision (any git rev)")
    p.add_argument("--new", default="WORKTREE",
                   help="the 'after' revision, or WORKTREE for the working tree's src/ (default)")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--script", default="update_throughput.py")
    p.add_argument("--keys", default="_ms,agent-steps,per_s",
                   help="comma-separated substrings: only JSON keys containing one are printed")
    args = p.parse_args(argv)
    if args.rounds < 1:
        raise SystemExit("--rounds must be >= 1")
    script_args = extra or (DEFAULT_ARGS if args.script == "update_throughput.py" else [])
    with tempfile.TemporaryDirectory() as tmp:
        sides = {"ref": export_src(args.ref, Path(tmp) / "ref"),
                 "new": ROOT / "src" if args.new == "WORKTREE"
                 else export_src(args.new, Path(tmp) / "new")}
        runs: dict[str, list[dict[str, float]]] = {"ref": [], "new": []}
        for r in range(args.rounds):
            for side, src in sides.items():
                runs[side].append(run_once(src, args.script, script_args))
                print(f"round {r + 1}/{args.rounds} {side} done", file=sys.stderr)
    wanted = [s for s in args.keys.split(",") if s]
    keys = [k for k in runs["ref"][0] if any(s in k for s in wanted) and k in runs["new"][0]]
    med = {side: {k: statistics.median(run[k] for run in runs[side]) for k in keys}
           for side in runs}
    print(f"{'key':40s} {args.ref:>14s} {args.new:>14s}  new/ref   (median of {args.rounds})")
    for k in keys:
        ratio = med["new"][k] / med["ref"][k] if med["ref"][k] else float("nan")
        print(f"{k:40s} {med['ref'][k]:14.4g} {med['new'][k]:14.4g}  {ratio:7.3f}")
    return med


if __name__ == "__main__":
    main()
