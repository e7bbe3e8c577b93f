"""Learning smoke tests on the toy suite, through the trainer: the trained deterministic policy must
clearly beat uniform random actions on the same evaluation episodes (random: return about -49, success
about 0.06)."""

from __future__ import annotations

import pytest

from agents.policy import AgentPolicy
from agents.trainer import TrainConfig, Trainer
from bcmdp.evaluation import evaluate

TOY = "bcmdp/Toy-v0"


def train_toy(tmp_path, steps: int, seed: int, *overrides: str):
    """care-toy on the toy suite for ``steps`` vector steps, on resampled goals (so the policy must
    generalise over layouts), with no periodic evaluation; returns the trained agent."""
    cfg = TrainConfig(
        env_id=TOY,
        agent="care-toy",
        steps_per_task=steps,
        seed=seed,
        goals="resample",
        eval_every=0,
        eval_episodes=1,
        run_dir=str(tmp_path / f"run-{seed}"),
        interpret=False,
        tensorboard=False,
        progress=False,
        agent_overrides=("num_threads=1", *overrides),
    )
    trainer = Trainer(cfg, quiet=True)
    trainer.run()
    trainer.close()
    return trainer.agent


def mean_return(policy, episodes: int, seed: int) -> float:
    record = evaluate(policy, TOY, episodes_per_task=episodes, seed=seed, goals="resample")
    return float(record["overall"]["mean_return"])


def test_care_learns_on_the_toy_suite(tmp_path) -> None:
    """1,200 vector steps (about 14,000 transitions, 1,100 updates) of care-toy, under a minute.
    Measured (seed 0): return -26.6 against random -45.8."""
    agent = train_toy(tmp_path, 1200, 0)
    trained = mean_return(AgentPolicy(agent), episodes=4, seed=100)
    rand = mean_return("random", episodes=4, seed=100)
    assert trained > rand + 10.0, (trained, rand)


@pytest.mark.slow
@pytest.mark.parametrize("bf16", [False, True])
def test_care_learns_in_fp32_and_bf16(tmp_path, bf16: bool) -> None:
    """6,000 vector steps, in fp32 and under bf16 autocast (the learning effect of bf16, checked).
    Measured (seed 1): return -25.4 (fp32) and -25.2 (bf16) against random about -47."""
    agent = train_toy(tmp_path, 6000, 1, f"bf16={str(bf16).lower()}")
    trained = mean_return(AgentPolicy(agent), episodes=10, seed=200)
    rand = mean_return("random", episodes=10, seed=200)
    assert trained > rand + 15.0, (trained, rand)
