"""``make run``: train quick MATD3 and MADDPG, evaluate both and the baseline, write the report."""

from __future__ import annotations

from pathlib import Path

from flockrl.train import load_run_config, resolve_config, train


def main_job(out: Path, episodes: int | None = None, seed: int = 0) -> Path:
    """Runs (or resumes) ``out/matd3`` and ``out/maddpg`` with the quick preset, then the report.

    Returns the path of ``report.md``.
    """
    from flockrl.report import make_report

    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for algo in ("matd3", "maddpg"):
        run = out / algo
        over: dict[str, object] = {"algo": algo, "seed": seed}
        if episodes is not None:
            over["episodes"] = episodes
        if (run / "checkpoints" / "final.pt").exists():
            print(f"{run}: finished run found, kept")
        elif (run / "checkpoints" / "latest.pt").exists():
            print(f"{run}: resuming")
            cfg, env_cfg = load_run_config(run)
            train(cfg, env_cfg, run, resume=True)
        else:
            cfg, env_cfg = resolve_config("quick", over)
            print(f"{run}: training {algo} for {cfg.episodes} episodes")
            train(cfg, env_cfg, run)
        runs.append(run)
    report = make_report(runs, out / "report")
    print(f"report: {report}")
    return report
