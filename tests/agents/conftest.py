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


def assert_same_metrics(a: dict, b: dict) -> None:
    """Two agents' update metrics agree to float rounding."""
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=lambda m, k=k: f"{k}: {m}")


def assert_same_weights(a, b) -> None:
    """Two agents' weights agree to a small fraction of the Adam steps taken (lr 3e-3 in the toy presets).
    Adam scales each element's step by its own gradient's size, so an element whose gradient is near zero
    moves by up to the learning rate whatever its rounding: the bound is absolute."""
    ours, theirs = a.nets.state_dict(), b.nets.state_dict()
    for name, w in ours.items():
        torch.testing.assert_close(
            w, theirs[name], rtol=0, atol=1e-5, msg=lambda m, name=name: f"{name}: {m}"
        )
