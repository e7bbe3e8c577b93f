"""A stand-in agent for the evaluation examples (docs/evaluation.md, README): the toy's scripted oracle
with Gaussian noise. Evaluate it with

    bcmdp evaluate --policy examples/my_agents.py:MyAgent --env bcmdp/Toy-ZS-v0 --split test --out mine.json

``bcmdp evaluate`` calls the class with the keywords its ``__init__`` names (here ``seed``).
"""

import numpy as np

from bcmdp.envs.toy import oracle_action


class MyAgent:
    """A stand-in for a trained agent: the toy's scripted oracle, slightly noisy."""

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)

    def reset(self, mask):  # called at every episode start (optional)
        pass

    def __call__(self, obs):  # obs["observation"]: (n, 12); obs["task_id"]: (n,); obs["embedding"]: (n, 384)
        action = oracle_action(obs) + self.rng.normal(0.0, 0.3, size=(len(obs["task_id"]), 2))
        return np.clip(action, -1.0, 1.0)
