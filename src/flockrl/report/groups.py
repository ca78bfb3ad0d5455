"""Which runs are one experiment: config.yaml read with the package defaults and the lineage of
curriculum stages, grouped by everything but the seed and bookkeeping, and labelled."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flockrl.algos import algo_label
from flockrl.runlog import read_yaml

# fields of config.yaml that do not make two runs different experiments: the seed, where the
# run computed, and what it wrote besides its learning (progress, logs, checkpoints)
IGNORED_FIELDS = {("train", "seed"), ("train", "device"), ("train", "progress"),
                  ("train", "tensorboard"), ("train", "log_updates_every"),
                  ("train", "checkpoint_every"), ("train", "keep_checkpoints"),
                  ("train", "checkpoint_buffer"), ("train", "val_every"),
                  ("train", "val_episodes"), ("train", "val_seed"), ("train", "best_metric")}

FOLDER_KEY = "_folder"
"""The key under which :func:`load_config` keeps the run folder it read (outside the ``train``
and ``env`` sections, so no group key or label sees it)."""


def load_config(run: Path) -> dict[str, Any]:
    """``run``'s config.yaml with the defaults filled in (:func:`_with_defaults`), and the
    folder itself under :data:`FOLDER_KEY`."""
    path = Path(run) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"run folder {run} has no config.yaml (is it a flockrl run folder?)")
    data = read_yaml(path, "config")
    if not isinstance(data.get("train"), dict):
        raise ValueError(f"{path}: expected a mapping with 'train' (and 'env')")
    data.setdefault("env", {})
    return {**_with_defaults(data), FOLDER_KEY: str(run)}


def _with_defaults(cfg: dict[str, Any]) -> dict[str, Any]:
    """``cfg`` with the fields its config.yaml lacks filled in as the run trained with them: a
    field added after the run was saved has the package default (or, for the few fields whose
    default has changed since, ``flockrl.train.LEGACY_DEFAULTS``), as ``load_run_config`` reads
    it. Runs saved before and after a field was added then group together."""
    from flockrl.config import FlockingConfig
    from flockrl.run_config import LEGACY_DEFAULTS, TrainConfig

    train_defaults = {**dataclasses.asdict(TrainConfig()), **LEGACY_DEFAULTS}
    env_defaults = dataclasses.asdict(FlockingConfig())
    train = {**train_defaults, **_as_floats(cfg["train"], train_defaults)}
    env = {**env_defaults, **_as_floats(cfg.get("env") or {}, env_defaults)}
    return {**cfg, "train": train, "env": env}


def _as_floats(given: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """``given`` with ints written for float fields as floats (YAML reads ``gamma: 1`` as an
    int, which the run trained as 1.0): otherwise ``1`` and ``1.0`` would make two groups."""
    return {k: float(v) if isinstance(defaults.get(k), float) and isinstance(v, int)
            and not isinstance(v, bool) else v for k, v in given.items()}


def _flatten(cfg: dict[str, Any]) -> dict[tuple[str, str], Any]:
    out = {}
    for section in ("train", "env"):
        for k, v in (cfg.get(section) or {}).items():
            out[(section, k)] = v
    return out


def _defaults() -> dict[tuple[str, str], str]:
    """The package defaults of every config field, flattened like :func:`_flatten` and as JSON."""
    from flockrl.config import FlockingConfig
    from flockrl.run_config import TrainConfig

    cfg = {"train": dataclasses.asdict(TrainConfig()), "env": dataclasses.asdict(FlockingConfig())}
    return {f: json.dumps(v, default=str) for f, v in _flatten(cfg).items()}


def _reference_value(values: list[str], default: str | None) -> str | None:
    """The value a group is *not* labelled with (JSON strings): the strictly most common one;
    on a tie, the package default if it is among the tied; otherwise None (every group shows
    the field: a grid's values are equally common, and none is the plain algorithm)."""
    counts = {v: values.count(v) for v in values}
    top = max(counts.values())
    tied = [v for v, c in counts.items() if c == top]
    if len(tied) == 1:
        return tied[0]
    return default if default in tied else None


def _source_run(init_from: str, folder: str | None = None) -> Path | None:
    """The run folder that a ``TrainConfig.init_from`` value names (a run folder or one of its
    checkpoints; relative paths as typed, i.e. from the working directory), if it has a
    config.yaml.

    Where that path is gone (a sweep's trials copied or moved elsewhere, e.g. into
    ``docs/results/``), the folder of the same name beside ``folder``, the run that started
    from it, is taken instead, if it has a config.yaml: sweeps keep a curriculum's trials side
    by side."""
    path = Path(init_from)
    if path.suffix == ".pt" and path.parent.name == "checkpoints":
        path = path.parent.parent
    if (path / "config.yaml").is_file():
        return path
    if folder is not None and path.name:
        beside = Path(folder).parent / path.name
        if beside.resolve() != Path(folder).resolve() and (beside / "config.yaml").is_file():
            return beside
    return None


def source_checkpoint(init_from: str) -> str | None:
    """The checkpoint of its source run that a ``TrainConfig.init_from`` value names, when it is
    not the run's final one: ``"best"``, ``"ep0050000"``, ``"latest"``; None for a run folder
    (whose final.pt a warm start loads) or its ``final.pt``. Runs started from different
    checkpoints of one source are different experiments."""
    path = Path(init_from)
    if path.suffix == ".pt" and path.stem != "final":
        return path.stem
    return None


def _source_config(cfg: dict[str, Any], depth: int) -> dict[str, Any] | None:
    """The config of the run whose learner ``cfg``'s run started from (``train.init_from``),
    or None when it has none, the source cannot be read (:func:`_source_run`), or ``depth``
    links were followed already (32: a guard against a cycle of links)."""
    source = str(cfg["train"].get("init_from") or "")
    src = _source_run(source, cfg.get(FOLDER_KEY)) if source and depth < 32 else None
    return None if src is None else load_config(src)


def _with_lineage(cfg: dict[str, Any], depth: int = 0,
                  without: Sequence[tuple[str, str]] = ()) -> dict[str, Any]:
    """``cfg`` with ``train.init_from`` replaced by ``{"stage": n, "from": <the source's group
    key>}`` (and ``"checkpoint"``: :func:`source_checkpoint`, where it is not the final one)
    when the source run can be read: the stages of a curriculum then group across seeds
    (their init_from paths differ per seed) and apart from each other (their configs may be
    equal). An unreadable source keeps the path. With ``without`` (``(section, field)`` pairs),
    those fields are left out (None) at every stage, the run's own and its sources'
    (:func:`pairs_by`)."""
    for section, name in without:
        cfg = {**cfg, section: {**cfg[section], name: None}}
    source = _source_config(cfg, depth)
    if source is None:
        return cfg
    parent = _with_lineage(source, depth + 1, without)
    link: dict[str, Any] = {"stage": _stage_of(parent) + 1, "from": _group_key(parent)}
    if (checkpoint := source_checkpoint(str(cfg["train"]["init_from"]))) is not None:
        link["checkpoint"] = checkpoint
    return {**cfg, "train": {**cfg["train"], "init_from": link}}


def _stage_of(cfg: dict[str, Any]) -> int:
    """The curriculum stage of a config returned by :func:`_with_lineage`: 1 for a run trained
    from scratch (or from a source that cannot be read), n for one started from stage n - 1."""
    init = cfg["train"].get("init_from")
    return init["stage"] if isinstance(init, dict) else 1


def config_field(name: str) -> tuple[str, str]:
    """``(section, field)`` of a config.yaml field named ``name``: ``"algo"``, ``"per"``,
    ``"penalty_value"``, or with its section, ``"train.per"``, ``"env.n_agents"``. Fields that do
    not make two runs different experiments (:data:`IGNORED_FIELDS`: the seed, logging...) and
    ``init_from`` (the stages themselves) are refused.

    Raises:
        ValueError naming the problem and the fields there are.
    """
    fields = set(_defaults())
    section, _, field = name.rpartition(".")
    found = [(s, f) for s, f in sorted(fields) if f == field and section in ("", s)]
    if not found:
        known = ", ".join(sorted({f for _, f in fields}))
        raise ValueError(f"no config field {name!r}; the fields are {known}")
    if len(found) > 1:
        raise ValueError(f"{name!r} is in more than one section: name one of "
                         + ", ".join(f"{s}.{f}" for s, f in found))
    if found[0] in IGNORED_FIELDS or found[0] == ("train", "init_from"):
        raise ValueError(f"{name!r} does not make two runs different experiments here "
                         "(it is ignored when runs are grouped); compare by another field")
    return found[0]


def config_fields(name: str) -> tuple[tuple[str, str], ...]:
    """The fields of one ``--by`` entry: a field (:func:`config_field`), or several joined by
    ``+`` (``"share_params+own_first+num_units"``) for groups that differ in those together.

    Raises:
        ValueError naming the entry: an empty name around a ``+``, a field named twice, or
        what :func:`config_field` refuses.
    """
    parts = [part.strip() for part in name.split("+")]
    if not all(parts):
        raise ValueError(f"{name!r}: a field name is missing around '+' (e.g. share_params+num_units)")
    fields = tuple(config_field(part) for part in parts)
    if len(set(fields)) < len(fields):
        raise ValueError(f"{name!r} names a field twice")
    return fields


def field_set(field: tuple[str, str] | tuple[tuple[str, str], ...]) -> tuple[tuple[str, str], ...]:
    """``field`` as a tuple of ``(section, field)`` pairs: one pair, or the pairs as they are."""
    if len(field) == 2 and all(isinstance(part, str) for part in field):
        return (field,)  # type: ignore[return-value]
    return tuple(field)  # type: ignore[arg-type]


def fields_label(field: tuple[str, str] | tuple[tuple[str, str], ...]) -> str:
    """How the tables name what their groups differ in: "the algorithm", "`per`", "`share_params`
    and `num_units` together"."""
    fields = field_set(field)
    if fields == (("train", "algo"),):
        return "the algorithm"
    names = [f"`{f[1]}`" for f in fields]
    if len(names) == 1:
        return names[0]
    return ", ".join(names[:-1]) + f" and {names[-1]} together"


def pairs_by(groups: dict[str, list[Path]],
             field: tuple[str, str] | tuple[tuple[str, str], ...] = ("train", "algo"),
             ) -> list[tuple[str, str]]:
    """The pairs of groups of :func:`group_runs` that are one experiment run with two values of
    one config field (or of several together, :func:`config_fields`): their configs agree in
    everything but ``field``, which may differ at any curriculum stage behind them too (MATD3
    and MADDPG at the same stage of the same curriculum, say, or two curricula whose first
    stage's penalty differs, stage by stage). Each pair once, ordered by curriculum stage and
    then by the groups' order. The first of a pair is the group that has the package default
    of ``field`` (of every field named) at every stage (MATD3 against MADDPG, the full MATD3
    against one without PER, own networks against shared ones of another width) where only
    one of the two has it, else the group that comes first.

    Raises:
        FileNotFoundError naming the folder when a run has no config.yaml.
    """
    fields = field_set(field)
    configs = {label: load_config(paths[0]) for label, paths in groups.items()}
    lineage = {label: _with_lineage(cfg, without=fields) for label, cfg in configs.items()}
    keys = {label: _group_key(cfg) for label, cfg in lineage.items()}
    defaults = _defaults()
    plain = {label: all(json.dumps(flat.get(f), default=str) == defaults[f]
                        for flat in _lineage_flats(cfg) for f in fields)
             for label, cfg in configs.items()}
    labels = list(groups)
    pairs = [(b, a) if plain[b] and not plain[a] else (a, b)
             for i, a in enumerate(labels) for b in labels[i + 1:] if keys[a] == keys[b]]
    return sorted(pairs, key=lambda pair: _stage_of(lineage[pair[0]]))  # stable: stage order


def algorithm_pairs(groups: dict[str, list[Path]]) -> list[tuple[str, str]]:
    """:func:`pairs_by` the algorithm (``train.algo``): the pairs the report compares."""
    return pairs_by(groups, ("train", "algo"))


def _group_key(cfg: dict[str, Any]) -> str:
    flat = {f"{s}.{k}": v for (s, k), v in _flatten(cfg).items() if (s, k) not in IGNORED_FIELDS}
    return json.dumps(flat, sort_keys=True, default=str)


def _short(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _field_label(name: str, value: Any) -> str:
    """``name=value`` in a group label; ``init_from`` reads "stage N" (:func:`_with_lineage`),
    and "stage 1" where it is empty."""
    if isinstance(value, dict) and "stage" in value:
        return f"stage {value['stage']}"
    if name.endswith("init_from") and not value:
        return "stage 1"
    return f"{name}={_short(value)}"


def _env_heading(cfg: Any, all_cfgs: Sequence[Any]) -> str:
    """"N = 5 agents, M = 10 obstacles", plus every other FlockingConfig field in which the
    report's env configs differ (e.g. "penalty_value = 1" for a curriculum's soft stage)."""
    rows = [dataclasses.asdict(c) for c in all_cfgs]
    mine = dataclasses.asdict(cfg)
    other = [f"{f} = {_short(mine[f])}" for f in mine
             if f not in ("n_agents", "n_obstacles") and len({json.dumps(r[f]) for r in rows}) > 1]
    return ", ".join([f"N = {cfg.n_agents} agents, M = {cfg.n_obstacles} obstacles", *other])


def group_runs(run_dirs: Sequence[Path | str]) -> dict[str, list[Path]]:
    """Runs whose config.yaml agree except for the :data:`IGNORED_FIELDS` (seed, device, progress,
    logging and checkpointing), fields a config lacks counting as the package default.

    Labels are the algorithm in upper case ("MATD3"); when two groups share an algorithm, the
    fields on which they differ are appended, e.g. "MATD3 (lr_actor=0.001)"; with three or
    more, each group shows only the fields where it departs from the value most groups share,
    e.g. "MATD3" and "MATD3 (per=False)" in an ablation. Where values are equally common (a
    grid), the package default is the one left unnamed, and where no default is among them
    every group names the field. The stages of a curriculum (runs started with ``init_from``
    from another run's learner) group across seeds and are labelled "stage N". Groups keep the
    order of their first run; runs inside a group are sorted by seed. Where two groups would
    get the same label because they differ only at a stage behind them, each names that stage's
    fields, "MATD3 (stage 2) [stage 1: penalty_value=3]"; where even that does not tell them
    apart, the later one names its first run's folder, "MATD3 (stage 2) [run-s1]".

    Raises:
        FileNotFoundError naming the folder when a run has no config.yaml.
    """
    groups: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
    seen: set[Path] = set()
    for r in run_dirs:
        run = Path(r)
        if run.resolve() in seen:
            continue
        seen.add(run.resolve())
        cfg = _with_lineage(load_config(run))
        groups.setdefault(_group_key(cfg), []).append((run, cfg))

    by_algo: dict[str, list[str]] = {}
    for key, members in groups.items():
        by_algo.setdefault(str(members[0][1]["train"].get("algo", "?")), []).append(key)
    labels: dict[str, str] = {}
    for algo, keys in by_algo.items():
        if len(keys) == 1:
            labels[keys[0]] = algo_label(algo)
            continue
        flats = {k: _flatten(groups[k][0][1]) for k in keys}
        fields = sorted({f for fl in flats.values() for f in fl} - IGNORED_FIELDS)
        differing = [f for f in fields if len({json.dumps(fl.get(f), default=str)
                                                for fl in flats.values()}) > 1]
        names = {f: f[1] if sum(g[1] == f[1] for g in differing) == 1 else f"{f[0]}.{f[1]}"
                 for f in differing}
        # Two groups: name both by every field they differ in. More (an ablation, a grid):
        # name each group only by where it departs from a field's reference value
        # (_reference_value), so a one-at-a-time ablation reads "MATD3", "MATD3 (per=False)", ...
        # and a grid over n_obstacles "MATD3 (n_obstacles=0)", ..., "MATD3" for the default 10.
        common: dict[tuple[str, str], str | None] = {}
        if len(keys) > 2:
            defaults = _defaults()
            for f in differing:
                values = [json.dumps(flats[k].get(f), default=str) for k in keys]
                common[f] = _reference_value(values, defaults.get(f))
        for k in keys:
            shown = [f for f in differing
                     if common.get(f) != json.dumps(flats[k].get(f), default=str)]
            desc = ", ".join(_field_label(names[f], flats[k].get(f)) for f in shown)
            labels[k] = f"{algo_label(algo)} ({desc})" if desc else algo_label(algo)

    def seed_of(item: tuple[Path, dict[str, Any]]) -> tuple[Any, str]:
        s = item[1]["train"].get("seed", 0)
        return (s if isinstance(s, (int, float)) else 0, str(item[0]))

    labels.update(_lineage_labels(groups, labels))
    out: dict[str, list[Path]] = {}
    for k, m in groups.items():
        runs = [p for p, _ in sorted(m, key=seed_of)]
        label = labels[k]
        if label in out:  # equal labels, other configs (a stage whose lineage broke): say which
            label = f"{label} [{runs[0].name}]"
        out[label] = runs
    return out


def _lineage_labels(groups: dict[str, list[tuple[Path, dict[str, Any]]]],
                    labels: dict[str, str]) -> dict[str, str]:
    """New labels for groups whose labels are equal because they differ only behind them, at an
    earlier curriculum stage (two curricula whose first stages differ in the penalty, say):
    each gets the fields of the nearest earlier stage at which they differ, "MATD3 (stage 2)
    [stage 1: penalty_value=3]". Groups whose stages do not differ that way keep their label."""
    same: dict[str, list[str]] = {}
    for k, label in labels.items():
        same.setdefault(label, []).append(k)
    new: dict[str, str] = {}
    for label, keys in same.items():
        if len(keys) < 2:
            continue
        chains = {k: _lineage_flats(load_config(groups[k][0][0])) for k in keys}
        stage = _stage_of(groups[keys[0]][0][1])
        for depth in range(1, min(len(c) for c in chains.values())):
            at = {k: chains[k][depth] for k in keys}
            differing = sorted(f for f in set().union(*at.values())
                               if len({json.dumps(a.get(f), default=str) for a in at.values()}) > 1)
            if differing:
                for k in keys:
                    desc = ", ".join(f"{f[1]}={_short(at[k].get(f))}" for f in differing)
                    new[k] = f"{label} [stage {stage - depth}: {desc}]"
                break
    return new if len(set(new.values())) == len(new) else {}


def _lineage_flats(cfg: dict[str, Any], depth: int = 0) -> list[dict[tuple[str, str], Any]]:
    """The flattened configs of a run and of each stage behind it, this run's first, without
    the :data:`IGNORED_FIELDS` and ``init_from``."""
    flat = {f: v for f, v in _flatten(cfg).items()
            if f not in IGNORED_FIELDS and f != ("train", "init_from")}
    source = _source_config(cfg, depth)
    return [flat, *([] if source is None else _lineage_flats(source, depth + 1))]


