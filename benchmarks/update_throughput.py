"""Time one full MATD3 / MADDPG update at the paper's shapes, and compare with the machine's peak.

What is timed (median over ``--repeats`` after warm-up):

* ``update``: one call of ``learner.update(batch)`` on a synthetic ``ReplaySample``-like
  batch: every agent's critics, and the actors + Polyak targets on their schedule
  (MATD3: every 2nd call), so each repeat averages an even number of calls;
* ``per_cycle`` (if ``flockrl.buffers.ReplayBuffer`` imports): ``sample`` from a
  prioritized buffer of capacity 1e6 holding ``--buffer-fill`` random transitions,
  ``update`` and ``update_priorities`` -- one training step's learning work;
* ``peak``: FP32 GFLOP/s of a large square matmul (the ceiling for these MLPs), on each float32
  route torch has here (its default BLAS and, where oneDNN's switch keeps float32, oneDNN),
  the faster one counting: on AMD CPUs MKL's large GEMM runs at about half of what the cores
  can do (a Zen 5 VM: 176 GFLOP/s against oneDNN's 367), and a fraction of MKL's figure
  would overstate how close the update comes to the machine's limit;
* ``agilerl`` (optional ``[bench]`` extra): AgileRL's ``MATD3.learn()`` and ``MADDPG.learn()``
  at the same shapes, timed in turn with flockrl's update and its ``per_cycle`` in every round
  (this VM's speed drifts by 10-15% over minutes); the speed-ups are the median of the rounds'
  ratios: ``speedup_vs_agilerl*`` for the update alone, ``speedup_vs_agilerl_with_sampling*``
  for the cycle (issue 3's "sampling included"; AgileRL's ``learn()`` is given its batch);
* every update is timed in each of ``--precisions`` (default fp32 and bf16).

Achieved GFLOP/s use an analytic count of the products the update runs (:func:`update_flops`).

Threads: on the 2-vCPU VM this was developed on, torch's OpenMP workers go to sleep
between the update's many short parallel regions and take milliseconds to wake, so
with 2 threads the update ran *10x slower* (~400 ms) than with 1 (~35 ms CPU) unless
``OMP_WAIT_POLICY=ACTIVE`` is set in the environment before Python starts (it must
be set before torch loads): then 2 threads gave ~22-29 ms on a partly loaded machine.
With other processes busy on the same cores, ``--threads 1`` is the robust choice.
The JSON records ``omp_wait_policy``, and ``*_update_cpu_ms`` (process CPU time,
which with one thread estimates the wall time on an idle machine).

Usage: ``OMP_WAIT_POLICY=ACTIVE python benchmarks/update_throughput.py [--json] [--threads 2]``
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import sys
import time
from collections import Counter, namedtuple
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

import flockrl
from flockrl.algos import make_learner
from flockrl.buffers import ReplaySample
from flockrl.nets import (
    fp32_matmul_route,
    narrow_kernel,
    native_bf16,
    onednn_fp32_matmuls,
    onednn_switch_rounds,
)

# Same fields as flockrl.buffers.ReplaySample (defined here so the benchmark runs without it).
Batch = namedtuple("Batch", "indices weights obs actions rewards next_obs terminated")


# ------------------------------------------------------------------ helpers
def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def even_calls(calls: int) -> int:
    """``calls`` rounded up to even: MATD3 updates its actors on every 2nd call, so a timing
    over an even number of calls averages a whole schedule."""
    return 2 * ((calls + 1) // 2)


def median_ms(
    fn: Callable[[], None], calls: int, repeats: int, warmup: int, device: torch.device
) -> float:
    """Median over ``repeats`` of the mean wall time (ms) of one of ``calls`` calls of ``fn``."""
    return timed(fn, calls, repeats, warmup, device)[0]


def timed(
    fn: Callable[[], None], calls: int, repeats: int, warmup: int, device: torch.device
) -> tuple[float, float]:
    """Median (wall ms, process-CPU ms) per call of ``fn`` over ``repeats`` of ``calls`` calls.

    The CPU time of this process excludes the time it was descheduled, so with one
    thread it estimates the wall time on an idle machine (with more threads it also
    counts every thread's busy-waiting and so overstates).
    """
    for _ in range(warmup * calls):
        fn()
    sync(device)
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            fn()
        sync(device)
        wall.append((time.perf_counter() - t0) / calls * 1e3)
        cpu.append((time.process_time() - c0) / calls * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def synth_batch(n: int, b: int, obs_dim: int, act_dim: int, device: torch.device,
                joint: bool = True) -> Any:
    """A random batch as ``ReplayBuffer.sample`` returns it: ``obs (N, B, N, obs_dim)`` etc.

    With ``joint`` (the default) it is a :class:`~flockrl.buffers.ReplaySample` laid out like
    the buffer's: each row's observations and actions side by side in ``joint`` (the critic's
    input, of which ``obs`` and ``actions`` are views) and the next observations in
    ``next_joint`` with scratch columns for the target actions. The update then does exactly
    the work it does in training, where it never concatenates its critic inputs. Without, a
    plain batch of separate tensors, which the update concatenates itself.
    """
    g = torch.Generator().manual_seed(0)
    n_obs = n * obs_dim
    rows = torch.empty(n, b, n_obs + n * act_dim)
    rows[..., :n_obs] = torch.randn(n, b, n_obs, generator=g)
    rows[..., n_obs:] = torch.rand(n, b, n * act_dim, generator=g) * 2 - 1
    next_rows = torch.zeros_like(rows)
    next_rows[..., :n_obs] = torch.randn(n, b, n_obs, generator=g)
    rows, next_rows = rows.to(device), next_rows.to(device)
    fields = {
        "indices": torch.randint(0, 1_000_000, (n, b), generator=g).to(device),
        "weights": torch.rand(n, b, generator=g).to(device),
        "obs": rows[..., :n_obs].unflatten(-1, (n, obs_dim)),
        "actions": rows[..., n_obs:].unflatten(-1, (n, act_dim)),
        "rewards": torch.randn(n, b, generator=g).to(device),
        "next_obs": next_rows[..., :n_obs].unflatten(-1, (n, obs_dim)),
        "terminated": (torch.rand(n, b, generator=g) < 0.02).float().to(device),
    }
    if not joint:
        return Batch(**{k: v.contiguous() for k, v in fields.items()})
    return ReplaySample(**fields, joint=rows, next_joint=next_rows)


def peak_routes(device: torch.device) -> list[str]:
    """The float32 matmul routes whose large-GEMM speed the peak takes the best of: torch's
    default BLAS everywhere, and oneDNN's float32 kernels on CPUs where its switch keeps
    float32 (:func:`flockrl.nets.onednn_switch_rounds` is False)."""
    if device.type == "cpu" and onednn_switch_rounds() is False:
        return ["default", "onednn"]
    return ["default"]


def fp32_peak_samples(device: torch.device, size: int) -> dict[str, list[float]]:
    """FP32 GFLOP/s samples of a ``size``-square matmul on each of :func:`peak_routes`."""
    out = {}
    for route in peak_routes(device):
        with onednn_fp32_matmuls(route == "onednn"):
            out[route] = matmul_gflops(device, size)
    return out


def matmul_gflops(device: torch.device, size: int = 4096, repeats: int = 5,
                  dtype: torch.dtype = torch.float32) -> list[float]:
    """GFLOP/s (FP32 by default) of ``repeats`` timed ``size x size`` matmuls (after one warm-up)."""
    a = torch.randn(size, size, device=device, dtype=dtype)
    b = torch.randn(size, size, device=device, dtype=dtype)
    torch.mm(a, b)
    out = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        torch.mm(a, b)
        sync(device)
        out.append(2 * size**3 / (time.perf_counter() - t0) / 1e9)
    return out


MATMULS = ("mm", "bmm", "addmm", "baddbmm")
"""The aten products :class:`RecordMatmuls` counts (flockrl's layers are ``bmm``, AgileRL's
``addmm`` and ``mm``)."""


class RecordMatmuls(TorchDispatchMode):
    """Counts every aten product of :data:`MATMULS` by (op, shapes, strides, dtypes), backward
    passes included, and adds up the wall seconds spent inside them (``seconds``; on CUDA
    each product is synchronised around); ``update_profile.py --floor`` and AgileRL's FLOP
    count use it."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[tuple[Any, ...]] = Counter()
        self.seconds = 0.0

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        name = func.overloadpacket.__name__
        if name not in MATMULS:
            return func(*args, **(kwargs or {}))
        tensors = [a for a in args if isinstance(a, torch.Tensor)]
        self.counts[(name, *((tuple(a.shape), a.stride(), a.dtype) for a in tensors))] += 1
        cuda = any(a.is_cuda for a in tensors)
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = func(*args, **(kwargs or {}))
        if cuda:
            torch.cuda.synchronize()
        self.seconds += time.perf_counter() - t0
        return out


def product_flop(name: str, *tensors: tuple[Any, ...]) -> float:
    """FLOPs of one product from its operands' (shape, stride, dtype); the additive operand
    of ``addmm``/``baddbmm`` comes first and is skipped."""
    a, b = [t[0] for t in tensors][-2:]
    batch = a[0] if len(a) == 3 else 1
    return 2.0 * batch * a[-2] * a[-1] * b[-1]


def mlp_flops(rows: int, dims: list[int]) -> int:
    """Forward FLOPs of one MLP: ``sum 2 * in * out * rows`` over its linear layers."""
    return sum(2 * rows * i * o for i, o in itertools.pairwise(dims))


def update_flops(
    n: int, actor_in: int, critic_in: int, act_dim: int, b: int, units: int, n_critics: int,
    policy_delay: int,
) -> float:
    """Average FLOPs of one update call: the matrix products it runs, nothing more.

    A trained layer costs its forward product, its weight gradient (as much again) and its
    input gradient (as much again) except in the first layer, whose input needs none. So:
    target actors (``N * B`` rows each) and target critics forward only; the online critics
    trained; on every ``policy_delay``-th call the actors trained, critic 1's first layer
    forward without gradient, its own-action columns (``act_dim -> units``, forward and input
    gradient), and its other layers forward and input gradient (its weights are detached).
    ``tests/test_benchmarks.py`` checks this against the products the update really runs with
    the narrow layers' ``bmm`` kernels; the ``transposed`` ones (``flockrl.nets.narrow_kernel``)
    compute each 64 -> 1 layer's rank-1 input gradient as a broadcast multiply, still counted
    here as the product it replaces (0.1% of the count at the paper's shapes).
    (Until 2026-12-15 the count used the common convention backward = 2x forward everywhere,
    which counted the first layers' unneeded input gradients: 1.87 instead of 1.57 GFLOP for
    MATD3 at the paper's shapes.)
    """
    actor = [actor_in, units, units, act_dim]
    critic = [critic_in, units, units, 1]

    def trained(rows: int, dims: list[int]) -> int:
        return 2 * mlp_flops(rows, dims) + mlp_flops(rows, dims[1:])

    per_call = (
        n * mlp_flops(n * b, actor)  # target actors on all agents' next_obs
        + n_critics * n * mlp_flops(b, critic)  # target critics
        + n_critics * n * trained(b, critic)  # online critics
    )
    actor_step = (
        n * trained(b, actor)
        + n * mlp_flops(b, critic[:2])  # [x, a] W1, no gradient
        + 2 * n * mlp_flops(b, [act_dim, units])  # (mu_i - a_i) W1[a_i rows], and its gradient
        + 2 * n * mlp_flops(b, critic[1:])  # critic 1's other layers, forward and input gradient
    )
    return per_call + actor_step / policy_delay


def learner_flops(learner: Any, b: int) -> float:
    """:func:`update_flops` for a flockrl learner's own shapes (parameter sharing included:
    a shared network's agent id enters its first layer as a per-agent bias, no product)."""
    cfg = learner.config
    id_cols = learner.n_agents if cfg.share_params else 0
    return update_flops(learner.n_agents, learner.obs_dim, learner.critic_in_dim - id_cols,
                        learner.act_dim, b, cfg.num_units, cfg.n_critics, cfg.policy_delay)


# ------------------------------------------------------------------ timings
def time_update(algo: str, args: argparse.Namespace, device: torch.device,
                precision: str = "fp32") -> dict[str, Any]:
    torch.manual_seed(0)
    learner = make_learner(
        algo, args.n_agents, args.obs_dim, args.act_dim, device, num_units=args.units,
        share_params=args.share_params, own_first=args.own_first, precision=precision,
    )
    batch = synth_batch(args.n_agents, args.batch, args.obs_dim, args.act_dim, device)
    calls = even_calls(args.calls)
    ms, cpu_ms = timed(lambda: learner.update(batch), calls, args.repeats, args.warmup, device)
    flops = learner_flops(learner, args.batch)
    return {
        "ms": ms,
        "cpu_ms": cpu_ms,
        "flops": flops,
        "gflops": flops / (ms * 1e-3) / 1e9,
        "learner": learner,
    }


def make_buffer(args: argparse.Namespace, device: torch.device) -> Any | None:
    """A prioritized buffer of capacity 1e6 holding ``--buffer-fill`` random transitions, or
    None when ``--no-buffer`` is given or ``flockrl.buffers`` does not import."""
    if args.no_buffer:
        return None
    try:
        from flockrl.buffers import ReplayBuffer
    except ImportError:
        return None
    n, o, a = args.n_agents, args.obs_dim, args.act_dim
    buf = ReplayBuffer(1_000_000, n, o, a, device=device, prioritized=True)
    chunk = 50_000
    for start in range(0, args.buffer_fill, chunk):
        t = min(chunk, args.buffer_fill - start)
        buf.add(
            torch.randn(t, n, o),
            torch.rand(t, n, a) * 2 - 1,
            torch.randn(t, n),
            torch.randn(t, n, o),
            torch.zeros(t, n),
        )
    return buf


def cycle_fn(learner: Any, buf: Any, args: argparse.Namespace,
             device: torch.device) -> Callable[[], None]:
    """One training step's learning work: ``sample`` from ``buf``, ``update``,
    ``update_priorities`` (the update "sampling included" of issue 3)."""
    gen = torch.Generator(device).manual_seed(0)

    def cycle() -> None:
        sample = buf.sample(args.batch, beta=0.4, generator=gen)
        out = learner.update(sample)
        buf.update_priorities(sample.indices, out["td_abs"])

    return cycle


def agilerl_learn(args: argparse.Namespace, device: torch.device,
                  algo: str = "matd3") -> tuple[Callable[[], None] | None, str | None]:
    """One call of AgileRL's ``MATD3.learn()`` / ``MADDPG.learn()`` at the same shapes, as a
    function; ``(None, reason)`` if unavailable."""
    try:
        import numpy as np
        from agilerl.algorithms import MADDPG as AgileMADDPG
        from agilerl.algorithms import MATD3 as AgileMATD3
        from gymnasium import spaces
    except ImportError as e:
        return None, f"agilerl not installed ({e.name})"
    n, o, a, b = args.n_agents, args.obs_dim, args.act_dim, args.batch
    ids = [f"agent_{i}" for i in range(n)]
    try:
        kwargs: dict[str, Any] = {
            "observation_spaces": [spaces.Box(-np.inf, np.inf, (o,), np.float32)] * n,
            "action_spaces": [spaces.Box(-1.0, 1.0, (a,), np.float32)] * n,
            "agent_ids": ids,
            "net_config": {"encoder_config": {"hidden_size": [args.units, args.units]}},
            "batch_size": b,
            "lr_actor": 1e-2,
            "lr_critic": 1e-2,
            "gamma": 0.95,
            "tau": 0.01,
            "device": str(device),
        }
        agent = AgileMATD3(**kwargs, policy_freq=2) if algo == "matd3" else AgileMADDPG(**kwargs)
        g = torch.Generator().manual_seed(0)

        def per_agent(*shape: int) -> dict[str, torch.Tensor]:
            return {i: torch.randn(*shape, generator=g).to(device) for i in ids}

        fields = {
            "obs": per_agent(b, o),
            "action": per_agent(b, a),
            "reward": per_agent(b, 1),
            "next_obs": per_agent(b, o),
            "done": {i: torch.zeros(b, 1, device=device) for i in ids},
        }
        try:  # AgileRL >= 2.5x: a nested TensorDict (field -> agent id -> tensor)
            from tensordict import TensorDict

            experiences: Any = TensorDict(fields, batch_size=[b], device=device)
        except ImportError:  # older AgileRL: a tuple of per-agent dicts
            experiences = tuple(fields.values())
        agent.learn(experiences)  # fails here, not in the timing, if the API drifted
        return lambda: agent.learn(experiences), None
    except Exception as e:  # noqa: BLE001 -- any API drift: report, don't fail the benchmark
        return None, f"agilerl failed: {type(e).__name__}: {e}"


def interleaved(fns: dict[str, Callable[[], None]], calls: int, repeats: int, warmup: int,
                device: torch.device) -> dict[str, list[float]]:
    """Per-call wall ms of each function over ``repeats`` rounds, the functions timed in turn
    within every round (a, b, c, a, b, c, ...), ``calls`` calls each.

    This VM's speed drifts by 10-15% over minutes, so timings taken one after the other (all
    of a, then all of b) compare different machines; a ratio of samples from the same round
    compares the same one.
    """
    for fn in fns.values():
        for _ in range(warmup * calls):
            fn()
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            sync(device)
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            sync(device)
            out[name].append((time.perf_counter() - t0) / calls * 1e3)
    return out


def no_agilerl(note: str | None) -> dict[str, Any]:
    """:func:`time_agilerl`'s result without AgileRL, saying why."""
    return {"ms": None, "note": note, "speedup": {}, "ours_ms": {},
            "speedup_with_sampling": {}, "cycle_ms": {}}


def time_agilerl(args: argparse.Namespace, device: torch.device, algo: str,
                 ours: dict[str, Any], cycles: dict[str, Callable[[], None]] | None = None,
                 ) -> dict[str, Any]:
    """AgileRL's ``learn()`` timed in turn with flockrl's update of each precision in ``ours``
    (precision -> learner) and, if given, with the sampling-included cycles of ``cycles``
    (precision -> :func:`cycle_fn`), see :func:`interleaved`.

    Returns ``{"ms": AgileRL's median ms or None, "mflop": the products one call of it runs
    (counted by :class:`RecordMatmuls`, backward included), "note": why None, "speedup": {precision:
    median over rounds of AgileRL ms / flockrl update ms}, "ours_ms": {precision: median ms},
    "speedup_with_sampling": {precision: likewise for the cycle}, "cycle_ms": {...}}``.
    """
    learn, why = agilerl_learn(args, device, algo)
    if learn is None:
        return no_agilerl(why)
    batch = synth_batch(args.n_agents, args.batch, args.obs_dim, args.act_dim, device)
    fns: dict[str, Callable[[], None]] = {"agilerl": learn}
    for prec, learner in ours.items():
        fns[prec] = lambda learner=learner: learner.update(batch)
    for prec, cycle in (cycles or {}).items():
        fns[f"cycle:{prec}"] = cycle
    calls = even_calls(args.calls)  # both MATD3s update their actors every 2nd call
    t = interleaved(fns, calls, args.repeats, args.warmup, device)

    def ratio(name: str) -> float:
        return statistics.median(a / o for a, o in zip(t["agilerl"], t[name], strict=True))

    rec = RecordMatmuls()  # AgileRL's networks are not flockrl's: count the work it does
    schedule = even_calls(1)  # one whole policy-delay schedule is enough to count
    with rec:
        for _ in range(schedule):
            learn()
    flops = sum(c * product_flop(name, *ops) for (name, *ops), c in rec.counts.items()) / schedule
    return {
        "ms": statistics.median(t["agilerl"]),
        "mflop": flops / 1e6,
        "note": None,
        "speedup": {p: ratio(p) for p in ours},
        "ours_ms": {p: statistics.median(t[p]) for p in ours},
        "speedup_with_sampling": {p: ratio(f"cycle:{p}") for p in cycles or {}},
        "cycle_ms": {p: statistics.median(t[f"cycle:{p}"]) for p in cycles or {}},
    }


# --------------------------------------------------------------------- main
def time_training(algo: str, args: argparse.Namespace, transitions: int,
                  precision: str = "fp32", windows: int = 5) -> list[float]:
    """Env steps per second of the real training loop at the paper's settings, measured after
    learning has started: collection, buffer writes, PER sampling, updates, priority updates.
    One rate per window of ``transitions // windows`` steps, in a row (the median is the
    figure; one short window moved by 25% between two runs on the noisy VM)."""
    import tempfile

    from flockrl.train import Trainer, resolve_config

    over = {"device": args.device, "num_envs": args.num_envs, "progress": False,
            "tensorboard": False, "precision": precision,
            "bias_every": 10**9, "checkpoint_every": 10**9}
    if args.train_batch is not None:  # a smaller batch starts learning sooner (rehearsals)
        over["batch_size"] = args.train_batch
    if args.train_buffer_size is not None:  # and a smaller buffer is allocated sooner
        over["buffer_size"] = args.train_buffer_size
    cfg, env_cfg = resolve_config(f"paper-{algo}", over)
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, env_cfg, Path(tmp))
        while tr.buffer.size < tr.learning_starts:  # random-action warm-up, not timed
            tr.step()
        for _ in range(20):
            tr.step()
        rates, window = [], max(1, transitions // windows)
        for _ in range(windows):
            sync(torch.device(args.device))
            start_steps, t0 = tr.env_steps, time.perf_counter()
            while tr.env_steps - start_steps < window:
                tr.step()
            sync(torch.device(args.device))
            rates.append((tr.env_steps - start_steps) / (time.perf_counter() - t0))
        for log in (tr.metrics, tr.update_log, tr.bias_log):
            log.close()
    return rates


def result_key(algo: str, prec: str) -> str:
    """Prefix of an (algorithm, precision)'s JSON keys; fp32 keeps the historical names."""
    return algo if prec == "fp32" else f"{algo}_{prec}"


def speedup_key(algo: str, prec: str, sampling: bool = False) -> str:
    """JSON key of the speed-up over AgileRL:
    ``speedup_vs_agilerl[_with_sampling][_maddpg][_bf16]``."""
    return ("speedup_vs_agilerl" + ("_with_sampling" if sampling else "")
            + ("" if algo == "matd3" else f"_{algo}") + ("" if prec == "fp32" else f"_{prec}"))


def add_shape_args(p: argparse.ArgumentParser) -> None:
    """The update's shapes (the paper's by default) and the PER buffer's fill, shared with
    ``update_profile.py``."""
    p.add_argument("--n-agents", type=int, default=5)
    p.add_argument("--obs-dim", type=int, default=34)
    p.add_argument("--act-dim", type=int, default=2)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--units", type=int, default=64)
    p.add_argument("--buffer-fill", type=int, default=200_000)


def default_precisions(device: torch.device) -> str:
    """'fp32,bf16' where bf16 products are native (CUDA; CPUs with AVX512-BF16 or AMX), else
    'fp32': elsewhere autocast emulates bf16 matmuls far slower than fp32, and timing them
    would take most of the run (an AVX2 EPYC VM, eleventh session)."""
    native = native_bf16(device)
    return "fp32,bf16" if native else "fp32"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    add_shape_args(p)
    p.add_argument("--calls", type=int, default=10, help="update calls per repeat (even)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--warmup", type=int, default=1, help="warm-up repeats")
    p.add_argument("--no-buffer", action="store_true", help="skip the PER cycle timing")
    p.add_argument("--no-agilerl", action="store_true", help="skip the AgileRL timing")
    p.add_argument("--train-transitions", type=int, default=100_000,
                   help="env transitions timed in the training loop, in 5 windows whose median "
                        "rate is the figure (0: skip)")
    p.add_argument("--num-envs", type=int, default=100,
                   help="parallel worlds of the training loop (the paper presets' 100)")
    p.add_argument("--train-batch", type=int, default=None,
                   help="the training loop's batch (default: the paper presets' 1024; learning "
                        "starts after batch x 50 random transitions, so a small one rehearses fast)")
    p.add_argument("--train-buffer-size", type=int, default=None,
                   help="the training loop's replay capacity (default: the paper presets' 1e6)")
    p.add_argument("--share-params", action="store_true", help="one actor/critic pair for all agents")
    p.add_argument("--own-first", action="store_true",
                   help="with --share-params: each agent's critic reads its own blocks first")
    p.add_argument("--peak-size", type=int, default=4096,
                   help="side of the square matmul that measures the peak GFLOP/s")
    p.add_argument("--precisions", default=None,
                   help="comma-separated update precisions to time (fp32 first is the reference; "
                        "default fp32,bf16 where the device multiplies bf16 natively, else fp32)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    # Peak = median of samples taken before and after the updates: on a shared machine
    # the load drifts, and this brackets the period the updates ran in.
    peak_samples = fp32_peak_samples(device, args.peak_size)
    res: dict[str, Any] = {
        "device": str(device),
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "malloc_tuned": flockrl.MALLOC_TUNED,  # process-wide: AgileRL's timing gets it too
        "torch": torch.__version__,
        "num_envs": args.num_envs,
        "shapes": {
            "n_agents": args.n_agents,
            "obs_dim": args.obs_dim,
            "act_dim": args.act_dim,
            "batch": args.batch,
            "units": args.units,
        },
    }
    precisions = [p.strip() for p in (args.precisions or default_precisions(device)).split(",")
                  if p.strip()]
    res["precisions"] = precisions
    res["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    res["narrow_kernel"] = narrow_kernel() if device.type == "cpu" else None
    res["fp32_matmul_route"] = fp32_matmul_route() if device.type == "cpu" else None
    timings = {(algo, prec): time_update(algo, args, device, prec)
               for prec in precisions for algo in ("matd3", "maddpg")}
    for route, samples in fp32_peak_samples(device, args.peak_size).items():
        peak_samples[route] += samples
    res["peak_gflops_by_route"] = {r: statistics.median(v) for r, v in peak_samples.items()}
    res["peak_route"] = max(res["peak_gflops_by_route"], key=res["peak_gflops_by_route"].get)
    res["peak_gflops"] = peak = res["peak_gflops_by_route"][res["peak_route"]]
    if "bf16" in precisions:
        res["peak_bf16_gflops"] = statistics.median(matmul_gflops(device, args.peak_size, dtype=torch.bfloat16))
    for (algo, prec), t in timings.items():
        key = result_key(algo, prec)
        res[f"{key}_update_ms"] = t["ms"]
        res[f"{key}_update_cpu_ms"] = t["cpu_ms"]
        res[f"{key}_update_mflop"] = t["flops"] / 1e6
        res[f"{key}_update_gflops"] = t["gflops"]
        res[f"{key}_peak_fraction"] = t["gflops"] / peak  # against the FP32 peak, always
        res[f"{key}_per_cycle_ms"] = None
    buf = make_buffer(args, device)  # one buffer for every learner's cycle (timing only)
    cycles = {} if buf is None else {
        key: cycle_fn(t["learner"], buf, args, device) for key, t in timings.items()}
    for (algo, prec), cycle in cycles.items():
        res[f"{result_key(algo, prec)}_per_cycle_ms"] = median_ms(
            cycle, even_calls(args.calls), args.repeats, args.warmup, device)
    for algo in ("matd3", "maddpg"):
        ours = {prec: timings[algo, prec]["learner"] for prec in precisions}
        mine = {prec: cycles[algo, prec] for prec in precisions if (algo, prec) in cycles}
        agile = (no_agilerl("skipped") if args.no_agilerl
                 else time_agilerl(args, device, algo, ours, mine))
        res[f"agilerl_{algo}_learn_ms"] = agile["ms"]
        res[f"agilerl_{algo}_learn_mflop"] = agile.get("mflop")
        res["agilerl_note"] = res.get("agilerl_note") or agile["note"]
        for prec in precisions:
            key = result_key(algo, prec)
            res[speedup_key(algo, prec)] = agile["speedup"].get(prec)
            # issue 3's figure: flockrl's update with PER sampling and priority updates
            res[speedup_key(algo, prec, sampling=True)] = agile["speedup_with_sampling"].get(prec)
            # flockrl's own ms in the rounds it was timed in turn with AgileRL
            res[f"{key}_update_ms_beside_agilerl"] = agile["ours_ms"].get(prec)
            res[f"{key}_per_cycle_ms_beside_agilerl"] = agile["cycle_ms"].get(prec)

    paper_transitions = 300_000 * 50
    for prec in precisions:
        for algo in ("matd3", "maddpg"):
            key = result_key(algo, prec)
            rates = (time_training(algo, args, args.train_transitions, prec)
                     if args.train_transitions else [])
            rate = statistics.median(rates) if rates else None
            res[f"{key}_train_env_steps_per_s"] = rate
            res[f"{key}_train_env_steps_per_s_min_max"] = [min(rates), max(rates)] if rates else None
            res[f"{key}_projected_paper_run_min"] = paper_transitions / rate / 60 if rate else None
    first = precisions[0]
    res["train_env_steps_per_s"] = res[f"{result_key('matd3', first)}_train_env_steps_per_s"]
    res["projected_paper_run_min"] = {
        a: res[f"{result_key(a, first)}_projected_paper_run_min"] for a in ("matd3", "maddpg")}

    if args.json:
        print(json.dumps(res))
    else:
        print_table(res)
    return res


def print_table(res: dict[str, Any]) -> None:
    s = res["shapes"]
    print(
        f"device={res['device']} threads={res['threads']} "
        f"OMP_WAIT_POLICY={res['omp_wait_policy']} malloc_tuned={res.get('malloc_tuned')} "
        f"torch={res['torch']} "
        f"N={s['n_agents']} obs={s['obs_dim']} act={s['act_dim']} B={s['batch']} "
        f"units={s['units']}"
    )
    routes = res.get("peak_gflops_by_route", {})
    by_route = (" (" + ", ".join(f"{r} {g:.1f}" for r, g in routes.items()) + ")"
                if len(routes) > 1 else "")
    print(f"peak FP32 matmul: {res['peak_gflops']:.1f} GFLOP/s{by_route}"
          + (f", BF16: {res['peak_bf16_gflops']:.1f} GFLOP/s" if "peak_bf16_gflops" in res else ""))
    keys = [(a if p == "fp32" else f"{a}_{p}", a, p) for p in res["precisions"] for a in ("matd3", "maddpg")]
    for key, algo, prec in keys:
        cyc = res[f"{key}_per_cycle_ms"]
        print(
            f"{algo:7s} {prec} update {res[f'{key}_update_ms']:7.2f} ms  "
            f"({res[f'{key}_update_mflop']:.0f} MFLOP, "
            f"{res[f'{key}_update_gflops']:.1f} GFLOP/s, "
            f"{100 * res[f'{key}_peak_fraction']:.0f}% of FP32 peak; "
            f"process CPU {res[f'{key}_update_cpu_ms']:.2f} ms)  "
            f"PER sample+update+priorities: {'n/a' if cyc is None else f'{cyc:.2f} ms'}"
        )
    for key, algo, prec in keys:
        rate = res[f"{key}_train_env_steps_per_s"]
        if rate:
            print(f"{algo:7s} {prec} training loop (paper preset, {res['num_envs']} worlds): "
                  f"{rate:,.0f} env steps/s -> 300k episodes in "
                  f"{res[f'{key}_projected_paper_run_min']:.0f} min")
    for algo, label in (("matd3", "MATD3"), ("maddpg", "MADDPG")):
        ms = res.get(f"agilerl_{algo}_learn_ms")
        if ms is None:
            print(f"AgileRL {label}.learn: n/a ({res['agilerl_note']})")
            continue
        for prec in res["precisions"]:
            with_sampling = res.get(speedup_key(algo, prec, sampling=True))
            print(f"AgileRL {label}.learn: {ms:.2f} ms -> flockrl {label} {prec} speed-up "
                  f"{res[speedup_key(algo, prec)]:.2f}x (update), "
                  + ("n/a" if with_sampling is None else f"{with_sampling:.2f}x")
                  + " (PER sampling and priority updates included)")

if __name__ == "__main__":
    main(sys.argv[1:])
