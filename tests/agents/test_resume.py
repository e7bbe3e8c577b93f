"""Exact resume: a toy run interrupted by Ctrl-C and resumed matches an uninterrupted one step for step."""

from __future__ import annotations

import json
import os
import signal

import gymnasium as gym
import numpy as np
import pytest
import torch

import bcmdp  # noqa: F401
from agents.checkpoint import load_checkpoint
from agents.trainer import TrainConfig, Trainer

TINY = (
    "hidden_dim=32",
    "hidden_layers=1",
    "batch_per_task=8",
    "init_steps=60",
    "n_experts=2",
    "buffer_capacity=12000",
    "num_threads=1",  # 2 torch threads on a busy 2-core machine ran these tiny updates 10x slower
)


def _config(run_dir, **kw) -> TrainConfig:
    base = dict(
        env_id="bcmdp/Toy-v0",
        agent="care-toy",
        steps_per_task=250,
        eval_every=100,
        eval_episodes=2,
        checkpoint_every=100,
        run_dir=str(run_dir),
        seed=3,
        interpret=False,
        tensorboard=False,
        progress=False,
        agent_overrides=TINY,
    )
    base.update(kw)
    return TrainConfig(**base)


def _train(cfg: TrainConfig, resume: bool = False, interrupt_at: int | None = None):
    """Run to the end (or Ctrl-C at update step ``interrupt_at``); return (per-update log, trainer)."""
    log: list[tuple[int, dict[str, float]]] = []

    def on_update(step: int, metrics: dict[str, float]) -> None:
        log.append((step, metrics))
        if step == interrupt_at:
            os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C, handled by the trainer

    trainer = Trainer(cfg, resume=resume, on_update=on_update, quiet=True)
    try:
        summary = trainer.run()
    finally:
        trainer.close()
    return log, trainer, summary


def _params(trainer: Trainer) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in trainer.agent.nets.state_dict().items()}


def test_interrupted_and_resumed_run_matches_uninterrupted(tmp_path):
    # goals="resample": every episode draws a fresh layout, so the env RNG streams matter too
    full_log, full, _ = _train(_config(tmp_path / "full", goals="resample"))

    part_log, part, summary = _train(_config(tmp_path / "split", goals="resample"), interrupt_at=120)
    assert summary["stopped_early"]
    # Ctrl-C mid-episode: the episode (50 steps) is finished, then the checkpoint written
    assert part.step == 150
    ckpt = load_checkpoint(tmp_path / "split")
    assert ckpt["counters"]["step"] == 150

    rest_log, resumed, summary = _train(_config(tmp_path / "split", goals="resample"), resume=True)
    assert not summary["stopped_early"] and resumed.step == full.step == 250

    # same updates, same losses, step for step
    joined = part_log + rest_log
    assert [s for s, _ in joined] == [s for s, _ in full_log]
    for (step, a), (_, b) in zip(joined, full_log):
        assert a == b, f"update at step {step} differs: {a} vs {b}"
    # same parameters, optimiser state, buffer and evaluations
    for k, v in _params(full).items():
        torch.testing.assert_close(_params(resumed)[k], v, rtol=0, atol=0)
    fs, rs = full.agent.state_dict()["optimizers"], resumed.agent.state_dict()["optimizers"]
    for name in fs:
        for pid, st in fs[name]["state"].items():
            torch.testing.assert_close(rs[name]["state"][pid]["exp_avg"], st["exp_avg"], rtol=0, atol=0)
    np.testing.assert_array_equal(full.buffer.state, resumed.buffer.state)
    np.testing.assert_array_equal(full.buffer.action, resumed.buffer.action)
    assert json.dumps(full.evaluations, sort_keys=True, default=str).count("success_rate") > 0
    strip = lambda ev: [(s, r["overall"], [t["successes"] for t in r["tasks"]]) for s, r in ev["all"]]  # noqa: E731
    assert strip(full.evaluations) == strip(resumed.evaluations)
    # the log of the resumed run continues the interrupted one without duplicates
    steps = [
        int(line.split(",")[0]) for line in (tmp_path / "split" / "train.csv").read_text().splitlines()[1:]
    ]
    assert steps == list(range(50, 251, 50))


def test_resume_refuses_a_checkpoint_of_other_tasks(tmp_path):
    _train(_config(tmp_path / "r", steps_per_task=50, eval_every=0))
    data = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)
    data["tasks"] = ["reach-red"]
    torch.save(data, tmp_path / "r" / "checkpoint.pt")
    with pytest.raises(ValueError, match="trained on tasks"):
        Trainer(_config(tmp_path / "r"), resume=True, quiet=True)


@pytest.mark.parametrize("env_id", ["bcmdp/Toy-v0", "bcmdp/Toy-ZS-v0"])
def test_toy_vector_env_rng_state_round_trips_through_json(env_id):
    kw = dict(goals="fixed", autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    a = gym.make_vec(env_id, **kw)
    a.reset(seed=5)
    state = json.loads(json.dumps(a.get_rng_state()))
    assert len(state) == a.num_envs
    b = gym.make_vec(env_id, **kw)
    b.reset(seed=99)  # a different stream, overwritten below
    b.set_rng_state(state)
    for _ in range(3):  # the restored env continues exactly, episode after episode
        oa, _ = a.reset()
        ob, _ = b.reset()
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
    c = gym.make_vec(env_id, **kw)
    c.reset(seed=99)
    assert not np.array_equal(c.reset()[0]["observation"], a.reset()[0]["observation"])
    with pytest.raises(ValueError, match="sub-env RNG states"):
        b.set_rng_state(state[:1])


def test_toy_single_env_rng_state_round_trips_through_json():
    a, b = gym.make("bcmdp/Toy-v0", goals="fixed"), gym.make("bcmdp/Toy-v0", goals="fixed")
    a.reset(seed=1)
    a.reset()
    b.reset(seed=2)
    b.unwrapped.set_rng_state(json.loads(json.dumps(a.unwrapped.get_rng_state())))
    for _ in range(4):
        oa, ia = a.reset()
        ob, ib = b.reset()
        assert ia["task"] == ib["task"]
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
