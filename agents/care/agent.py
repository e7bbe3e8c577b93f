"""CARE: Contextual Attention-based REpresentation learning (Sodhani, Zhang & Pineau, ICML 2021).

Multi-task SAC whose actor and critics read ``z = z_enc :: z_context`` (:class:`CAREEncoder`) instead
of ``state :: one_hot(task)``. The SAC update is :class:`agents.sac.SACAgent`'s; this module adds the
encoder, the routing of each loss's gradient into it (``context_losses``, ``encoder_losses``), a target
copy of the encoder for the critic target, and the interpretability read-outs.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces

from agents.care.config import CAREConfig
from agents.care.encoders import CAREEncoder
from agents.sac.agent import SACAgent


class CAREAgent(SACAgent):
    """CARE on multi-task SAC.

    Same constructor and API as :class:`SACAgent`, plus :meth:`attention_weights` and
    :meth:`context_representations` for the interpretability figures.
    """

    config: CAREConfig

    def __init__(
        self,
        config: CAREConfig,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: str | torch.device = "auto",
        seed: int = 0,
    ) -> None:
        if not isinstance(config, CAREConfig):
            raise TypeError(f"CAREAgent needs a CAREConfig, got {type(config).__name__}")
        self.config = config
        super().__init__(config, observation_space, action_space, device, seed)

    @property
    def shared_encoder(self) -> bool:  # type: ignore[override]
        return self.config.share_encoders

    def _make_encoder(self) -> CAREEncoder:
        return CAREEncoder(self.spec, self.config)

    def _route(self, grad: torch.Tensor | None, loss: str) -> torch.Tensor | None:
        """Keep the ``z_enc`` columns of ``d loss / d z`` if ``loss`` is in ``encoder_losses`` and the
        ``z_context`` columns if it is in ``context_losses`` (``z = z_enc :: z_context``)."""
        if grad is None:
            return None
        cfg = self.config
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
        return torch.as_tensor(np.asarray(task_embeddings), dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def context_representations(self, task_embeddings: np.ndarray) -> np.ndarray:
        """``z_context`` of each row of a ``(n_tasks, D)`` embedding table (the critic's encoder, which
        the actor shares by default): ``(n_tasks, context_dim)``."""
        return self.encoder.context(self._table(task_embeddings)).float().cpu().numpy()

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
            states = np.zeros((n, 1, self.spec.state_dim), np.float32)
        states_t = torch.as_tensor(np.asarray(states), dtype=torch.float32, device=self.device)
        if states_t.dim() == 2:
            states_t = states_t.unsqueeze(0).expand(n, -1, -1)
        m = states_t.shape[1]
        obs = {
            "observation": states_t.reshape(n * m, -1),
            "embedding": table.repeat_interleave(m, dim=0),
        }
        w = self.encoder.parts(obs)["weights"].float()
        return w.reshape(n, m, -1).mean(1).cpu().numpy()
