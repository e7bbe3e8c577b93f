"""SAC's networks: the tanh-Gaussian actor and the twin critics (shared heads: one network serves every
task; or one output head per task, chosen by the task id), and multi-task SAC's encoder (the state with a
one-hot task id)."""

from __future__ import annotations

import torch
from torch import nn

from agents.common.nets import EnsembleMLP, min_over_members, mlp, select_head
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
    initialization: standard Gaussian"). ``n_heads=1``: one network for every task (``task_id`` is not
    read); ``n_heads=n_tasks``: the output layer holds one head per task and each sample is read from its
    task's head (multi-headed SAC), so a head's weights get gradient only from its own task's samples."""

    def __init__(self, in_dim: int, action_dim: int, cfg: SACConfig, n_heads: int = 1) -> None:
        super().__init__()
        self.trunk = mlp(in_dim, cfg.hidden_dim, n_heads * 2 * action_dim, cfg.hidden_layers)
        self.n_heads = n_heads
        self.cfg = cfg

    def forward(
        self, z: torch.Tensor, task_id: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out = select_head(self.trunk(z).float(), task_id, self.n_heads)
        mean, log_std = out.chunk(2, dim=-1)
        return mean, bound_log_std(log_std, self.cfg)


class TwinCritic(nn.Module):
    """Two Q functions as one ensemble: each layer is a single batched matmul over both critics.
    ``n_heads=1``: one network for every task (``task_id`` is not read); ``n_heads=n_tasks``: each critic's
    output layer holds one Q head per task, chosen by the sample's task id."""

    def __init__(
        self, in_dim: int, action_dim: int, cfg: SACConfig, n_critics: int = 2, n_heads: int = 1
    ) -> None:
        super().__init__()
        self.q = EnsembleMLP(n_critics, in_dim + action_dim, cfg.hidden_dim, n_heads, cfg.hidden_layers)
        self.n_heads = n_heads

    def forward(
        self, z: torch.Tensor, action: torch.Tensor, task_id: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(B, F), (B, A) -> (n_critics, B)`` in float32."""
        return select_head(self.q((z, action.to(z.dtype))), task_id, self.n_heads).squeeze(-1).float()

    def min_q(self, z: torch.Tensor, action: torch.Tensor, task_id: torch.Tensor | None) -> torch.Tensor:
        """``min_i Q_i(z, action)``, ``(B,)`` in float32, the values of ``self(...).min(dim=0)`` with each
        row's gradient computed through its minimising critic alone (one input-gradient GEMM per layer
        where autograd does two; :func:`min_over_members`). Frozen critics only; for CPU updates."""
        return min_over_members(self.q, (z, action.to(z.dtype)), task_id, self.n_heads)


def with_heads(encoder: Encoder, spec: ObsSpec, cfg: SACConfig, **parts: object) -> Parts:
    """The parts of a method that differs from multi-task SAC only in its encoder: the paper's actor and
    twin critics on the encoder's output, shared by every task or, with ``cfg.multi_head``, with one
    output head per task (``parts``: further :class:`Parts` fields)."""
    n, d, a = spec.n_tasks if cfg.multi_head else 1, encoder.out_dim, spec.action_dim
    actor, critic = Actor(d, a, cfg, n_heads=n), TwinCritic(d, a, cfg, n_heads=n)
    return Parts(encoder=encoder, actor=actor, critic=critic, **parts)  # type: ignore[arg-type]
