"""Multi-task SAC as a method of the SAC core: the state with a one-hot task id (or the state alone,
``task_input="none"``) through shared actor and critic heads (Meta-World's MT-SAC, the CARE paper's
"MT-SAC" row)."""

from __future__ import annotations

from agents.common.spaces import ObsSpec
from agents.sac.config import SACConfig
from agents.sac.networks import StateTaskInput, with_shared_heads
from agents.sac.parts import Method, Parts


def build(spec: ObsSpec, cfg: SACConfig) -> Parts:
    return with_shared_heads(StateTaskInput(spec, one_hot=cfg.task_input == "one_hot"), spec, cfg)


METHOD = Method(
    name="sac",
    config=SACConfig,
    build=build,
    summary="multi-task SAC (Haarnoja et al. 2018; Meta-World's MT-SAC): the state and a one-hot task id, "
    "one temperature per task",
)
