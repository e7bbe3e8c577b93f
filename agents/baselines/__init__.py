"""The paper's other rows that fit the shared SAC update. Each is one encoder plugged into SACAgent.

- :class:`TaskEncoderSACAgent`: multi-task SAC + task encoder (appendix table 3: a learned embedding
  of the task id, then two fully connected layers; embedding, hidden and output sizes 50). The state
  is concatenated with the task encoding; the encoder is shared by actor and critic and trained by
  both losses.

Multi-headed SAC, PCGrad, Soft Modularization and FiLM are not implemented.
"""

from agents.baselines.task_encoder import TaskEncoderSACAgent, TaskEncoderSACConfig

__all__ = ["TaskEncoderSACAgent", "TaskEncoderSACConfig"]
