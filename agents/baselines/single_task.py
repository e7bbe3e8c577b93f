"""One SAC agent per task (the CARE paper's upper bound): ``n_tasks`` independent SAC agents trained in
lockstep by the one trainer, with one command for a whole suite and evaluable as one policy over it.

Every network is a per-task ensemble: actor and twin critics hold one member per task, batched into one
matmul per layer over the members, and a sample goes through its own task's member only. No parameter
is shared between tasks; the temperature is per task already. The gradient rule sums the per-task mean
losses (:class:`SumOfTaskMeans`), so each task's parameters get exactly the gradient a single-task SAC
would get from a batch of its own ``batch_per_task`` samples; with element-wise Adam that is ``n_tasks``
independent agents (the temperature loss is a batch mean, which scales each task's temperature gradient
by 1 / ``n_tasks``: Adam's step is invariant to that scale apart from its epsilon). Each agent sees only
its task's transitions and takes one update per env step of its task, as the others do.

CARE paper rows ("One SAC agent per task (upper bound)"): MT10 0.90 +- 0.032 (2M steps, table 1);
MT50 0.74 +- 0.041 (2M steps, table 3); no 100K or 500K row. Hyperparameters: the common table (three
fully connected layers of 400 units, batch 128 per task, ...); the networks read the state only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from agents.common.nets import EnsembleMLP
from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.networks import StateTaskInput, bound_log_std
from agents.sac.parts import GradientRule, Loss, Method, Parts


@dataclass(frozen=True)
class SingleTaskSACConfig(SACConfig):
    """One independent SAC agent per task (CARE paper, "One SAC agent per task", the upper bound)."""

    name: str = "sac-single"
    task_input: str = "none"
    """Each agent reads the state only (it is its task's own agent)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.task_input != "none" or self.multi_head:
            raise ValueError("each sac-single agent serves one task: task_input='none', multi_head=False")


def task_slots(task: torch.Tensor, n_tasks: int) -> tuple[torch.Tensor, int]:
    """Each sample's row in a ``(n_tasks, m)`` grid that holds every task's samples in order (``m``: the
    largest number of samples of one task); returns ``(task * m + rank within its task, m)``."""
    counts = torch.bincount(task, minlength=n_tasks)
    m = int(counts.max())
    order = torch.argsort(task, stable=True)
    rank = torch.empty_like(task)
    rank[order] = torch.arange(len(task), device=task.device) - (counts.cumsum(0) - counts)[task[order]]
    return task * m + rank, m


class PerTaskMLP(nn.Module):
    """``n_members`` MLPs per task (``n_tasks * n_members`` in all, no parameter shared); a sample is run
    through its own task's members only: ``(B, in), (B,) -> (n_members, B, out)``. The samples are put
    into a per-task grid (zero padded to the largest task's count), so each layer is one batched matmul
    over all members."""

    def __init__(
        self, n_tasks: int, n_members: int, in_dim: int, hidden: int, out_dim: int, layers: int
    ) -> None:
        super().__init__()
        self.n_tasks, self.n_members = n_tasks, n_members
        self.net = EnsembleMLP(n_members * n_tasks, in_dim, hidden, out_dim, layers)
        """Member ``c * n_tasks + t`` is member ``c`` of task ``t``."""

    def forward(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        slot, m = task_slots(task, self.n_tasks)
        grid = x.new_zeros(self.n_tasks * m, x.shape[-1]).index_copy(0, slot, x)
        grid = grid.view(1, self.n_tasks, m, -1).expand(self.n_members, -1, -1, -1)
        y = self.net(grid.reshape(self.n_members * self.n_tasks, m, -1))
        return y.view(self.n_members, self.n_tasks * m, -1)[:, slot]


class PerTaskActor(nn.Module):
    """The tanh-Gaussian actor, one independent network per task."""

    def __init__(self, in_dim: int, spec: ObsSpec, cfg: SACConfig) -> None:
        super().__init__()
        self.net = PerTaskMLP(spec.n_tasks, 1, in_dim, cfg.hidden_dim, 2 * spec.action_dim, cfg.hidden_layers)
        self.cfg = cfg

    def forward(self, z: torch.Tensor, task_id: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(z, task_id)[0].float().chunk(2, dim=-1)
        return mean, bound_log_std(log_std, self.cfg)


class PerTaskTwinCritic(nn.Module):
    """The twin Q functions, one independent pair per task: ``(B, F), (B, A), (B,) -> (2, B)``."""

    def __init__(self, in_dim: int, spec: ObsSpec, cfg: SACConfig, n_critics: int = 2) -> None:
        super().__init__()
        a = spec.action_dim
        self.net = PerTaskMLP(spec.n_tasks, n_critics, in_dim + a, cfg.hidden_dim, 1, cfg.hidden_layers)

    def forward(self, z: torch.Tensor, action: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        x = torch.cat([z, action.to(z.dtype)], dim=-1)
        return self.net(x, task_id).squeeze(-1).float()


class SumOfTaskMeans(GradientRule):
    """The gradient of ``sum_t mean_{s in t} loss_s``: each task's mean loss at full weight, as a
    single-task agent trained on that task's samples alone would see it."""

    def __init__(self, n_tasks: int) -> None:
        self.n_tasks = n_tasks

    def backward(self, loss: Loss) -> tuple[torch.Tensor, dict[str, Any]]:
        losses, out = loss.fn(loss.inputs)
        self.objective(losses, loss.task).backward()
        return losses, out

    def objective(self, losses: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        weight = 1.0 / torch.bincount(task, minlength=self.n_tasks)[task]
        return (losses * weight).sum()


def build(spec: ObsSpec, cfg: SingleTaskSACConfig) -> Parts:
    encoder = StateTaskInput(spec, one_hot=False)
    return Parts(
        encoder=encoder,
        actor=PerTaskActor(encoder.out_dim, spec, cfg),
        critic=PerTaskTwinCritic(encoder.out_dim, spec, cfg),
        gradient=SumOfTaskMeans(spec.n_tasks),
    )


METHOD = Method(
    name="sac-single",
    config=SingleTaskSACConfig,
    build=build,
    summary="one independent SAC agent per task (the CARE paper's upper bound), trained in lockstep",
)
