"""SumTree checked against naive oracles (plain sums and cumsum + searchsorted)."""

import pytest
import torch

from flockrl.buffers import SumTree

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def assert_consistent(st: SumTree) -> None:
    """Every internal node equals the sum of its two children; root equals the leaf sum."""
    tree = st.tree
    p = st.padded
    parents = torch.arange(1, p, device=tree.device)
    torch.testing.assert_close(
        tree[:, parents], tree[:, 2 * parents] + tree[:, 2 * parents + 1], rtol=0, atol=0
    )
    # Padding leaves are never written.
    assert torch.all(tree[:, p + st.capacity :] == 0)
    torch.testing.assert_close(st.total(), st.leaves().sum(dim=1), rtol=1e-12, atol=1e-12)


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
    assert torch.equal(other.tree, st.tree)
    with pytest.raises(ValueError, match="capacity"):
        SumTree(2, 14, "cpu").load_state_dict(st.state_dict())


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
