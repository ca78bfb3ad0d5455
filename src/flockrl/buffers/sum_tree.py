"""Batched proportional sum-trees (one per agent), all in torch tensor ops.

Layout (per tree, the classic array heap): node 1 is the root, node ``i`` has
children ``2i`` and ``2i + 1``, and the ``P`` leaves (``P`` = next power of two
>= capacity) live at nodes ``[P, 2P)``. Only leaves ``[P, P + capacity)`` are
ever written; the padding leaves stay 0 and are therefore never found.

The ``n_trees`` trees are stacked into one ``(n_trees, 2P)`` tensor so that an
update or a search for every agent is a single batched tensor op per tree
level (``log2 P`` levels, ~20 for a million leaves): no per-sample Python loop
and no host/device synchronisation.
"""

from __future__ import annotations

import torch

__all__ = ["SumTree"]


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
        self.tree = torch.zeros(
            self.n_trees, 2 * self.padded, dtype=torch.float64, device=self.device
        )
        # Row offsets into the flattened tree: all reads/writes are 1-D
        # index_select/scatter_ on flat positions (see _read/_write).
        self._row_offset = (
            torch.arange(self.n_trees, device=self.device, dtype=torch.long) * 2 * self.padded
        ).unsqueeze(1)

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
        off = self._row_offset  # even, so `pos ^ 1` is the sibling within the same tree
        node = indices + self.padded
        value = priorities
        _write(flat, node + off, value)
        # Walk up one level at a time: parent = child + sibling, i.e. each touched
        # parent is recomputed from its two children's current values (the level
        # below is fully written first). Float addition is commutative, so two
        # children of one parent in the batch yield bit-identical parent values,
        # and duplicates (equal values after dedupe) do too; recomputing instead
        # of adding deltas means no accumulated drift.
        for _ in range(self.depth):
            value = value + _read(flat, (node + off) ^ 1)
            node = node >> 1
            _write(flat, node + off, value)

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
        (masses >= total, e.g. from float error, land on the last positive leaf).
        """
        self._check_batch("mass", mass)
        mass = mass.to(device=self.device, dtype=torch.float64).clamp(min=0.0)
        flat = self.tree.view(-1)
        off = self._row_offset
        node = torch.ones_like(mass, dtype=torch.long)
        for _ in range(self.depth):
            left_pos = 2 * node + off
            left = _read(flat, left_pos)
            go_right = (mass >= left) & (_read(flat, left_pos + 1) > 0)
            mass = torch.where(go_right, mass - left, mass)
            node = 2 * node + go_right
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
