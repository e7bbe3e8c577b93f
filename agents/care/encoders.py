"""CARE's encoders: the context encoder, the k state encoders, the attention and the mixture.

Shapes: state ``(B, S)``, embedding ``(B, D)``, expert outputs ``(k, B, E)`` (one batched matmul per
layer for all k experts), attention weights ``(B, k)``, output ``z = z_enc :: z_context``, ``(B, E + C)``.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from agents.care.config import CAREConfig
from agents.common.nets import EnsembleMLP, mlp
from agents.common.spaces import ObsSpec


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


class CAREEncoder(nn.Module):
    """The state encoding of CARE, Algorithm 1 lines 2-7:

    ``z_context = C(embedding)``; ``z_enc^j = E_j(s)`` for j = 1..k; ``alpha = softmax(z_enc^j .
    stopgrad(z_context))`` (or an MLP of the context); ``z_enc = MLP(sum_j alpha_j z_enc^j)``;
    ``z = z_enc :: z_context``.
    """

    def __init__(self, spec: ObsSpec, cfg: CAREConfig) -> None:
        super().__init__()
        if spec.embedding_dim == 0:
            raise ValueError(
                "CARE needs the 'embedding' context key in the observation (bcmdp's default "
                "context=('task_id', 'embedding') has it)"
            )
        self.cfg = cfg
        self.context = mlp(spec.embedding_dim, cfg.context_hidden, cfg.context_dim, cfg.context_layers)
        self.experts = EnsembleMLP(
            cfg.n_experts, spec.state_dim, cfg.encoder_hidden, cfg.encoder_dim, cfg.encoder_layers
        )
        self.attention_mlp = (
            mlp(cfg.context_dim, cfg.context_hidden, cfg.n_experts, 1) if cfg.attention == "mlp" else None
        )
        self.mixture = (
            mlp(cfg.encoder_dim, cfg.encoder_dim, cfg.encoder_dim, 1) if cfg.mixture_mlp else nn.Identity()
        )
        self.out_dim = cfg.encoder_dim + cfg.context_dim
        self.autocast = True
        """Let an enclosing bf16 autocast region apply here too (False keeps these small layers in fp32)."""

    def context_parameters(self) -> list[nn.Parameter]:
        return list(self.context.parameters())

    def attention(self, z_experts: torch.Tensor, z_context: torch.Tensor) -> torch.Tensor:
        """``(k, B, E), (B, C) -> (B, k)`` attention weights (rows sum to 1)."""
        if self.attention_mlp is None:
            # elementwise product and sum: an einsum here becomes B tiny matmuls
            logits = (z_experts * z_context.to(z_experts.dtype).unsqueeze(0)).sum(-1).transpose(0, 1)
        else:
            logits = self.attention_mlp(z_context)
        return attention_weights(logits, self.cfg.top_k)

    def parts(
        self, obs: dict[str, torch.Tensor], context_grad: bool = True, mixture_grad: bool = True
    ) -> dict[str, torch.Tensor]:
        """Every intermediate: ``z_context``, ``z_experts``, ``weights``, ``z_enc`` and ``z``."""
        z_context = self.context(obs["embedding"])
        if not context_grad:
            z_context = z_context.detach()
        attention_input = z_context.detach() if self.cfg.detach_attention_input else z_context
        z_experts = self.experts(obs["observation"])
        weights = self.attention(z_experts, attention_input)
        mixed = (weights.to(z_experts.dtype).transpose(0, 1).unsqueeze(-1) * z_experts).sum(0)
        z_enc = self.mixture(mixed)
        if not mixture_grad:
            z_enc = z_enc.detach()
        z = torch.cat([z_enc, z_context.to(z_enc.dtype)], dim=-1)
        return {"z_context": z_context, "z_experts": z_experts, "weights": weights, "z_enc": z_enc, "z": z}

    def forward(
        self, obs: dict[str, torch.Tensor], context_grad: bool = True, mixture_grad: bool = True
    ) -> torch.Tensor:
        grad = torch.is_grad_enabled() and (context_grad or mixture_grad)
        no_autocast = (
            contextlib.nullcontext()
            if self.autocast
            else torch.autocast(obs["observation"].device.type, enabled=False)
        )
        with torch.set_grad_enabled(grad), no_autocast:
            return self.parts(obs, context_grad, mixture_grad)["z"]
