"""Multi-seed and hyper-parameter sweeps on Ray Tune (``flockrl sweep``).

A sweep file names a preset, the algorithms, the seeds and a grid of any TrainConfig or
FlockingConfig fields::

    name: quick
    preset: quick
    algos: [matd3, maddpg]
    seeds: [0, 1, 2]
    grid: {lr_actor: [0.01, 0.001], per: [true, false]}
    variants: [{}, {per: false}]   # optional: one-factor-at-a-time settings, x grid
    stages: [{name: soft, penalty_value: 1.0}, {name: paper}]  # optional: a curriculum
    train: {episodes: 2000}        # fixed overrides
    env: {n_obstacles: 10}
    evaluate: {episodes: 1000}

Every algorithm × variant × grid point × seed is one trial: an ordinary ``flockrl train`` run folder
under ``OUT/trials/<name>``, evaluated at the end. Ray Tune schedules the trials, on a Ray
started for the sweep by default (``address="local"``, not a ``ray start`` cluster the machine
may run) or on a cluster with ``address`` / ``RAY_ADDRESS``, where ``OUT`` must be shared
storage at the same absolute path on the driver and every node. Resuming a
sweep skips finished trials and continues the others from their own checkpoints, so nothing
already computed is repeated. A spec that only adds trials (more seeds, algorithms, grid
values, variants or stages) may be run into an existing sweep folder: the new trials run, the
finished ones are kept; trials that never started (no checkpoint yet) may also change or go.

Before anything is written or Ray starts, the spec is checked whole: its keys' shapes, every
trial's settings as training resolves them (``resolve_config``) and the ``evaluate`` block
(``episodes``, ``seed``); an error names the file, the trial and the setting.

With ``stages`` every configuration and seed becomes a chain of trials, one per stage: stage
``k + 1`` starts from the learner of stage ``k`` of the same configuration and seed
(``TrainConfig.init_from``), with that stage's overrides applied last. The stages run one after
the other, each stage's trials in parallel; the summary has one row per configuration and stage.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import itertools
import json
import os
import re
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from flockrl.config import FIELD_ALIASES, FlockingConfig
from flockrl.runlog import atomic_write_bytes, evaluated_since, folder_lock
from flockrl.stats import format_interval, format_number

if TYPE_CHECKING:
    from flockrl.run_config import TrainConfig

SPEC_KEYS = {"name", "preset", "algos", "seeds", "grid", "variants", "stages", "train", "env",
             "evaluate"}
EVALUATE_KEYS = ("episodes", "seed")
"""The keys of a sweep's ``evaluate`` block: the episodes and first seed of each trial's
evaluation (1000 and 10000 by default)."""


@dataclass(frozen=True)
class Trial:
    """One run of a sweep."""

    name: str
    config_name: str
    """The trial's name without its seed: trials sharing it are seeds of one config."""
    train: dict[str, Any] = field(default_factory=dict)
    env: dict[str, Any] = field(default_factory=dict)
    stage: int = 0
    """Index of the trial's stage (0 without ``stages``)."""
    after: str | None = None
    """Name of the trial whose learner this one starts from (the previous stage), if any."""


class TrialsFailed(RuntimeError):
    """Some trials of a sweep failed or did not finish; the message names them and where
    their errors are (the CLI prints it as one line)."""


def _route(key: str) -> tuple[str, str]:
    from flockrl.run_config import TrainConfig

    key = FIELD_ALIASES.get(key, key)
    if key in {f.name for f in dataclasses.fields(TrainConfig)}:
        return "train", key
    if key in {f.name for f in dataclasses.fields(FlockingConfig)}:
        return "env", key
    raise ValueError(f"sweep grid key {key!r} is neither a TrainConfig nor a FlockingConfig field")


def _apply(items: Any, train: dict[str, Any], env: dict[str, Any]) -> list[str]:
    """Set each ``(key, value)`` of ``items`` in ``train`` or ``env``, whichever config has the
    field (:func:`_route`); returns the fields' canonical names. ValueError for ``seed`` (the
    sweep's ``seeds`` set it) and for two keys naming one field (``agents`` and ``n_agents``)."""
    names: list[str] = []
    for key, value in items:
        where, name = _route(key)
        _check_key(name, key, names)
        (train if where == "train" else env)[name] = value
        names.append(name)
    return names


def _check_key(name: str, key: str, earlier: Sequence[str]) -> None:
    """Refuse ``seed`` set anywhere but ``seeds``, and a field named twice in one mapping."""
    if name == "seed":
        raise ValueError(f"sweep key {key!r}: the seeds of a sweep are its 'seeds' list "
                         "(e.g. seeds: [0, 1, 2]); a seed set elsewhere would be overwritten")
    if name in earlier:
        raise ValueError(f"sweep keys name the field {name!r} twice ({key!r} and an alias): give one")


def _canonical(mapping: dict[str, Any]) -> dict[str, Any]:
    """``mapping`` with aliases replaced by the fields they name (:func:`_check_key` applied)."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = FIELD_ALIASES.get(key, key)
        _check_key(name, key, list(out))
        out[name] = value
    return out


def _slug(v: Any) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]", "_", str(v))


def load_spec(path: Path | str, what: str = "sweep file") -> dict[str, Any]:
    """The sweep spec in the YAML file ``path``, its keys and their shapes checked
    (:func:`expand`): a ValueError names the file (and the line of invalid YAML), a
    FileNotFoundError ``what`` and the path."""
    from flockrl.runlog import read_yaml

    path = Path(path)
    spec = read_yaml(path, what)
    unknown = set(spec) - SPEC_KEYS
    if unknown:
        raise ValueError(f"{path}: unknown sweep key(s) {sorted(unknown, key=str)}; allowed: {sorted(SPEC_KEYS)}")
    try:
        expand(spec)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return spec


def _shown(value: Any) -> str:
    """``repr(value)``, cut to a length an error message can hold."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _mapping(spec: dict[str, Any], key: str, what: str) -> dict[str, Any]:
    """``spec[key]``, a mapping with string keys ({} when missing or null)."""
    value = spec.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"sweep key {key!r} must be a mapping of {what}; got {_shown(value)}")
    return value


def _listed(spec: dict[str, Any], key: str, ok: Callable[[Any], bool], what: str) -> list[Any] | None:
    """``spec[key]``, a non-empty list of values that ``ok`` accepts (None when missing or null)."""
    value = spec.get(key)
    if value is None:
        return None
    if not isinstance(value, list) or not value or not all(ok(v) for v in value):
        raise ValueError(f"sweep key {key!r} must be a non-empty list of {what}; got {_shown(value)}")
    return value


def _stages(spec: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """``spec['stages']`` as ``(name, overrides)`` pairs (one unnamed stage without it)."""
    stages = spec.get("stages")
    if stages is None:
        return [("", {})]
    if not isinstance(stages, list) or not stages or not all(isinstance(x, dict) for x in stages):
        raise ValueError("sweep key 'stages' needs a non-empty list of mappings, "
                         f"e.g. [{{name: soft, penalty_value: 1.0}}, {{name: paper}}]; got {_shown(stages)}")
    out = []
    for k, stage in enumerate(stages, 1):
        overrides = dict(stage)
        name = overrides.pop("name", f"stage{k}")
        if not isinstance(name, str) or not name or _slug(name) != name:
            raise ValueError(f"sweep stage {k}: name must be letters, digits, '.', '+' or '-', "
                             f"got {name!r}")
        if any(FIELD_ALIASES.get(key, key) == "init_from" for key in overrides):
            raise ValueError(f"sweep stage {name!r}: init_from is set by the sweep (each stage "
                             "starts from the previous one); remove it")
        _apply(overrides.items(), {}, {})  # names the stage's unknown field
        out.append((name, overrides))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"sweep stages need distinct names, got {names}")
    return out


def expand(spec: dict[str, Any]) -> list[Trial]:
    """All trials of a sweep spec: algorithms × variants × grid points × seeds (× stages), in a
    stable order.

    ``variants`` (optional) is a list of override mappings tried one at a time (an ablation
    changes one thing per variant, unlike the grid's full product); ``{}`` is the unchanged
    configuration. Each variant's keys are TrainConfig or FlockingConfig fields, like the grid's.
    ``stages`` (optional) is a list of override mappings with an optional ``name``: each trial
    becomes one per stage, named ``<config>-<stage>-s<seed>``, stage ``k + 1`` starting from the
    learner of stage ``k`` (see :attr:`Trial.after`).

    ValueError naming the key for a spec of the wrong shape: ``algos`` not a non-empty list of
    names, ``seeds`` not a non-empty list of ints, ``train``/``env``/``grid``/``evaluate`` not
    mappings, bad ``variants`` or ``stages``; a key set to null counts as left out.
    """
    from flockrl.run_config import preset_values

    if not isinstance(spec, dict):
        raise ValueError(f"a sweep spec is a mapping of sweep keys, got {_shown(spec)}")
    if spec.get("name") is not None and not isinstance(spec["name"], str):
        raise ValueError(f"sweep key 'name' must be a string, got {_shown(spec['name'])}")
    preset = spec.get("preset")
    if preset is not None and not isinstance(preset, str):
        raise ValueError(f"sweep key 'preset' must be a preset name, e.g. quick; got {_shown(preset)}")
    train = _mapping(spec, "train", "TrainConfig fields to values, e.g. {episodes: 2000}")
    env = _mapping(spec, "env", "FlockingConfig fields to values, e.g. {n_obstacles: 10}")
    _mapping(spec, "evaluate", "evaluation settings, e.g. {episodes: 1000, seed: 10000}")
    grid = _mapping(spec, "grid", "field names to lists of values, e.g. {lr_actor: [0.01, 0.001]}")
    base_train = {**preset_values(preset), **_canonical(train)}
    base_env = _canonical(env)
    algos = _listed(spec, "algos", lambda a: isinstance(a, str) and a != "",
                    "algorithm names, e.g. [matd3, maddpg]") or [base_train.get("algo", "matd3")]
    seeds = _listed(spec, "seeds", lambda s: isinstance(s, int) and not isinstance(s, bool),
                    "ints, e.g. [0, 1, 2]") or [0]
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ValueError(f"sweep grid key {k!r} needs a non-empty list of values")
    variants = spec.get("variants")
    if variants is None or variants == []:
        variants = [{}]
    if not isinstance(variants, list) or not all(isinstance(v, dict) for v in variants):
        raise ValueError("sweep key 'variants' needs a list of mappings, e.g. [{}, {per: false}]; "
                         f"got {_shown(variants)}")
    keys = list(grid)
    stages = _stages(spec)
    trials = []
    for algo, variant, values in itertools.product(
            algos, variants, itertools.product(*(grid[k] for k in keys))):
        # one configuration: the variant's overrides, then the grid point's (then each stage's)
        train, env = {**base_train, "algo": algo}, dict(base_env)
        point = [*variant.items(), *zip(keys, values, strict=True)]
        names = _apply(point, train, env)
        parts = [_slug(algo), *(f"{name}={_slug(v)}" for name, (_, v) in zip(names, point, strict=True))]
        for seed in seeds:
            before = None
            for index, (stage, overrides) in enumerate(stages):
                s_train, s_env = dict(train), dict(env)
                _apply(overrides.items(), s_train, s_env)
                cfg_name = "-".join(parts + ([stage] if stage else []))
                trial = Trial(f"{cfg_name}-s{seed}", cfg_name, {**s_train, "seed": int(seed)},
                              s_env, stage=index, after=before)
                trials.append(trial)
                before = trial.name
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        raise ValueError("sweep has duplicate trials (repeated algos, seeds or grid values)")
    return trials


def select(trials: list[Trial], only: Sequence[str] | None) -> list[Trial]:
    """The trials that ``only`` names, with the earlier stages each starts from, in the order of
    ``trials`` (all of them for None or an empty list).

    ``only`` holds shell patterns matched against the trial names (``'*-s1'``: every trial of
    seed 1; ``'matd3-*'``: every MATD3 trial), so part of a sweep can run now and the rest later
    into the same folder. A pattern that matches no trial raises ValueError naming it.
    """
    if not only:
        return list(trials)
    by_name = {t.name: t for t in trials}
    chosen: set[str] = set()
    for pattern in only:
        hits = [name for name in by_name if fnmatch.fnmatchcase(name, pattern)]
        if not hits:
            names = list(by_name)
            raise ValueError(f"--only {pattern!r} matches no trial of this sweep; its trials are "
                             + ", ".join(names[:6]) + (", ..." if len(names) > 6 else ""))
        for name in hits:
            step: str | None = name
            while step is not None and step not in chosen:  # the stages it starts from too
                chosen.add(step)
                step = by_name[step].after
    return [t for t in trials if t.name in chosen]


def _check_extends(before: dict[str, Any], spec: dict[str, Any], out: Path) -> None:
    """Refuse a changed spec for the sweep folder ``out`` unless it only adds trials.

    A sweep may be extended in place (more seeds, algorithms, grid values, variants or
    stages): every trial of the saved spec ``before`` that has started (a checkpoint in its run
    folder, :func:`_trial_state` not ``"new"``) must still be in ``spec``'s expansion with the
    same settings, so the finished trials stay valid and only the new ones run. The one setting
    a started trial may change is ``episodes``, to more: the sweep then trains it further from
    its checkpoint (as ``flockrl train --resume RUN --episodes N``) and evaluates it again,
    unless a later stage has already started from it. Trials that never started may change or
    go (e.g. after a start that failed), and so may a saved spec that no longer expands when
    none of the folder's trials has started.
    """
    new = {t.name: t for t in expand(spec)}
    evaluated = sorted(p.parent.name for p in (out / "trials").glob("*/eval.json"))
    if evaluated and _evaluation(before) != _evaluation(spec):
        raise ValueError(f"{out} holds a different sweep: the new spec evaluates with "
                         f"{_evaluation(spec)}, its trials {evaluated[:3]} were evaluated with "
                         f"{_evaluation(before)}, and one summary would mix the two; keep its "
                         f"evaluate block, or pick another --out")
    try:
        old = expand(before)
    except ValueError as e:
        runs = out / "trials"
        started = sorted(d.name for d in runs.iterdir()
                         if d.is_dir() and _trial_state(d) != "new") if runs.is_dir() else []
        if started:
            raise ValueError(f"{out / 'sweep.yaml'}: {e}; its trials {started[:3]} have started, so "
                             "the sweep cannot be replaced: correct the saved spec, or pick "
                             "another --out") from None
        return  # nothing of it ever ran: the new spec replaces it
    begun = {t.name for t in old if _trial_state(out / "trials" / t.name) != "new"}
    for t in old:
        if t.name not in begun:
            continue  # never started: nothing of it to keep
        if t.name not in new:
            raise ValueError(f"{out} holds a different sweep: its trial {t.name!r} is not in the "
                             f"new spec (a sweep can be extended, not narrowed); resume it with "
                             f"--resume {out}, or pick another --out")
        if new[t.name] == t:
            continue
        if not _only_longer(t, new[t.name]):
            raise ValueError(f"{out} holds a different sweep: the new spec changes the settings "
                             f"of its trial {t.name!r}; resume it with --resume {out}, or pick "
                             "another --out")
        before_eps, after_eps = _trial_episodes(t), _trial_episodes(new[t.name])
        if after_eps <= before_eps:
            raise ValueError(f"{out} holds a different sweep: the new spec trains its trial "
                             f"{t.name!r} for {after_eps} episodes, the sweep for {before_eps} (a "
                             "sweep's trials can be trained further, not shortened); resume it "
                             f"with --resume {out}, or pick another --out")
        later = sorted(u.name for u in old if u.after == t.name and u.name in begun)
        if later:
            raise ValueError(f"{out} holds a different sweep: the new spec trains its trial "
                             f"{t.name!r} further, but its next stage {later[0]!r} has started "
                             "from it as it was; train the last stage further, or pick another "
                             "--out")


def _only_longer(old: Trial, new: Trial) -> bool:
    """Whether ``new`` is ``old`` with another number of training episodes and nothing else."""
    rest = {k: v for k, v in new.train.items() if k != "episodes"}
    return (dataclasses.replace(old, train={k: v for k, v in old.train.items() if k != "episodes"})
            == dataclasses.replace(new, train=rest))


def _trial_episodes(t: Trial) -> int:
    """The episodes the trial ``t`` trains for, its preset's or the default when unset."""
    from flockrl.run_config import resolve_config

    return resolve_config(None, t.train, t.env)[0].episodes


def _trained_for(run_dir: Path) -> int | None:
    """The episodes a trial's run folder was set up to train for (its config.yaml's), None
    without a readable one."""
    from flockrl.runlog import read_yaml

    try:
        return int(read_yaml(run_dir / "config.yaml", "config")["train"]["episodes"])
    except (OSError, KeyError, TypeError, ValueError):
        return None


def _evaluation(spec: dict[str, Any]) -> dict[str, int]:
    """A spec's evaluation settings, the defaults filled in (see :data:`EVALUATE_KEYS`)."""
    ev = spec.get("evaluate") or {}
    return {"episodes": int(ev.get("episodes", 1000)), "seed": int(ev.get("seed", 10_000))}


def _trial_state(run_dir: Path, episodes: int | None = None) -> str:
    """``"done"`` (trained to ``final.pt`` and evaluated since), ``"resume"`` (a ``latest.pt``
    to continue from, or a ``final.pt`` still to evaluate: an ``eval.json`` older than it
    evaluated the policy of a run since trained further, ``flockrl train --resume --episodes``),
    ``"longer"`` (given the ``episodes`` the sweep now trains the trial for: a checkpoint of a
    run set up for fewer, to train further) or ``"new"``."""
    ckpt = run_dir / "checkpoints"
    final, latest = (ckpt / "final.pt").exists(), (ckpt / "latest.pt").exists()
    if (final or latest) and episodes is not None \
            and (recorded := _trained_for(run_dir)) is not None and recorded < episodes:
        return "longer"
    if final:
        ev = run_dir / "eval.json"
        return "done" if ev.exists() and evaluated_since(run_dir, ev) else "resume"
    return "resume" if latest else "new"


def _trial_done(run_dir: Path, episodes: int | None = None) -> bool:
    return _trial_state(run_dir, episodes) == "done"


def run_trial(config: dict[str, Any]) -> dict[str, Any]:
    """Train (or resume) and evaluate one trial, its final policy into eval.json and its
    best.pt, when it validated, into eval_best.json; the Ray Tune function trainable."""
    import torch

    from flockrl.evaluate import evaluate
    from flockrl.train import load_run_config, train

    torch.set_num_threads(config.get("threads", 1))
    t = config["trial"]
    run_dir = Path(t["dir"])
    report = _tune_report()
    episodes = _trial_run_config(t)[0].episodes  # more than the run's own: train it further
    state = _trial_state(run_dir, episodes)
    if state == "new":
        cfg, env_cfg = _trial_run_config(t)
        train(cfg, env_cfg, run_dir, callback=report)
    elif state == "longer" or not (run_dir / "checkpoints" / "final.pt").exists():
        cfg, env_cfg = load_run_config(run_dir)  # else only the evaluation is left
        train(dataclasses.replace(cfg, episodes=max(episodes, cfg.episodes)), env_cfg,
              run_dir, resume=True, callback=report)
    ev = _evaluation(config)  # null in a sweep file: the defaults
    if (run_dir / "checkpoints" / "best.pt").is_file():  # eval_best.json, before eval.json marks done
        evaluate(run_dir, episodes=ev["episodes"], seed=ev["seed"], checkpoint="best")
    res = evaluate(run_dir, episodes=ev["episodes"], seed=ev["seed"])
    final = {k: v["mean"] for k, v in res.items() if isinstance(v, dict) and "mean" in v}
    if report is not None:
        report({"done": 1, **final})
    return final


def _tune_report() -> Any:
    """``ray.tune.report`` inside a Tune trial, else None (e.g. when run_trial is called directly)."""
    try:
        from ray import tune
        from ray.tune import get_context

        with warnings.catch_warnings():  # outside a trial Ray warns that it returns None
            warnings.simplefilter("ignore", UserWarning)
            name = get_context().get_trial_name()
        if name is None:
            return None
    except Exception:  # noqa: BLE001 -- not inside Ray Tune
        return None
    return tune.report


def trial_resources(config: dict[str, Any]) -> Any:
    """What Ray reserves for one trial (``config`` as :func:`run_trial` gets it): a CPU, and a
    GPU for a trial that trains on CUDA, so a cluster places it on a node that has one."""
    from ray.tune import PlacementGroupFactory

    device = str(config["trial"]["train"].get("device") or "cpu")
    return PlacementGroupFactory([{"CPU": 1, **({"GPU": 1} if device.startswith("cuda") else {})}])


def _trial_config(t: Trial, out: Path) -> dict[str, Any]:
    """What :func:`run_trial` gets of the trial ``t`` of the sweep folder ``out`` (as
    ``config["trial"]``): its name, run folder and settings, a later stage's ``init_from``
    naming the trial it starts from. A relative ``init_from`` is made absolute here, on the
    driver: Ray runs each trial in a working folder of its own."""
    train = dict(t.train)
    if t.after is not None:
        train["init_from"] = str(out / "trials" / t.after)
    elif isinstance(train.get("init_from"), str) and train["init_from"]:
        train["init_from"] = str(Path(train["init_from"]).expanduser().resolve())
    return {"name": t.name, "dir": str(out / "trials" / t.name), "env": t.env, "train": train}


def _trial_run_config(t: dict[str, Any]) -> tuple[TrainConfig, FlockingConfig]:
    """The (TrainConfig, FlockingConfig) a new trial trains with (``t`` from
    :func:`_trial_config`); its ValueError or TypeError names a bad setting."""
    from flockrl.run_config import resolve_config

    return resolve_config(None, {**t["train"], "progress": False}, t["env"])


def _check_evaluate(evaluate: dict[str, Any], where: str) -> None:
    unknown = set(evaluate) - set(EVALUATE_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown evaluate option(s) {sorted(unknown, key=str)}; allowed: "
                         f"{list(EVALUATE_KEYS)}")
    for key, least in (("episodes", 1), ("seed", 0)):
        value = evaluate.get(key, least)
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{where}: evaluate.{key} must be an int >= {least}, got {_shown(value)}")


def _check_trials(spec: dict[str, Any], where: str, out: Path) -> None:
    """Every trial's settings as training resolves them (:func:`_trial_run_config`), and the
    ``evaluate`` block, so a bad value is refused before anything is written or Ray starts;
    a ValueError names ``where`` (the spec's file), the trial and the setting."""
    from flockrl.run_config import names_flocking_env

    _check_evaluate(_mapping(spec, "evaluate", "evaluation settings"), where)
    kinds: dict[bool, str] = {}  # on the flocking env or not -> the first such trial
    for t in expand(spec):
        try:
            cfg, _ = _trial_run_config(_trial_config(t, out))
        except (ValueError, TypeError) as e:
            raise ValueError(f"{where}: trial {t.name!r}: {e}") from None
        kinds.setdefault(names_flocking_env(cfg.env), t.name)
    # a PettingZoo run's evaluation holds its return only (flockrl.pettingzoo_eval): one summary
    # table cannot rank trials of both kinds
    if len(kinds) > 1:
        raise ValueError(f"{where}: trial {kinds[True]!r} is on the flocking env and trial "
                         f"{kinds[False]!r} on a PettingZoo env; their evaluations hold different "
                         "metrics, so a sweep takes trials of one kind (run two sweeps)")


def _resolve_spec(spec_path: Path | str | None, out: Path, resume: bool) -> dict[str, Any]:
    """The spec a run of the sweep folder ``out`` uses: the saved one to resume, else the file's,
    checked against the saved one (it may only add trials, :func:`_check_extends`). Either is
    checked whole first (:func:`_check_trials`)."""
    from flockrl.runlog import read_yaml

    saved = out / "sweep.yaml"
    if resume:
        spec = load_spec(saved, "the sweep folder's spec")
        _check_trials(spec, str(saved), out)
        return spec
    spec = load_spec(spec_path) if spec_path is not None else {}
    _check_trials(spec, str(spec_path) if spec_path is not None else "the sweep spec", out)
    if saved.exists() and (before := read_yaml(saved, "the sweep folder's spec")) != spec:
        _check_extends(before, spec, out)  # more seeds, configs or stages may be added
    return spec


def plan(spec_path: Path | str | None, out: Path | str, resume: bool = False,
         only: Sequence[str] | None = None) -> list[tuple[Trial, str]]:
    """What :func:`run_sweep` with the same arguments would do, without doing it: every trial
    (of those ``only`` selects, see :func:`select`) with its state, as :func:`_trial_state`
    tells it: ``"done"`` (skipped), ``"resume"``, ``"longer"`` (to train further) or ``"new"``. Raises the same errors for a bad or conflicting spec; writes nothing."""
    out = Path(out).resolve()
    states = []
    for t in select(expand(_resolve_spec(spec_path, out, resume)), only):
        states.append((t, _trial_state(out / "trials" / t.name, _trial_episodes(t))))
    return states


def run_sweep(spec_path: Path | str | None, out: Path | str, max_concurrent: int | None = None,
              address: str | None = None, resume: bool = False,
              only: Sequence[str] | None = None) -> list[Path]:
    """Run (or resume) a sweep into ``out``; returns the trial run folders.

    ``only``: shell patterns of trial names (:func:`select`); then only those trials and the
    earlier stages they start from run, and ``out/sweep.yaml`` still records the whole spec,
    so a later call runs the rest into the same folder.

    Raises ValueError for a bad spec, before anything is written (:func:`_resolve_spec`), and
    :class:`TrialsFailed` when trials failed or did not finish (one line naming them)."""
    import ray
    from ray import tune

    if max_concurrent is not None and (isinstance(max_concurrent, bool) or max_concurrent < 1):
        raise ValueError(f"max_concurrent: at least 1 trial at once, got {max_concurrent!r}")
    out = Path(out).resolve()
    spec = _resolve_spec(spec_path, out, resume)  # checked whole: nothing is written before
    trials = select(expand(spec), only)
    # "local" starts Ray for this sweep: None would join a `ray start` cluster of the machine
    address = address or os.environ.get("RAY_ADDRESS") or "local"
    if address == "local":  # this machine runs every trial: a device it lacks would wait forever
        _check_devices_here(trials)
    out.mkdir(parents=True, exist_ok=True)
    with _sweep_lock(out):  # one flockrl sweep per folder: a second would resume running trials
        if not resume:
            atomic_write_bytes(out / "sweep.yaml", yaml.safe_dump(spec, sort_keys=False).encode())
        dirs = [out / "trials" / t.name for t in trials]
        episodes = {t.name: _trial_episodes(t) for t in trials}
        started = time.strftime("%Y%m%d-%H%M%S")
        for stage in sorted({t.stage for t in trials}):  # a stage starts once the one before is done
            todo = [_trial_config(t, out) for t, d in zip(trials, dirs, strict=True)
                    if t.stage == stage and not _trial_done(d, episodes[t.name])]
            if not todo:
                continue
            if not ray.is_initialized():
                ray.init(address=address, include_dashboard=False, ignore_reinit_error=True,
                         log_to_driver=False, configure_logging=False)
            tuner = tune.Tuner(
                tune.with_resources(run_trial, trial_resources),
                param_space={"trial": tune.grid_search(todo), "evaluate": spec.get("evaluate") or {}},
                # without a limit, as many trials as the cluster's CPUs (GPUs for CUDA trials) hold
                tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent),
                # a fresh Tune experiment per call and stage: an extended or partial (--only) sweep
                # runs into a folder that already holds earlier calls' experiments
                run_config=tune.RunConfig(name=f"tune-{started}-stage{stage + 1}",
                                          storage_path=str(out / "ray"), verbose=0),
            )
            results = tuner.fit()
            # ResultGrid is a sequence by __len__/__getitem__ only (typed without __iter__)
            trial_results = [results[i] for i in range(len(results))]
            failed = [r for r in trial_results if r.error is not None]
            if failed:
                raise TrialsFailed(_failure_message(failed, [t["name"] for t in todo], out))
            # a stopped Tune run (Ctrl+C reaches only the driver) returns without errors: the next
            # stage would start from an unfinished stage's latest.pt
            unfinished = [t["name"] for t in todo
                          if not _trial_done(Path(t["dir"]), episodes[t["name"]])]
            if unfinished:
                raise TrialsFailed(f"sweep stage {stage + 1} stopped with trials not finished: "
                                   f"{unfinished}; the stages after it did not start (resume with "
                                   f"flockrl sweep --resume {out})")
        missing = [d for d in dirs if not _trial_done(d, episodes[d.name])]
        if missing:
            raise TrialsFailed(f"sweep trials not finished: {[d.name for d in missing]}")
        summary(out)
        return dirs


def _check_devices_here(trials: Sequence[Trial]) -> None:
    """ValueError naming the first trial whose device this machine lacks (``cuda`` without a
    GPU): Ray would queue it for a GPU that never comes instead of failing."""
    from flockrl.devices import check_device

    for t in trials:
        try:
            check_device(str(t.train.get("device") or "cpu"), "TrainConfig.device")
        except ValueError as e:
            raise ValueError(f"trial {t.name!r}: {e}; a sweep without --address runs every "
                             "trial on this machine (give --address for a cluster that has "
                             "the device)") from None


def _sweep_lock(out: Path) -> contextlib.AbstractContextManager[None]:
    """Hold ``out/.sweep.lock`` while a sweep runs into ``out`` (:func:`flockrl.runlog.folder_lock`):
    a second ``flockrl sweep`` on the folder meanwhile raises ValueError instead of resuming the
    first one's running trials into the same logs."""
    return folder_lock(out, ".sweep.lock", "another flockrl sweep is running into this folder "
                       "(it holds .sweep.lock); wait for it, or stop it first")


def _result_trial(result: Any) -> str | None:
    """The name of the sweep trial of a Ray Tune result: from its config, or, for a trial that
    failed before it reported anything (a result without metrics has no config), from the
    params.json in its Ray folder."""
    config = getattr(result, "config", None)
    if not isinstance(config, dict) and getattr(result, "path", None):
        try:
            config = json.loads((Path(result.path) / "params.json").read_text())
        except (OSError, ValueError):
            config = None
    trial = config.get("trial") if isinstance(config, dict) else None
    name = trial.get("name") if isinstance(trial, dict) else None
    return name if isinstance(name, str) else None


def _error_line(error: BaseException) -> str:
    """The line of a trial's error that says what went wrong: the last line of a remote
    traceback (``ValueError: ...``), else the error's type and first line."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if len(lines) > 1:
        line = lines[-1]
    else:
        line = f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__
    return line if len(line) <= 300 else line[:297] + "..."


def _failure_message(failed: list[Any], order: list[str], out: Path) -> str:
    """One line on the Ray Tune results ``failed`` (in the stage's trial ``order``): how many
    failed, their names, the first one's error and where its whole error is."""
    rank = {name: i for i, name in enumerate(order)}
    named = sorted(((_result_trial(r), r) for r in failed),
                   key=lambda nr: rank.get(nr[0] or "", len(order)))
    names = [name or "?" for name, _ in named]
    shown = ", ".join(names[:6]) + (f", ... ({len(names) - 6} more)" if len(names) > 6 else "")
    name, first = named[0]
    path = getattr(first, "path", None)
    if path and (Path(path) / "error.txt").is_file():
        where = f"full error in {Path(path) / 'error.txt'}"
    elif path:
        where = f"Ray's folder of the trial: {path}"
    else:
        where = f"Ray's logs in {out / 'ray'}"
    return (f"{len(failed)} sweep trial(s) failed: {shown}; {name or 'the first'}: "
            f"{_error_line(first.error)} ({where})")


SUMMARY_SHOWN = ("return", "success_rate", "in_formation_rate", "collisions_per_1000",
                 "obstacle_hits_per_1000")
"""The metrics of summary.md's tables (summary.json has every evaluation metric)."""


def _over_seeds(by_cfg: dict[str, list[dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per config, each evaluation metric's mean, 95% Student-t interval over seeds (cut to the
    metric's range, as ``flockrl compare`` and reports give it: :func:`seed_interval`) and IQM
    over the config's seeds (one eval.json-like dict per seed)."""
    from flockrl.report.stats import seed_interval
    from flockrl.stats import iqm

    rows: dict[str, dict[str, Any]] = {}
    for cfg, evals in by_cfg.items():
        rows[cfg] = {"seeds": len(evals)}
        for k in _metric_keys(evals):
            v = np.array([e[k]["mean"] for e in evals])
            mean, lo, hi = seed_interval(v, k)
            rows[cfg][k] = {"mean": mean, "ci95": [lo, hi], "iqm": iqm(v)}
    return rows


def _metric_keys(evals: Sequence[dict[str, Any]]) -> tuple[str, ...]:
    """The metrics of a config's evaluations: a PettingZoo run's (its return and episode
    length) or the flocking env's."""
    from flockrl.evaluate import EVAL_KEYS, metric_keys

    return metric_keys(evals[0]) if evals else EVAL_KEYS


def _summary_table(rows: dict[str, dict[str, Any]], ranked: list[str]) -> list[str]:
    from flockrl.pettingzoo_eval import PZ_EVAL_KEYS

    shown = [k for k in SUMMARY_SHOWN if all(k in rows[c] for c in ranked)]
    shown += [k for k in PZ_EVAL_KEYS if k not in shown and all(k in rows[c] for c in ranked)]
    lines = ["| rank | config | seeds | " + " | ".join(shown) + " |",
             "|---|---|---|" + "---|" * len(shown)]
    for i, c in enumerate(ranked, 1):
        cells = [f"{format_interval(rows[c][k]['mean'], *rows[c][k]['ci95'])} "
                 f"({format_number(rows[c][k]['iqm'])})" for k in shown]
        lines.append(f"| {i} | {c} | {rows[c]['seeds']} | " + " | ".join(cells) + " |")
    return lines


def summary_markdown(data: dict[str, Any]) -> str:
    """summary.md from what :func:`summary` computes (the ``summary.json`` dict: ``ranked``,
    ``configs`` and, where the trials validated, ``best``), so a committed summary.json can be
    rendered again without its trials."""
    rows, ranked = data["configs"], data["ranked"]
    lines = ["## Sweep summary", "",
             ("Per config, over its seeds: mean [95% Student-t interval over seeds, cut to the "
              "metric's range] (IQM), configs ranked by mean return. All metrics are in "
              "`summary.json`."), "",
             *_summary_table(rows, ranked)]
    if best_rows := data.get("best"):
        order = [c for c in ranked if c in best_rows] + sorted(set(best_rows) - set(ranked))
        lines += ["", ("The same for each trial's `best.pt`, the policy it kept on its validation "
                       "episodes (`eval_best.json`, the same test episodes as above), in the order "
                       "above:"), "", *_summary_table(best_rows, order)]
    return "\n".join(lines) + "\n"


def summary(out: Path | str) -> str:
    """Per config: mean, 95% Student-t interval and IQM over seeds of every evaluation
    metric of the trials' final policies (eval.json), configs ranked by mean return; and the
    same for their best.pt (eval_best.json) where the trials validated. Writes ``summary.md``
    and ``summary.json`` (``configs``, and ``best`` when there is one)."""
    out = Path(out)
    trials = expand(load_spec(out / "sweep.yaml"))
    final: dict[str, list[dict[str, Any]]] = {}
    best: dict[str, list[dict[str, Any]]] = {}
    stale: list[str] = []
    for t in trials:
        for name, into in (("eval.json", final), ("eval_best.json", best)):
            ev = out / "trials" / t.name / name
            if not ev.exists():
                continue
            if evaluated_since(ev.parent, ev, best=name == "eval_best.json"):
                into.setdefault(t.config_name, []).append(json.loads(ev.read_text()))
            else:  # of a policy the trial has trained past
                stale.append(f"{t.name}/{name}")
    if stale:
        warnings.warn(f"{out}: left out of the summary, evaluations older than the checkpoints "
                      f"they evaluate (trained further since): {', '.join(stale)}; flockrl "
                      f"sweep --resume {out} evaluates them again", RuntimeWarning, stacklevel=2)
    rows = _over_seeds(final)
    data: dict[str, Any] = {"ranked": sorted(rows, key=lambda c: -rows[c]["return"]["mean"]),
                            "configs": rows}
    if best:
        data["best"] = _over_seeds(best)
    text = summary_markdown(data)
    atomic_write_bytes(out / "summary.md", text.encode())
    atomic_write_bytes(out / "summary.json", json.dumps(data, indent=2).encode())
    return text


def trial_dirs(out: Path | str) -> list[Path]:
    """The run folders of a sweep folder (those that exist)."""
    out = Path(out)
    return [d for t in expand(load_spec(out / "sweep.yaml")) if (d := out / "trials" / t.name).exists()]
