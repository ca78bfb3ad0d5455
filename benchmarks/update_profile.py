"""Where one MATD3 / MADDPG update spends its time: wall ms per stage, and the heaviest ops.

    OMP_WAIT_POLICY=ACTIVE python benchmarks/update_profile.py [--algo matd3] [--precision fp32]
        [--per] [--ops 20] [--json]

The stages are the learner's own methods, each timed with ``perf_counter`` around every call
while whole updates run (``--calls`` updates after ``--warmup``), and reported as ms per update:

* ``update``: the whole ``MATD3.update`` call;
* ``td_targets``: the TD targets, of which ``target_actions`` are the smoothed target actions
  (every agent's target actor on every agent's batch: ``N * B`` rows each) and the rest the
  target critics;
* ``critic_values`` and ``critic_input``: the critic forward passes autograd records (the
  target critics always, the online ones where the learner back-propagates with autograd) and
  the building of their inputs; they overlap ``td_targets``;
* ``critic_loss_by_hand``: where the learner back-propagates by hand (``hand_backward``, the
  default in float32), the online critics' forward pass, loss and backward;
* ``step``: (autograd's backward,) per-network gradient clipping and Adam, critics and actors;
* ``actor_loss`` or ``actor_loss_by_hand``: the actor loss (and by hand its backward; on MATD3's
  every 2nd update, so about half an update's worth);
* ``update_targets``: the Polyak averaging;
* with ``--per``, ``sample`` and ``update_priorities`` of a 1e6 prioritized buffer, as in training.

With ``--floor`` it also prints the update's matmul floor: every matrix product of two updates
(one with MATD3's actor step, one without; backward included) is recorded with its shapes,
strides and dtype, each distinct product is then timed alone on fresh tensors laid out the
same way, and the sum is what the products would cost if nothing else ran. The products are
also timed where they run, inside whole updates (a wall clock around each, the rest of the
update run as usual): what they take there above the floor is what running among the
update's other work costs them (operands not in cache, threads woken), and what the update
spends beyond the products inside it is elementwise work, the optimiser and dispatch (the
dispatch mode that times them adds a little to that rest, not to the products).

Nested stages count inside their parents, so the column does not sum to ``update``. With
``--ops N`` the N heaviest ops of a separate profiled run (``torch.profiler``, by self CPU
time, grouped by input shapes) follow. The profiler's per-op times add its own overhead and
shift time between neighbouring ops; trust the stage times for totals.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling update_throughput.py
from update_throughput import (
    RecordMatmuls,
    add_shape_args,
    cycle_fn,
    even_calls,
    make_buffer,
    median_ms,
    product_flop,
    synth_batch,
)

import flockrl  # noqa: F401 -- thread and heap settings, before any timing
from flockrl.algos import make_learner

STAGES = ("update", "td_targets", "target_actions", "critic_values", "critic_input",
          "critic_loss_by_hand", "step", "actor_loss", "actor_loss_by_hand", "update_targets")
"""Learner methods timed (``update`` is public, the rest are ``_name``)."""


@contextlib.contextmanager
def timed_methods(obj: Any, names: dict[str, str], totals: dict[str, float]) -> Iterator[None]:
    """Inside the block, every call of ``obj.<attr>`` (``names``: stage -> attribute) adds its
    wall seconds to ``totals[stage]``. The instance attributes shadow the class's methods and
    are removed afterwards."""
    def wrap(stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                totals[stage] = totals.get(stage, 0.0) + time.perf_counter() - t0
        return timed

    for stage, attr in names.items():
        setattr(obj, attr, wrap(stage, getattr(obj, attr)))
    try:
        yield
    finally:
        for attr in names.values():
            delattr(obj, attr)


def learner_and_batch(args: argparse.Namespace) -> tuple[Any, Any]:
    """A freshly seeded learner of ``--algo`` and ``--precision``, and a synthetic batch."""
    device = torch.device(args.device)
    torch.manual_seed(0)
    learner = make_learner(args.algo, args.n_agents, args.obs_dim, args.act_dim, device,
                           num_units=args.units, precision=args.precision)
    return learner, synth_batch(args.n_agents, args.batch, args.obs_dim, args.act_dim, device)


def stage_times(args: argparse.Namespace) -> dict[str, float]:
    """ms per update of every stage (see the module docstring)."""
    device = torch.device(args.device)
    learner, batch = learner_and_batch(args)
    step: Callable[[], None] = lambda: learner.update(batch)
    buf = make_buffer(args, device) if args.per else None
    if buf is not None:
        step = cycle_fn(learner, buf, args, device)
    for _ in range(args.warmup):
        step()
    totals: dict[str, float] = {}
    names = {s: s if s == "update" else f"_{s}" for s in STAGES}
    with contextlib.ExitStack() as stack:
        stack.enter_context(timed_methods(learner, names, totals))
        if buf is not None:
            stack.enter_context(timed_methods(
                buf, {"sample": "sample", "update_priorities": "update_priorities"}, totals))
        for _ in range(args.calls):
            step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    return {s: 1e3 * totals.get(s, 0.0) / args.calls for s in (*STAGES, "sample", "update_priorities")
            if s in totals}


def heaviest_ops(args: argparse.Namespace, n: int) -> list[dict[str, Any]]:
    """The ``n`` ops with the most self CPU time per update, grouped by input shapes."""
    from torch.profiler import ProfilerActivity, profile

    learner, batch = learner_and_batch(args)
    for _ in range(args.warmup):
        learner.update(batch)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(args.calls):
            learner.update(batch)
    events = sorted(prof.key_averages(group_by_input_shape=True),
                    key=lambda e: -e.self_cpu_time_total)[:n]
    return [{"op": e.key, "ms_per_update": e.self_cpu_time_total / 1e3 / args.calls,
             "calls_per_update": e.count / args.calls, "shapes": str(e.input_shapes)}
            for e in events]


def _laid_out(shape: tuple[int, ...], stride: tuple[int, ...], dtype: torch.dtype,
              device: torch.device) -> torch.Tensor:
    """Random values viewed with exactly these shape and strides (overlapping, e.g. expanded,
    layouts included)."""
    extent = 1 + sum((n - 1) * st for n, st in zip(shape, stride, strict=True) if n > 0)
    return torch.randn(extent, dtype=dtype, device=device).as_strided(shape, stride)


def matmul_floor(args: argparse.Namespace, repeats: int = 7, calls: int = 50) -> dict[str, Any]:
    """The update's matrix products timed alone (see the module docstring): ms and GFLOP per
    update, and one row per distinct product, heaviest first."""
    device = torch.device(args.device)
    learner, batch = learner_and_batch(args)
    for _ in range(args.warmup):
        learner.update(batch)
    rec = RecordMatmuls()
    with rec:
        learner.update(batch)
        learner.update(batch)
    # the same products timed where they run, inside updates (median of pairs of updates)
    in_update = []
    pairs = max(1, calls // 10)
    for _ in range(repeats):
        timer = RecordMatmuls()
        with timer:
            for _ in range(pairs):
                learner.update(batch)
                learner.update(batch)
        in_update.append(timer.seconds * 1e3 / (2 * pairs))
    rows = []
    with learner.matmul_mode():  # the update's oneDNN switch, if any
        for (name, *operands), count in rec.counts.items():
            fn = getattr(torch, name)
            ts = [_laid_out(shape, stride, dtype, device) for shape, stride, dtype in operands]
            ms = median_ms(functools.partial(fn, *ts), calls, repeats, 1, device)
            flop = product_flop(name, *operands)
            rows.append({"op": name, "shapes": [list(o[0]) for o in operands],
                         "calls_per_update": count / 2, "ms_each": ms, "gflop_each": flop / 1e9,
                         "ms_per_update": ms * count / 2, "gflops": flop / ms / 1e6})
    rows.sort(key=lambda r: -r["ms_per_update"])
    total_ms = sum(r["ms_per_update"] for r in rows)
    gflop = sum(r["calls_per_update"] * r["gflop_each"] for r in rows)
    return {"ms_per_update": total_ms, "gflop_per_update": gflop,
            "gflops": gflop / total_ms * 1e3 if total_ms else None,
            "in_update_ms_per_update": statistics.median(in_update), "products": rows}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", default="matd3", choices=["matd3", "maddpg"])
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--device", default="cpu")
    add_shape_args(p)
    p.add_argument("--calls", type=int, default=100, help="timed updates (rounded up to even)")
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--per", action="store_true", help="sample from a prioritized buffer too")
    p.add_argument("--ops", type=int, default=0, help="also list this many heaviest ops")
    p.add_argument("--floor", action="store_true",
                   help="also time the update's matrix products alone (its matmul floor)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    args.calls = even_calls(args.calls)  # MATD3's actors run on every 2nd update
    args.no_buffer = not args.per  # make_buffer's switch
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    res: dict[str, Any] = {"algo": args.algo, "precision": args.precision, "device": args.device,
                           "threads": torch.get_num_threads(), "stages_ms": stage_times(args)}
    if args.ops:
        res["ops"] = heaviest_ops(args, args.ops)
    if args.floor:
        res["matmul_floor"] = matmul_floor(args)
    if args.json:
        print(json.dumps(res))
        return res
    print(f"{args.algo} {args.precision} on {args.device}, {res['threads']} threads, "
          f"N={args.n_agents} B={args.batch} units={args.units}: ms per update")
    for stage, ms in res["stages_ms"].items():
        print(f"  {stage:18s} {ms:8.3f}")
    for op in res.get("ops", []):
        print(f"  {op['ms_per_update']:7.3f} ms  x{op['calls_per_update']:<5.1f} {op['op']:28s} "
              f"{op['shapes'][:70]}")
    floor = res.get("matmul_floor")
    if floor:
        update_ms = res["stages_ms"]["update"]
        print(f"matmul floor: {floor['ms_per_update']:.3f} ms per update "
              f"({floor['gflop_per_update']:.2f} GFLOP at {floor['gflops']:.0f} GFLOP/s, each "
              f"product alone); the update spends {update_ms - floor['ms_per_update']:.3f} ms "
              "above it")
        inside = floor["in_update_ms_per_update"]
        print(f"the same products inside the update: {inside:.3f} ms per update "
              f"({inside / floor['ms_per_update']:.2f}x alone); the rest of the update: "
              f"{update_ms - inside:.3f} ms")
        for r in floor["products"]:
            shapes = " @ ".join("x".join(map(str, s)) for s in r["shapes"])
            print(f"  {r['ms_per_update']:7.3f} ms  x{r['calls_per_update']:<4g} {r['op']:7s} "
                  f"{shapes:32s} {r['gflops']:6.0f} GFLOP/s")
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
