"""CARE as a method of the SAC core (Sodhani, Zhang & Pineau, "Multi-Task Reinforcement Learning with
Context-based Representations", ICML 2021, Algorithm 1): its encoder, read by the actor and critic
heads (shared, or one per task with ``multi_head``), one encoder stack for both or, with
``share_encoders=False``, one each.

The CARE paper's rows, with their presets (MT10 / MT50 at 2M steps per task unless said):

- CARE ("SAC + Metadata + ME"), ``care-*``: MT10 0.84 +- 0.051 (table 1), 0.36 +- 0.035 (100K,
  table 2), 0.66 +- 0.028 (500K, table 12); MT50 0.54 +- 0.031 (table 3), 0.40 +- 0.015 (100K,
  table 4), 0.51 +- 0.036 (500K, table 13); MT10 held out 0.30 +- 0.077 (table 7). Appendix table
  "CARE": context encoder two layers of 50, 6 encoders for MT10 and 10 for MT50.
- "SAC + ME" (no metadata), ``sac-me-*``: the attention reads a learned task-id embedding instead of
  the language embedding (``context_source="task_id"``; the released code's SAC + ME likewise embeds
  the id, 50 wide): MT10 0.74 +- 0.043 (table 5), MT50 0.44 +- 0.012 (table 6).
- "SAC + Metadata" (no mixture), ``sac-metadata-*``: CARE's context path with one encoder
  (``n_experts=1``): MT10 0.79 +- 0.041 (table 5), MT50 0.48 +- 0.025 (table 6).
- CARE + multi-headed SAC, ``care-mh-*`` (``multi_head=True``): MT50 0.61 +- 0.0287 (section 5.3).
- The MT10 ablations of appendix table 15: ``care-k2-mt10`` 0.76 +- 0.043, ``care-k10-mt10``
  0.71 +- 0.029; 10 encoders with the top 2 / 4 / 6 / 8 active (``care-k10-top{2,4,6,8}-mt10``)
  0.55 +- 0.051, 0.69 +- 0.040, 0.71 +- 0.051, 0.67 +- 0.043; "Manually mapping tasks to encoders"
  (``care-manual-mt10``: ``attention="manual"`` with the table of ``agents.care.manual``) 0.80 +- 0.037.
"""

from __future__ import annotations

from agents.care.config import CAREConfig
from agents.care.encoders import CAREEncoder
from agents.common.spaces import ObsSpec
from agents.sac.networks import with_heads
from agents.sac.parts import Method, Parts


def build(spec: ObsSpec, cfg: CAREConfig) -> Parts:
    encoder = CAREEncoder(spec, cfg)
    actor_encoder = encoder.actor_view() if cfg.share_encoders else CAREEncoder(spec, cfg)
    return with_heads(encoder, spec, cfg, actor_encoder=actor_encoder)


METHOD = Method(
    name="care",
    config=CAREConfig,
    build=build,
    summary="CARE (Sodhani, Zhang & Pineau 2021): a mixture of k state encoders weighted by attention over "
    "the task description's language embedding",
)
