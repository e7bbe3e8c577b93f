"""CARE's encoder: the context encoder, the k state encoders, the attention and the mixture, and the
rule of which loss may train which part of its output.

Shapes: state ``(B, S)``, embedding ``(B, D)``, expert outputs ``(k, B, E)`` (one batched matmul per
layer for all k experts), attention weights ``(B, k)``, output ``z = z_enc :: z_context``, ``(B, E + C)``.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
from torch import nn

from agents.care.config import CAREConfig
from agents.common.nets import EnsembleMLP, mlp
from agents.common.spaces import ObsSpec
from agents.sac.parts import Encoder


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
        if spec.embedding_dim == 0:
            raise ValueError(
                "CARE needs the 'embedding' context key in the observation (bcmdp's default "
                "context=('task_id', 'embedding') has it)"
            )
        self.cfg = cfg
        prep: list[nn.Module] = [nn.ReLU()] if cfg.context_input_relu else []
        width = spec.embedding_dim
        for out in cfg.context_projection:
            prep += [nn.Linear(width, out), nn.ReLU()]
            width = out
        self.context_input = nn.Sequential(*prep)
        """What the language vector goes through before the context MLP (empty in the paper's CARE)."""
        self.context = mlp(width, cfg.context_hidden, cfg.context_dim, cfg.context_layers)
        self.experts = EnsembleMLP(
            cfg.n_experts, spec.state_dim, cfg.encoder_hidden, cfg.encoder_dim, cfg.encoder_layers
        )
        self.attention_mlp = (
            mlp(cfg.context_dim, cfg.context_hidden, cfg.n_experts, cfg.attention_layers)
            if cfg.attention == "mlp"
            else None
        )
        self.mixture = (
            mlp(cfg.encoder_dim, cfg.encoder_dim, cfg.encoder_dim, 1) if cfg.mixture_mlp else nn.Identity()
        )
        self.out_dim = cfg.encoder_dim + cfg.context_dim
        self.autocast = True
        """Let an enclosing bf16 autocast region apply here too (False keeps these small layers in fp32)."""

    def encode_context(self, embedding: torch.Tensor) -> torch.Tensor:
        """``z_context`` of a batch of language embeddings ``(B, D) -> (B, context_dim)``."""
        return self.context(self.context_input(embedding))

    def attention(self, z_experts: torch.Tensor, z_context: torch.Tensor) -> torch.Tensor:
        """``(k, B, E), (B, C) -> (B, k)`` attention weights (rows sum to 1)."""
        if self.attention_mlp is None:
            # elementwise product and sum: an einsum here becomes B tiny matmuls
            logits = (z_experts * z_context.to(z_experts.dtype).unsqueeze(0)).sum(-1).transpose(0, 1)
        else:
            logits = self.attention_mlp(z_context)
        return attention_weights(logits, self.cfg.top_k)

    def parts(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every intermediate: ``z_context``, ``z_experts``, ``weights``, ``z_enc`` and ``z``."""
        z_context = self.encode_context(obs["embedding"])
        attention_input = z_context.detach() if self.cfg.detach_attention_input else z_context
        z_experts = self.experts(obs["observation"])
        weights = self.attention(z_experts, attention_input)
        mixed = (weights.to(z_experts.dtype).transpose(0, 1).unsqueeze(-1) * z_experts).sum(0)
        z_enc = self.mixture(mixed)
        z = torch.cat([z_enc, z_context.to(z_enc.dtype)], dim=-1)
        return {"z_context": z_context, "z_experts": z_experts, "weights": weights, "z_enc": z_enc, "z": z}

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        no_autocast = (
            contextlib.nullcontext()
            if self.autocast
            else torch.autocast(obs["observation"].device.type, enabled=False)
        )
        with no_autocast:
            return self.parts(obs)["z"]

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

    # -- interpretability -------------------------------------------------------------------------
    def _table(self, task_embeddings: np.ndarray) -> torch.Tensor:
        device = next(self.parameters()).device
        # a copy: tables served by bcmdp are read-only arrays, which torch warns about
        return torch.tensor(np.asarray(task_embeddings), dtype=torch.float32, device=device)

    @torch.no_grad()
    def context_representations(self, task_embeddings: np.ndarray) -> np.ndarray:
        """``z_context`` of each row of a ``(n_tasks, D)`` embedding table: ``(n_tasks, context_dim)``."""
        return self.encode_context(self._table(task_embeddings)).float().cpu().numpy()

    @torch.no_grad()
    def attention_weights(self, task_embeddings: np.ndarray, states: np.ndarray | None = None) -> np.ndarray:
        """Attention of each task over the k encoders, ``(n_tasks, k)``, rows summing to 1.

        With ``attention="mlp"`` the weights depend on the context only and ``states`` is ignored.
        With the paper's ``"dot"`` attention they depend on the state too: pass ``states`` as
        ``(n_tasks, M, S)`` (M states per task, e.g. from the replay buffer) or ``(M, S)`` (the same
        states for every task); the result is the mean over the M states. Without states, the zero
        state is used.
        """
        table = self._table(task_embeddings)
        n = table.shape[0]
        if states is None:
            states = np.zeros((n, 1, self.experts.layers[0].in_features), np.float32)
        states_t = torch.as_tensor(np.asarray(states), dtype=torch.float32, device=table.device)
        if states_t.dim() == 2:
            states_t = states_t.unsqueeze(0).expand(n, -1, -1)
        m = states_t.shape[1]
        obs = {"observation": states_t.reshape(n * m, -1), "embedding": table.repeat_interleave(m, dim=0)}
        w = self.parts(obs)["weights"].float()
        return w.reshape(n, m, -1).mean(1).cpu().numpy()
