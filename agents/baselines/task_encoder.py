"""Multi-task SAC + task encoder (the CARE paper's "Multi-task SAC + Task Encoder" row, appendix table
"Multi-task SAC + Task Encoder"): ``z = state :: MLP(Embedding(task_id))``, a learned embedding of the
task id (size 50) through two fully connected layers (hidden and output 50), shared by actor and critic
and trained by both losses. Rows: MT10 0.54 +- 0.047 (2M steps, table 1), 0.14 +- 0.012 (100K,
table 2), 0.42 +- 0.031 (500K, table 12); MT50 0.40 +- 0.024 (2M, table 3), 0.28 +- 0.015 (100K,
table 4), 0.37 +- 0.016 (500K, table 13)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.common.nets import mlp
from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.networks import with_heads
from agents.sac.parts import Encoder, Method, Parts, per_task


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


class TaskIdEncoder(Encoder):
    def __init__(self, spec: ObsSpec, cfg: TaskEncoderSACConfig) -> None:
        super().__init__()
        self.embedding = torch.nn.Embedding(spec.n_tasks, cfg.task_embedding_dim)
        self.mlp = mlp(cfg.task_embedding_dim, cfg.task_encoder_hidden, cfg.task_encoder_dim, 1)
        self.out_dim = spec.state_dim + cfg.task_encoder_dim
        self.n_tasks = spec.n_tasks

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        state = obs["observation"]
        z_task = per_task(lambda ids: self.mlp(self.embedding(ids)), obs, "task_id", self.n_tasks)
        return torch.cat([state, z_task.to(state.dtype)], dim=-1)


def build(spec: ObsSpec, cfg: TaskEncoderSACConfig) -> Parts:
    return with_heads(TaskIdEncoder(spec, cfg), spec, cfg)


METHOD = Method(
    name="sac-te",
    config=TaskEncoderSACConfig,
    build=build,
    summary="multi-task SAC + task encoder (CARE paper, appendix table 3): a learned task-id embedding",
)
