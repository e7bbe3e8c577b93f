"""CARE's encoder inside Stable-Baselines3: a features extractor for SB3's ``MultiInputPolicy``.

    SAC("MultiInputPolicy", env, policy_kwargs=dict(features_extractor_class=CAREExtractor,
                                                    features_extractor_kwargs=dict(n_experts=4)))

The extractor is :class:`agents.care.encoders.CAREEncoder` (the context encoder, the k state encoders,
the attention and the mixture) reading bcmdp's Dict observation; SB3's actor and critic heads sit on
its output ``z = z_enc :: z_context``. What SB3 cannot express of CARE (one temperature for all tasks,
no per-loss gradient routing into the encoder, uniform batches over the buffer) is listed in
docs/sb3.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from agents.care.config import CAREConfig
from agents.care.encoders import CAREEncoder
from agents.common.spaces import ObsSpec, observation_sizes

ENCODER_FIELDS = (
    "n_experts",
    "encoder_hidden",
    "encoder_layers",
    "encoder_dim",
    "context_input_relu",
    "context_projection",
    "context_hidden",
    "context_layers",
    "context_dim",
    "mixture_mlp",
    "attention",
    "attention_layers",
    "top_k",
    "detach_attention_input",
)
"""The :class:`~agents.care.config.CAREConfig` fields that shape CARE's encoder (the keywords
:class:`CAREExtractor` takes); every other CARE field is SAC's or the bundled trainer's."""


def encoder_config(**changes: Any) -> CAREConfig:
    """A :class:`CAREConfig` with the paper's encoder and ``changes`` to its :data:`ENCODER_FIELDS`.

    A field that is not the encoder's (SAC's learning rates, batch, temperature, the bundled agent's
    gradient routing) is refused with where SB3 sets it instead."""
    other = sorted(set(changes) - set(ENCODER_FIELDS))
    if other:
        raise ValueError(
            f"CAREExtractor takes only the encoder's fields {list(ENCODER_FIELDS)}, got {other}: SAC's own "
            "hyperparameters are SAC(...)'s arguments, and whether actor and critic share the encoder is "
            "policy_kwargs['share_features_extractor'] (docs/sb3.md)"
        )
    return dataclasses.replace(CAREConfig(), **changes)


class CAREExtractor(BaseFeaturesExtractor):
    """CARE's mixture of encoders and context encoder as an SB3 features extractor.

    ``observation_space`` is a bcmdp Dict observation space with ``observation`` and ``embedding`` (the
    default ``context=("task_id", "embedding")``); ``task_id`` is not read (CARE sees the task through its
    language context only). Keywords are :data:`ENCODER_FIELDS` (defaults: the paper's encoder, k = 6).
    ``features_dim`` is ``encoder_dim + context_dim``. The encoder itself is :attr:`care`, with its
    ``attention_weights`` and ``context_representations`` for the interpretability figures.
    """

    def __init__(self, observation_space: spaces.Dict, **encoder: Any) -> None:
        cfg = encoder_config(**encoder)
        state_dim, n_tasks, embedding_dim = observation_sizes(observation_space)
        spec = ObsSpec(state_dim, n_tasks, embedding_dim, action_dim=0, action_low=(), action_high=())
        care = CAREEncoder(spec, cfg)  # refuses an observation without the embedding
        super().__init__(observation_space, features_dim=care.out_dim)
        self.care = care

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.care({"observation": observations["observation"], "embedding": observations["embedding"]})
