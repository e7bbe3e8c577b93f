"""The context encoder of CARE (also SAC + FiLM's): what turns a task's context into ``z_context``.

The context is the task description's frozen language embedding (the paper's metadata) or, for the
paper's "SAC + ME" ablation (a mixture of encoders without metadata), a learned embedding of the task id.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from agents.common.nets import mlp
from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig

CONTEXT_SOURCES = ("embedding", "task_id")


@dataclass(frozen=True)
class ContextConfig(SACConfig):
    """The context encoder's hyperparameters (CARE paper, appendix table "CARE": "task encoder size: two
    layer feedforward network. Hidden/output dims = 50")."""

    task_input: str = "none"
    """The task reaches the networks through the context only (no one-hot id)."""
    context_source: str = "embedding"
    """What the context encoder reads: ``"embedding"``, the task description's language embedding (the
    paper's metadata), or ``"task_id"``, a learned embedding of the task id (no metadata: the paper's
    "SAC + ME" ablation)."""
    task_embedding_dim: int = 50
    """Size of the learned task-id embedding when ``context_source="task_id"`` (the released code's
    ``nn.Embedding(num_tasks, 50)`` for its SAC + ME)."""
    context_input_relu: bool = False
    """Apply a ReLU to the raw language vector before the context encoder (bcmdp and the paper: no; the
    released code's ``TaskEncoder`` does, which zeroes the vector's negative components)."""
    context_projection: tuple[int, ...] = ()
    """Widths of Linear+ReLU layers applied to the language vector before the context MLP (paper: none;
    the released code projects 768 -> 100 -> 50 this way: ``(100, 50)``)."""
    context_hidden: int = 50
    """Hidden units of the context encoder (paper: two layer feedforward network, hidden 50)."""
    context_layers: int = 1
    """Hidden layers of the context encoder's MLP (paper: two layers = 1 hidden layer; the released code's
    trunk has 2 hidden layers of 50)."""
    context_dim: int = 50
    """Output size of the context encoder, z_context (paper: 50)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.context_source not in CONTEXT_SOURCES:
            raise ValueError(f"context_source must be one of {CONTEXT_SOURCES}, got {self.context_source!r}")
        if self.task_input != "none":
            raise ValueError(f"{self.name} reads the task from its context; task_input must be 'none'")


def context_modules(spec: ObsSpec, cfg: ContextConfig, method: str) -> tuple[nn.Module, nn.Module]:
    """``(context_input, context)``: what the context goes through before the context MLP (a learned
    id embedding, the released code's ReLU and projection; empty in the paper's CARE), and the MLP.
    ``z_context = context(context_input(obs[context_key(cfg)]))``."""
    if cfg.context_source == "task_id":
        prep: list[nn.Module] = [nn.Embedding(spec.n_tasks, cfg.task_embedding_dim)]
        width = cfg.task_embedding_dim
    elif spec.embedding_dim == 0:
        raise ValueError(
            f"{method} needs the 'embedding' context key in the observation (bcmdp's default "
            "context=('task_id', 'embedding') has it)"
        )
    else:
        prep, width = [], spec.embedding_dim
    if cfg.context_input_relu:
        prep.append(nn.ReLU())
    for out in cfg.context_projection:
        prep += [nn.Linear(width, out), nn.ReLU()]
        width = out
    return nn.Sequential(*prep), mlp(width, cfg.context_hidden, cfg.context_dim, cfg.context_layers)


def context_key(cfg: ContextConfig) -> str:
    """The observation key the context encoder reads."""
    return "task_id" if cfg.context_source == "task_id" else "embedding"
