"""MATD3 / MADDPG updates against an explicit per-agent hand computation.

The hand computation slices each agent's (and each critic's) weights out of the
stacked tensors and runs plain ``nn.functional`` ops agent by agent, in a Python
loop -- the "obviously correct" version of the batched update.
"""

import copy
import io
import warnings

import pytest
import torch
import torch.nn.functional as F
from batches import random_batch

from flockrl.algos import MADDPG, MATD3, MATD3Config, maddpg_config, make_learner
from flockrl.nets import (
    clip_grad_norm_per_stack_,
    native_bf16,
    onednn_switch_rounds,
)

N, B, O, A = 2, 3, 3, 2  # agents, batch, obs, act sizes


def make_batch(n=N, b=B, o=O, a=A, seed=0):
    """Random batch with ReplaySample's shapes; a few terminals so the mask matters."""
    return random_batch(n, b, o, a, seed=seed)


# ------------------------------------------------------------------ hand maths
def mlp(net, s, x, out_act):
    """Stack s of a StackedMLP, as separate nn.functional.linear layers."""
    for i, layer in enumerate(net.layers):
        x = F.linear(x, layer.weight[s].T, layer.bias[s, 0])
        x = torch.relu(x) if i < len(net.layers) - 1 else x
    return torch.tanh(x) if out_act == "tanh" else x


def net_in(learner, i, x):
    """Input of agent i's network: x, plus one_hot(i) when parameters are shared."""
    if not learner.config.share_params:
        return x
    oh = F.one_hot(torch.tensor(i), learner.n_agents).float().expand(x.shape[0], -1)
    return torch.cat([x, oh], -1)


def hand_actor(learner, net, j, o):
    s = 0 if learner.config.share_params else j
    return mlp(net, s, net_in(learner, j, o), "tanh")


def hand_critic(learner, net, i, k, x, a):
    g = 1 if learner.config.share_params else learner.n_agents
    s = k * g + (0 if learner.config.share_params else i)
    z = torch.cat([x.reshape(x.shape[0], -1), a.reshape(a.shape[0], -1)], -1)
    return mlp(net, s, net_in(learner, i, z), None)[:, 0]


def hand_update(learner, batch, noise=None, combine=lambda q: q.min(0).values):
    """Critic loss, targets, td_abs and Q_i^1 of agent by agent (nets before the update);
    ``combine`` turns the target critics' ``(K, B)`` values into the bootstrapped ``(B,)``."""
    cfg, n = learner.config, learner.n_agents
    out = {k: [] for k in ("critic_loss", "target_mean", "q_mean", "td_abs", "target_spread")}
    for i in range(n):
        a_next = torch.stack(
            [
                hand_actor(learner, learner.actor_target, j, batch.next_obs[i, :, j])
                for j in range(n)
            ],
            dim=1,
        )  # (B, N, A)
        if noise is not None:  # drawn as (N_j, N_i*B, A), see MATD3._target_actions
            eps = noise.view(n, n, -1, learner.act_dim)[:, i].transpose(0, 1)
            a_next = (a_next + eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)).clamp(
                -1, 1
            )
        q_all = torch.stack(
            [
                hand_critic(learner, learner.critic_target, i, k, batch.next_obs[i], a_next)
                for k in range(cfg.n_critics)
            ]
        )  # (K, B)
        out["target_spread"].append((q_all.max(0).values - q_all.min(0).values).mean())
        q_next = combine(q_all)
        y = batch.rewards[i] + cfg.gamma * (1 - batch.terminated[i]) * q_next
        qs = [
            hand_critic(learner, learner.critic, i, k, batch.obs[i], batch.actions[i])
            for k in range(cfg.n_critics)
        ]
        out["critic_loss"].append(sum((batch.weights[i] * (q - y) ** 2).mean() for q in qs))
        out["target_mean"].append(y.mean())
        out["q_mean"].append(qs[0].mean())
        out["td_abs"].append(torch.stack([(q - y).abs() for q in qs]).max(0).values)
    return {k: torch.stack(v) for k, v in out.items()}


def hand_actor_loss(learner, actor, critic, batch, i):
    """-mean_b Q_i^1(x, a_1 .. mu_i(o_i) .. a_N) + action_reg * mean(pre-tanh output^2),
    with explicit concatenation."""
    acts = batch.actions[i].clone()
    s = 0 if learner.config.share_params else i
    pre = mlp(actor, s, net_in(learner, i, batch.obs[i, :, i]), None)
    acts[:, i] = torch.tanh(pre)
    q = hand_critic(learner, critic, i, 0, batch.obs[i], acts)
    return -q.mean() + learner.config.action_reg * pre.pow(2).mean()


def snapshot(learner):
    return copy.deepcopy(
        {n: getattr(learner, n) for n in ("actor", "critic", "actor_target", "critic_target")}
    )


def same(net_a, net_b):
    return all(torch.equal(p, q) for p, q in zip(net_a.parameters(), net_b.parameters()))


def view_of(learner, nets):
    """A stand-in exposing a snapshot's nets with the learner's config (for hand maths)."""
    stand_in = copy.copy(learner)
    for name, net in nets.items():
        setattr(stand_in, name, net)
    return stand_in


# ------------------------------------------------------------------- tests
@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("reg", [0.0, 0.5])  # 0.5: the action regulariser is not negligible
# (3, 5, 4, 2): agents, batch, obs and action sizes all apart (at N = A = 2 a mix-up of the
# agent and action axes, or of obs and agents, can go unseen)
@pytest.mark.parametrize("shape", [(N, B, O, A), (3, 5, 4, 2)], ids=["n2", "n3o4"])
def test_update_matches_hand_computation(algo, share, reg, shape):
    torch.manual_seed(0)
    n, b, o, a = shape
    overrides = {"share_params": share, "policy_delay": 1, "action_reg": reg}
    if algo == "matd3":
        overrides["target_noise"] = 0.0  # noise-free exact check; noise checked below
    learner = make_learner(algo, n, o, a, **overrides)
    # the targets start as copies of the online networks (a re-initialised target is a
    # different network, which the hand computation below would not notice)
    assert same(learner.actor, learner.actor_target) and same(learner.critic, learner.critic_target)
    batch = make_batch(n, b, o, a)
    before = view_of(learner, snapshot(learner))
    expected = hand_update(before, batch)
    out = learner.update(batch)
    for key, value in expected.items():
        torch.testing.assert_close(out[key], value, msg=key)
    assert out["actor_updated"] is True
    # Actor loss: pre-update actor, post-critic-step critic (openai/maddpg order).
    exp_actor = torch.stack(
        [hand_actor_loss(learner, before.actor, learner.critic, batch, i) for i in range(n)]
    )
    torch.testing.assert_close(out["actor_loss"], exp_actor)


class MeanTwin(MATD3):
    """Bootstraps from the mean of its critics instead of their minimum."""

    def target_value(self, next_q):
        return next_q.mean(0)


class ThreeCriticMADDPG(MADDPG):
    """MADDPG's defaults, with the max over three critics (an overestimating learner)."""

    def target_value(self, next_q):
        return next_q.amax(0)


@pytest.mark.parametrize("cls, combine", [
    (MeanTwin, lambda q: q.mean(0)),
    (ThreeCriticMADDPG, lambda q: q.max(0).values),
])
def test_a_subclass_target_value_changes_the_td_target_and_nothing_else(cls, combine):
    torch.manual_seed(0)
    learner = cls(N, O, A, cls.default_config(target_noise=0.0, policy_delay=1, n_critics=3))
    assert learner.config.n_critics == 3
    batch = make_batch()
    before = view_of(learner, snapshot(learner))
    expected = hand_update(before, batch, combine=combine)
    plain = hand_update(before, batch)  # the min over critics
    assert not torch.allclose(expected["target_mean"], plain["target_mean"])
    out = learner.update(batch)
    for key, value in expected.items():
        torch.testing.assert_close(out[key], value, msg=key)


@pytest.mark.parametrize("shape", [(N, B, O, A), (3, 5, 4, 2)], ids=["n2", "n3o4"])
def test_update_with_target_smoothing_matches_hand_computation(shape):
    torch.manual_seed(1)
    n, b, o, a = shape
    learner = MATD3(n, o, a, MATD3Config(target_noise=0.7, target_noise_clip=0.3))
    batch = make_batch(n, b, o, a, seed=1)
    gen = torch.Generator().manual_seed(0)
    gen.set_state(learner.noise_generator.get_state())
    noise = torch.randn((n, n * b, a), generator=gen) * 0.7
    assert noise.abs().max() > 0.3  # the clip matters
    expected = hand_update(view_of(learner, snapshot(learner)), batch, noise)
    out = learner.update(batch)
    for key, value in expected.items():
        torch.testing.assert_close(out[key], value, msg=key)
    noiseless = hand_update(view_of(learner, snapshot(learner)), batch)
    assert not torch.allclose(noiseless["target_mean"], expected["target_mean"])


def test_actor_gradient_only_into_own_actor_and_not_into_critic():
    torch.manual_seed(2)
    learner = MATD3(3, O, A)
    batch = make_batch(n=3, b=4)
    loss = learner._actor_loss(batch)  # (N,)
    loss[0].backward()
    for layer in learner.actor.layers:
        assert layer.weight.grad[0].abs().sum() > 0
        assert layer.weight.grad[1:].abs().sum() == 0 and layer.bias.grad[1:].abs().sum() == 0
    assert all(p.grad is None for p in learner.critic.parameters())
    # The gradient equals autograd through an explicit per-agent computation.
    actor = copy.deepcopy(learner.actor)
    hand_actor_loss(learner, actor, learner.critic, batch, 0).backward()
    for mine, ref in zip(learner.actor.parameters(), actor.parameters()):
        torch.testing.assert_close(mine.grad, ref.grad)


def test_critic_grads_come_from_the_critic_loss_alone():
    """After a full update (actor step included) the critic's grads are those of its own loss."""
    batch = make_batch()
    torch.manual_seed(3)
    learner = MADDPG(N, O, A)
    torch.manual_seed(3)
    fresh = MADDPG(N, O, A)  # identical twin, never updated
    learner.update(batch)
    q = torch.stack(
        [hand_critic(fresh, fresh.critic, i, 0, batch.obs[i], batch.actions[i]) for i in range(N)]
    )
    y = torch.stack(
        [
            batch.rewards[i]
            + 0.95
            * (1 - batch.terminated[i])
            * hand_critic(
                fresh,
                fresh.critic_target,
                i,
                0,
                batch.next_obs[i],
                torch.stack(
                    [
                        hand_actor(fresh, fresh.actor_target, j, batch.next_obs[i, :, j])
                        for j in range(N)
                    ],
                    1,
                ),
            )
            for i in range(N)
        ]
    ).detach()
    (batch.weights * (q - y) ** 2).mean(-1).sum().backward()
    clip_grad_norm_per_stack_(fresh.critic.parameters(), fresh.config.grad_clip)
    for mine, ref in zip(learner.critic.parameters(), fresh.critic.parameters()):
        torch.testing.assert_close(mine.grad, ref.grad)


@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
def test_actor_grads_are_clipped_per_agent(algo):
    """With a clip small enough to bind, each agent's actor gradient is its own loss's
    gradient (pre-update actor, post-step critic) scaled to norm ``grad_clip``: clipped per
    agent, as separate networks would be, computed here slice by slice."""
    clip = 1e-3
    torch.manual_seed(5)
    learner = make_learner(algo, N, O, A, policy_delay=1, grad_clip=clip)
    batch = make_batch(seed=5)
    actor = copy.deepcopy(learner.actor)
    assert learner.update(batch)["actor_updated"] is True
    critic = copy.deepcopy(learner.critic)
    for i in range(N):
        hand_actor_loss(learner, actor, critic, batch, i).backward()
    params = list(actor.parameters())
    for i in range(N):
        raw = [p.grad[i] for p in params]
        norm = torch.sqrt(sum(g.pow(2).sum() for g in raw))
        assert norm > 10 * clip  # the clip binds for every agent
        scale = clip / (norm + 1e-6)
        for mine, g in zip(learner.actor.parameters(), raw, strict=True):
            torch.testing.assert_close(mine.grad[i], g * scale)
        assert torch.sqrt(sum(p.grad[i].pow(2).sum() for p in learner.actor.parameters())) == \
            pytest.approx(clip, rel=1e-3)


@pytest.mark.parametrize("algo,delay", [("matd3", 2), ("maddpg", 1)])
def test_policy_delay_schedule(algo, delay):
    torch.manual_seed(4)
    learner = make_learner(algo, N, O, A)
    assert learner.config.policy_delay == delay
    batch = make_batch()
    for call in range(1, 5):
        prev = snapshot(learner)
        out = learner.update(batch)
        due = call % delay == 0
        assert out["actor_updated"] is due
        assert not same(prev["critic"], learner.critic)  # critics every call
        assert same(prev["actor"], learner.actor) is not due
        assert same(prev["actor_target"], learner.actor_target) is not due
        assert same(prev["critic_target"], learner.critic_target) is not due
        if call == 1 and not due:
            assert torch.isnan(out["actor_loss"]).all()  # no actor update yet
    assert learner.n_updates == 4


def test_polyak_targets_after_actor_step():
    torch.manual_seed(5)
    learner = MATD3(N, O, A, MATD3Config(policy_delay=1, tau=0.3))
    prev = snapshot(learner)
    learner.update(make_batch())
    for name in ("actor", "critic"):
        for p, t0, t in zip(
            getattr(learner, name).parameters(),
            prev[f"{name}_target"].parameters(),
            getattr(learner, f"{name}_target").parameters(),
        ):
            torch.testing.assert_close(t, 0.7 * t0 + 0.3 * p)


@pytest.mark.parametrize("n_agents", [2, 3])
def test_share_params_shapes(n_agents):
    torch.manual_seed(6)
    learner = MATD3(n_agents, O, A, MATD3Config(share_params=True, policy_delay=1))
    assert learner.actor.n_stacks == 1 and learner.actor.in_dim == O + n_agents
    assert learner.critic.n_stacks == 2 and learner.critic.in_dim == n_agents * (O + A) + n_agents
    out = learner.update(make_batch(n=n_agents, b=5))
    assert out["critic_loss"].shape == (n_agents,) and out["td_abs"].shape == (n_agents, 5)
    assert torch.isfinite(out["actor_loss"]).all()
    # The one-hot makes identical observations act differently per agent.
    obs = torch.randn(1, 1, O).expand(4, n_agents, O)
    act = learner.act(obs)
    assert act.shape == (4, n_agents, A) and not torch.allclose(act[:, 0], act[:, 1])


def test_act_shapes_bounds_and_noise():
    torch.manual_seed(7)
    learner = MATD3(N, O, A)
    obs = torch.randn(6, 4, N, O)
    a = learner.act(obs)
    assert a.shape == (6, 4, N, A) and a.abs().max() <= 1
    ref = torch.stack([hand_actor(learner, learner.actor, i, obs[..., i, :]) for i in range(N)], -2)
    torch.testing.assert_close(a, ref)
    g = torch.Generator().manual_seed(0)
    noisy = learner.act(obs, noise_std=5.0, generator=g)
    assert noisy.abs().max() == 1.0 and not torch.equal(noisy, a)
    assert torch.equal(noisy, learner.act(obs, 5.0, torch.Generator().manual_seed(0)))
    with pytest.raises(ValueError, match="obs"):
        learner.act(torch.randn(3, N + 1, O))


def _outputs_equal(x, y):
    for key in ("critic_loss", "actor_loss", "q_mean", "target_mean", "td_abs"):
        torch.testing.assert_close(x[key], y[key], rtol=0, atol=0, msg=key)
    assert x["actor_updated"] == y["actor_updated"]


def test_state_dict_round_trip_gives_identical_next_update():
    torch.manual_seed(8)
    learner = MATD3(N, O, A)  # with target noise: the RNG state must travel too
    batch = make_batch()
    for _ in range(3):
        learner.update(batch)
    buf = io.BytesIO()
    torch.save(learner.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    torch.manual_seed(123)  # a different init that the load must overwrite
    clone = MATD3(N, O, A)
    clone.load_state_dict(state)
    assert clone.n_updates == 3
    for _ in range(2):  # call 4 updates the actor: counter and Adam states matter
        _outputs_equal(learner.update(batch), clone.update(batch))
    for name in ("actor", "critic", "actor_target", "critic_target"):
        assert same(getattr(learner, name), getattr(clone, name))
    with pytest.raises(ValueError, match="n_critics"):
        MADDPG(N, O, A).load_state_dict(state)


def test_same_seed_same_update():
    results = []
    for seed in (9, 9, 10):
        torch.manual_seed(seed)
        learner = MATD3(N, O, A, MATD3Config(policy_delay=1))
        results.append(learner.update(make_batch()))
    _outputs_equal(results[0], results[1])
    assert not torch.equal(results[0]["critic_loss"], results[2]["critic_loss"])


def test_nonfinite_loss_raises_naming_agent():
    torch.manual_seed(11)
    learner = MATD3(N, O, A)
    batch = make_batch()
    batch.rewards[1, 0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"critic loss for agent\(s\) \[1\]"):
        learner.update(batch)


@pytest.mark.filterwarnings("ignore:precision='bf16'")  # CPUs without native bf16 (next test)
def test_bf16_update_restores_the_matmul_precision_after_an_error():
    learner = make_learner("matd3", N, O, A, precision="bf16")
    batch = make_batch()
    batch.rewards[0, 0] = float("nan")
    mm = getattr(torch.backends.mkldnn, "matmul", None)
    before = getattr(mm, "fp32_precision", None)
    with pytest.raises(FloatingPointError):
        learner.update(batch)
    assert getattr(mm, "fp32_precision", None) == before


def test_bf16_warns_where_the_cpu_would_emulate_it():
    """precision='bf16' without native bf16 products warns once, at the first update (acting
    says nothing), naming the field; with them (and for fp32) nothing is said."""
    native = native_bf16(torch.device("cpu"))
    batch = make_batch()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make_learner("matd3", N, O, A, precision="fp32").update(batch)
        learner = make_learner("matd3", N, O, A, precision="bf16")
        learner.act(torch.zeros(N, O))
        assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]
        learner.update(batch)
        learner.update(batch)
    said = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    if native:
        assert said == []
    else:
        assert len(said) == 1 and "precision='bf16'" in said[0] and "precision='fp32'" in said[0]


def test_batch_shape_validation():
    learner = MATD3(N, O, A)
    batch = make_batch()._replace(obs=torch.zeros(N, B, N, O + 1))
    with pytest.raises(ValueError, match="batch.obs"):
        learner.update(batch)


def test_config_validation_and_factories():
    for field, bad in [
        ("gamma", 1.5),
        ("tau", 0.0),
        ("policy_delay", 0),
        ("n_critics", 1.5),
        ("target_noise", -0.1),
        ("action_reg", -1e-3),
        ("lr_actor", 0.0),
        ("grad_clip", 0.0),
        ("share_params", 1),
        ("precision", "fp16"),
    ]:
        with pytest.raises(ValueError, match=field):
            MATD3Config(**{field: bad})
    cfg = maddpg_config(lr_actor=1e-3)
    assert (cfg.n_critics, cfg.policy_delay, cfg.target_noise, cfg.lr_actor) == (1, 1, 0.0, 1e-3)
    assert MADDPG(N, O, A).config == maddpg_config()
    assert MATD3(N, O, A).config == MATD3Config()
    learner = make_learner("maddpg", N, O, A, gamma=0.9)
    assert isinstance(learner, MADDPG) and learner.config.gamma == 0.9
    assert learner.critic.n_stacks == N
    assert make_learner("MATD3", N, O, A).critic.n_stacks == 2 * N
    with pytest.raises(ValueError, match="algo"):
        make_learner("sac", N, O, A)
    with pytest.raises(TypeError):
        make_learner("matd3", N, O, A, no_such_field=1)


def test_q_values_match_the_update_critic_on_the_same_states() -> None:
    from flockrl.algos import make_learner

    torch.manual_seed(0)
    learner = make_learner("matd3", 3, 4, 2, num_units=8)
    obs, act = torch.randn(6, 3, 4), torch.rand(6, 3, 2) * 2 - 1
    q = learner.q_values(obs, act)
    assert q.shape == (2, 3, 6)
    # agent i's first critic by hand: one stack of the stacked MLP on concat(all obs, all actions)
    z = torch.cat([obs.reshape(6, -1), act.reshape(6, -1)], -1)
    i = 1
    h = z
    layers = learner.critic.layer_params()
    for j, (w, b) in enumerate(layers):
        h = h @ w[i] + b[i]
        if j < len(layers) - 1:
            h = torch.relu(h)
    assert torch.allclose(q[0, i], h.squeeze(-1), atol=1e-5)


@pytest.mark.skipif(onednn_switch_rounds() is not False,
                    reason="oneDNN's float32 route needs a switch that keeps float32 here")
@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
def test_fp32_update_on_onednn_kernels_matches_the_default_route(algo, monkeypatch):
    """The oneDNN float32 route changes only float32 rounding: two updates (one with MATD3's
    actors) give the same losses, priorities and weights as on torch's default BLAS."""
    batch = make_batch(n=3, b=64, o=5, seed=4)
    learners = {}
    for route in ("default", "onednn"):
        monkeypatch.setenv("FLOCKRL_FP32_MATMUL", route)
        torch.manual_seed(6)
        learners[route] = make_learner(algo, 3, 5, A)
    assert learners["onednn"]._onednn_fp32 and not learners["default"]._onednn_fp32
    for _ in range(2):
        a, b = (learners[r].update(batch) for r in ("default", "onednn"))
        for key in ("critic_loss", "actor_loss", "q_mean", "target_mean", "td_abs"):
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-5, equal_nan=True,
                                       msg=key)
    for net in ("actor", "critic"):
        for p, q in zip(getattr(learners["default"], net).parameters(),
                        getattr(learners["onednn"], net).parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("route", ["default", "onednn"])
def test_fp32_twin_critics_run_one_product_per_critic(route, monkeypatch):
    """In float32 on the CPU the twin critics' first layer runs one product per critic
    (nets.copies_linear), never the fused product and its copies, on either matmul route;
    the hand computation above checks its values."""
    from flockrl import backprop, nets
    if route == "onednn" and nets.onednn_switch_rounds() is not False:
        pytest.skip("oneDNN's float32 route is not available on this CPU (or torch)")
    monkeypatch.setenv("FLOCKRL_FP32_MATMUL", route)
    learner = make_learner("matd3", 3, 5, A, policy_delay=1)

    def fused(*args, **kwargs):
        raise AssertionError("the twin critics' products were fused")

    monkeypatch.setattr(nets, "fuse_copies", fused)
    monkeypatch.setattr(backprop, "fuse_copies", fused)
    out = learner.update(make_batch(n=3, b=16, o=5, seed=2))
    assert out["actor_updated"] is True


@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("autocast", [False, True], ids=["native", "autocast"])
def test_bf16_update_matches_fp32_closely(algo, share, autocast):
    """bf16 changes only the hidden layers' matmul rounding: the losses, Q-values, targets
    and priorities of the same update agree with fp32 to bf16's precision, the outputs stay
    float32, and the weights (master copies) stay float32 after the step. Both ways of
    getting bf16 products are checked: oneDNN's bf16 products where this CPU has them
    ("native", else autocast too), and autocast (GPUs, older CPUs)."""
    batch = make_batch(n=3, b=64, o=5, seed=3)
    out, learners = {}, {}
    for prec in ("fp32", "bf16"):
        torch.manual_seed(5)
        learner = make_learner(algo, 3, 5, A, share_params=share, policy_delay=1, precision=prec)
        if autocast:
            learner._bf16_matmuls = False
        out[prec], learners[prec] = learner.update(batch), learner
    for key in ("critic_loss", "actor_loss", "q_mean", "target_mean", "td_abs"):
        a, b = out["fp32"][key], out["bf16"][key]
        assert b.dtype == torch.float32, key
        assert torch.allclose(a, b, rtol=0.05, atol=0.02), (key, a, b)
        if key != "actor_loss":  # bf16 must actually have been used for something
            assert not torch.equal(a, b), key
    for net in ("critic", "actor"):  # the (clipped) gradients of the step point the same way
        params = [getattr(learners[p], net).parameters() for p in ("fp32", "bf16")]
        g32, g16 = (torch.cat([q.grad.flatten() for q in ps]) for ps in params)
        assert all(q.dtype == torch.float32 for q in getattr(learners["bf16"], net).parameters())
        assert F.cosine_similarity(g32, g16, dim=0) > 0.99, net
    # acting never autocasts
    obs = torch.randn(4, 3, 5)
    assert learners["bf16"].act(obs).dtype == torch.float32


@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
def test_replay_samples_gathered_critic_inputs_give_the_concatenating_update(algo):
    """A ReplayBuffer sample carries the critic inputs gathered whole (joint, next_joint); the
    update reading them is bit-identical to the one that concatenates obs and actions."""
    from flockrl.buffers import ReplayBuffer

    n, o, a = 3, 4, 2
    torch.manual_seed(14)
    buf = ReplayBuffer(50, n, o, a)
    buf.add(torch.randn(50, n, o), torch.rand(50, n, a) * 2 - 1, torch.randn(50, n),
            torch.randn(50, n, o), torch.zeros(50, n))
    learner = make_learner(algo, n, o, a)
    twin = copy.deepcopy(learner)
    for step in range(2):  # the second call updates MATD3's actors too
        s = buf.sample(8, 0.5, generator=torch.Generator().manual_seed(step))
        assert s.joint is not None and s.next_joint is not None
        plain = s._replace(joint=None, next_joint=None)
        x, y = learner.update(s), twin.update(plain)
        for key in ("critic_loss", "actor_loss", "q_mean", "target_mean", "td_abs"):
            torch.testing.assert_close(x[key], y[key], rtol=0, atol=0, equal_nan=True, msg=key)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        assert same(getattr(learner, name), getattr(twin, name))
    with pytest.raises(ValueError, match="batch.joint"):
        learner.update(s._replace(joint=s.joint[..., :-1]))


def test_a_state_saved_before_own_first_loads_as_without_it():
    """States saved before ``own_first`` existed hold no such config field: they trained with
    every agent's block in one order, so they load into a learner without it and are refused,
    naming the field, by one with it."""
    torch.manual_seed(9)
    old = MATD3(N, O, A, MATD3Config(share_params=True)).state_dict()
    del old["config"]["own_first"]
    MATD3(N, O, A, MATD3Config(share_params=True)).load_state_dict(old)
    with pytest.raises(ValueError, match=r"state has own_first=False, this learner has True"):
        MATD3(N, O, A, MATD3Config(share_params=True, own_first=True)).load_state_dict(old)
