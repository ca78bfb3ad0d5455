"""SumTree checked against naive oracles (plain sums and cumsum + searchsorted)."""

import pytest
import torch

from flockrl.buffers import SumTree

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def binary_levels(leaves: torch.Tensor) -> list[torch.Tensor]:
    """Oracle: every level of the full binary sum-tree over ``leaves`` ``(n, P)``, index =
    depth (root first), each parent exactly ``left + right``."""
    levels = [leaves]
    while levels[0].shape[1] > 1:
        x = levels[0]
        levels.insert(0, x[:, 0::2] + x[:, 1::2])
    return levels


def assert_consistent(st: SumTree) -> None:
    """Every stored level equals the full binary tree's level at that depth, bit for bit;
    the padding leaves are zero; the root equals the leaf sum."""
    stored = st.levels()
    full = stored[st.depth]
    assert full.shape == (st.n_trees, st.padded)
    assert torch.all(full[:, st.capacity :] == 0)  # padding leaves are never written
    oracle = binary_levels(full)
    assert sorted(stored) == sorted({0, *st.depths})
    for depth, nodes in stored.items():
        assert torch.equal(nodes, oracle[depth]), depth
    torch.testing.assert_close(st.total(), st.leaves().sum(dim=1), rtol=1e-12, atol=1e-12)


def all_nodes(st: SumTree) -> torch.Tensor:
    """Everything the tree stores, flattened (for comparing two trees bit for bit)."""
    return torch.cat([t.reshape(-1) for _, t in sorted(st.levels().items())])


def test_only_the_levels_find_reads_are_stored():
    st = SumTree(2, 1_000_000)
    assert st.depths == [12, 16, 20]
    assert {d: tuple(t.shape) for d, t in st.levels().items()} == {
        0: (2, 1), 12: (2, 4096), 16: (2, 65536), 20: (2, 1 << 20)}
    assert SumTree.storage_bytes(2, 1_000_000) == 8 * 2 * (1 + 4096 + 65536 + (1 << 20))
    assert SumTree(1, 9000).depths == [12, 14]  # depth 14: one stage of two levels
    assert SumTree(1, 4096).depths == [12]
    assert SumTree(1, 5).depths == [3]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("capacity", [1, 2, 7, 100, 1000])
def test_random_batched_updates_match_naive(device, capacity):
    g = torch.Generator().manual_seed(capacity)
    n_trees = 3
    st = SumTree(n_trees, capacity, device)
    naive = torch.zeros(n_trees, capacity, dtype=torch.float64)
    for _ in range(30):
        b = int(torch.randint(1, min(3 * capacity + 2, 200), (1,), generator=g))
        # Index pool smaller than the batch for small capacities -> many duplicates.
        idx = torch.randint(0, capacity, (n_trees, b), generator=g)
        val = torch.rand(n_trees, b, generator=g, dtype=torch.float64) * 10
        st.update(idx.to(device), val.to(device))
        for t in range(n_trees):  # naive oracle: sequential writes, last one wins
            for j in range(b):
                naive[t, idx[t, j]] = val[t, j]
        assert_consistent(st)
        torch.testing.assert_close(st.leaves().cpu(), naive, rtol=0, atol=0)
        torch.testing.assert_close(st.total().cpu(), naive.sum(1), rtol=1e-12, atol=1e-12)


def test_duplicates_last_occurrence_wins():
    st = SumTree(2, 8, "cpu")
    idx = torch.tensor([[3, 3, 5, 3], [0, 1, 0, 0]])
    val = torch.tensor([[1.0, 2.0, 4.0, 5.0], [7.0, 1.0, 8.0, 9.0]])
    st.update(idx, val)
    assert st.leaves()[0, 3] == 5.0 and st.leaves()[0, 5] == 4.0
    assert st.leaves()[1, 0] == 9.0 and st.leaves()[1, 1] == 1.0
    torch.testing.assert_close(st.total(), torch.tensor([9.0, 10.0], dtype=torch.float64))
    assert_consistent(st)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("capacity", [1, 5, 64, 777])
def test_find_matches_searchsorted(device, capacity):
    g = torch.Generator().manual_seed(1 + capacity)
    n_trees = 4
    st = SumTree(n_trees, capacity, device)
    # Dyadic priorities (k / 8) are exact in float64, including some zeros.
    pri = torch.randint(0, 40, (n_trees, capacity), generator=g).double() / 8
    pri[:, 0] += 1.0  # every tree has positive total
    st.update(torch.arange(capacity).expand(n_trees, -1).to(device), pri.to(device))
    total = pri.sum(1, keepdim=True)
    mass = torch.rand(n_trees, 5000, generator=g, dtype=torch.float64) * total
    got = st.find(mass.to(device)).cpu()
    expected = torch.searchsorted(pri.cumsum(1), mass, right=True)
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
    assert torch.all(pri.gather(1, got) > 0)


def test_find_never_returns_zero_leaf_on_round_off():
    # Only leaves [0, 3) are positive; masses at/above the total (float error)
    # must land on the last positive leaf, never on an empty one.
    st = SumTree(1, 10, "cpu")
    st.update(torch.tensor([[0, 1, 2]]), torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64))
    total = float(st.total()[0])
    mass = torch.tensor(
        [[total, total * (1 + 1e-15), total + 1.0, 1e9, -1.0, 0.0]], dtype=torch.float64
    )
    got = st.find(mass)
    assert got.tolist() == [[2, 2, 2, 2, 0, 0]]
    # A zero leaf in the middle is skipped even when the mass sits on its boundary.
    st.update(torch.tensor([[1]]), torch.tensor([[0.0]]))
    assert st.find(torch.tensor([[0.1, 0.0999999, 0.35]], dtype=torch.float64)).tolist() == [
        [2, 0, 2]
    ]


def test_state_dict_roundtrip_weights_only(tmp_path):
    st = SumTree(2, 13, "cpu")
    st.update(torch.randint(0, 13, (2, 20)), torch.rand(2, 20))
    path = tmp_path / "tree.pt"
    torch.save(st.state_dict(), path)
    other = SumTree(2, 13, "cpu")
    other.load_state_dict(torch.load(path, weights_only=True))
    assert torch.equal(all_nodes(other), all_nodes(st))
    with pytest.raises(ValueError, match="capacity"):
        SumTree(2, 14, "cpu").load_state_dict(st.state_dict())
    bad = {**st.state_dict(), "leaves": torch.zeros(2, 8, dtype=torch.float64)}
    with pytest.raises(ValueError, match=r"tree: expected leaves of shape \(2, 16\)"):
        other.load_state_dict(bad)
    assert torch.equal(all_nodes(other), all_nodes(st))  # a refused state changes nothing


@pytest.mark.parametrize("capacity", [13, 5000, 70_000])
def test_loads_the_earlier_whole_heap_format(capacity):
    # Checkpoints before 2026-12-19 stored the full binary heap (n, 2P): node 1 the root,
    # node i's children 2i and 2i + 1, the leaves at [P, 2P).
    g = torch.Generator().manual_seed(capacity)
    st = SumTree(2, capacity)
    st.update(torch.randint(0, capacity, (2, 300), generator=g),
              torch.rand(2, 300, generator=g, dtype=torch.float64))
    heap = torch.zeros(2, 2 * st.padded, dtype=torch.float64)
    for depth, nodes in enumerate(binary_levels(st.levels()[st.depth])):
        heap[:, 1 << depth : 2 << depth] = nodes
    other = SumTree(2, capacity)
    other.load_state_dict({"n_trees": 2, "capacity": capacity, "tree": heap})
    assert torch.equal(all_nodes(other), all_nodes(st))
    assert_consistent(other)
    with pytest.raises(ValueError, match="tree: expected tree of shape"):
        other.load_state_dict({"n_trees": 2, "capacity": capacity, "tree": heap[:, 1:]})


def test_bad_arguments():
    with pytest.raises(ValueError, match="capacity"):
        SumTree(1, 0)
    with pytest.raises(ValueError, match="n_trees"):
        SumTree(0, 4)
    st = SumTree(2, 4)
    with pytest.raises(ValueError, match="indices"):
        st.update(torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="priorities"):
        st.update(torch.zeros(2, 2, dtype=torch.long), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="mass"):
        st.find(torch.zeros(5))


@pytest.mark.parametrize(
    "indices, match",
    [
        ([[0], [-1]], r"indices: expected values in \[0, 5\) \(capacity\), got -1 at tree 1"),
        ([[5], [0]], r"\[0, 5\).*got 5 at tree 0, column 0"),  # a padding leaf
        ([[8], [0]], r"\[0, 5\).*got 8 at tree 0"),  # tree 1's first leaf
        ([[0.5], [1.0]], r"indices: expected an integer dtype.*got torch\.float32"),
    ],
)
def test_update_refuses_bad_indices_before_writing(indices, match):
    st = SumTree(2, 5)  # 8 leaves per tree, 5 to 7 padding
    st.update(torch.arange(5).expand(2, -1), torch.arange(1.0, 11.0).view(2, 5))
    before = all_nodes(st).clone()
    with pytest.raises(ValueError, match=match):
        st.update(torch.tensor(indices), torch.full((2, 1), 1e3))
    assert torch.equal(all_nodes(st), before)
    assert_consistent(st)


# ------------------------------------------------------------------------------
# find(): k-ary descent vs the cumsum + searchsorted oracle, update_range() vs update()


def _dyadic_tree(capacity: int, n_trees: int, zero_frac: float, seed: int) -> torch.Tensor:
    """(n_trees, capacity) priorities k / 8 (exact sums) with many zeros.

    Row 0: scattered zeros; row 1: also a zero run in the middle and a zero tail
    (whole zero subtrees, masses >= total must stop before the tail); row 2
    (if any): a single positive leaf in the middle.
    """
    g = torch.Generator().manual_seed(seed)
    pri = torch.randint(1, 40, (n_trees, capacity), generator=g).double() / 8
    pri[torch.rand(n_trees, capacity, generator=g) < zero_frac] = 0.0
    if n_trees > 1:
        pri[1, capacity // 3 : capacity // 2] = 0.0
        pri[1, capacity - capacity // 4 :] = 0.0
    if n_trees > 2:
        pri[2] = 0.0
        pri[2, capacity // 2] = 0.75
    for t in range(n_trees):  # every tree has a positive total
        if pri[t].sum() == 0:
            pri[t, capacity // 2] = 1.0
    return pri


def _expected_find(pri: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """Oracle: searchsorted into the exact cumsum, masses outside [0, total) clamped
    to the first / last positive leaf (the documented round-off guard)."""
    cs = pri.cumsum(1)
    total = cs[:, -1:]
    m = torch.where(torch.isnan(mass), 0.0, mass).clamp(min=0.0)
    got = torch.searchsorted(cs, m, right=True)
    last_pos = torch.searchsorted(cs, total.contiguous())  # first index reaching the total
    return torch.minimum(got, last_pos)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    # depth 0, 1, 2, 3 (one stage), 12 (one stage, full), 13, 14, 17, 19 (block stages)
    "capacity",
    [1, 2, 3, 5, 8, 4096, 4097, 9000, 70_000, 300_001],
)
@pytest.mark.parametrize("zero_frac", [0.0, 0.5, 0.97])
def test_find_matches_searchsorted_oracle(device, capacity, zero_frac):
    n_trees = 3
    pri = _dyadic_tree(capacity, n_trees, zero_frac, seed=capacity + int(100 * zero_frac))
    st = SumTree(n_trees, capacity, device)
    st.update(torch.arange(capacity).expand(n_trees, -1).to(device), pri.to(device))
    total = pri.sum(1, keepdim=True)
    torch.testing.assert_close(st.total().cpu(), total[:, 0], rtol=0, atol=0)  # exact sums
    g = torch.Generator().manual_seed(7)
    b = 3000
    uniform = torch.rand(n_trees, b, generator=g, dtype=torch.float64) * total
    stratified = (torch.arange(b, dtype=torch.float64) + torch.rand(n_trees, b, generator=g)) * (
        total / b
    )
    # Exact prefix boundaries (a mass equal to a prefix sum goes to the NEXT positive
    # leaf, and past runs of zeros), plus the guard cases at/beyond both ends.
    cs = pri.cumsum(1)
    bounds = cs.gather(1, torch.randint(0, capacity, (n_trees, 500), generator=g))
    special = torch.tensor(
        [0.0, -1.0, -1e300, float("nan"), float("-inf"), float("inf"), 1e300], dtype=torch.float64
    ).expand(n_trees, -1)
    edges = torch.cat([total, total * (1 + 1e-15), total + 1.0, total * 0.999999999], dim=1)
    mass = torch.cat([uniform, stratified, bounds, special, edges], dim=1)
    got = st.find(mass.to(device)).cpu()
    assert got.dtype == torch.long and got.shape == mass.shape
    torch.testing.assert_close(got, _expected_find(pri, mass), rtol=0, atol=0)
    assert torch.all(pri.gather(1, got) > 0)  # never a zero leaf


@pytest.mark.parametrize("device", DEVICES)
def test_find_random_float_tree_round_off(device):
    # Non-dyadic values: the stage cumsums and the pairwise tree sums differ in the
    # last bits. Masses are put exactly on (and next to) the oracle's boundaries so
    # that residuals at or just above a block's sum occur; the result must still be
    # a positive leaf whose interval contains the mass up to round-off.
    capacity, n_trees = 70_000, 2
    g = torch.Generator().manual_seed(3)
    pri = torch.rand(n_trees, capacity, generator=g, dtype=torch.float64) ** 4 * 1e3
    pri[torch.rand(n_trees, capacity, generator=g) < 0.6] = 0.0
    pri[:, -5000:] = 0.0
    st = SumTree(n_trees, capacity, device)
    st.update(torch.arange(capacity).expand(n_trees, -1).to(device), pri.to(device))
    cs = pri.cumsum(1)
    b = cs.gather(1, torch.randint(0, capacity, (n_trees, 4000), generator=g))
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    total = st.total().cpu().unsqueeze(1)
    mass = torch.cat(
        [b, torch.nextafter(b, inf), torch.nextafter(b, -inf), total, torch.nextafter(total, -inf)],
        dim=1,
    )
    got = st.find(mass.to(device)).cpu()
    assert torch.all((got >= 0) & (got < capacity))
    assert torch.all(pri.gather(1, got) > 0)
    tol = 1e-9 * total
    lo = cs.gather(1, got) - pri.gather(1, got)
    hi = cs.gather(1, got)
    m = mass.clamp(max=torch.nextafter(total, -inf))
    assert torch.all((lo - tol <= m) & (m < hi + tol))


def test_find_guard_inside_a_block():
    # Leaves [1, d, d, d] with d = 0.4 ulp(1): their pairwise parent sum is 1 + ulp,
    # but the left-to-right cumsum of the four is exactly 1. A mass of 1.0 is inside
    # the parent's interval [0, 1 + ulp), yet >= the cumsum of its children: it must
    # land on the last positive child, not run past the block into the zero leaves
    # that follow. (capacity 2**14 -> top stage over 4096 nodes of 4 leaves each.)
    capacity = 1 << 14
    d = 0.4 * 2.0**-52
    pri = torch.zeros(1, capacity, dtype=torch.float64)
    pri[0, :4] = torch.tensor([1.0, d, d, d], dtype=torch.float64)
    pri[0, 8:100] = 1.0  # positive leaves further on, after a zero run [4, 8)
    st = SumTree(1, capacity)
    st.update(torch.arange(capacity).unsqueeze(0), pri)
    assert st.levels()[12][0, 0] == 1.0 + 2.0**-52  # the parent of leaves 0..3
    mass = torch.tensor([[1.0, 1.0 + 2.0**-52, 0.0, 1.5, 1e9]], dtype=torch.float64)
    got = st.find(mass)
    assert torch.all(pri.gather(1, got) > 0), got
    assert got[0, 0] < 4 and got[0, 2] == 0 and got[0, 4] == 99


def test_find_empty_batch_and_all_zero_tree():
    st = SumTree(2, 5000)
    assert st.find(torch.zeros(2, 0, dtype=torch.float64)).shape == (2, 0)
    # Total 0: nothing can be sampled, but the result stays in range (leaf 0).
    assert st.find(torch.tensor([[0.0, 1.0], [5.0, -1.0]])).tolist() == [[0, 0], [0, 0]]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("capacity", [1, 2, 3, 5, 8, 13, 100, 1000, 4097])
def test_update_range_matches_update(device, capacity):
    g = torch.Generator().manual_seed(capacity)
    n_trees = 3
    a = SumTree(n_trees, capacity, device)  # update_range
    b = SumTree(n_trees, capacity, device)  # one batched update()
    c = SumTree(n_trees, capacity, device)  # per-element update()
    for step in range(25):
        k = int(torch.randint(0, capacity + 1, (1,), generator=g))
        if step % 5 == 0:
            k = capacity  # full circle
        start = int(torch.randint(0, 3 * capacity, (1,), generator=g))  # taken mod capacity
        if step % 4 == 1:  # wrap-around: the range runs past the last leaf
            start = capacity - 1 - int(torch.randint(0, max(1, k), (1,), generator=g)) % capacity
        val = torch.rand(n_trees, k, generator=g, dtype=torch.float64) * 10
        val[torch.rand(n_trees, k, generator=g) < 0.2] = 0.0
        if step % 3 == 2:  # float32 and an expanded (stride-0) view, as ReplayBuffer.add
            val = val[:, :1].float().expand(-1, k)
        a.update_range(start, val.to(device))
        idx = ((torch.arange(k) + start) % capacity).expand(n_trees, -1)
        b.update(idx.to(device), val.to(device))
        if k <= 40:
            for j in range(k):
                c.update(idx[:, j : j + 1].to(device), val[:, j : j + 1].to(device))
        else:
            c.load_state_dict(b.state_dict())
        assert torch.equal(all_nodes(a), all_nodes(b)), (step, start, k)
        assert torch.equal(all_nodes(a), all_nodes(c)), (step, start, k)
        assert_consistent(a)


def test_update_range_bad_arguments():
    st = SumTree(2, 5)
    with pytest.raises(ValueError, match="values"):
        st.update_range(0, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="capacity"):
        st.update_range(0, torch.zeros(2, 6))
    st.update_range(3, torch.zeros(2, 0))  # no-op
    assert torch.all(all_nodes(st) == 0)


@pytest.mark.parametrize("capacity", [5000, 70_000])
def test_sparse_and_dense_levels_of_update(capacity):
    # Batches small and large relative to the tree, so both the index walk over the
    # lower levels and the whole-level refresh of the top ones are used.
    g = torch.Generator().manual_seed(capacity)
    n_trees = 2
    st = SumTree(n_trees, capacity)
    naive = torch.zeros(n_trees, capacity, dtype=torch.float64)
    for b in (1, 3, 17, 300, 4000, 1, 64):
        idx = torch.randint(0, capacity, (n_trees, b), generator=g)
        idx[:, -1] = idx[:, 0]  # a duplicate: the last occurrence wins
        val = torch.rand(n_trees, b, generator=g, dtype=torch.float64)
        st.update(idx, val)
        for t in range(n_trees):
            for j in range(b):
                naive[t, idx[t, j]] = val[t, j]
        assert torch.equal(st.leaves(), naive)
        assert_consistent(st)


@pytest.mark.parametrize("layout", [(0, 1), (3, 2), (8, 4), (14, 3), (12, 8), (20, 4)])
def test_every_layout_gives_the_same_tree(layout):
    # The layout decides which levels are stored and how find descends, never the results:
    # the same leaves, roots and found leaves as the default layout, bit for bit.
    capacity, n_trees = 70_000, 2
    g = torch.Generator().manual_seed(11)
    ref, st = SumTree(n_trees, capacity), SumTree(n_trees, capacity, "cpu", *layout)
    assert st.depths[-1] == st.depth == 17 and len(st.depths) > 0
    for step in range(6):
        start, k = int(torch.randint(0, capacity, (1,), generator=g)), 20_000
        val = torch.rand(n_trees, k, generator=g, dtype=torch.float64)
        idx = torch.randint(0, capacity, (n_trees, 700), generator=g)
        pri = torch.rand(n_trees, 700, generator=g, dtype=torch.float64) ** 3
        for tree in (ref, st):
            tree.update_range(start, val)
            tree.update(idx, pri)
        assert_consistent(st)
        assert torch.equal(st.total(), ref.total()) and torch.equal(st.leaves(), ref.leaves())
        mass = torch.rand(n_trees, 3000, generator=g, dtype=torch.float64) * ref.total()[:, None]
        assert torch.equal(st.find(mass), ref.find(mass)), step
    assert SumTree.storage_bytes(n_trees, capacity, *layout) == sum(
        t.numel() * 8 for t in st.levels().values())


def test_a_bad_layout_is_refused():
    with pytest.raises(ValueError, match="stage_levels >= 1, got 12 and 0"):
        SumTree(1, 100, "cpu", 12, 0)
