"""Multi-headed SAC (Yu et al. 2019, "Meta-World: A Benchmark and Evaluation for Multi-Task and Meta
Reinforcement Learning", section 5, the multi-task multi-head SAC): the state through a trunk shared by
every task, then one output head per task, for the actor and for each of the twin critics; a sample is
read from its own task's head (chosen by the task id), so each head learns from its task's samples only.
One learned temperature per task.

CARE paper rows ("Multi-headed SAC"): MT10 0.61 +- 0.036 (2M steps, table 1), 0.17 +- 0.033 (100K,
table 2), 0.44 +- 0.045 (500K, table 12); MT50 0.45 +- 0.064 (2M, table 3), 0.19 +- 0.0071 (100K,
table 4), 0.45 +- 0.064 (500K, table 13). Hyperparameters: appendix table "Multi-headed SAC"
("multi-head (one head per task)", temperature learned per task) and the common table (three fully
connected layers of 400 units); here the head is the output layer. The trunk reads the state only (the
heads carry the task); the authors' released code (facebookresearch/mtrl, ``multi_head_policy``) gives
each head a hidden layer of its own on a trunk one layer deeper, which this file does not reproduce.
"""

from __future__ import annotations

from dataclasses import dataclass

from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.networks import StateTaskInput, with_task_heads
from agents.sac.parts import Method, Parts


@dataclass(frozen=True)
class MultiHeadSACConfig(SACConfig):
    """Multi-headed SAC (CARE paper, appendix table "Multi-headed SAC")."""

    name: str = "mh-sac"
    task_input: str = "none"
    """What the shared trunk reads besides the state: ``"none"`` (the heads carry the task; bcmdp's
    choice, the CARE paper does not say) or ``"one_hot"`` (also a one-hot task id)."""


def build(spec: ObsSpec, cfg: MultiHeadSACConfig) -> Parts:
    return with_task_heads(StateTaskInput(spec, one_hot=cfg.task_input == "one_hot"), spec, cfg)


METHOD = Method(
    name="mh-sac",
    config=MultiHeadSACConfig,
    build=build,
    summary="multi-headed SAC (Meta-World): a shared trunk, one output head per task (actor and critics)",
)
