"""Multi-task SAC + task encoder: ``z = state :: MLP(Embedding(task_id))``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from agents.common.nets import mlp
from agents.common.spaces import ObsSpec
from agents.sac.agent import SACAgent
from agents.sac.config import SACConfig


@dataclass(frozen=True)
class TaskEncoderSACConfig(SACConfig):
    """Multi-task SAC with a learned task-id encoder (paper, appendix table 3)."""

    name: str = "sac-te"
    task_input: str = "none"
    """The task reaches the networks through the learned encoder only."""
    task_embedding_dim: int = 50
    """Size of the learned task-id embedding (paper: 50)."""
    task_encoder_hidden: int = 50
    """Hidden units of the two-layer task encoder (paper: 50)."""
    task_encoder_dim: int = 50
    """Output size of the task encoder (paper: 50)."""


class TaskIdEncoder(nn.Module):
    def __init__(self, spec: ObsSpec, cfg: TaskEncoderSACConfig) -> None:
        super().__init__()
        self.embedding = nn.Embedding(spec.n_tasks, cfg.task_embedding_dim)
        self.mlp = mlp(cfg.task_embedding_dim, cfg.task_encoder_hidden, cfg.task_encoder_dim, 1)
        self.out_dim = spec.state_dim + cfg.task_encoder_dim

    def forward(self, obs: dict[str, torch.Tensor], *_: bool) -> torch.Tensor:
        state = obs["observation"]
        return torch.cat([state, self.mlp(self.embedding(obs["task_id"])).to(state.dtype)], dim=-1)


class TaskEncoderSACAgent(SACAgent):
    """Multi-task SAC whose task input is a learned encoding of the task id."""

    def _make_encoder(self) -> nn.Module:
        return TaskIdEncoder(self.spec, self.config)  # type: ignore[arg-type]
