"""Hand-written backward passes of stacked MLPs, for the update's two losses.

The update's networks are small (64 units) and its batches wide (1024 rows per agent), so
autograd's own work, recording the graph, running it node by node, the gradient buffers it
allocates each step and the copies that undo the fused first layer's rearrangement, is a
visible part of each step on a CPU. The two losses of an update only ever need the same
few products, so they are written out here: :func:`forward` runs a stacked MLP and keeps
each layer's input, :func:`backward` turns a gradient at its output into gradients of its
weights (written into preallocated buffers) and, where asked, of its input.

Both run under ``torch.no_grad``; nothing here builds a graph. The layers are the
``(weight (S, in, out), bias (S, 1, out))`` pairs of :meth:`flockrl.nets.StackedMLP.layer_params`
with ReLU between layers and no output activation. The tests check every gradient against
autograd on the same networks (``tests/test_backprop.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from flockrl.nets import (
    AgentFirstLayer,
    copies_linear,
    fuse_copies,
    linear_grads,
    per_copy_products,
    split_copies,
    stacked_linear,
)

__all__ = ["backward", "forward", "grad_buffers"]

Layers = Sequence[tuple[torch.Tensor, torch.Tensor]]


@torch.no_grad()
def forward(x: torch.Tensor, layers: Layers, n_copies: int = 1,
            first: AgentFirstLayer | None = None) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """A stacked MLP's output and every layer's input, for :func:`backward`.

    Args:
        x: ``(G, R, in_dim)``; with ``first``, ``(N, B, F)`` (``G = 1``, ``R = N * B``).
        layers: ``n_copies * G`` stacks per layer; stack ``c * G + g`` reads ``x[g]`` (one
            fused first-layer product, as :func:`flockrl.nets.mlp_forward_shared_input`).
        n_copies: stacks per input (e.g. critics per agent).
        first: a shared network's first layer run per agent
            (:class:`flockrl.nets.AgentFirstLayer`).

    Returns:
        ``(n_copies * G, R, out_dim)`` and the layer inputs: ``x`` itself, then the ReLU
        outputs of the hidden layers, ``(n_copies * G, R, hidden)`` each.
    """
    (w, b), rest = layers[0], layers[1:]
    if n_copies > 1:
        h = copies_linear(x, w, b, n_copies, first)
    else:
        h = first.forward(x, w, b) if first is not None else stacked_linear(x, w, b)
    inputs = [x]
    for w, b in rest:
        h = torch.relu_(h)
        inputs.append(h)
        h = stacked_linear(h, w, b)
    return h, inputs


@torch.no_grad()
def backward(inputs: Sequence[torch.Tensor], layers: Layers, grad_out: torch.Tensor,
             grads: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None,
             input_grad: bool = False, n_copies: int = 1,
             first: AgentFirstLayer | None = None) -> torch.Tensor | None:
    """Back-propagate ``grad_out`` through the network :func:`forward` ran.

    Args:
        inputs: :func:`forward`'s layer inputs.
        layers: the same layers.
        grad_out: ``(n_copies * G, R, out_dim)``, the loss's gradient at the output.
        grads: per layer, ``(weight grad, bias grad)`` buffers shaped like the layer's
            parameters, overwritten with the gradients; None: weights get no gradient (a
            loss differentiated through the network to its input only).
        input_grad: also return the gradient at ``inputs[0]``.
        n_copies, first: as in :func:`forward` (``first`` forms no input gradient: a shared
            network's input is data, never differentiated).

    Returns:
        ``(G, R, in_dim)``, the input's gradient (summed over copies), or None.
    """
    if first is not None and input_grad:
        raise ValueError("backprop.backward: no input gradient through an AgentFirstLayer")
    g = grad_out
    for layer in range(len(layers) - 1, -1, -1):
        w = layers[layer][0]
        x = inputs[layer]
        bottom = layer == 0
        if (bottom and n_copies > 1 and first is None and not input_grad and grads is not None
                and per_copy_products(x, w)):
            # as copies_linear's forward: each copy's weight gradient straight into its buffer
            gw, gb = grads[0]
            xt, groups = x.transpose(1, 2), x.shape[0]
            for c in range(n_copies):  # the copies (twin critics), not the agents
                stacks = slice(c * groups, (c + 1) * groups)
                torch.bmm(xt, g[stacks], out=gw[stacks])
            torch.sum(g, 1, keepdim=True, out=gb)
            return None
        fused = bottom and n_copies > 1
        if fused:
            w, g = fuse_copies(w, n_copies), fuse_copies(g, n_copies)
        dx: torch.Tensor | None = None
        dw: torch.Tensor | None
        db: torch.Tensor | None
        if bottom and first is not None:
            if grads is None:
                return None
            dw, db = first.weight_grads(x, g)
        else:
            dx, dw, db = linear_grads(g, x, w, not bottom or input_grad, grads is not None)
        if grads is not None:
            gw, gb = grads[layer]
            assert dw is not None and db is not None
            if fused:
                dw, db = split_copies(dw, n_copies), split_copies(db, n_copies)
            gw.copy_(dw)
            gb.copy_(db)
        if bottom:
            return dx
        assert dx is not None
        g = torch.ops.aten.threshold_backward.grad_input(dx, x, 0.0, grad_input=dx)
    return None  # no layers


def grad_buffers(params: Sequence[torch.nn.Parameter]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Zeroed ``(weight grad, bias grad)`` buffers for a network's parameters, in layer order
    (``StackedMLP.parameters()``: weight, bias, weight, bias, ...)."""
    bufs = [torch.zeros_like(p) for p in params]
    return list(zip(bufs[0::2], bufs[1::2], strict=True))
