"""Environment throughput in agent-steps per second, random actions, resets included.

    python benchmarks/env_throughput.py [--num-envs 1 64 1024 4096] [--steps 200] [--compile] [--json]

Measures flockrl's batched ``FlockingEnv`` (N=5, M=10) at each num_envs, the PettingZoo adapter
(one world), and, when installed (the ``[bench]`` extra), PettingZoo MPE ``simple_spread``
(mpe2, N=5, continuous actions) and VMAS ``flocking`` at the largest num_envs, all in the
same process. With ``--compile`` it also times ``FlockingEnv(compile=True)`` (the fused step of
``flockrl.envs.fused``) at each num_envs >= 64; its compilation happens in the warm-up and is
not timed. Each figure is the median of ``--repeats`` timed runs after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch


def _timed(fn: Callable[[], int], repeats: int) -> dict[str, float]:
    fn()  # warm-up
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates)}


def flockrl_batched(num_envs: int, steps: int, device: str, n_agents: int = 5,
                    compile: bool = False) -> Callable[[], int]:
    from flockrl.envs import FlockingConfig, FlockingEnv
    from flockrl.envs.formation import diamond_offsets, formation_extent

    cfg = FlockingConfig()
    # large flocks need a larger arena: scale it until the diamond fits with room to travel
    ext = formation_extent(diamond_offsets(n_agents, cfg.formation_spacing)) + cfg.agent_radius
    scale = max(1.0, 2.5 * ext / cfg.arena_height)
    cfg = cfg.replace(n_agents=n_agents, arena_width=cfg.arena_width * scale,
                      arena_height=cfg.arena_height * scale)
    # the keyword only when set, so the script also runs on revisions before it existed
    env = FlockingEnv(cfg, num_envs=num_envs, device=device, **({"compile": True} if compile else {}))
    env.reset(seed=0)
    g = torch.Generator(device=device).manual_seed(0)

    def run() -> int:
        for _ in range(steps):
            env.step(torch.rand(num_envs, n_agents, 2, generator=g, device=device) * 2 - 1)
        return steps * num_envs * n_agents

    return run


def flockrl_pettingzoo(steps: int) -> Callable[[], int]:
    from flockrl.envs import parallel_env

    env = parallel_env()
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def run() -> int:
        n = 0
        for _ in range(steps):
            if not env.agents:
                env.reset()
            acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
            env.step(acts)
            n += len(acts)
        return n

    return run


def mpe_simple_spread(steps: int) -> Callable[[], int] | None:
    import importlib

    module = None
    for version in ("v4", "v3"):  # mpe2 1.2 renamed simple_spread_v3 to simple_spread_v4
        try:
            module = importlib.import_module(f"mpe2.simple_spread_{version}")
            break
        except ImportError:
            continue
    if module is None:
        return None
    env = module.parallel_env(N=5, continuous_actions=True, max_cycles=50)
    env.reset(seed=0)

    def run() -> int:
        n = 0
        for _ in range(steps):
            if not env.agents:
                env.reset()
            acts = {a: env.action_space(a).sample() for a in env.agents}
            env.step(acts)
            n += len(acts)
        return n

    return run


def vmas_scenario(name: str, num_envs: int, steps: int, device: str) -> Callable[[], int] | None:
    try:
        import vmas
    except ImportError:
        return None
    env = vmas.make_env(name, num_envs=num_envs, device=device, continuous_actions=True,
                        n_agents=5, max_steps=50, seed=0)
    env.reset()

    def run() -> int:
        for _ in range(steps):
            acts = [torch.rand(num_envs, 2, device=device) * 2 - 1 for _ in range(5)]
            _, _, dones, _ = env.step(acts)
            if bool(dones.any()):
                env.reset()  # VMAS resets all worlds at once after the fixed length
        return steps * num_envs * 5

    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--steps", type=int, default=200, help="env steps per timed run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-peers", action="store_true", help="skip MPE and VMAS")
    p.add_argument("--agents", type=int, default=5, help="agents per flockrl world (peers keep 5)")
    p.add_argument("--compile", action="store_true",
                   help="also time FlockingEnv(compile=True) at each num_envs >= 64")
    p.add_argument("--json", action="store_true", help="print one JSON object of agent-steps/s")
    a = p.parse_args()

    results: dict[str, dict[str, float]] = {}
    for e in a.num_envs:
        steps = max(20, a.steps if e >= 64 else a.steps * 5)
        results[f"flockrl/num_envs={e}"] = _timed(flockrl_batched(e, steps, a.device, a.agents), a.repeats)
        if a.compile and e >= 64:
            results[f"flockrl-compiled/num_envs={e}"] = _timed(
                flockrl_batched(e, steps, a.device, a.agents, compile=True), a.repeats)
    if a.agents == 5:
        results["flockrl-pettingzoo"] = _timed(flockrl_pettingzoo(a.steps * 5), a.repeats)
    if not a.no_peers and a.agents == 5:
        mpe = mpe_simple_spread(a.steps * 5)
        if mpe is not None:
            results["mpe2-simple_spread"] = _timed(mpe, a.repeats)
        big = max(a.num_envs)
        for scen in ("flocking", "navigation"):
            v = vmas_scenario(scen, big, max(20, a.steps // 4), a.device)
            if v is not None:
                results[f"vmas-{scen}/num_envs={big}"] = _timed(v, a.repeats)
    if a.json:
        print(json.dumps({k: v["median"] for k, v in results.items()}))
        return
    print(f"agent-steps/s on {a.device}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'configuration':34s} {'median':>14s} {'min':>14s} {'max':>14s}")
    for k, v in results.items():
        print(f"{k:34s} {v['median']:14,.0f} {v['min']:14,.0f} {v['max']:14,.0f}")
    if "mpe2-simple_spread" in results:
        ref = results["mpe2-simple_spread"]["median"]
        for k, v in results.items():
            print(f"  {k}: {v['median'] / ref:,.1f}x MPE simple_spread")


if __name__ == "__main__":
    main()
