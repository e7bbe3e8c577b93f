"""The parts a method hands to the one SAC core (:class:`agents.sac.agent.SACAgent`).

A *method* (multi-task SAC, CARE, a baseline of the CARE paper) is a config class and a function that
builds its :class:`Parts` from the observation spec and the config:

- an **encoder** ``obs -> z`` that the actor and the critics read (the state and a one-hot task id for
  multi-task SAC, CARE's mixture of encoders, ...), with the rule of which part of each loss's
  gradient may train it (:meth:`Encoder.route`), kept beside the layout of ``z`` it depends on;
- optionally a separate **actor encoder** (then the actor's loss trains only it);
- the **actor** and **critic** networks on top of ``z`` (shared heads, or one head per task);
- the **gradient rule** that turns each loss into parameter gradients (a plain mean over the batch, or
  a per-task rule such as PCGrad's projection); it sees each loss as a function of per-sample inputs
  (:class:`Loss`), so it may evaluate it per task group.

The core runs SAC's update on these parts and knows nothing of which method it runs. Adding a method is
one file that defines its config and ``build`` function and one line in :data:`agents.registry.METHODS`
(docs/agents.md, "Adding a method").
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.utils._pytree import tree_map

from agents.common.spaces import ObsSpec

LOSSES = ("actor", "critic")
"""The losses whose gradients can reach a shared encoder."""


def per_task(
    fn: Callable[[torch.Tensor], torch.Tensor], obs: dict[str, torch.Tensor], key: str, n_tasks: int
) -> torch.Tensor:
    """``fn(obs[key])`` for a row-wise ``fn`` of the task's context (``key``: ``"task_id"`` or
    ``"embedding"``), computed once per task rather than once per row where the batch allows it.

    A replay batch of 1,280 rows holds 10 tasks' contexts: with ``task_id`` as the key the tasks are
    every id ``0 .. n_tasks - 1``; with ``embedding`` they are the rows of the ``embedding_table`` that
    :meth:`agents.common.ReplayBuffer.sample` adds beside the looked-up rows
    (``embedding == embedding_table[task_id]``). ``fn`` then runs on the ``n_tasks`` contexts and each
    row is read out of the result by a one-hot product: exact (one non-zero term per row; unless TF32
    matmuls are switched on, as they are for every other layer then), and its backward is a plain
    matmul, deterministic on every device (an indexed gather's scatter-add is not on a GPU).
    Observations without a table (an env's, whose rows are few) take the direct path."""
    context = obs[key]
    rows = context.shape[0]
    if key == "task_id":
        table = torch.arange(n_tasks, device=context.device)
    else:
        table = obs.get("embedding_table")
        if table is None or table.shape[0] != n_tasks:  # none, or one row of it (a per-task group)
            return fn(context)
    if rows <= n_tasks:
        return fn(context)
    per = fn(table)
    one_hot = nn.functional.one_hot(obs["task_id"], n_tasks).to(per.dtype)
    with torch.autocast(per.device.type, enabled=False):  # in per's own dtype, so that it stays exact
        return one_hot @ per


class Encoder(nn.Module):
    """``obs -> z``: what the actor and the critics see of an observation.

    Subclasses set :attr:`out_dim` and implement :meth:`forward`; an encoder with parameters that is
    shared by actor and critic is trained by the sum of the routed gradients of both losses (one Adam
    step per update). Override :meth:`route` to let a loss train only some columns of ``z``, and
    :meth:`trained_by` to say that a loss trains none of it (the update then skips that loss's gradient
    with respect to ``z``).
    """

    out_dim: int

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def route(self, grad: torch.Tensor, loss: str) -> torch.Tensor | None:
        """The part of ``d loss / d z`` (``loss`` in :data:`LOSSES`) that may train this encoder;
        ``None`` for none of it. The default lets every loss train every column."""
        return grad

    def trained_by(self, loss: str) -> bool:
        """Whether :meth:`route` keeps any of ``loss``'s gradient (when False it returns ``None``)."""
        return True

    def target_copy(self) -> Encoder:
        """The target encoder (it encodes the critic target's next observation); the core Polyak-averages
        those of its parameters that are not this encoder's own. Default: a copy of the whole encoder."""
        return copy.deepcopy(self)


@dataclass
class Loss:
    """One loss of an update as a gradient rule sees it: a function of per-sample inputs, the module
    whose parameters it trains, and each sample's task id."""

    name: str
    """Which loss (one of :data:`LOSSES`)."""
    fn: Callable[[dict[str, Any]], tuple[torch.Tensor, dict[str, torch.Tensor]]]
    """``fn(inputs) -> (losses, by_products)``: the ``(B,)`` per-sample losses and per-sample tensors
    the update needs afterwards (sample axis first). It reads the parameters of :attr:`module` through
    the module itself, so a rule may evaluate it on other parameter values (``torch.func``)."""
    inputs: dict[str, Any]
    """Per-sample tensors (sample axis first), task-major like the replay buffer's batches; nested
    dicts allowed. An input that requires grad (the shared encoder's output ``z`` when the encoder is
    trained jointly by both losses) receives ``d mean(losses) / d input`` in its ``.grad``."""
    module: nn.Module
    """Whose parameters this loss trains (the critic, or the actor, with their own encoder if any)."""
    task: torch.Tensor
    """``(B,)`` task id of each sample."""


class GradientRule:
    """Turns a :class:`Loss` into gradients on its module's parameters (and on its inputs that require
    grad). Subclasses implement :meth:`backward`; a rule that draws random numbers overrides
    :meth:`seed`, :meth:`state_dict` and :meth:`load_state_dict` so that a run resumes exactly."""

    transforms_loss = False
    """Whether the rule runs ``loss.fn`` under ``torch.func`` transforms (``vmap``, ``grad``), which the
    losses' row-partitioned minimum of the critics (:func:`agents.common.nets.min_over_members`) does
    not support; the agent then reads the critics' minimum by autograd."""

    def backward(self, loss: Loss) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:  # pragma: no cover
        """Accumulate the gradients into ``.grad``; return what ``loss.fn`` returned."""
        raise NotImplementedError

    def objective(self, losses: torch.Tensor, task: torch.Tensor) -> torch.Tensor | None:
        """The scalar whose gradient this rule takes of the ``(B,)`` per-sample ``losses``, for a rule
        that is the gradient of one objective (then seeds trained as a batch, :mod:`agents.batched`,
        sum their objectives and share one backward); ``None`` for a rule that is not (a projection)."""
        return None

    def task_weights(self, gram: torch.Tensor) -> torch.Tensor | None:
        """For a rule whose gradient is a weighted sum of the tasks' own gradients (each task's mean loss,
        :func:`task_gradients`), the ``(n,)`` weights given their ``(n, n)`` Gram matrix, drawing what
        the rule's backward draws (PCGrad: its random order); ``None`` for a rule that is not. Seeds
        trained as a batch compute every seed's task gradients at once and weight them per seed."""
        return None

    @staticmethod
    def seeds_task_weights(rules: Sequence[GradientRule], gram: torch.Tensor) -> torch.Tensor:
        """``(K, n)``: the :meth:`task_weights` of K seeds' rules (one each, of this class) from their
        ``(K, n, n)`` Gram matrices; a rule may compute them in one batched call instead of K."""
        return torch.stack([rule.task_weights(g) for rule, g in zip(rules, gram)])  # type: ignore[misc]

    def seed(self, seed: int) -> None:
        """Seed the rule's own random generator (called once by the agent, from its seed)."""

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class MeanGradient(GradientRule):
    """The plain rule: the gradient of the batch mean (every task weighted by its share of the batch)."""

    def backward(self, loss: Loss) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        losses, by_products = loss.fn(loss.inputs)
        self.objective(losses, loss.task).backward()
        return losses, by_products

    def objective(self, losses: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return losses.mean()


@dataclass
class Parts:
    """Everything method-specific that the SAC core is built from."""

    encoder: Encoder
    """Read by the critics (and by the actor unless :attr:`actor_encoder` is given); its target copy
    encodes the next observation of the critic target."""
    actor: nn.Module
    """``(z, task_id) -> (mean, log_std)`` of the tanh-Gaussian policy, float32."""
    critic: nn.Module
    """``(z, action, task_id) -> (n_critics, B)`` Q values, float32."""
    actor_encoder: Encoder | None = None
    """The actor's own encoder (trained by the actor loss only: its parameters that require grad go to
    the actor's optimiser); ``None``: the actor reads ``encoder``."""
    gradient: GradientRule | None = None
    """How the actor and critic losses become gradients; ``None``: :class:`MeanGradient`."""


@dataclass(frozen=True)
class Method:
    """A named method: its config class and how to build its parts."""

    name: str
    """The ``name`` field of its configs (``SACConfig.name``)."""
    config: type
    """Its frozen config dataclass (a :class:`agents.sac.config.SACConfig` subclass)."""
    build: Callable[[ObsSpec, Any], Parts]
    """``build(spec, config) -> Parts``."""
    summary: str
    """One line: what it is and which paper it follows."""


def task_groups(task: torch.Tensor) -> int:
    """The number of task groups of a batch's ``(B,)`` task ids, which per-task gradients (PCGrad's)
    need task-major with the same number of samples from every task present."""
    ids, counts = torch.unique_consecutive(task, return_counts=True)
    n = len(ids)
    if (counts != counts[0]).any() or len(torch.unique(ids)) != n:
        raise ValueError(
            "PCGrad's per-task gradients need a task-major batch with the same number of samples from "
            "every task (ReplayBuffer.sample gives one)"
        )
    return n


def task_gradients(
    fn: Any, params: dict[str, torch.Tensor], wanted: dict[str, torch.Tensor], inputs: dict[str, Any], n: int
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], torch.Tensor, dict[str, torch.Tensor]]:
    """Each of ``n`` task groups' gradient of its mean loss, for all groups at once (``vmap`` of ``grad``
    over the groups of a task-major batch). ``fn(params, inputs) -> (losses, by_products)`` is the loss
    as a function of the parameters; ``wanted`` are inputs whose gradient is wanted too. Returns the
    parameters' gradients ``(n, *shape)``, the wanted inputs' ``(n, B / n, ...)`` (each group's, of its
    own mean), and ``fn``'s losses and by-products in batch order."""

    def group(t: Any) -> Any:
        return t.reshape(n, -1, *t.shape[1:]) if isinstance(t, torch.Tensor) else t

    def task_loss(p: dict[str, torch.Tensor], w: dict[str, torch.Tensor], rest: dict[str, Any]):
        losses, out = fn(p, {**rest, **w})
        return losses.mean(), (losses, out)

    grad_fn = torch.func.grad(task_loss, argnums=(0, 1), has_aux=True)
    (g_params, g_wanted), (losses, out) = torch.func.vmap(grad_fn, in_dims=(None, 0, 0))(
        params, tree_map(group, wanted), tree_map(group, inputs)
    )
    ungroup = lambda t: t.reshape(-1, *t.shape[2:])  # noqa: E731
    return g_params, g_wanted, ungroup(losses), tree_map(ungroup, out)


def accumulate_grad(t: torch.Tensor, grad: torch.Tensor) -> None:
    """Add ``grad`` to ``t.grad`` (set it when there is none), as autograd accumulates."""
    t.grad = grad if t.grad is None else t.grad + grad
