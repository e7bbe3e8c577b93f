"""Shared fixtures for the agent tests: small spaces shaped like bcmdp's, one torch thread."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

torch.set_num_threads(1)  # tests run under pytest-xdist; one thread per worker

STATE, TASKS, EMB, ACT = 6, 4, 8, 2

TINY_CARE = [
    "--set", "hidden_dim=32",
    "--set", "batch_per_task=8",
    "--set", "init_steps=40",
    "--set", "n_experts=3",
    "--set", "num_threads=1",
]  # fmt: skip
"""``agents.train`` arguments for a CARE run of a few seconds on the toy (k = 3 encoders)."""


@pytest.fixture
def small_spaces():
    """A bcmdp-shaped observation space (6-d state, 4 tasks, 8-d embedding) and a 2-d action space."""
    obs = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (STATE,), np.float64),
            "task_id": spaces.Discrete(TASKS),
            "embedding": spaces.Box(-1.0, 1.0, (EMB,), np.float32),
        }
    )
    return obs, spaces.Box(-1.0, 1.0, (ACT,), np.float32)


@pytest.fixture
def table() -> np.ndarray:
    """One embedding row per task."""
    return np.random.default_rng(42).normal(size=(TASKS, EMB)).astype(np.float32)


@pytest.fixture
def make_obs(table):
    """``make_obs(rng, tasks)``: a batched observation dict for the given task ids."""

    def _make(rng: np.random.Generator, tasks) -> dict[str, np.ndarray]:
        tasks = np.asarray(tasks, np.int64)
        return {
            "observation": rng.normal(size=(tasks.size, STATE)),
            "task_id": tasks,
            "embedding": table[tasks],
        }

    return _make


@pytest.fixture
def fill(make_obs):
    """``fill(buffer, rng, steps, tasks=all)``: add ``steps`` random vector steps."""

    def _fill(buffer, rng: np.random.Generator, steps: int, tasks=None) -> None:
        tasks = np.arange(TASKS) if tasks is None else np.asarray(tasks)
        for _ in range(steps):
            buffer.add(
                make_obs(rng, tasks),
                rng.uniform(-1, 1, (tasks.size, ACT)),
                rng.normal(size=tasks.size),
                make_obs(rng, tasks),
                np.zeros(tasks.size),
            )

    return _fill
