"""The narrow output layers' two CPU kernels, timed on the update's shapes.

``flockrl.nets.stacked_linear`` runs the critics' 64 -> 1 and the actors' 64 -> 2 layers either
as a plain ``bmm`` or turned around (``_NarrowLinear``: the narrow side as the GEMM's ``M``, a
broadcast multiply for the rank-1 input gradient); ``flockrl.nets.narrow_kernel`` picks one by
the CPU's vector extensions. This script times both on one machine, forward alone and forward
plus backward (input and weight gradients), so the rule can be checked on a new CPU:

    OMP_WAIT_POLICY=ACTIVE python benchmarks/narrow_kernels.py [--json]

With ``--update-rounds K`` it also times whole MATD3 and MADDPG updates at the paper's shapes
under each kernel, alternating blocks of updates in one process for ``K`` rounds (the VM's
speed drifts over minutes, so only ratios from the same round are compared), and prints the
median ratio bmm / transposed with a bootstrap 95% interval of that median over the rounds.
``--route-rounds K`` does the same for the float32 matmul route (``FLOCKRL_FP32_MATMUL``:
torch's default BLAS against oneDNN's float32 kernels) where oneDNN's route keeps float32.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling update_throughput.py
from update_throughput import interleaved, median_ms, synth_batch

from flockrl.algos import make_learner
from flockrl.nets import (
    FP32_MATMUL_ENV,
    NARROW_KERNEL_ENV,
    fp32_matmul_route,
    narrow_kernel,
    onednn_switch_rounds,
    stacked_linear,
)
from flockrl.stats import stratified_bootstrap_ci

KERNELS = ("bmm", "transposed")
ROUTES = ("default", "onednn")

# (stacks, rows, in, out) of the paper-sized update's narrow layers (N=5, B=1024, 64 units):
# target actors on every agent's batch, twin critics, one critic (actor loss), actors.
SHAPES = [(5, 5120, 64, 2), (10, 1024, 64, 1), (5, 1024, 64, 1), (5, 1024, 64, 2)]


# The two switches whose choices the whole-update A/B compares: name -> (variable, choices).
# The first choice is the baseline of the ratio.
SWITCHES = {"narrow": (NARROW_KERNEL_ENV, KERNELS), "fp32-route": (FP32_MATMUL_ENV, ROUTES)}


class _env_set:
    """Inside the block the environment variable ``name`` is ``value``; the old value comes
    back after."""

    def __init__(self, name: str, value: str) -> None:
        self.name, self.value, self.before = name, value, os.environ.get(name)

    def __enter__(self) -> None:
        os.environ[self.name] = self.value

    def __exit__(self, *exc: object) -> None:
        if self.before is None:
            os.environ.pop(self.name, None)
        else:
            os.environ[self.name] = self.before


def time_updates(algo: str, rounds: int, calls: int, batch_size: int = 1024,
                 switch: str = "narrow") -> dict[str, Any]:
    """Whole updates of ``algo`` (N=5, obs 34, 64 units) under each choice of ``switch``, in
    turn per round.

    Two learners with the same seed run the same batch, one per choice (made while each is
    built and while it updates, so both switches apply), so both do the same work; ``ratio``
    is each round's ms of the first choice / ms of the second (> 1: the second is faster).
    """
    var, (first, second) = SWITCHES[switch]
    cpu = torch.device("cpu")
    batch = synth_batch(5, batch_size, 34, 2, cpu)
    fns = {}
    for choice in (first, second):
        with _env_set(var, choice):
            torch.manual_seed(0)
            learner = make_learner(algo, 5, 34, 2, cpu)

        def call(learner: Any = learner, choice: str = choice) -> None:
            with _env_set(var, choice):
                learner.update(batch)

        fns[choice] = call
    ms = interleaved(fns, calls, rounds, 1, cpu)
    ratios = [x / y for x, y in zip(ms[first], ms[second], strict=True)]
    lo, hi = stratified_bootstrap_ci({"rounds": ratios}, statistics.median)
    return {
        "algo": algo,
        "switch": switch,
        **{f"{k}_ms": statistics.median(ms[k]) for k in (first, second)},
        "ratio": statistics.median(ratios),
        "ratio_ci95": [lo, hi],
    }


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
    for kernel in KERNELS:
        with _env_set(NARROW_KERNEL_ENV, kernel):
            res[f"{kernel}_forward_ms"] = median_ms(forward, calls, repeats, 1, cpu)
            res[f"{kernel}_forward_backward_ms"] = median_ms(both, calls, repeats, 1, cpu)
    return res


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=100)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--rows-scale", type=float, default=1.0, help="scale the rows (smoke tests)")
    p.add_argument("--update-rounds", type=int, default=0,
                   help="also time whole updates under each kernel for this many rounds (0: skip)")
    p.add_argument("--route-rounds", type=int, default=0,
                   help="also time whole updates on each float32 matmul route (torch's default "
                        "BLAS, oneDNN) for this many rounds, where oneDNN's route keeps float32")
    p.add_argument("--update-calls", type=int, default=10, help="updates per kernel per round")
    p.add_argument("--update-batch", type=int, default=1024, help="batch of the timed updates")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    shapes = [(s, max(1, int(r * args.rows_scale)), i, o) for s, r, i, o in SHAPES]
    res = {
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        "default_kernel": narrow_kernel(),
        "fp32_matmul_route": fp32_matmul_route(),
        "onednn_switch_rounds": onednn_switch_rounds(),
        "layers": [time_shape(sh, args.calls, args.repeats) for sh in shapes],
    }
    fb = {k: sum(layer[f"{k}_forward_backward_ms"] for layer in res["layers"]) for k in KERNELS}
    res["faster_forward_backward"] = min(fb, key=fb.__getitem__)
    if args.update_rounds > 0:
        res["updates"] = [time_updates(algo, args.update_rounds, args.update_calls,
                                       args.update_batch) for algo in ("matd3", "maddpg")]
    if args.route_rounds > 0 and onednn_switch_rounds() is False:
        res["updates"] = res.get("updates", []) + [
            time_updates(algo, args.route_rounds, args.update_calls, args.update_batch,
                         "fp32-route") for algo in ("matd3", "maddpg")]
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
    print(f"float32 matmul route here: {res['fp32_matmul_route']} (oneDNN's bf16 switch rounds: "
          f"{res['onednn_switch_rounds']})")
    for u in res.get("updates", []):
        lo, hi = u["ratio_ci95"]
        a, b = SWITCHES[u["switch"]][1]
        print(f"{u['algo']:6s} update: {a} {u[a + '_ms']:.2f} ms, {b} {u[b + '_ms']:.2f} ms; "
              f"{a} / {b} {u['ratio']:.3f} [{lo:.3f}, {hi:.3f}]")
    return res


if __name__ == "__main__":
    main()
