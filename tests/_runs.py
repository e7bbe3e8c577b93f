"""A tiny training run for tests that need a real run folder (seconds on the toy suite), and waiting for
the processes of such tests."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from agents.trainer import TrainConfig

TINY_AGENT = (
    "hidden_dim=16",
    "hidden_layers=1",
    "batch_per_task=8",
    "init_steps=20",
    "n_experts=2",
    "buffer_capacity=2400",
    "num_threads=1",
)
"""Agent fields that make a CARE or SAC toy update take milliseconds."""
CELL_AGENT = tuple(o for o in TINY_AGENT if not o.startswith("num_threads="))
"""The same as a sweep grid's ``set`` (the sweep sets each cell's threads itself)."""


def tiny_config(run_dir: Any, **changes: Any) -> TrainConfig:
    """A quiet toy run of 100 steps per task, one evaluation at the end, checkpoints every 50 steps."""
    base: dict[str, Any] = dict(
        env_id="bcmdp/Toy-v0",
        agent="care-toy",
        steps_per_task=100,
        eval_every=0,
        eval_episodes=1,
        checkpoint_every=50,
        run_dir=str(run_dir),
        interpret=False,
        tensorboard=False,
        progress=False,
        agent_overrides=TINY_AGENT,
    )
    base.update(changes)
    return TrainConfig(**base)


def wait_for(what: str, condition: Callable[[], object], timeout: float = 240.0) -> None:
    """Poll ``condition`` until it holds (a process reached a state); an AssertionError naming ``what``
    after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)
