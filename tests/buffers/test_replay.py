"""ReplayBuffer: ring semantics, per-agent prioritized sampling, weights, persistence."""

import numpy as np
import pytest
import torch
from scipy.stats import chisquare

# the sibling test module (pytest puts its folder on sys.path)
from test_sum_tree import assert_consistent

from flockrl.buffers import ReplayBuffer, ReplaySample

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
N, OBS, ACT = 2, 3, 2


def make_batch(start: int, t: int, n: int = N, obs: int = OBS, act: int = ACT):
    """T transitions whose contents encode their global index ``k`` (and agent ``i``)."""
    k = torch.arange(start, start + t, dtype=torch.float32)
    i = torch.arange(n, dtype=torch.float32)
    code = 100 * k[:, None] + i[None, :]  # (T, N)
    return {
        "obs": code[:, :, None].expand(t, n, obs).clone(),
        "actions": -code[:, :, None].expand(t, n, act).clone(),
        "rewards": code.clone(),
        "next_obs": code[:, :, None].expand(t, n, obs) + 0.5,
        "terminated": ((k[:, None] + i[None, :]) % 3 == 0),  # bool, differs per agent
    }


def filled(capacity=8, n=N, device="cpu", **kw) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, n, OBS, ACT, device=device, **kw)
    buf.add(**{k: v.to(device) for k, v in make_batch(0, capacity, n=n).items()})
    return buf


def draw_counts(buf: ReplayBuffer, n_draws: int, batch: int, seed: int, beta=0.4) -> np.ndarray:
    g = torch.Generator(device=buf.device).manual_seed(seed)
    counts = torch.zeros(buf.n_agents, buf.capacity, dtype=torch.long, device=buf.device)
    for _ in range(n_draws // batch):
        idx = buf.sample(batch, beta, generator=g).indices
        counts.scatter_add_(1, idx, torch.ones_like(idx))
    return counts.cpu().numpy()


@pytest.mark.parametrize("device", DEVICES)
def test_sampling_frequencies_match_per_agent_priorities(device):
    alpha = 0.6
    buf = filled(8, device=device, alpha=alpha)
    td = torch.stack([torch.arange(1.0, 9.0), torch.arange(8.0, 0.0, -1) ** 2])  # (N, 8)
    buf.update_priorities(torch.arange(8).expand(N, -1).to(device), td.to(device))
    p = (td.double() + buf.eps) ** alpha
    expected = (p / p.sum(1, keepdim=True)).numpy()  # (N, 8), differs per agent
    n_draws = 200_000
    counts = draw_counts(buf, n_draws, batch=1000, seed=0)
    for i in range(N):
        assert counts[i].sum() == n_draws
        assert chisquare(counts[i], expected[i] * n_draws).pvalue > 1e-3
        # ...and is clearly NOT the other agent's distribution.
        assert chisquare(counts[i], expected[1 - i] * n_draws).pvalue < 1e-12


def test_uniform_mode_frequencies_weights_and_shapes():
    uni = filled(8, prioritized=False)
    per = filled(8, prioritized=True)
    g = torch.Generator().manual_seed(0)
    s_uni, s_per = uni.sample(16, 0.4, generator=g), per.sample(16, 0.4, generator=g)
    for field in ReplaySample._fields:
        a, b = getattr(s_uni, field), getattr(s_per, field)
        assert a.shape == b.shape and a.dtype == b.dtype, field
    assert torch.all(s_uni.weights == 1.0)
    uni.update_priorities(s_uni.indices, torch.rand(N, 16))  # no-op, no error
    assert uni.tree is None
    counts = draw_counts(uni, 80_000, batch=1000, seed=1)
    for i in range(N):
        assert chisquare(counts[i]).pvalue > 1e-3


@pytest.mark.parametrize("device", DEVICES)
def test_importance_weights_match_hand_formula(device):
    alpha, beta, eps = 0.7, 0.55, 1e-3
    # partially filled, so only the `size` filled slots may be drawn. (`size` itself cancels
    # in weights normalised by the batch maximum: they cannot tell it from capacity.)
    cap, size = 16, 11
    buf = ReplayBuffer(cap, N, OBS, ACT, device=device, alpha=alpha, eps=eps)
    buf.add(**{k: v.to(device) for k, v in make_batch(0, size).items()})
    g = torch.Generator().manual_seed(3)
    td = torch.randn(N, size, generator=g, dtype=torch.float64) * 3  # signed: abs is taken
    buf.update_priorities(torch.arange(size).expand(N, -1).to(device), td.to(device))

    gen = torch.Generator(device=device).manual_seed(4)
    s = buf.sample(64, beta, generator=gen)
    idx = s.indices.cpu()
    assert torch.all(idx < size)
    leaf = (td.abs() + eps) ** alpha
    prob = leaf / leaf.sum(1, keepdim=True)
    w = (size * prob.gather(1, idx)) ** (-beta)
    w = w / w.max(dim=1, keepdim=True).values
    torch.testing.assert_close(s.weights.cpu(), w.float(), rtol=1e-5, atol=1e-6)
    assert s.weights.dtype == torch.float32
    torch.testing.assert_close(buf.tree.leaves()[:, :size].cpu(), leaf, rtol=1e-12, atol=0)
    # Max priority starts at 1.0 and only ever grows.
    expected_max = torch.maximum(torch.ones(N, dtype=torch.float64), td.abs().amax(1) + eps)
    torch.testing.assert_close(buf.max_priority.cpu(), expected_max)


@pytest.mark.parametrize("device", DEVICES)
def test_importance_weights_are_normalised_by_the_batch_maximum_not_the_buffers(device):
    # The spec: w_j = (size * P(j))^-beta / max_i w_i, the max over the sampled batch. A batch
    # of 64 (as above) always holds the least likely slot, whose weight is the largest of the
    # whole buffer, so there the two normalisations agree; a batch of 4 that misses a slot at
    # priority eps tells them apart (normalised by the buffer's max, no weight would be 1).
    alpha, beta, eps = 0.7, 0.55, 1e-6
    cap, size, batch = 16, 11, 4
    buf = ReplayBuffer(cap, N, OBS, ACT, device=device, alpha=alpha, eps=eps)
    buf.add(**{k: v.to(device) for k, v in make_batch(0, size).items()})
    td = 1.0 + torch.rand(N, size, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    td[:, 0] = 0.0  # slot 0 at priority eps: P(0) ~ 1e-5 of the others', never drawn
    buf.update_priorities(torch.arange(size).expand(N, -1).to(device), td.to(device))

    s = buf.sample(batch, beta, generator=torch.Generator(device=device).manual_seed(4))
    idx = s.indices.cpu()
    assert not (idx == 0).any()  # the premise: no batch holds the least likely slot
    leaf = (td + eps) ** alpha
    prob = leaf / leaf.sum(1, keepdim=True)
    w = (size * prob.gather(1, idx)) ** (-beta)
    w = w / w.max(dim=1, keepdim=True).values
    torch.testing.assert_close(s.weights.cpu(), w.float(), rtol=1e-5, atol=1e-6)
    assert torch.all(s.weights.amax(dim=1) == 1.0)  # each agent's likeliest-drawn slot: 1
    # the buffer-wide maximum would be slot 0's weight, far above the batch's
    w_global = (size * prob.gather(1, idx)) ** (-beta) / (size * prob[:, :1]) ** (-beta)
    assert torch.all(w_global.amax(dim=1) < 0.1)


def test_wraparound_overwrites_oldest_and_new_items_get_max_priority():
    alpha = 0.5
    buf = ReplayBuffer(5, N, OBS, ACT, alpha=alpha)
    buf.add(**make_batch(0, 3))
    assert (buf.size, buf.cursor) == (3, 3)
    # Raise agent 0's max priority to 9 and agent 1's to 4 (+eps).
    buf.update_priorities(torch.tensor([[0, 1], [2, 2]]), torch.tensor([[9.0, 0.1], [4.0, 0.2]]))
    mx = torch.tensor([9.0, 4.0], dtype=torch.float64) + buf.eps
    torch.testing.assert_close(buf.max_priority, mx)

    buf.add(**make_batch(3, 4))  # items 3,4 -> slots 3,4; items 5,6 -> slots 0,1 (oldest)
    assert (buf.size, buf.cursor) == (5, 2)
    slot_item = torch.tensor([5, 6, 2, 3, 4])
    assert torch.equal(buf.rewards[:, 0], 100.0 * slot_item)
    assert torch.equal(buf.obs[:, 1, 0], 100.0 * slot_item + 1)
    leaves = buf.tree.leaves()
    for slot in (0, 1, 3, 4):  # new items: max priority ** alpha, per agent
        torch.testing.assert_close(leaves[:, slot], mx**alpha)
    # Agent 1's slot-2 leaf: last duplicate (0.2) won.
    last = torch.tensor(0.2 + buf.eps, dtype=torch.float64) ** alpha
    torch.testing.assert_close(leaves[1, 2], last)
    torch.testing.assert_close(buf.tree.total(), leaves.sum(1))

    # T > capacity: only the last `capacity` survive, placed as if written one by one.
    buf.add(**make_batch(100, 12))  # items 100..111 starting at cursor 2
    assert (buf.size, buf.cursor) == (5, (2 + 12) % 5)
    for k in range(107, 112):
        assert buf.rewards[(2 + k - 100) % 5, 0] == 100.0 * k


@pytest.mark.parametrize("device", DEVICES)
def test_per_agent_gather_of_joint_transitions(device):
    n = 3
    buf = ReplayBuffer(40, n, OBS, ACT, device=device)
    data = make_batch(0, 25, n=n)
    buf.add(**{k: v.to(device) for k, v in data.items()})
    # Different priorities per agent so each agent draws different indices.
    td = torch.rand(n, 25, generator=torch.Generator().manual_seed(0)) * 10
    buf.update_priorities(torch.arange(25).expand(n, -1).to(device), td.to(device))
    s = buf.sample(32, 1.0, generator=torch.Generator(device=device).manual_seed(0))
    s = ReplaySample(*(t.cpu() for t in s))
    assert not torch.equal(s.indices[0], s.indices[1])
    agent = torch.arange(n)[:, None]
    assert torch.equal(s.obs, data["obs"][s.indices])  # (n, B, n, obs): joint obs
    assert torch.equal(s.actions, data["actions"][s.indices])
    assert torch.equal(s.next_obs, data["next_obs"][s.indices])
    assert torch.equal(s.rewards, 100.0 * s.indices + agent)  # own reward of agent i
    assert torch.equal(s.terminated, data["terminated"][s.indices, agent].float())
    assert s.obs.shape == (n, 32, n, OBS) and s.rewards.shape == (n, 32)
    # the critic inputs come gathered whole: [o_1..o_N, a_1..a_N], next: [o'_1..o'_N, 0..0]
    flat = (n, 32, -1)
    assert torch.equal(s.joint, torch.cat([s.obs.reshape(flat), s.actions.reshape(flat)], -1))
    assert torch.equal(s.next_joint[..., : n * OBS], s.next_obs.reshape(flat))
    assert s.next_joint.shape == s.joint.shape and not s.next_joint[..., n * OBS :].any()


def test_never_samples_unfilled_slots_and_is_reproducible():
    buf = ReplayBuffer(1000, N, OBS, ACT, alpha=1.0)
    buf.add(**make_batch(0, 7))
    # One huge priority on the last filled slot: masses near the total end there.
    buf.update_priorities(torch.full((N, 1), 6), torch.full((N, 1), 1e12))
    a = buf.sample(4096, 0.4, generator=torch.Generator().manual_seed(5))
    b = buf.sample(4096, 0.4, generator=torch.Generator().manual_seed(5))
    assert int(a.indices.max()) < 7 and int(a.indices.min()) >= 0
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    # sample() clamps a mass that rounds past the last filled leaf, so the bound above would
    # hold even if unfilled slots carried mass; equal priorities on the 7 filled slots must
    # give each a seventh of the draws, none piled onto the last one
    fresh = ReplayBuffer(1000, N, OBS, ACT, alpha=1.0)
    fresh.add(**make_batch(0, 7))
    idx = fresh.sample(7000, 0.4, generator=torch.Generator().manual_seed(6)).indices
    counts = torch.stack([torch.bincount(row, minlength=7) for row in idx]).numpy()
    assert counts.shape == (N, 7)
    for row in counts:
        assert chisquare(row).pvalue > 1e-3, row


@pytest.mark.parametrize("prioritized", [True, False])
@pytest.mark.parametrize("n_items", [6, 11, 30])  # partial, full, wrapped
def test_state_dict_roundtrip_gives_identical_samples(tmp_path, prioritized, n_items):
    buf = ReplayBuffer(11, N, OBS, ACT, prioritized=prioritized)
    buf.add(**make_batch(0, n_items))
    g = torch.Generator().manual_seed(0)
    s = buf.sample(8, 0.5, generator=g)
    buf.update_priorities(s.indices, torch.rand(N, 8, generator=g) * 4)

    path = tmp_path / "buf.pt"
    torch.save(buf.state_dict(), path)
    clone = ReplayBuffer(11, N, OBS, ACT, prioritized=prioritized)
    clone.load_state_dict(torch.load(path, weights_only=True))
    assert (clone.size, clone.cursor) == (buf.size, buf.cursor)

    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    for step in range(3):
        s1, s2 = buf.sample(16, 0.6, generator=g1), clone.sample(16, 0.6, generator=g2)
        for field in ReplaySample._fields:
            assert torch.equal(getattr(s1, field), getattr(s2, field)), field
        td = torch.rand(N, 16, generator=torch.Generator().manual_seed(step))
        buf.update_priorities(s1.indices, td)
        clone.update_priorities(s2.indices, td)
        buf.add(**make_batch(50 + step, 2))
        clone.add(**make_batch(50 + step, 2))


def test_load_state_dict_mismatch_raises_naming_field():
    buf = filled(8)
    state = buf.state_dict()
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(9, N, OBS, ACT).load_state_dict(state)
    with pytest.raises(ValueError, match="obs_dim"):
        ReplayBuffer(8, N, OBS + 1, ACT).load_state_dict(state)
    with pytest.raises(ValueError, match="alpha"):
        ReplayBuffer(8, N, OBS, ACT, alpha=0.3).load_state_dict(state)
    bad = dict(state, rewards=torch.zeros(8, N + 1))
    target = ReplayBuffer(8, N, OBS, ACT)
    with pytest.raises(ValueError, match="rewards"):
        target.load_state_dict(bad)
    assert target.size == 0  # nothing modified on failure


def test_bad_arguments_raise_value_error_naming_argument():
    for kwargs, name in [
        ({"capacity": 0}, "capacity"),
        ({"n_agents": 0}, "n_agents"),
        ({"obs_dim": 0}, "obs_dim"),
        ({"act_dim": -1}, "act_dim"),
        ({"alpha": -0.1}, "alpha"),
        ({"eps": 0.0}, "eps"),
    ]:
        args = {"capacity": 8, "n_agents": N, "obs_dim": OBS, "act_dim": ACT} | kwargs
        with pytest.raises(ValueError, match=name):
            ReplayBuffer(**args)

    buf = ReplayBuffer(8, N, OBS, ACT)
    with pytest.raises(RuntimeError, match="empty"):
        buf.sample(4, 0.4)
    good = make_batch(0, 4)
    wrong = {
        "obs": torch.zeros(4, N, OBS + 1),
        "actions": torch.zeros(4, N + 1, ACT),
        "rewards": torch.zeros(4, N, 1),
        "next_obs": torch.zeros(N, OBS),
        "terminated": torch.zeros(4),
    }
    for name, value in wrong.items():
        with pytest.raises(ValueError, match=rf"{name}: expected shape \(T, ") as info:
            buf.add(**(good | {name: value}))
        assert str(tuple(value.shape)) in str(info.value)  # says what it got
    with pytest.raises(ValueError, match="rewards.*T=3"):
        buf.add(**(good | {"rewards": torch.zeros(3, N)}))
    assert buf.size == 0

    buf.add(**good)
    with pytest.raises(ValueError, match="batch_size"):
        buf.sample(0, 0.4)
    with pytest.raises(ValueError, match="beta"):
        buf.sample(4, -1.0)
    with pytest.raises(ValueError, match="indices"):
        buf.update_priorities(torch.zeros(N + 1, 4, dtype=torch.long), torch.zeros(N + 1, 4))
    with pytest.raises(ValueError, match="td_abs"):
        buf.update_priorities(torch.zeros(N, 4, dtype=torch.long), torch.zeros(N, 5))


def _tree_state(buf: ReplayBuffer) -> list[torch.Tensor]:
    """Every stored node of every agent's tree (root to padded leaves) and the max priorities."""
    return [t.clone() for t in buf.tree.levels().values()] + [buf.max_priority.clone()]


# capacity 6 holding 5 transitions: P = 8 leaves per tree, slot 5 unfilled, 6 and 7 padding.
@pytest.mark.parametrize(
    "indices, match",
    [
        # agent 1's -1 wrote agent 0's last padding leaf (the trees are one flat array)
        ([[0, 1], [2, -1]],
         r"indices: expected values in \[0, 5\) \(size, .*\), got -1 at agent 1, column 1"),
        ([[6, 1], [2, 3]], r"\[0, 5\).*got 6 at agent 0, column 0"),  # == capacity: padding
        ([[0, 1], [5, 3]], r"\[0, 5\).*got 5 at agent 1, column 0"),  # == size: unfilled slot
        ([[0, 8], [2, 3]], r"\[0, 5\).*got 8 at agent 0, column 1"),  # >= P: agent 1's tree
        ([[0, 1], [2, -5]], r"got -5 at agent 1"),  # agent 1's -5 wrote agent 0's slot 3
        ([[0.0, 2.7], [2.0, 0.2]], r"indices: expected an integer dtype.*got torch\.float32"),
        ([[True, False], [False, True]], r"indices: expected an integer dtype.*got torch\.bool"),
    ],
)
def test_update_priorities_refuses_bad_indices_leaving_every_tree_unchanged(indices, match):
    buf = ReplayBuffer(6, N, OBS, ACT, alpha=1.0)
    buf.add(**make_batch(0, 5))
    buf.update_priorities(torch.tensor([[0, 4], [1, 3]]), torch.tensor([[2.0, 3.0], [4.0, 5.0]]))
    before = _tree_state(buf)
    td = torch.full((N, 2), 1e3)  # valid entries too: any partial write would show
    with pytest.raises(ValueError, match=match):
        buf.update_priorities(torch.tensor(indices), td)
    for a, b in zip(before, _tree_state(buf), strict=True):
        assert torch.equal(a, b)
    assert_consistent(buf.tree)
    # still usable: valid indices of another integer dtype go through
    buf.update_priorities(torch.tensor([[0, 1], [2, 3]], dtype=torch.int32), td)
    leaves = buf.tree.leaves()
    assert torch.all(leaves[0, :2] == 1e3 + buf.eps) and torch.all(leaves[1, 2:4] == 1e3 + buf.eps)


def test_update_priorities_checks_indices_also_when_uniform_or_empty_batch():
    uni = filled(4, prioritized=False)
    with pytest.raises(ValueError, match=r"indices: expected values in \[0, 4\).*got 4"):
        uni.update_priorities(torch.tensor([[0], [4]]), torch.zeros(N, 1))
    with pytest.raises(ValueError, match="integer dtype"):
        uni.update_priorities(torch.zeros(N, 1), torch.zeros(N, 1))
    per = filled(4)
    before = _tree_state(per)
    per.update_priorities(torch.zeros(N, 0, dtype=torch.long), torch.zeros(N, 0))  # no-op
    with pytest.raises(ValueError, match="integer dtype"):  # dtype refused even when empty
        per.update_priorities(torch.zeros(N, 0), torch.zeros(N, 0))
    for a, b in zip(before, _tree_state(per), strict=True):
        assert torch.equal(a, b)


def test_add_accepts_numpy_and_casts():
    buf = ReplayBuffer(4, N, OBS, ACT)
    b = {k: v.numpy().astype(np.float64) for k, v in make_batch(0, 2).items()}
    b["terminated"] = b["terminated"].astype(bool)
    buf.add(**b)
    assert buf.size == 2 and buf.obs.dtype == torch.float32
    assert torch.equal(buf.terminated[:2], torch.as_tensor(b["terminated"]).float())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("capacity", [1, 3, 7, 64])
def test_add_ring_matches_naive_model(device, capacity):
    # Random add sizes (0, partial, exactly wrapping, > capacity) interleaved with
    # priority updates: storage and tree leaves follow a one-by-one ring model, and
    # the tree stays consistent (add writes leaves as contiguous wrapping ranges).
    alpha = 0.7
    buf = ReplayBuffer(capacity, N, OBS, ACT, device=device, alpha=alpha)
    g = torch.Generator().manual_seed(capacity)
    slot_item = [-1] * capacity
    leaf = torch.zeros(N, capacity, dtype=torch.float64)
    max_p = torch.ones(N, dtype=torch.float64)
    k = 0
    for step in range(40):
        t = int(torch.randint(0, 2 * capacity + 2, (1,), generator=g))
        buf.add(**{name: v.to(device) for name, v in make_batch(k, t).items()})
        for j in range(t):
            slot = (k + j) % capacity
            slot_item[slot] = k + j
            leaf[:, slot] = max_p**alpha
        k += t
        assert (buf.size, buf.cursor) == (min(k, capacity), k % capacity)
        if step % 3 == 0 and buf.size > 0:
            idx = torch.randint(0, buf.size, (N, 5), generator=g)
            td = torch.rand(N, 5, generator=g, dtype=torch.float64) * 4
            buf.update_priorities(idx.to(device), td.to(device))
            for i in range(N):
                for j in range(5):
                    leaf[i, idx[i, j]] = (td[i, j] + buf.eps) ** alpha
            max_p = torch.maximum(max_p, td.amax(1) + buf.eps)
        filled_slots = [s for s in range(capacity) if slot_item[s] >= 0]
        items = torch.tensor([slot_item[s] for s in filled_slots], dtype=torch.float32)
        assert torch.equal(buf.rewards[filled_slots, 0].cpu(), 100.0 * items)
        assert torch.equal(buf.next_obs[filled_slots, 1, 0].cpu(), 100.0 * items + 1.5)
        torch.testing.assert_close(buf.tree.leaves().cpu(), leaf, rtol=1e-12, atol=0)
        assert_consistent(buf.tree)


@pytest.mark.parametrize("prioritized", [True, False])
@pytest.mark.parametrize("capacity", [1, 100, 1024, 1025])
def test_storage_bytes_is_what_the_buffer_allocates(prioritized: bool, capacity: int) -> None:
    buf = ReplayBuffer(capacity, 3, 7, 2, prioritized=prioritized)
    tensors = [buf._joint, buf._next_joint, buf.rewards, buf.terminated]
    if prioritized:
        tensors += list(buf.tree.levels().values())
    allocated = sum(t.numel() * t.element_size() for t in tensors)
    assert ReplayBuffer.storage_bytes(capacity, 3, 7, 2, prioritized) == allocated


def test_a_buffer_too_large_for_memory_is_refused_before_allocating(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from flockrl.buffers import memory

    need = ReplayBuffer.storage_bytes(1_000_000, 33, 90, 2)  # 33 agents observing 10 obstacles
    assert need > 23 << 30  # 23.4 GiB: more than a 24 GiB machine has free
    monkeypatch.setattr(memory, "available_bytes", lambda device: need - 1)

    def no_alloc(*args, **kwargs):
        raise AssertionError("allocated before the check")

    monkeypatch.setattr(memory, "zeros", no_alloc)
    with pytest.raises(MemoryError, match=r"1,000,000 joint transitions of 33 agents .*--buffer-size"):
        ReplayBuffer(1_000_000, 33, 90, 2)
