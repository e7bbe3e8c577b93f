"""The CARE paper's other rows, each a method (config + parts) on the SAC core.

- :mod:`agents.baselines.task_encoder`: multi-task SAC + task encoder (appendix table 3).
"""

from agents.baselines import task_encoder

__all__ = ["task_encoder"]
