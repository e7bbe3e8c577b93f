"""What an agent needs to know about the observation and action spaces (and nothing else)."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces


@dataclass(frozen=True)
class ObsSpec:
    """Sizes read from a bcmdp observation space (single or batched) and a Box action space."""

    state_dim: int
    """Length of ``obs["observation"]`` (39 for Meta-World, 12 for the toy)."""
    n_tasks: int
    """Size of the task-id space (``Discrete(n)``): every id of the suite, held-out ones included."""
    embedding_dim: int
    """Length of ``obs["embedding"]``, or 0 when the observation holds no embedding."""
    action_dim: int
    """Length of the action vector."""
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]


def _single(space: spaces.Space, key: str) -> spaces.Space:
    if not isinstance(space, spaces.Dict) or key not in space.spaces:
        raise ValueError(
            f"expected a Dict observation space with key {key!r} (bcmdp's default observation holds "
            f"'observation', 'task_id' and 'embedding'); got {space}"
        )
    return space.spaces[key]


def observation_sizes(observation_space: spaces.Space) -> tuple[int, int, int]:
    """``(state_dim, n_tasks, embedding_dim)`` of a bcmdp observation space (single or batched);
    ``embedding_dim`` is 0 when the observation holds no embedding."""
    state = _single(observation_space, "observation")
    task = _single(observation_space, "task_id")
    if isinstance(task, spaces.Discrete):
        n_tasks = int(task.n)
    elif isinstance(task, spaces.MultiDiscrete):
        n_tasks = int(np.max(task.nvec))
    else:
        raise ValueError(f"'task_id' must be Discrete or MultiDiscrete, got {task}")
    emb = observation_space.spaces.get("embedding")
    return int(state.shape[-1]), n_tasks, int(emb.shape[-1]) if emb is not None else 0


def obs_spec(observation_space: spaces.Space, action_space: spaces.Space) -> ObsSpec:
    """Read the sizes from spaces; accepts the single spaces or a vector env's batched ones."""
    state_dim, n_tasks, embedding_dim = observation_sizes(observation_space)
    batched = isinstance(_single(observation_space, "task_id"), spaces.MultiDiscrete)
    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(f"the agents need a Box action space, got {action_space}")
    low, high = action_space.low, action_space.high
    if batched and low.ndim == 2:
        low, high = low[0], high[0]
    return ObsSpec(
        state_dim=state_dim,
        n_tasks=n_tasks,
        embedding_dim=embedding_dim,
        action_dim=int(low.shape[-1]),
        action_low=tuple(float(x) for x in low.reshape(-1)),
        action_high=tuple(float(x) for x in high.reshape(-1)),
    )
