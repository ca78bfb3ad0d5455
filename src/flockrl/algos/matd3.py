"""MATD3 (Ackermann et al., 2019): MADDPG with twin critics, target smoothing and delayed actors.

All ``N`` agents are updated together with batched-weights networks
(:class:`flockrl.nets.StackedMLP`), so there is no Python loop over agents on the
hot path:

* actors ``mu_i(o_i) -> [-1, 1]^A``: one ``StackedMLP`` with ``N`` stacks
  (decentralised execution: agent ``i``'s actor sees only its own observation);
* critics ``Q_i^k(x, a_1..a_N)``, ``k = 1..K``: one ``StackedMLP`` with ``K * N``
  stacks, *k-major* (stack ``k * N + i``), each fed agent ``i``'s own sampled
  batch ``x = concat(o_1..o_N)``, ``a = concat(a_1..a_N)`` (centralised training).

With ``share_params=True`` there is one actor and ``K`` critics shared by all
agents; their inputs get ``one_hot(i, N)`` appended and all agents' rows are
flattened into the batch axis. Internally both cases are handled by *groups*:
``G = N`` groups of ``R = rows`` rows, or ``G = 1`` group of ``R = N * rows``. A shared
network's first layer runs on the agents' rows as they are, the id (and ``own_first``'s
reordering) folded into per-agent first-layer weights (:class:`~flockrl.nets.AgentFirstLayer`),
so no copy of the input carries them.

MADDPG is this class with ``n_critics=1, policy_delay=1, target_noise=0``
(see :mod:`flockrl.algos.maddpg`).

Speed (measured with ``benchmarks/update_throughput.py``; the update is dominated
by batched matmuls): the K critics of an agent share one fused first-layer matmul
(:func:`~flockrl.nets.mlp_forward_shared_input`), every layer is one batched matmul
with the bias handled the fastest way per device (:func:`~flockrl.nets.stacked_linear`),
the actor loss evaluates only critic 1 with detached weights and reuses the critic
input, both losses back-propagate by hand (:mod:`flockrl.backprop`: no graph, gradients
written into buffers kept from step to step; autograd only under autocast), and Adam is fused.
``torch.compile`` of the update stages was tried and was ~10% *slower* on CPU (and
took ~40 s to compile), so the update is plain eager PyTorch.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import torch

from flockrl import backprop
from flockrl.algos.core import (
    bootstrap_target,
    polyak_update,
    smoothed_actions,
    weighted_mse,
    weighted_mse_grad,
)
from flockrl.nets import (
    AgentFirstLayer,
    StackedMLP,
    bf16_matmuls,
    clip_grad_norm_per_stack_,
    mlp_forward,
    mlp_forward_shared_input,
    onednn_fp32_matmuls,
    stacked_linear,
    update_kernels,
)
from flockrl.rng import restore_generator

__all__ = ["MATD3", "BatchLike", "MATD3Config"]


class BatchLike(Protocol):
    """What :meth:`MATD3.update` reads (duck-typed; e.g. ``flockrl.buffers.ReplaySample``).

    Row ``i`` of every field is agent ``i``'s own sampled minibatch (``N`` agents, ``B`` rows).
    """

    @property
    def weights(self) -> torch.Tensor:  # (N, B) importance-sampling weights
        ...

    @property
    def obs(self) -> torch.Tensor:  # (N, B, N, obs_dim) joint observations
        ...

    @property
    def actions(self) -> torch.Tensor:  # (N, B, N, act_dim) joint actions
        ...

    @property
    def rewards(self) -> torch.Tensor:  # (N, B) agent i's own reward
        ...

    @property
    def next_obs(self) -> torch.Tensor:  # (N, B, N, obs_dim)
        ...

    @property
    def terminated(self) -> torch.Tensor:  # (N, B) 1.0 = terminal (no bootstrap)
        ...

    # Optional (read with getattr; ReplayBuffer.sample fills them): ``joint``
    # (N, B, N * (obs_dim + act_dim)) = [obs | actions] of each row, the critic input, and
    # ``next_joint``, the same shape, = [next_obs | scratch]; the learner writes its target
    # actions into the scratch columns. Either may be None.


@dataclass(frozen=True)
class MATD3Config:
    """Hyper-parameters of MATD3 (defaults: the paper's Table II and the TD3 defaults)."""

    n_critics: int = 2
    """Critics per agent K (>= 1); the TD target uses the min over them (2 = TD3's twin)."""
    policy_delay: int = 2
    """Actors and all targets are updated on every ``policy_delay``-th call of update (>= 1)."""
    target_noise: float = 0.2
    """Std of the Gaussian target-policy smoothing noise (>= 0; the paper's critic-action noise)."""
    target_noise_clip: float = 0.5
    """The smoothing noise is clipped to [-c, c] (>= 0; TD3's default)."""
    gamma: float = 0.95
    """Discount factor in [0, 1]."""
    tau: float = 0.01
    """Polyak rate of the target networks in (0, 1] (openai/maddpg: 1 - 0.99)."""
    lr_actor: float = 1e-2
    """Adam learning rate of the actors (> 0)."""
    lr_critic: float = 1e-2
    """Adam learning rate of the critics (> 0)."""
    grad_clip: float = 0.5
    """Max L2 gradient norm of each network (each actor, each critic Q_i^k; > 0, ``math.inf``
    disables). openai/maddpg uses 0.5, applied there to each weight tensor separately."""
    num_units: int = 64
    """Hidden width of every network (>= 1): in -> units -> units -> out."""
    share_params: bool = False
    """One actor and K critics shared by all agents, fed ``one_hot(agent)`` as extra input."""
    own_first: bool = False
    """With ``share_params``: the shared critics read agent ``i``'s own observation and action
    first, then the other agents' in their order (``[o_i, o_others | a_i, a_others]``), instead
    of every agent's in one fixed order; the one-hot id stays. The input holds the same
    numbers either way; only the shared network no longer has to find agent ``i``'s block by
    its id. Own networks each read one fixed order already, so it needs ``share_params``."""
    action_reg: float = 1e-3
    """Weight of ``mean(pre_tanh(mu_i(o_i))^2)`` added to each actor's loss (>= 0; 0 disables).
    openai/maddpg and the MATD3 authors' code add ``1e-3 * mean(flatparam^2)``: without it the
    tanh actors saturate at +-1 at the paper's learning rate of 1e-2 (measured here)."""
    check_finite: bool = True
    """Raise FloatingPointError from update() on a non-finite loss (one host sync per loss)."""
    precision: str = "fp32"
    """Matmul precision of the update: 'fp32', or 'bf16': on CPUs where oneDNN rounds float32
    products to bf16 (AMX) the hidden layers' matmuls multiply in bf16 and accumulate in
    float32, with every tensor float32 (:func:`flockrl.nets.bf16_matmuls`); elsewhere (GPUs,
    AVX512-BF16 CPUs without AMX, older CPUs) autocast runs those matmuls in bfloat16.
    Weights, optimiser state, Q-values, targets and losses stay float32 in both, and acting
    (``act``) is always float32. On the 2-core development CPU (AMX) 'bf16' makes the MATD3
    update about 1.35x faster, on an AVX512-BF16 AMD EPYC (autocast) only 1.03-1.05x faster
    than its fp32 update on oneDNN; on CPUs without native bf16 products (AVX2) autocast
    emulates them, 13x slower, and the first update warns. 'fp32' runs the CPU matmuls on the
    kernels :func:`flockrl.nets.fp32_matmul_route` picks for the CPU, float32 either way."""

    def __post_init__(self) -> None:
        def need(ok: bool, field: str, rule: str) -> None:
            if not ok:
                raise ValueError(f"{field} must be {rule}, got {getattr(self, field)!r}")

        for field in ("n_critics", "policy_delay", "num_units"):
            value = getattr(self, field)
            need(
                isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                field,
                "an integer >= 1",
            )
        for field in ("target_noise", "target_noise_clip", "action_reg"):
            need(_is_real(getattr(self, field)) and getattr(self, field) >= 0, field, "finite >= 0")
        need(_is_real(self.gamma) and 0.0 <= self.gamma <= 1.0, "gamma", "in [0, 1]")
        need(_is_real(self.tau) and 0.0 < self.tau <= 1.0, "tau", "in (0, 1]")
        for field in ("lr_actor", "lr_critic"):
            need(_is_real(getattr(self, field)) and getattr(self, field) > 0, field, "finite > 0")
        need(_is_number(self.grad_clip) and self.grad_clip > 0, "grad_clip", "> 0")
        for field in ("share_params", "own_first", "check_finite"):
            need(isinstance(getattr(self, field), bool), field, "a bool")
        need(self.share_params or not self.own_first, "own_first",
             "False without share_params (each agent's own critic reads one fixed order already)")
        need(self.precision in PRECISIONS, "precision", f"one of {sorted(PRECISIONS)}")


PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}
"""``MATD3Config.precision`` -> the update's reduced matmul dtype (None: float32)."""


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and not math.isnan(x)


def _is_real(x: Any) -> bool:
    return _is_number(x) and math.isfinite(x)


def _adam(params: list[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (measured 2.5x faster per step than foreach on CPU).

    One optimiser over all agents' stacked weights is exactly equivalent to one
    optimiser per agent, because Adam is elementwise.
    """
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # device/dtype without a fused kernel
        return torch.optim.Adam(params, lr=lr, foreach=True)


def _raise_if_nonfinite(name: str, loss: torch.Tensor) -> None:
    """``loss``: ``(N,)`` per-agent losses; raise naming the offending agents (one sync)."""
    if not bool(torch.isfinite(loss).all()):
        bad = [i for i, ok in enumerate(torch.isfinite(loss).tolist()) if not ok]
        raise FloatingPointError(
            f"non-finite {name} loss for agent(s) {bad}: {loss.tolist()} "
            "(check rewards/observations for NaN/inf, or lower the learning rate)"
        )


class MATD3:
    """Batched MATD3 learner for ``n_agents`` agents with continuous actions in [-1, 1].

    Args:
        n_agents: number of agents ``N`` (>= 1).
        obs_dim: per-agent observation size ``O``.
        act_dim: per-agent action size ``A``.
        config: hyper-parameters (default: ``type(self).default_config()``).
        device: where networks live; batches passed to :meth:`update` must be there too.

    Attributes:
        actor, critic: the online :class:`StackedMLP` networks (``G`` and ``K * G`` stacks).
        actor_target, critic_target: their Polyak-averaged copies.
        n_updates: number of :meth:`update` calls so far.
        hand_backward: whether :meth:`update` back-propagates by hand (:mod:`flockrl.backprop`;
            True unless autocast runs the forward passes). False gives autograd the same work:
            the same gradients up to float rounding, slower.
        noise_generator: RNG of the target smoothing noise (seeded from the global torch
            RNG at construction, so ``torch.manual_seed`` makes a run reproducible).
    """

    default_config: ClassVar[Callable[..., MATD3Config]] = MATD3Config
    """The config a learner of this class starts from; called with field overrides."""

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        act_dim: int,
        config: MATD3Config | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        for name, value in (("n_agents", n_agents), ("obs_dim", obs_dim), ("act_dim", act_dim)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.config = config if config is not None else type(self).default_config()
        self.n_agents, self.obs_dim, self.act_dim = int(n_agents), int(obs_dim), int(act_dim)
        self.device = torch.device(device)
        cfg, n, dev = self.config, self.n_agents, self.device

        self.n_groups = 1 if cfg.share_params else n  # G: networks per role
        one_hot_dim = n if cfg.share_params else 0
        self.critic_in_dim = n * (obs_dim + act_dim) + one_hot_dim
        self.actor = StackedMLP(
            self.n_groups, obs_dim + one_hot_dim, act_dim, cfg.num_units, 3, "tanh"
        ).to(dev)
        self.critic = StackedMLP(
            cfg.n_critics * self.n_groups, self.critic_in_dim, 1, cfg.num_units, 3, None
        ).to(dev)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optim = _adam(list(self.actor.parameters()), cfg.lr_actor)
        self.critic_optim = _adam(list(self.critic.parameters()), cfg.lr_critic)

        self.kernels = update_kernels(dev, cfg.precision)
        # 'bf16': oneDNN's bf16 products where its switch rounds (AMX CPUs), autocast elsewhere
        self._bf16_matmuls = self.kernels.bf16 == "onednn-switch"
        # 'fp32' on the CPU: oneDNN's float32 kernels where they are the faster ones
        self._onednn_fp32 = self.kernels.fp32_matmul_route == "onednn"
        # said at the first update (acting and evaluation never multiply in bf16)
        self._warn_emulated_bf16 = self.kernels.bf16 == "autocast-emulated" and dev.type == "cpu"
        # The critic and actor losses back-propagate by hand (flockrl.backprop) into these
        # buffers; under autocast (its casts are autograd's to follow) autograd does it.
        self.hand_backward = not self._autocast_enabled()
        self._critic_grads = backprop.grad_buffers(list(self.critic.parameters()))
        self._actor_grads = backprop.grad_buffers(list(self.actor.parameters()))
        self.noise_generator = torch.Generator(dev)
        self.noise_generator.manual_seed(int(torch.randint(0, 2**62, (1,)).item()))
        self.n_updates = 0
        self._last_actor_loss = torch.full((n,), math.nan, device=dev)

        # Constant index helpers (built once, so the hot path only does tensor ops).
        agents = torch.arange(n, device=dev)
        # Group (stack) that evaluates agent i: i itself, or the single shared net.
        self._group_of = torch.zeros_like(agents) if cfg.share_params else agents
        # Shared networks read the agents' rows as they are: the id and own_first's order go
        # into per-agent first-layer weights (row rows_i[c] of W multiplies column c of the joint)
        self._actor_first = self._critic_first = None
        if cfg.share_params:
            rows = None
            if cfg.own_first:  # agent i's input columns, taken from the fixed-order joint row
                # [o_1 .. o_N | a_1 .. a_N]: (N, D), its own blocks first, then the others' in order
                others = agents.expand(n, n)[~torch.eye(n, dtype=torch.bool, device=dev)].view(n, n - 1)
                order = torch.cat([agents[:, None], others], dim=1)  # (N, N): agent i, then j != i
                obs_cols = (order[:, :, None] * obs_dim + torch.arange(obs_dim, device=dev)).flatten(1)
                act_cols = n * obs_dim + (order[:, :, None] * act_dim
                                          + torch.arange(act_dim, device=dev)).flatten(1)
                rows = torch.argsort(torch.cat([obs_cols, act_cols], dim=1), dim=1)
            self._actor_first = AgentFirstLayer(n, obs_dim)
            self._critic_first = AgentFirstLayer(n, self.critic_in_dim - n, rows)
        # Columns of agent i's own action a_i in its critic's input: (N, A), the first action
        # block with own_first, else block i.
        own_block = torch.zeros_like(agents) if cfg.own_first else agents
        self._own_act_cols = (
            n * obs_dim + own_block[:, None] * act_dim + torch.arange(act_dim, device=dev)
        )

    # ------------------------------------------------------------------ layout
    def _policy(self, net: StackedMLP, obs: torch.Tensor, pre_tanh: bool = False) -> torch.Tensor:
        """``obs (N, M, O)``, row ``i`` = agent ``i``'s observations -> actions ``(N, M, A)``
        (or, with ``pre_tanh``, the actor's outputs before its tanh)."""
        n, m, _ = obs.shape
        out_act = None if pre_tanh else net.out_act
        return mlp_forward(obs, net.layer_params(), out_act,
                           self._actor_first).reshape(n, m, self.act_dim)

    def _critic_input(self, obs: torch.Tensor, actions: torch.Tensor,
                      joint: torch.Tensor | None = None) -> torch.Tensor:
        """``obs (N, B, N, O)``, ``actions (N, B, N, A)`` -> the joint rows ``(N, B, D)``,
        ``D = N * (O + A)``, agent ``i``'s batch in row ``i``: what the critics read (a shared
        critic adds the id and ``own_first``'s order in its first layer).

        ``joint``: the same rows already side by side (a replay sample's
        :attr:`~flockrl.buffers.ReplaySample.joint`), used as is when given.
        """
        n, b = obs.shape[:2]
        if joint is None:
            joint = torch.cat([obs.reshape(n, b, -1), actions.reshape(n, b, -1)], dim=-1)
        return joint

    def _critic_values(self, net: StackedMLP, z: torch.Tensor) -> torch.Tensor:
        """All ``K`` critics of every agent on its own batch: ``(N, B, D)`` -> ``(K, N, B)``."""
        k = self.config.n_critics
        # The K critics of a group read the same rows: fused first layer, no input copy.
        q = mlp_forward_shared_input(z, net.layer_params(), k, first=self._critic_first)
        return q.view(k, self.n_agents, -1)  # from (K*G, R, 1)

    def _target_actions(self, next_obs: torch.Tensor) -> torch.Tensor:
        """Smoothed target actions ``a'_j = mu'_j(o'_j)`` for every agent's batch.

        ``next_obs (N_i, B, N_j, O)`` -> ``(N_i, B, N_j, A)``. Actor ``j`` evaluates
        ``o'_j`` of all ``N_i * B`` sampled rows in one pass (a strided view, no copy).
        """
        n, b = next_obs.shape[:2]
        rows = next_obs.reshape(n * b, n, self.obs_dim).transpose(0, 1)  # (N_j, N_i*B, O)
        a = self._policy(self.actor_target, rows)
        a = smoothed_actions(
            a,
            self.config.target_noise,
            self.config.target_noise_clip,
            generator=self.noise_generator,
        )
        return a.view(n, n, b, self.act_dim).permute(1, 2, 0, 3)

    # ----------------------------------------------------------------- acting
    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, noise_std: float = 0.0, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Decentralised actions ``clip(mu_i(o_i) + N(0, noise_std), -1, 1)``.

        Args:
            obs: ``(..., N, O)`` (any leading batch dims, e.g. parallel worlds).
            noise_std: Gaussian exploration noise std (0: deterministic policy).
            generator: RNG for the noise (default: torch's global generator).

        Returns:
            ``(..., N, A)`` actions on the learner's device.
        """
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if obs.shape[-2:] != (self.n_agents, self.obs_dim):
            raise ValueError(
                f"obs: expected shape (..., {self.n_agents}, {self.obs_dim}), "
                f"got {tuple(obs.shape)}"
            )
        lead = obs.shape[:-2]
        rows = obs.reshape(-1, self.n_agents, self.obs_dim).transpose(0, 1)  # (N, M, O)
        a = self._policy(self.actor, rows).transpose(0, 1)  # (M, N, A)
        if noise_std > 0:
            noise = torch.randn(a.shape, generator=generator, device=a.device, dtype=a.dtype)
            a = (a + noise_std * noise).clamp_(-1.0, 1.0)
        return a.reshape(*lead, self.n_agents, self.act_dim)

    # ----------------------------------------------------------------- update
    def update(self, batch: BatchLike) -> dict[str, Any]:
        """One update of every agent's critics and, on schedule, actors and targets.

        Args:
            batch: a :class:`BatchLike` (e.g. ``ReplaySample``) on the learner's device.

        Returns:
            ``critic_loss (N,)``: ``sum_k mean_b w (Q_i^k - y_i)^2`` before the step;
            ``actor_loss (N,)``: ``-mean_b Q_i^1(x, .., mu_i(o_i), ..) + action_reg *
            mean(pre_i^2)`` (``pre_i`` the actor's output before its tanh) of the last actor
            update (NaN before the first one); ``q_mean (N,)``: mean ``Q_i^1``;
            ``target_mean (N,)``: mean ``y_i``; ``target_spread (N,)``: mean over the batch of
            ``max_k Q'_i^k - min_k Q'_i^k`` at the TD targets' ``(x', a')``, how far the target
            critics disagree where the target bootstraps (0 with one critic);
            ``td_abs (N, B)``: ``max_k |Q_i^k - y_i|``
            for the buffer priorities; ``actor_updated``: python bool. All tensors are
            detached; nothing here calls ``.item()`` (``check_finite`` syncs once per loss).

        Raises:
            FloatingPointError: a loss is non-finite (with ``config.check_finite``).
        """
        self._validate(batch)
        if self._warn_emulated_bf16:
            self._warn_emulated_bf16 = False
            warnings.warn(
                "precision='bf16': this CPU has no native bf16 matmuls (AVX512-BF16 or AMX), so "
                "autocast emulates them; the MATD3 update measured 13x slower than with "
                "precision='fp32' on an AVX2 CPU. Use precision='fp32' here.",
                RuntimeWarning, stacklevel=2)
        with self.matmul_mode():  # forward and backward passes
            return self._update(batch)

    def matmul_mode(self) -> contextlib.AbstractContextManager[None]:
        """The context the update's passes run in: oneDNN's bf16 products (``precision='bf16'``
        on AMX CPUs), oneDNN's float32 kernels (``fp32`` where
        :func:`~flockrl.nets.fp32_matmul_route` picks them), or nothing."""
        if self._bf16_matmuls:
            return bf16_matmuls()
        return onednn_fp32_matmuls(self._onednn_fp32)

    def _update(self, batch: BatchLike) -> dict[str, Any]:
        cfg = self.config
        self.n_updates += 1

        hand = self.hand_backward
        with self._autocast():
            y, spread = self._td_targets(batch)  # (N, B), (N,); no grad
            z = self._critic_input(batch.obs, batch.actions, getattr(batch, "joint", None))
            # (G, R, D), reused by the actor loss
            if hand:
                q, critic_loss = self._critic_loss_by_hand(z, y, batch.weights)
            else:
                q = self._critic_values(self.critic, z)  # (K, N, B), float32 in any precision
                critic_loss = weighted_mse(q, y, batch.weights).sum(0)  # (N,)
        if cfg.check_finite:
            _raise_if_nonfinite("critic", critic_loss)
        self._step(self.critic, self.critic_optim, critic_loss, self._critic_grads if hand else None)
        q = q.detach()

        actor_updated = self.n_updates % cfg.policy_delay == 0
        if actor_updated:
            with self._autocast():
                actor_loss = (self._actor_loss_by_hand if hand else self._actor_loss)(batch, z)
            if cfg.check_finite:
                _raise_if_nonfinite("actor", actor_loss)
            self._step(self.actor, self.actor_optim, actor_loss, self._actor_grads if hand else None)
            self._last_actor_loss = actor_loss.detach()
            self._update_targets()

        return {
            "critic_loss": critic_loss.detach(),
            "actor_loss": self._last_actor_loss,
            "q_mean": q[0].mean(1),
            "target_mean": y.mean(1),
            "target_spread": spread,
            "td_abs": (q - y).abs_().amax(0),
            "actor_updated": actor_updated,
        }

    def _autocast(self) -> torch.autocast:
        """The forward passes' autocast: 'bf16' where oneDNN's bf16 matmuls are not available
        (a no-op context for 'fp32' and on CPUs that have them)."""
        return torch.autocast(self.device.type, dtype=PRECISIONS[self.config.precision],
                              enabled=self._autocast_enabled())

    def _autocast_enabled(self) -> bool:
        return PRECISIONS[self.config.precision] is not None and not self._bf16_matmuls

    @torch.no_grad()
    def _td_targets(self, batch: BatchLike) -> tuple[torch.Tensor, torch.Tensor]:
        """``y_i = r_i + gamma (1 - d_i) min_k Q'_i^k(x', a')``, ``(N, B)``, and the target
        critics' spread ``mean_b (max_k - min_k) Q'_i^k``, ``(N,)``."""
        next_actions = self._target_actions(batch.next_obs)  # (N, B, N, A)
        joint = getattr(batch, "next_joint", None)  # [o'_1 .. o'_N, scratch], see ReplaySample
        if joint is not None:  # the target actions go into the scratch columns: no concatenation
            n, b = next_actions.shape[:2]
            joint[..., n * self.obs_dim:].view(n, b, n, self.act_dim).copy_(next_actions)
        z_next = self._critic_input(batch.next_obs, next_actions, joint)
        next_q = self._critic_values(self.critic_target, z_next)  # (K, N, B)
        y = bootstrap_target(batch.rewards, batch.terminated, self.bootstrap_value(next_q),
                             self.config.gamma)
        return y, (next_q.amax(0) - next_q.amin(0)).mean(1)

    def bootstrap_value(self, next_q: torch.Tensor) -> torch.Tensor:
        """:meth:`target_value`, with its shape checked: ``(K, N, B)`` -> ``(N, B)``. A hook that
        returned another shape would broadcast against the rewards (an unreduced ``(K, N, B)``
        bootstraps each twin from itself) and fail far from its cause, or not at all.

        Raises:
            ValueError: naming the class's hook, the shape expected and the shape returned.
        """
        v = self.target_value(next_q)
        if tuple(v.shape) != tuple(next_q.shape[1:]):
            raise ValueError(
                f"{type(self).__name__}.target_value: expected shape {tuple(next_q.shape[1:])} "
                f"(agents, batch), got {tuple(v.shape)} from next_q of shape "
                f"{tuple(next_q.shape)} (critics, agents, batch)")
        return v

    def target_value(self, next_q: torch.Tensor) -> torch.Tensor:
        """The value the TD target bootstraps from, given every target critic's estimate.

        ``next_q (K, N, B)`` -> ``(N, B)``. MATD3 takes the minimum over its ``K`` critics
        (clipped double Q); with ``K = 1`` (MADDPG) that is the one critic's value. This is the
        hook for learners that combine their critics otherwise (a subclass named by
        ``TrainConfig.algo = 'module:Class'``); the bias measurement reports the same value.
        """
        return next_q.amin(dim=0)

    def _actor_loss(self, batch: BatchLike, z: torch.Tensor | None = None) -> torch.Tensor:
        """``-mean_b Q_i^1(x, a_1 .. mu_i(o_i) .. a_N) + action_reg * mean(pre_i^2)`` per
        agent, ``(N,)``, with ``pre_i`` the actor's output before its tanh.

        Other agents' actions come from the batch (openai/maddpg, MATD3 reference).
        The critic is evaluated with *detached* weights, so the backward pass computes
        only the gradient w.r.t. ``mu_i`` (no critic weight gradients are formed, and
        the critic optimiser can never see this loss). Only critic 1 is evaluated.

        The first layer is linear in its input, and only agent ``i``'s own action
        columns change, so ``h1 = [x, a] W1 + b1 + (mu_i - a_i) W1[a_i rows]``: the
        big ``[x, a] W1`` product needs no gradient at all.
        """
        n = self.n_agents
        own_obs, own_act = self._own_rows(batch)
        pre = self._policy(self.actor, own_obs, pre_tanh=True)  # (N, B, A)
        mu = torch.tanh(pre)

        if z is None:
            z = self._critic_input(batch.obs, batch.actions, getattr(batch, "joint", None))
        rest, _, h = self._actor_critic_first_layer(z, mu, own_act, detach=True)
        q = mlp_forward(torch.relu_(h), rest).view(n, -1)  # (N, B)
        loss = -q.mean(1)
        if self.config.action_reg > 0:
            loss = loss + self.config.action_reg * pre.square().mean((1, 2))
        return loss

    def _own_rows(self, batch: BatchLike) -> tuple[torch.Tensor, torch.Tensor]:
        """Each agent's own observations ``(N, B, O)`` and actions ``(N, B, A)`` in its batch."""
        own_obs = torch.diagonal(batch.obs, dim1=0, dim2=2).permute(2, 0, 1)
        own_act = torch.diagonal(batch.actions, dim1=0, dim2=2).permute(2, 0, 1)
        return own_obs, own_act

    def _actor_critic_first_layer(
        self, z: torch.Tensor, mu: torch.Tensor, own_act: torch.Tensor, detach: bool = False
    ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor, torch.Tensor]:
        """Critic 1's first layer with agent ``i``'s own action replaced by ``mu_i``, before
        its ReLU: ``h = [x, a] W1 + b1 + (mu_i - a_i) W1[a_i rows]``, ``(G, R, H)``; with the
        critic's other layers and the rows ``W1[a_i rows]``, ``(N, A, H)``."""
        layers = self.critic.layer_params(slice(0, self.n_groups), detach=detach)  # k = 1
        (w1, b1), rest = layers[0], layers[1:]
        with torch.no_grad():  # (N, B, H): agent i's rows, a shared critic's per-agent weights
            first = self._critic_first
            h = stacked_linear(z, *(first.weights(w1, b1) if first is not None else (w1, b1)))
        w_own = w1[self._group_of[:, None], self._own_act_cols]
        h = h.add_(torch.bmm(mu - own_act, w_own).view(h.shape))  # in place: h is not saved
        return rest, w_own, h.view(self.n_groups, -1, h.shape[-1])

    @torch.no_grad()
    def _critic_loss_by_hand(
        self, z: torch.Tensor, y: torch.Tensor, weights: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """All critics' values ``(K, N, B)`` and the critic losses ``(N,)``, as the autograd
        path forms them, with the losses' gradients written into ``self._critic_grads``."""
        k = self.config.n_critics
        layers = self.critic.layer_params()
        first = self._critic_first
        out, inputs = backprop.forward(z, layers, k, first)  # (K*G, R, 1)
        q = out.view(k, self.n_agents, -1)
        loss = weighted_mse(q, y, weights).sum(0)
        backprop.backward(inputs, layers, weighted_mse_grad(q, y, weights).view(out.shape),
                          self._critic_grads, n_copies=k, first=first)
        return q, loss

    @torch.no_grad()
    def _actor_loss_by_hand(self, batch: BatchLike, z: torch.Tensor) -> torch.Tensor:
        """:meth:`_actor_loss` ``(N,)``, with its gradients for the actors written into
        ``self._actor_grads``: back through critic 1's layers (no weight gradients) to ``mu_i``,
        through the tanh, then through the actors."""
        n, a = self.n_agents, self.act_dim
        own_obs, own_act = self._own_rows(batch)
        actor_layers = self.actor.layer_params()
        out, actor_inputs = backprop.forward(own_obs, actor_layers, first=self._actor_first)
        pre = out.view(n, -1, a)
        mu = torch.tanh(pre)
        rest, w_own, h = self._actor_critic_first_layer(z, mu, own_act)
        h = torch.relu_(h)
        q, critic_inputs = backprop.forward(h, rest)  # (G, R, 1)
        b = pre.shape[1]
        loss = -q.view(n, b).mean(1)
        dh = backprop.backward(critic_inputs, rest, torch.full_like(q, -1.0 / b), input_grad=True)
        assert dh is not None
        dh = torch.ops.aten.threshold_backward.grad_input(dh, h, 0.0, grad_input=dh)
        dpre = torch.bmm(dh.view(n, b, -1), w_own.transpose(1, 2)).mul_(1.0 - mu.square())
        if self.config.action_reg > 0:
            loss = loss + self.config.action_reg * pre.square().mean((1, 2))
            dpre.add_(pre, alpha=2.0 * self.config.action_reg / (b * a))
        backprop.backward(actor_inputs, actor_layers, dpre.view(out.shape), self._actor_grads,
                          first=self._actor_first)
        return loss

    def _step(self, net: StackedMLP, optim: torch.optim.Optimizer, loss: torch.Tensor,
              grads: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> None:
        """Backward the per-agent losses' sum (agents' params are disjoint), or take the
        gradients formed by hand (``grads``, per layer); clip per net, step."""
        if grads is None:
            optim.zero_grad(set_to_none=True)
            loss.sum().backward()
        else:
            for p, g in zip(net.parameters(), itertools.chain.from_iterable(grads), strict=True):
                p.grad = g
        clip_grad_norm_per_stack_(net.parameters(), self.config.grad_clip)
        optim.step()

    def _update_targets(self) -> None:
        online = [*self.actor.parameters(), *self.critic.parameters()]
        target = [*self.actor_target.parameters(), *self.critic_target.parameters()]
        polyak_update(online, target, self.config.tau)

    def _validate(self, batch: BatchLike) -> None:
        n, o, a = self.n_agents, self.obs_dim, self.act_dim
        b = batch.rewards.shape[-1]
        expected = {
            "weights": (n, b),
            "obs": (n, b, n, o),
            "actions": (n, b, n, a),
            "rewards": (n, b),
            "next_obs": (n, b, n, o),
            "terminated": (n, b),
        }
        for field in ("joint", "next_joint"):  # optional
            if getattr(batch, field, None) is not None:
                expected[field] = (n, b, n * (o + a))
        for field, shape in expected.items():
            got = tuple(getattr(batch, field).shape)
            if got != shape:
                raise ValueError(f"batch.{field}: expected shape {shape}, got {got}")

    # ------------------------------------------------------------ persistence
    _NETS: ClassVar[tuple[str, ...]] = ("actor", "critic", "actor_target", "critic_target")
    _OPTIMS: ClassVar[tuple[str, ...]] = ("actor_optim", "critic_optim")
    _STRUCTURE: ClassVar[tuple[str, ...]] = ("n_critics", "num_units", "share_params", "own_first")
    # what a state saved before a structure field existed was trained with
    _STRUCTURE_BEFORE: ClassVar[dict[str, Any]] = {"own_first": False}

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Every critic of every agent on the same joint states (for diagnostics).

        Args:
            obs: ``(M, N, O)`` joint observations; actions: ``(M, N, A)`` joint actions.

        Returns:
            ``(K, N, M)``: ``Q_i^k(x_m, a_m)``.
        """
        n = self.n_agents
        obs_rep = obs.unsqueeze(0).expand(n, *obs.shape)  # agent i reads every state
        act_rep = actions.unsqueeze(0).expand(n, *actions.shape)
        return self._critic_values(self.critic, self._critic_input(obs_rep, act_rep))

    def state_dict(self) -> dict[str, Any]:
        """Networks, targets, optimiser states, counter and RNG state.

        Only tensors, ints, floats, bools, strings, lists and dicts, so the result
        loads with ``torch.load(..., weights_only=True)``.
        """
        state: dict[str, Any] = {name: getattr(self, name).state_dict() for name in self._NETS}
        state.update({name: getattr(self, name).state_dict() for name in self._OPTIMS})
        state.update(
            n_updates=self.n_updates,
            last_actor_loss=self._last_actor_loss.clone(),
            noise_rng=self.noise_generator.get_state(),
            config=dataclasses.asdict(self.config),
            shapes=[self.n_agents, self.obs_dim, self.act_dim],
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> bool:
        """Restore :meth:`state_dict` output (shapes and network structure must match), from a
        learner on any device.

        Returns:
            whether the target smoothing noise continues its saved stream exactly: False for a
            state saved by a learner on another kind of device (the generator is then seeded
            from it, :func:`flockrl.rng.restore_generator`).
        """
        shapes = [self.n_agents, self.obs_dim, self.act_dim]
        if list(state["shapes"]) != shapes:
            raise ValueError(
                f"state is for (n_agents, obs_dim, act_dim)={state['shapes']}, "
                f"this learner has {shapes}"
            )
        for field in self._STRUCTURE:
            saved = state["config"].get(field, self._STRUCTURE_BEFORE.get(field))
            if saved != getattr(self.config, field):
                raise ValueError(
                    f"state has {field}={saved!r}, this learner has {getattr(self.config, field)!r}"
                )
        for name in self._NETS + self._OPTIMS:
            getattr(self, name).load_state_dict(state[name])
        self.n_updates = int(state["n_updates"])
        self._last_actor_loss = state["last_actor_loss"].to(self.device).clone()
        return restore_generator(self.noise_generator, state["noise_rng"], "learner.noise_rng")
