"""A tiny training run for tests that need a real run folder (seconds on the toy suite)."""

from __future__ import annotations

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
