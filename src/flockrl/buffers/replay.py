"""Joint-transition replay buffer with per-agent proportional prioritized sampling.

Prioritized experience replay (Schaul et al., 2016, "proportional" variant) for
a multi-agent off-policy learner (MADDPG / MATD3): every agent keeps its own
priorities (its own critic's TD errors) in its own sum-tree over the *shared*
joint-transition storage, and draws its own minibatch from it. With
``prioritized=False`` the buffer samples uniformly with replacement and returns
the same shapes with unit weights, so learner code is identical in both modes.

Everything lives in preallocated torch tensors on one device. ``add``,
``sample`` and ``update_priorities`` are pure tensor ops (no ``.item()``, no
per-sample Python loops), so they never synchronise a CUDA device. The one value
read back is the range check of ``update_priorities``' indices, done only where
they are on the CPU (where reading them costs microseconds and syncs nothing).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from flockrl.buffers import memory
from flockrl.buffers.sum_tree import SumTree, _check_indices

__all__ = ["ReplayBuffer", "ReplaySample"]


class ReplaySample(NamedTuple):
    """One minibatch per agent, stacked along a leading agent axis.

    With ``N`` agents and batch size ``B``; row ``i`` of every field belongs to
    agent ``i``'s own minibatch (its own sampled transition indices):

    Attributes:
        indices: ``(N, B)`` long, buffer slots sampled by each agent; pass back to
            :meth:`ReplayBuffer.update_priorities` together with agent ``i``'s TD errors.
        weights: ``(N, B)`` float32 importance-sampling weights
            ``(size * P(j)) ** -beta``, normalised by the maximum over the agent's
            batch (all ones when not prioritized).
        obs: ``(N, B, N, obs_dim)`` float32, the joint observations of agent ``i``'s
            sampled transitions (all agents' observations, for a centralised critic).
        actions: ``(N, B, N, act_dim)`` float32, the joint actions.
        rewards: ``(N, B)`` float32, agent ``i``'s OWN reward at its sampled transitions.
        next_obs: ``(N, B, N, obs_dim)`` float32, the joint next observations.
        terminated: ``(N, B)`` float32, agent ``i``'s OWN terminal flag
            (1.0 = true terminal, do not bootstrap; truncation is not a terminal).
        joint: ``(N, B, N * (obs_dim + act_dim))`` float32 or None: each sampled transition's
            joint observation and joint action side by side, ``[o_1 .. o_N, a_1 .. a_N]``,
            i.e. a centralised critic's input. ``obs`` and ``actions`` are views into it.
        next_joint: the same shape or None: ``[o'_1 .. o'_N]`` followed by ``N * act_dim``
            scratch columns, which a learner may overwrite with its target actions to get
            the target critics' input without a copy. ``next_obs`` is a view into it.

    :meth:`ReplayBuffer.sample` fills ``joint`` and ``next_joint``; a sample built by hand may
    leave them None (learners then concatenate ``obs`` and ``actions`` themselves).
    """

    indices: torch.Tensor
    weights: torch.Tensor
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    joint: torch.Tensor | None = None
    next_joint: torch.Tensor | None = None


# Storage fields with their per-transition trailing shapes (filled in per instance).
_FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")


class ReplayBuffer:
    """Ring buffer of joint transitions with per-agent prioritized replay.

    Args:
        capacity: maximum number of joint transitions kept (>= 1); the oldest are
            overwritten first.
        n_agents: number of agents ``N`` (>= 1).
        obs_dim: per-agent observation size (>= 1).
        act_dim: per-agent action size (>= 1).
        device: where storage, trees and all returned tensors live.
        prioritized: proportional prioritized sampling if True, uniform otherwise.
        alpha: priority exponent (>= 0; 0 means uniform probabilities).
        eps: added to ``|td|`` (> 0) so that every transition stays sampleable.

    Attributes:
        obs, next_obs: ``(capacity, N, obs_dim)`` float32 storage.
        actions: ``(capacity, N, act_dim)`` float32 storage.
            ``obs`` and ``actions`` are views into one ``(capacity, N * (obs_dim + act_dim))``
            table (a transition's row is a centralised critic's input), ``next_obs`` into a
            second one whose last ``N * act_dim`` columns stay 0: one gather per table gives
            :attr:`ReplaySample.joint` and :attr:`ReplaySample.next_joint`, no concatenation.
        rewards, terminated: ``(capacity, N)`` float32 storage.
        size: number of valid transitions (python int); slots ``[0, size)`` are filled.
        cursor: next slot to write (python int).
        max_priority: ``(N,)`` float64 largest raw priority ``|td| + eps`` seen per
            agent (starts at 1.0); new transitions enter with ``max_priority ** alpha``.
        tree: the :class:`SumTree` of leaf values ``p ** alpha`` (None if uniform).
    """

    def __init__(
        self,
        capacity: int,
        n_agents: int,
        obs_dim: int,
        act_dim: int,
        device: torch.device | str = "cpu",
        prioritized: bool = True,
        alpha: float = 0.6,
        eps: float = 1e-6,
    ) -> None:
        for name, value in (
            ("capacity", capacity),
            ("n_agents", n_agents),
            ("obs_dim", obs_dim),
            ("act_dim", act_dim),
        ):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not (math.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be finite and >= 0, got {alpha!r}")
        if not (math.isfinite(eps) and eps > 0):
            raise ValueError(f"eps must be finite and > 0, got {eps!r}")

        memory.check_fits(
            self.storage_bytes(capacity, n_agents, obs_dim, act_dim, prioritized), device,
            f"a replay buffer of {int(capacity):,} joint transitions of {int(n_agents)} agents "
            f"(obs_dim {int(obs_dim)}, act_dim {int(act_dim)})",
            "lower its capacity (flockrl train --buffer-size)",
        )
        self.capacity = int(capacity)
        self.n_agents = int(n_agents)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.device = torch.device(device)
        self.prioritized = bool(prioritized)
        self.alpha = float(alpha)
        self.eps = float(eps)

        n = self.n_agents
        # Trailing (per-transition) shapes, used for storage and input validation.
        self._shapes: dict[str, tuple[int, ...]] = {
            "obs": (n, self.obs_dim),
            "actions": (n, self.act_dim),
            "rewards": (n,),
            "next_obs": (n, self.obs_dim),
            "terminated": (n,),
        }
        # Storage: a float32 (capacity, *shape) tensor per field of _FIELDS, which the other
        # methods reach generically through getattr(self, name). obs and actions are views of
        # the joint table, next_obs of the next-joint table (see the class docstring).
        def storage(*shape: int) -> torch.Tensor:
            return memory.zeros((self.capacity, *shape), dtype=torch.float32, device=self.device)

        n_obs = n * self.obs_dim
        self._joint = storage(n_obs + n * self.act_dim)
        self._next_joint = storage(n_obs + n * self.act_dim)
        self.obs: torch.Tensor = self._joint[:, :n_obs].unflatten(1, (n, self.obs_dim))
        self.actions: torch.Tensor = self._joint[:, n_obs:].unflatten(1, (n, self.act_dim))
        self.rewards: torch.Tensor = storage(n)
        self.next_obs: torch.Tensor = self._next_joint[:, :n_obs].unflatten(1, (n, self.obs_dim))
        self.terminated: torch.Tensor = storage(n)
        self.size = 0
        self.cursor = 0
        # Kept as a tensor (not a python float) so update_priorities never syncs.
        self.max_priority = torch.ones(n, dtype=torch.float64, device=self.device)
        self.tree: SumTree | None = (
            SumTree(n, self.capacity, self.device) if self.prioritized else None
        )
        self._agent_ids = torch.arange(n, device=self.device).unsqueeze(1)  # (N, 1)

    @staticmethod
    def storage_bytes(capacity: int, n_agents: int, obs_dim: int, act_dim: int,
                      prioritized: bool = True) -> int:
        """Bytes the buffer's preallocated storage takes: the two joint tables, rewards and
        terminal flags (float32), and with ``prioritized`` the ``N`` sum-trees
        (:meth:`SumTree.storage_bytes`, about ``1.07 P`` float64 nodes each, ``P`` the next
        power of two >= ``capacity``)."""
        c, n = int(capacity), int(n_agents)
        table = 2 * c * n * (int(obs_dim) + int(act_dim)) + 2 * c * n
        tree = SumTree.storage_bytes(n, c) if prioritized else 0
        return 4 * table + tree

    def __len__(self) -> int:
        return self.size

    # -------------------------------------------------------------------- add
    @torch.no_grad()
    def add(self, obs, actions, rewards, next_obs, terminated) -> None:
        """Append ``T`` joint transitions (e.g. one per parallel world).

        Args:
            obs: ``(T, N, obs_dim)``.
            actions: ``(T, N, act_dim)``.
            rewards: ``(T, N)``.
            next_obs: ``(T, N, obs_dim)``.
            terminated: ``(T, N)``, bool or float (1.0 = true terminal).

        Tensors (any device/dtype) or array-likes are accepted and copied in as
        float32. Writes start at :attr:`cursor` and wrap around, overwriting the
        oldest transitions; if ``T > capacity`` only the last ``capacity`` are kept
        (as if all ``T`` had been written one after another). New transitions get
        each agent's current max priority.
        """
        values = {
            "obs": obs,
            "actions": actions,
            "rewards": rewards,
            "next_obs": next_obs,
            "terminated": terminated,
        }
        batch: dict[str, torch.Tensor] = {}
        n_new: int | None = None
        for name in _FIELDS:
            t = torch.as_tensor(values[name], device=self.device).to(torch.float32)
            expected = self._shapes[name]
            if t.dim() != 1 + len(expected) or tuple(t.shape[1:]) != expected:
                exp = ", ".join(["T", *map(str, expected)])
                raise ValueError(f"{name}: expected shape ({exp}), got {tuple(t.shape)}")
            if n_new is None:
                n_new = t.shape[0]
            elif t.shape[0] != n_new:
                raise ValueError(
                    f"{name}: leading dimension T={t.shape[0]} differs from obs T={n_new}"
                )
            batch[name] = t
        assert n_new is not None
        if n_new == 0:
            return

        # Keep only what survives: the last `capacity` transitions. Skipping the
        # first `drop` ones still advances their slots, so positions are as if
        # they had been written one by one.
        keep = min(n_new, self.capacity)
        drop = n_new - keep
        start = (self.cursor + drop) % self.capacity
        # The slots are the contiguous range [start, start + keep) mod capacity: at
        # most two slice copies per field (plain copies, no index ops).
        first = min(keep, self.capacity - start)  # slots before the wrap
        for name in _FIELDS:
            src, dst = batch[name][drop:], getattr(self, name)
            dst[start : start + first] = src[:first]
            if first < keep:
                dst[: keep - first] = src[first:]

        if self.tree is not None:
            leaf = (self.max_priority**self.alpha).unsqueeze(1).expand(-1, keep)
            self.tree.update_range(start, leaf)

        self.cursor = (self.cursor + n_new) % self.capacity
        self.size = min(self.size + n_new, self.capacity)

    # ----------------------------------------------------------------- sample
    @torch.no_grad()
    def sample(
        self, batch_size: int, beta: float = 0.4, generator: torch.Generator | None = None
    ) -> ReplaySample:
        """Draw an independent minibatch of ``batch_size`` transitions for every agent.

        Prioritized: stratified proportional sampling per agent, i.e. ``[0, total_i)``
        is split into ``batch_size`` equal segments and one uniform mass is drawn
        in each, so ``P_i(j) = p_ij**alpha / sum_k p_ik**alpha``. Importance weights
        are ``w = (size * P(j)) ** -beta`` divided by the agent's batch maximum.
        Uniform: indices uniform with replacement, weights 1.

        Args:
            batch_size: ``B`` >= 1 (may exceed :attr:`size`; sampling is with replacement).
            beta: importance-sampling exponent (>= 0; typically annealed 0.4 -> 1).
            generator: ``torch.Generator`` on the buffer's device for reproducible
                draws (default: torch's global generator).

        Returns:
            A :class:`ReplaySample` (see its docstring for shapes).

        Raises:
            RuntimeError: if the buffer is empty.
        """
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty ReplayBuffer (size == 0); add first")
        if isinstance(batch_size, bool) or int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if not (math.isfinite(beta) and beta >= 0):
            raise ValueError(f"beta must be finite and >= 0, got {beta!r}")
        b, n = int(batch_size), self.n_agents

        if self.tree is None:
            idx = torch.randint(
                0, self.size, (n, b), generator=generator, device=self.device, dtype=torch.long
            )
            weights = torch.ones(n, b, dtype=torch.float32, device=self.device)
        else:
            total = self.tree.total().unsqueeze(1)  # (N, 1)
            u = torch.rand(n, b, generator=generator, device=self.device, dtype=torch.float64)
            strata = torch.arange(b, device=self.device, dtype=torch.float64)
            mass = (strata + u) * (total / b)  # one uniform draw per segment of [0, total)
            # Round-off guard (belt and braces: find() never enters empty subtrees).
            idx = self.tree.find(mass).clamp_(max=self.size - 1)
            prob = self.tree.leaf_values(idx) / total  # P_i(j), (N, B)
            weights = (prob * self.size).pow(-beta)
            weights = (weights / weights.amax(dim=1, keepdim=True)).to(torch.float32)

        # Agent i's joint transitions: one gather per table. index_select on the flattened
        # slot index is several times faster than advanced indexing `self.obs[idx]` on CPU.
        flat_idx = idx.reshape(-1)
        joint = self._joint.index_select(0, flat_idx).view(n, b, -1)
        next_joint = self._next_joint.index_select(0, flat_idx).view(n, b, -1)
        n_obs = n * self.obs_dim

        # Own reward / flag of agent i: element (idx[i, b], i) of the (capacity, N) table.
        own = (idx * n + self._agent_ids).reshape(-1)

        def own_entry(storage: torch.Tensor) -> torch.Tensor:
            return storage.view(-1).index_select(0, own).view(n, b)

        return ReplaySample(
            indices=idx,
            weights=weights,
            obs=joint[..., :n_obs].unflatten(-1, (n, self.obs_dim)),  # (N, B, N, obs_dim)
            actions=joint[..., n_obs:].unflatten(-1, (n, self.act_dim)),
            rewards=own_entry(self.rewards),  # (N, B)
            next_obs=next_joint[..., :n_obs].unflatten(-1, (n, self.obs_dim)),
            terminated=own_entry(self.terminated),
            joint=joint,
            next_joint=next_joint,
        )

    # ------------------------------------------------------------- priorities
    @torch.no_grad()
    def update_priorities(self, indices: torch.Tensor, td_abs: torch.Tensor) -> None:
        """Set per-agent priorities from TD errors: ``p = |td| + eps``, leaf ``p ** alpha``.

        Args:
            indices: ``(N, B)`` long, as returned in :attr:`ReplaySample.indices`:
                row ``i`` holds agent ``i``'s slots, each in ``[0, size)``.
            td_abs: ``(N, B)`` TD errors (absolute value taken here; detached).

        Duplicate indices in a row: the last occurrence wins. When not prioritized the
        arguments are still checked, and nothing else happens.

        Raises:
            ValueError: naming the argument, if a shape does not match, if ``indices``
                is not of an integer dtype (a float index would be truncated), or, for
                ``indices`` on the CPU, if a value is outside ``[0, size)``. Nothing is
                modified then (trees and :attr:`max_priority`).

        Indices on a CUDA device are not range-checked: reading their values back would
        synchronise the device on every learner step. There an out-of-range index silently
        corrupts the trees (``-1`` or ``capacity`` writes a padding leaf, which sampling
        then returns; ``>= P`` writes the next agent's tree; ``[size, capacity)`` gives an
        unfilled slot mass), so pass back only :attr:`ReplaySample.indices`.
        """
        if indices.dim() != 2 or indices.shape[0] != self.n_agents:
            raise ValueError(
                f"indices: expected shape ({self.n_agents}, B), got {tuple(indices.shape)}"
            )
        if tuple(td_abs.shape) != tuple(indices.shape):
            raise ValueError(
                f"td_abs: expected shape {tuple(indices.shape)} (same as indices), "
                f"got {tuple(td_abs.shape)}"
            )
        # size, not capacity: a slot not yet filled must not get mass either.
        _check_indices(indices, self.size, "size, the transitions held", row="agent")
        if self.tree is None:
            return
        p = td_abs.detach().to(device=self.device, dtype=torch.float64).abs() + self.eps
        if p.shape[1] > 0:
            torch.maximum(self.max_priority, p.amax(dim=1), out=self.max_priority)
        self.tree.update(indices, p.pow(self.alpha))

    # ------------------------------------------------------------ persistence
    def _config(self) -> dict:
        return {
            "capacity": self.capacity,
            "n_agents": self.n_agents,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "prioritized": self.prioritized,
            "alpha": self.alpha,
            "eps": self.eps,
        }

    def state_dict(self) -> dict:
        """Checkpointable state: config, ``size``, ``cursor``, storage ``[0, size)``,
        ``max_priority`` and the tree (``None`` if uniform).

        Contains only tensors, ints, floats, bools, None and dicts, so it
        round-trips through ``torch.save`` / ``torch.load(weights_only=True)``.
        Tensors may alias the live storage: clone them if you keep the dict
        around while adding.
        """
        full = self.size == self.capacity
        # Clone partial slices: torch.save of a view would write the whole storage.
        storage = {
            name: getattr(self, name) if full else getattr(self, name)[: self.size].clone()
            for name in _FIELDS
        }
        return {
            **self._config(),
            "size": self.size,
            "cursor": self.cursor,
            **storage,
            "max_priority": self.max_priority,
            "tree": None if self.tree is None else self.tree.state_dict(),
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        """Restore from :meth:`state_dict` (tensors are moved to this buffer's device).

        Raises:
            ValueError: naming the field whose config value or tensor shape does
                not match this buffer (nothing is modified in that case).
        """
        for key, value in self._config().items():
            if key not in state:
                raise ValueError(f"{key}: missing from state dict")
            if state[key] != value:
                raise ValueError(f"{key}: expected {value!r}, got {state[key]!r}")
        size, cursor = int(state["size"]), int(state["cursor"])
        if not 0 <= size <= self.capacity:
            raise ValueError(f"size: expected 0 <= size <= {self.capacity}, got {size}")
        if not 0 <= cursor < self.capacity:
            raise ValueError(f"cursor: expected 0 <= cursor < {self.capacity}, got {cursor}")
        for name in _FIELDS:
            expected = (size, *self._shapes[name])
            if tuple(state[name].shape) != expected:
                raise ValueError(
                    f"{name}: expected shape {expected}, got {tuple(state[name].shape)}"
                )
        if tuple(state["max_priority"].shape) != (self.n_agents,):
            raise ValueError(
                f"max_priority: expected shape ({self.n_agents},), "
                f"got {tuple(state['max_priority'].shape)}"
            )
        if self.tree is not None:
            if state["tree"] is None:
                raise ValueError("tree: missing from state dict of a prioritized buffer")
            self.tree.check_state_dict(state["tree"])

        # All checks passed: now mutate.
        for name in _FIELDS:
            dst = getattr(self, name)
            dst[:size] = state[name]
            dst[size:] = 0
        self.max_priority.copy_(state["max_priority"])
        if self.tree is not None:
            self.tree.load_state_dict(state["tree"])
        self.size, self.cursor = size, cursor
