"""The hand-written backward passes (flockrl.backprop) against autograd on the same networks,
and the learner's hand path against its autograd path."""

import copy

import pytest
import torch
from batches import random_batch

from flockrl import backprop
from flockrl.algos import make_learner
from flockrl.nets import NARROW_KERNEL_ENV, AgentFirstLayer, StackedMLP, mlp_forward_shared_input


@pytest.mark.parametrize("kernel", ["bmm", "transposed"])
@pytest.mark.parametrize("n_copies", [1, 2, 3])
@pytest.mark.parametrize("n_layers, out_dim", [(1, 2), (2, 1), (3, 1), (3, 2), (3, 9), (2, 12)])
@pytest.mark.parametrize("hidden", [6, 16])
def test_backward_equals_autograd(monkeypatch: pytest.MonkeyPatch, kernel: str, n_copies: int,
                                  n_layers: int, out_dim: int, hidden: int) -> None:
    """Weight, bias and input gradients of an arbitrary loss at the output, for the narrow
    layers' two kernels, wide outputs (9 > NARROW_MAX) and copies sharing an input (a first
    layer wider than NARROW_MAX runs one product per copy: nets.copies_linear)."""
    monkeypatch.setenv(NARROW_KERNEL_ENV, kernel)
    torch.manual_seed(0)
    g, r, d = 2, 7, 5
    net = StackedMLP(n_copies * g, d, out_dim, hidden=hidden, n_layers=n_layers)
    x = torch.randn(g, r, d, requires_grad=True)
    probe = torch.randn(n_copies * g, r, out_dim)  # loss = sum(probe * out)

    out = mlp_forward_shared_input(x, net.layer_params(), n_copies)
    (probe * out).sum().backward()

    mine, inputs = backprop.forward(x.detach(), net.layer_params(), n_copies)
    torch.testing.assert_close(mine, out.detach())
    grads = backprop.grad_buffers(list(net.parameters()))
    dx = backprop.backward(inputs, net.layer_params(), probe, grads, input_grad=True,
                           n_copies=n_copies)
    torch.testing.assert_close(dx, x.grad)
    for (gw, gb), layer in zip(grads, net.layers, strict=True):
        torch.testing.assert_close(gw, layer.weight.grad)
        torch.testing.assert_close(gb, layer.bias.grad)
    # weight gradients without the input's (the critic loss's case)
    grads = backprop.grad_buffers(list(net.parameters()))
    assert backprop.backward(inputs, net.layer_params(), probe, grads, n_copies=n_copies) is None
    for (gw, gb), layer in zip(grads, net.layers, strict=True):
        torch.testing.assert_close(gw, layer.weight.grad)
        torch.testing.assert_close(gb, layer.bias.grad)
    # no weight gradients asked: the input's alone, and no buffer is touched
    assert backprop.backward(inputs, net.layer_params(), probe) is None
    torch.testing.assert_close(backprop.backward(inputs, net.layer_params(), probe,
                                                 input_grad=True, n_copies=n_copies), x.grad)


@pytest.mark.parametrize("reorder", [False, True])
@pytest.mark.parametrize("strided", [False, True])
@pytest.mark.parametrize("n_copies", [1, 2])
def test_a_shared_first_layer_per_agent_equals_the_network_on_the_id_concatenated_input(
        reorder: bool, strided: bool, n_copies: int) -> None:
    """The oracle: the shared network on agent i's columns in its own order with one_hot(i)
    appended, all agents' rows stacked (as the learner built its input until 2026-12-25).
    AgentFirstLayer's output, through mlp_forward_shared_input and backprop.forward, and its
    weight gradients by hand equal it and autograd's through it; for an input that is a
    strided view (the target actors' rows) and contiguous, with and without a reordering."""
    torch.manual_seed(1)
    n, r, f = 3, 5, 4
    net = StackedMLP(n_copies, f + n, 1, hidden=6, n_layers=3)
    base = torch.randn(r, n, f)
    x = base.transpose(0, 1) if strided else base.transpose(0, 1).contiguous()  # (N, R, F)
    cols = torch.stack([torch.randperm(f) for _ in range(n)]) if reorder else None
    rows = torch.argsort(cols, dim=1) if cols is not None else None
    first = AgentFirstLayer(n, f, rows)

    xi = x if cols is None else x.gather(2, cols[:, None, :].expand(n, r, f))
    oracle_in = torch.cat([xi, torch.eye(n)[:, None, :].expand(n, r, n)], -1).reshape(1, n * r, -1)
    want = mlp_forward_shared_input(oracle_in, net.layer_params(), n_copies)
    probe = torch.randn_like(want)
    (probe * want).sum().backward()

    got = mlp_forward_shared_input(x, net.layer_params(), n_copies, first=first)
    torch.testing.assert_close(got, want)
    mine, inputs = backprop.forward(x, net.layer_params(), n_copies, first)
    torch.testing.assert_close(mine, want.detach())
    grads = backprop.grad_buffers(list(net.parameters()))
    assert backprop.backward(inputs, net.layer_params(), probe, grads, n_copies=n_copies,
                             first=first) is None
    for (gw, gb), layer in zip(grads, net.layers, strict=True):
        torch.testing.assert_close(gw, layer.weight.grad)
        torch.testing.assert_close(gb, layer.bias.grad)
    with pytest.raises(ValueError, match="no input gradient through an AgentFirstLayer"):
        backprop.backward(inputs, net.layer_params(), probe, grads, input_grad=True,
                          n_copies=n_copies, first=first)
    with pytest.raises(ValueError, match=r"first layer of 5 \+ 3 input rows expected, got weight \(\d, 7, 6\)"):
        AgentFirstLayer(n, f + 1).weights(*net.layer_params()[0])


def test_the_relu_masks_matter() -> None:
    """A network whose hidden units are mostly off: the gradient through them is zero, so a
    backward that forgot a mask would differ from autograd by far more than rounding."""
    torch.manual_seed(1)
    net = StackedMLP(1, 3, 1, hidden=8, n_layers=3)
    with torch.no_grad():
        net.layers[0].bias.fill_(-1.0)  # most first-layer units negative
    x = torch.randn(1, 50, 3, requires_grad=True)
    net(x).sum().backward()
    _, inputs = backprop.forward(x.detach(), net.layer_params())
    assert (inputs[1] == 0).float().mean() > 0.3
    dx = backprop.backward(inputs, net.layer_params(), torch.ones(1, 50, 1), input_grad=True)
    torch.testing.assert_close(dx, x.grad)


def _params(learner) -> list[torch.Tensor]:
    return [p for name in ("actor", "critic", "actor_target", "critic_target")
            for p in getattr(learner, name).parameters()]


@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize("reg", [0.0, 0.5])
def test_hand_path_updates_as_autograd_does(algo: str, share: bool, reg: float) -> None:
    """Four updates (actors on MATD3's schedule) from the same learner and batches: the same
    losses, Q-values, TD errors and parameters either way."""
    n, b, o, a = 3, 6, 4, 2
    torch.manual_seed(0)
    hand = make_learner(algo, n, o, a, share_params=share, action_reg=reg, grad_clip=0.05)
    auto = copy.deepcopy(hand)
    start = [p.clone() for p in _params(hand)]
    assert hand.hand_backward  # the default in float32
    auto.hand_backward = False
    for step in range(4):
        batch = random_batch(n, b, o, a, seed=step)
        out_hand, out_auto = hand.update(batch), auto.update(batch)
        for key in ("critic_loss", "actor_loss", "q_mean", "td_abs", "target_mean"):
            torch.testing.assert_close(out_hand[key], out_auto[key], msg=f"{key} at {step}",
                                       equal_nan=True)
        assert out_hand["actor_updated"] == out_auto["actor_updated"]
    for p, q, p0 in zip(_params(hand), _params(auto), start, strict=True):
        assert not torch.equal(p, p0)  # every network moved, targets included
        # Adam divides by the gradients' own scale, so rounding apart in a near-zero
        # gradient moves a weight by up to ~1e-5; a wrong gradient moves it by ~lr = 1e-2
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)


def test_autocast_learners_back_propagate_with_autograd() -> None:
    """Where autograd follows autocast's casts (precision 'bf16' without oneDNN's switch),
    the learner keeps autograd; in float32 it goes by hand."""
    fp32 = make_learner("matd3", 2, 3, 2)
    bf16 = make_learner("matd3", 2, 3, 2, precision="bf16")
    assert fp32.hand_backward
    assert bf16.hand_backward is (bf16.kernels.bf16 == "onednn-switch")
