"""The configuration of a training run: :class:`TrainConfig`, the presets, and how a config is
resolved from a preset and overrides, checked, and saved to and read from a run folder's
config.yaml."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from flockrl.algos import learner_class, learner_config
from flockrl.config import FIELD_ALIASES, FlockingConfig, check_field_types
from flockrl.devices import check_device
from flockrl.envs.spec import flocking_class
from flockrl.runlog import read_yaml


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Every field can be set on the command line as ``--field-name``."""

    algo: str = "matd3"
    """'matd3', 'maddpg', or 'module:Class' for a subclass of flockrl.algos.MATD3 (e.g. one that
    bootstraps from another combination of its critics, MATD3.target_value)."""
    env: str = "flocking"
    """'flocking' (the batched world), 'module:Class' for a subclass of FlockingEnv (e.g. another
    reward), or a PettingZoo factory 'module:attr', e.g. 'mpe2:simple_spread_v4'."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of a PettingZoo factory (e.g. {continuous_actions: true})."""
    episodes: int = 300_000
    """Episodes to train (summed over all parallel worlds)."""
    num_envs: int = 16
    """Parallel worlds collecting experience."""
    seed: int = 0
    """Seed of networks, exploration, replay sampling and the worlds."""
    device: str = "cpu"
    """Torch device of everything ('cpu', 'cuda', 'cuda:1')."""
    compile_env: bool = False
    """Step the flocking worlds with the torch.compile'd kernel (FlockingEnv(compile=True):
    same results up to float32 rounding, faster with many worlds, some seconds to compile)."""

    batch_size: int = 1024
    """Minibatch per agent and update."""
    buffer_size: int = 1_000_000
    """Replay capacity in joint transitions."""
    learning_starts: int = 0
    """Transitions collected before the first update; 0 means batch_size * episode length.
    A new run collects them with uniform random actions; a run started from another's learner
    (``init_from``), and a resume whose checkpoint holds no buffer, with its policy and
    exploration noise (such a resume then updates about learning_starts / train_every times
    fewer than an uninterrupted run)."""
    train_every: int = 100
    """Environment transitions collected per update of every agent (openai/maddpg: 100)."""
    noise_std: float = 0.1
    """Gaussian exploration noise added to the actor's actions."""

    per: bool = True
    """Per-agent TD-error prioritized replay (False: uniform, for ablation)."""
    per_alpha: float = 0.6
    """Priority exponent alpha."""
    per_beta0: float = 0.4
    """Importance-weight exponent at the start; annealed linearly to 1 over training."""
    per_eps: float = 1e-6
    """Added to |TD error| so no transition gets zero priority."""

    lr_actor: float = 1e-2
    """Adam learning rate of the actors (the paper: 1e-2)."""
    lr_critic: float = 1e-2
    """Adam learning rate of the critics (the paper: 1e-2)."""
    gamma: float = 0.95
    """Discount factor."""
    tau: float = 0.01
    """Polyak rate of the target networks."""
    grad_clip: float = 0.5
    """Max gradient norm per network."""
    num_units: int = 64
    """Hidden width of every network (in -> units -> units -> out)."""
    share_params: bool = False
    """One actor and one critic (pair) for all agents, with a one-hot agent id appended."""
    own_first: bool = False
    """With share_params: each agent's shared critic reads its own observation and action
    first, then the others' in agent order, instead of all in one fixed order."""
    n_critics: int = 0
    """Critics per agent; 0 = the algorithm's default (MATD3 2, MADDPG 1)."""
    policy_delay: int = 0
    """Critic updates per actor update; 0 = the algorithm's default (MATD3 2, MADDPG 1)."""
    target_noise: float = -1.0
    """Target policy smoothing std; < 0 = the algorithm's default (MATD3 0.2, MADDPG 0)."""
    target_noise_clip: float = 0.5
    """Clip c of the smoothing noise (the paper's 'epsilon = 0.5')."""
    action_reg: float = 1e-3
    """Weight of the mean squared pre-tanh actor output in the actor loss (openai/maddpg's and
    the MATD3 authors' 1e-3; 0 disables)."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Matmul precision of the updates: 'fp32' or 'bf16' (bf16 products, with float32 tensors on
    AMX CPUs and autocast elsewhere: :attr:`flockrl.algos.MATD3Config.precision`; about 1.3x
    faster MATD3 updates on the AMX development CPU; see docs/benchmarks.md for its effect on
    learning)."""

    init_from: str = ""
    """Start the learner (networks, targets and optimiser states) from this checkpoint, or from
    this run folder's ``checkpoints/final.pt`` (else ``latest.pt``): fine-tuning, or a
    curriculum in stages, e.g. a lighter penalty first. The learning rates are this run's; the
    counters, RNGs, replay buffer and worlds start fresh, and the loaded policy (with
    exploration noise) collects from the first step. Ignored on ``--resume``."""

    checkpoint_every: int = 5000
    """Episodes between checkpoints (also written at the end and on SIGINT/SIGTERM)."""
    checkpoint_buffer: bool = False
    """Include the replay buffer (large) in checkpoints, for an exact resume."""
    keep_checkpoints: bool = False
    """Also keep every periodic checkpoint as ``checkpoints/ep<episodes>.pt`` (a hard link to
    that moment's ``latest.pt``, so no extra write), e.g. to evaluate a run's progress on
    held-out episodes (``benchmarks/checkpoint_curve.py``)."""
    log_updates_every: int = 100
    """Updates between rows of updates.csv."""
    bias_every: int = 0
    """Episodes between overestimation-bias measurements; 0 = 20 times per run."""
    bias_worlds: int = 32
    """Worlds (episodes) per bias measurement."""
    val_every: int = 0
    """Episodes between validations of the greedy policy; 0 = 20 times per run (and once more at
    the end if the last one fell earlier). Each runs the same ``val_episodes`` episodes,
    logs their means to val.csv (and TensorBoard ``val/``), and keeps the best policy so far
    as ``checkpoints/best.pt`` (by ``best_metric``). On a PettingZoo env only the return is
    measured, and best.pt keeps the highest."""
    val_episodes: int = 100
    """Episodes per validation; 0 switches validation and best.pt off. Validating does not touch
    the training's random streams: a run trains the same with it on or off."""
    val_seed: int = 20_000
    """Seed of the validation episodes. flockrl evaluate's default test episodes (seed 10000)
    are other episodes, so a policy picked on these is measured without selection bias there."""
    best_metric: Literal["success", "in_formation", "reward_total"] = "success"
    """What checkpoints/best.pt maximises over the validations; ties go to the higher
    reward_total, then to the earlier validation."""
    tensorboard: bool = True
    """Write TensorBoard logs to tb/."""
    progress: bool = True
    """Show a progress bar."""


BEST_METRICS = ("success", "in_formation", "reward_total")
"""The val.csv columns :attr:`TrainConfig.best_metric` may select on."""

PRESETS: dict[str, dict[str, Any]] = {
    # The paper's Tables I/II (every TrainConfig default), collected with 100 worlds: one
    # vector step is then exactly one update at 100 transitions per update. On three seeds
    # this learned as well as 16 worlds at 10k episodes (docs/results.md) and ran 1.4-1.8x
    # faster; the published 300k reproduction used it. Results made before 2026-12-14 used
    # 16 worlds (their config.yaml says so).
    "paper-matd3": {"algo": "matd3", "num_envs": 100},
    "paper-maddpg": {"algo": "maddpg", "num_envs": 100},
    # the paper's hyper-parameters and schedule with a budget of minutes on 2 cores: 5000
    # episodes (about 2000 updates). Measured (2026-12-13, seed 0): MATD3 reaches a held-out
    # return of -464 (random actions: -819) in 2.5 minutes on a loaded machine. A smaller
    # batch or an earlier start learned nothing.
    "quick": {"episodes": 5000, "checkpoint_every": 1000, "bias_worlds": 16},
}


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def preset_values(preset: str | None) -> dict[str, Any]:
    """The overrides of a named preset ({} for None); an unknown name raises ValueError."""
    if preset is None:
        return {}
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    return dict(PRESETS[preset])


def resolve_config(preset: str | None = None, train: dict[str, Any] | None = None,
                   env: dict[str, Any] | None = None) -> tuple[TrainConfig, FlockingConfig]:
    """Preset, then explicit overrides; unknown names raise ValueError naming them."""
    values = {**preset_values(preset), **(train or {})}
    unknown = set(values) - _field_names(TrainConfig)
    if unknown:
        raise ValueError(f"unknown training option(s): {sorted(unknown, key=str)}")
    if isinstance(values.get("algo"), str) and values["algo"].lower() in ("matd3", "maddpg"):
        values["algo"] = values["algo"].lower()  # 'MATD3' is matd3: one name in folders and reports
    cfg = TrainConfig(**values)
    validate_train_config(cfg)
    env_values = dict(env or {})
    for short, name in FIELD_ALIASES.items():  # agents -> n_agents, as the CLI and sweeps take
        if short in env_values:
            if name in env_values:
                raise ValueError(f"env options {short!r} and {name!r} name one field: give one")
            env_values[name] = env_values.pop(short)
    unknown = set(env_values) - _field_names(FlockingConfig)
    if unknown:
        raise ValueError(f"unknown env option(s): {sorted(unknown, key=str)} (FlockingConfig's fields are "
                         "listed in docs/environment.md)")
    flocking = names_flocking_env(cfg.env)
    if cfg.env_kwargs and flocking:
        raise ValueError("TrainConfig.env_kwargs: applies to PettingZoo envs only; the flocking "
                         f"env takes env options (got {cfg.env_kwargs!r})")
    env_cfg = FlockingConfig(**env_values)
    if not flocking:  # the flocking env's options would be recorded in config.yaml, unused
        default = FlockingConfig()
        given = sorted(k for k in env_values if getattr(env_cfg, k) != getattr(default, k))
        if given:
            raise ValueError(f"env option(s) {given}: apply to the flocking env only, and "
                             f"TrainConfig.env is {cfg.env!r}; pass that env's own arguments "
                             "as env_kwargs (--env-kwargs '{...}')")
    if flocking:  # a PettingZoo env's episode length is known once it is built
        learning_starts(cfg, env_cfg.max_steps)
    return cfg, env_cfg


def learning_starts(cfg: TrainConfig, episode_steps: int) -> int:
    """The transitions the buffer holds before the first update: ``cfg.learning_starts``, or
    batch x episode length by default. ValueError when it exceeds ``buffer_size``: the buffer
    never holds more than its capacity, so the run would act at random forever."""
    starts = cfg.learning_starts or cfg.batch_size * episode_steps
    if starts > cfg.buffer_size:
        why = ("" if cfg.learning_starts else
               f" (batch_size {cfg.batch_size} x episode length {episode_steps}, the default)")
        raise ValueError(
            f"TrainConfig.learning_starts: learning starts once the buffer holds {starts} "
            f"transitions{why}, more than buffer_size {cfg.buffer_size} can hold, so the run "
            "would never learn: raise buffer_size or set learning_starts to at most buffer_size")
    return starts


def config_sections(data: dict[str, Any], path: Path | str,
                    required: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``train`` and ``env`` mappings of a config file's contents (``--config``,
    ``config.yaml``); ValueError naming ``path`` for any other top-level key, a section that
    is not a mapping of option names, or (``required``, a run's saved config) a missing or
    empty section: read as the defaults, it would resume or evaluate another experiment. The
    env section of a run on a PettingZoo env is empty (:func:`config_to_dict`)."""
    unknown = set(data) - {"train", "env"}
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {sorted(unknown, key=str)}: a config "
                         "file holds 'train' and 'env'")
    sections = []
    for name in ("train", "env"):
        part = data.get(name)
        if required and not part and (name == "train" or _flocking_run(data)):
            raise ValueError(f"{path}: no '{name}' section (a run's config.yaml holds the "
                             "mappings 'train' and 'env', as flockrl train writes them)")
        part = part or {}
        if not isinstance(part, dict):
            raise ValueError(f"{path}: '{name}' must be a mapping of option names to values, "
                             f"got a {type(part).__name__}")
        odd = sorted((k for k in part if not isinstance(k, str)), key=repr)
        if odd:
            raise ValueError(f"{path}: '{name}' holds option name(s) that are not words: "
                             f"{odd}")
        sections.append(dict(part))
    return sections[0], sections[1]


SAVED_TRAIN_FIELDS = frozenset({
    "algo", "batch_size", "bias_every", "bias_worlds", "buffer_size", "checkpoint_buffer",
    "checkpoint_every", "device", "env", "env_kwargs", "episodes", "gamma", "grad_clip",
    "learning_starts", "log_updates_every", "lr_actor", "lr_critic", "n_critics", "noise_std",
    "num_envs", "num_units", "per", "per_alpha", "per_beta0", "per_eps", "policy_delay",
    "precision", "progress", "seed", "share_params", "target_noise", "target_noise_clip", "tau",
    "tensorboard", "train_every"})
"""The ``train`` fields every config.yaml flockrl has saved holds (those of the oldest runs in
docs/results): a section with all of them is a saved run's config, which
:func:`saved_train_values` reads with :data:`LEGACY_DEFAULTS`; a hand-written ``--config``
naming a few fields is not."""


def saved_train_values(train: dict[str, Any]) -> dict[str, Any]:
    """A config file's ``train`` section as the run it describes trained: a saved run's
    config (:data:`SAVED_TRAIN_FIELDS`) without a field added since takes that field's
    :data:`LEGACY_DEFAULTS` value, so resuming or re-running (``--config``) an old run does
    not switch on what it trained without; any other section is returned as it is."""
    if SAVED_TRAIN_FIELDS <= set(train):
        return {**LEGACY_DEFAULTS, **train}
    return dict(train)


def _flocking_run(data: dict[str, Any]) -> bool:
    """Whether a config file's contents name the flocking env (or a subclass), or cannot say:
    a run on a PettingZoo env saves an empty env section."""
    train = data.get("train")
    spec = train.get("env", "flocking") if isinstance(train, dict) else "flocking"
    return not isinstance(spec, str) or names_flocking_env(spec)


def names_flocking_env(spec: str) -> bool:
    """Whether ``spec`` names the flocking env (or a subclass); False where it cannot be
    imported here (make_env names that problem)."""
    if spec == "flocking":
        return True
    try:
        return flocking_class(spec) is not None
    except ValueError:
        return False


def names_pettingzoo_env(spec: str) -> bool:
    """Whether ``spec`` names a PettingZoo factory importable here (not the flocking env or a
    subclass of it); False where it cannot be imported."""
    try:
        return flocking_class(spec) is None
    except ValueError:
        return False


def validate_train_config(c: TrainConfig) -> None:
    def need(ok: bool, name: str, rule: str) -> None:
        if not ok:
            raise ValueError(f"TrainConfig.{name}: {rule} (got {getattr(c, name)!r})")

    check_field_types(c)  # bools, numbers, strings, and the Literal fields' values
    try:
        learner_class(c.algo)
    except ValueError as e:
        raise ValueError(f"TrainConfig.{e}") from None
    check_device(c.device, "TrainConfig.device", here=False)  # the trainer checks it's here
    for name in ("episodes", "num_envs", "batch_size", "buffer_size", "train_every",
                 "checkpoint_every", "log_updates_every", "bias_worlds"):
        need(isinstance(getattr(c, name), int) and getattr(c, name) >= 1, name, "must be an int >= 1")
    for name in ("val_every", "val_episodes", "bias_every"):
        need(isinstance(getattr(c, name), int) and getattr(c, name) >= 0, name, "must be an int >= 0")
    need(c.learning_starts >= 0, "learning_starts", "must be >= 0")
    need(c.n_critics >= 0, "n_critics", "must be >= 0 (0: the algorithm's own)")
    need(c.policy_delay >= 0, "policy_delay", "must be >= 0 (0: the algorithm's own)")
    need(math.isfinite(c.noise_std) and c.noise_std >= 0, "noise_std", "must be finite and >= 0")
    need(not math.isnan(c.target_noise), "target_noise", "must be a number (< 0: the algorithm's own)")
    need(0 <= c.per_beta0 <= 1, "per_beta0", "must be in [0, 1]")
    need(math.isfinite(c.per_alpha) and c.per_alpha >= 0, "per_alpha", "must be finite and >= 0")
    need(math.isfinite(c.per_eps) and c.per_eps > 0, "per_eps", "must be finite and > 0")
    # the validation worlds' seed: refused here, not at the first validation hours in
    need(0 <= c.val_seed < 2**64, "val_seed", "must be in [0, 2**64)")
    need(c.batch_size <= c.buffer_size, "batch_size", "must not exceed buffer_size")
    if c.compile_env:
        need(names_flocking_env(c.env), "compile_env",
             "applies to the flocking env (or a subclass of it) only")
    try:  # the learner's own rules (lr_actor > 0, ...), checked before any run folder exists
        learner_config(c.algo, **learner_overrides(c))
    except ValueError as e:
        raise ValueError(f"TrainConfig: {e}") from None


def learner_overrides(c: TrainConfig) -> dict[str, Any]:
    """The learner's config fields taken from a TrainConfig (algorithm defaults where unset)."""
    out: dict[str, Any] = {"gamma": c.gamma, "tau": c.tau, "lr_actor": c.lr_actor,
                           "lr_critic": c.lr_critic, "grad_clip": c.grad_clip,
                           "num_units": c.num_units, "share_params": c.share_params,
                           "own_first": c.own_first,
                           "target_noise_clip": c.target_noise_clip, "precision": c.precision,
                           "action_reg": c.action_reg}
    if c.n_critics > 0:
        out["n_critics"] = c.n_critics
    if c.policy_delay > 0:
        out["policy_delay"] = c.policy_delay
    if c.target_noise >= 0:
        out["target_noise"] = c.target_noise
    return out


def overridden_class_defaults(c: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """The fields a custom learner class (``algo = 'module:Class'``) sets in its own
    ``default_config`` that the run's TrainConfig gives other values: ``{field: (the
    class's, the run's)}``. The run's values are the ones used and recorded in config.yaml
    (:func:`learner_overrides` passes every TrainConfig field the learner has, except
    ``n_critics``, ``policy_delay`` and ``target_noise`` left at 0 / -1: those take the
    class's own). Empty for the built-in learners."""
    from flockrl.algos import BUILTIN
    from flockrl.algos.maddpg import MADDPG

    cls = learner_class(c.algo)
    if c.algo.lower() in BUILTIN:
        return {}
    parent = BUILTIN["maddpg"] if issubclass(cls, MADDPG) else BUILTIN["matd3"]
    own, base = cls.default_config(), parent.default_config()
    return {k: (getattr(own, k), v) for k, v in learner_overrides(c).items()
            if getattr(own, k) != getattr(base, k) and getattr(own, k) != v}


LEGACY_DEFAULTS: dict[str, Any] = {"action_reg": 0.0}
"""Values of TrainConfig fields added after runs were already saved, as those runs trained:
a config.yaml without ``action_reg`` (written before 2026-12-13) trained without the
regulariser, so resuming or re-running it must not switch it on."""


def config_to_dict(cfg: TrainConfig, env_cfg: FlockingConfig) -> dict[str, Any]:
    """A run's config.yaml: both sections, the env one empty for a run on a PettingZoo env
    (the flocking env's options do not apply there, and its env_kwargs are in ``train``)."""
    env = dataclasses.asdict(env_cfg) if names_flocking_env(cfg.env) else {}
    return {"train": dataclasses.asdict(cfg), "env": env}


def load_run_config(run_dir: Path) -> tuple[TrainConfig, FlockingConfig]:
    """The resolved config saved in a run folder."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no config.yaml in run folder {run_dir}")
    data = read_yaml(path, "config")
    train, env = config_sections(data, path, required=True)
    try:
        return resolve_config(None, {**LEGACY_DEFAULTS, **train}, env)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
