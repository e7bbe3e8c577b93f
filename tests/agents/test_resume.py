"""Exact resume: a toy run interrupted by Ctrl-C (or killed with SIGKILL) and resumed matches an
uninterrupted one step for step."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import bcmdp  # noqa: F401
from agents.checkpoint import load_checkpoint, save_checkpoint
from agents.common.device import cpu_id
from agents.sweep.state import latest_step
from agents.trainer import TrainConfig, Trainer
from tests._runs import tiny_config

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
    base = dict(steps_per_task=250, eval_every=100, eval_episodes=2, checkpoint_every=100, seed=3)
    return tiny_config(run_dir, **{**base, "agent_overrides": TINY, **kw})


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


def test_resume_cleans_crash_leftovers_and_survives_damaged_logs(tmp_path):
    run = tmp_path / "r"
    _train(_config(run, steps_per_task=100, eval_every=50))
    # what a SIGKILL leaves: temporary files of atomic writes, half an appended line, a clobbered log
    leftovers = [run / ".checkpoint.pt.k1ll3d.tmp", run / ".eval-all.json.x7y8z9.tmp"]
    for tmp in leftovers:
        tmp.write_bytes(b"half a file")
    with (run / "train.csv").open("a") as fh:
        fh.write("10")  # the start of a row "100,..." cut off by the kill
    (run / "eval.csv").write_bytes(b"\xff\xfe\x00 not text at all")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, resumed, summary = _train(_config(run, steps_per_task=150, eval_every=50), resume=True)
    said = [str(w.message) for w in caught]
    assert any("eval.csv could not be read" in m for m in said)
    assert any("dropped 1 damaged row" in m for m in said)
    assert not summary["stopped_early"] and resumed.step == 150
    assert not any(tmp.exists() for tmp in leftovers)
    steps = [line.split(",")[0] for line in (run / "train.csv").read_text().splitlines()[1:]]
    assert steps == ["50", "100", "150"]
    assert [line.split(",")[0] for line in (run / "eval.csv").read_text().splitlines()[1:]] == ["150"]
    assert len(list(run.glob("eval.csv.corrupt-*"))) == 1  # kept aside, not deleted


def test_a_run_records_where_it_trained_and_says_when_a_resume_changes_precision(tmp_path):
    """config.json and the checkpoint list each stretch of the run (step, device, precision, CPU); a
    resume in another precision than the checkpoint's (bf16=None resolves per machine) is warned of."""
    run = tmp_path / "run"
    _train(_config(run), interrupt_at=60)
    ckpt = load_checkpoint(run)
    (first,) = json.loads(ckpt["runtimes"])
    assert first["from_step"] == 0 and first["device"] == "cpu" and first["torch_threads"] == 1
    assert first["precision"] in ("fp32", "bf16 autocast") and isinstance(first["cpu_features"], list)
    assert first["cpu_id"] == cpu_id()  # family and model: "AMD EPYC" alone does not say which generation
    stopped_at = ckpt["counters"]["step"]
    other = "fp32" if first["precision"] == "bf16 autocast" else "bf16 autocast"
    ckpt["runtimes"] = json.dumps([{**first, "precision": other, "cpu": "another CPU"}])
    save_checkpoint(run / "checkpoint.pt", ckpt)
    said = f"trained in {other} up to step {stopped_at} per task .on another CPU"
    with pytest.warns(UserWarning, match=said):
        _train(_config(run), resume=True)
    runtimes = json.loads((run / "config.json").read_text())["runtimes"]
    stretches = [(r["from_step"], r["precision"]) for r in runtimes]
    assert stretches == [(0, other), (stopped_at, first["precision"])]


def test_a_run_killed_with_sigkill_resumes_to_the_uninterrupted_result(tmp_path):
    """A real SIGKILL of `python -m agents.train` between two checkpoints (nothing is flushed, no handler
    runs): the resume starts from the last checkpoint, drops what the killed run logged after it, and ends
    with the records and logs of a run left alone."""
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "care-toy", "--steps-per-task", "200", "--seed", "2"]
    argv += ["--eval-every", "100", "--eval-episodes", "2", "--checkpoint-every", "100"]
    argv += ["--goals", "resample"]
    argv += ["--no-progress", "--no-interpret", "--no-tensorboard", *[a for o in TINY for a in ("--set", o)]]
    train = [sys.executable, "-m", "agents.train", *argv]
    killed, alone = tmp_path / "killed", tmp_path / "alone"
    proc = subprocess.Popen([*train, "--run-dir", str(killed)], stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while (latest_step(killed) or 0) < 150 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    kept = load_checkpoint(killed)["counters"]["step"]
    assert kept == 100 and latest_step(killed) > kept  # it had logged past its last checkpoint

    resume = [sys.executable, "-m", "agents.train", "--resume", str(killed), "--no-progress"]
    assert subprocess.run(resume, stdout=subprocess.DEVNULL).returncode == 0
    assert subprocess.run([*train, "--run-dir", str(alone)], stdout=subprocess.DEVNULL).returncode == 0
    a, b = (json.loads((run / "eval-all.json").read_text()) for run in (killed, alone))
    assert a["tasks"] == b["tasks"] and a["time_series"] == b["time_series"]

    def episodes(run):  # train.csv without its timing columns
        timing = ("wall_s", "env_steps_per_s", "updates_per_s")
        rows = csv.DictReader((run / "train.csv").read_text().splitlines())
        return [{k: v for k, v in r.items() if k not in timing} for r in rows]

    assert episodes(killed) == episodes(alone) and len(episodes(alone)) == 4  # each episode once, same losses
