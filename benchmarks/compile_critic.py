"""The twin critics' loss, forward and backward, eager against ``torch.compile`` modes.

The MATD3 critic step at the update's shapes, written the plain way (``baddbmm``, ``relu``):
a joint input ``(N, B, D)``, every agent's two critics fused into one first layer
``(N, D, 2H)``, then ``(2N, H, H)`` and ``(2N, H, 1)``, and the importance-weighted squared TD
error summed over agents. Times one forward and backward pass per step (medians of
``--repeats`` blocks of ``--steps`` steps after a warm-up) in each ``--modes`` entry:
``eager``, or any ``torch.compile`` mode (``default``, ``max-autotune-no-cudagraphs``, ...).
This is the measurement behind the eager update (``docs/benchmarks.md``, ninth session).

    OMP_WAIT_POLICY=ACTIVE python benchmarks/compile_critic.py \\
        --modes eager default max-autotune-no-cudagraphs [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch

import flockrl  # noqa: F401  (thread wait policy and heap settings, as in training)


def critic_loss(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor, w1: torch.Tensor,
                b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor, w3: torch.Tensor,
                b3: torch.Tensor) -> torch.Tensor:
    """``x (N, B, D)``, targets ``y (2, N, B)``, weights ``w (N, B)`` -> scalar loss."""
    n, b, _ = x.shape
    hidden = w2.shape[-1]
    h = torch.relu(torch.baddbmm(b1, x, w1))  # (N, B, 2H): both critics of an agent at once
    h = h.view(n, b, 2, hidden).permute(2, 0, 1, 3).reshape(2 * n, b, hidden)  # (2N, B, H)
    h = torch.relu(torch.baddbmm(b2, h, w2))
    q = torch.baddbmm(b3, h, w3).view(2, n, b)
    return (w * (q - y).square()).mean(-1).sum()


def make_step(mode: str, n: int, batch: int, d: int, hidden: int, seed: int
              ) -> Callable[[], None]:
    """One forward + backward of :func:`critic_loss` in ``mode`` on fresh random tensors."""
    g = torch.Generator().manual_seed(seed)
    x, y, w = torch.randn(n, batch, d, generator=g), torch.randn(2, n, batch, generator=g), \
        torch.rand(n, batch, generator=g)
    params = [
        (torch.randn(n, d, 2 * hidden, generator=g) * d ** -0.5).requires_grad_(),
        torch.zeros(n, 1, 2 * hidden, requires_grad=True),
        (torch.randn(2 * n, hidden, hidden, generator=g) * hidden ** -0.5).requires_grad_(),
        torch.zeros(2 * n, 1, hidden, requires_grad=True),
        (torch.randn(2 * n, hidden, 1, generator=g) * hidden ** -0.5).requires_grad_(),
        torch.zeros(2 * n, 1, 1, requires_grad=True),
    ]
    fn = critic_loss if mode == "eager" else torch.compile(
        critic_loss, mode=None if mode == "default" else mode)

    def step() -> None:
        for p in params:
            p.grad = None
        fn(x, y, w, *params).backward()

    return step


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", nargs="+", default=["eager", "default"])
    ap.add_argument("--n-agents", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--in-dim", type=int, default=180, help="critic input N * (obs + act)")
    ap.add_argument("--units", type=int, default=64)
    ap.add_argument("--steps", type=int, default=30, help="steps per timed repeat")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=10, help="steps after the first (compiling) one")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.steps < 1 or args.warmup < 0:
        ap.error("--repeats and --steps must be >= 1, --warmup >= 0")
    res: dict = {"threads": torch.get_num_threads(), "torch": torch.__version__,
                 "shapes": {"n_agents": args.n_agents, "batch": args.batch, "in_dim": args.in_dim,
                            "units": args.units}}
    for mode in args.modes:
        step = make_step(mode, args.n_agents, args.batch, args.in_dim, args.units, args.seed)
        t0 = time.perf_counter()
        step()  # compiles, for a compiled mode
        first_s = time.perf_counter() - t0
        for _ in range(args.warmup):
            step()
        ms = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for _ in range(args.steps):
                step()
            ms.append((time.perf_counter() - t0) / args.steps * 1e3)
        res[mode] = {"ms_median": statistics.median(ms), "ms_min": min(ms), "ms_max": max(ms),
                     "first_step_s": first_s}
        if not args.json:
            print(f"{mode:28s} {res[mode]['ms_median']:7.2f} ms per step "
                  f"[{min(ms):.2f}, {max(ms):.2f}], first step {first_s:.1f} s", flush=True)
    if args.json:
        print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
