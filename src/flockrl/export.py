"""Export a run's actors for deployment: an ONNX model ``obs (B, N, O) -> actions (B, N, A)``.

The exported graph is the learner's deterministic :meth:`~flockrl.algos.MATD3.act`, traced by
``torch.onnx.export(dynamo=True)`` with a dynamic batch axis ``B`` (1 for one flock, any number
of flocks at once). Each agent's actor reads only its own row ``obs[:, i]`` (decentralised
execution), so a robot can also run the model on its own observation padded into a batch.
Nothing of flockrl or PyTorch is needed to run it: ``onnxruntime`` on a companion computer, or
any other ONNX runtime.

The model carries its contract in its metadata (``onnx.load(path).metadata_props``):
``flockrl.n_agents``, ``obs_dim``, ``act_dim``, ``algo``, ``env`` and the training counters;
for a flocking run also ``flockrl.env_config``, the run's :class:`~flockrl.config.FlockingConfig`
as JSON (the observation layout depends on it: docs/environment.md), and for a run on a
PettingZoo env its ``env_kwargs`` and the Box bounds ``action_low`` / ``action_high`` that the
trainer scaled the [-1, 1] actions to.

Before writing, :func:`export_onnx` runs the model in onnxruntime on observations of the run's
own environment and checks the actions against the learner's; the largest difference is
returned and stored in the metadata (``flockrl.verified_max_abs_diff``).

Needs the ``[export]`` extra (onnx, onnxscript, onnxruntime).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import nn

from flockrl.algos import MATD3
from flockrl.config import FlockingConfig
from flockrl.envs.flocking import FlockingEnv
from flockrl.runlog import atomic_write_bytes

__all__ = ["ActorModule", "OnnxPolicy", "export_onnx", "export_run"]

TOLERANCE = 1e-4
"""Largest |onnxruntime action - learner action| accepted when verifying an export."""

_EXTRA = "flockrl export needs the [export] extra: pip install -e '.[export]' (onnx, onnxscript, onnxruntime)"


class ActorModule(nn.Module):
    """The learner's deterministic policy as a module: ``obs (B, N, O) -> actions (B, N, A)``.

    It holds the learner's online actor (``self.actor``, so the weights are the module's
    parameters) and calls :meth:`MATD3.act` without noise, so the exported graph is the very
    code that acts in training and evaluation.
    """

    def __init__(self, learner: MATD3) -> None:
        super().__init__()
        self.actor = learner.actor
        self._learner = learner

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self._learner.act(obs)


def _require(module: str) -> Any:
    try:
        return __import__(module)
    except ImportError as exc:
        raise ValueError(f"{_EXTRA}; missing {module!r} ({exc})") from None


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The exporter logs a warning per torchvision op it cannot register, and torch.export
    emits deprecation warnings of its own: neither concerns this model."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._export")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def sample_observations(env: Any, learner: MATD3, steps: int = 20, seed: int = 123) -> torch.Tensor:
    """Observations the policy meets: ``(num_envs * (steps + 1), N, O)`` from rolling the
    learner out in ``env`` (a batched env: FlockingEnv or a vectorised PettingZoo env), start
    states and ``steps`` steps of every world."""
    obs = env.reset(seed=seed)
    seen = [obs]
    for _ in range(steps):
        obs = env.step(learner.act(obs))[0]
        seen.append(obs)
    return torch.cat(seen).float()


def export_onnx(learner: MATD3, path: Path | str, check_obs: torch.Tensor,
                metadata: dict[str, str] | None = None) -> float:
    """Write ``learner``'s deterministic policy to ``path`` as ONNX (atomically) and verify it.

    Args:
        learner: a MATD3 / MADDPG learner on the CPU (``load_learner(..., device="cpu")``).
        path: the ``.onnx`` file to write.
        check_obs: ``(M, N, O)`` observations, M >= 1, on which onnxruntime must reproduce
            ``learner.act`` to within :data:`TOLERANCE` (the model itself takes any batch).
        metadata: extra ``metadata_props`` (keys are stored as given).

    Returns:
        The largest absolute difference between onnxruntime's and the learner's actions.

    Raises:
        ValueError: the ``[export]`` extra is missing, ``check_obs`` has the wrong shape, or the
            exported model does not reproduce the learner (nothing is written then).
    """
    if Path(path).suffix.lower() != ".onnx":
        raise ValueError(f"{path}: the policy is written as ONNX: give a name ending in .onnx")
    _require("onnx")
    _require("onnxscript")
    ort = _require("onnxruntime")
    n, o = learner.n_agents, learner.obs_dim
    if check_obs.dim() != 3 or tuple(check_obs.shape[1:]) != (n, o) or check_obs.shape[0] < 1:
        raise ValueError(f"check_obs: expected shape (M, {n}, {o}) with M >= 1, got "
                         f"{tuple(check_obs.shape)}")
    if learner.device.type != "cpu":
        raise ValueError("export a learner loaded on the CPU (load_learner(..., device='cpu'))")
    module = ActorModule(learner).eval()
    # traced on two rows: a batch of one would be specialised into the graph as a constant
    example = check_obs[:1].float().expand(2, n, o).contiguous()
    with _quiet_exporter():
        program = torch.onnx.export(
            module, (example,), dynamo=True, verbose=False, input_names=["obs"],
            output_names=["actions"], dynamic_shapes={"obs": {0: torch.export.Dim("batch", min=1)}},
        )
    if program is None:  # the legacy exporter's return; dynamo=True gives a program
        raise RuntimeError("torch.onnx.export returned no program")
    model = program.model_proto
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    # checked on the given rows and on one batch of another size, so the batch axis is free
    checks = [check_obs.float(), check_obs[:1].float().expand(3, n, o).contiguous()]
    diff = 0.0
    for batch in checks:
        try:
            got = torch.from_numpy(session.run(None, {"obs": batch.numpy()})[0])
        except Exception as exc:  # noqa: BLE001 (onnxruntime's errors derive from Exception only)
            raise ValueError(f"the exported model refused a batch of shape {tuple(batch.shape)} "
                             f"({exc}): {path} not written") from None
        diff = max(diff, float((got - learner.act(batch)).abs().max()))
    if not diff <= TOLERANCE:
        raise ValueError(f"the exported model's actions differ from the learner's by {diff:.3g} "
                         f"(> {TOLERANCE}): {path} not written")
    props = {"flockrl.n_agents": str(n), "flockrl.obs_dim": str(o),
             "flockrl.act_dim": str(learner.act_dim),
             "flockrl.verified_max_abs_diff": f"{diff:.3g}", **(metadata or {})}
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    atomic_write_bytes(Path(path), model.SerializeToString())
    return diff


def export_run(run_dir: Path | str, out: Path | str | None = None,
               checkpoint: Path | str | None = None) -> dict[str, Any]:
    """Export a run folder's policy (its final checkpoint, or ``checkpoint``) to ONNX.

    Any run: on the flocking env, a subclass of it, or a PettingZoo env (whose actions the
    model gives in [-1, 1], as the learner does; the metadata ``flockrl.action_low`` and
    ``flockrl.action_high`` say how the trainer scaled them to the env's Box). Writes ``out``
    (default ``RUN_DIR/policy.onnx``) and returns what was written: the path, the shapes, the
    checkpoint and its counters, and the verified difference.
    """
    from flockrl.algos import make_learner
    from flockrl.envs.spec import flocking_class
    from flockrl.envs.vector import close_env
    from flockrl.evaluate import restore_learner
    from flockrl.train import learner_overrides, load_run_config, make_env

    run_dir = Path(run_dir)
    cfg, env_cfg = load_run_config(run_dir)
    try:
        env_class = flocking_class(cfg.env)
    except ValueError as exc:
        raise ValueError(f"{run_dir}: {exc}") from None
    # a few worlds on the CPU, eager, to roll the policy out in for the check
    env = make_env(dataclasses.replace(cfg, num_envs=64 if env_class else 4, device="cpu",
                                       compile_env=False), env_cfg)
    try:
        learner = make_learner(cfg.algo, env.n_agents, env.obs_dim, env.act_dim, "cpu", **learner_overrides(cfg))
        ck_path, counters = restore_learner(learner, run_dir, checkpoint)
        meta = {"flockrl.algo": cfg.algo, "flockrl.checkpoint": str(ck_path),
                "flockrl.trained": json.dumps(counters)}
        if env_class is not None:
            meta["flockrl.env"] = f"{env_class.__module__}:{env_class.__qualname__}"
            meta["flockrl.env_config"] = json.dumps(dataclasses.asdict(env_cfg))
        else:
            meta["flockrl.env"] = cfg.env
            meta["flockrl.env_kwargs"] = json.dumps(cfg.env_kwargs)
            meta["flockrl.action_low"] = json.dumps(env.action_low.tolist())
            meta["flockrl.action_high"] = json.dumps(env.action_high.tolist())
        out = Path(out) if out is not None else run_dir / "policy.onnx"
        diff = export_onnx(learner, out, sample_observations(env, learner), meta)
    finally:
        close_env(env)
    return {"onnx": str(out), "env": meta["flockrl.env"],
            "input": ["batch", learner.n_agents, learner.obs_dim],
            "output": ["batch", learner.n_agents, learner.act_dim], "checkpoint": str(ck_path),
            "trained": counters, "verified_max_abs_diff": diff}


class OnnxPolicy:
    """An exported model as a flockrl policy: ``obs (E, N, O)`` -> ``actions (E, N, A)``, run in
    onnxruntime, with the world it was trained in read from its metadata.

    Attributes:
        path: the .onnx file.
        env_config: the run's :class:`~flockrl.config.FlockingConfig` (``flockrl.env_config``);
            None for a model of a run on a PettingZoo env.
        env_class: the run's flocking env class (``flockrl.env``); None for a PettingZoo env's.
        pettingzoo: the model is a PettingZoo env's: ``env_spec`` names its factory,
            ``env_kwargs`` its arguments, ``action_low`` / ``action_high`` ``(N, A)`` the Box
            the trainer mapped the actions onto.
        metadata: every ``metadata_props`` entry.
    """

    def __init__(self, path: Path | str, trust_env: bool = False) -> None:
        """``trust_env``: import the env class the metadata names even where it is not one of
        flockrl's own modules. A file names a module, and importing it runs that module's code;
        as flockrl never unpickles a checkpoint's objects, it imports only its own modules on a
        file's word unless told to."""
        onnx = _require("onnx")
        ort = _require("onnxruntime")
        from flockrl.envs.spec import flocking_class
        from flockrl.run_config import resolve_config

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no ONNX model at {self.path}")
        from google.protobuf.message import Error as ProtobufError  # type: ignore[import-untyped]

        try:
            model = onnx.load(self.path)
        except (OSError, ProtobufError) as exc:
            raise ValueError(f"{self.path} is not a readable ONNX model ({exc})") from None
        self.metadata = {p.key: p.value for p in model.metadata_props}
        if "flockrl.env" not in self.metadata:
            raise ValueError(f"{self.path} has no flockrl.env metadata: not written by flockrl export")
        spec = self.env_spec = self.metadata["flockrl.env"]
        if not trust_env and spec != "flocking" and not spec.startswith("flockrl."):
            raise ValueError(f"{self.path} names the env {spec!r}, not one of flockrl's: importing "
                             "it runs that module's code, so flockrl does so only when told to "
                             "(flockrl evaluate --onnx FILE --trust-env)")
        self.pettingzoo = "flockrl.env_config" not in self.metadata  # written for flocking runs only
        self._session = ort.InferenceSession(model.SerializeToString(),
                                             providers=["CPUExecutionProvider"])
        self.env_config: FlockingConfig | None = None
        self.env_class: type[FlockingEnv] | None = None
        if self.pettingzoo:
            self._pettingzoo_metadata()
            return
        cls = flocking_class(spec)
        if cls is None:
            raise ValueError(f"{self.path} has a flocking env config but names {spec!r}, which is "
                             "not a flocking env class: not written by flockrl export")
        try:
            env_values = json.loads(self.metadata["flockrl.env_config"])
            if not isinstance(env_values, dict):
                raise ValueError(f"expected a mapping, got a {type(env_values).__name__}")
            self.env_config = resolve_config(None, {}, env_values)[1]
        except ValueError as exc:
            raise ValueError(f"{self.path}: its flockrl.env_config metadata is unusable: {exc}") from None
        obs_dim = self.metadata.get("flockrl.obs_dim")
        if obs_dim is not None and obs_dim != str(self.env_config.obs_dim):
            raise ValueError(f"{self.path}: the model takes observations of {obs_dim} values, its "
                             f"env config gives {self.env_config.obs_dim}")
        self.env_class = cls

    def _pettingzoo_metadata(self) -> None:
        """A PettingZoo run's model: its env's arguments and the Box bounds, read and checked."""
        try:
            self.env_kwargs = json.loads(self.metadata["flockrl.env_kwargs"])
            self.action_low = torch.tensor(json.loads(self.metadata["flockrl.action_low"]))
            self.action_high = torch.tensor(json.loads(self.metadata["flockrl.action_high"]))
            if not isinstance(self.env_kwargs, dict) or self.action_low.shape != self.action_high.shape:
                raise ValueError("env_kwargs must be a mapping and the action bounds of one shape")
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{self.path}: its PettingZoo env metadata (flockrl.env_kwargs, "
                             f"flockrl.action_low, flockrl.action_high) is unusable: {exc}") from None

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        out = self._session.run(None, {"obs": obs.detach().to("cpu", torch.float32).numpy()})[0]
        return torch.from_numpy(out).to(obs.device)
