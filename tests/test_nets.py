"""Stacked networks equal S separate nn.Linear networks; per-stack clipping equals per-net one."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from flockrl import nets
from flockrl.nets import (
    FP32_MATMUL_ENV,
    NARROW_KERNEL_ENV,
    NARROW_MAX,
    StackedLinear,
    StackedMLP,
    bf16_matmuls,
    bf16_matmuls_available,
    clip_grad_norm_per_stack_,
    copies_linear,
    fp32_matmul_route,
    fuse_copies,
    mlp_forward_shared_input,
    narrow_kernel,
    onednn_fp32_matmuls,
    onednn_switch_rounds,
    per_copy_products,
    split_copies,
    stacked_linear,
)


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Stack slice (w: (in, out), b: (1, out)) as nn.functional.linear."""
    return F.linear(x, w.T, b[0])


def test_stacked_linear_matches_per_stack_linear():
    torch.manual_seed(0)
    layer = StackedLinear(3, 4, 5)
    x = torch.randn(3, 7, 4)
    y = layer(x)
    assert y.shape == (3, 7, 5)
    for s in range(3):
        torch.testing.assert_close(y[s], _linear(x[s], layer.weight[s], layer.bias[s]))


def test_stacked_linear_init_bound_and_seed():
    torch.manual_seed(1)
    a = StackedLinear(4, 16, 8)
    torch.manual_seed(1)
    b = StackedLinear(4, 16, 8)
    torch.testing.assert_close(a.weight, b.weight, rtol=0, atol=0)
    bound = 1 / math.sqrt(16)
    assert a.weight.abs().max() <= bound and a.bias.abs().max() <= bound
    assert a.weight.abs().max() > 0.8 * bound  # really uniform on the full range
    assert not torch.equal(a.weight[0], a.weight[1])  # independent draws per stack
    assert a.weight.shape == (4, 16, 8) and a.bias.shape == (4, 1, 8)


def test_stacked_mlp_structure_and_forward():
    torch.manual_seed(2)
    net = StackedMLP(2, 6, 3, hidden=64, n_layers=3, out_act="tanh")
    dims = [(layer.in_dim, layer.out_dim) for layer in net.layers]
    assert dims == [(6, 64), (64, 64), (64, 3)]  # openai/maddpg mlp_model reading
    x = torch.randn(2, 5, 6)
    y = net(x)
    for s in range(2):
        h = x[s]
        for i, layer in enumerate(net.layers):
            h = _linear(h, layer.weight[s], layer.bias[s])
            h = torch.relu(h) if i < 2 else torch.tanh(h)
        torch.testing.assert_close(y[s], h)
    critic = StackedMLP(2, 6, 1, hidden=8, n_layers=2, out_act=None)
    assert len(critic.layers) == 2 and critic(x).shape == (2, 5, 1)
    with pytest.raises(ValueError, match="out_act"):
        StackedMLP(1, 2, 2, out_act="sigmoid")


def test_clip_grad_norm_per_stack_equals_separate_networks():
    torch.manual_seed(3)
    net = StackedMLP(3, 4, 2, hidden=8)
    x, target = torch.randn(3, 10, 4), torch.randn(3, 10, 2)
    # Scale stack 2's loss down so that it stays under the threshold (unclipped).
    scale = torch.tensor([1.0, 5.0, 1e-4]).view(3, 1, 1)
    ((net(x) - target).square() * scale).sum().backward()

    max_norm = 0.5
    separate = []
    for s in range(3):
        mods = [nn.Linear(layer.in_dim, layer.out_dim) for layer in net.layers]
        with torch.no_grad():
            for m, lin in zip(mods, net.layers):
                m.weight.copy_(lin.weight[s].T)
                m.bias.copy_(lin.bias[s, 0])
        h = x[s]
        for i, m in enumerate(mods):
            h = m(h) if i == len(mods) - 1 else torch.relu(m(h))
        ((h - target[s]).square() * scale[s]).sum().backward()
        params = [p for m in mods for p in m.parameters()]
        norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
        separate.append((mods, norm))

    norms = clip_grad_norm_per_stack_(net.parameters(), max_norm)
    for s, (mods, norm) in enumerate(separate):
        torch.testing.assert_close(norms[s], norm)
        for m, lin in zip(mods, net.layers):
            torch.testing.assert_close(lin.weight.grad[s], m.weight.grad.T)
            torch.testing.assert_close(lin.bias.grad[s, 0], m.bias.grad)
    assert norms[0] > max_norm and norms[2] < max_norm  # both branches exercised
    total = sum(
        lin.weight.grad[2].square().sum() + lin.bias.grad[2].square().sum() for lin in net.layers
    )
    torch.testing.assert_close(total.sqrt(), norms[2])  # unclipped stack untouched


def test_clip_grad_norm_per_stack_rejects_mixed_stacks():
    a, b = torch.zeros(2, 3, requires_grad=True), torch.zeros(3, 3, requires_grad=True)
    a.grad, b.grad = torch.ones(2, 3), torch.ones(3, 3)
    with pytest.raises(ValueError, match="leading stack"):
        clip_grad_norm_per_stack_([a, b], 1.0)


@pytest.mark.parametrize("kernel", ["bmm", "transposed"])
@pytest.mark.parametrize("out_dim", [1, 2, 9])
def test_stacked_linear_forward_and_gradients(out_dim, kernel, monkeypatch):
    """Both narrow-layer kernels (and bmm + in-place bias add for wide layers) match
    baddbmm's values and pass gradcheck."""
    monkeypatch.setenv(NARROW_KERNEL_ENV, kernel)
    assert narrow_kernel() == kernel
    torch.manual_seed(4)
    x = torch.randn(3, 5, 4, dtype=torch.double, requires_grad=True)
    w = torch.randn(3, 4, out_dim, dtype=torch.double, requires_grad=True)
    b = torch.randn(3, 1, out_dim, dtype=torch.double, requires_grad=True)
    torch.testing.assert_close(stacked_linear(x, w, b), torch.baddbmm(b, x, w))
    assert torch.autograd.gradcheck(stacked_linear, (x, w, b))


@pytest.mark.parametrize("n_layers", [1, 3])
def test_mlp_forward_shared_input_equals_repeated_input(n_layers):
    torch.manual_seed(5)
    net = StackedMLP(2 * 3, 7, 1, hidden=16, n_layers=n_layers)  # 2 copies x 3 groups
    x = torch.randn(3, 4, 7)
    y = mlp_forward_shared_input(x, net.layer_params(), 2)
    torch.testing.assert_close(y, net(x.repeat(2, 1, 1)))
    y.square().sum().backward()
    grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    net(x.repeat(2, 1, 1)).square().sum().backward()
    for g, p in zip(grads, net.parameters()):
        torch.testing.assert_close(g, p.grad)


@pytest.mark.parametrize("hidden", [8, 16])
def test_copies_linear_per_copy_products_equal_the_fused_product(hidden):
    """Outside autograd a first layer wider than NARROW_MAX runs one product per copy; it
    gives the fused product's values, and autograd, autocast and narrow layers keep the
    fused one."""
    torch.manual_seed(2)
    k, g, r, d = 3, 2, 5, 7
    w, b = torch.randn(k * g, d, hidden), torch.randn(k * g, 1, hidden)
    x = torch.randn(g, r, d)
    fused = split_copies(stacked_linear(x, fuse_copies(w, k), fuse_copies(b, k)), k)
    with torch.no_grad():
        assert per_copy_products(x, w) == (hidden > NARROW_MAX)
        torch.testing.assert_close(copies_linear(x, w, b, k), fused)
    for c in range(k):  # stack c * G + j is copy c of group j
        stacks = slice(c * g, (c + 1) * g)
        torch.testing.assert_close(fused[stacks], torch.bmm(x, w[stacks]) + b[stacks])
    if nets.onednn_switch_rounds() is False:  # oneDNN's float32 kernels keep it
        with torch.no_grad(), onednn_fp32_matmuls():
            assert per_copy_products(x, w) == (hidden > NARROW_MAX)
    assert not per_copy_products(x, w.requires_grad_())  # autograd records the fused product
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not per_copy_products(x, w.detach())
    assert not per_copy_products(x.double(), w.detach().double())


def test_stacked_linear_under_autocast_keeps_narrow_outputs_float32():
    """bf16 autocast: wide layers run in bf16, narrow ones (Q-values, actions) in float32."""
    torch.manual_seed(6)
    x, b = torch.randn(2, 8, 16), torch.randn(2, 1, 16)
    w_wide, w_narrow = torch.randn(2, 16, 16), torch.randn(2, 16, 1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        wide = stacked_linear(x, w_wide, b)
        narrow = stacked_linear(x, w_narrow, b[..., :1])
    assert wide.dtype == torch.bfloat16 and narrow.dtype == torch.float32
    torch.testing.assert_close(narrow, torch.baddbmm(b[..., :1], x, w_narrow))
    torch.testing.assert_close(wide.float(), torch.baddbmm(b, x, w_wide), atol=0.3, rtol=0.02)


def _precision() -> str:
    mm = getattr(torch.backends.mkldnn, "matmul", None)
    return getattr(mm, "fp32_precision", "none")


@pytest.mark.skipif(not bf16_matmuls_available(torch.device("cpu")),
                    reason="oneDNN does not round float32 products to bf16 on this CPU (or torch)")
def test_bf16_matmuls_round_wide_products_and_keep_narrow_ones_exact():
    """Inside bf16_matmuls a float32 bmm has bf16 products (relative error ~2^-9, float32
    output); stacked_linear's narrow layers (Q-values, actions) stay float32 products; the
    switch is restored on leaving, also after an error."""
    torch.manual_seed(7)
    x, b = torch.randn(2, 256, 64), torch.randn(2, 1, 64)
    w_wide, w_narrow = torch.randn(2, 64, 64), torch.randn(2, 64, 1)
    exact = torch.baddbmm(b.double(), x.double(), w_wide.double())
    before = _precision()
    with bf16_matmuls():
        wide = stacked_linear(x, w_wide, b)
        narrow = stacked_linear(x, w_narrow, b[..., :1])
    assert _precision() == before
    assert wide.dtype == torch.float32
    rel = ((wide.double() - exact).norm() / exact.norm()).item()
    assert 1e-4 < rel < 1e-2, rel  # bf16's rounding, not float32's (~1e-7)
    torch.testing.assert_close(narrow, torch.bmm(x, w_narrow) + b[..., :1])
    with pytest.raises(RuntimeError, match="inside"), bf16_matmuls():
        raise RuntimeError("inside")
    assert _precision() == before


def _rel_err(got: torch.Tensor, exact: torch.Tensor) -> float:
    return ((got.double() - exact).norm() / exact.norm()).item()


@pytest.mark.skipif(onednn_switch_rounds() is None, reason="no oneDNN float32-precision switch")
def test_onednn_switch_probe_tells_what_the_switch_does_to_other_products():
    """The probe's verdict holds for a product it did not try: bf16 inputs (~3e-3 relative
    error) where it says the switch rounds, float32 accuracy where it says it does not."""
    g = torch.Generator().manual_seed(11)
    a, b = torch.randn(3, 640, 96, generator=g), torch.randn(3, 96, 80, generator=g)
    with nets._onednn_fp32_precision("bf16"):
        rel = _rel_err(torch.bmm(a, b), torch.bmm(a.double(), b.double()))
    assert (1e-4 < rel < 1e-2) if onednn_switch_rounds() else rel < 1e-6, rel


@pytest.mark.skipif(onednn_switch_rounds() is not False,
                    reason="oneDNN's switch rounds to bf16 here (or does not exist)")
def test_onednn_fp32_matmuls_keep_float32_products_and_restore_the_switch():
    torch.manual_seed(8)
    x, b = torch.randn(2, 300, 64), torch.randn(2, 1, 64)
    w_wide, w_narrow = torch.randn(2, 64, 64), torch.randn(2, 64, 1)
    before = _precision()
    with onednn_fp32_matmuls():
        wide = stacked_linear(x, w_wide, b)
        narrow = stacked_linear(x, w_narrow, b[..., :1])
    assert _precision() == before
    assert _rel_err(wide, torch.baddbmm(b.double(), x.double(), w_wide.double())) < 1e-6
    torch.testing.assert_close(narrow, torch.bmm(x, w_narrow) + b[..., :1])


def test_onednn_fp32_matmuls_refuse_a_switch_that_rounds(monkeypatch):
    monkeypatch.setattr(nets, "onednn_switch_rounds", lambda: True)
    before = _precision()
    with pytest.raises(RuntimeError, match="does not keep float32"), onednn_fp32_matmuls():
        pass
    assert _precision() == before
    with onednn_fp32_matmuls(enabled=False):  # disabled: nothing checked, nothing set
        assert _precision() == before


def test_fp32_matmul_route_rule_and_variable(monkeypatch):
    """oneDNN's float32 kernels only where its switch keeps float32 on a non-Intel CPU; the
    variable forces either route, and refuses 'onednn' where it would round or is missing."""
    monkeypatch.delenv(FP32_MATMUL_ENV, raising=False)
    for rounds, vendor, want in [(False, "AuthenticAMD", "onednn"), (False, "", "onednn"),
                                 (False, "GenuineIntel", "default"), (True, "AuthenticAMD",
                                 "default"), (None, "AuthenticAMD", "default")]:
        monkeypatch.setattr(nets, "onednn_switch_rounds", lambda rounds=rounds: rounds)
        monkeypatch.setattr(nets, "_cpu_vendor", lambda vendor=vendor: vendor)
        assert fp32_matmul_route() == want, (rounds, vendor)
        monkeypatch.setenv(FP32_MATMUL_ENV, "Default")
        assert fp32_matmul_route() == "default"
        monkeypatch.setenv(FP32_MATMUL_ENV, "onednn")
        if rounds is False:
            assert fp32_matmul_route() == "onednn"
        else:
            with pytest.raises(ValueError, match="FLOCKRL_FP32_MATMUL=onednn: this CPU"):
                fp32_matmul_route()
        monkeypatch.delenv(FP32_MATMUL_ENV)
    monkeypatch.setenv(FP32_MATMUL_ENV, "mkl")
    with pytest.raises(ValueError, match="FLOCKRL_FP32_MATMUL='mkl'"):
        fp32_matmul_route()


def test_bf16_matmuls_disabled_is_a_no_op():
    x, w = torch.randn(2, 32, 64), torch.randn(2, 64, 64)
    with bf16_matmuls(enabled=False):
        assert _precision() != "bf16"
        out = torch.bmm(x, w)
    torch.testing.assert_close(out, torch.bmm(x, w), rtol=0, atol=0)


def test_narrow_kernel_default_follows_the_cpu_and_rejects_unknown_values(monkeypatch):
    monkeypatch.delenv(NARROW_KERNEL_ENV, raising=False)
    capability = torch.backends.cpu.get_cpu_capability()
    intel = nets._cpu_vendor() == "GenuineIntel"
    assert narrow_kernel() == ("bmm" if capability.startswith("AVX512") and intel else "transposed")
    for cap, vendor, want in [("AVX512", "GenuineIntel", "bmm"), ("AVX512", "AuthenticAMD",
                              "transposed"), ("AVX2", "GenuineIntel", "transposed"),
                              ("AVX2", "AuthenticAMD", "transposed"), ("DEFAULT", "", "transposed")]:
        monkeypatch.setattr(nets, "_cpu_capability", lambda cap=cap: cap)
        monkeypatch.setattr(nets, "_cpu_vendor", lambda vendor=vendor: vendor)
        assert narrow_kernel() == want, (cap, vendor)
        monkeypatch.setenv(NARROW_KERNEL_ENV, "BMM")  # the variable wins, in any case
        assert narrow_kernel() == "bmm"
        monkeypatch.delenv(NARROW_KERNEL_ENV)
    monkeypatch.setenv(NARROW_KERNEL_ENV, "fast")
    with pytest.raises(ValueError, match="FLOCKRL_NARROW_MATMUL='fast'"):
        narrow_kernel()


def test_transposed_narrow_kernel_computes_only_the_gradients_asked_for(monkeypatch):
    """A detached weight (the actor loss's critic) gets no gradient, the input does."""
    monkeypatch.setenv(NARROW_KERNEL_ENV, "transposed")
    torch.manual_seed(7)
    x = torch.randn(2, 6, 5, requires_grad=True)
    w, b = torch.randn(2, 5, 1), torch.randn(2, 1, 1)
    stacked_linear(x, w, b).sum().backward()
    torch.testing.assert_close(x.grad, w.transpose(1, 2).expand(2, 6, 5))


@pytest.mark.parametrize("kernel", ["bmm", "transposed"])
@pytest.mark.parametrize("units,batch", [(1, 16), (4, 1)])
def test_tiny_hidden_layers_and_one_row_batches_train_with_either_kernel(units, batch, kernel,
                                                                           monkeypatch):
    """Hidden layers of at most NARROW_MAX units go through the narrow kernel too: with one
    unit, or one row, its transposed output was already contiguous, so it returned a view,
    and the in-place ReLU after it raised."""
    from batches import random_batch

    from flockrl.algos import make_learner

    monkeypatch.setenv(NARROW_KERNEL_ENV, kernel)
    torch.manual_seed(7)
    learner = make_learner("matd3", 2, 3, 2, num_units=units)
    for _ in range(2):
        out = learner.update(random_batch(2, batch, 3, 2, terminal_rate=0.1))
        assert torch.isfinite(out["critic_loss"]).all()
