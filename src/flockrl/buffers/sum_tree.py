"""Batched proportional sum-trees (one per agent), all in torch tensor ops.

Each tree is a binary sum-tree over ``P`` leaves (``P`` = next power of two >= capacity):
a node at depth ``d`` (root at 0, leaves at ``D = log2 P``) holds the sum of the leaves below
it, computed pairwise, ``parent = left + right``, in float64. Only leaves ``[0, capacity)``
are ever written; the padding leaves stay 0 and are therefore never found.

Only some depths are stored: the root, the leaves, depth ``F = min(D, 12)`` (at most 4096
nodes) and every depth where one of :meth:`SumTree.find`'s block stages starts, at most four
levels apart (``F, F + k_1, ..., D``: 12, 16, 20 for a million leaves). The levels in between
are never read, so they are not kept: a stored parent is computed from its block of ``2**k``
descendants by ``k`` rounds of pairwise sums, which gives bit for bit the value the full
binary tree would hold. Keeping them cost the priority update one random write per level
and touched leaf, in memory regions far apart; without them an update touches two regions
(the leaf's block and its ancestor's block), and the tree takes about half the memory.

The ``n_trees`` trees are stacked along a leading axis of every level, so an update or a
search for every agent is one batched tensor op per stage: no per-sample Python loop and no
host/device synchronisation.

Hot paths:

* :meth:`SumTree.update_range` (used by the replay buffer's ``add``) writes a contiguous,
  wrapping range of leaves and refreshes the stored ancestors with slice ops only.
* :meth:`SumTree.update` writes scattered leaves, then per stage gathers the block under
  each touched ancestor, sums it pairwise and writes the ancestor (levels small against the
  batch are recomputed whole instead).
* :meth:`SumTree.find` descends in k-ary stages: one ``searchsorted`` into the cumulative
  sums of depth ``F``, then a search inside each gathered block of descendants.
"""

from __future__ import annotations

import math

import torch

from flockrl.buffers import memory

__all__ = ["SumTree"]

# find(): the first stage resolves this many levels at once with one batched
# searchsorted into the cumsum of the level's nodes (4096 per tree); each later
# stage resolves at most _FIND_CHUNK levels by gathering the node's 2**k
# descendants k levels down (one contiguous block) and searching their cumsum.
# Measured on CPU (torch 2.13, 1 thread) at 1e6 leaves, 5 trees, 1024 masses:
# 12 + (4, 4), 8 + (4, 4, 4) and 14 + (3, 3) were about equally fast (~1.7x less
# CPU time than the binary descent, which does ~11 ops per level); 5-level
# (32-wide) blocks were slower, and the cost is mostly the random block gathers.
# The same stages decide which levels are stored (_layout), so update() follows them.
_FIND_FIRST = 12
_FIND_CHUNK = 4
# update(): a stage whose lower level has at most this many nodes per tree, or at most
# _DENSE_PER_ITEM nodes per updated leaf, recomputes its upper level whole (slice ops)
# instead of gathering the touched blocks (index ops).
_DENSE_NODES = 64
_DENSE_PER_ITEM = 4


# Reads and writes go through 1-D index_select / scatter_: on CPU these stay
# single-threaded for batch-sized inputs, whereas take() and index_put_() are
# split across threads even for a few thousand elements, which is slower and
# degrades by ~100x when cores are oversubscribed (measured, torch 2.13).
def _read(flat: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """``flat[pos]`` for a 1-D ``flat`` and any-shaped long ``pos``."""
    return flat.index_select(0, pos.reshape(-1)).view(pos.shape)


def _write(flat: torch.Tensor, pos: torch.Tensor, values: torch.Tensor) -> None:
    """``flat[pos] = values`` in place (duplicate positions must carry equal values)."""
    flat.scatter_(0, pos.reshape(-1), values.reshape(-1))


# Index dtypes accepted by update(): a float index would be truncated silently by the cast to
# long, a bool one read as 0/1.
_INDEX_DTYPES = frozenset({torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64})


def _check_indices(indices: torch.Tensor, high: int, bound: str, row: str = "row") -> None:
    """Raise ``ValueError`` naming ``indices`` unless it has an integer dtype and, where it
    lives on the CPU, every value is in ``[0, high)`` (``bound`` says what ``high`` is).

    The dtype check is free everywhere. The range check reads two values back, which on the
    CPU costs a few microseconds and on a CUDA device would be a host/device synchronisation,
    so indices on a device are not range-checked (an out-of-range one there corrupts the
    trees, see :meth:`SumTree.update`). ``indices`` must be 2-D (checked before)."""
    if indices.dtype not in _INDEX_DTYPES:
        raise ValueError(
            f"indices: expected an integer dtype (torch.long), got {indices.dtype}"
        )
    if indices.device.type != "cpu" or indices.numel() == 0:
        return
    lo, hi = torch.aminmax(indices)
    if int(lo) < 0 or int(hi) >= high:
        i, j = ((indices < 0) | (indices >= high)).nonzero()[0].tolist()
        raise ValueError(
            f"indices: expected values in [0, {high}) ({bound}), "
            f"got {int(indices[i, j])} at {row} {i}, column {j}"
        )


def _dedupe_keep_last(
    indices: torch.Tensor, values: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Make duplicate indices in each row carry the value of their LAST occurrence.

    ``index_put_``/``scatter_`` with duplicate indices leaves it unspecified (and
    nondeterministic on CUDA) which value is written. Instead of dropping
    duplicates (that would need ragged shapes), every duplicate is given the
    value of the last occurrence, so whichever write wins the result is the same.

    Args:
        indices: ``(n, B)`` long.
        values: ``(n, B)``.

    Returns:
        ``(indices_sorted, values)``, both ``(n, B)``; indices are sorted per row
        (which also makes the subsequent writes more cache friendly).
    """
    batch = indices.shape[1]
    if batch <= 1:
        return indices, values
    # Stable sort keeps equal indices in their original (time) order, so the
    # last element of each run of equal indices is the last occurrence.
    sorted_idx, order = torch.sort(indices, dim=1, stable=True)
    sorted_val = values.gather(1, order)
    is_last = torch.ones_like(sorted_idx, dtype=torch.bool)
    is_last[:, :-1] = sorted_idx[:, 1:] != sorted_idx[:, :-1]
    pos = torch.arange(batch, device=indices.device).expand_as(sorted_idx)
    # Position of the end of each run: a reversed running minimum over the
    # positions of run ends (non-ends get the sentinel ``batch``).
    run_end = torch.where(is_last, pos, torch.full_like(pos, batch))
    run_end = run_end.flip(1).cummin(dim=1).values.flip(1)
    return sorted_idx, sorted_val.gather(1, run_end)


def _pick(cs: torch.Tensor, mass: torch.Tensor, neg_inf: torch.Tensor):
    """One k-ary search step over rows of nonnegative values given as their cumsum.

    Args:
        cs: ``(R, W)`` row-wise inclusive cumulative sums of nonnegative values.
        mass: ``(R, V)`` masses, >= 0.
        neg_inf: 0-dim float64 ``-inf`` on the device.

    Returns:
        ``(residual, i)``, both ``(R, V)``: ``i`` is the smallest column with
        ``cs[:, i] > mass`` (i.e. ``searchsorted(right=True)``), except that
        masses >= the row total (float round-off) get the LAST POSITIVE column
        instead of ``W``; ``residual = mass - cs[:, i - 1]`` (``mass`` for
        ``i = 0``), in ``[0, value_i)`` up to that guard.

    Chosen columns always hold a positive value when the row total is > 0:
    ``cs[i] > mass >= cs[i - 1]`` implies ``value_i > 0``. Capping the mass just
    below the total keeps that true for masses at or above it (and for an
    all-zero row it gives column 0, like the binary descent).
    """
    mass = torch.minimum(mass, torch.nextafter(cs[:, -1:], neg_inf))
    i = torch.searchsorted(cs, mass, right=True)
    # Padding cs with a leading 0 instead costs a full copy of it; this is cheaper.
    prev = cs.gather(1, (i - 1).clamp_(min=0)).masked_fill_(i == 0, 0.0)
    return mass.sub_(prev), i


def _layout(depth: int, first_levels: int = _FIND_FIRST,
            stage_levels: int = _FIND_CHUNK) -> tuple[list[int], list[int]]:
    """The stored depths of a tree with leaves at ``depth``, top down, and the levels each of
    ``find``'s block stages spans: ``F = min(depth, first_levels)``, then stages of at most
    ``stage_levels`` levels, as even as possible (``[12, 16, 20]`` and ``[4, 4]`` for 2**20
    leaves with the defaults)."""
    if first_levels < 0 or stage_levels < 1:
        raise ValueError(f"first_levels must be >= 0 and stage_levels >= 1, got "
                         f"{first_levels} and {stage_levels}")
    first = min(depth, first_levels)
    rest = depth - first
    n_chunks = math.ceil(rest / stage_levels)
    stage_k = [rest // n_chunks + (j < rest % n_chunks) for j in range(n_chunks)]
    depths = [first]
    for k in stage_k:
        depths.append(depths[-1] + k)
    return depths, stage_k


def _pairwise(x: torch.Tensor, k: int) -> torch.Tensor:
    """``k`` rounds of ``left + right`` along the last axis: ``(..., W)`` -> ``(..., W >> k)``,
    the nodes ``k`` levels above the nodes ``x`` of a binary sum-tree."""
    for _ in range(k):
        x = x[..., 0::2] + x[..., 1::2]
    return x


class SumTree:
    """``n_trees`` stacked proportional sum-trees of ``capacity`` leaves each.

    Args:
        n_trees, capacity: as the attributes.
        device: where the nodes live.
        first_levels, stage_levels: the layout (module docstring): :meth:`find` resolves the
            top ``min(depth, first_levels)`` levels in one search and the rest in stages of at
            most ``stage_levels`` levels, and those stages' depths are the ones stored. The
            defaults were the fastest measured; ``benchmarks/buffer_throughput.py
            --tree-layouts`` times others. Every layout gives the same results.

    Attributes:
        n_trees, capacity: as given.
        padded: ``P``, the next power of two >= ``capacity``.
        depth: ``D = log2 P``, the leaves' depth.
        depths: the stored depths, top down (``F, ..., D``; see the module docstring).

    Float64 is used for the sums: parents are always *recomputed* from their children
    (never incrementally updated by deltas), so there is no drift, and float64 keeps the
    root accurate to ~1e-16 relative even for millions of leaves. Priorities are expected to
    be finite and >= 0; this is not checked because checking would force a device
    synchronisation.
    """

    def __init__(self, n_trees: int, capacity: int, device: torch.device | str = "cpu",
                 first_levels: int = _FIND_FIRST, stage_levels: int = _FIND_CHUNK) -> None:
        if int(n_trees) < 1:
            raise ValueError(f"n_trees must be >= 1, got {n_trees}")
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.n_trees = int(n_trees)
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.padded = 1 << (self.capacity - 1).bit_length()  # P
        self.depth = self.padded.bit_length() - 1  # D = log2(P)
        self.depths, self._stage_k = _layout(self.depth, first_levels, stage_levels)
        # One (n_trees, 2**d) tensor per stored depth (huge pages when large: find and update
        # read the lower ones at random), and the roots.
        self._levels = [
            memory.zeros((self.n_trees, 1 << d), dtype=torch.float64, device=self.device)
            for d in self.depths
        ]
        # The roots; where depth 0 is stored (a one-leaf tree, or first_levels=0) it is them.
        self._root = (self._levels[0].view(-1) if self.depths[0] == 0 else
                      torch.zeros(self.n_trees, dtype=torch.float64, device=self.device))
        # (n_trees, 1) offsets of each tree's row in a stored level flattened to 1-D.
        rows = torch.arange(self.n_trees, device=self.device, dtype=torch.long).unsqueeze(1)
        self._row_offsets = [rows << d for d in self.depths]
        self._neg_inf = torch.tensor(-math.inf, dtype=torch.float64, device=self.device)

    @staticmethod
    def storage_bytes(n_trees: int, capacity: int, first_levels: int = _FIND_FIRST,
                      stage_levels: int = _FIND_CHUNK) -> int:
        """Bytes a ``SumTree(n_trees, capacity, ...)`` allocates: its stored levels and roots."""
        depths, _ = _layout((int(capacity) - 1).bit_length(), first_levels, stage_levels)
        return 8 * int(n_trees) * (int(depths[0] > 0) + sum(1 << d for d in depths))

    # ------------------------------------------------------------------ views
    def total(self) -> torch.Tensor:
        """Sum of all leaves per tree, ``(n_trees,)`` float64 (kept up to date in place)."""
        return self._root

    def leaves(self) -> torch.Tensor:
        """Leaf values, ``(n_trees, capacity)`` float64 (a view, do not write to it)."""
        return self._levels[-1][:, : self.capacity]

    def levels(self) -> dict[int, torch.Tensor]:
        """The stored nodes by depth, ``{0: (n_trees, 1), F: (n_trees, 2**F), ..., D: leaves
        (n_trees, P)}`` (views, for inspection and tests; do not write to them)."""
        return {0: self._root.unsqueeze(1), **dict(zip(self.depths, self._levels, strict=True))}

    def leaf_values(self, indices: torch.Tensor) -> torch.Tensor:
        """Leaf values at ``indices`` ``(n_trees, B)`` long, as ``(n_trees, B)`` float64."""
        return _read(self._levels[-1].view(-1), indices + self._row_offsets[-1])

    # ---------------------------------------------------------------- updates
    def _check_batch(self, name: str, t: torch.Tensor) -> None:
        if t.dim() != 2 or t.shape[0] != self.n_trees:
            raise ValueError(
                f"{name}: expected shape ({self.n_trees}, B), got {tuple(t.shape)}"
            )

    @torch.no_grad()
    def update(
        self, indices: torch.Tensor, priorities: torch.Tensor, assume_unique: bool = False
    ) -> None:
        """Set leaves and refresh their ancestors.

        Args:
            indices: ``(n_trees, B)`` integer leaf indices in ``[0, capacity)``.
            priorities: ``(n_trees, B)`` new leaf values (>= 0), any float dtype.
            assume_unique: skip the duplicate handling (a sort) when the caller
                knows each row has distinct indices.

        Duplicate indices within a row are allowed: the value of the last
        occurrence wins (deterministically, also on CUDA).

        Raises:
            ValueError: naming ``indices`` if its dtype is not an integer one (always), or,
                for indices on the CPU, if a value is outside ``[0, capacity)``; nothing is
                modified then. Indices on a CUDA device are not range-checked, since reading
                their values back would synchronise the device: there an out-of-range index
                silently writes a padding leaf (which ``find`` then returns) or, past ``P``,
                another tree's leaves.
        """
        self._check_batch("indices", indices)
        self._check_batch("priorities", priorities)
        if indices.shape != priorities.shape:
            raise ValueError(
                f"priorities: expected shape {tuple(indices.shape)} (same as indices), "
                f"got {tuple(priorities.shape)}"
            )
        _check_indices(indices, self.capacity, "capacity", row="tree")
        if indices.shape[1] == 0:
            return
        indices = indices.to(device=self.device, dtype=torch.long)
        priorities = priorities.to(device=self.device, dtype=torch.float64)
        if not assume_unique:
            indices, priorities = _dedupe_keep_last(indices, priorities)
        _write(self._levels[-1].view(-1), indices + self._row_offsets[-1], priorities)
        dense_nodes = max(_DENSE_NODES, _DENSE_PER_ITEM * indices.shape[1])
        node = indices  # within-level indices of the touched nodes, (n_trees, B)
        for s in reversed(range(len(self._stage_k))):  # bottom up
            k, lower, upper = self._stage_k[s], self._levels[s + 1], self._levels[s]
            node = node >> k  # the ancestor k levels up; its 2**k descendants are one row
            if lower.shape[1] <= dense_nodes:  # a small level: recompute the one above whole
                upper.copy_(_pairwise(lower.view(self.n_trees, -1, 1 << k), k).squeeze(-1))
            else:
                rows = (node + self._row_offsets[s]).view(-1)  # of lower.view(-1, 2**k)
                sums = _pairwise(lower.view(-1, 1 << k).index_select(0, rows), k)
                # Rows sharing an ancestor write equal values, so duplicates are harmless.
                upper.view(-1).index_copy_(0, rows, sums.view(-1))
        self._refresh_root()

    def _refresh_root(self) -> None:
        if self.depths[0] > 0:
            self._root.copy_(_pairwise(self._levels[0], self.depths[0]).view(-1))

    @torch.no_grad()
    def update_range(self, start: int, values: torch.Tensor) -> None:
        """Set ``K`` consecutive leaves ``start, start + 1, ...`` (mod capacity).

        Bit-identical to ``update`` with those (distinct) indices, but the leaves are written
        as at most two contiguous slices and their stored ancestors are refreshed with slice
        ops (the ancestors ``k`` levels above nodes ``[lo, hi)`` are
        ``[lo >> k, ((hi - 1) >> k) + 1)``), no index ops.

        Args:
            start: first leaf, a python int (taken mod ``capacity``).
            values: ``(n_trees, K)`` new leaf values (>= 0), any float dtype, with
                ``K <= capacity``; leaf ``(start + j) % capacity`` gets column ``j``.
        """
        self._check_batch("values", values)
        k = values.shape[1]
        if k > self.capacity:
            raise ValueError(f"values: at most capacity={self.capacity} columns, got {k}")
        if k == 0:
            return
        start = int(start) % self.capacity
        values = values.to(device=self.device, dtype=torch.float64)
        first = min(k, self.capacity - start)  # leaves before the wrap
        segments = [(start, start + first, values[:, :first])]
        if first < k:  # wrapped part [0, k - first), it comes first in leaf order
            segments.insert(0, (0, k - first, values[:, first:]))
        leaves = self._levels[-1]
        for lo, hi, v in segments:
            leaves[:, lo:hi] = v
        self._pull_up([(lo, hi) for lo, hi, _ in segments])

    def _pull_up(self, ranges: list[tuple[int, int]]) -> None:
        """Recompute the stored ancestors of the leaf ranges ``[lo, hi)`` (python ints, sorted,
        disjoint), stage by stage, bottom up (ranges that meet after a stage are merged)."""
        n = self.n_trees
        for s in reversed(range(len(self._stage_k))):
            k, lower, upper = self._stage_k[s], self._levels[s + 1], self._levels[s]
            parents: list[tuple[int, int]] = []
            for lo, hi in ranges:
                lo, hi = lo >> k, ((hi - 1) >> k) + 1
                if parents and lo <= parents[-1][1]:
                    parents[-1] = (parents[-1][0], max(hi, parents[-1][1]))
                else:
                    parents.append((lo, hi))
            for lo, hi in parents:
                block = lower[:, lo << k : hi << k].view(n, hi - lo, 1 << k)
                upper[:, lo:hi] = _pairwise(block, k).squeeze(-1)
            ranges = parents
        self._refresh_root()

    def _rebuild(self) -> None:
        """Recompute every stored level above the leaves from the leaves."""
        self._pull_up([(0, self.padded)])

    # ----------------------------------------------------------------- search
    @torch.no_grad()
    def find(self, mass: torch.Tensor) -> torch.Tensor:
        """Prefix-sum search: the leaf whose cumulative-sum interval contains ``mass``.

        For each ``m = mass[t, b]`` returns the smallest leaf ``j`` with
        ``leaves[t, :j+1].sum() > m`` (same as ``searchsorted(cumsum, m, right=True)``).

        Args:
            mass: ``(n_trees, B)`` values, nominally in ``[0, total)``.

        Returns:
            ``(n_trees, B)`` long leaf indices in ``[0, capacity)``.

        Round-off guard: the descent only enters a child whose sum is > 0, so as
        long as a tree's total is > 0 the result is always a positive leaf
        (masses >= total, e.g. from float error, land on the last positive leaf;
        at every stage a residual >= the sum of the node's block, from round-off,
        lands on the block's last positive entry). Negative and NaN masses count as 0.

        The descent is k-ary: one ``searchsorted`` into the cumsum of depth ``F`` resolves
        the top ``F = min(depth, 12)`` levels, then each stage of k <= 4 levels gathers the
        current node's block of 2**k descendants (one row of the next stored level), takes
        its cumsum and searches it. Sums inside a stage are left-to-right cumsums of the
        nodes, which can differ from the tree's pairwise sums in the last bit: the result is
        exact for exactly representable sums and otherwise off only for masses within
        round-off of a boundary (as is any float search).
        """
        self._check_batch("mass", mass)
        # NaN -> 0 keeps the result in range (searchsorted puts NaN past the end).
        mass = mass.to(device=self.device, dtype=torch.float64).nan_to_num(0.0).clamp_(min=0.0)
        n, b = mass.shape
        # Stage 1: depth F, searched directly in its cumsum (batched over trees). `mass`
        # becomes the residual within the node found.
        mass, node = _pick(self._levels[0].cumsum(1), mass, self._neg_inf)
        # Block stages: the 2**k descendants of `node` k levels down are the contiguous,
        # aligned nodes [node << k, (node + 1) << k) of the next stored level, i.e. row
        # `tree * width + node` of that level viewed as (-1, 2**k).
        for s, k in enumerate(self._stage_k):
            rows = (node + self._row_offsets[s]).view(-1)
            blocks = self._levels[s + 1].view(-1, 1 << k).index_select(0, rows)
            mass, i = _pick(blocks.cumsum_(1), mass.view(-1, 1), self._neg_inf)
            node = (node << k) + i.view(n, b)
            mass = mass.view(n, b)
        return node

    # ------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Plain-tensor/int state (``torch.load(weights_only=True)`` compatible): the leaves,
        ``(n_trees, P)`` float64 including the zero padding; the rest is recomputed on load."""
        return {"n_trees": self.n_trees, "capacity": self.capacity, "leaves": self._levels[-1]}

    def check_state_dict(self, state: dict) -> None:
        """Raise ``ValueError`` naming the field if ``state`` cannot be loaded into this tree.

        Accepts :meth:`state_dict`'s format and the earlier one, which held the whole binary
        heap as ``tree`` ``(n_trees, 2P)`` with the leaves at ``[P, 2P)``.
        """
        for key in ("n_trees", "capacity"):
            if key not in state:
                raise ValueError(f"tree: {key} missing from state dict")
            if int(state[key]) != getattr(self, key):
                raise ValueError(f"{key}: expected {getattr(self, key)}, got {state[key]}")
        key, expected = (
            ("leaves", (self.n_trees, self.padded)) if "leaves" in state
            else ("tree", (self.n_trees, 2 * self.padded))
        )
        if key not in state:
            raise ValueError("tree: neither leaves nor tree in state dict")
        if not isinstance(state[key], torch.Tensor) or tuple(state[key].shape) != expected:
            got = tuple(state[key].shape) if isinstance(state[key], torch.Tensor) else state[key]
            raise ValueError(f"tree: expected {key} of shape {expected}, got {got}")

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        """Restore from :meth:`state_dict` (or the earlier whole-heap format); raises
        ``ValueError`` naming a mismatched field, before changing anything."""
        self.check_state_dict(state)
        leaves = state["leaves"] if "leaves" in state else state["tree"][:, self.padded :]
        self._levels[-1].copy_(leaves)
        self._rebuild()
