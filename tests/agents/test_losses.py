"""The SAC losses against values worked out by hand."""

from __future__ import annotations

import math

import pytest
import torch

from agents.sac.losses import actor_loss, critic_loss, soft_q_target, squashed_gaussian, temperature_loss


def test_soft_q_target_hand_values() -> None:
    reward = torch.tensor([1.0, -2.0])
    done = torch.tensor([0.0, 1.0])
    next_q = torch.tensor([[3.0, 5.0], [4.0, 1.0]])  # twin targets: min is [3, 1]
    next_log_prob = torch.tensor([-1.0, 2.0])
    alpha = torch.tensor([0.5, 0.1])
    y = soft_q_target(reward, done, next_q, next_log_prob, alpha, discount=0.9, reward_scale=2.0)
    # row 0: 2*1 + 0.9 * (3 - 0.5 * -1) = 2 + 3.15; row 1: terminal, 2 * -2
    assert y.tolist() == pytest.approx([5.15, -4.0])
    assert not y.requires_grad


def test_critic_loss_hand_values() -> None:
    q = torch.tensor([[1.0, 2.0], [0.0, 4.0]], requires_grad=True)
    target = torch.tensor([2.0, 2.0])
    # critic 0: 0.5 * mean(1, 0) = 0.25; critic 1: 0.5 * mean(4, 4) = 2
    loss = critic_loss(q, target)
    assert loss.item() == pytest.approx(2.25)
    loss.backward()
    # d/dq = (q - y) / B
    assert q.grad.tolist() == [[-0.5, 0.0], [-1.0, 1.0]]


def test_actor_loss_hand_values() -> None:
    log_prob = torch.tensor([-1.0, 0.5])
    q_pi = torch.tensor([[2.0, -1.0], [3.0, -3.0]])  # min: [2, -3]
    alpha = torch.tensor([0.2, 2.0])
    # mean(0.2 * -1 - 2, 2 * 0.5 + 3) = mean(-2.2, 4) = 0.9
    assert actor_loss(log_prob, q_pi.min(dim=0).values, alpha).item() == pytest.approx(0.9)


def test_temperature_loss_hand_values_and_gradient() -> None:
    log_alpha = torch.log(torch.tensor([0.5, 2.0])).requires_grad_()
    log_prob = torch.tensor([1.0, -3.0])
    # target entropy -2: mean(-0.5 * (1 - 2), -2 * (-3 - 2)) = mean(0.5, 10) = 5.25
    loss = temperature_loss(log_alpha, log_prob, target_entropy=-2.0)
    assert loss.item() == pytest.approx(5.25)
    loss.backward()
    # d/dlog_alpha_i = -alpha_i (log_prob_i + H) / B: entropy too low -> alpha up (negative gradient)
    assert log_alpha.grad.tolist() == pytest.approx([0.25, 5.0])


def test_squashed_gaussian_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(64, 3, generator=g)
    log_std = torch.randn(64, 3, generator=g) * 0.5
    noise = torch.randn(64, 3, generator=g)
    action, log_prob = squashed_gaussian(mean, log_std, noise)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()]
    )
    expected_action = torch.tanh(mean + log_std.exp() * noise)
    torch.testing.assert_close(action, expected_action)
    torch.testing.assert_close(log_prob, dist.log_prob(expected_action).sum(-1), atol=2e-3, rtol=1e-4)


def test_squashed_gaussian_one_dim_by_hand() -> None:
    # mean 0, std 1, noise 0: u = 0, a = 0, log pi = log N(0; 0, 1) - log(1 - 0) = -0.5 log(2 pi)
    a, lp = squashed_gaussian(torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1, 1))
    assert a.item() == 0.0
    assert lp.item() == pytest.approx(-0.5 * math.log(2 * math.pi))
