"""The whole benchmark suite (`make bench`): every figure of docs/benchmarks.md in one run.

    python benchmarks/suite.py [--quick] [--device cpu|cuda] [--out benchmarks/results]

Runs, each in its own process so thread settings cannot leak between them:
  1. environment throughput: flockrl at num_envs 1/16/256/4096, MPE simple_spread, VMAS
     flocking and navigation (peers skipped when the [bench] extra is not installed);
  2. update throughput: flockrl MATD3 / MADDPG against AgileRL, plus
  3. the end-to-end training loop and the projected paper run, and
  4. the machine's peak FP32 matmul against the update's achieved GFLOP/s;
  5. scaling of update time with N (with and without parameter sharing) and batch size,
     and of env step time with N, with a fitted power law;
  6. the prioritized buffer alone against uniform sampling.
Writes ``<out>/<machine>-<date>.json``, PNG plots beside it, and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def run_json(script: str, *args: str, env_extra: dict[str, str] | None = None) -> dict[str, Any]:
    """Run a benchmark script with --json in a fresh process; its last stdout line is the JSON.

    ``env_extra``: environment variables set for that process (e.g. ``PYTHONPATH``)."""
    env = dict(os.environ, **(env_extra or {}))
    env.setdefault("OMP_WAIT_POLICY", "ACTIVE")
    cmd = [sys.executable, str(HERE / script), "--json", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        extra = f" ({' '.join(f'{k}={v}' for k, v in env_extra.items())})" if env_extra else ""
        raise RuntimeError(f"{' '.join(cmd)}{extra} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def fit_power(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope of log y against log x: y ~ x^slope."""
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    num = sum((a - mx) * (b - my) for a, b in zip(lx, ly, strict=True))
    den = sum((a - mx) ** 2 for a in lx)
    return num / den if den else float("nan")


def obs_dim(n: int, m: int = 10) -> int:
    return 6 + 2 * (n - 1) + 2 * m


def scaling(args: argparse.Namespace) -> dict[str, Any]:
    ns = [3, 5] if args.quick else [3, 5, 9, 17, 33]
    batches = [64, 128] if args.quick else [256, 512, 1024, 2048]
    rep = ["--repeats", "3" if args.quick else "5", "--calls", "2" if args.quick else "4",
           "--no-buffer", "--no-agilerl", "--train-transitions", "0", "--device", args.device,
           "--precisions", "fp32"]
    res: dict[str, Any] = {"n_agents": ns, "batch": batches}
    for share in (False, True):
        key = "update_ms_vs_n" + ("_shared" if share else "")
        res[key] = [run_json("update_throughput.py", "--n-agents", str(n), "--obs-dim", str(obs_dim(n)),
                             *rep, *(["--share-params"] if share else []))["matd3_update_ms"] for n in ns]
        res[key + "_exponent"] = fit_power(ns, res[key])
    res["update_ms_vs_batch"] = [run_json("update_throughput.py", "--batch", str(b), *rep)["matd3_update_ms"]
                                 for b in batches]
    res["update_ms_vs_batch_exponent"] = fit_power(batches, res["update_ms_vs_batch"])
    env_ms = []
    for n in ns:
        r = run_json("env_throughput.py", "--num-envs", "1024", "--steps", "20" if args.quick else "100",
                     "--repeats", "3" if args.quick else "5", "--no-peers", "--agents", str(n),
                     "--device", args.device)
        env_ms.append(1024 * n / r["flockrl/num_envs=1024"] * 1e3)  # ms per step of 1024 worlds
    res["env_step_ms_vs_n"] = env_ms
    res["env_step_ms_vs_n_exponent"] = fit_power(ns, env_ms)
    return res


def plots(results: dict[str, Any], stem: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    out = []
    env = results["env"]
    fig, ax = plt.subplots(figsize=(7, 4))
    names = list(env)
    ax.barh(names, [env[k] for k in names], color=["tab:blue" if k.startswith("flockrl") else "tab:gray"
                                                     for k in names])
    ax.set_xscale("log")
    ax.set_xlabel("agent-steps per second (log scale)")
    ax.set_title(f"Environment throughput, {results['machine']['description'].split(',')[0]}")
    fig.tight_layout()
    path = stem.with_name(stem.name + "-env.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    out.append(path)

    sc = results["scaling"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ns = sc["n_agents"]
    axes[0].loglog(ns, sc["update_ms_vs_n"], "o-", label=f"per-agent nets (~N^{sc['update_ms_vs_n_exponent']:.2f})")
    axes[0].loglog(ns, sc["update_ms_vs_n_shared"], "s-",
                   label=f"shared nets (~N^{sc['update_ms_vs_n_shared_exponent']:.2f})")
    axes[0].set_xlabel("agents N")
    axes[0].set_ylabel("MATD3 update (ms)")
    axes[0].legend(fontsize=8)
    axes[1].loglog(sc["batch"], sc["update_ms_vs_batch"], "o-",
                   label=f"~B^{sc['update_ms_vs_batch_exponent']:.2f}")
    axes[1].set_xlabel("batch size B (N=5)")
    axes[1].set_ylabel("MATD3 update (ms)")
    axes[1].legend(fontsize=8)
    axes[2].loglog(ns, sc["env_step_ms_vs_n"], "o-", label=f"~N^{sc['env_step_ms_vs_n_exponent']:.2f}")
    axes[2].set_xlabel("agents N (M=10)")
    axes[2].set_ylabel("env step, 1024 worlds (ms)")
    axes[2].legend(fontsize=8)
    plain = ticker.FuncFormatter(lambda v, _: f"{v:g}")
    for a, xs in zip(axes, (ns, sc["batch"], ns), strict=True):
        a.grid(alpha=0.3, which="both")
        a.set_xticks(xs)  # the measured sizes, in plain numbers (log axes crowd them otherwise)
        a.xaxis.set_major_formatter(plain)
        a.xaxis.set_minor_formatter(ticker.NullFormatter())
        a.yaxis.set_major_formatter(plain)
        lo, hi = a.get_ylim()  # about a decade: the minor ticks carry the labels, keep them plain
        a.yaxis.set_minor_formatter(plain if hi / lo < 30 else ticker.NullFormatter())
    fig.suptitle("Scaling (log-log, fitted power law in the legend)")
    fig.tight_layout()
    path = stem.with_name(stem.name + "-scaling.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    out.append(path)
    return out


def table(results: dict[str, Any]) -> str:
    env, upd, buf = results["env"], results["update"], results["buffer"]
    lines = [f"Machine: {results['machine']['description']}", "",
             "| measurement | value |", "|---|---|"]
    for k, v in env.items():
        lines.append(f"| env {k} | {v:,.0f} agent-steps/s |")
    mpe = env.get("mpe2-simple_spread")
    if mpe:
        lines.append(f"| flockrl 4096 worlds / MPE | {env.get('flockrl/num_envs=4096', 0) / mpe:,.0f}x |")
        lines.append(f"| flockrl 1 world / MPE | {env.get('flockrl/num_envs=1', 0) / mpe:.2f}x |")
    compiled = env.get("flockrl-compiled/num_envs=4096")
    if mpe and compiled:
        lines.append(f"| flockrl compiled 4096 worlds / MPE | {compiled / mpe:,.0f}x |")
    for k, v in env.items():
        if k.startswith("vmas-flocking") and "flockrl/num_envs=4096" in env:
            lines.append(f"| flockrl / VMAS flocking at 4096 worlds | {env['flockrl/num_envs=4096'] / v:.1f}x |")
            if compiled:
                lines.append(f"| flockrl compiled / VMAS flocking at 4096 worlds | {compiled / v:.1f}x |")
    sh = upd["shapes"]
    precisions = upd.get("precisions", ["fp32"])
    for prec in precisions:
        for algo in ("matd3", "maddpg"):
            key = algo if prec == "fp32" else f"{algo}_{prec}"
            lines.append(f"| {algo} {prec} update (N={sh['n_agents']}, B={sh['batch']}) | "
                         f"{upd[f'{key}_update_ms']:.1f} ms, {upd[f'{key}_update_gflops']:.0f} GFLOP/s = "
                         f"{100 * upd[f'{key}_peak_fraction']:.0f}% of FP32 peak |")
            if upd.get(f"{key}_train_env_steps_per_s"):
                lines.append(f"| {algo} {prec} training loop | {upd[f'{key}_train_env_steps_per_s']:,.0f} "
                             f"env steps/s, paper run {upd[f'{key}_projected_paper_run_min']:.0f} min |")
    routes = upd.get("peak_gflops_by_route", {})
    by_route = (" (" + ", ".join(f"{r} {g:.0f}" for r, g in routes.items()) + "; the best counts)"
                if len(routes) > 1 else "")
    lines.append(f"| peak FP32 matmul | {upd['peak_gflops']:.0f} GFLOP/s{by_route} |")
    if "peak_bf16_gflops" in upd:
        lines.append(f"| peak BF16 matmul | {upd['peak_bf16_gflops']:.0f} GFLOP/s |")
    for algo, label in (("matd3", "MATD3"), ("maddpg", "MADDPG")):
        ag = upd.get(f"agilerl_{algo}_learn_ms")
        if ag is None and algo == "maddpg" and f"agilerl_{algo}_learn_ms" not in upd:
            continue  # results from before the MADDPG comparison existed
        lines.append(f"| AgileRL {label}.learn | "
                     f"{'n/a (' + str(upd.get('agilerl_note')) + ')' if ag is None else f'{ag:.1f} ms'} |")
        mflop = upd.get(f"agilerl_{algo}_learn_mflop")
        if ag and mflop:  # AgileRL's networks are its own: the work differs from flockrl's
            ours = upd.get(f"{algo}_update_mflop")
            lines.append(f"| AgileRL {label}.learn products | {mflop / 1e3:.3f} GFLOP per call, "
                         f"{mflop / ag:.1f} GFLOP/s"
                         + (f" (flockrl's update: {ours / 1e3:.3f} GFLOP)" if ours else "") + " |")
        if ag:
            for prec in precisions:
                key = algo if prec == "fp32" else f"{algo}_{prec}"
                tail = ("" if algo == "matd3" else f"_{algo}") + ("" if prec == "fp32" else f"_{prec}")
                # the median of per-round ratios (timed in turn); older results: ratio of medians
                ratio = upd.get(f"speedup_vs_agilerl{tail}") or ag / upd[f"{key}_update_ms"]
                lines.append(f"| flockrl {label} {prec} / AgileRL speed-up | {ratio:.2f}x |")
                sampled = upd.get(f"speedup_vs_agilerl_with_sampling{tail}")
                if sampled:
                    lines.append(f"| flockrl {label} {prec} with PER sampling and priority updates "
                                 f"/ AgileRL speed-up | {sampled:.2f}x |")
    for mode in ("prioritized", "uniform"):
        m = buf.get(mode) or {}
        if "steps_per_s_median" in m:
            lines.append(f"| buffer sample({buf['batch']}) + update_priorities, {mode}, capacity "
                         f"{buf['capacity']:,} | {m['steps_per_s_median']:,.0f} /s |")
    sc = results["scaling"]
    lines.append(f"| update time growth with N (per-agent / shared) | N^{sc['update_ms_vs_n_exponent']:.2f} / "
                 f"N^{sc['update_ms_vs_n_shared_exponent']:.2f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="one small repeat of everything (smoke test)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(HERE / "results"))
    args = p.parse_args()

    # In a process of its own: machine_info() multiplies matrices (flockrl.nets probes oneDNN), and
    # under OMP_WAIT_POLICY=ACTIVE the OpenMP threads that leaves behind in this process would
    # spin for the whole suite, taking a core from every benchmark (measured: a third of the speed).
    dev = args.device
    info = json.loads(subprocess.run([sys.executable, "-m", "flockrl.machine", "--device", dev],
                                     capture_output=True, text=True, check=True).stdout)
    desc = (f"{platform.machine()} {info['cpu']} ({info['cpu_capability']}), "
            f"{info['cpu_count']} cores, torch {info['torch']}, {dev}")
    if "gpu" in info:
        desc += f" ({info['gpu']})"
    results: dict[str, Any] = {"machine": {"node": platform.node(), "device": dev, "description": desc,
                                           "info": info},
                               "date": dt.date.today().isoformat()}
    q = args.quick
    env_args = ["--num-envs", "1", "16", "256", "4096", "--device", dev]
    if q:
        env_args = ["--num-envs", "1", "16", "--steps", "20", "--repeats", "1", "--no-peers", "--device", dev]
    else:
        env_args += ["--repeats", "5", "--compile"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"{platform.node() or 'machine'}-{dev.replace(':', '')}-{results['date']}"

    def save() -> None:  # after every stage, so a late failure keeps what was measured
        stem.with_suffix(".json").write_text(json.dumps(results, indent=2))

    results["env"] = run_json("env_throughput.py", *env_args)
    save()
    upd_args = ["--device", dev] + (["--repeats", "1", "--calls", "2", "--no-buffer", "--no-agilerl",
                                     "--train-transitions", "0", "--batch", "128"] if q else ["--repeats", "5"])
    results["update"] = run_json("update_throughput.py", *upd_args)
    save()
    buf_args = ["--device", dev] + (["--capacity", "20000", "--steps", "5", "--repeats", "1", "--warmup", "1"]
                                    if q else ["--repeats", "5"])
    results["buffer"] = run_json("buffer_throughput.py", *buf_args)
    save()
    results["scaling"] = scaling(args)
    save()
    pngs = plots(results, stem)
    print(table(results))
    print(f"\nwrote {stem.with_suffix('.json')} and {', '.join(str(x) for x in pngs)}")


if __name__ == "__main__":
    main()
