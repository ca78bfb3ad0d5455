"""The ``flockrl`` command: train, evaluate, report, compare, render, demo, export, status, sweep,
run."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import typing
from pathlib import Path
from typing import Any

from flockrl.config import FIELD_ALIASES, FlockingConfig


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def field_docs(cls: type) -> dict[str, str]:
    """The docstrings written under a dataclass's fields (a string literal right after ``x: int = 1``),
    whitespace collapsed; {} when the source cannot be read."""
    import ast
    import inspect
    import textwrap

    try:
        body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body  # type: ignore[attr-defined]
    except (OSError, TypeError, IndexError, AttributeError):
        return {}
    docs = {}
    for node, after in itertools.pairwise(body):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _add_dataclass_flags(p: argparse.ArgumentParser, cls: type, dest_prefix: str,
                         skip: set[str] = frozenset()) -> None:  # type: ignore[assignment]
    """One ``--field-name`` per dataclass field, typed from its annotation, default None (so only
    the flags given override), with the field's docstring and default as its help."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    group = p.add_argument_group(f"{cls.__name__} fields")
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        t = hints[f.name]
        dest = f"{dest_prefix}{f.name}"
        flags = [_flag(f.name)] + [_flag(a) for a, full in FIELD_ALIASES.items() if full == f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc,operator]
        text = f"{docs.get(f.name, '')} (default: {default!r})".strip().replace("%", "%%")
        if t is bool:
            group.add_argument(*flags, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                               help=text)
        elif t in (int, float, str):
            group.add_argument(*flags, dest=dest, type=t, default=None, metavar=t.__name__.upper(),
                               help=text)
        elif typing.get_origin(t) is typing.Literal:
            group.add_argument(*flags, dest=dest, choices=typing.get_args(t), default=None, help=text)
        else:  # dicts: JSON
            group.add_argument(*flags, dest=dest, type=_json_mapping, default=None, metavar="JSON",
                               help=text)


def _json_mapping(text: str) -> dict[str, Any]:
    """An option's JSON object (``--env-kwargs '{"continuous_actions": true}'``)."""
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object {{...}}, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _collect(ns: argparse.Namespace, prefix: str) -> dict[str, Any]:
    return {k[len(prefix):]: v for k, v in vars(ns).items() if k.startswith(prefix) and v is not None}


def _train(ns: argparse.Namespace) -> int:
    from flockrl.train import load_run_config, resolve_config, train, validate_train_config

    train_over, env_over = _collect(ns, "t_"), _collect(ns, "e_")
    if ns.resume is not None:
        run = Path(ns.resume)
        device = train_over.pop("device", None)
        progress = train_over.pop("progress", None)  # shown or not: the run is the same
        episodes = train_over.pop("episodes", None)  # a longer (or shorter) run from here on
        files = [f"--{name}" for name in ("out", "config", "preset") if getattr(ns, name) is not None]
        if train_over or env_over or files:
            raise ValueError("--resume takes no other options than --device, --episodes and "
                             "--[no-]progress: the run's config.yaml is used"
                             + (f" and the run stays in {run} (got {', '.join(files)})" if files else ""))
        cfg, env_cfg = load_run_config(run)
        recorded = cfg.episodes
        if device is not None:  # go on elsewhere, e.g. on the CPU after a GPU was taken away
            cfg = dataclasses.replace(cfg, device=device)
        if episodes is not None:
            cfg = dataclasses.replace(cfg, episodes=episodes)
        validate_train_config(cfg)
        if progress is not None:
            cfg = dataclasses.replace(cfg, progress=progress)
        final = run / "checkpoints" / "final.pt"
        if final.is_file() and cfg.episodes == recorded:
            print(f"{run} has finished ({final} exists): nothing to resume; flockrl evaluate "
                  f"{run} tests it, and --episodes N (more than {recorded}) trains it further",
                  file=sys.stderr)
            return 0
        train(cfg, env_cfg, run, resume=True)
        _print_best(run)
        return 0
    base_train: dict[str, Any] = {}
    base_env: dict[str, Any] = {}
    if ns.config is not None:
        from flockrl.run_config import config_sections, saved_train_values
        from flockrl.runlog import read_yaml

        base_train, base_env = config_sections(read_yaml(ns.config, "--config"), ns.config)
        base_train = saved_train_values(base_train)  # an old run's config.yaml, as it trained
        if ns.preset is not None:  # preset < config < options: say what the preset lost
            from flockrl.run_config import preset_values

            lost = sorted(k for k, v in preset_values(ns.preset).items()
                          if k in base_train and base_train[k] != v)
            if lost:
                import warnings

                warnings.warn(f"--config {ns.config} sets {', '.join(lost)} over --preset "
                              f"{ns.preset}'s values (options on the command line win over "
                              "both)", UserWarning, stacklevel=1)
    try:
        cfg, env_cfg = resolve_config(ns.preset, {**base_train, **train_over}, {**base_env, **env_over})
    except ValueError as exc:
        if ns.config is None:
            raise
        # name the file: the bad value may be in it (the options are checked together)
        raise ValueError(f"{exc} (with --config {ns.config})") from None
    out = Path(ns.out) if ns.out else Path("runs") / f"{cfg.algo}-s{cfg.seed}"
    from flockrl.devices import check_device

    check_device(cfg.device, "TrainConfig.device")  # before saying it trains: is it here?
    from flockrl.envs.spec import flocking_class

    flocking_class(cfg.env)  # and does the env it names import?
    # the trainer refuses a folder that holds a run (flockrl.train.Trainer)
    print(f"training {cfg.algo} into {out}", file=sys.stderr)
    train(cfg, env_cfg, out)
    _print_best(out)
    return 0


BY_HELP = ("comma-separated config fields: groups that differ only in one of them are compared "
           "seed against seed (default: algo; e.g. algo,per for an ablation, penalty_value, "
           "env.n_agents); fields joined by + pair groups that differ in those together, e.g. "
           "share_params+own_first+num_units")
PAIRED_HELP = ("also pair the compared groups' runs by training seed: the mean difference over "
               "the seeds both ran, its t-interval and the exact sign-flip p-value")


def _names(text: str) -> list[str]:
    """The names of a comma-separated option value, blanks dropped: "a, b," -> ["a", "b"]."""
    return [n.strip() for n in text.split(",") if n.strip()]


def _compare(ns: argparse.Namespace) -> int:
    from flockrl.report.compare import compare_runs
    from flockrl.status import find_runs

    keys = _names(ns.metrics) if ns.metrics else None
    print(compare_runs(find_runs(ns.paths), keys, best=ns.best, by=_names(ns.by), paired=ns.paired),
          end="")
    return 0


def _print_best(run: Path) -> None:
    """After training: which validation best.pt holds, and how to test it."""
    from flockrl.status import best_cell, run_status

    cell = best_cell(run_status(run))
    if cell != "-":
        print(f"best.pt: {cell} (validation); test it with: flockrl evaluate {run} --checkpoint best",
              file=sys.stderr)


def _evaluate(ns: argparse.Namespace) -> int:
    from flockrl.evaluate import evaluate, format_table

    res = evaluate(ns.run_dir, policy=ns.policy, episodes=ns.episodes, seed=ns.seed,
                   n_agents=ns.agents, n_obstacles=ns.obstacles, device=ns.device,
                   out=ns.out, checkpoint=ns.checkpoint, onnx=ns.onnx, trust_env=ns.trust_env)
    print(format_table({"onnx" if ns.onnx else ns.policy: res}))
    if "file" in res:
        print(f"wrote {res['file']}")
    return 0


def _report(ns: argparse.Namespace) -> int:
    from flockrl.report import make_report
    from flockrl.status import find_runs

    runs: list[Path] = []
    sweeps = []
    for r in map(Path, ns.runs):
        if (r / "sweep.yaml").exists():  # a sweep folder: its trials, plus the seed aggregate
            from flockrl.sweep import trial_dirs

            runs.extend(trial_dirs(r))
            sweeps.append(r)
        else:  # a run folder, or a folder of them (docs/results/*/runs), as compare reads them
            runs.extend(find_runs([r]))
    path = make_report(runs, Path(ns.out), episodes=ns.episodes, gifs=not ns.no_gif,
                       by=_names(ns.by), paired=ns.paired)
    if sweeps:
        from flockrl.runlog import atomic_write_bytes
        from flockrl.sweep import summary

        text = path.read_text() + "".join("\n" + summary(s) for s in sweeps)
        atomic_write_bytes(path, text.encode())
    print(f"wrote {path}")
    return 0


def _render(ns: argparse.Namespace) -> int:
    from flockrl.envs.flocking import FlockingEnv
    from flockrl.evaluate import load_learner, make_policy, run_env_class, with_counts
    from flockrl.render import record_episode
    from flockrl.rollout import whole_episodes
    from flockrl.run_config import load_run_config

    if ns.run_dir and _render_pettingzoo(ns):
        return 0
    learner = None
    env_class = run_env_class(ns.run_dir, "flockrl render") if ns.run_dir else FlockingEnv
    if ns.policy == "learned":
        if ns.run_dir is None:
            raise ValueError("render --policy learned needs a RUN_DIR")
        learner, env_cfg, _, _ = load_learner(ns.run_dir, ns.checkpoint)
    else:
        if ns.checkpoint is not None:
            raise ValueError("render --checkpoint applies to a learned policy")
        env_cfg = load_run_config(Path(ns.run_dir))[1] if ns.run_dir else FlockingConfig()
    env_cfg = with_counts(env_cfg, ns.agents, ns.obstacles, learned=learner is not None)
    policy = make_policy(ns.policy, env_cfg, learner, seed=ns.seed)
    # an evaluation episode runs whole, as flockrl evaluate runs it
    metrics = record_episode(env_class(whole_episodes(env_cfg), num_envs=1), policy, Path(ns.out), seed=ns.seed)
    print(json.dumps({"gif": str(ns.out), **{k: v for k, v in metrics.items() if k != "path"}},
                     indent=2, default=str))
    return 0


def _render_pettingzoo(ns: argparse.Namespace) -> bool:
    """``flockrl render`` of a run on a PettingZoo env (False for any other run): the env's own
    frames (``render_mode='rgb_array'``), the learned policy or random actions."""
    from flockrl.evaluate import on_pettingzoo
    from flockrl.pettingzoo_eval import render_pettingzoo_run
    from flockrl.run_config import load_run_config

    cfg, _ = load_run_config(Path(ns.run_dir))
    if not on_pettingzoo(cfg.env):
        return False
    if ns.policy not in ("learned", "random") or ns.agents is not None or ns.obstacles is not None:
        raise ValueError(f"{ns.run_dir}: trained on the PettingZoo env {cfg.env!r}: render takes "
                         "--policy learned or random, and no --agents / --obstacles")
    ep = render_pettingzoo_run(ns.run_dir, ns.out, ns.seed, ns.policy, ns.checkpoint)
    print(json.dumps({"gif": str(ns.out), **{k: v for k, v in ep.items() if k != "path"}}, indent=2))
    return True


def _export(ns: argparse.Namespace) -> int:
    from flockrl.export import export_run

    print(json.dumps(export_run(ns.run_dir, ns.out, ns.checkpoint), indent=2))
    return 0


def _status(ns: argparse.Namespace) -> int:
    from flockrl.status import find_runs, format_status, pending_trials, run_status

    rows = [run_status(r) for r in find_runs(ns.paths, strict=False)] + pending_trials(ns.paths)
    print("\n".join(json.dumps(r) for r in rows) if ns.json else format_status(rows))
    return 0


def _system(ns: argparse.Namespace) -> int:
    from flockrl.machine import machine_info

    info = machine_info(ns.device, ns.precision)
    if ns.json:
        print(json.dumps(info))
        return 0
    kernels = info.pop("kernels")
    for k, v in [*info.items(), *((f"kernel {k}", v) for k, v in kernels.items())]:
        print(f"{k:>26}: {v}")
    return 0


def _demo(ns: argparse.Namespace) -> int:
    """A roll-out of the scripted controller: a GIF and the episode metrics."""
    from flockrl.baselines import PotentialFieldController
    from flockrl.envs.flocking import FlockingEnv
    from flockrl.evaluate import format_table, summarize
    from flockrl.render import record_episode
    from flockrl.rollout import run_episodes

    cfg = FlockingConfig(n_agents=ns.agents, n_obstacles=ns.obstacles)
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = record_episode(FlockingEnv(cfg), PotentialFieldController(cfg), out / "demo.gif", seed=ns.seed)
    print(f"wrote {out / 'demo.gif'}: {json.dumps(metrics)}")
    ep = run_episodes(FlockingEnv(cfg, num_envs=250), PotentialFieldController(cfg), 500, seed=ns.seed)
    print(format_table({"baseline (500 episodes)": summarize(ep)}))
    return 0


def _sweep(ns: argparse.Namespace) -> int:
    from flockrl.sweep import run_sweep

    if ns.resume is None and (ns.spec is None or ns.out is None):
        raise ValueError("flockrl sweep needs SWEEP.yaml and --out DIR, or --resume DIR")
    if ns.resume is not None and (ns.spec is not None or ns.out is not None):
        raise ValueError("flockrl sweep --resume DIR continues the spec saved in DIR: give no "
                         "SWEEP.yaml or --out with it (to extend a sweep: flockrl sweep "
                         "SWEEP.yaml --out DIR)")
    out = ns.resume if ns.resume is not None else ns.out
    if ns.dry_run:
        from flockrl.sweep import plan

        states = plan(ns.spec, out, resume=ns.resume is not None, only=ns.only)
        for t, state in states:
            print(f"{state:6s}  stage {t.stage + 1}  {t.name}")
        counts = {k: sum(s == k for _, s in states) for k in ("new", "resume", "longer", "done")}
        chosen = " selected by --only" if ns.only else ""
        longer = f"{counts['longer']} to train further, " if counts["longer"] else ""
        print(f"{len(states)} trials{chosen} in {Path(out) / 'trials'}: {counts['new']} new, "
              f"{counts['resume']} to resume, {longer}{counts['done']} done (nothing was run)")
        return 0
    dirs = run_sweep(ns.spec, out, max_concurrent=ns.max_concurrent, address=ns.address,
                     resume=ns.resume is not None, only=ns.only)
    print((Path(out) / "summary.md").read_text())
    print(f"{len(dirs)} trials in {Path(out) / 'trials'}")
    return 0


def _run(ns: argparse.Namespace) -> int:
    from flockrl.pipeline import main_job

    main_job(Path(ns.out), episodes=ns.episodes, seed=ns.seed)
    return 0


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommands' parsers of :func:`build_parser`'s parser, by name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def build_parser() -> argparse.ArgumentParser:
    from flockrl.run_config import TrainConfig

    p = argparse.ArgumentParser(prog="flockrl", description="MATD3 / MADDPG for UAV flocking")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train MATD3 or MADDPG into a run folder",
                       description="Train. Every TrainConfig and FlockingConfig field is a flag.")
    t.add_argument("--preset", help="paper-matd3, paper-maddpg or quick")
    t.add_argument("--config", help="a config.yaml of an earlier run to start from")
    t.add_argument("--out", help="run folder (default runs/ALGO-sSEED)")
    t.add_argument("--resume", metavar="RUN_DIR",
                   help="continue a run from its last checkpoint (with --device, on another "
                   "device; with --episodes N, to N episodes in all: a finished run trains further)")
    _add_dataclass_flags(t, TrainConfig, "t_")  # --[no-]per, --[no-]share-params among them
    _add_dataclass_flags(t, FlockingConfig, "e_")
    t.set_defaults(func=_train)

    e = sub.add_parser("evaluate", help="evaluate a run (or the baseline / random) on held-out seeds")
    e.add_argument("run_dir", nargs="?")
    e.add_argument("--policy", default="learned", choices=["learned", "baseline", "random"])
    e.add_argument("--episodes", type=int, default=1000)
    e.add_argument("--seed", type=int, default=10_000)
    e.add_argument("--agents", type=int)
    e.add_argument("--obstacles", type=int)
    e.add_argument("--device", default="cpu")
    e.add_argument("--checkpoint", help="evaluate this checkpoint of the run instead of its final one: "
                   "a file, or a name in its checkpoints/ folder (best, latest, ep0050000)")
    e.add_argument("--onnx", help="evaluate a model written by flockrl export (alone, in the env "
                   "its metadata names; written only where --out says)")
    e.add_argument("--trust-env", action="store_true",
                   help="with --onnx: import the env class the file names even where it is not "
                        "one of flockrl's (importing a module runs its code)")
    e.add_argument("--out", help="where to write the JSON (default RUN_DIR/eval*.json, and "
                   "RUN_DIR/eval_best.json for --checkpoint best; with another --checkpoint, "
                   "written only where --out says; with --agents / --obstacles other than the "
                   "run's, the default name says so: eval_obstacles20.json)")
    e.set_defaults(func=_evaluate)

    r = sub.add_parser("report", help="figures and report.md from run folders")
    r.add_argument("runs", nargs="+", help="run folders, sweep folders or folders of runs")
    r.add_argument("--out", default="report")
    r.add_argument("--episodes", type=int, default=1000, help="evaluation episodes per run")
    r.add_argument("--no-gif", action="store_true")
    r.add_argument("--by", default="algo", help=BY_HELP)
    r.add_argument("--paired", action="store_true", help=PAIRED_HELP)
    r.set_defaults(func=_report)

    c = sub.add_parser("compare", help="groups of runs side by side over seeds, from their eval.json",
                       description="Run folders, sweep folders or folders of runs: the mean over "
                       "seeds of each group with its t-interval and, for groups that differ only "
                       "in the algorithm (or the fields of --by), seed against seed (probability "
                       "of improvement and p-value). Reads the evaluations the runs have; "
                       "evaluates nothing.")
    c.add_argument("paths", nargs="+")
    c.add_argument("--metrics", help="comma-separated metrics of eval.json, or critic_bias (Q - "
                   "Monte Carlo return from bias.csv, its last quarter; nearer zero is better) "
                   "(default: success_rate,in_formation_rate,collisions_per_1000,"
                   "obstacle_hits_per_1000,return; return,episode_length when every run is on a "
                   "PettingZoo env)")
    c.add_argument("--best", action="store_true",
                   help="the best validated policies (eval_best.json) instead of the final ones")
    c.add_argument("--by", default="algo", help=BY_HELP)
    c.add_argument("--paired", action="store_true", help=PAIRED_HELP)
    c.set_defaults(func=_compare)

    g = sub.add_parser("render", help="write a GIF of one evaluation episode")
    g.add_argument("run_dir", nargs="?")
    g.add_argument("--policy", default="learned", choices=["learned", "baseline", "random"])
    g.add_argument("--out", default="flock.gif")
    g.add_argument("--seed", type=int, default=10_000)
    g.add_argument("--agents", type=int)
    g.add_argument("--obstacles", type=int)
    g.add_argument("--checkpoint", help="render this checkpoint of the run instead of its final one "
                   "(a file, or a name in its checkpoints/ folder: best, latest, ep0050000)")
    g.set_defaults(func=_render)

    d = sub.add_parser("demo", help="scripted-controller roll-out: GIF + metrics")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--agents", type=int, default=5)
    d.add_argument("--obstacles", type=int, default=10)
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_demo)

    w = sub.add_parser("sweep", help="multi-seed / hyper-parameter sweep on Ray Tune")
    w.add_argument("spec", nargs="?", help="sweep YAML (see sweeps/)")
    w.add_argument("--out", help="sweep folder, e.g. sweeps/NAME")
    w.add_argument("--resume", metavar="SWEEP_DIR", help="continue an interrupted sweep")
    w.add_argument("--max-concurrent", type=_positive_int, help="trials at once (default: as many as the "
                   "machine's or cluster's CPUs hold, one each; a CUDA trial also takes a GPU)")
    w.add_argument("--address", help="Ray cluster, e.g. ray://HOST:10001 (default: RAY_ADDRESS, else a Ray "
                   "started for this sweep); --out must then be shared storage, at the same "
                   "absolute path on this machine and every node")
    w.add_argument("--dry-run", action="store_true",
                   help="list the trials and which are new, to resume or done; run nothing")
    w.add_argument("--only", action="append", metavar="PATTERN",
                   help="run only the trials whose names match this shell pattern (repeatable), "
                        "with the earlier stages they start from, e.g. --only '*-s1'")
    w.set_defaults(func=_sweep)

    x = sub.add_parser("export", help="the run's actors as an ONNX model for deployment",
                       description="Write the run's deterministic policy, obs (B, N, O) -> actions "
                       "(B, N, A), as ONNX, verified in onnxruntime (needs the [export] extra).")
    x.add_argument("run_dir")
    x.add_argument("--out", help="the .onnx file (default RUN_DIR/policy.onnx)")
    x.add_argument("--checkpoint", help="export this checkpoint of the run instead of its final one "
                   "(a file, or a name in its checkpoints/ folder: best, latest, ep0050000)")
    x.set_defaults(func=_export)

    st = sub.add_parser("status", help="where runs stand: episodes, finished or not, speed, time left",
                        description="Run folders, sweep folders (their trials; those not started yet "
                                    "are listed as pending) or folders of runs.")
    st.add_argument("paths", nargs="+")
    st.add_argument("--json", action="store_true", help="one JSON object per run instead of a table")
    st.set_defaults(func=_status)

    sy = sub.add_parser("system", help="this machine: versions, CPU or GPU, the kernels picked",
                        description="What training records in a run folder's system.json, for "
                                    "this machine (FLOCKRL_NARROW_MATMUL and FLOCKRL_FP32_MATMUL "
                                    "applied); worth pasting into a bug report.")
    sy.add_argument("--device", default="cpu")
    sy.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    sy.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    sy.set_defaults(func=_system)

    m = sub.add_parser("run", help="the main job: quick MATD3 + MADDPG, evaluation, report")
    m.add_argument("--out", default="runs/main")
    m.add_argument("--episodes", type=int, default=None, help="episodes per algorithm (default: the quick preset)")
    m.add_argument("--seed", type=int, default=0)
    m.set_defaults(func=_run)
    # no shortened flags: with about 90 of them, '--noise 0.3' would quietly set noise_std
    for parser in (p, *sub.choices.values()):
        parser.allow_abbrev = False
    return p


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      file: Any = None, line: str | None = None) -> None:
    """The CLI's warnings, one line each (``flockrl: warning: ...``), without a source path."""
    print(f"flockrl: warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    import warnings

    parser = build_parser()
    ns, extra = parser.parse_known_args(argv)
    if extra:  # said by the subcommand, with its own usage (not the top-level one)
        _subcommands(parser)[ns.command].error(f"unrecognized arguments: {' '.join(extra)}")
    if ns.command == "render" and ns.run_dir is None and ns.policy == "learned":
        ns.policy = "baseline"
    try:
        with warnings.catch_warnings():  # restores the caller's warning display afterwards
            warnings.showwarning = _one_line_warning
            return int(ns.func(ns))
    except (ValueError, FileNotFoundError, MemoryError) as exc:
        print(f"flockrl {ns.command}: error: {exc}", file=sys.stderr)
        return 2
    except FloatingPointError as exc:  # a diverged loss: the trainer's message says what is kept
        print(f"flockrl {ns.command}: stopped: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a full disk, a folder without write permission: the file and why
        print(f"flockrl {ns.command}: error: {exc.strerror or exc}"
              + (f": {exc.filename}" if exc.filename else ""), file=sys.stderr)
        return 1
    except Exception as exc:
        from flockrl.sweep import TrialsFailed  # Ray's traceback is in each trial's error file

        if not isinstance(exc, TrialsFailed):
            raise
        print(f"flockrl {ns.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        print(f"flockrl {ns.command}: {exc}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
