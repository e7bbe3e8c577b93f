"""CARE as a method of the SAC core: its encoder, read by shared actor and critic heads (or, with
``share_encoders=False``, one encoder stack each)."""

from __future__ import annotations

from agents.care.config import CAREConfig
from agents.care.encoders import CAREEncoder
from agents.common.spaces import ObsSpec
from agents.sac.networks import with_heads
from agents.sac.parts import Method, Parts


def build(spec: ObsSpec, cfg: CAREConfig) -> Parts:
    actor_encoder = None if cfg.share_encoders else CAREEncoder(spec, cfg)
    return with_heads(CAREEncoder(spec, cfg), spec, cfg, actor_encoder=actor_encoder)


METHOD = Method(
    name="care",
    config=CAREConfig,
    build=build,
    summary="CARE (Sodhani, Zhang & Pineau 2021): a mixture of k state encoders weighted by attention over "
    "the task description's language embedding",
)
