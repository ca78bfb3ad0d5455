"""The narrow output layers' two CPU kernels, timed on the update's shapes.

``flockrl.nets.stacked_linear`` runs the critics' 64 -> 1 and the actors' 64 -> 2 layers either
as a plain ``bmm`` or turned around (``_NarrowLinear``: the narrow side as the GEMM's ``M``, a
broadcast multiply for the rank-1 input gradient); ``flockrl.nets.narrow_kernel`` picks one by
the CPU's vector extensions. This script times both on one machine, forward alone and forward
plus backward (input and weight gradients), so the rule can be checked on a new CPU:

    OMP_WAIT_POLICY=ACTIVE python benchmarks/narrow_kernels.py [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling update_throughput.py
from update_throughput import median_ms

from flockrl.nets import NARROW_KERNEL_ENV, narrow_kernel, stacked_linear

KERNELS = ("bmm", "transposed")

# (stacks, rows, in, out) of the paper-sized update's narrow layers (N=5, B=1024, 64 units):
# target actors on every agent's batch, twin critics, one critic (actor loss), actors.
SHAPES = [(5, 5120, 64, 2), (10, 1024, 64, 1), (5, 1024, 64, 1), (5, 1024, 64, 2)]


def time_shape(shape: tuple[int, int, int, int], calls: int, repeats: int) -> dict[str, Any]:
    """Forward and forward + backward ms of each kernel on one ``(S, R, in, out)`` layer."""
    s, r, d_in, d_out = shape
    g = torch.Generator().manual_seed(0)
    x = torch.randn(s, r, d_in, generator=g, requires_grad=True)
    w = torch.randn(s, d_in, d_out, generator=g, requires_grad=True)
    b = torch.randn(s, 1, d_out, generator=g, requires_grad=True)
    grad = torch.randn(s, r, d_out, generator=g)

    def forward() -> None:
        with torch.no_grad():
            stacked_linear(x, w, b)

    def both() -> None:
        stacked_linear(x, w, b).backward(grad)
        x.grad = w.grad = b.grad = None

    res: dict[str, Any] = {"shape": list(shape)}
    cpu = torch.device("cpu")
    before = os.environ.get(NARROW_KERNEL_ENV)
    try:
        for kernel in KERNELS:
            os.environ[NARROW_KERNEL_ENV] = kernel
            res[f"{kernel}_forward_ms"] = median_ms(forward, calls, repeats, 1, cpu)
            res[f"{kernel}_forward_backward_ms"] = median_ms(both, calls, repeats, 1, cpu)
    finally:
        if before is None:
            os.environ.pop(NARROW_KERNEL_ENV, None)
        else:
            os.environ[NARROW_KERNEL_ENV] = before
    return res


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=100)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--rows-scale", type=float, default=1.0, help="scale the rows (smoke tests)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    shapes = [(s, max(1, int(r * args.rows_scale)), i, o) for s, r, i, o in SHAPES]
    res = {
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        "default_kernel": narrow_kernel(),
        "layers": [time_shape(sh, args.calls, args.repeats) for sh in shapes],
    }
    fb = {k: sum(layer[f"{k}_forward_backward_ms"] for layer in res["layers"]) for k in KERNELS}
    res["faster_forward_backward"] = min(fb, key=fb.__getitem__)
    if args.json:
        print(json.dumps(res))
        return res
    print(f"CPU capability {res['cpu_capability']}, {res['threads']} threads; "
          f"default kernel here: {res['default_kernel']}")
    print("| layer (S, R, in, out) | bmm fwd | transposed fwd | bmm fwd+bwd | transposed fwd+bwd |")
    print("|---|---|---|---|---|")
    for layer in res["layers"]:
        print(f"| {tuple(layer['shape'])} | {layer['bmm_forward_ms']:.3f} | "
              f"{layer['transposed_forward_ms']:.3f} | {layer['bmm_forward_backward_ms']:.3f} | "
              f"{layer['transposed_forward_backward_ms']:.3f} |")
    print(f"faster over all layers, forward + backward: {res['faster_forward_backward']}")
    return res


if __name__ == "__main__":
    main()
