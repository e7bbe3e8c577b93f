"""The CARE paper's other rows, each a method (config + parts) on the SAC core, one file each.

- :mod:`agents.baselines.task_encoder`: multi-task SAC + task encoder;
- :mod:`agents.baselines.pcgrad`: PCGrad (gradient surgery);
- :mod:`agents.baselines.soft_modularization`: Soft Modularization;
- :mod:`agents.baselines.film`: SAC + FiLM;
- :mod:`agents.baselines.single_task`: one SAC agent per task (the upper bound).

Multi-task SAC on the state only and multi-headed SAC are presets of :mod:`agents.sac.method`; CARE's
ablations and CARE + multi-headed SAC are presets of :mod:`agents.care.method`.
"""

from agents.baselines import film, pcgrad, single_task, soft_modularization, task_encoder

__all__ = ["film", "pcgrad", "single_task", "soft_modularization", "task_encoder"]
