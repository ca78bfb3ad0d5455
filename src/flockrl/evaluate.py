"""Evaluation of a trained policy, the scripted baseline or random actions on held-out seeds.

Every metric is reported as a mean with a 95% percentile-bootstrap confidence interval over
episodes. Event rates are per 1000 episodes, counted as the paper counts them: an agent pair
or agent-obstacle pair entering its critical zone, a formation link breaking.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path
from typing import Any

import torch

from flockrl.algos import MATD3, make_learner
from flockrl.baselines import PotentialFieldController, RandomController
from flockrl.config import FlockingConfig
from flockrl.devices import check_device
from flockrl.envs.flocking import FlockingEnv
from flockrl.envs.spec import flocking_class
from flockrl.rng import stream_seed
from flockrl.rollout import Policy, run_episodes, whole_episodes
from flockrl.run_config import TrainConfig, learner_overrides, load_run_config
from flockrl.runlog import (
    CHECKPOINT_KEYS,
    atomic_write_bytes,
    load_checkpoint,
    named_checkpoint,
    run_checkpoint,
)
from flockrl.stats import format_interval

EVAL_KEYS = ("success_rate", "in_formation_rate", "final_slot_distance", "collisions_per_1000",
             "obstacle_hits_per_1000", "lost_links_per_1000", "episodes_with_collision",
             "episodes_with_obstacle_hit", "return", "reward_goal", "reward_comm",
             "reward_obstacle", "reward_separation")


BOOT_BLOCK = 2**24
"""Indices drawn at a time by :func:`bootstrap_ci` (128 MB of int64)."""


def bootstrap_ci(x: torch.Tensor, n_boot: int = 2000, level: float = 0.95, seed: int = 0
                 ) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``x`` (1-D).

    The resamples are drawn a block of rows at a time (at most about 2**24 indices, 128 MB),
    the same numbers as one (n_boot, n) draw, so 100,000 episodes need no 3 GB of indices."""
    x = x.double().flatten().cpu()
    if x.numel() < 2:
        v = float(x.mean()) if x.numel() else float("nan")
        return v, v
    g = torch.Generator().manual_seed(seed)
    rows = max(1, BOOT_BLOCK // x.numel())
    means = torch.cat([x[torch.randint(0, x.numel(), (min(rows, n_boot - i), x.numel()), generator=g)].mean(1)
                       for i in range(0, n_boot, rows)])
    lo, hi = torch.quantile(means, torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64))
    return float(lo), float(hi)


def summarize(ep: dict[str, torch.Tensor], seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per-episode metrics (from :func:`flockrl.rollout.run_episodes`) -> eval.json entries."""
    per_ep = {
        "success_rate": ep["success"],
        "in_formation_rate": ep["in_formation"],
        "final_slot_distance": ep["final_slot_distance"],
        "collisions_per_1000": ep["collisions"] * 1000,
        "obstacle_hits_per_1000": ep["obstacle_hits"] * 1000,
        "lost_links_per_1000": ep["lost_links"] * 1000,
        "episodes_with_collision": (ep["collisions"] > 0).float(),
        "episodes_with_obstacle_hit": (ep["obstacle_hits"] > 0).float(),
        "return": ep["return"],
        "reward_goal": ep["reward_goal"],
        "reward_comm": ep["reward_comm"],
        "reward_obstacle": ep["reward_obstacle"],
        "reward_separation": ep["reward_separation"],
    }
    out = {}
    for k in EVAL_KEYS:
        v = per_ep[k].double()
        lo, hi = bootstrap_ci(v, seed=seed)
        out[k] = {"mean": float(v.mean()), "ci95": [lo, hi]}
    return out


def env_class_of(env: str, run: Path | str | None = None,
                 command: str = "flockrl evaluate") -> type[FlockingEnv]:
    """The flocking env class a run's ``TrainConfig.env`` names: FlockingEnv, or the subclass
    ``'module:Class'`` names. ValueError (naming the ``run`` folder when given, and the
    ``command`` that needs the flocking env) for a PettingZoo env, or for a class that cannot be
    imported here."""
    where = f"{run}: " if run is not None else ""
    try:
        cls = flocking_class(env)
    except ValueError as exc:
        raise ValueError(f"{where}{exc}") from None
    if cls is None:
        raise ValueError(f"{where}trained on {env!r}; {command} works on the flocking env "
                         "(or a subclass of it); a PettingZoo run trains, exports, and is "
                         "evaluated on its return by flockrl evaluate")
    return cls


def on_pettingzoo(env: str) -> bool:
    """Whether a run's ``TrainConfig.env`` names a PettingZoo factory (not the flocking env or a
    subclass); ValueError where it cannot be imported here."""
    return flocking_class(env) is None


def run_env_class(run_dir: Path | str, command: str = "flockrl evaluate") -> type[FlockingEnv]:
    """The flocking env class a run folder trained on (see :func:`env_class_of`)."""
    return env_class_of(load_run_config(Path(run_dir))[0].env, run_dir, command)


def load_learner(run_dir: Path | str, checkpoint: Path | str | None = None, device: str = "cpu"
                 ) -> tuple[MATD3, FlockingConfig, Path, dict[str, Any]]:
    """The learner of a run folder, from ``checkpoint`` or else ``checkpoints/final.pt`` (else
    ``latest.pt``); also the checkpoint's path and its counters (episodes, env_steps, updates)."""
    cfg, env_cfg = load_run_config(Path(run_dir))
    return _load_learner(Path(run_dir), cfg, env_cfg, checkpoint, device)


def _load_learner(run_dir: Path, cfg: TrainConfig, env_cfg: FlockingConfig,
                  checkpoint: Path | str | None, device: str
                  ) -> tuple[MATD3, FlockingConfig, Path, dict[str, Any]]:
    """:func:`load_learner` for a run whose config is already loaded."""
    env_class_of(cfg.env, run_dir)  # refuses a run on another env
    learner = make_learner(cfg.algo, env_cfg.n_agents, env_cfg.obs_dim, 2, device, **learner_overrides(cfg))
    path, counters = restore_learner(learner, run_dir, checkpoint)
    return learner, env_cfg, path, counters


def restore_learner(learner: MATD3, run_dir: Path | str, checkpoint: Path | str | None = None
                    ) -> tuple[Path, dict[str, int]]:
    """Load ``checkpoint`` (default: the run folder's final, else latest; a bare name such as
    ``best`` is ``checkpoints/best.pt``, :func:`flockrl.runlog.named_checkpoint`) into ``learner``;
    returns its path and training counters (episodes, env_steps, updates). ValueError naming
    the file when it does not fit the learner."""
    path = run_checkpoint(run_dir) if checkpoint is None else named_checkpoint(run_dir, checkpoint)
    ck = load_checkpoint(path, map_location=learner.device, require=CHECKPOINT_KEYS)
    try:
        learner.load_state_dict(ck["learner"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise ValueError(f"checkpoint {path} does not match the run's config: {exc}") from exc
    counters = {k: int(v) for k, v in ck.get("counters", {}).items()
                if k in ("episodes", "env_steps", "updates")}
    return path, counters


def with_counts(env_cfg: FlockingConfig, n_agents: int | None, n_obstacles: int | None,
                learned: bool) -> FlockingConfig:
    """``env_cfg`` with other agent / obstacle counts; refused for a learned policy whose
    observation size would change (it depends on N, and on M unless the policy observes a fixed
    number of obstacles, ``observed_obstacles``; shared parameters or not)."""
    changes = {k: v for k, v in (("n_agents", n_agents), ("n_obstacles", n_obstacles)) if v is not None}
    if not changes:
        return env_cfg
    if env_cfg.observed_obstacles > changes.get("n_obstacles", env_cfg.n_obstacles):
        raise ValueError(f"cannot run this policy with {changes}: it observes the "
                         f"{env_cfg.observed_obstacles} nearest obstacles (observed_obstacles)")
    new_cfg = env_cfg.replace(**changes)
    if learned and new_cfg.obs_dim != env_cfg.obs_dim:
        raise ValueError(
            f"cannot run this policy with {changes}: it was trained with "
            f"n_agents={env_cfg.n_agents}, n_obstacles={env_cfg.n_obstacles}, and the "
            f"observation size depends on both ({env_cfg.obs_dim} -> {new_cfg.obs_dim}); "
            "parameter sharing shares weights across agents but not across observation sizes; "
            "a policy trained with observed_obstacles=K runs with any M >= K")
    return new_cfg


def make_policy(kind: str, env_cfg: FlockingConfig, learner: MATD3 | None = None, seed: int = 0,
                device: str = "cpu") -> Policy:
    if kind == "learned":
        assert learner is not None
        return learner.act
    if kind == "baseline":
        return PotentialFieldController(env_cfg, device=device)
    if kind == "random":
        # its own stream: seeded with the evaluation seed itself, its actions were the numbers
        # that drew the evaluation worlds (env.reset(seed=seed)) over again
        return RandomController(seed=stream_seed(seed, "random_policy"))
    raise ValueError(f"policy must be 'learned', 'baseline' or 'random', got {kind!r}")


def evaluate(run_dir: Path | str | None = None, policy: str = "learned", episodes: int = 1000,
             seed: int = 10_000, n_agents: int | None = None, n_obstacles: int | None = None,
             env_cfg: FlockingConfig | None = None, num_envs: int = 500, device: str = "cpu",
             out: Path | str | None = None, checkpoint: Path | str | None = None,
             env_class: type[FlockingEnv] | None = None, onnx: Path | str | None = None,
             trust_env: bool = False) -> dict[str, Any]:
    """Evaluate a policy; writes ``eval.json`` (into ``out`` or the run folder) and returns it.

    ``policy='learned'`` needs ``run_dir``; 'baseline' and 'random' use ``env_cfg`` (or the
    run's env config). Evaluation seeds start at ``seed``, an int in [0, 2**63) (training's
    worlds come from hashed seeds, :func:`flockrl.rng.stream_seed`, and validation's from
    ``val_seed``). ValueError for a device that is not here, ``episodes`` < 1 or a bad seed.
    ``checkpoint`` picks another checkpoint of the run (a file, or a name in its checkpoints/
    folder such as ``best`` or ``ep0050000``); the result then records its path and training
    counters, and is not written into the run folder unless ``out`` says so, except that
    ``best.pt``'s goes to ``eval_best.json`` there, as a sweep writes it. With other
    ``n_agents`` / ``n_obstacles`` than the run's, the default file names them
    (``eval_obstacles20.json``): ``eval.json`` stays the run's own result, which reports,
    ``compare`` and sweeps read. The returned dict's ``file`` says where it was written. The episodes run in ``env_class``,
    by default the run's (FlockingEnv or the subclass its config names; FlockingEnv without
    a run).

    Every episode runs its ``max_steps``, as validation runs them: ``terminate_on_success``
    is turned off (and recorded so in the result's ``env``), and success is judged at the last
    step.

    ``onnx`` evaluates a model written by ``flockrl export`` instead, alone (no run folder): in
    onnxruntime, in the env class and config its metadata names (``env_cfg``, ``n_agents`` and
    ``n_obstacles`` as for a learned policy); the result is written only where ``out`` says.
    An env class outside flockrl is imported only with ``trust_env`` (:class:`OnnxPolicy`).

    A run trained on a PettingZoo env is evaluated in that env, on its return, episode length
    and each agent's return (:mod:`flockrl.pettingzoo_eval`), with policy 'learned' or
    'random', into the same default files; other agent or obstacle counts, ``env_cfg`` and
    ``env_class`` are refused for it.
    """
    check_device(device, "--device")
    for name, value, low in (("--episodes", episodes, 1), ("--seed", seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}: must be an int >= {low}, got {value!r}")
    if seed >= 2**63:
        raise ValueError(f"--seed: must be below 2**63, got {seed}")
    learner = None
    pol: Policy | None = None
    trained: dict[str, Any] = {}
    run_class: type[FlockingEnv] = FlockingEnv
    if checkpoint is not None and (run_dir is None or policy != "learned"):
        raise ValueError("a checkpoint is evaluated with policy 'learned' and its run folder")
    if onnx is not None:
        if run_dir is not None or policy != "learned":
            raise ValueError("an ONNX model is evaluated alone: no run folder, policy or checkpoint")
        from flockrl.export import OnnxPolicy

        pol = deployed = OnnxPolicy(onnx, trust_env=trust_env)
        if deployed.pettingzoo:
            _refuse_another_world(f"{onnx}: a model of a run on", deployed.env_spec,
                                  env_cfg, env_class, n_agents, n_obstacles)
            return _evaluate_onnx_pettingzoo(deployed, episodes, seed, num_envs, out)
        assert deployed.env_config is not None and deployed.env_class is not None
        env_cfg, run_class, policy = env_cfg or deployed.env_config, deployed.env_class, "onnx"
        trained = {"onnx": str(onnx), "trained": json.loads(deployed.metadata.get("flockrl.trained", "{}"))}
    if run_dir is not None:
        run_cfg, run_env = load_run_config(Path(run_dir))
        if on_pettingzoo(run_cfg.env) and onnx is None:
            _refuse_another_world(f"{run_dir}: trained on", run_cfg.env,
                                  env_cfg, env_class, n_agents, n_obstacles)
            return _evaluate_pettingzoo(Path(run_dir), run_cfg, policy, episodes, seed, num_envs,
                                        device, out, checkpoint)
        run_class = env_class_of(run_cfg.env, run_dir)  # the run's reward, for every policy
        if policy == "learned":
            learner, _, ck_path, counters = _load_learner(Path(run_dir), run_cfg, run_env, checkpoint,
                                                          device)
            trained = {"checkpoint": str(ck_path), "trained": counters}
        env_cfg = env_cfg or run_env
    learned = learner is not None or pol is not None
    env_cfg = with_counts(env_cfg or FlockingConfig(), n_agents, n_obstacles, learned=learned)
    if policy == "learned" and learner is None:
        raise ValueError("policy 'learned' needs a run folder")
    if pol is None:
        pol = make_policy(policy, env_cfg, learner, seed=seed, device=device)
    # whole episodes of max_steps, as validation runs them: success is judged at the last step
    ran = whole_episodes(env_cfg)
    env = (env_class or run_class)(ran, num_envs=min(num_envs, episodes), device=device)
    ep = run_episodes(env, pol, episodes, seed=seed)
    result: dict[str, Any] = summarize(ep, seed=seed)
    result.update(episodes=episodes, seed=seed, policy=policy,
                  run=str(run_dir) if run_dir is not None else None, env=dataclasses.asdict(ran),
                  **trained)
    if out is None and run_dir is not None:
        counts = _counts_suffix(env_cfg, run_env) if env_class in (None, run_class) else None
        if counts is not None:
            out = _default_out(Path(run_dir), policy, checkpoint, counts)
    return _written(result, out)


def _default_out(run_dir: Path, policy: str, checkpoint: Path | str | None, counts: str = ""
                 ) -> Path | None:
    """Where an evaluation of a run folder goes unless ``--out`` says: ``eval{counts}.json`` for
    its final policy, ``eval_{policy}{counts}.json`` for another policy, ``eval_best{counts}.json``
    for best.pt (as a sweep writes it), nowhere for another checkpoint."""
    if checkpoint is None:
        return run_dir / (("eval" if policy == "learned" else f"eval_{policy}") + counts + ".json")
    if named_checkpoint(run_dir, checkpoint).resolve() == (run_dir / "checkpoints" / "best.pt").resolve():
        return run_dir / f"eval_best{counts}.json"
    return None


def _written(result: dict[str, Any], out: Path | str | None) -> dict[str, Any]:
    """``result`` written to ``out`` (atomically; nothing for None), with ``file`` added."""
    if out is not None:
        _say_what_is_replaced(Path(out), result)
        atomic_write_bytes(Path(out), json.dumps(result, indent=2).encode())
        result["file"] = str(out)  # where it went (not in the file itself)
    return result


def _refuse_another_world(what: str, env: str, *changes: Any) -> None:
    """ValueError unless every one of ``changes`` (env config, env class, agent and obstacle
    counts) is None: a PettingZoo run, or its model, is evaluated in the world it trained in."""
    if any(c is not None for c in changes):
        raise ValueError(f"{what} the PettingZoo env {env!r}, which is evaluated as it trained: "
                         "no other agent or obstacle counts, env config or env class")


def _pettingzoo_worlds(num_envs: int, episodes: int) -> int:
    """Worlds of a PettingZoo evaluation: each is a Python env stepped in turn, so a few dozen
    at most, and never more than there are episodes."""
    return max(1, min(num_envs, episodes, 32))


def _evaluate_pettingzoo(run_dir: Path, cfg: TrainConfig, policy: str, episodes: int, seed: int,
                         num_envs: int, device: str, out: Path | str | None,
                         checkpoint: Path | str | None) -> dict[str, Any]:
    """:func:`evaluate` of a run on a PettingZoo env (:mod:`flockrl.pettingzoo_eval`): the final
    policy (or ``checkpoint``) or random actions, in worlds built as the run built them."""
    from flockrl.pettingzoo_eval import UniformPolicy, run_seeded_episodes, summarize_returns
    from flockrl.train import make_env

    if policy not in ("learned", "random"):
        raise ValueError(f"{run_dir}: trained on the PettingZoo env {cfg.env!r}, which has no "
                         f"scripted controller: policy must be 'learned' or 'random', got {policy!r}")
    with make_env(dataclasses.replace(cfg, num_envs=_pettingzoo_worlds(num_envs, episodes),
                                      device="cpu"), FlockingConfig()) as env:
        trained: dict[str, Any] = {}
        if policy == "learned":
            learner = make_learner(cfg.algo, env.n_agents, env.obs_dim, env.act_dim, device,
                                   **learner_overrides(cfg))
            ck_path, counters = restore_learner(learner, run_dir, checkpoint)
            trained = {"checkpoint": str(ck_path), "trained": counters}
            pol: Policy = learner.act
        else:
            pol = UniformPolicy(env.act_dim, stream_seed(seed, "random_policy"))
        ep = run_seeded_episodes(env, pol, episodes, seed)
        result = summarize_returns(ep, env.agents, seed=seed)
    result.update(episodes=episodes, seed=seed, policy=policy, run=str(run_dir),
                  env={"env": cfg.env, "env_kwargs": cfg.env_kwargs}, **trained)
    return _written(result, out if out is not None else _default_out(run_dir, policy, checkpoint))


def _evaluate_onnx_pettingzoo(deployed: Any, episodes: int, seed: int, num_envs: int,
                              out: Path | str | None) -> dict[str, Any]:
    """:func:`evaluate` of an exported model of a run on a PettingZoo env (``deployed``, an
    :class:`~flockrl.export.OnnxPolicy`), in the env its metadata names, written only to
    ``out``. ValueError when that env's action Box is not the one the model was trained on."""
    from flockrl.envs.vector import PettingZooVecEnv, pettingzoo_factory
    from flockrl.pettingzoo_eval import run_seeded_episodes, summarize_returns

    with PettingZooVecEnv(pettingzoo_factory(deployed.env_spec, deployed.env_kwargs),
                          _pettingzoo_worlds(num_envs, episodes)) as env:
        shape = [deployed.metadata.get(f"flockrl.{k}") for k in ("n_agents", "obs_dim")]
        if shape != [str(env.n_agents), str(env.obs_dim)]:
            raise ValueError(f"{deployed.path}: the model takes {shape[0]} agents' observations of "
                             f"{shape[1]} values; {deployed.env_spec!r} now gives {env.n_agents} "
                             f"of {env.obs_dim}")
        if not (torch.equal(env.action_low, deployed.action_low)
                and torch.equal(env.action_high, deployed.action_high)):
            raise ValueError(f"{deployed.path}: {deployed.env_spec!r} now has the action bounds "
                             f"{env.action_low.tolist()} to {env.action_high.tolist()}, the model "
                             f"was trained on {deployed.action_low.tolist()} to "
                             f"{deployed.action_high.tolist()}")
        ep = run_seeded_episodes(env, deployed, episodes, seed)
        result = summarize_returns(ep, env.agents, seed=seed)
    result.update(episodes=episodes, seed=seed, policy="onnx", run=None,
                  env={"env": deployed.env_spec, "env_kwargs": deployed.env_kwargs},
                  onnx=str(deployed.path),
                  trained=json.loads(deployed.metadata.get("flockrl.trained", "{}")))
    return _written(result, out)


def _counts_suffix(env_cfg: FlockingConfig, run_env: FlockingConfig) -> str | None:
    """The part of a default evaluation file's name that says the episodes ran with other
    agent or obstacle counts than the run trained with (``""`` for its own env,
    ``"_obstacles20"``, ``"_agents9_obstacles3"``), or None for an env that differs otherwise
    (given through the Python API), whose evaluation goes only where ``out`` says.

    ``eval.json`` is what reports, ``compare`` and a sweep's summary read as the run's result,
    so an evaluation in another world never takes its name."""
    own = run_env.replace(n_agents=env_cfg.n_agents, n_obstacles=env_cfg.n_obstacles)
    if own != env_cfg:
        return None
    return "".join(f"_{name}{new}" for name, new, old in (
        ("agents", env_cfg.n_agents, run_env.n_agents),
        ("obstacles", env_cfg.n_obstacles, run_env.n_obstacles)) if new != old)


def _say_what_is_replaced(path: Path, new: dict[str, Any]) -> None:
    """Warn when ``path`` holds an evaluation on more episodes, or other seeds, than ``new``:
    a sweep's summary, ``compare`` and reports read the file, so a quick check written over a
    1000-episode evaluation changes what they say."""
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(old, dict):
        return
    before, seed = old.get("episodes"), old.get("seed")
    if isinstance(before, int) and (before > new["episodes"] or seed != new["seed"]):
        warnings.warn(f"{path}: replacing an evaluation of {before} episodes from seed {seed} "
                      f"with one of {new['episodes']} from seed {new['seed']} (--out writes "
                      "elsewhere)", UserWarning, stacklevel=3)


def metric_keys(result: dict[str, Any]) -> tuple[str, ...]:
    """The metrics an evaluation (an eval.json) holds: a PettingZoo run's
    (:data:`flockrl.pettingzoo_eval.PZ_EVAL_KEYS`, told by its ``return_per_agent``) or
    :data:`EVAL_KEYS`."""
    from flockrl.pettingzoo_eval import PZ_EVAL_KEYS

    return PZ_EVAL_KEYS if "return_per_agent" in result else EVAL_KEYS


def format_table(results: dict[str, dict[str, Any]], keys: tuple[str, ...] | None = None) -> str:
    """A Markdown table: one column per named result, one row per metric of ``keys`` (default:
    :data:`EVAL_KEYS`, or a PettingZoo run's keys where every result is one's)."""
    if keys is None:
        kinds = {metric_keys(r) for r in results.values()}
        keys = kinds.pop() if len(kinds) == 1 else EVAL_KEYS
    names = list(results)
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in keys:
        cells = []
        for n in names:
            v = results[n][k]
            cells.append(format_interval(v["mean"], *v["ci95"]))
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
