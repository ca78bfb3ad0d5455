"""Batched proportional sum-trees (one per agent), all in torch tensor ops.

Layout (per tree, the classic array heap): node 1 is the root, node ``i`` has
children ``2i`` and ``2i + 1``, and the ``P`` leaves (``P`` = next power of two
>= capacity) live at nodes ``[P, 2P)``. Only leaves ``[P, P + capacity)`` are
ever written; the padding leaves stay 0 and are therefore never found.

The ``n_trees`` trees are stacked into one ``(n_trees, 2P)`` tensor so that an
update or a search for every agent is a single batched tensor op per tree
level (``log2 P`` levels, ~20 for a million leaves): no per-sample Python loop
and no host/device synchronisation.

Hot paths (all keep parents exactly ``left + right`` in float64):

* :meth:`SumTree.update_range` (used by the replay buffer's ``add``) writes a
  contiguous, wrapping range of leaves and refreshes the ancestors with one
  strided-slice add per level.
* :meth:`SumTree.update` walks the scattered leaves up with index ops only while
  a level is large, four levels per gather of a 16-node block; the small top levels
  are recomputed whole with slice adds.
* :meth:`SumTree.find` descends in a few k-ary stages (one ``searchsorted`` into
  the cumulative sums of an upper level, then 16-ary block stages) instead of one
  binary step per level.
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
_FIND_FIRST = 12
_FIND_CHUNK = 4
# update(): levels with at most this many nodes per tree, or at most
# _DENSE_PER_ITEM nodes per updated leaf, are recomputed whole (one slice add per
# level) instead of walked with index ops (~6 small ops per level).
_DENSE_NODES = 64
_DENSE_PER_ITEM = 4
# update(): the sparse levels are refreshed this many at a time, from one gather of the
# 2**_WALK_BLOCK nodes under each touched ancestor (a binary walk, one level per step, was
# 23% slower at 1e6 leaves, 5 trees, 1024 updates; 3- and 5-level blocks were slower too).
_WALK_BLOCK = 4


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


class SumTree:
    """``n_trees`` stacked proportional sum-trees of ``capacity`` leaves each.

    Attributes:
        tree: ``(n_trees, 2P)`` float64 node sums (index 0 unused, root at 1).
        n_trees, capacity: as given.
        padded: ``P``, the next power of two >= ``capacity``.
        depth: ``log2 P``, the number of levels above the leaves.

    Float64 is used for the sums: parents are always *recomputed* as
    ``left + right`` (never incrementally updated by deltas), so there is no
    drift, and float64 keeps the root accurate to ~1e-16 relative even for
    millions of leaves. Priorities are expected to be finite and >= 0; this is
    not checked because checking would force a device synchronisation.
    """

    def __init__(self, n_trees: int, capacity: int, device: torch.device | str = "cpu") -> None:
        if int(n_trees) < 1:
            raise ValueError(f"n_trees must be >= 1, got {n_trees}")
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.n_trees = int(n_trees)
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.padded = 1 << (self.capacity - 1).bit_length()  # P
        self.depth = self.padded.bit_length() - 1  # log2(P)
        self.tree = memory.zeros(  # huge pages when large: find/update read it at random
            (self.n_trees, 2 * self.padded), dtype=torch.float64, device=self.device
        )
        # Row offsets into the flattened tree: reads and writes are index_select, scatter_
        # and index_copy_ on flat positions or on rows of tree.view(-1, 2**k).
        self._row_offset = (
            torch.arange(self.n_trees, device=self.device, dtype=torch.long) * 2 * self.padded
        ).unsqueeze(1)
        # find(): levels of the first stage, then the block stages as
        # (k, (n_trees, 1) row offsets into tree.view(-1, 2**k)).
        self._find_first = min(self.depth, _FIND_FIRST)
        rest = self.depth - self._find_first
        n_chunks = math.ceil(rest / _FIND_CHUNK)
        sizes = [rest // n_chunks + (j < rest % n_chunks) for j in range(n_chunks)]
        rows = torch.arange(self.n_trees, device=self.device, dtype=torch.long).unsqueeze(1)
        self._find_stages = [(k, rows * (2 * self.padded >> k)) for k in sizes]
        self._neg_inf = torch.tensor(-math.inf, dtype=torch.float64, device=self.device)

    # ------------------------------------------------------------------ views
    def total(self) -> torch.Tensor:
        """Sum of all leaves per tree, ``(n_trees,)`` float64 (a view of the root)."""
        return self.tree[:, 1]

    def leaves(self) -> torch.Tensor:
        """Leaf values, ``(n_trees, capacity)`` float64 (a view, do not write to it)."""
        return self.tree[:, self.padded : self.padded + self.capacity]

    def leaf_values(self, indices: torch.Tensor) -> torch.Tensor:
        """Leaf values at ``indices`` ``(n_trees, B)`` long, as ``(n_trees, B)`` float64."""
        return _read(self.tree.view(-1), indices + (self.padded + self._row_offset))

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
            indices: ``(n_trees, B)`` integer leaf indices in ``[0, capacity)``
                (not range-checked, to avoid a device sync).
            priorities: ``(n_trees, B)`` new leaf values (>= 0), any float dtype.
            assume_unique: skip the duplicate handling (a sort) when the caller
                knows each row has distinct indices.

        Duplicate indices within a row are allowed: the value of the last
        occurrence wins (deterministically, also on CUDA).
        """
        self._check_batch("indices", indices)
        self._check_batch("priorities", priorities)
        if indices.shape != priorities.shape:
            raise ValueError(
                f"priorities: expected shape {tuple(indices.shape)} (same as indices), "
                f"got {tuple(priorities.shape)}"
            )
        if indices.shape[1] == 0:
            return
        indices = indices.to(device=self.device, dtype=torch.long)
        priorities = priorities.to(device=self.device, dtype=torch.float64)
        if not assume_unique:
            indices, priorities = _dedupe_keep_last(indices, priorities)

        flat = self.tree.view(-1)
        pos = indices + (self.padded + self._row_offset)  # flat positions of the leaves
        _write(flat, pos, priorities)
        # The top `n_dense` levels (small, or dense in touched nodes) are recomputed
        # whole afterwards; below them, the touched ancestors are recomputed from their
        # children's current values, a few levels per stage (_walk_up). Recomputing
        # instead of adding deltas means no drift, and duplicates (equal values after
        # dedupe) give bit-identical parents.
        dense_nodes = max(_DENSE_NODES, _DENSE_PER_ITEM * indices.shape[1])
        n_dense = min(self.depth, dense_nodes.bit_length())  # levels 0 .. n_dense - 1
        self._walk_up(pos, self.depth - n_dense)
        top = 1 << n_dense  # level n_dense is final: refresh everything above it
        self._pull_up([(top, 2 * top)], n_dense)

    def _walk_up(self, pos: torch.Tensor, n_levels: int) -> None:
        """Recompute the ``n_levels`` levels of ancestors above the flat node positions ``pos``
        ``(n_trees, B)``, whose values are final, in stages of up to ``_WALK_BLOCK`` levels.

        A stage reads, for every position, the aligned block of ``2**k`` nodes under its
        ancestor ``k`` levels up (one ``index_select`` of rows of ``tree.view(-1, 2**k)``),
        sums it pairwise level by level exactly as the tree does (``parent = left + right``,
        so the result is bit-identical to a one-level-at-a-time walk), and writes each of
        those levels back as rows of ``tree.view(-1, width)``. Positions sharing a block
        write equal values, so duplicates are harmless.
        """
        tree = self.tree
        local = pos - self._row_offset  # node indices within each tree
        while n_levels > 0:
            k = min(_WALK_BLOCK, n_levels)
            anc = local >> k  # the ancestor k levels up
            # The 2**k nodes below it are one aligned row of tree.view(-1, 2**k).
            sums = tree.view(-1, 1 << k).index_select(
                0, (anc + (self._row_offset >> k)).view(-1))
            for d in range(1, k + 1):  # the levels inside the block, bottom-up
                sums = sums[:, 0::2] + sums[:, 1::2]  # (n * b, 2**(k - d)): parent = left + right
                w = 1 << (k - d)
                tree.view(-1, w).index_copy_(0, (anc + (self._row_offset >> (k - d))).view(-1), sums)
            local, n_levels = anc, n_levels - k

    @torch.no_grad()
    def update_range(self, start: int, values: torch.Tensor) -> None:
        """Set ``K`` consecutive leaves ``start, start + 1, ...`` (mod capacity).

        Bit-identical to ``update`` with those (distinct) indices, but the leaves
        are written as at most two contiguous slices and their ancestors are
        refreshed with one strided-slice add per level (the parents of nodes
        ``[lo, hi)`` are ``[lo >> 1, ((hi - 1) >> 1) + 1)``), no index ops.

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
        p = self.padded
        first = min(k, self.capacity - start)  # leaves before the wrap
        segments = [(start, start + first, values[:, :first])]
        if first < k:  # wrapped part [0, k - first), it comes first in leaf order
            segments.insert(0, (0, k - first, values[:, first:]))
        for lo, hi, v in segments:
            self.tree[:, p + lo : p + hi] = v
        self._pull_up([(p + lo, p + hi) for lo, hi, _ in segments], self.depth)

    def _pull_up(self, ranges: list[tuple[int, int]], n_levels: int) -> None:
        """Recompute ``n_levels`` levels of ancestors of the node ranges ``[lo, hi)``.

        ``ranges`` (python ints, sorted, disjoint, all on one level) are final;
        each level above is refreshed as ``tree[:, p] = tree[:, 2p] + tree[:, 2p + 1]``
        over whole parent ranges with strided slices (ranges that meet are merged).
        """
        tree = self.tree
        for _ in range(n_levels):
            parents: list[tuple[int, int]] = []
            for lo, hi in ranges:
                lo, hi = lo >> 1, ((hi - 1) >> 1) + 1
                if parents and lo <= parents[-1][1]:
                    parents[-1] = (parents[-1][0], max(hi, parents[-1][1]))
                else:
                    parents.append((lo, hi))
            for lo, hi in parents:
                # Children [2lo, 2hi) and parents [lo, hi) never overlap (hi <= 2lo).
                torch.add(
                    tree[:, 2 * lo : 2 * hi : 2],
                    tree[:, 2 * lo + 1 : 2 * hi : 2],
                    out=tree[:, lo:hi],
                )
            ranges = parents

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

        The descent is k-ary: one ``searchsorted`` resolves the top ``min(depth,
        12)`` levels, then each stage of k <= 4 levels gathers the current node's
        block of 2**k descendants, takes its cumsum and searches it. Sums inside a
        stage are left-to-right cumsums of the nodes, which can differ from the
        tree's pairwise sums in the last bit: the result is exact for exactly
        representable sums and otherwise off only for masses within round-off of
        a boundary (as is any float search).
        """
        self._check_batch("mass", mass)
        # NaN -> 0 keeps the result in range (searchsorted puts NaN past the end).
        mass = mass.to(device=self.device, dtype=torch.float64).nan_to_num(0.0).clamp_(min=0.0)
        n, b = mass.shape
        # Stage 1: the level with 2**first nodes per tree, searched directly in its
        # cumsum (batched over trees). `mass` becomes the residual within the node.
        lo = 1 << self._find_first
        mass, i = _pick(self.tree[:, lo : 2 * lo].cumsum(1), mass, self._neg_inf)
        node = i + lo
        # Block stages: the 2**k descendants of `node` k levels down are the
        # contiguous, aligned nodes [node << k, (node + 1) << k), i.e. row
        # `row * (2P >> k) + node` of tree.view(-1, 2**k).
        for k, row_off in self._find_stages:
            blocks = self.tree.view(-1, 1 << k).index_select(0, (node + row_off).view(-1))
            mass, i = _pick(blocks.cumsum_(1), mass.view(-1, 1), self._neg_inf)
            node = (node << k) + i.view(n, b)
            mass = mass.view(n, b)
        return node - self.padded

    # ------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Plain-tensor/int state (``torch.load(weights_only=True)`` compatible)."""
        return {"n_trees": self.n_trees, "capacity": self.capacity, "tree": self.tree}

    def load_state_dict(self, state: dict) -> None:
        """Restore from :meth:`state_dict`; raises ``ValueError`` naming a mismatched field."""
        for key in ("n_trees", "capacity"):
            if int(state[key]) != getattr(self, key):
                raise ValueError(f"{key}: expected {getattr(self, key)}, got {state[key]}")
        tree = state["tree"]
        if tuple(tree.shape) != tuple(self.tree.shape):
            raise ValueError(
                f"tree: expected shape {tuple(self.tree.shape)}, got {tuple(tree.shape)}"
            )
        self.tree.copy_(tree)
