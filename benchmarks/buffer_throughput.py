"""Replay-buffer throughput: prioritized vs uniform ``sample`` + ``update_priorities``.

Fills a buffer (default 1e6 joint transitions, 5 agents, obs 34, act 2), then
times learner steps = ``sample(batch)`` followed by ``update_priorities`` with
random TD errors. Reports steps/s (median, min, max over repeats after warm-up)
and sampled transitions/s (steps/s * n_agents * batch).

    python benchmarks/buffer_throughput.py [--capacity N] [--device cuda] [--json]

With ``--tree-layouts 12:4,8:4,14:3`` it also times the prioritized step under each sum-tree
layout ``first_levels:stage_levels`` (``flockrl.buffers.SumTree``; the first one is the
baseline), on one filled buffer whose tree is swapped between them, in turn for
``--layout-rounds`` rounds, and prints the median ratio of each to the first with a bootstrap
95% interval over the rounds. Every layout gives the same samples; only speed differs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch

from flockrl.buffers import ReplayBuffer, SumTree
from flockrl.stats import stratified_bootstrap_ci


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def fill(buf: ReplayBuffer, chunk: int, seed: int) -> float:
    """Fill to capacity with random data; returns seconds taken (adds only)."""
    g = torch.Generator(device=buf.device).manual_seed(seed)
    n, d = buf.n_agents, buf.device
    # One random chunk reused: the contents do not matter for timing, copying does.
    data = {
        "obs": torch.randn(chunk, n, buf.obs_dim, generator=g, device=d),
        "actions": torch.rand(chunk, n, buf.act_dim, generator=g, device=d) * 2 - 1,
        "rewards": torch.randn(chunk, n, generator=g, device=d),
        "next_obs": torch.randn(chunk, n, buf.obs_dim, generator=g, device=d),
        "terminated": torch.zeros(chunk, n, device=d),
    }
    _sync(d)
    t0 = time.perf_counter()
    while buf.size < buf.capacity:
        buf.add(**data)
    _sync(d)
    return time.perf_counter() - t0


def time_steps(
    buf: ReplayBuffer, batch: int, steps: int, repeats: int, warmup: int, seed: int
) -> dict:
    g = torch.Generator(device=buf.device).manual_seed(seed)
    n = buf.n_agents
    td = torch.rand(n, batch, generator=g, device=buf.device) * 3

    def step() -> None:
        s = buf.sample(batch, 0.4, generator=g)
        buf.update_priorities(s.indices, td)

    for _ in range(warmup):
        step()
    rates = []
    for _ in range(repeats):
        _sync(buf.device)
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        _sync(buf.device)
        rates.append(steps / (time.perf_counter() - t0))
    med = statistics.median(rates)
    return {
        "steps_per_s_median": med,
        "steps_per_s_min": min(rates),
        "steps_per_s_max": max(rates),
        "ms_per_step_median": 1e3 / med,
        "transitions_per_s_median": med * n * batch,
    }


def parse_layouts(text: str) -> list[tuple[int, int]]:
    """``"12:4,8:4"`` -> ``[(12, 4), (8, 4)]``."""
    layouts = []
    for part in text.split(","):
        first, sep, stage = part.strip().partition(":")
        if not sep or not first.isdigit() or not stage.isdigit():
            raise ValueError(f"--tree-layouts: expected FIRST:STAGE pairs like 12:4, got {part!r}")
        layouts.append((int(first), int(stage)))
    return layouts


def time_layouts(buf: ReplayBuffer, layouts: list[tuple[int, int]], batch: int, steps: int,
                 rounds: int, warmup: int, seed: int) -> dict:
    """The prioritized step of ``buf`` under each tree layout, in turn per round."""
    assert buf.tree is not None
    state = buf.tree.state_dict()
    trees = {}
    for first, stage in layouts:
        tree = SumTree(buf.n_agents, buf.capacity, buf.device, first, stage)
        tree.load_state_dict(state)
        trees[f"{first}:{stage}"] = tree
    ms: dict[str, list[float]] = {name: [] for name in trees}
    for _ in range(rounds):
        for name, tree in trees.items():
            buf.tree = tree
            r = time_steps(buf, batch, steps, 1, warmup, seed)
            ms[name].append(r["ms_per_step_median"])
    base = next(iter(ms))
    out = {}
    for name, values in ms.items():
        ratios = [v / b for v, b in zip(values, ms[base], strict=True)]
        lo, hi = stratified_bootstrap_ci({"rounds": ratios}, statistics.median)
        out[name] = {"depths": trees[name].depths, "ms_per_step_median": statistics.median(values),
                     "ratio_to_first": statistics.median(ratios), "ratio_ci95": [lo, hi]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capacity", type=int, default=1_000_000)
    ap.add_argument("--n-agents", type=int, default=5)
    ap.add_argument("--obs-dim", type=int, default=34)
    ap.add_argument("--act-dim", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=50, help="steps per timed repeat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=50_000, help="transitions per add() when filling")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument("--tree-layouts", default=None,
                    help="sum-tree layouts FIRST:STAGE to time in turn, e.g. 12:4,8:4,14:3")
    ap.add_argument("--layout-rounds", type=int, default=10)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.steps < 1 or args.layout_rounds < 1:
        ap.error("--repeats, --steps and --layout-rounds must be >= 1")
    try:
        layouts = parse_layouts(args.tree_layouts) if args.tree_layouts else []
        for first, stage in layouts:
            SumTree(1, 2, "cpu", first, stage)  # a bad layout fails before the buffers fill
    except ValueError as e:
        ap.error(str(e))

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    result: dict = {
        "device": str(device),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        **{k: getattr(args, k) for k in ("capacity", "n_agents", "obs_dim", "act_dim", "batch")},
        "steps": args.steps,
        "repeats": args.repeats,
    }
    for mode, prioritized in (("prioritized", True), ("uniform", False)):
        buf = ReplayBuffer(
            args.capacity, args.n_agents, args.obs_dim, args.act_dim, device, prioritized
        )
        fill_s = fill(buf, min(args.chunk, args.capacity), args.seed)
        if prioritized:  # spread priorities out so the tree is not uniform
            g = torch.Generator(device=device).manual_seed(args.seed + 1)
            idx = torch.arange(args.capacity, device=device).expand(args.n_agents, -1)
            td = torch.rand(args.n_agents, args.capacity, generator=g, device=device) * 5
            buf.update_priorities(idx, td)
        stats = time_steps(buf, args.batch, args.steps, args.repeats, args.warmup, args.seed)
        result[mode] = {"fill_s": fill_s, "add_per_s": args.capacity / fill_s, **stats}
        if prioritized and layouts:
            result["tree_layouts"] = time_layouts(buf, layouts, args.batch, args.steps,
                                                  args.layout_rounds, args.warmup, args.seed)
        del buf
    result["prioritized_over_uniform_time"] = (
        result["uniform"]["steps_per_s_median"] / result["prioritized"]["steps_per_s_median"]
    )

    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"device={result['device']} threads={result['threads']} capacity={args.capacity} "
            f"agents={args.n_agents} obs={args.obs_dim} act={args.act_dim} batch={args.batch}"
        )
        for mode in ("prioritized", "uniform"):
            r = result[mode]
            print(
                f"{mode:>11}: {r['steps_per_s_median']:8.1f} steps/s "
                f"(min {r['steps_per_s_min']:.1f}, max {r['steps_per_s_max']:.1f}; "
                f"{r['ms_per_step_median']:.2f} ms/step, "
                f"{r['transitions_per_s_median'] / 1e6:.2f} M sampled transitions/s) "
                f"fill {r['fill_s']:.1f}s"
            )
        print(f"prioritized step costs {result['prioritized_over_uniform_time']:.2f}x uniform")
        for name, r in result.get("tree_layouts", {}).items():
            lo, hi = r["ratio_ci95"]
            print(f"tree layout {name:>6} (depths {r['depths']}): {r['ms_per_step_median']:.2f} "
                  f"ms/step, {r['ratio_to_first']:.3f} [{lo:.3f}, {hi:.3f}] x the first")
    return 0


if __name__ == "__main__":
    sys.exit(main())
