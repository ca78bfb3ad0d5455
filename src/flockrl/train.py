"""Training loop: batched collection, per-agent prioritized replay, MATD3/MADDPG updates.

``train(config, out_dir)`` runs one experiment into a run folder (see :mod:`flockrl.runlog`);
``train(..., resume=True)`` continues it from its last checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import shutil
import signal
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Self

import torch
import yaml

from flockrl.algos import MATD3, make_learner
from flockrl.bias import bias_tail, measure_bias, measure_bias_pettingzoo
from flockrl.buffers import ReplayBuffer
from flockrl.config import FlockingConfig
from flockrl.devices import check_device
from flockrl.envs.flocking import PARTS, FlockingEnv
from flockrl.envs.spec import flocking_class
from flockrl.envs.vector import PettingZooVecEnv, close_env, longer_episodes, pettingzoo_factory
from flockrl.machine import machine_info, record_start, record_stop
from flockrl.rng import restore_generator, stream_seed
from flockrl.rollout import EPISODE_KEYS, episode_metrics, run_episodes, whole_episodes
from flockrl.run_config import (  # the run's config API, re-exported: flockrl.train.TrainConfig
    BEST_METRICS,
    LEGACY_DEFAULTS,
    PRESETS,
    TrainConfig,
    config_to_dict,
    learner_overrides,
    learning_starts,
    load_run_config,
    overridden_class_defaults,
    preset_values,
    resolve_config,
    validate_train_config,
)
from flockrl.runlog import (
    CHECKPOINT_KEYS,
    CsvLog,
    atomic_write_bytes,
    folder_lock,
    keep_copy,
    load_checkpoint,
    run_checkpoint,
    save_checkpoint,
)

__all__ = ["BEST_METRICS", "LEGACY_DEFAULTS", "METRIC_COLUMNS", "PRESETS", "UPDATE_STATS", "VAL_COLUMNS",
           "TrainConfig", "Trainer", "config_to_dict", "init_checkpoint_path", "learner_overrides",
           "load_run_config", "make_env", "measure_bias", "preset_values", "resolve_config",
           "train", "validate_train_config"]

METRIC_COLUMNS = ["episode", "env_steps", "reward_total", *(f"reward_{p}" for p in PARTS),
                  "collisions", "obstacle_hits", "lost_links", "agents_in_slot",
                  "final_slot_distance", "in_formation", "success"]
assert len(METRIC_COLUMNS) == 2 + len(EPISODE_KEYS)  # the same per-episode metrics, in order

UPDATE_STATS = ("critic_loss", "actor_loss", "q_mean", "target_mean", "target_spread")
"""The learner's per-agent statistics logged to updates.csv as ``<stat>_<agent>`` (every
``log_updates_every`` updates); :meth:`flockrl.algos.MATD3.update` documents each."""
VAL_COLUMNS = [*METRIC_COLUMNS, "best"]
"""val.csv: the training episodes and env steps at the validation, the means over the
validation episodes of metrics.csv's per-episode columns, and 1 where it made a new best.pt.
Validation episodes always run their max_steps (``terminate_on_success`` off, success judged at
the last step, as evaluation does), so with that option on they are not training's episodes."""


def per_beta(episode: int, episodes: int, start: tuple[int, float]) -> float:
    """PER's importance-sampling exponent at ``episode``: linear from ``start = (e0, beta)``
    to 1 at ``episodes``, then 1. A run starts at ``(0, per_beta0)``; a run extended at episode
    e goes on from its beta there (a finished run's is 1, and stays 1)."""
    e0, b0 = start
    frac = min(1.0, (episode - e0) / max(1, episodes - e0))
    return b0 + (1.0 - b0) * frac


def init_checkpoint_path(source: str | Path) -> Path:
    """The checkpoint :attr:`TrainConfig.init_from` names: a file, or a run folder's
    ``checkpoints/final.pt`` (else ``latest.pt``)."""
    path = Path(source)
    if path.is_dir():
        path = run_checkpoint(path)
    if not path.is_file():
        raise FileNotFoundError(f"TrainConfig.init_from: no checkpoint at {path}")
    return path


def make_env(cfg: TrainConfig, env_cfg: FlockingConfig) -> Any:
    """The batched env a run collects with (a FlockingEnv, a subclass of it named by
    ``cfg.env``, or a vectorised PettingZoo env)."""
    cls = flocking_class(cfg.env)
    if cls is not None:
        return cls(env_cfg, num_envs=cfg.num_envs, device=cfg.device, compile=cfg.compile_env)
    return PettingZooVecEnv(pettingzoo_factory(cfg.env, cfg.env_kwargs), cfg.num_envs, cfg.device)


class _StopFlag:
    """SIGINT/SIGTERM set a flag; the loop saves a checkpoint and returns."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> Self:
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread (e.g. a Ray worker thread)
                pass
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signum = signum

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


class Trainer:
    """Owns the env, learner, buffer and logs of one run folder."""

    def __init__(self, cfg: TrainConfig, env_cfg: FlockingConfig, out_dir: Path,
                 resume: bool = False) -> None:
        self.cfg, self.env_cfg, self.out = cfg, env_cfg, Path(out_dir)
        self.device = check_device(cfg.device, "TrainConfig.device")
        if resume and self._killed_before_its_first_checkpoint():
            warnings.warn(f"{self.out}: no checkpoint yet (the run was stopped before its first "
                          "one): it starts again from episode 0", RuntimeWarning, stacklevel=2)
            resume = False
        # every stream its own seed (flockrl.rng.stream_seed): the global RNG draws the networks
        torch.manual_seed(stream_seed(cfg.seed, "torch"))
        self.env = make_env(cfg, env_cfg)
        self.is_flocking = isinstance(self.env, FlockingEnv)
        self.n_agents, self.obs_dim, self.act_dim = self.env.n_agents, self.env.obs_dim, self.env.act_dim
        self.learner: MATD3 = make_learner(cfg.algo, self.n_agents, self.obs_dim, self.act_dim,
                                           self.device, **learner_overrides(cfg))
        self.buffer = ReplayBuffer(cfg.buffer_size, self.n_agents, self.obs_dim, self.act_dim,
                                   self.device, prioritized=cfg.per, alpha=cfg.per_alpha, eps=cfg.per_eps)
        self.warm_start = bool(cfg.init_from)  # the learner acts from the first step
        lost = overridden_class_defaults(cfg) if not resume else {}
        if lost:  # the run's config is the record; a class default it replaces is said
            warnings.warn(
                f"TrainConfig gives {cfg.algo}: " + ", ".join(
                    f"{k}={run!r} (its default_config says {own!r})" for k, (own, run) in lost.items())
                + "; the run's values are used and recorded in config.yaml: set them "
                "(--" + " --".join(k.replace('_', '-') for k in lost) + ") to train with the class's",
                UserWarning, stacklevel=2)
        if self.warm_start and not resume:  # a resume restores its own, warm-started, learner
            self._init_from(cfg.init_from)
        steps = env_cfg.max_steps if self.is_flocking else self.env.max_steps
        if steps is None and not cfg.learning_starts:
            raise ValueError(f"TrainConfig.learning_starts: env {cfg.env!r} states no episode length "
                             "(max_cycles or max_steps), so the default, batch_size x episode "
                             "length, is unknown: set learning_starts")
        self.learning_starts = learning_starts(cfg, steps or 1)  # buffer.size stops at buffer_size
        self._bias_env: Any = None  # a PettingZoo run's, built at the first measurement
        self._val_env: Any = None  # built at the first validation
        self._bias_make = None if self.is_flocking else self._longer_pettingzoo_env(steps)
        self.measures_bias = self.is_flocking or self._bias_make is not None
        # the first reset, before the run folder: an env that fails there leaves no run behind
        self.obs = self.env.reset(seed=stream_seed(cfg.seed, "env"))
        # The run folder is made only once the env and learner exist (and init_from is loaded),
        # so a config that fails there (a missing PettingZoo package, a bad value, a checkpoint
        # that does not fit) leaves no empty run behind.
        # which machine and kernels compute this stretch of the run (flockrl.machine); read here,
        # so a bad FLOCKRL_*_MATMUL variable fails before the run folder is made
        machine = machine_info(self.device, cfg.precision)
        self.out.mkdir(parents=True, exist_ok=True)
        # one process per run folder, from before anything in it is touched until run() ends
        # (close()): a second train or resume would clear it, or cut its logs back to its last
        # checkpoint and write the same episodes into them again
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(folder_lock(
            self.out, ".train.lock", "a flockrl train is running in this run folder (it holds "
            ".train.lock); wait for it or stop it (Ctrl+C saves a checkpoint), then resume"))
        try:
            self._open_folder(resume, machine)
        except BaseException:
            self._lock.close()
            self._close_envs()
            raise

    def _open_folder(self, resume: bool, machine: dict[str, Any]) -> None:
        """The run folder's side of ``__init__``, under the lock: cleared for a new run (or
        restored from its checkpoint), config.yaml, the counters and the logs."""
        cfg, env_cfg = self.cfg, self.env_cfg
        # what a kill in the middle of an atomic write left (a checkpoint with the replay buffer
        # can be GBs); only this process writes these files, and it holds the folder
        leftovers = [*(self.out / "checkpoints").glob(".*.pt.*.tmp"),
                     *(t for name in ("config.yaml", "system.json", "wall_time.txt")
                       for t in self.out.glob(f".{name}.*.tmp"))]
        for tmp in leftovers:
            tmp.unlink(missing_ok=True)
        if not resume:
            self._clear_for_a_new_run()
        # the length the run had until now (a resume may give another: an extension)
        recorded = self._recorded_episodes() if resume else cfg.episodes
        self.explore_gen = torch.Generator(self.device).manual_seed(stream_seed(cfg.seed, "explore"))
        self.sample_gen = torch.Generator(self.device).manual_seed(stream_seed(cfg.seed, "sample"))
        self.bias_every = cfg.bias_every or max(1, cfg.episodes // 20)
        self.episodes = self.env_steps = self.updates = self.pending = 0
        # where PER's beta anneals from, (episode, beta): (0, beta0) unless the run was extended
        self.beta_from: tuple[int, float] = (0, cfg.per_beta0)
        self.next_bias = self.bias_every
        self.validating = cfg.val_episodes > 0
        self.val_every = cfg.val_every or max(1, cfg.episodes // 20)
        self.next_val, self.last_val = self.val_every, -1
        # a PettingZoo env measures only the return (TrainConfig.val_every)
        self.best_metric = cfg.best_metric if self.is_flocking else "reward_total"
        self.best: dict[str, Any] | None = None  # {"episode": e, "score": [metric, return]}
        self.wall_before = 0.0  # seconds of training before this start (from the checkpoint)
        extended = False
        if resume:  # before config.yaml is rewritten: a checkpoint that cannot go on changes nothing
            extended = self._restore(recorded)
        self._open_logs(resume)
        self.t_start = time.perf_counter()
        if extended:  # the checkpoint says its new schedule before config.yaml does
            self._extend()
        atomic_write_bytes(self.out / "config.yaml",
                           yaml.safe_dump(config_to_dict(cfg, env_cfg), sort_keys=False).encode())
        record_start(self.out / "system.json", self.episodes, machine)

    def _recorded_episodes(self) -> int:
        """The ``episodes`` of the run's config.yaml as it was before this start: the schedule
        of a checkpoint from before checkpoints recorded their own (``schedule_episodes``)."""
        try:
            return int(yaml.safe_load((self.out / "config.yaml").read_text())["train"]["episodes"])
        except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
            return self.cfg.episodes

    def _extend(self) -> None:
        """Make the run folder one of a longer (or shorter) run: a finished run's ``final.pt``
        becomes the checkpoint of the episode it was written at (or goes, where
        ``keep_checkpoints`` kept that checkpoint already), and ``latest.pt`` is saved at once
        with the new schedule, so a kill before the next checkpoint resumes the extension."""
        ck = self.out / "checkpoints"
        final, kept = ck / "final.pt", ck / f"ep{self.episodes:07d}.pt"
        if final.is_file():
            if kept.is_file():
                final.unlink()  # the same policy, kept under the episode's name
            else:
                final.replace(kept)
        self.save("latest")

    def _killed_before_its_first_checkpoint(self) -> bool:
        """A run folder with its config.yaml and logs but nothing a run holds (no checkpoint
        to resume from: the first comes after ``checkpoint_every`` episodes, 5000 in the paper
        presets)."""
        return (self.out / "config.yaml").is_file() and not self._held_by_a_run()

    def _held_by_a_run(self) -> list[str]:
        """What in the folder only a run that got somewhere leaves: its checkpoints (but
        ``best.pt``, which a validation writes before the first checkpoint) and evaluations."""
        return sorted({*(p.name for p in (self.out / "checkpoints").glob("*.pt") if p.name != "best.pt"),
                       *(p.name for p in self.out.glob("eval*.json"))})

    # what a run killed before its first checkpoint leaves, and a new run in its folder replaces
    _LEFTOVERS = ("checkpoints/best.pt", "tb", "system.json", "wall_time.txt", "val.csv")

    def _clear_for_a_new_run(self) -> None:
        """A new run may not start in a folder that holds a run (a checkpoint, an evaluation):
        it would replace that run's logs and leave its ``best.pt`` and ``eval.json`` to be read
        as this run's. What a flockrl run killed before its first checkpoint left there is
        removed (its logs are rewritten anyway)."""
        held = self._held_by_a_run()
        if held:
            raise ValueError(f"{self.out} already holds a run ({', '.join(held)}): resume it with "
                             f"--resume {self.out}, or pick another output folder")
        if not (self.out / "config.yaml").is_file():
            return  # not a run folder: nothing of ours to clear
        for name in self._LEFTOVERS:
            path = self.out / name
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)

    def wall_seconds(self) -> float:
        """Seconds of training of the run so far, summed over its starts (a stretch after the
        last checkpoint that a kill cut off, and that the resume redid, is not counted)."""
        return self.wall_before + time.perf_counter() - self.t_start

    # ------------------------------------------------------------------ logs and checkpoints
    def _open_logs(self, resume: bool) -> None:
        lim = self.episodes if resume else None
        key = "episode" if resume else None
        self.metrics = CsvLog(self.out / "metrics.csv", METRIC_COLUMNS, key, lim)
        if resume and self.metrics.kept_rows != self.episodes:  # rows lost to an edit or a disk
            warnings.warn(
                f"{self.out / 'metrics.csv'} holds {self.metrics.kept_rows} of the "
                f"{self.episodes} episodes the checkpoint counts; the run goes on, and its log "
                "lacks the others", RuntimeWarning, stacklevel=2)
        n = self.n_agents
        ucols = ["update", "env_steps", "episode"] + [
            f"{k}_{i}" for k in UPDATE_STATS for i in range(n)]
        # keyed by update: the updates after a checkpoint and before the next episode ends carry
        # the checkpoint's episode number too, and would be logged twice by keying on it
        self.update_log = CsvLog(self.out / "updates.csv", ucols, "update" if resume else None,
                                 self.updates if resume else None)
        bcols = ["episode", "env_steps"] + [f"{k}_{i}" for k in ("q", "q_min", "mc_return", "bias")
                                            for i in range(n)]
        self.bias_log = CsvLog(self.out / "bias.csv", bcols, key, lim)
        self.logs = [self.metrics, self.update_log, self.bias_log]
        if self.validating:
            self.val_log = CsvLog(self.out / "val.csv", VAL_COLUMNS, key, lim)
            self.logs.append(self.val_log)
        self.tb = None
        if self.cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # every tag steps on env steps (as CleanRL logs): on a resume, what a killed process
            # logged after the checkpoint is purged whatever the tag
            self.tb = SummaryWriter(str(self.out / "tb"),
                                    purge_step=self.env_steps + 1 if resume else None)

    def _payload(self, with_buffer: bool = True) -> dict[str, Any]:
        payload: dict[str, Any] = {
            "format": 1,
            "algo": self.cfg.algo,
            "learner": self.learner.state_dict(),
            "counters": {"episodes": self.episodes, "env_steps": self.env_steps,
                         "updates": self.updates, "pending": self.pending, "next_bias": self.next_bias,
                         "last_val": self.last_val, "wall_s": self.wall_seconds(),
                         "schedule_episodes": self.cfg.episodes, "beta_from": list(self.beta_from)},
            "rng": {"torch": torch.get_rng_state(), "explore": self.explore_gen.get_state(),
                    "sample": self.sample_gen.get_state()},
            "obs": self.obs,
        }
        if self.is_flocking:
            payload["env"] = self.env.state_dict()
        if self.best is not None:
            payload["best"] = self.best
        if self.cfg.checkpoint_buffer and with_buffer:
            payload["buffer"] = self.buffer.state_dict()
        return payload

    def save(self, name: str = "latest") -> Path:
        """Flush the logs, then write ``checkpoints/<name>.pt`` atomically. ``best.pt`` never
        holds the replay buffer (``checkpoint_buffer``): it is for evaluation, not resuming,
        and may be written many times."""
        for log in self.logs:
            log.flush()
        if self.tb is not None:
            self.tb.flush()
        path = self.out / "checkpoints" / f"{name}.pt"
        save_checkpoint(path, self._payload(with_buffer=name != "best"))
        return path

    def _restore(self, recorded: int) -> bool:
        """Restore from ``latest.pt``; whether the run goes on to another number of episodes
        than its checkpoint was trained towards (``recorded``: config.yaml's, for a checkpoint
        that does not say)."""
        path = self.out / "checkpoints" / "latest.pt"
        try:
            return self._restore_from(load_checkpoint(path, map_location=self.device,
                                                      require=CHECKPOINT_KEYS), recorded)
        except KeyError as exc:  # a checkpoint of another version, or edited
            raise ValueError(f"cannot resume from {path}: it holds no {exc}") from None
        except ValueError as exc:
            if str(path) in str(exc):
                raise
            raise ValueError(f"cannot resume from {path}: {exc}") from None

    def _restore_from(self, ck: dict[str, Any], recorded: int) -> bool:
        if ck.get("algo") != self.cfg.algo:
            raise ValueError(f"checkpoint is for algo {ck.get('algo')!r}, config says {self.cfg.algo!r}")
        c = ck["counters"]
        schedule = int(c.get("schedule_episodes", recorded))
        extended = schedule != self.cfg.episodes
        if extended and self.cfg.episodes <= c["episodes"]:
            raise ValueError(f"TrainConfig.episodes: {self.cfg.episodes}, but the run has trained "
                             f"{c['episodes']} episodes already (of the {schedule} it was started "
                             "for): give more to extend it")
        exact = [self.learner.load_state_dict(ck["learner"])]
        self.episodes, self.env_steps, self.updates = c["episodes"], c["env_steps"], c["updates"]
        e0, b0 = c.get("beta_from", (0, self.cfg.per_beta0))
        self.beta_from = (int(e0), float(b0))
        if extended:  # beta goes on from where it is towards 1 at the new end, never back down
            self.beta_from = (self.episodes, per_beta(self.episodes, schedule, self.beta_from))
        self.pending, self.next_bias = c["pending"], c["next_bias"]
        # validation is checked at every step, so the next one is always the next multiple
        self.next_val = (self.episodes // self.val_every + 1) * self.val_every
        self.last_val = c.get("last_val", -1)  # -1: a checkpoint from before validation
        self.wall_before = float(c.get("wall_s", 0.0))  # 0: from before it was counted
        # best.pt is the best policy validated so far, in this timeline or in one cut off by a
        # kill after it was written (its own record says what it scored), so it is the bar.
        best_path = self.out / "checkpoints" / "best.pt"
        if self.validating and best_path.is_file():
            self.best = load_checkpoint(best_path).get("best")
        # the saved states are CPU byte tensors that map_location moved to self.device
        exact += [restore_generator(torch.default_generator, ck["rng"]["torch"], "rng.torch"),
                  restore_generator(self.explore_gen, ck["rng"]["explore"], "rng.explore"),
                  restore_generator(self.sample_gen, ck["rng"]["sample"], "rng.sample")]
        if self.is_flocking and "env" in ck:
            exact.append(self.env.load_state_dict(ck["env"]))
            self.obs = ck["obs"].to(self.device)
        elif not self.is_flocking:
            # a PettingZoo env's state cannot be saved: its episodes in progress are dropped, and
            # new worlds are drawn from a stream of their own, not the first episodes' again
            self.obs = self.env.reset(seed=stream_seed(self.cfg.seed, f"env@{self.env_steps}"))
        if not all(exact):
            warnings.warn(
                f"{self.out}: the checkpoint's random streams were saved on another kind of device "
                f"than {self.device}; they are seeded from the saved states instead, so the run "
                "goes on from where it stopped but not with the draws an uninterrupted run on the "
                "first device would have made", RuntimeWarning, stacklevel=2)
        if "buffer" in ck:
            self.buffer.load_state_dict(ck["buffer"])
        # else the buffer starts empty and refills to learning_starts before the next update
        # (the learner acts meanwhile: self.updates > 0)
        return extended

    def _init_from(self, source: str) -> None:
        """Load the learner of another run (:attr:`TrainConfig.init_from`)."""
        path = init_checkpoint_path(source)
        ck = load_checkpoint(path, map_location=self.device, require=CHECKPOINT_KEYS)
        if ck.get("algo") != self.cfg.algo:
            raise ValueError(f"TrainConfig.init_from: {path} holds a {ck.get('algo')!r} learner, "
                             f"this run trains {self.cfg.algo!r}")
        own_noise = self.learner.noise_generator.get_state()
        try:
            self.learner.load_state_dict(ck["learner"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise ValueError(f"TrainConfig.init_from: {path} does not fit this run's learner "
                             f"(agents, obstacles and network options must match): {exc}") from None
        # the source's weights and optimiser moments, but this run's own smoothing noise (the
        # loaded state carries the source run's stream: two stages from one source would share it)
        self.learner.noise_generator.set_state(own_noise)
        # this run's own update counter: the policy delay's phase starts as in any new run (the
        # source's odd count made every logged row's actor loss the update before's)
        self.learner.n_updates = 0
        # the optimiser states carry the old run's learning rates: this run's apply
        for optim, lr in ((self.learner.actor_optim, self.learner.config.lr_actor),
                          (self.learner.critic_optim, self.learner.config.lr_critic)):
            for group in optim.param_groups:
                group["lr"] = lr

    # ------------------------------------------------------------------ the loop
    def _actions(self) -> torch.Tensor:
        if self.buffer.size < self.learning_starts and self.updates == 0 and not self.warm_start:
            shape = (self.env.num_envs, self.n_agents, self.act_dim)
            return torch.rand(shape, generator=self.explore_gen, device=self.device) * 2 - 1
        return self.learner.act(self.obs, self.cfg.noise_std, self.explore_gen)

    def _beta(self) -> float:
        return per_beta(self.episodes, self.cfg.episodes, self.beta_from)

    def _update(self) -> None:
        batch = self.buffer.sample(self.cfg.batch_size, self._beta(), self.sample_gen)
        stats = self.learner.update(batch)
        self.buffer.update_priorities(batch.indices, stats["td_abs"])
        self.updates += 1
        if self.updates % self.cfg.log_updates_every == 0:
            vals = torch.stack([stats[k] for k in UPDATE_STATS])
            row = vals.cpu().tolist()
            self.update_log.write([[self.updates, self.env_steps, self.episodes,
                                     *itertools.chain.from_iterable(row)]])
            if self.tb is not None:
                for k, v in zip(UPDATE_STATS, row, strict=True):
                    self.tb.add_scalar(f"train/{k}", sum(v) / len(v), self.env_steps)

    def _log_episodes(self, info: dict[str, Any], done: torch.Tensor) -> None:
        if self.is_flocking:
            m = episode_metrics(info["episode"], self.n_agents)
            m["reward_total"] = m.pop("return")
        else:
            m = {"reward_total": info["episode"]["reward"].mean(1)}
        idx = done.nonzero().squeeze(1)
        cols = METRIC_COLUMNS[2:]
        table = torch.stack([m[c][idx].float() if c in m else torch.full((len(idx),), math.nan,
                                                                      device=idx.device) for c in cols], 1)
        rows = table.cpu().tolist()
        out = []
        for r in rows:
            if self.episodes >= self.cfg.episodes:
                break
            self.episodes += 1
            out.append([self.episodes, self.env_steps, *r])
        self.metrics.write(out)
        if self.tb is not None and out:
            means = table[: len(out)].mean(0).cpu().tolist()
            for c, v in zip(cols, means, strict=True):
                if not math.isnan(v):
                    self.tb.add_scalar(f"charts/{c}", v, self.env_steps)
        self.last_reward = float(table[: len(out), 0].mean()) if out else math.nan

    def step(self) -> None:
        """Collect one step of every world, store it, and run the updates it pays for."""
        actions = self._actions()
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        # per agent where the env says (a PettingZoo world ends at its first agent's termination)
        term = info.get("agent_terminated", terminated[:, None].expand(-1, self.n_agents)).float()
        self.buffer.add(self.obs, actions, rewards, info["final_obs"], term)
        self.obs = obs
        self.env_steps += self.env.num_envs
        done = terminated | truncated
        if "episode" in info:
            self._log_episodes(info, done)
        if self.buffer.size >= self.learning_starts:
            self.pending += self.env.num_envs
            while self.pending >= self.cfg.train_every:
                self.pending -= self.cfg.train_every
                self._update()

    def run(self, callback: Any = None) -> Path:
        """Train until ``episodes``; returns the final checkpoint's path.

        ``callback(metrics: dict)`` is called after every checkpoint (e.g. ``ray.tune.report``).
        """
        from tqdm import tqdm

        cfg = self.cfg
        self.last_reward = math.nan
        bar = tqdm(total=cfg.episodes, initial=self.episodes, unit="ep", disable=not cfg.progress,
                   dynamic_ncols=True, smoothing=0.05)
        next_ckpt = (self.episodes // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        try:
            with _StopFlag() as stop:
                while self.episodes < cfg.episodes:
                    before = self.episodes
                    try:
                        self.step()
                    except FloatingPointError as exc:
                        raise FloatingPointError(
                            f"{exc} at update {self.updates}, episode {self.episodes}; the last good "
                            f"checkpoint is kept in {self.out / 'checkpoints' / 'latest.pt'}") from exc
                    if self.episodes != before:
                        bar.update(self.episodes - before)
                        bar.set_postfix(reward=f"{self.last_reward:.1f}", updates=self.updates, refresh=False)
                        # each at most once per step, and next at the following multiple
                        if self.measures_bias and self.episodes >= self.next_bias:
                            self.measure_bias()
                            self.next_bias = (self.episodes // self.bias_every + 1) * self.bias_every
                        if self.validating and self.episodes >= self.next_val:
                            self.validate()
                            self.next_val = (self.episodes // self.val_every + 1) * self.val_every
                        if self.episodes >= next_ckpt:
                            latest = self.save("latest")
                            if cfg.keep_checkpoints:
                                keep_copy(latest, latest.with_name(f"ep{self.episodes:07d}.pt"))
                            next_ckpt += cfg.checkpoint_every
                            if callback is not None:
                                callback({"episodes": self.episodes, "env_steps": self.env_steps,
                                          "reward_total": self.last_reward})
                    if stop.signum is not None:
                        self.save("latest")
                        raise KeyboardInterrupt(f"stopped by signal {stop.signum} at episode "
                                                f"{self.episodes}; resume with --resume {self.out}")
            if self.validating and self.last_val != self.episodes:  # the final policy is a candidate
                self.validate()
            self.save("latest")
            return self.save("final")
        finally:
            bar.close()
            try:  # status: stopped, not training; bookkeeping that must not hide why run ended
                record_stop(self.out / "system.json", self.episodes)
            except OSError as exc:
                print(f"{self.out / 'system.json'}: the stop was not recorded ({exc})", file=sys.stderr)
            self.close()

    def close(self) -> None:
        """Close the logs and the envs (training, validation, bias measurement) and free the run
        folder for another process (``run`` ends with it; a trainer that is never run should be
        closed, or its folder stays locked until it is garbage-collected). Idempotent where the
        envs' own ``close`` is (a :class:`~flockrl.envs.vector.PettingZooVecEnv`'s is)."""
        for log in self.logs:
            log.close()
        if self.tb is not None:
            self.tb.close()
        self._lock.close()
        self._close_envs()

    def _close_envs(self) -> None:
        for env in (self.env, self._val_env, self._bias_env):
            close_env(env)

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Run the greedy policy on the validation episodes (always the same ones: ``val_seed``),
        log their means to val.csv, and save ``checkpoints/best.pt`` when they beat the best so
        far by ``(best_metric, reward_total)``. Returns the row as {column: value}.

        The episodes run in a separate env with its own generator, and the policy acts without
        noise, so the training's env, generators and global RNG are untouched. On a PettingZoo
        env only ``reward_total`` is known (the other columns are empty), and best.pt maximises it.
        """
        means = self._flocking_validation() if self.is_flocking else self._pettingzoo_validation()
        score = [means[self.best_metric], means["reward_total"]]
        # a resume that replays the validation which made best.pt (cut off by a kill before
        # the next latest.pt) scores it again: it is still the best, as val.csv must say
        replayed = self.best is not None and self.best.get("episode") == self.episodes
        improved = (self.best is None or score > list(self.best["score"])
                    or (replayed and score == list(self.best["score"])))
        self.last_val = self.episodes
        self.val_log.write([[self.episodes, self.env_steps, *means.values(), int(improved)]])
        if self.tb is not None:
            for k, v in means.items():
                self.tb.add_scalar(f"val/{k}", v, self.env_steps)
        if improved:
            self.best = {"episode": self.episodes, "score": score}  # best.pt records itself
            self.save("best")
        return {"episode": self.episodes, "env_steps": self.env_steps, **means, "best": int(improved)}

    def _flocking_validation(self) -> dict[str, float]:
        """Means of metrics.csv's per-episode columns over the validation episodes."""
        cfg = self.cfg
        if self._val_env is None:
            self._val_env = type(self.env)(whole_episodes(self.env_cfg),
                                           num_envs=min(cfg.val_episodes, 500), device=self.device)
        ep = run_episodes(self._val_env, self.learner.act, cfg.val_episodes, seed=cfg.val_seed)
        # metrics.csv's names for rollout's per-episode keys ('return' is 'reward_total')
        return dict(zip(METRIC_COLUMNS[2:], torch.stack([ep[k].float().mean() for k in EPISODE_KEYS])
                        .tolist(), strict=True))

    def _pettingzoo_validation(self) -> dict[str, float]:
        """The mean return (over agents, then episodes) of the validation episodes (seeded
        ``val_seed``, ``val_seed + 1``, ... as ``flockrl evaluate`` seeds its episodes) in a
        separate copy of the run's PettingZoo env, the rest of the columns NaN."""
        from flockrl.pettingzoo_eval import run_seeded_episodes

        cfg = self.cfg
        if self._val_env is None:
            self._val_env = make_env(dataclasses.replace(cfg, num_envs=min(cfg.val_episodes, 16)),
                                     self.env_cfg)
        try:
            ep = run_seeded_episodes(self._val_env, self.learner.act, cfg.val_episodes, cfg.val_seed)
        except RuntimeError as exc:
            raise RuntimeError(f"TrainConfig.val_episodes: {exc} of {cfg.env}") from None
        means = dict.fromkeys(METRIC_COLUMNS[2:], math.nan)
        means["reward_total"] = float(ep["return"].double().mean(1).mean())
        return means

    # ------------------------------------------------------------------ overestimation bias
    def _longer_pettingzoo_env(self, steps: int | None) -> Any:
        """The constructor of the run's PettingZoo env with episodes ``bias_tail`` steps longer
        than ``steps`` (:func:`flockrl.envs.vector.longer_episodes`, which makes and closes an
        instance or two to find the keyword), or None, with a warning that bias.csv stays
        empty, where the env cannot be made to run longer."""
        cfg = self.cfg
        make = None
        if steps is not None:
            make = longer_episodes(cfg.env, cfg.env_kwargs, steps + bias_tail(self.learner.config.gamma))
        if make is None:
            warnings.warn(
                f"env {cfg.env!r}: the overestimation bias is not measured (bias.csv stays empty): "
                "it needs episodes run past the time limit, through a max_cycles or max_steps "
                "keyword, and " + ("the env states no episode length" if steps is None else
                                   "the env takes neither or keeps its own length"),
                RuntimeWarning, stacklevel=3)
        return make

    @torch.no_grad()
    def measure_bias(self) -> dict[str, list[float]]:
        """Critic estimates against the Monte Carlo discounted return of the greedy policy (in a
        PettingZoo run, in ``bias_worlds`` copies of its env run ``bias_tail`` steps longer)."""
        seed = 1_000_003 + self.episodes
        if self.is_flocking:
            row = measure_bias(self.learner, self.env_cfg, self.cfg.bias_worlds, seed=seed,
                               device=self.device, env_class=type(self.env))
        else:
            if self._bias_env is None:
                assert self._bias_make is not None  # measures_bias says so
                self._bias_env = PettingZooVecEnv(self._bias_make, self.cfg.bias_worlds, self.device)
            row = measure_bias_pettingzoo(self.learner, self._bias_env, self.env.max_steps, seed)
        vals = [row[k] for k in ("q", "q_min", "mc_return", "bias")]
        self.bias_log.write([[self.episodes, self.env_steps, *itertools.chain.from_iterable(vals)]])
        if self.tb is not None:
            for k in ("q", "mc_return", "bias"):
                self.tb.add_scalar(f"bias/{k}", sum(row[k]) / len(row[k]), self.env_steps)
        return row




def train(cfg: TrainConfig, env_cfg: FlockingConfig, out_dir: Path | str, resume: bool = False,
          callback: Any = None) -> Path:
    """Run (or resume) one training run; returns the final checkpoint path."""
    trainer = Trainer(cfg, env_cfg, Path(out_dir), resume=resume)
    path = trainer.run(callback)
    # the seconds of training over every start of the run (as the final checkpoint counts them)
    atomic_write_bytes(Path(out_dir) / "wall_time.txt", f"{trainer.wall_seconds():.1f}\n".encode())
    return path
