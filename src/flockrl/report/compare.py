"""``flockrl compare``: the groups of some run folders side by side over their seeds, read from
the evaluations the runs already have (``eval.json``, or ``eval_best.json`` for the best
validated policy). Nothing is evaluated or drawn, so it answers in a second where ``flockrl
report`` takes minutes."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flockrl.report.groups import config_fields, fields_label, group_runs, load_config, pairs_by
from flockrl.report.runs import counts_differ, run_critic_bias
from flockrl.report.stats import (
    BIAS_KEY,
    improvement_explained,
    improvement_table,
    matched_seeds,
    paired_explained,
    paired_table,
    per_seed_table,
    seed_table,
    seeded_pairs,
)
from flockrl.runlog import evaluated_since

DEFAULT_KEYS = ("success_rate", "in_formation_rate", "collisions_per_1000",
                "obstacle_hits_per_1000", "return")
"""The metrics compared unless others are named: the paper's and the success rate."""



BEST_FIELDS = ("best_metric", "val_every", "val_episodes", "val_seed")
"""The config fields that decide which validation a run keeps as best.pt: not what a run
trains, so grouping ignores them, but --best compares what they chose."""


SeedRuns = dict[str, dict[Any, list[tuple[Path, dict[str, Any]]]]]
"""label -> training seed -> the (run folder, evaluation) of each of the group's runs of that seed."""


def compare_runs(runs: Sequence[Path | str], keys: Sequence[str] | None = None,
                 best: bool = False, by: Sequence[str] = ("algo",), paired: bool = False) -> str:
    """Markdown, a row per group and a column per metric: each group's evaluation means over
    its seeds with their 95% t-interval (:func:`~flockrl.report.stats.seed_table`) and, for
    each field of ``by``, a row per pair of groups that differ only in that field and have two
    or more evaluated seeds each: the probability of improvement with its interval and p-value
    (:func:`~flockrl.report.stats.improvement_table`). Named at the end: runs without the
    evaluation file, and runs whose file is older than the checkpoint it evaluates (both left
    out of the tables), and evaluations made on other episodes than the first run's (another
    count or seed: kept in the tables, but not comparable with the others).

    Args:
        runs: run folders (:func:`flockrl.report.group_runs` groups them).
        keys: metrics of ``flockrl.evaluate.EVAL_KEYS``, or :data:`BIAS_KEY` (from bias.csv);
            of :data:`flockrl.pettingzoo_eval.PZ_EVAL_KEYS` (or :data:`BIAS_KEY`) for runs on a
            PettingZoo env.
            Default: :data:`DEFAULT_KEYS`, or those when every run is on a PettingZoo env.
        best: compare the best validated policies (``eval_best.json``), not the final ones.
        by: config fields (:func:`~flockrl.report.groups.config_field`: ``"algo"``, ``"per"``,
            ``"env.penalty_value"``...) to pair groups by, one table each: the algorithm by
            default, an ablated ingredient for an ablation; fields joined by ``+``
            (``"share_params+num_units"``) pair groups that differ in those together.
        paired: also, for the same pairs, the mean difference over the training seeds both
            groups ran, with its t-interval and sign-flip p-value
            (:func:`~flockrl.report.stats.paired_table`).

    Raises:
        ValueError: an unknown metric (naming the known ones), an unknown or ignored field of
            ``by``, or an evaluation file that is not a flockrl evaluation.
        FileNotFoundError: a folder without config.yaml.
    """
    from flockrl.evaluate import EVAL_KEYS
    from flockrl.pettingzoo_eval import PZ_EVAL_KEYS
    from flockrl.run_config import names_pettingzoo_env

    groups = group_runs(runs)
    configs = {run: load_config(run) for paths in groups.values() for run in paths}
    on_pettingzoo = {run for run, c in configs.items()
                     if names_pettingzoo_env(str(c["train"].get("env", "flocking")))}
    if keys is None:
        keys = PZ_EVAL_KEYS if configs and len(on_pettingzoo) == len(configs) else DEFAULT_KEYS
    known = list(dict.fromkeys([*EVAL_KEYS, *PZ_EVAL_KEYS, BIAS_KEY]))
    unknown = [k for k in keys if k not in known]
    if unknown or not keys:
        raise ValueError(f"unknown metric(s) {unknown}; choose from {known}")
    if best and BIAS_KEY in keys:
        raise ValueError(f"{BIAS_KEY} is measured on the critics during training, so it belongs "
                         "to the final policy, not to best.pt: compare it without --best")
    fields = [config_fields(f) for f in by]
    name = "eval_best.json" if best else "eval.json"
    seed_runs: SeedRuns = {}
    missing: list[Path] = []
    stale: list[Path] = []
    episodes: dict[Path, tuple[Any, Any]] = {}
    for label, paths in groups.items():
        for run in paths:
            path = run / name
            if not path.is_file():
                missing.append(run)
                continue
            if not evaluated_since(run, path, best):  # trained (or validated) further since
                stale.append(run)
                continue
            lacking = [k for k in keys if k not in (*PZ_EVAL_KEYS, BIAS_KEY)]
            if run in on_pettingzoo and lacking:
                raise ValueError(f"{path}: a PettingZoo env's run is evaluated on "
                                 f"{list(PZ_EVAL_KEYS)} (and {BIAS_KEY} from bias.csv) only, not "
                                 f"{lacking} (--metrics return)")
            try:
                res = json.loads(path.read_text())
                for k in keys:
                    if k != BIAS_KEY:
                        float(res[k]["mean"])
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{path} is not a flockrl evaluation with {list(keys)} "
                                 f"({type(exc).__name__}: {exc})") from None
            counts = counts_differ(res, configs[run].get("env"))
            if counts:
                raise ValueError(f"{path} ran with {', '.join(counts)} (the run's config.yaml), so "
                                 f"it is not the run's own evaluation; `flockrl evaluate {run}` "
                                 "makes that one")
            if BIAS_KEY in keys:
                bias = run_critic_bias(run)
                if bias is None or math.isnan(bias):
                    raise ValueError(f"{run / 'bias.csv'} holds no bias measurement, which "
                                     f"{BIAS_KEY} needs (they are made every --bias-every episodes)")
                res = {**res, BIAS_KEY: {"mean": bias}}
            seed = int(configs[run]["train"].get("seed", 0))
            seed_runs.setdefault(label, {}).setdefault(seed, []).append((run, res))
            episodes[run] = (res.get("episodes"), res.get("seed"))

    evals = seed_results(seed_runs)
    lines: list[str] = []
    if evals:
        lines += [(f"Held-out evaluation ({name}) of {sum(map(len, evals.values()))} runs in "
                  f"{len(evals)} groups: the mean over each group's training seeds of the runs' "
                  "means [95% Student-t interval over seeds, cut to the metric's range]."), "",
                  seed_table(evals, keys, transpose=True), ""]
        field_pairs = [(f, pairs_by(groups, f)) for f in fields]
        lines += improvement_lines(field_pairs, evals, keys, transpose=True)
        if paired:
            lines += seed_paired_lines(field_pairs, seed_runs, keys)
    else:
        lines += [f"No run has {name}.", ""]
    first = next(iter(episodes.values()), None)
    other = [run for run, e in episodes.items() if e != first]
    if other and first is not None:
        lines.append(f"Evaluated on other episodes than the first run's ({first[0]} episodes "
                     f"from seed {first[1]}), so not comparable: "
                     + ", ".join(f"`{r}` ({episodes[r][0]} from {episodes[r][1]})" for r in other))
    again = " --checkpoint best" if best else ""
    if missing:
        lines.append(f"Not evaluated (no {name}): " + ", ".join(f"`{r}`" for r in missing)
                     + f"; `flockrl evaluate RUN{again}` makes it.")
    if best:  # grouping ignores how best.pt was chosen: say where a group's runs chose otherwise
        for label, paths in groups.items():
            picks = {tuple(configs[run]["train"].get(f) for f in BEST_FIELDS) for run in paths}
            if len(picks) > 1:
                lines.append(f"{label}: its runs chose best.pt differently ("
                             + "; ".join(", ".join(f"{f}={v}" for f, v in zip(BEST_FIELDS, p, strict=True))
                                         for p in sorted(picks, key=str)) + ")")
    if stale:
        lines.append(f"Left out, their {name} older than the checkpoint it evaluates (trained "
                     "further since): " + ", ".join(f"`{r}`" for r in stale)
                     + f"; `flockrl evaluate RUN{again}` brings it up to date.")
    return "\n".join(lines).rstrip() + "\n"


def seed_results(seed_runs: SeedRuns) -> dict[str, list[dict[str, Any]]]:
    """Each group's evaluations, every run's (a seed's runs in a row): ``seed_runs`` flat."""
    return {label: [res for runs in seeds.values() for _, res in runs]
            for label, seeds in seed_runs.items()}


def seed_paired_lines(field_pairs: Sequence[tuple[Any, Sequence[tuple[str, str]]]],
                      seed_runs: SeedRuns, keys: Sequence[str]) -> list[str]:
    """:func:`paired_lines` from each group's runs by training seed (label -> seed -> the
    ``(run folder, evaluation)`` of each run of that seed). A seed that a group ran twice (a
    copy, a rerun at newer code) has no one partner, so it leaves that group's pairing, and a
    line names its runs. Nothing where no pair's two groups are both in ``seed_runs``."""
    field_pairs = [(f, [(a, b) for a, b in pairs if a in seed_runs and b in seed_runs])
                   for f, pairs in field_pairs]
    compared = {label for _, pairs in field_pairs for pair in pairs for label in pair}
    if not compared:
        return []
    twice = {(label, s): [str(run) for run, _ in rs] for label, seeds in seed_runs.items()
             if label in compared for s, rs in seeds.items() if len(rs) > 1}
    by_seed = {label: {s: rs[0][1] for s, rs in seeds.items() if (label, s) not in twice}
               for label, seeds in seed_runs.items()}
    named = [f"Left out of the paired tables, {label}'s seed {s}: its runs "
             + ", ".join(f"`{r}`" for r in runs) + " share that training seed"
             for (label, s), runs in twice.items()]
    return [*paired_lines(field_pairs, by_seed, keys), *named, *([""] if named else [])]


def paired_lines(field_pairs: Sequence[tuple[Any, Sequence[tuple[str, str]]]],
                 by_seed: dict[str, dict[int, dict[str, Any]]], keys: Sequence[str]) -> list[str]:
    """Markdown lines: for each ``(field, pairs)``, the paired table
    (:func:`~flockrl.report.stats.paired_table`) of the pairs whose groups share two or more
    training seeds, each pair's differences seed by seed below it
    (:func:`~flockrl.report.stats.per_seed_table`), under the explanation once; a line where
    no pair shares two seeds."""
    tables = [(fields_label(field), compared) for field, pairs in field_pairs
              if (compared := matched_seeds(pairs, by_seed))]
    if not tables:
        return ["Paired by seed: no two groups compared above share two training seeds.", ""]
    lines = [paired_explained(), ""]
    for what, compared in tables:
        lines += ([f"Differing only in {what}, paired by seed:", ""] if len(tables) > 1 else [])
        lines += [paired_table(compared, by_seed, keys), ""]
        for a, b in compared:
            lines += [f"Seed by seed, {a} − {b}:", "", per_seed_table(a, b, by_seed, keys), ""]
    return lines


def improvement_lines(field_pairs: Sequence[tuple[Any, Sequence[tuple[str, str]]]],
                      evals: dict[str, list[dict[str, Any]]], keys: Sequence[str],
                      transpose: bool = False) -> list[str]:
    """Markdown lines: for each ``(field, pairs)`` (pairs of groups that differ only in that
    config field, or in those fields together, :func:`~flockrl.report.groups.pairs_by`), the
    seed-against-seed table of the
    pairs whose groups both have two or more evaluated seeds in ``evals``, the explanation once
    above them, and a line naming the field above each table where there are several; no
    lines where no pair has the seeds."""
    tables = []
    for field, pairs in field_pairs:
        if compared := seeded_pairs(pairs, evals):
            what = fields_label(field)
            tables.append((what, improvement_table(compared, evals, keys, transpose=transpose)))
    if len(tables) == 1:
        return [improvement_explained(tables[0][0]), "", tables[0][1], ""]
    lines = [improvement_explained("the field named above each table"), ""] if tables else []
    for what, table in tables:
        lines += [f"Differing only in {what}:", "", table, ""]
    return lines
