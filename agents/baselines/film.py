"""SAC + FiLM (Perez, Strub, de Vries, Dumoulin & Courville, "FiLM: Visual Reasoning with a General
Conditioning Layer", AAAI 2018, eq. 1-2): the task's context conditions the state encoder by a
feature-wise affine map of every layer, ``FiLM(h) = gamma(c) * h + beta(c)``.

```
z_context = C(embedding)                      CARE's context encoder: two-layer MLP, hidden/output 50
gamma, beta = 1 + G_gamma(z_context), G_beta(z_context)     one scale and shift per unit of every layer
h^1 = ReLU(FiLM^1(W^1 s))                     the state encoder, hidden 50 ...
z_enc = FiLM^L(W^L h^{L-1})                   ... output 50
z = z_enc :: z_context                        input of the actor and the critics
```

CARE paper rows ("SAC + FiLM"): MT10 0.75 +- 0.037 (2M steps, table 1), 0.27 +- 0.037 (100K,
table 2), 0.57 +- 0.035 (500K, table 12); MT50 0.40 +- 0.012 (2M, table 3), 0.16 +- 0.006 (100K,
table 4), 0.30 +- 0.012 (500K, table 13); MT10 held out 0.20 +- 0.073 (table 7). Hyperparameters:
appendix table "FiLM": task encoder a two-layer feedforward network with hidden and output size 50, a
temperature per task; the CARE paper conditions "the encoder on the context (generated using a context
encoder, just like in CARE)" (section 4). Followed from Perez et al.: feature-wise scales and shifts,
applied before each ReLU. Where the paper is silent: the state encoder has CARE's expert sizes (one
hidden layer of 50, output 50), ``z_context`` is concatenated to its output as in CARE and in the
authors' released code (facebookresearch/mtrl, ``FiLM`` encoder, which modulates each layer by one scalar
pair instead), the scale is predicted as ``1 + delta`` so a fresh encoder starts near the identity
modulation, and both losses train the whole encoder (CARE paper, Algorithms 3-4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from agents.care.context import ContextConfig, context_key, context_modules
from agents.common.spaces import ObsSpec
from agents.sac.networks import with_heads
from agents.sac.parts import Encoder, Method, Parts, per_task


@dataclass(frozen=True)
class FiLMConfig(ContextConfig):
    """Multi-task SAC whose state encoder is FiLM-conditioned on the language context (CARE paper,
    appendix table "FiLM"); the context encoder is CARE's, with its switches."""

    name: str = "film"
    encoder_hidden: int = 50
    """Hidden units of the state encoder (as CARE's encoders)."""
    encoder_layers: int = 1
    """Hidden layers of the state encoder."""
    encoder_dim: int = 50
    """Output size of the state encoder, z_enc."""


class FiLMEncoder(Encoder):
    """``z = FiLM-conditioned state encoding :: z_context`` (the module docstring has the equations)."""

    def __init__(self, spec: ObsSpec, cfg: FiLMConfig) -> None:
        super().__init__()
        self.context_input, self.context = context_modules(spec, cfg, "film")
        self.context_key = context_key(cfg)
        self.n_tasks = spec.n_tasks
        dims = [spec.state_dim] + [cfg.encoder_hidden] * cfg.encoder_layers + [cfg.encoder_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.widths = dims[1:]
        self.film = nn.Linear(cfg.context_dim, 2 * sum(self.widths))
        """The FiLM generator: every layer's scale offset and shift, from z_context."""
        self.out_dim = cfg.encoder_dim + cfg.context_dim

    def modulation(self, z_context: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``(gamma, beta)`` of every layer, each ``(B, width)``."""
        return self._layers_of(self.film(z_context))

    def _layers_of(self, film: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        delta_gamma, beta = film.chunk(2, dim=-1)
        gammas = (1.0 + delta_gamma).split(self.widths, dim=-1)
        return list(zip(gammas, beta.split(self.widths, dim=-1)))

    def parts(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``z_context``, ``z_enc`` and ``z``."""

        def context_and_film(context: torch.Tensor) -> torch.Tensor:  # both depend on the task only
            z_context = self.context(self.context_input(context))
            return torch.cat([z_context, self.film(z_context).to(z_context.dtype)], dim=-1)

        both = per_task(context_and_film, obs, self.context_key, self.n_tasks)
        width = self.film.in_features  # z_context's
        z_context, film = both.split([width, both.shape[-1] - width], dim=-1)
        h = obs["observation"]
        for i, (layer, (gamma, beta)) in enumerate(zip(self.layers, self._layers_of(film))):
            h = gamma * layer(h) + beta
            if i < len(self.layers) - 1:
                h = torch.relu(h)
        return {"z_context": z_context, "z_enc": h, "z": torch.cat([h, z_context.to(h.dtype)], dim=-1)}

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.parts(obs)["z"]


def build(spec: ObsSpec, cfg: FiLMConfig) -> Parts:
    return with_heads(FiLMEncoder(spec, cfg), spec, cfg)


METHOD = Method(
    name="film",
    config=FiLMConfig,
    build=build,
    summary="SAC + FiLM (Perez et al. 2018): the language context scales and shifts the state encoder",
)
