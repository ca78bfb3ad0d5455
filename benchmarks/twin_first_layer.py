"""The twin critics' first layer: one fused product against one product per critic.

    OMP_WAIT_POLICY=ACTIVE python benchmarks/twin_first_layer.py [--update-rounds 40] [--json]

At the update's shapes (``--agents`` groups, ``--batch`` rows, the joint input ``D = N * (obs +
act)`` columns, ``--units`` per critic, two critics), times the two ways
:func:`flockrl.nets.copies_linear` can run the first layer, in the update's matmul context
(oneDNN's float32 kernels where :func:`flockrl.nets.fp32_matmul_route` picks them):

* ``fused``: the critics' weights rearranged into one ``(N, D, 2H)`` product whose output is
  rearranged into their ``(2N, B, H)`` stacks; its weight gradient likewise, from the
  gradient at the stacks rearranged the other way, then copied into the gradient buffers;
* ``per_copy``: each critic's product written into its half of the output (``bmm(...,
  out=)``), and each critic's weight gradient into its half of the gradient buffer.

Both are the library's own code (:func:`flockrl.nets.copies_linear` and the first layer of
:func:`flockrl.backprop.backward`), the path chosen by switching
:func:`flockrl.nets.per_copy_products` off for the fused one.

Each figure is the median of ``--repeats`` blocks of ``--calls`` calls. With
``--update-rounds K``, whole MATD3 updates (random replay batch, no sampling) run with the
per-copy path on and off in turn, ``K`` rounds of ``--update-calls`` updates each, in one
process, and the paired ratio per round is reported (median and the central 80% of rounds):
the VM's drift between processes is larger than the difference.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling update_throughput.py
from update_throughput import median_ms, synth_batch

from flockrl import backprop, nets
from flockrl.algos import make_learner

COPIES = 2


def first_layer_fns(n: int, batch: int, d: int, hidden: int, seed: int = 0
                    ) -> dict[str, Callable[[], torch.Tensor]]:
    """The library's first layer both ways, on fresh random tensors: the forward pass
    (:func:`flockrl.nets.copies_linear`) and the weight gradient (:func:`flockrl.backprop.backward`
    of a one-layer network, so its bottom layer alone, bias gradient included), each run with
    the per-copy path on and off (:func:`per_copy`): ``{"fused_forward", "per_copy_forward",
    "fused_grad", "per_copy_grad"}``, each returning its ``(2N, B, H)`` output or ``(2N, D, H)``
    weight gradient (each way its own gradient buffers)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, batch, d, generator=g)
    w = torch.randn(COPIES * n, d, hidden, generator=g) * d ** -0.5
    b = torch.randn(COPIES * n, 1, hidden, generator=g)
    grad_out = torch.randn(COPIES * n, batch, hidden, generator=g)

    def forward(on: bool) -> Callable[[], torch.Tensor]:
        def run() -> torch.Tensor:
            with torch.no_grad(), per_copy(on):
                return nets.copies_linear(x, w, b, COPIES)
        return run

    def weight_grad(on: bool) -> Callable[[], torch.Tensor]:
        grads = [(torch.empty_like(w), torch.empty_like(b))]

        def run() -> torch.Tensor:
            with per_copy(on):
                backprop.backward([x], [(w, b)], grad_out, grads, n_copies=COPIES)
            return grads[0][0]
        return run

    return {"fused_forward": forward(False), "per_copy_forward": forward(True),
            "fused_grad": weight_grad(False), "per_copy_grad": weight_grad(True)}


@contextmanager
def per_copy(enabled: bool) -> Iterator[None]:
    """Inside the block the learner's passes take the per-copy path only if ``enabled``."""
    if enabled:
        yield
        return
    saved = nets.per_copy_products, backprop.per_copy_products
    nets.per_copy_products = backprop.per_copy_products = lambda x, w: False  # type: ignore[assignment]
    try:
        yield
    finally:
        nets.per_copy_products, backprop.per_copy_products = saved


def update_rounds(args: argparse.Namespace) -> dict[str, Any]:
    """Whole MATD3 updates with the per-copy path on and off in turn (see the docstring)."""
    torch.manual_seed(0)
    learner = make_learner("matd3", args.agents, args.obs_dim, args.act_dim,
                           num_units=args.units)
    batch = synth_batch(args.agents, args.batch, args.obs_dim, args.act_dim, torch.device("cpu"))
    for _ in range(args.update_calls):
        learner.update(batch)
    ms: dict[bool, list[float]] = {True: [], False: []}
    for r in range(args.update_rounds):
        for on in ((True, False) if r % 2 else (False, True)):
            with per_copy(on):
                t0 = time.perf_counter()
                for _ in range(args.update_calls):
                    learner.update(batch)
                ms[on].append((time.perf_counter() - t0) / args.update_calls * 1e3)
    ratios = sorted(a / b for a, b in zip(ms[True], ms[False], strict=True))
    cut = len(ratios) // 10
    return {"per_copy_update_ms": statistics.median(ms[True]),
            "fused_update_ms": statistics.median(ms[False]),
            "paired_ratio": statistics.median(ratios),
            "paired_ratio_central80": [ratios[cut], ratios[-1 - cut]]}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--obs-dim", type=int, default=34)
    p.add_argument("--act-dim", type=int, default=2)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--units", type=int, default=64)
    p.add_argument("--calls", type=int, default=30)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--update-rounds", type=int, default=0,
                   help="rounds of whole updates with each path (0: skip)")
    p.add_argument("--update-calls", type=int, default=10, help="updates per round and path")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    d = args.agents * (args.obs_dim + args.act_dim)
    fns = first_layer_fns(args.agents, args.batch, d, args.units)
    cpu = torch.device("cpu")
    route = nets.fp32_matmul_route()
    res: dict[str, Any] = {"route": route, "threads": torch.get_num_threads()}
    with nets.onednn_fp32_matmuls(route == "onednn"):
        for name, fn in fns.items():
            res[f"{name}_ms"] = median_ms(fn, args.calls, args.repeats, 3, cpu)
    if args.update_rounds:
        res.update(update_rounds(args))
    if args.json:
        print(json.dumps(res))
        return res
    print(f"twin critics' first layer, N={args.agents} B={args.batch} D={d} H={args.units}, "
          f"{res['threads']} threads, {route} route: ms per call")
    for part in ("forward", "grad"):
        fused, mine = res[f"fused_{part}_ms"], res[f"per_copy_{part}_ms"]
        print(f"  {part:8s} fused {fused:.3f}  per copy {mine:.3f}  ({mine / fused:.3f}x)")
    if args.update_rounds:
        lo, hi = res["paired_ratio_central80"]
        print(f"whole MATD3 updates: per copy {res['per_copy_update_ms']:.2f} ms, fused "
              f"{res['fused_update_ms']:.2f} ms; per copy / fused paired by round "
              f"{res['paired_ratio']:.3f} [{lo:.3f}, {hi:.3f}] over {args.update_rounds} rounds")
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
