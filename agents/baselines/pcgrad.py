"""PCGrad: multi-task SAC trained by gradient surgery (Yu, Kumar, Gupta, Levine, Hausman & Finn, "Gradient
Surgery for Multi-Task Learning", NeurIPS 2020, Algorithm 1).

For each loss (the critics' ``J_Q`` and the actor's ``J_pi``) and every update, the batch is split into
its task groups; each task's loss is the mean over its own samples and its gradient ``g_i`` with
respect to the network's parameters is computed for all tasks at once (``torch.func.vmap`` of
``torch.func.grad`` over the task groups, no Python loop over tasks). Then, for every task ``i`` in
parallel, the other tasks ``j`` are visited in a random order (fresh per update and per task, drawn from
the rule's own seeded generator, saved in checkpoints) and ``g_i`` is projected onto the normal plane
of every ``g_j`` it conflicts with: ``g_i <- g_i - min(g_i . g_j, 0) / |g_j|^2 g_j`` against the original
``g_j``. The projected gradients are averaged over the tasks (the paper sums them; the average is the
sum / T, the batch-mean gradient when nothing conflicts, and Adam's step does not depend on that
constant factor apart from its epsilon; the authors' released code of the CARE paper averages too).

CARE paper rows ("PCGrad"): MT10 0.72 +- 0.022 (2M steps, table 1), 0.20 +- 0.032 (100K, table 2),
0.53 +- 0.030 (500K, table 12); MT50 0.50 +- 0.017 (2M, table 3), 0.21 +- 0.0068 (100K, table 4),
0.47 +- 0.016 (500K, table 13); MT10 held out 0.05 +- 0.076 (table 7). Hyperparameters: appendix
table "PCGrad": actor and critic of five fully connected layers of 400 units, a temperature per task;
the rest as multi-task SAC. The networks read the state and a one-hot task id (Yu et al.'s multi-task
SAC); the authors' released code (facebookresearch/mtrl, ``pcgrad_state_sac``) feeds the state only:
``--set task_input=none``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.networks import StateTaskInput, with_heads
from agents.sac.parts import GradientRule, Loss, Method, Parts, accumulate_grad, task_gradients, task_groups


@dataclass(frozen=True)
class PCGradConfig(SACConfig):
    """Multi-task SAC with PCGrad's gradient surgery (CARE paper, appendix table "PCGrad")."""

    name: str = "pcgrad"
    hidden_layers: int = 5
    """Hidden layers of actor and critics (paper: five fully connected layers of 400 units)."""


def projection_weights(gram: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """PCGrad's projection (Yu et al. 2020, Algorithm 1) in the span of the task gradients: ``(T, T)``
    coefficients ``C`` with ``g_i^PC = sum_k C[i, k] g_k``, from the Gram matrix ``gram[i, j] = g_i . g_j``.

    ``order[i]`` lists the other tasks in the order task ``i`` visits them (``(T, T - 1)``). Each step
    treats every task at once: ``g_i <- g_i - min(g_i . u_j, 0) u_j`` with ``u_j = g_j / |g_j|`` the
    *original* gradient of the task visited; a zero ``g_j`` projects nothing. Every projected gradient
    stays a combination of the original ones, so the steps need only ``gram``, never the gradients.
    Leading axes of ``gram`` and ``order`` (seeds) are independent projections, all in the same calls.
    """
    n = gram.shape[-1]
    norms = gram.diagonal(dim1=-2, dim2=-1).clamp_min(torch.finfo(gram.dtype).tiny).sqrt()
    coef = torch.eye(n, dtype=gram.dtype, device=gram.device).expand(gram.shape).contiguous()
    for step in range(order.shape[-1]):  # T - 1 rounds of one projection per task; not a loop over tasks
        j = order[..., step : step + 1]  # (..., T, 1): the task that each task visits now
        # [i, a] = g_a . g_j(i): the Gram column of the task each task visits
        visited = gram.gather(-1, j.transpose(-1, -2).expand(gram.shape)).transpose(-1, -2)
        norm_j = norms.gather(-1, j.squeeze(-1)).unsqueeze(-1)
        dot = (coef * visited).sum(dim=-1, keepdim=True) / norm_j  # g_i^PC . u_j
        coef.scatter_add_(-1, j, -(dot.clamp(max=0.0) / norm_j))
    return coef


def project_conflicting(grads: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """PCGrad's projected gradients ``(T, P)`` of the per-task gradients ``grads`` ``(T, P)``, visiting
    the other tasks in ``order`` (see :func:`projection_weights`)."""
    return projection_weights(grads @ grads.T, order) @ grads


class _Bound(nn.Module):
    """``loss.fn`` as the forward of a module holding ``loss.module``, for ``torch.func.functional_call``
    (which swaps that module's parameters while ``fn`` runs)."""

    def __init__(self, loss: Loss) -> None:
        super().__init__()
        self.module = loss.module
        self.fn = loss.fn

    def forward(self, inputs: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.fn(inputs)


class PCGrad(GradientRule):
    """The gradient rule of PCGrad: per-task gradients by ``vmap`` over the batch's task groups, projected
    (:func:`projection_weights`, on their Gram matrix) in a random order per update, then averaged over
    the tasks.

    The batch must be task-major with the same number of samples from every task present (the replay
    buffer's stratified sample). Inputs that require grad (a jointly trained shared encoder's output)
    get the plain mean gradient: the projection acts on the loss's own network."""

    transforms_loss = True

    def __init__(self) -> None:
        self.generator = torch.Generator()

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "generator" in state:
            self.generator.set_state(state["generator"].cpu())

    def orders(self, n_tasks: int) -> torch.Tensor:
        """``(n_tasks, n_tasks - 1)``: for each task a random permutation of the others (one draw)."""
        keys = torch.rand(n_tasks, n_tasks, generator=self.generator)
        keys.fill_diagonal_(2.0)  # each task sorts itself last, then is dropped
        return keys.argsort(dim=1)[:, : n_tasks - 1]

    def task_weights(self, gram: torch.Tensor) -> torch.Tensor:
        """``(n,)`` weights ``w`` with ``sum_i g_i^PC / n = sum_k w[k] g_k``: the mean of the projected
        gradients as one combination of the ``n`` task gradients whose Gram matrix is ``gram``, in a
        fresh random order (one draw from this rule's generator)."""
        return self.seeds_task_weights([self], gram.unsqueeze(0))[0]

    @staticmethod
    def seeds_task_weights(rules: Sequence[GradientRule], gram: torch.Tensor) -> torch.Tensor:
        """Every seed's :meth:`task_weights` in one projection: each rule draws its order, one copy takes
        them to the Gram matrices' device."""
        n = gram.shape[-1]
        orders = torch.stack([rule.orders(n) for rule in rules])  # type: ignore[attr-defined]
        return projection_weights(gram, orders.to(gram.device)).mean(dim=-2)

    def backward(self, loss: Loss) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        n = task_groups(loss.task)
        params = {k: p.detach() for k, p in loss.module.named_parameters() if p.requires_grad}
        inputs = dict(loss.inputs)
        wanted = {k: inputs.pop(k).detach() for k in list(inputs) if _requires_grad(inputs[k])}
        bound = _Bound(loss)

        def fn(p: dict[str, torch.Tensor], x: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
            return torch.func.functional_call(bound, {f"module.{k}": v for k, v in p.items()}, (x,))

        g_params, g_wanted, losses, out = task_gradients(fn, params, wanted, inputs, n)
        grads = [g.reshape(n, -1).float() for g in g_params.values()]
        weights = self.task_weights(sum(g @ g.T for g in grads))
        trained = (p for p in loss.module.parameters() if p.requires_grad)
        for p, g in zip(trained, grads):
            accumulate_grad(p, (weights @ g).view_as(p).to(p.dtype))
        for k, g in g_wanted.items():  # d mean / d x_s = (1 / n) d mean_t / d x_s
            accumulate_grad(loss.inputs[k], (g / n).reshape(loss.inputs[k].shape))
        return losses, out


def _requires_grad(x: Any) -> bool:
    return isinstance(x, torch.Tensor) and x.requires_grad


def build(spec: ObsSpec, cfg: PCGradConfig) -> Parts:
    return with_heads(StateTaskInput(spec, one_hot=cfg.task_input == "one_hot"), spec, cfg, gradient=PCGrad())


METHOD = Method(
    name="pcgrad",
    config=PCGradConfig,
    build=build,
    summary="PCGrad (Yu et al. 2020): multi-task SAC whose per-task gradients are projected off each "
    "other's conflicting directions",
)
