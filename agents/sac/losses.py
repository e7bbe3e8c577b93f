"""SAC's losses as pure functions of tensors (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
Applications", the version with twin Q functions and a learned temperature). Per-task quantities
(the temperature) arrive already gathered per sample, so these functions know nothing about tasks."""

from __future__ import annotations

import math

import torch

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


def squashed_gaussian(
    mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor, log_det: str = "exact"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised tanh-Gaussian sample and its log-density.

    ``u = mean + exp(log_std) * noise``, ``a = tanh(u)``, and
    ``log pi(a|s) = sum_i [log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2)]`` (SAC appendix C, eq. 21),
    with ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`` for numerical stability (``log_det``
    ``"exact"``), or ``log(relu(1 - a^2) + 1e-6)`` (``"floored"``, the released code's; see
    :attr:`~agents.sac.config.SACConfig.squash_log_det`).
    Returns ``(a, log_prob)`` with ``log_prob`` of shape ``mean.shape[:-1]``.
    """
    u = mean + log_std.exp() * noise
    action = torch.tanh(u)
    log_normal = -0.5 * noise.pow(2) - log_std - 0.5 * _LOG_2PI
    if log_det == "floored":
        log_jacobian = torch.log(torch.relu(1.0 - action.pow(2)) + 1e-6)
    else:
        log_jacobian = 2.0 * (_LOG_2 - u - torch.nn.functional.softplus(-2.0 * u))
    return action, (log_normal - log_jacobian).sum(-1)


def soft_q_target(
    reward: torch.Tensor,
    done: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor,
    alpha: torch.Tensor,
    discount: float,
    reward_scale: float = 1.0,
) -> torch.Tensor:
    """Soft Bellman backup with clipped double Q:
    ``y = c r + gamma (1 - d) (min_i Qbar_i(s', a') - alpha log pi(a'|s'))``, ``a' ~ pi(.|s')``.

    ``next_q`` is ``(n_critics, B)`` from the target critics; ``alpha`` is per sample ``(B,)`` (the
    temperature of each sample's task). The result carries no gradient.
    """
    soft_v = next_q.min(dim=0).values - alpha * next_log_prob
    return (reward_scale * reward + discount * (1.0 - done) * soft_v).detach()


def critic_loss(q: torch.Tensor, target: torch.Tensor, per_sample: bool = False) -> torch.Tensor:
    """``J_Q = sum_i E[1/2 (Q_i(s, a) - y)^2]`` over the twin critics (the paper's eq. for J_Q, once per
    critic). ``q`` is ``(n_critics, B)``, ``target`` is ``(B,)``. ``per_sample`` returns the ``(B,)``
    terms inside the expectation (for a gradient rule that weighs tasks), whose mean is ``J_Q``."""
    losses = 0.5 * (q - target.unsqueeze(0)).pow(2).sum(dim=0)
    return losses if per_sample else losses.mean()


def actor_loss(
    log_prob: torch.Tensor, min_q_pi: torch.Tensor, alpha: torch.Tensor, per_sample: bool = False
) -> torch.Tensor:
    """``J_pi = E[alpha log pi(a~|s) - min_i Q_i(s, a~)]`` with ``a~`` the reparameterised sample
    (SAC eq. 7 with clipped double Q). ``min_q_pi`` is ``min_i Q_i(s, a~)``, ``(B,)`` (the critics'
    :meth:`~agents.sac.networks.TwinCritic.min_q`); ``alpha`` per sample, not trained here.
    ``per_sample`` returns the ``(B,)`` terms inside the expectation."""
    losses = alpha.detach() * log_prob - min_q_pi
    return losses if per_sample else losses.mean()


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """``J(alpha) = E[-alpha (log pi(a|s) + Hbar)]`` (SAC eq. 18) with ``alpha = exp(log_alpha)`` per
    sample (its task's temperature, so a task's temperature moves only through that task's samples) and
    the target entropy ``Hbar`` (-|A| by default)."""
    return (-log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()
