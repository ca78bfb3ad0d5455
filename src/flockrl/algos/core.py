"""Pure update maths shared by MADDPG and MATD3 (no state, no modules).

Shape symbols: ``K`` critics per agent (1 for MADDPG, 2 for MATD3), ``N``
agents, ``B`` batch rows per agent, ``A`` action size.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "bootstrap_target",
    "polyak_update",
    "smoothed_actions",
    "td_target",
    "weighted_mse",
    "weighted_mse_grad",
]


@torch.no_grad()
def polyak_update(
    params: Sequence[torch.Tensor], target_params: Sequence[torch.Tensor], tau: float
) -> None:
    """Soft target update, in place: ``target <- (1 - tau) * target + tau * param``.

    One fused multi-tensor kernel (``torch._foreach_lerp_``) for all tensors.
    ``tau = 1`` copies, ``tau = 0`` leaves the targets unchanged.
    """
    params, target_params = list(params), list(target_params)
    if len(params) != len(target_params):
        raise ValueError(f"{len(params)} params but {len(target_params)} target params")
    torch._foreach_lerp_(target_params, params, tau)


def td_target(
    rewards: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, gamma: float
) -> torch.Tensor:
    """One-step TD target with clipped double-Q: ``y = r + gamma * (1 - d) * min_k Q'_k``.

    Args:
        rewards: ``(N, B)`` each agent's own reward.
        terminated: ``(N, B)`` 1.0 at a true terminal (no bootstrap), 0.0 otherwise
            (a time-limit truncation is 0, so it bootstraps).
        next_q: ``(K, N, B)`` target critics' values at the next state; the min over
            ``K`` is TD3's clipped double-Q (with ``K = 1`` it is plain DDPG).
        gamma: discount factor.

    Returns:
        ``(N, B)`` targets (no gradient flows to ``next_q`` only if the caller built it
        under ``no_grad``; this function does not detach).
    """
    return bootstrap_target(rewards, terminated, next_q.amin(dim=0), gamma)


def bootstrap_target(
    rewards: torch.Tensor, terminated: torch.Tensor, next_value: torch.Tensor, gamma: float
) -> torch.Tensor:
    """One-step TD target from a bootstrapped value: ``y = r + gamma * (1 - d) * V'``.

    Args:
        rewards, terminated: ``(N, B)``, as in :func:`td_target`.
        next_value: ``(N, B)`` the value at the next state (e.g. the min over target critics).
        gamma: discount factor.

    Returns:
        ``(N, B)`` targets.
    """
    return rewards + gamma * (1.0 - terminated) * next_value


def smoothed_actions(
    actions: torch.Tensor,
    noise_std: float,
    noise_clip: float,
    low: float = -1.0,
    high: float = 1.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """TD3 target policy smoothing: ``clip(a + clip(eps, -c, c), low, high)``, ``eps ~ N(0, std)``.

    Args:
        actions: any shape, e.g. ``(N, M, A)`` target-policy actions.
        noise_std: ``sigma``; ``0`` returns ``actions`` itself, unchanged (no RNG draw,
            no clipping -- MADDPG's targets are the raw target-policy outputs).
        noise_clip: ``c``, the noise is clipped to ``[-c, c]``.
        low, high: action bounds.
        generator: RNG for the noise (default: torch's global generator).

    Returns:
        Tensor of the same shape as ``actions``.
    """
    if noise_std == 0.0:
        return actions
    eps = torch.randn(
        actions.shape, generator=generator, device=actions.device, dtype=actions.dtype
    )
    eps.mul_(noise_std).clamp_(-noise_clip, noise_clip)
    return (actions + eps).clamp_(low, high)


def weighted_mse(q: torch.Tensor, y: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Importance-weighted squared TD error per agent: ``mean_b w_b * (q_b - y_b)^2``.

    Args:
        q: ``(..., N, B)`` predictions (e.g. ``(K, N, B)`` for K critics).
        y: ``(N, B)`` targets (broadcast over the leading dims of ``q``).
        weights: ``(N, B)`` importance-sampling weights (ones without prioritization).

    Returns:
        ``(..., N)``, the mean over the batch axis.
    """
    return (weights * (q - y).square()).mean(dim=-1)


def weighted_mse_grad(q: torch.Tensor, y: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The gradient of :func:`weighted_mse`'s sum with respect to ``q``: ``2 w (q - y) / B``.

    Args:
        q, y, weights: as in :func:`weighted_mse`, ``B`` the size of the last axis.

    Returns:
        Tensor shaped like ``q``.
    """
    return (q - y).mul_(weights).mul_(2.0 / q.shape[-1])
