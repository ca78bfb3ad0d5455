"""report.md: the runs table, the figures in their sections, the evaluation tables (per run,
over seeds, against the references), GIFs, notes and the configurations."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flockrl.report.compare import SeedRuns, improvement_lines, seed_paired_lines, seed_results
from flockrl.report.figures import _bias_figure, _loss_figure, _training_figures, _validation_figure
from flockrl.report.groups import (
    IGNORED_FIELDS,
    _env_heading,
    config_fields,
    group_runs,
    load_config,
    pairs_by,
)
from flockrl.report.plotting import BAND_EXPLAINED
from flockrl.report.runs import (
    Run,
    _colors,
    _env_class,
    _load_runs,
    _run_eval,
    critic_bias,
    pettingzoo_run,
)
from flockrl.report.stages import _stages_figure
from flockrl.report.stats import BIAS_KEY, seed_table
from flockrl.rollout import whole_episodes
from flockrl.runlog import atomic_write_bytes


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", name).strip("_")


def _gifs(runs: list[Run], envs: list[tuple[Any, Any]], out: Path, seed: int, notes: list[str]
          ) -> list[tuple[str, str]]:
    """One GIF per run and one of the baseline per ``(env class, FlockingConfig)`` of ``envs``."""
    from flockrl.evaluate import load_learner, make_policy
    from flockrl.render import record_episode

    gifs: list[tuple[str, str]] = []
    for r in runs:
        name = f"{_safe(r.label)}-s{r.seed}.gif"
        if pettingzoo_run(r):
            gifs += _pettingzoo_gif(r, out, name, seed, notes)
            continue
        if (env_class := _env_class(r)) is None:
            continue
        try:
            learner, env_cfg, _, _ = load_learner(r.path)
            m = record_episode(env_class(whole_episodes(env_cfg), num_envs=1), make_policy("learned", env_cfg, learner),
                               out / name, seed=seed)
        except (FileNotFoundError, ValueError) as exc:
            notes.append(f"no GIF for `{r.path}`: {exc}")
            continue
        gifs.append((name, (f"{r.name}: one deterministic evaluation episode (seed {seed}); "
                            f"return {m['return']:.1f}, {m['collisions']} collisions, "
                            f"{m['obstacle_hits']} obstacle hits, {m['agents_in_slot']}/"
                            f"{env_cfg.n_agents} agents in their slot at the end.")))
    for k, (env_class, env_cfg) in enumerate(envs):
        name = "baseline.gif" if len(envs) == 1 else f"baseline-{k + 1}.gif"
        m = record_episode(env_class(whole_episodes(env_cfg), num_envs=1),
                           make_policy("baseline", env_cfg), out / name, seed=seed)
        gifs.append((name, (f"Scripted potential-field baseline (N = {env_cfg.n_agents}, M = "
                            f"{env_cfg.n_obstacles}), same seed {seed}; "
                            f"return {m['return']:.1f}, {m['collisions']} collisions, "
                            f"{m['obstacle_hits']} obstacle hits.")))
    return gifs


# ---------------------------------------------------------------------------------- report
def _wall_time(run: Path) -> str:
    p = run / "wall_time.txt"
    try:
        s = float(p.read_text().strip())
    except (OSError, ValueError):
        return "-"
    return f"{s:.0f} s ({s / 60:.1f} min)" if s >= 60 else f"{s:.1f} s"


def _machines(run: Path) -> list[str]:
    """The machines and kernels a run was computed on, one label per distinct stretch, from its
    ``system.json`` (``flockrl.machine``; empty for runs from before it, or unreadable)."""
    from flockrl.machine import read_starts

    labels: list[str] = []
    for s in read_starts(run / "system.json"):
        where = s.get("gpu") or f"{s.get('cpu', '?')} ({s.get('cpu_capability', '?')})"
        kernels = ", ".join(f"{k} {v}" for k, v in sorted((s.get("kernels") or {}).items()))
        threads = s.get("torch_threads", "?")
        label = f"{where}, {threads} thread{'' if threads == 1 else 's'}, torch {s.get('torch', '?')}" + (
            f"; {kernels}" if kernels else "")
        if not labels or labels[-1] != label:
            labels.append(label)
    return labels


def _episodes_trained(r: Run) -> str:
    want = r.config["train"].get("episodes", "?")
    got = 0
    if r.metrics is not None and "episode" in r.metrics and len(r.metrics["episode"]):
        got = int(np.nanmax(r.metrics["episode"]))
    elif r.eval is not None and "episodes" in r.eval.get("trained", {}):
        got = int(r.eval["trained"]["episodes"])  # a folder kept without its metrics.csv
    return f"{got} / {want}"


def _pettingzoo_gif(r: Run, out: Path, name: str, seed: int, notes: list[str]) -> list[tuple[str, str]]:
    """A PettingZoo run's GIF, drawn by its env (none, and a note, where the env does not draw)."""
    from flockrl.pettingzoo_eval import render_pettingzoo_run

    try:
        m = render_pettingzoo_run(r.path, out / name, seed)
    except (FileNotFoundError, ValueError) as exc:
        notes.append(f"no GIF for `{r.path}`: {exc}")
        return []
    return [(name, (f"{r.name}: one deterministic evaluation episode (seed {seed}), drawn by the "
                   f"env; return {m['return']:.1f} over {m['length']} steps."))]


BIAS_ROW = (f" `{BIAS_KEY}`: the critics' Q - Monte Carlo return over the last quarter of the "
            "run's measurements (bias.csv).")


def _seeded_with_bias(runs: list[Run], keys: Sequence[str]) -> tuple[SeedRuns, list[str]]:
    """Each group's evaluations by training seed (``runs`` are evaluated), each with its
    run's critic bias (bias.csv, read once by ``_load_runs``) beside it; ``keys`` and
    :data:`BIAS_KEY` where every run measured it, else ``keys``."""
    by_seed: SeedRuns = {}
    biases = []
    for r in runs:
        bias = critic_bias(r.bias)
        biases.append(bias)
        res = {**r.eval, BIAS_KEY: {"mean": bias}}  # type: ignore[dict-item]
        by_seed.setdefault(r.label, {}).setdefault(r.seed, []).append((r.path, res))
    measured = all(b is not None and not math.isnan(b) for b in biases)
    return by_seed, [*keys, BIAS_KEY] if measured else list(keys)


def _seed_lines(field_pairs: Sequence[tuple[Any, Sequence[tuple[str, str]]]], by_seed: SeedRuns,
                keys: Sequence[str], paired: bool) -> list[str]:
    """Seed against seed (:func:`~flockrl.report.compare.improvement_lines`) and, with
    ``paired``, the runs paired by training seed
    (:func:`~flockrl.report.compare.seed_paired_lines`)."""
    lines = improvement_lines(field_pairs, seed_results(by_seed), keys)
    return lines + seed_paired_lines(field_pairs, by_seed, keys) if paired else lines


def _pettingzoo_sections(loaded: list[Run], field_pairs: list[Any], episodes: int, seed: int,
                         out: Path, paired: bool = False) -> list[str]:
    """The evaluation of the runs on PettingZoo envs, a section per env and env_kwargs: each
    run's return and episode length, uniformly random actions on the same episodes (written to
    ``out/eval_random_pettingzoo*.json``), and over seeds where a group has several."""
    from flockrl.evaluate import evaluate, format_table
    from flockrl.pettingzoo_eval import PZ_EVAL_KEYS

    envs: dict[tuple[str, str], list[Run]] = {}  # (env, its kwargs as JSON) -> runs
    for r in loaded:
        if pettingzoo_run(r) and r.eval is not None:
            train = r.config["train"]
            key = (str(train.get("env")), json.dumps(train.get("env_kwargs") or {}, sort_keys=True))
            envs.setdefault(key, []).append(r)
    md: list[str] = []
    for k, ((env, kwargs), runs) in enumerate(envs.items()):
        suffix = "" if len(envs) == 1 else f"_{k + 1}"
        cols: dict[str, Any] = {}
        for r in runs:
            cols[r.name if r.name not in cols else f"{r.name} ({r.path.name})"] = r.eval
        cols["random"] = evaluate(runs[0].path, policy="random", episodes=episodes, seed=seed,
                                  out=out / f"eval_random_pettingzoo{suffix}.json")
        md += [f"### PettingZoo env `{env}`, env_kwargs `{kwargs}`", "",
               ("The return (summed over an episode, averaged over agents) and the episode length, "
               f"on the episodes seeded {seed} to {seed + episodes - 1}; random: uniform actions "
               "on the env's Box (no scripted controller for another env)."), "",
               format_table(cols, PZ_EVAL_KEYS), ""]
        by_seed, keys = _seeded_with_bias(runs, PZ_EVAL_KEYS)
        seeded = seed_results(by_seed)
        if any(len(v) > 1 for v in seeded.values()):
            md += [("Over seeds: the mean over training seeds of each run's evaluation mean [95% "
                   "Student-t interval over seeds]." + (BIAS_ROW if BIAS_KEY in keys else "")), "",
                   seed_table(seeded, keys), ""]
        md += _seed_lines(field_pairs, by_seed, keys, paired)
    return md


def make_report(runs: Sequence[Path | str], out: Path | str, episodes: int = 1000, gifs: bool = True,
                eval_seed: int = 10_000, by: Sequence[str] = ("algo",), paired: bool = False) -> Path:
    """Figures, evaluation table and GIFs of ``runs`` in ``out``; returns ``out/report.md``.

    Args:
        runs: run folders of :func:`flockrl.train.train`.
        out: the report folder (created).
        episodes: evaluation episodes per policy; a run's eval.json is recomputed when it was
            made with another number of episodes or seed, or before the run's last checkpoint.
        gifs: also write one GIF per run and one of the scripted baseline.
        eval_seed: first evaluation seed (apart from training's hashed seeds and validation's
            ``val_seed``).
        by: config fields to compare groups by, seed against seed, where two groups differ
            only in one of them (:func:`~flockrl.report.groups.config_field`; the algorithm by
            default), or, for fields joined by ``+``, in those together.
        paired: also, for the same pairs, the runs paired by training seed: the mean
            difference over the seeds both groups ran, its t-interval and sign-flip p-value
            (:func:`~flockrl.report.stats.paired_table`), as ``flockrl compare --paired``.

    Raises:
        FileNotFoundError naming the folder when a run has no config.yaml; ValueError naming
        an unknown field of ``by``, an unreadable config.yaml, or an ``out`` that is a file.
    """
    from flockrl.evaluate import EVAL_KEYS, evaluate, format_table
    from flockrl.run_config import load_run_config

    if not runs:
        raise ValueError("make_report needs at least one run folder")
    fields = [config_fields(f) for f in by]
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} is a file: the report is a folder (report.md and its figures)")
    out.mkdir(parents=True, exist_ok=True)
    groups = group_runs(runs)
    labels = list(groups)
    field_pairs = [(f, pairs_by(groups, f)) for f in fields]
    loaded = _load_runs(groups)
    algos = {r.label: r.algo for r in loaded}
    colors = _colors(labels, algos)
    notes: list[str] = []

    # ---- evaluation: every run, and the references once per distinct env config
    for r in loaded:
        _run_eval(r, episodes, eval_seed)
        if r.eval_note:
            notes.append(f"`{r.path}`: {r.eval_note}")
    envs: list[tuple[Any, Any]] = []  # distinct (env class, FlockingConfig) of the runs
    run_env: dict[int, int] = {}
    for i, r in enumerate(loaded):
        if (env_class := _env_class(r)) is None:
            continue
        key = (env_class, load_run_config(r.path)[1])
        if key not in envs:
            envs.append(key)
        run_env[i] = envs.index(key)
    env_cfgs = [cfg for _, cfg in envs]
    refs: list[dict[str, dict[str, Any]]] = []
    for k, (env_class, cfg) in enumerate(envs):
        suffix = "" if len(envs) == 1 else f"_{k + 1}"
        refs.append({p: evaluate(None, policy=p, env_cfg=cfg, env_class=env_class, episodes=episodes,
                                 seed=eval_seed, out=out / f"eval_{p}{suffix}.json")
                     for p in ("baseline", "random")})
    baseline_ref = refs[0]["baseline"] if len(refs) == 1 else None

    # ---- figures
    figures = _training_figures(loaded, labels, colors, out, baseline_ref, notes)
    bias_summary: list[str] = []
    figures.append(_bias_figure(loaded, labels, colors, out, bias_summary))
    figures.append(_loss_figure(loaded, labels, colors, out))
    if (val_fig := _validation_figure(loaded, labels, colors, out)) is not None:
        figures.append(val_fig)
    baseline_of: dict[str, dict[str, Any]] = {}  # a group's env is its first run's
    for i, e in run_env.items():
        baseline_of.setdefault(loaded[i].label, refs[e]["baseline"])
    # a curriculum's stages on the flocking env (a PettingZoo run's evaluation holds its return only)
    stages = _stages_figure([r for r in loaded if not pettingzoo_run(r)], labels, colors, out,
                            baseline_of)
    gif_list = _gifs(loaded, envs, out, eval_seed, notes) if gifs else []

    # ---- report.md
    from flockrl.algos import algo_label

    titled = list(dict.fromkeys(algo_label(r.algo) for r in loaded))  # as the groups name them
    md: list[str] = [f"# flockrl report: {' vs '.join(titled)}", ""]
    header = "| group | algo | seed | path | episodes trained / configured | wall time | machine |"
    md += ["## Runs", "", header, "|---|---|---|---|---|---|---|"]
    machines = {r.path: _machines(r.path) for r in loaded}
    for r in loaded:
        md.append(f"| {r.label} | {r.algo} | {r.seed} | `{r.path}` | {_episodes_trained(r)} | "
                  f"{_wall_time(r.path)} | {' then '.join(machines[r.path]) or '-'} |")
    md.append("")
    if len({m for ms in machines.values() for m in ms}) > 1:
        md.append("These runs were computed on more than one machine or choice of kernels "
                  "(`system.json` in each run folder). Float rounding differs between them, so the "
                  "same seed does not give the same bits across them; compare them as seeds.")
        md.append("")
    if len(labels) > 1 or any(len(v) > 1 for v in groups.values()):
        ignored = ", ".join(k for s, k in sorted(IGNORED_FIELDS) if k != "seed")
        md.append("Runs with equal config.yaml except for `train.seed` (and the bookkeeping fields "
                  f"{ignored}) form one group, a field missing from an older config.yaml counting "
                  "as the value that run trained with; the figures show one line per group.")
        md.append("")

    md += ["## Training curves", "", BAND_EXPLAINED, ""]
    sections = {"overestimation.png": "## Overestimation bias", "losses.png": "## Critic training",
                "validation.png": "## Validation during training"}
    for f in figures:
        if f.file in sections:
            md += [sections[f.file], ""]
            if f.file == "overestimation.png" and bias_summary and f.note is None:
                md += [f"- {s}" for s in bias_summary] + [""]
        if f.note is None:
            md += [f"![{f.file[:-4]}]({f.file})", "", f"*{f.caption}*", ""]
        else:
            md += [f"*{f.file}: {f.note}.* {f.caption}", ""]

    md += ["## Evaluation", ""]
    if stages is not None:
        md += ["### Along the curriculum", "", f"![{stages.file[:-4]}]({stages.file})", "",
               f"*{stages.caption}*", ""]
    md.append(f"Every policy is run for {episodes} episodes on the same held-out seeds (from "
              f"{eval_seed}); learned policies act without exploration noise. Cells: mean over "
              "evaluation episodes [95% percentile-bootstrap confidence interval over evaluation "
              "episodes]." + (" Columns: each run (group label and training seed), the scripted "
                              "potential-field baseline, and uniformly random actions. Rates are "
                              "per 1000 episodes; rewards are summed over an episode and averaged "
                              "over agents; success = every agent in its slot at the end with no "
                              "collision and no obstacle hit." if env_cfgs else ""))
    md.append("")
    across: SeedRuns = {}  # every env's evaluations, by group and seed
    env_of: dict[str, int] = {}
    for k, cfg in enumerate(env_cfgs):
        cols: dict[str, Any] = {}
        for i, e in run_env.items():
            if e == k and loaded[i].eval is not None:
                name = loaded[i].name
                cols[name if name not in cols else f"{name} ({loaded[i].path.name})"] = loaded[i].eval
        cols.update(refs[k])
        if len(env_cfgs) > 1:
            named = len({c for c, _ in envs}) > 1  # runs on more than one env class
            md += [f"### {_env_heading(cfg, env_cfgs)}"
                   + (f", env {envs[k][0].__module__}:{envs[k][0].__name__}" if named else ""), ""]
        md += [format_table(cols), ""]  # type: ignore[arg-type]
        by_seed, keys = _seeded_with_bias(
            [loaded[i] for i, e in run_env.items() if e == k and loaded[i].eval is not None], EVAL_KEYS)
        seeded = seed_results(by_seed)
        if any(len(v) > 1 for v in seeded.values()):
            md += [("Over seeds: the mean over training seeds of each run's evaluation mean [95% "
                    "Student-t interval of that mean over seeds, cut to the metric's range]. With "
                    "few seeds the interval is wide by construction (t = 12.7 for 2 seeds, 4.30 "
                    "for 3)." + (BIAS_ROW if BIAS_KEY in keys else "")), "",
                   seed_table(seeded, keys), ""]
        md += _seed_lines(field_pairs, by_seed, keys, paired)
        across.update(by_seed)
        env_of.update(dict.fromkeys(by_seed, k))
    # pairs whose two groups ran in different envs (--by an env field): compared here, as
    # each env's section above only holds its own groups
    apart = [(f, [(a, b) for a, b in pairs if a in env_of and b in env_of and env_of[a] != env_of[b]])
             for f, pairs in field_pairs]
    if any(pairs for _, pairs in apart) and (
            lines := _seed_lines(apart, across, list(EVAL_KEYS), paired)):
        md += ["### Across environments", "", *lines]
    md += _pettingzoo_sections(loaded, field_pairs, episodes, eval_seed, out, paired)
    if not env_cfgs and not any(pettingzoo_run(r) for r in loaded):
        md += ["*No flocking-env run: nothing evaluated.*", ""]

    if gif_list:
        md += ["## Episodes", ""]
        for name, cap in gif_list:
            md += [f"![{name[:-4]}]({name})", "", f"*{cap}*", ""]

    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]

    md += ["## Configuration", ""]
    for k, cfg in enumerate(env_cfgs):
        title = "Environment" if len(env_cfgs) == 1 else f"Environment {k + 1}"
        md += [f"{title} (also of the baseline and random evaluations):", "", "```yaml",
               yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False).rstrip(), "```", ""]
    for lab, paths in groups.items():
        train_cfg = {k: v for k, v in load_config(paths[0])["train"].items()
                     if ("train", k) not in IGNORED_FIELDS}
        md += [(f"Training config of {lab} (seeds: "
                f"{', '.join(str(load_config(p)['train'].get('seed')) for p in paths)}):"), "",
               "```yaml", yaml.safe_dump(train_cfg, sort_keys=False).rstrip(), "```", ""]

    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(md).encode())
    return path
