"""Multi-task SAC as a method of the SAC core (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
Applications", with one learned temperature per task; Yu et al. 2019, Meta-World, section 5): the state
with a one-hot task id (or the state alone) through the actor and twin critics, shared by every task or
with one output head per task. Three rows of the CARE paper's tables, as presets:

- ``sac-*`` (``task_input="one_hot"``) and ``sac-notask-*`` (``task_input="none"``, the state only): the
  "Multi-task SAC" row, MT10 0.49 +- 0.073 (2M steps, table 1), 0.13 +- 0.022 (100K, table 2),
  0.38 +- 0.041 (500K, table 12); MT50 0.36 +- 0.013 (2M, table 3), 0.13 +- 0.0061 (100K, table 4),
  0.28 +- 0.017 (500K, table 13). The paper (appendix table "Multi-task SAC") does not say what the
  networks read besides the state; the authors' released code (facebookresearch/mtrl, its "Multi-task
  SAC" command: ``agent=state_sac``, identity encoder, no task encoder) feeds the state only, so the
  row most likely is ``sac-notask``.
- ``mh-sac-*`` (``multi_head=True``, the state only): the "Multi-headed SAC" row, MT10 0.61 +- 0.036
  (2M, table 1), 0.17 +- 0.033 (100K, table 2), 0.44 +- 0.045 (500K, table 12); MT50 0.45 +- 0.064
  (2M, table 3), 0.19 +- 0.0071 (100K, table 4), 0.45 +- 0.064 (500K, table 13). Appendix table
  "Multi-headed SAC": one head per task; here a head is a per-task output layer on the paper's three
  shared layers of 400. The released code reads the state only too, but gives every head a hidden layer
  of its own on a trunk one layer deeper (not reproduced here).
"""

from __future__ import annotations

from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.networks import StateTaskInput, with_heads
from agents.sac.parts import Method, Parts


def build(spec: ObsSpec, cfg: SACConfig) -> Parts:
    return with_heads(StateTaskInput(spec, one_hot=cfg.task_input == "one_hot"), spec, cfg)


METHOD = Method(
    name="sac",
    config=SACConfig,
    build=build,
    summary="multi-task SAC (Haarnoja et al. 2018; Meta-World's MT-SAC): the state and a one-hot task id, "
    "one temperature per task",
)
