"""The parts a method hands to the one SAC core (:class:`agents.sac.agent.SACAgent`).

A *method* (multi-task SAC, CARE, a baseline of the CARE paper) is a config class and a function that
builds its :class:`Parts` from the observation spec and the config:

- an **encoder** ``obs -> z`` that the actor and the critics read (the state and a one-hot task id for
  multi-task SAC, CARE's mixture of encoders, ...), with the rule of which part of each loss's
  gradient may train it (:meth:`Encoder.route`), kept beside the layout of ``z`` it depends on;
- optionally a separate **actor encoder** (then the actor's loss trains only it);
- the **actor** and **critic** networks on top of ``z`` (shared heads, or one head per task);
- the **gradient rule** that turns each loss into parameter gradients (a plain mean over the batch, or
  a per-task rule such as PCGrad's projection).

The core runs SAC's update on these parts and knows nothing of which method it runs. Adding a method is
one file that defines its config and ``build`` function and one line in :data:`agents.registry.METHODS`
(docs/agents.md, "Adding a method").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import nn

from agents.common.spaces import ObsSpec

LOSSES = ("actor", "critic")
"""The losses whose gradients can reach a shared encoder."""


class Encoder(nn.Module):
    """``obs -> z``: what the actor and the critics see of an observation.

    Subclasses set :attr:`out_dim` and implement :meth:`forward`; an encoder with parameters that is
    shared by actor and critic is trained by the sum of the routed gradients of both losses (one Adam
    step per update). Override :meth:`route` to let a loss train only some columns of ``z``.
    """

    out_dim: int

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def route(self, grad: torch.Tensor, loss: str) -> torch.Tensor | None:
        """The part of ``d loss / d z`` (``loss`` in :data:`LOSSES`) that may train this encoder;
        ``None`` for none of it. The default lets every loss train every column."""
        return grad


class GradientRule(Protocol):
    """Turns a per-sample loss into gradients on the parameters it depends on."""

    def backward(self, losses: torch.Tensor, task: torch.Tensor) -> None:
        """Accumulate gradients of the ``(B,)`` per-sample ``losses`` (``task`` gives each sample's task
        id) into ``.grad`` of every parameter the losses depend on."""
        ...


class MeanGradient:
    """The plain rule: the gradient of the batch mean (every task weighted by its share of the batch)."""

    def backward(self, losses: torch.Tensor, task: torch.Tensor) -> None:
        losses.mean().backward()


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
    """The actor's own encoder (trained by the actor loss only); ``None``: the actor reads ``encoder``."""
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
