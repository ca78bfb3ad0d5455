"""Stacked (batched-weights) networks: ``S`` independent MLPs evaluated in one batched matmul.

Every agent (and every twin critic) of MADDPG / MATD3 owns a small, separate
network. Instead of ``S`` ``nn.Module`` objects and a Python loop, the weights of
all ``S`` networks live in one tensor with a leading *stack* axis and each layer
is a single batched matmul (:func:`stacked_linear`). Mathematically this is exactly
``S`` separate ``nn.Linear`` stacks; the equivalence is what
:func:`clip_grad_norm_per_stack_` and the tests rely on.

Shape convention: activations are ``(S, B, features)`` -- stack ``s`` sees its own
batch ``B`` of rows.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import platform
from collections.abc import Iterable, Iterator, Sequence
from itertools import pairwise
from typing import Any, Literal, cast

import torch
from torch import nn

__all__ = [
    "AgentFirstLayer",
    "StackedLinear",
    "StackedMLP",
    "UpdateKernels",
    "bf16_matmuls",
    "bf16_matmuls_available",
    "clip_grad_norm_per_stack_",
    "copies_linear",
    "cpuinfo_field",
    "fp32_matmul_route",
    "fuse_copies",
    "linear_grads",
    "mlp_forward",
    "mlp_forward_shared_input",
    "narrow_kernel",
    "native_bf16",
    "onednn_fp32_matmuls",
    "onednn_switch_rounds",
    "per_copy_products",
    "split_copies",
    "stacked_linear",
    "update_kernels",
]

OutAct = Literal["tanh"] | None


class StackedLinear(nn.Module):
    """``n_stacks`` independent affine maps ``y_s = x_s @ W_s + b_s``.

    Attributes:
        weight: ``(n_stacks, in_dim, out_dim)``; note ``weight[s]`` is the *transpose*
            of the equivalent ``nn.Linear(in_dim, out_dim).weight`` (so the forward
            is a plain batched matmul without a transpose).
        bias: ``(n_stacks, 1, out_dim)`` (the singleton broadcasts over the batch).
    """

    def __init__(self, n_stacks: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        for name, value in (("n_stacks", n_stacks), ("in_dim", in_dim), ("out_dim", out_dim)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.n_stacks, self.in_dim, self.out_dim = n_stacks, in_dim, out_dim
        self.weight = nn.Parameter(torch.empty(n_stacks, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(n_stacks, 1, out_dim))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Initialise like ``nn.Linear``: weight and bias ~ U(-1/sqrt(in), 1/sqrt(in)).

        (``nn.Linear``'s ``kaiming_uniform_(a=sqrt(5))`` reduces to exactly this bound.)
        Drawn from the global torch RNG, so ``torch.manual_seed`` makes it reproducible;
        every stack gets its own independent draw.
        """
        bound = 1.0 / math.sqrt(self.in_dim)
        self.weight.uniform_(-bound, bound)
        self.bias.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(n_stacks, B, in_dim)`` -> ``(n_stacks, B, out_dim)``."""
        return stacked_linear(x, self.weight, self.bias)

    def extra_repr(self) -> str:
        return f"n_stacks={self.n_stacks}, in_dim={self.in_dim}, out_dim={self.out_dim}"


# Output widths up to this (Q-values, actions) stay float32 under autocast.
NARROW_MAX = 8


def _onednn_matmul() -> Any:
    """``torch.backends.mkldnn.matmul`` (its ``fp32_precision`` switch), None before torch 2.7."""
    return getattr(torch.backends.mkldnn, "matmul", None)


def native_bf16(device: torch.device) -> bool:
    """Whether bf16 products run natively on ``device``: CUDA, or a CPU on which oneDNN has
    bf16 kernels (AVX512-BF16 or AMX). Elsewhere autocast emulates them, far slower."""
    if device.type == "cuda":
        return True
    return (device.type == "cpu" and torch.backends.mkldnn.is_available()
            and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()))


def _onednn_switch_available() -> bool:
    """Whether torch has oneDNN's float32-precision switch (2.7 and later) and routes float32
    CPU matmuls through oneDNN when it is set (only where oneDNN has bf16 kernels)."""
    mm = _onednn_matmul()
    return (mm is not None and hasattr(mm, "fp32_precision")
            and native_bf16(torch.device("cpu")))


@functools.cache
def onednn_switch_rounds() -> bool | None:
    """What oneDNN's ``fp32_precision = 'bf16'`` switch does to float32 CPU products here.

    ``True``: it rounds their inputs to bf16 (measured on the Intel AMX development VM).
    ``False``: the products stay float32, computed by oneDNN's float32 kernels instead of
    torch's default BLAS (measured on an AVX512-BF16 AMD EPYC without AMX: oneDNN has no
    implicit-bf16 kernels there). ``None``: no such switch. Found once per process by
    multiplying random matrices of the update's shapes inside the switch and comparing with
    float64 (bf16 inputs err ~3e-3 relative, float32 ones ~1e-7); deterministic on a machine.
    """
    if not _onednn_switch_available():
        return None
    g = torch.Generator().manual_seed(0)
    worst = 0.0
    for shape_a, shape_b in (((2, 256, 64), (2, 64, 64)), ((2, 1024, 180), (2, 180, 128)),
                             ((2, 128, 1024), (2, 1024, 64))):
        a, b = torch.randn(shape_a, generator=g), torch.randn(shape_b, generator=g)
        # autocast off: called first inside a caller's bf16 autocast, it would see bf16 anyway
        with torch.autocast("cpu", enabled=False), _onednn_fp32_precision("bf16"):
            got = torch.bmm(a, b)
        exact = torch.bmm(a.double(), b.double())
        worst = max(worst, ((got.double() - exact).norm() / exact.norm()).item())
    return worst > 1e-5  # anything short of float32 accuracy counts as rounding


def bf16_matmuls_available(device: torch.device) -> bool:
    """Whether :func:`bf16_matmuls` multiplies in bf16 on ``device``: a CPU on which oneDNN's
    float32-precision switch really rounds to bf16 (:func:`onednn_switch_rounds`; AMX CPUs)."""
    return device.type == "cpu" and onednn_switch_rounds() is True


FP32_MATMUL_ENV = "FLOCKRL_FP32_MATMUL"
"""Environment variable that forces the route of float32 CPU matmuls in the update: ``default``
(torch's BLAS) or ``onednn`` (default: chosen by :func:`fp32_matmul_route`)."""


def fp32_matmul_route() -> Literal["default", "onednn"]:
    """Which kernels the update's float32 CPU matmuls use: torch's default BLAS or oneDNN's.

    torch 2.13 sends float32 ``bmm`` to oneDNN only under oneDNN's bf16 precision switch. On
    CPUs where that switch keeps float32 products (:func:`onednn_switch_rounds` is False)
    oneDNN's float32 kernels can be the faster ones: on an AVX-512 AMD EPYC (Zen 4) VM the
    update's wide products ran 1.2-1.9x faster and a whole fp32 MATD3 update 16% (MADDPG 15%;
    docs/benchmarks.md, twelfth session). So the default is ``onednn`` where the switch keeps
    float32 on a non-Intel CPU (Intel's own BLAS is not second to oneDNN there, and no such
    Intel CPU was measured), ``default`` elsewhere. ``FLOCKRL_FP32_MATMUL`` overrides it.

    Raises:
        ValueError: the variable is set to an unknown value, or to ``onednn`` on a machine
            where that switch would round the products to bf16 or does not exist.
    """
    forced = os.environ.get(FP32_MATMUL_ENV, "").strip().lower()
    if forced not in ("", "default", "onednn"):
        raise ValueError(
            f"{FP32_MATMUL_ENV}={forced!r}: expected 'default' or 'onednn' (or unset)")
    if forced == "default":
        return "default"
    keeps_fp32 = onednn_switch_rounds() is False
    if forced == "onednn":
        if not keeps_fp32:
            why = ("has no oneDNN float32-precision switch" if onednn_switch_rounds() is None
                   else "would round the products to bf16 under oneDNN's switch")
            raise ValueError(f"{FP32_MATMUL_ENV}=onednn: this CPU (or torch) {why}; "
                             "unset it or use 'default'")
        return "onednn"
    return "onednn" if keeps_fp32 and _cpu_vendor() != "GenuineIntel" else "default"


@contextlib.contextmanager
def onednn_fp32_matmuls(enabled: bool = True) -> Iterator[None]:
    """Inside the block, float32 CPU matmuls run on oneDNN's float32 kernels (the
    ``fp32_matmul_route() == 'onednn'`` case; wide layers only, see :func:`stacked_linear`).

    Only valid where :func:`onednn_switch_rounds` is False: the route is oneDNN's bf16 switch,
    which on those CPUs keeps float32 products. Process-wide while the block runs, restored
    afterwards; ``enabled=False`` makes it a no-op.

    Raises:
        RuntimeError: entered (enabled) on a CPU where the switch would round to bf16.
    """
    if not enabled:
        yield
        return
    if onednn_switch_rounds() is not False:
        raise RuntimeError("onednn_fp32_matmuls: oneDNN's switch does not keep float32 "
                           "products on this CPU (see flockrl.nets.onednn_switch_rounds)")
    with _onednn_fp32_precision("bf16"):
        yield


@contextlib.contextmanager
def bf16_matmuls(enabled: bool = True) -> Iterator[None]:
    """Inside the block, float32 matmuls on the CPU multiply in bf16 (oneDNN; inputs rounded to
    bf16 inside the kernel, products accumulated and returned in float32).

    The CPU's counterpart of TF32 on GPUs: tensors, activations and elementwise work stay
    float32, so there are no casts around the matmuls (autocast's copies and bf16 elementwise
    ops cost more than its faster matmuls saved). The switch is process-wide while the block
    runs, and restored afterwards. ``enabled=False`` makes it a no-op. Only where
    :func:`bf16_matmuls_available` is the product bf16: elsewhere the switch does nothing, or
    (see :func:`onednn_switch_rounds`) runs float32 products on oneDNN's kernels.
    """
    if not enabled:
        yield
        return
    with _onednn_fp32_precision("bf16"):
        yield


@contextlib.contextmanager
def _onednn_fp32_precision(value: str) -> Iterator[None]:
    """oneDNN's float32 matmul precision set to ``value`` ('bf16' or 'none') inside the block."""
    mm = _onednn_matmul()
    before = mm.fp32_precision
    mm.fp32_precision = value
    try:
        yield
    finally:
        mm.fp32_precision = before


def _bf16_matmuls_on() -> bool:
    mm = _onednn_matmul()
    return mm is not None and getattr(mm, "fp32_precision", "none") == "bf16"


NARROW_KERNEL_ENV = "FLOCKRL_NARROW_MATMUL"
"""Environment variable that forces the narrow layers' CPU kernels: ``bmm`` or ``transposed``
(default: chosen by :func:`narrow_kernel` from the CPU's vector extensions)."""


def narrow_kernel() -> Literal["bmm", "transposed"]:
    """Which kernels the narrow float32 CPU layers (``out_dim <= NARROW_MAX``) use.

    ``bmm``: the plain product and autograd's backward. ``transposed``: :class:`_NarrowLinear`,
    the same products with the narrow dimension as the GEMM's ``M`` and a broadcast multiply
    for the rank-1 input gradient. Which is faster depends on the CPU's BLAS kernels, so the
    default is a fixed rule by the CPU's vendor and widest vector extension, measured on one CPU
    of each kind (docs/benchmarks.md, eleventh and twelfth sessions): ``bmm`` on Intel CPUs with
    AVX-512 (the faster one on the Intel development VM with torch 2.13), ``transposed``
    elsewhere. On an AVX2 AMD EPYC (Zen 1) VM these layers ran 1.1-3x faster turned around and
    the whole update about 4%; on an AVX-512 AMD EPYC (Zen 4) VM 1.3-3.4x and the update 5-7%.
    A fixed rule rather than timing at start keeps a seeded run bit-reproducible on a given
    machine.
    ``FLOCKRL_NARROW_MATMUL`` overrides it.
    """
    forced = os.environ.get(NARROW_KERNEL_ENV, "").strip().lower()
    if forced in ("bmm", "transposed"):
        return cast('Literal["bmm", "transposed"]', forced)
    if forced:
        raise ValueError(
            f"{NARROW_KERNEL_ENV}={forced!r}: expected 'bmm' or 'transposed' (or unset)"
        )
    intel_avx512 = _cpu_capability().startswith("AVX512") and _cpu_vendor() == "GenuineIntel"
    return "bmm" if intel_avx512 else "transposed"


@dataclasses.dataclass(frozen=True)
class UpdateKernels:
    """How an update of a given precision multiplies on a given device (:func:`update_kernels`).

    Attributes:
        narrow_layers: the narrow output layers' CPU kernel (:func:`narrow_kernel`); None off
            the CPU.
        fp32_matmul_route: the wide float32 products' CPU kernels (:func:`fp32_matmul_route`)
            for ``precision='fp32'``, ``'default'`` for ``'bf16'``; None off the CPU.
        bf16: None for ``'fp32'``; for ``'bf16'``, ``'onednn-switch'`` (:func:`bf16_matmuls`,
            where :func:`bf16_matmuls_available`), else ``'autocast'``, or
            ``'autocast-emulated'`` where the device has no native bf16 (:func:`native_bf16`).
    """

    narrow_layers: Literal["bmm", "transposed"] | None
    fp32_matmul_route: Literal["default", "onednn"] | None
    bf16: Literal["onednn-switch", "autocast", "autocast-emulated"] | None

    def as_dict(self) -> dict[str, str]:
        """The fields that apply (not None), e.g. for ``system.json``."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


def update_kernels(device: torch.device | str, precision: str) -> UpdateKernels:
    """The one rule for the kernels a learner of ``precision`` ('fp32' or 'bf16') uses on
    ``device``; learners follow it and ``flockrl.machine`` reports it.

    Raises:
        ValueError: a kernel environment variable has a bad value (:func:`narrow_kernel`,
            :func:`fp32_matmul_route`).
    """
    device = torch.device(device)
    cpu = device.type == "cpu"
    bf16: Literal["onednn-switch", "autocast", "autocast-emulated"] | None = None
    if precision == "bf16":
        if bf16_matmuls_available(device):
            bf16 = "onednn-switch"
        else:
            bf16 = "autocast" if native_bf16(device) else "autocast-emulated"
    route: Literal["default", "onednn"] | None = None
    if cpu:
        route = fp32_matmul_route() if precision == "fp32" else "default"
    return UpdateKernels(narrow_kernel() if cpu else None, route, bf16)


@functools.cache
def _cpu_capability() -> str:
    """torch's CPU vector capability ('AVX512', 'AVX2', 'DEFAULT', ...), read once."""
    get = getattr(torch.backends.cpu, "get_cpu_capability", None)
    return str(get()) if get is not None else "DEFAULT"


def cpuinfo_field(key: str) -> str | None:
    """The first ``key : value`` line's value in ``/proc/cpuinfo`` (Linux), or None."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(key):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return None


@functools.cache
def _cpu_vendor() -> str:
    """The CPU's vendor string ('GenuineIntel', 'AuthenticAMD', ...; '' when unknown), read once:
    from /proc/cpuinfo on Linux, else from :func:`platform.processor` (Windows names it there)."""
    vendor = cpuinfo_field("vendor_id")
    if vendor is not None:
        return vendor
    text = platform.processor()
    return next((v for v in ("GenuineIntel", "AuthenticAMD") if v in text), "")


class _NarrowLinear(torch.autograd.Function):
    """``y = x @ W + b`` for a narrow output (``out_dim <= NARROW_MAX``), with the products
    turned around.

    Some BLAS libraries handle ``(B, in) @ (in, 1 or 2)`` (a GEMM with a tiny ``N``) and the
    default backward products (``x^T g`` with a tiny ``N``, ``g W^T`` with ``K = 1``) poorly.
    The same products with the small dimension as ``M`` (``W^T x^T``, ``g^T x``) and, for one
    output, a broadcast multiply for the input gradient give the same values up to float
    rounding. Shapes as in :func:`stacked_linear`.

    ``forward`` takes ``ctx`` itself: with a separate ``setup_context`` every ``apply`` binds
    its arguments through ``inspect.signature`` first (34 against 82 us per small call here).
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, w)
        # (S, out, in) @ (S, in, B) -> (S, out, B), returned as (S, B, out)
        y_t = torch.bmm(w.transpose(1, 2), x.transpose(1, 2)).add_(b.transpose(1, 2))
        # always a new tensor: where out or B is 1 the transpose is already contiguous, and a
        # view returned from here cannot take the in-place ReLU that follows a hidden layer
        return y_t.transpose(1, 2).clone(memory_format=torch.contiguous_format)

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        (g,) = grads  # (S, B, out)
        x, w = ctx.saved_tensors
        return _turned_around_grads(g, x, w, *ctx.needs_input_grad)


def _turned_around_grads(g: torch.Tensor, x: torch.Tensor, w: torch.Tensor, need_dx: bool,
                         need_dw: bool, need_db: bool) -> tuple[torch.Tensor | None, ...]:
    """:class:`_NarrowLinear`'s gradients (see :func:`linear_grads`)."""
    dx = dw = db = None
    if need_dx:
        if w.shape[-1] == 1:  # an outer product, not a K = 1 GEMM
            dx = g * w.transpose(1, 2)
        else:
            dx = torch.bmm(g, w.transpose(1, 2))
    if need_dw:
        dw = torch.bmm(g.transpose(1, 2), x).transpose(1, 2)  # (S, in, out)
    if need_db:
        db = g.sum(1, keepdim=True)
    return dx, dw, db


def linear_grads(g: torch.Tensor, x: torch.Tensor, w: torch.Tensor, need_dx: bool = True,
                 need_dw: bool = True) -> tuple[torch.Tensor | None, ...]:
    """The gradients of ``y = x @ w + b`` (:func:`stacked_linear`) given ``g = dL/dy``.

    Args:
        g: ``(S, B, out)``; x: ``(S, B, in)``; w: ``(S, in, out)``.
        need_dx, need_dw: which gradients to form (``need_dw`` gives the bias's too).

    Returns:
        ``dx (S, B, in)``, ``dw (S, in, out)``, ``db (S, 1, out)``; None where not needed.
        Narrow float32 CPU layers use the products :func:`narrow_kernel` picks, as autograd
        does through :func:`stacked_linear`.
    """
    if _turned_around(x, w):
        return _turned_around_grads(g, x, w, need_dx, need_dw, need_dw)
    dx = torch.bmm(g, w.transpose(1, 2)) if need_dx else None
    dw = torch.bmm(x.transpose(1, 2), g) if need_dw else None
    db = g.sum(1, keepdim=True) if need_dw else None
    return dx, dw, db


def _turned_around(x: torch.Tensor, w: torch.Tensor) -> bool:
    """Whether the layer ``x @ w`` runs on :class:`_NarrowLinear`'s products: a narrow CPU
    layer outside autocast, where :func:`narrow_kernel` picks them (forward and backward, by
    autograd or by hand, follow this one rule)."""
    return (x.device.type == "cpu" and w.shape[-1] <= NARROW_MAX
            and not torch.is_autocast_enabled("cpu") and narrow_kernel() == "transposed")


def stacked_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``x (S, B, in) @ w (S, in, out) + b (S, 1, out)``, picking the fastest kernels.

    On the CPU in float32 this is ``bmm`` followed by an in-place bias add. ``baddbmm``
    first copies the broadcast bias into its whole output and then accumulates into it,
    which made the paper-sized MATD3 and MADDPG updates 4% and 11% slower with torch 2.13
    (``benchmarks/ab_revisions.py``, docs/benchmarks.md). The narrow 64 -> 1 and 64 -> 2
    layers use :func:`narrow_kernel`'s choice for this CPU. Under ``torch.autocast`` (e.g.
    bf16 matmuls, see ``MATD3Config.precision``) and on other devices ``baddbmm`` is used:
    there it was the faster one (autocast), or it folds the bias into the GEMM (cuBLAS).
    Narrow output layers (Q-values, actions) are always computed in float32: they cost
    little, and Q-values of a few hundred would otherwise be rounded to bf16's 3
    significant digits; the same holds inside :func:`bf16_matmuls` (their forward products
    are float32, their backward ones bf16).
    """
    autocast = torch.is_autocast_enabled(x.device.type)
    if autocast and w.shape[-1] <= NARROW_MAX:
        with torch.autocast(x.device.type, enabled=False):
            return torch.baddbmm(b.float(), x.float(), w.float())
    if not autocast and x.device.type == "cpu":
        if w.shape[-1] <= NARROW_MAX:
            narrow = _NarrowLinear.apply if _turned_around(x, w) else _bmm_add
            # Q-values and actions: float32 products even inside bf16_matmuls, and the
            # default BLAS with the chosen narrow kernel inside onednn_fp32_matmuls
            exact = _onednn_fp32_precision("none") if _bf16_matmuls_on() else contextlib.nullcontext()
            with exact:
                return narrow(x, w, b)
        return _bmm_add(x, w, b)
    return torch.baddbmm(b, x, w)


def _bmm_add(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # in place is safe: bmm's backward needs its inputs, not its output
    return torch.bmm(x, w).add_(b)


@dataclasses.dataclass(frozen=True)
class AgentFirstLayer:
    """The first layer of a network shared by ``N`` agents, run on their rows as they are.

    A shared network reads agent ``i``'s input ``x_i`` (``F`` columns) with ``one_hot(i)``
    appended, and, with ``MATD3Config.own_first``, with ``x_i``'s columns reordered so that
    its own blocks come first. The stored weight ``W`` has ``F + N`` rows (the last ``N`` for
    the id). Since the layer is linear, ``[x_i[cols_i], one_hot(i)] W + b = x_i W_i + b_i``
    with ``W_i = W[rows_i]`` (``rows_i`` the inverse of ``cols_i``: row ``rows_i[c]`` of ``W``
    multiplies column ``c`` of ``x_i``) and ``b_i = b + W[F + i]``. So the input stays the
    agent-major tensor it is (a replay sample's joint rows, a strided view of observations)
    and the small per-agent weights are formed instead of a copy of the input with the id
    columns (or the reordered columns) in it: at 17 agents that copy was a quarter of a
    shared update.

    Args:
        n_agents: ``N``.
        in_dim: ``F``, the input columns without the id.
        rows: ``(N, F)`` long, ``rows_i``; None for the identity (no reordering), where
            ``W_i`` is a broadcast view of ``W[:F]``.
    """

    n_agents: int
    in_dim: int
    rows: torch.Tensor | None = None

    def weights(self, w: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Stored ``w (1, F + N, H)``, ``b (1, 1, H)`` -> per agent ``(N, F, H)``, ``(N, 1, H)``
        (differentiable: autograd sums the agents' gradients back into the stored rows)."""
        n, f = self.n_agents, self.in_dim
        if tuple(w.shape[:2]) != (1, f + n):
            raise ValueError(f"AgentFirstLayer: a shared first layer of {f} + {n} input rows "
                             f"expected, got weight {tuple(w.shape)}")
        w0 = w[0]
        wg = w0[:f].expand(n, f, w.shape[-1]) if self.rows is None else w0[self.rows]
        return wg, (b[0] + w0[f:]).unsqueeze(1)

    def forward(self, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``x (N, R, F)`` -> the layer's output ``(1, N * R, H)``, agent-major rows: what the
        shared network's next layers read (as from ``[x_i, one_hot(i)]`` stacked)."""
        wg, bg = self.weights(w, b)
        return stacked_linear(x, wg, bg).view(1, -1, w.shape[-1])

    def weight_grads(self, x: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The stored weight's and bias's gradients, ``(1, F + N, H)`` and ``(1, 1, H)``, from
        the input ``x (N, R, F)`` and the gradient ``g`` at :meth:`forward`'s output
        (``(1, N * R, H)``)."""
        n, f = self.n_agents, self.in_dim
        h = g.shape[-1]
        g = g.reshape(n, -1, h)
        dw = g.new_empty(1, f + n, h)
        db_i = g.sum(1)  # (N, H): the id rows' gradients
        if self.rows is None and x.is_contiguous():  # one product over all agents' rows
            torch.mm(x.view(-1, f).t(), g.view(-1, h), out=dw[0, :f])
        else:
            dw_i = torch.bmm(x.transpose(1, 2), g)  # (N, F, H)
            if self.rows is None:
                torch.sum(dw_i, 0, out=dw[0, :f])
            else:
                dw[0, :f].zero_().index_add_(0, self.rows.reshape(-1), dw_i.view(-1, h))
        dw[0, f:] = db_i
        return dw, db_i.sum(0).view(1, 1, h)


def mlp_forward(
    x: torch.Tensor,
    layers: Sequence[tuple[torch.Tensor, torch.Tensor]],
    out_act: OutAct = None,
    first: AgentFirstLayer | None = None,
) -> torch.Tensor:
    """Functional stacked MLP: ReLU between layers, optional tanh at the end.

    Args:
        x: ``(S, B, in_dim)``; with ``first``, ``(N, B, F)``, the agents' own rows.
        layers: ``(weight (S, in, out), bias (S, 1, out))`` per layer; may be slices
            or detached views of a :class:`StackedMLP`'s parameters.
        out_act: ``"tanh"`` or ``None``.
        first: a shared network's first layer run per agent (:class:`AgentFirstLayer`).

    Returns:
        ``(S, B, out_dim)``; with ``first``, ``(1, N * B, out_dim)``.
    """
    if first is not None:
        (w, b), layers = layers[0], layers[1:]
        x = first.forward(x, w, b)
        if not layers:
            return _out_activation(x, out_act)
        x = torch.relu_(x)
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        x = stacked_linear(x, w, b)
        if i < last:
            # In place: the matmul's backward does not need its output, relu's needs
            # only its own output, so this saves one allocation per layer.
            x = torch.relu_(x)
    return _out_activation(x, out_act)


def _out_activation(x: torch.Tensor, out_act: OutAct) -> torch.Tensor:
    if out_act == "tanh":
        return torch.tanh(x)
    if out_act is not None:
        raise ValueError(f"out_act must be 'tanh' or None, got {out_act!r}")
    return x


def mlp_forward_shared_input(
    x: torch.Tensor,
    layers: Sequence[tuple[torch.Tensor, torch.Tensor]],
    n_copies: int,
    out_act: OutAct = None,
    first: AgentFirstLayer | None = None,
) -> torch.Tensor:
    """Stacked MLP whose ``n_copies * G`` stacks read ``G`` inputs, ``n_copies`` stacks each.

    Stack ``c * G + g`` (copy-major, e.g. twin critic ``c`` of agent ``g``) reads ``x[g]``.
    Rather than copying ``x`` ``n_copies`` times, the first layers of the copies are
    fused into one wider matmul ``(G, R, in) @ (G, in, n_copies * H)`` and only its
    (smaller) output is rearranged; measured 10-30% faster for the twin critics.

    Args:
        x: ``(G, R, in_dim)``.
        layers: per-layer ``(weight (n_copies*G, in, out), bias (n_copies*G, 1, out))``.
        n_copies: stacks per input (e.g. critics per agent).
        out_act, first: as in :func:`mlp_forward` (with ``first``, ``G = 1`` and ``x`` is
            ``(N, B, F)``, ``R = N * B``).

    Returns:
        ``(n_copies * G, R, out_dim)``, identical (up to rounding) to
        ``mlp_forward(x.repeat(n_copies, 1, 1), layers, out_act)``.
    """
    if n_copies == 1:
        return mlp_forward(x, layers, out_act, first)
    (w, b), rest = layers[0], layers[1:]
    y = copies_linear(x, w, b, n_copies, first)  # (K*G, R, H)
    return mlp_forward(torch.relu_(y), rest, out_act) if rest else _out_activation(y, out_act)


def copies_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, n_copies: int,
                  first: AgentFirstLayer | None = None) -> torch.Tensor:
    """The first layer of :func:`mlp_forward_shared_input`: stack ``c * G + g`` applied to
    ``x[g]``, without copying ``x``.

    On the CPU in float32 outside autograd and autocast (the target critics, the update's
    hand-written passes) each copy's product writes straight into its slice of the output,
    one ``bmm`` per copy (the twin critics: two), since the weights of copy ``c`` are the
    contiguous stacks ``[c * G, (c + 1) * G)``. Elsewhere the copies' weights are fused into
    one wider product whose output is rearranged (:func:`fuse_copies`, :func:`split_copies`):
    autograd cannot record ``out=`` products, and on a GPU one launch beats two. At the
    paper's shapes the per-copy products took mostly 0.7-0.9x the time of the fused product
    and its copies (single runs 0.5-1.1x), forward and weight gradient each, and whole updates were no faster beyond the
    VM's noise (``benchmarks/twin_first_layer.py``; docs/benchmarks.md, 2026-12-25,
    thirty-second session).

    Args:
        x: ``(G, R, in)``; with ``first``, ``(N, B, F)`` (``G = 1``, ``R = N * B``).
        w, b: ``(n_copies * G, in, H)``, ``(n_copies * G, 1, H)``.
        n_copies: ``K``.
        first: a shared network's first layer (:class:`AgentFirstLayer`; always fused).

    Returns:
        ``(n_copies * G, R, H)``.
    """
    if first is None and per_copy_products(x, w):
        g = x.shape[0]
        out = x.new_empty(n_copies * g, x.shape[1], w.shape[-1])
        for c in range(n_copies):  # the copies of one network (twin critics), not the agents
            stacks = slice(c * g, (c + 1) * g)
            torch.bmm(x, w[stacks], out=out[stacks])
        return out.add_(b)
    w, b = fuse_copies(w, n_copies), fuse_copies(b, n_copies)
    y = first.forward(x, w, b) if first is not None else stacked_linear(x, w, b)  # (G, R, K*H)
    return split_copies(y, n_copies)


def per_copy_products(x: torch.Tensor, w: torch.Tensor) -> bool:
    """Whether :func:`copies_linear` (and :func:`flockrl.backprop.backward`'s first layer) run
    one ``out=`` product per copy: float32 on the CPU (torch's default BLAS or oneDNN's
    float32 kernels, :func:`onednn_fp32_matmuls`), a layer wider than :data:`NARROW_MAX`,
    outside autocast and bf16 matmuls, nothing for autograd to record."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and w.dtype == torch.float32
            and w.shape[-1] > NARROW_MAX and not torch.is_autocast_enabled("cpu")
            and not (_bf16_matmuls_on() and onednn_switch_rounds())  # bf16 products
            and not (torch.is_grad_enabled() and (x.requires_grad or w.requires_grad)))


def fuse_copies(t: torch.Tensor, k: int) -> torch.Tensor:
    """``(k * G, M, H)`` copy-major stacks -> ``(G, M, k * H)``, stack ``c * G + g``'s
    columns at ``[c * H, (c + 1) * H)`` of stack ``g``: a fused layer's weights or bias, or a
    gradient at its output (:func:`mlp_forward_shared_input`, :mod:`flockrl.backprop`)."""
    s, m, h = t.shape
    g = s // k
    return t.view(k, g, m, h).permute(1, 2, 0, 3).reshape(g, m, k * h)


def split_copies(t: torch.Tensor, k: int) -> torch.Tensor:
    """The inverse of :func:`fuse_copies`: ``(G, M, k * H)`` -> ``(k * G, M, H)``."""
    g, m, kh = t.shape
    h = kh // k
    return t.view(g, m, k, h).permute(2, 0, 1, 3).reshape(k * g, m, h)


class StackedMLP(nn.Module):
    """``n_stacks`` independent MLPs ``in -> hidden -> ... -> out`` evaluated together.

    ``n_layers`` counts *linear* layers (``n_layers - 1`` hidden layers of width
    ``hidden``, ReLU after each, then the output layer). The paper's "three layers
    of 64 neurons" is read the way its reference code (openai/maddpg ``mlp_model``:
    two ``num_units`` fully-connected ReLU layers plus an output layer) builds it,
    i.e. the default ``n_layers=3`` gives ``in -> 64 -> 64 -> out``.

    Args:
        n_stacks: number of independent networks ``S``.
        in_dim, out_dim: per-network input and output sizes.
        hidden: hidden width.
        n_layers: number of linear layers (>= 1).
        out_act: ``"tanh"`` (actors, actions in [-1, 1]) or ``None`` (critics).
    """

    def __init__(
        self,
        n_stacks: int,
        in_dim: int,
        out_dim: int,
        hidden: int = 64,
        n_layers: int = 3,
        out_act: OutAct = None,
    ) -> None:
        super().__init__()
        if n_layers < 1:
            raise ValueError(f"n_layers must be >= 1, got {n_layers}")
        if out_act not in ("tanh", None):
            raise ValueError(f"out_act must be 'tanh' or None, got {out_act!r}")
        dims = [in_dim] + [hidden] * (n_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(
            StackedLinear(n_stacks, d_in, d_out) for d_in, d_out in pairwise(dims)
        )
        self.n_stacks, self.in_dim, self.out_dim, self.out_act = n_stacks, in_dim, out_dim, out_act

    def layer_params(
        self, stacks: slice | None = None, detach: bool = False
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``(weight, bias)`` per layer, optionally restricted to ``stacks`` and/or detached.

        Detached views let a caller back-propagate *through* the network to its
        input without computing (or accumulating) gradients for its weights.
        """
        out: list[tuple[torch.Tensor, torch.Tensor]] = []
        for layer in cast("Iterable[StackedLinear]", self.layers):  # built only of StackedLinear
            w: torch.Tensor = layer.weight
            b: torch.Tensor = layer.bias
            if stacks is not None:
                w, b = w[stacks], b[stacks]
            if detach:
                w, b = w.detach(), b.detach()
            out.append((w, b))
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(n_stacks, B, in_dim)`` -> ``(n_stacks, B, out_dim)``."""
        return mlp_forward(x, self.layer_params(), self.out_act)

    def extra_repr(self) -> str:
        return f"out_act={self.out_act}"


@torch.no_grad()
def clip_grad_norm_per_stack_(
    params: Iterable[torch.Tensor], max_norm: float, eps: float = 1e-6
) -> torch.Tensor:
    """Clip gradients per stack, as if each stack slice were a separate network.

    For every stack ``s`` the global L2 norm of ``grad[s]`` over *all* ``params``
    is computed, and stack ``s``'s gradients are scaled by
    ``min(1, max_norm / (norm_s + eps))`` -- the exact rule of
    :func:`torch.nn.utils.clip_grad_norm_`, applied to each stack independently.
    Vectorised over stacks (the only loop is over the few parameter tensors).

    Args:
        params: tensors whose first dimension is the stack axis ``S`` (all equal);
            ones without ``.grad`` are skipped.
        max_norm: largest allowed per-stack norm (> 0).
        eps: added to the norm like torch does.

    Returns:
        ``(S,)`` per-stack gradient norms *before* clipping (empty if no grads).
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(0)
    n_stacks = grads[0].shape[0]
    if any(g.shape[0] != n_stacks for g in grads):
        raise ValueError(
            "all params must share the leading stack dimension, got "
            f"{sorted({g.shape[0] for g in grads})}"
        )
    sq = torch.stack([g.reshape(n_stacks, -1).pow(2).sum(1) for g in grads]).sum(0)
    norms = sq.sqrt()
    coef = (max_norm / (norms + eps)).clamp_(max=1.0)
    for g in grads:
        g.mul_(coef.view(n_stacks, *([1] * (g.dim() - 1))))
    return norms
