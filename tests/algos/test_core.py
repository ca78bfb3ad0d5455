"""Update maths of flockrl.algos.core against hand computation on tiny tensors."""

import torch

from flockrl.algos.core import (
    polyak_update,
    smoothed_actions,
    td_target,
    weighted_mse,
    weighted_mse_grad,
)


def test_td_target_twin_min_and_terminal_mask():
    rewards = torch.tensor([[1.0, 2.0], [-1.0, 0.5]])  # (N=2, B=2)
    terminated = torch.tensor([[0.0, 1.0], [0.0, 0.0]])
    next_q = torch.tensor(
        [
            [[10.0, 7.0], [3.0, -2.0]],  # critic 1
            [[4.0, 9.0], [5.0, -6.0]],
        ]  # critic 2
    )  # (K=2, N=2, B=2)
    y = td_target(rewards, terminated, next_q, gamma=0.5)
    expected = torch.tensor([[1.0 + 0.5 * 4.0, 2.0], [-1.0 + 0.5 * 3.0, 0.5 + 0.5 * -6.0]])
    torch.testing.assert_close(y, expected)
    # One critic: plain DDPG target.
    y1 = td_target(rewards, terminated, next_q[:1], gamma=0.5)
    torch.testing.assert_close(y1, torch.tensor([[6.0, 2.0], [0.5, -0.5]]))


def test_smoothed_actions_clips_noise_then_action():
    a = torch.tensor([[0.0, 0.9, -0.95, 0.3]])
    gen = torch.Generator().manual_seed(0)
    out = smoothed_actions(a, noise_std=2.0, noise_clip=0.5, generator=gen)
    eps = torch.randn(a.shape, generator=torch.Generator().manual_seed(0)) * 2.0
    expected = (a + eps.clamp(-0.5, 0.5)).clamp(-1.0, 1.0)
    torch.testing.assert_close(out, expected)
    assert ((out - a).abs() <= 0.5 + 1e-6).all()
    assert out.abs().max() <= 1.0
    assert eps.abs().max() > 0.5  # the noise clip was really exercised


def test_smoothed_actions_bounds_and_zero_noise():
    a = torch.tensor([0.2, -0.4])
    assert smoothed_actions(a, 0.0, 0.5) is a  # sigma = 0: unchanged
    out = smoothed_actions(torch.zeros(1000), 10.0, 5.0, low=-0.3, high=0.1)
    assert out.min() == -0.3 and out.max() == 0.1


def test_polyak_update():
    p = [torch.tensor([1.0, 2.0]), torch.tensor([[4.0]])]
    t = [torch.tensor([0.0, 0.0]), torch.tensor([[8.0]])]
    polyak_update(p, t, tau=0.25)
    torch.testing.assert_close(t[0], torch.tensor([0.25, 0.5]))
    torch.testing.assert_close(t[1], torch.tensor([[7.0]]))
    torch.testing.assert_close(p[0], torch.tensor([1.0, 2.0]))  # online untouched
    polyak_update(p, t, tau=1.0)
    torch.testing.assert_close(t[1], torch.tensor([[4.0]]))


def test_weighted_mse_per_agent():
    q = torch.tensor([[1.0, 3.0], [0.0, 0.0]])  # (N=2, B=2)
    y = torch.tensor([[0.0, 1.0], [2.0, -1.0]])
    w = torch.tensor([[1.0, 0.5], [0.25, 1.0]])
    torch.testing.assert_close(weighted_mse(q, y, w), torch.tensor([(1 + 2) / 2, (1 + 1) / 2]))
    # Leading critic axis broadcasts over the targets.
    out = weighted_mse(torch.stack([q, y]), y, w)
    torch.testing.assert_close(out, torch.tensor([[1.5, 1.0], [0.0, 0.0]]))


def test_weighted_mse_grad_is_the_gradient_of_the_summed_loss():
    torch.manual_seed(0)
    q = torch.randn(2, 3, 5, requires_grad=True)  # (K, N, B)
    y, w = torch.randn(3, 5), torch.rand(3, 5)
    weighted_mse(q, y, w).sum().backward()
    torch.testing.assert_close(weighted_mse_grad(q.detach(), y, w), q.grad)
