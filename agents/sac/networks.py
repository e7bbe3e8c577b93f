"""SAC's networks: the tanh-Gaussian actor and the twin critics (shared heads: one network serves every
task), and multi-task SAC's encoder (the state with a one-hot task id)."""

from __future__ import annotations

import torch
from torch import nn

from agents.common.nets import EnsembleMLP, mlp
from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.parts import Encoder, Parts


class StateTaskInput(Encoder):
    """``state :: one_hot(task_id)`` (multi-task SAC), or the state alone. No parameters."""

    def __init__(self, spec: ObsSpec, one_hot: bool) -> None:
        super().__init__()
        self.n_tasks = spec.n_tasks if one_hot else 0
        self.out_dim = spec.state_dim + self.n_tasks

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        state = obs["observation"]
        if not self.n_tasks:
            return state
        one_hot = nn.functional.one_hot(obs["task_id"], self.n_tasks).to(state.dtype)
        return torch.cat([state, one_hot], dim=-1)


def bound_log_std(log_std: torch.Tensor, cfg: SACConfig) -> torch.Tensor:
    """The actor's raw log-std output kept in ``[log_std_min, log_std_max]`` (``cfg.log_std_bounding``)."""
    lo, hi = cfg.log_std_min, cfg.log_std_max
    if cfg.log_std_bounding == "tanh":
        return lo + 0.5 * (hi - lo) * (torch.tanh(log_std) + 1.0)
    return log_std.clamp(lo, hi)


class Actor(nn.Module):
    """Tanh-Gaussian policy head on an MLP trunk; the log-std is bounded (clamped by default, so a fresh
    policy with outputs near 0 is close to a standard Gaussian before the tanh; paper: "policy
    initialization: standard Gaussian"). One network for every task (``task_id`` is not read)."""

    def __init__(self, in_dim: int, action_dim: int, cfg: SACConfig) -> None:
        super().__init__()
        self.trunk = mlp(in_dim, cfg.hidden_dim, 2 * action_dim, cfg.hidden_layers)
        self.cfg = cfg

    def forward(
        self, z: torch.Tensor, task_id: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.trunk(z).float().chunk(2, dim=-1)
        return mean, bound_log_std(log_std, self.cfg)


class TwinCritic(nn.Module):
    """Two Q functions as one ensemble: each layer is a single batched matmul over both critics. One
    network for every task (``task_id`` is not read)."""

    def __init__(self, in_dim: int, action_dim: int, cfg: SACConfig, n_critics: int = 2) -> None:
        super().__init__()
        self.q = EnsembleMLP(n_critics, in_dim + action_dim, cfg.hidden_dim, 1, cfg.hidden_layers)

    def forward(
        self, z: torch.Tensor, action: torch.Tensor, task_id: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(B, F), (B, A) -> (n_critics, B)`` in float32."""
        return self.q((z, action.to(z.dtype))).squeeze(-1).float()


def shared_heads(in_dim: int, spec: ObsSpec, cfg: SACConfig) -> tuple[Actor, TwinCritic]:
    """The paper's actor and twin critics on ``in_dim`` features, shared by every task."""
    return Actor(in_dim, spec.action_dim, cfg), TwinCritic(in_dim, spec.action_dim, cfg)


def with_shared_heads(encoder: Encoder, spec: ObsSpec, cfg: SACConfig, **parts: object) -> Parts:
    """The parts of a method that differs from multi-task SAC only in its encoder: the paper's shared
    actor and twin critics on the encoder's output (``parts``: further :class:`Parts` fields)."""
    actor, critic = shared_heads(encoder.out_dim, spec, cfg)
    return Parts(encoder=encoder, actor=actor, critic=critic, **parts)  # type: ignore[arg-type]
