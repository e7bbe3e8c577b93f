"""CARE's encoder: the context encoder, the k state encoders, the attention and the mixture, and the
rule of which loss may train which part of its output.

Shapes: state ``(B, S)``, embedding ``(B, D)``, expert outputs ``(k, B, E)`` (one batched matmul per
layer for all k experts), attention weights ``(B, k)``, output ``z = z_enc :: z_context``, ``(B, E + C)``.
"""

from __future__ import annotations

import contextlib
import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.care.config import CAREConfig
from agents.care.context import context_key, context_modules
from agents.care.manual import mapping_weights
from agents.common.nets import EnsembleMLP, mlp
from agents.common.spaces import ObsSpec
from agents.sac.parts import Encoder, per_task


def attention_weights(logits: torch.Tensor, top_k: int | None) -> torch.Tensor:
    """Softmax over the last axis; with ``top_k``, only the ``top_k`` largest weights are kept and
    renormalised to sum to 1 (the paper's hard-attention ablation,
    z_enc = sum_i alpha_i 1_topk(i) z_enc^i / sum_i alpha_i 1_topk(i))."""
    w = torch.softmax(logits.float(), dim=-1)
    if top_k is None or top_k >= w.shape[-1]:
        return w
    keep = torch.zeros_like(w).scatter_(-1, w.topk(top_k, dim=-1).indices, 1.0)
    w = w * keep
    return w / w.sum(-1, keepdim=True)


class CAREEncoder(Encoder):
    """The state encoding of CARE, Algorithm 1 lines 2-7:

    ``z_context = C(embedding)``; ``z_enc^j = E_j(s)`` for j = 1..k; ``alpha = softmax(z_enc^j .
    stopgrad(z_context))`` (or an MLP of the context); ``z_enc = MLP(sum_j alpha_j z_enc^j)``;
    ``z = z_enc :: z_context``.
    """

    def __init__(self, spec: ObsSpec, cfg: CAREConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.context_input, self.context = context_modules(spec, cfg, "CARE")
        """What the context goes through before the context MLP (empty in the paper's CARE), and the MLP."""
        self.context_key = context_key(cfg)
        """The observation key of the context: ``embedding`` (CARE) or ``task_id`` (SAC + ME)."""
        self.n_tasks = spec.n_tasks
        self.experts = EnsembleMLP(
            cfg.n_experts, spec.state_dim, cfg.encoder_hidden, cfg.encoder_dim, cfg.encoder_layers
        )
        self.attention_mlp = (
            mlp(cfg.context_dim, cfg.context_hidden, cfg.n_experts, cfg.attention_layers)
            if cfg.attention == "mlp"
            else None
        )
        if cfg.manual_mapping is not None:
            table = torch.as_tensor(mapping_weights(cfg.manual_mapping))
            if table.shape[0] != spec.n_tasks:
                raise ValueError(
                    f"manual_mapping={cfg.manual_mapping!r} maps {table.shape[0]} tasks; this suite has "
                    f"{spec.n_tasks}"
                )
            self.register_buffer("manual_weights", table)
        self.mixture = (
            mlp(cfg.encoder_dim, cfg.encoder_dim, cfg.encoder_dim, 1) if cfg.mixture_mlp else nn.Identity()
        )
        self.out_dim = cfg.encoder_dim + cfg.context_dim
        self.autocast = True
        """Let an enclosing bf16 autocast region apply here too (False keeps these small layers in fp32)."""

    def encode_context(self, context: torch.Tensor) -> torch.Tensor:
        """``z_context`` of a batch of contexts (language embeddings ``(B, D)``, or task ids ``(B,)`` with
        ``context_source="task_id"``): ``(B, context_dim)``."""
        return self.context(self.context_input(context))

    def attention(
        self,
        z_experts: torch.Tensor,
        z_context: torch.Tensor,
        task_id: torch.Tensor | None = None,
        attention_mlp: nn.Module | None = None,
    ) -> torch.Tensor:
        """``(k, B, E), (B, C), (B,) -> (B, k)`` attention weights (rows sum to 1); ``task_id`` is read by
        the manual map only; ``attention_mlp`` stands in for this encoder's own (the actor's, with
        ``actor_attention="untrained"``)."""
        if self.cfg.attention == "manual":
            return self.manual_weights[task_id]
        head = self.attention_mlp if attention_mlp is None else attention_mlp
        if head is None:
            # elementwise product and sum: an einsum here becomes B tiny matmuls
            logits = (z_experts * z_context.to(z_experts.dtype).unsqueeze(0)).sum(-1).transpose(0, 1)
        else:
            logits = head(z_context)
        return attention_weights(logits, self.cfg.top_k)

    def parts(
        self, obs: dict[str, torch.Tensor], attention_mlp: nn.Module | None = None
    ) -> dict[str, torch.Tensor]:
        """Every intermediate: ``z_context``, ``z_experts``, ``weights``, ``z_enc`` and ``z``
        (``attention_mlp``: see :meth:`attention`)."""
        z_context = per_task(self.encode_context, obs, self.context_key, self.n_tasks)
        attention_input = z_context.detach() if self.cfg.detach_attention_input else z_context
        z_experts = self.experts(obs["observation"])
        weights = self.attention(z_experts, attention_input, obs.get("task_id"), attention_mlp)
        mixed = (weights.to(z_experts.dtype).transpose(0, 1).unsqueeze(-1) * z_experts).sum(0)
        z_enc = self.mixture(mixed)
        z = torch.cat([z_enc, z_context.to(z_enc.dtype)], dim=-1)
        return {"z_context": z_context, "z_experts": z_experts, "weights": weights, "z_enc": z_enc, "z": z}

    def encode(self, obs: dict[str, torch.Tensor], attention_mlp: nn.Module | None = None) -> torch.Tensor:
        """``z`` (``attention_mlp``: see :meth:`attention`), in fp32 unless :attr:`autocast`."""
        no_autocast = (
            contextlib.nullcontext()
            if self.autocast
            else torch.autocast(obs["observation"].device.type, enabled=False)
        )
        with no_autocast:
            return self.parts(obs, attention_mlp)["z"]

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.encode(obs)

    def target_copy(self) -> Encoder:
        """With ``target_context="online"`` the copy keeps this encoder's context modules themselves
        (the released code's target critic reads the online task encoding); else a copy of everything."""
        if self.cfg.target_context == "copy":
            return super().target_copy()
        online = (self.context_input, self.context)
        return copy.deepcopy(self, memo={id(m): m for m in online})

    def route(self, grad: torch.Tensor, loss: str) -> torch.Tensor | None:
        """Keep the ``z_enc`` columns of ``d loss / d z`` if ``loss`` is in ``encoder_losses`` and the
        ``z_context`` columns if it is in ``context_losses`` (``z = z_enc :: z_context``)."""
        cfg = self.cfg
        keep_enc, keep_ctx = loss in cfg.encoder_losses, loss in cfg.context_losses
        if keep_enc and keep_ctx:
            return grad
        if not (keep_enc or keep_ctx):
            return None
        mask = torch.zeros(grad.shape[-1], dtype=grad.dtype, device=grad.device)
        if keep_enc:
            mask[: cfg.encoder_dim] = 1
        else:
            mask[cfg.encoder_dim :] = 1
        return grad * mask

    def trained_by(self, loss: str) -> bool:
        return loss in self.cfg.encoder_losses or loss in self.cfg.context_losses

    def actor_view(self) -> ActorAttention | None:
        """The actor's encoder where it is not this one but shares it (``actor_attention="untrained"``)."""
        return ActorAttention(self) if self.cfg.actor_attention == "untrained" else None

    # -- interpretability -------------------------------------------------------------------------
    def _contexts(self, task_embeddings: np.ndarray, task_ids: Any = None) -> dict[str, torch.Tensor]:
        """The context inputs of the tasks of an ``(n, D)`` embedding table: ``embedding`` (its rows) and
        ``task_id`` (``task_ids``; default 0 .. n - 1, a table in task-id order)."""
        device = next(self.parameters()).device
        table = torch.tensor(np.asarray(task_embeddings, dtype=np.float32), device=device)
        ids = np.arange(len(table)) if task_ids is None else np.asarray(task_ids)
        return {"embedding": table, "task_id": torch.as_tensor(ids, dtype=torch.int64, device=device)}

    @torch.no_grad()
    def context_representations(self, task_embeddings: np.ndarray, task_ids: Any = None) -> np.ndarray:
        """``z_context`` of each row of a ``(n_tasks, D)`` embedding table: ``(n_tasks, context_dim)``
        (with ``context_source="task_id"``, of the tasks ``task_ids``, default 0 .. n_tasks - 1)."""
        contexts = self._contexts(task_embeddings, task_ids)
        return self.encode_context(contexts[self.context_key]).float().cpu().numpy()

    @torch.no_grad()
    def attention_weights(
        self, task_embeddings: np.ndarray, states: np.ndarray | None = None, task_ids: Any = None
    ) -> np.ndarray:
        """Attention of each task over the k encoders, ``(n_tasks, k)``, rows summing to 1 (``task_ids``:
        the tasks of the rows, read by the manual map and the task-id context; default 0 .. n_tasks - 1).

        With ``attention="mlp"`` the weights depend on the context only and ``states`` is ignored (with
        ``"manual"``, on the task only).
        With the paper's ``"dot"`` attention they depend on the state too: pass ``states`` as
        ``(n_tasks, M, S)`` (M states per task, e.g. from the replay buffer) or ``(M, S)`` (the same
        states for every task); the result is the mean over the M states. Without states, the zero
        state is used.
        """
        contexts = self._contexts(task_embeddings, task_ids)
        n, device = len(contexts["task_id"]), contexts["task_id"].device
        if states is None:
            states = np.zeros((n, 1, self.experts.layers[0].in_features), np.float32)
        states_t = torch.as_tensor(np.asarray(states), dtype=torch.float32, device=device)
        if states_t.dim() == 2:
            states_t = states_t.unsqueeze(0).expand(n, -1, -1)
        m = states_t.shape[1]
        obs = {k: v.repeat_interleave(m, dim=0) for k, v in contexts.items()}
        obs["observation"] = states_t.reshape(n * m, -1)
        w = self.parts(obs)["weights"].float()
        return w.reshape(n, m, -1).mean(1).cpu().numpy()


class ActorAttention(Encoder):
    """The actor's encoder with ``actor_attention="untrained"``: a shared :class:`CAREEncoder`'s experts,
    context encoding and mixture, weighted by an attention MLP of its own that no loss trains, all without
    gradient (mtrl at e282c3f: ``Agent.complete_init`` ties only the experts of the actor's
    ``MixtureofExpertsEncoder`` to the critic's, its ``AttentionBasedExperts`` stays the actor's, and
    ``Agent.get_parameters("actor")`` gives the actor's optimiser ``actor.model`` alone)."""

    def __init__(self, shared: CAREEncoder) -> None:
        super().__init__()
        cfg = shared.cfg
        self._shared = (shared,)
        """Held out of this module's parameters: they are the critic's, trained with the critic."""
        self.attention_mlp = mlp(cfg.context_dim, cfg.context_hidden, cfg.n_experts, cfg.attention_layers)
        self.attention_mlp.requires_grad_(False)
        self.out_dim = shared.out_dim

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        with torch.no_grad():
            return self._shared[0].encode(obs, self.attention_mlp)
