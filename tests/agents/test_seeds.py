"""Seeds as one batch (agents.seeds, agents.batched): K seeds trained together equal K runs alone, one run
folder each; a K-seed run resumes exactly; what cannot be batched is refused in one line."""

from __future__ import annotations

import json
import os
import pickle
import signal

import gymnasium as gym
import numpy as np
import pytest
import torch

import bcmdp  # noqa: F401
from agents.baselines.pcgrad import PCGrad
from agents.batched import SeedBatch, SeedBatchError, batch_refusal
from agents.checkpoint import load_checkpoint
from agents.common.buffer import ReplayBuffer
from agents.policy import load_agent
from agents.registry import PRESETS, RELEASED_CARE, make_agent
from agents.sac.parts import GradientRule, MeanGradient
from agents.seeds import SeedTrainer, parse_seeds
from agents.train import main
from agents.trainer import Trainer
from tests._runs import tiny_config

TINY = (
    "hidden_dim=32",
    "hidden_layers=1",
    "batch_per_task=8",
    "init_steps=40",
    "buffer_capacity=12000",
    "num_threads=1",
)

RTOL, ATOL = 1e-4, 1e-6
"""How far a seed trained in the batch may be from the same seed trained alone, relative and absolute.
On the CPU the batch runs each seed's matrix products, Adam and Polyak steps on the seed's own tensors
(agents.batched), so most runs are equal bit for bit: on an EPYC, care-toy's seeds 0 and 1 over all
~110 updates of the run below, seed 2 up to update 41, and every toy method over 5 updates.
What remains is the CPU matmul library rounding one product of a seed differently now and then (its
result depends on the operands' memory layout, which a slice of the stacked tensors cannot always
reproduce; sac-te's task-encoder products, for one): about one float32 ulp, which training then
carries on. Measured here: at most 4e-6 relative in any per-update metric and 2e-7 absolute in any
parameter; the bounds leave 25x room for other CPUs' kernels. A real mismatch (another seed's batch,
noise or temperature) moves them by 1e-2 or more: sharing seed 0's noise generator fails this test."""


def _config(run_dir, extra=(), **kw):
    base: dict = dict(
        agent="care-toy",
        steps_per_task=150,
        eval_every=100,
        eval_episodes=2,
        checkpoint_every=100,
        goals="resample",
    )
    base.update(kw)
    overrides = TINY + (("n_experts=2",) if base["agent"].startswith("care") else ()) + tuple(extra)
    return tiny_config(run_dir, **{**base, "agent_overrides": overrides})


def _alone(cfg):
    log: list[tuple[int, dict[str, float]]] = []
    trainer = Trainer(
        cfg, quiet=True, on_update=lambda step, m: log.append((step, {k: float(v) for k, v in m.items()}))
    )
    try:
        trainer.run()
    finally:
        trainer.close()
    return log, trainer


def _together(cfgs, resume=False, stop_after_steps=None, seed_envs="sync"):
    logs: list[list[tuple[int, dict[str, float]]]] = [[] for _ in cfgs]

    def hook(k, step, metrics):
        logs[k].append((step, {name: float(v) for name, v in metrics.items()}))

    batch = SeedTrainer(
        cfgs,
        resume=resume,
        stop_after_steps=stop_after_steps,
        on_update=hook,
        quiet=True,
        seed_envs=seed_envs,
    )
    try:
        summaries = batch.run()
    finally:
        batch.close()
    return logs, batch, summaries


def _evaluations(trainer):
    return {
        split: [
            (step, [t["successes"] for t in rec["tasks"]], rec["overall"]["mean_return"])
            for step, rec in evals
        ]
        for split, evals in trainer.evaluations.items()
    }


def test_parse_seeds_reads_ranges_and_lists_and_refuses_the_rest():
    assert parse_seeds("0-9") == tuple(range(10))
    assert parse_seeds("0,3,5") == (0, 3, 5)
    assert parse_seeds("0-2,7") == (0, 1, 2, 7)
    for bad in ("", "3-1", "a", "0,0", "-1", "1-"):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad)


@pytest.mark.parametrize("agent", ["care-toy", "sac-single-toy", "pcgrad-toy"])
def test_three_seeds_together_train_as_three_alone(tmp_path, agent):
    seeds = (0, 1, 2)
    alone = [_alone(_config(tmp_path / f"alone{s}", seed=s, agent=agent)) for s in seeds]
    logs, batch, _ = _together([_config(tmp_path / "batch" / f"s{s}", seed=s, agent=agent) for s in seeds])
    for k, (log, trainer) in enumerate(alone):
        mine = batch.trainers[k]
        assert [s for s, _ in logs[k]] == [s for s, _ in log] and len(log) > 100
        for (step, a), (_, b) in zip(log, logs[k]):
            assert a.keys() == b.keys()
            np.testing.assert_allclose(
                [b[n] for n in a], [a[n] for n in a], rtol=RTOL, atol=ATOL, err_msg=f"step {step}"
            )
        ours, theirs = mine.agent.state_dict(), trainer.agent.state_dict()
        for name, value in theirs["nets"].items():
            torch.testing.assert_close(ours["nets"][name], value, rtol=RTOL, atol=ATOL)
        torch.testing.assert_close(ours["log_alpha"], theirs["log_alpha"], rtol=RTOL, atol=ATOL)
        # the same env streams, exploration and sampling: the same transitions in the same slots
        np.testing.assert_array_equal(mine.buffer.size, trainer.buffer.size)
        np.testing.assert_allclose(mine.buffer.state, trainer.buffer.state, rtol=RTOL, atol=ATOL)
        a, b = _evaluations(trainer), _evaluations(mine)
        assert [(s, c) for s, c, _ in b["all"]] == [(s, c) for s, c, _ in a["all"]]
        np.testing.assert_allclose([r for *_, r in b["all"]], [r for *_, r in a["all"]], rtol=RTOL)
        # evaluation workers get the seed's agent as a standalone copy, acting as the seed does
        copy = pickle.loads(pickle.dumps(mine.agent))
        obs, _ = gym.make_vec("bcmdp/Toy-v0").reset(seed=9)
        np.testing.assert_array_equal(
            copy.act(obs, deterministic=True), mine.agent.act(obs, deterministic=True)
        )
        # a seed's run folder is a run: the same files, and its checkpoint loads as that seed's agent
        names = lambda d: sorted(p.name for p in d.iterdir())  # noqa: E731
        assert names(mine.run_dir) == names(trainer.run_dir)
        loaded, _ = load_agent(mine.run_dir)
        for name, value in loaded.nets.state_dict().items():
            torch.testing.assert_close(value, ours["nets"][name], rtol=0, atol=0)


@pytest.mark.parametrize("agent", ["care-toy", "pcgrad-toy"])
def test_a_three_seed_run_resumes_exactly(tmp_path, agent):
    cfgs = lambda root: [_config(root / f"s{s}", seed=s, agent=agent) for s in (4, 5, 6)]  # noqa: E731
    full_logs, full, _ = _together(cfgs(tmp_path / "full"))
    part_logs, part, summaries = _together(cfgs(tmp_path / "split"), stop_after_steps=100)
    assert all(s["stopped_early"] for s in summaries) and part.trainers[0].step == 100
    rest_logs, resumed, _ = _together(cfgs(tmp_path / "split"), resume=True)
    for k in range(3):
        assert part_logs[k] + rest_logs[k] == full_logs[k]
        a, b = full.trainers[k].agent.state_dict(), resumed.trainers[k].agent.state_dict()
        for name, value in a["nets"].items():
            torch.testing.assert_close(b["nets"][name], value, rtol=0, atol=0)
        for name, opt in a["optimizers"].items():
            for pid, st in opt["state"].items():
                torch.testing.assert_close(
                    b["optimizers"][name]["state"][pid]["exp_avg_sq"], st["exp_avg_sq"], rtol=0, atol=0
                )
        assert _evaluations(full.trainers[k]) == _evaluations(resumed.trainers[k])


def test_seed_envs_in_processes_step_as_in_this_process(tmp_path):
    cfgs = lambda root: [_config(root / f"s{s}", seed=s, agent="sac-toy", steps_per_task=100) for s in (0, 1)]  # noqa: E731
    here_logs, here, _ = _together(cfgs(tmp_path / "sync"))
    there_logs, there, _ = _together(cfgs(tmp_path / "async"), seed_envs="async")
    assert all(type(t.envs._env).__name__ == "EnvProcess" for t in there.trainers)
    assert there_logs == here_logs and len(here_logs[0]) > 50
    for a, b in zip(here.trainers, there.trainers):
        assert _evaluations(a) == _evaluations(b)
        np.testing.assert_array_equal(a.buffer.state, b.buffer.state)


def test_the_cli_trains_seeds_into_one_folder_each_and_resumes_them(tmp_path, capsys):
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "sac-toy", "--steps-per-task", "50", "--eval-every", "0"]
    argv += ["--eval-episodes", "1", "--no-progress", "--no-tensorboard", "--no-interpret"]
    argv += [x for f in TINY for x in ("--set", f)] + ["--run-dir", str(tmp_path / "r")]
    assert main([*argv, "--seeds", "0,3"]) == 0
    assert json.loads((tmp_path / "r" / "seeds.json").read_text()) == {
        "seeds": [0, 3],
        "run_dirs": ["s0", "s3"],
    }
    for seed in (0, 3):
        saved = json.loads((tmp_path / "r" / f"s{seed}" / "config.json").read_text())["train"]
        assert saved["seed"] == seed and saved["run_dir"] == str(tmp_path / "r" / f"s{seed}")
    capsys.readouterr()
    assert main(["--resume", str(tmp_path / "r"), "--steps-per-task", "100", "--no-progress"]) == 0
    for seed in (0, 3):
        assert load_checkpoint(tmp_path / "r" / f"s{seed}")["counters"]["step"] == 100


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--seeds", "0,0"], "names a seed twice"),
        (["--seeds", "0-1", "--seed", "4"], "either --seed"),
        (["--seeds", "0-1", "--agent", "pcgrad-toy", "--set", "batch_sampling=uniform"], "batch_sampling"),
    ],
)
def test_the_cli_refuses_what_it_cannot_batch_in_one_line(tmp_path, capsys, extra, says):
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "sac-toy", "--steps-per-task", "50", "--no-progress"]
    assert main([*argv, "--run-dir", str(tmp_path / "r"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1 and err.startswith("error: ")


def test_a_refused_seeds_run_leaves_no_run_folders_behind(tmp_path, capsys):
    """A method that cannot batch is refused once every seed's trainer is built (their folders locked,
    their logs opened): what the attempt made is taken back, and a folder that was there keeps what it
    held, so the same command with another method starts cleanly."""
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "pcgrad-toy", "--steps-per-task", "50", "--no-progress"]
    argv += ["--set", "batch_sampling=uniform"]  # PCGrad's task groups need stratified batches
    fresh = tmp_path / "new" / "runs"
    assert main([*argv, "--seeds", "0-1", "--run-dir", str(fresh)]) == 2
    assert not (tmp_path / "new").exists()
    there = tmp_path / "there"
    (there / "s1").mkdir(parents=True)
    (there / "notes.txt").write_text("mine")
    assert main([*argv, "--seeds", "0-2", "--run-dir", str(there)]) == 2
    assert sorted(p.relative_to(there).as_posix() for p in there.rglob("*")) == ["notes.txt", "s1"]
    assert "batch_sampling=per_task" in capsys.readouterr().err
    assert main([*argv[:3], "sac-toy", *argv[4:], "--seeds", "0-1", "--run-dir", str(there)]) == 0
    # refused before any folder is claimed: --overwrite deletes nothing of the runs there
    runs = {p: p.read_bytes() for p in there.rglob("*") if p.is_file()}
    assert main([*argv, "--seeds", "0-1", "--run-dir", str(there), "--overwrite"]) == 2
    assert {p: p.read_bytes() for p in there.rglob("*") if p.is_file()} == runs


def test_a_method_that_cannot_batch_is_refused_before_training(tmp_path):
    uniform = ("batch_sampling=uniform",)
    with pytest.raises(SeedBatchError, match="pcgrad needs batch_sampling=per_task, with --seeds or alone"):
        SeedTrainer(
            [_config(tmp_path / f"s{s}", uniform, seed=s, agent="pcgrad-toy") for s in (0, 1)], quiet=True
        )


class _Projection(GradientRule):
    """A rule that is neither one objective's gradient nor a weighting of per-task gradients."""

    def backward(self, loss):
        raise NotImplementedError


def test_a_gradient_rule_the_batch_cannot_share_is_refused_with_the_fix():
    refusal = batch_refusal(PRESETS["sac-toy"], _Projection())
    assert refusal is not None and "_Projection" in refusal.why and "without --seeds" in refusal.fix
    for rule in (MeanGradient(), PCGrad()):
        assert batch_refusal(PRESETS["sac-toy"], rule) is None


@pytest.mark.slow
def test_two_seeds_together_train_as_two_alone_on_mt10(tmp_path):
    kw = dict(
        env_id="bcmdp/MT10-v0",
        agent="sac-notask-mt10",
        steps_per_task=40,
        max_episode_steps=20,
        eval_every=0,
        eval_episodes=1,
        checkpoint_every=1000,
        agent_overrides=("hidden_dim=64", "batch_per_task=16", "init_steps=20", "num_threads=1"),
    )
    alone = [_alone(tiny_config(tmp_path / f"alone{s}", seed=s, **kw)) for s in (0, 1)]
    logs, batch, _ = _together([tiny_config(tmp_path / "b" / f"s{s}", seed=s, **kw) for s in (0, 1)])
    for k, (log, trainer) in enumerate(alone):
        assert len(log) == len(logs[k]) > 10
        for (step, a), (_, b) in zip(log, logs[k]):
            np.testing.assert_allclose(
                [b[n] for n in a], [a[n] for n in a], rtol=RTOL, atol=ATOL, err_msg=f"step {step}"
            )
        for name, value in trainer.agent.state_dict()["nets"].items():
            torch.testing.assert_close(
                batch.trainers[k].agent.state_dict()["nets"][name], value, rtol=RTOL, atol=ATOL
            )
        a, b = _evaluations(trainer), _evaluations(batch.trainers[k])
        assert [(s, c) for s, c, _ in b["all"]] == [(s, c) for s, c, _ in a["all"]]
        np.testing.assert_allclose([r for *_, r in b["all"]], [r for *_, r in a["all"]], rtol=RTOL)


TOY_PRESETS = sorted(name for name in PRESETS if name.endswith("-toy"))


def _toy_agents_and_buffers(preset, seeds, **overrides):
    """Each seed's agent built twice (to train alone and in a batch), its replay buffer of 10 random steps
    and its first observation, on the toy suite."""
    env = gym.make_vec("bcmdp/Toy-v0")
    spaces_ = (env.single_observation_space, env.single_action_space)
    alone = [make_agent(preset, *spaces_, device="cpu", seed=s, num_threads=1, **overrides) for s in seeds]
    together = [make_agent(preset, *spaces_, device="cpu", seed=s, num_threads=1, **overrides) for s in seeds]
    buffers, obs = [], []
    for s in seeds:
        buf = ReplayBuffer(*spaces_, capacity=2400)
        o, _ = env.reset(seed=s)
        obs.append(o)
        for t in range(10):
            a = (
                np.random.default_rng([s, t])
                .uniform(-1, 1, (env.num_envs, *spaces_[1].shape))
                .astype(np.float32)
            )
            o2, r, term, _, _ = env.step(a)
            buf.add(o, a, r, o2, term)
            o = o2
        buffers.append(buf)
    env.close()
    return alone, together, buffers, obs


def _batches(buffers, update, config):
    return [
        b.sample(np.random.default_rng([s, update]), 8, config.batch_sampling == "per_task")
        for s, b in enumerate(buffers)
    ]


WITH_RELEASED_CARE = [pytest.param(p, {}, id=p) for p in TOY_PRESETS] + [
    pytest.param("care-toy", RELEASED_CARE, id="care-toy+released-switches")
]
"""Every toy method, and CARE with the released code's switches (care-mtrl's, which has no toy preset:
its context encoder is shared by the encoder and its target)."""


@pytest.mark.parametrize("preset, overrides", WITH_RELEASED_CARE)
def test_every_method_updates_and_acts_as_its_seeds_alone(preset, overrides):
    """Each method of the registry, and CARE with the released code's switches: two seeds' batched
    updates on the CPU path (PCGrad's: each seed's own update on its views of the stacked tensors) and
    their vmapped exploration (the GPU's, run here on the CPU) against each seed's own."""
    alone, together, buffers, obs = _toy_agents_and_buffers(preset, (0, 1), **overrides)
    batch = SeedBatch(together)
    for u in range(3):
        batches = _batches(buffers, u, alone[0].config)
        theirs = [agent.update(b) for agent, b in zip(alone, batches)]
        ours = batch.update(batches)
        for a, b in zip(theirs, ours):
            assert a.keys() == b.keys()
            torch.testing.assert_close(
                torch.stack(list(b.values())), torch.stack(list(a.values())), rtol=RTOL, atol=ATOL
            )
    for k in (0, 1):
        for name, value in alone[k].state_dict()["nets"].items():
            torch.testing.assert_close(together[k].state_dict()["nets"][name], value, rtol=RTOL, atol=ATOL)
    batch.vmapped_act = True
    acts = batch.act(obs)
    for k in (0, 1):
        np.testing.assert_allclose(acts[k], alone[k].act(obs[k]), rtol=RTOL, atol=ATOL)


STACKED_RTOL, STACKED_ATOL = 1e-4, 1e-5
"""How far a seed of the stacked path (the GPU's: one batched product over all seeds, one Adam and one
Polyak step over the stacked tensors) may be from the seed alone after 5 updates. A batched product sums
in another order than a seed's own, so each product differs by a few float32 ulps (about 1e-7
relative), which 5 Adam steps carry into the parameters. Measured on the Zen 3 EPYC over the 13 toy
methods (PCGrad's nested per-task gradients included) and CARE with the released switches, 3 seeds: at
most 9.5e-7 absolute in any loss or metric (9.5e-6 relative, released-switch CARE; 2.4e-7 for the
rest) and 3.2e-6 absolute in any parameter; the bounds leave 3x room or more. Training one seed on
another seed's batch (the control below) moves them by far more."""


@pytest.mark.parametrize("preset, overrides", WITH_RELEASED_CARE)
def test_the_stacked_gpu_path_run_on_the_cpu_matches_three_seeds_alone(preset, overrides):
    """``SeedBatch(each_seed=False)`` forces on the CPU what a GPU runs (products, Adam and Polyak steps
    over the stacked tensors, exploration in one vmapped forward): three seeds' losses, metrics and
    parameters after 5 updates, and their actions, against each seed trained alone."""
    seeds = (0, 1, 2)
    alone, together, buffers, obs = _toy_agents_and_buffers(preset, seeds, **overrides)
    batch = SeedBatch(together, each_seed=False)
    assert not batch.each_seed and batch.vmapped_act
    updates = [_batches(buffers, u, alone[0].config) for u in range(5)]
    for batches in updates:
        theirs = [agent.update(b) for agent, b in zip(alone, batches)]
        ours = batch.update(batches)
        for a, b in zip(theirs, ours):
            assert a.keys() == b.keys() and {"critic_loss", "actor_loss"} <= set(a)
            torch.testing.assert_close(
                torch.stack(list(b.values())),
                torch.stack(list(a.values())),
                rtol=STACKED_RTOL,
                atol=STACKED_ATOL,
            )
    for k in range(len(seeds)):
        for name, value in alone[k].state_dict()["nets"].items():
            torch.testing.assert_close(
                together[k].state_dict()["nets"][name], value, rtol=STACKED_RTOL, atol=STACKED_ATOL
            )
    acts = batch.act(obs)
    for k in range(len(seeds)):
        np.testing.assert_allclose(acts[k], alone[k].act(obs[k]), rtol=STACKED_RTOL, atol=STACKED_ATOL)
    # the control: seed 1 trained on seed 0's batches is outside the bounds
    control, _, _, _ = _toy_agents_and_buffers(preset, (1,), **overrides)
    for batches in updates:
        control[0].update(batches[0])
    with pytest.raises(AssertionError):
        for name, value in alone[1].state_dict()["nets"].items():
            torch.testing.assert_close(
                control[0].state_dict()["nets"][name], value, rtol=STACKED_RTOL, atol=STACKED_ATOL
            )


def test_ctrl_c_stops_every_seed_at_one_episode_boundary_with_its_checkpoint(tmp_path):
    cfgs = [_config(tmp_path / f"s{s}", seed=s, agent="sac-toy", steps_per_task=300) for s in (0, 1)]

    def interrupt(k, step, metrics):
        if k == 1 and step == 70:
            os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C, handled by the batch

    batch = SeedTrainer(cfgs, on_update=interrupt, quiet=True)
    try:
        summaries = batch.run()
    finally:
        batch.close()
    assert [s["stopped_early"] for s in summaries] == [True, True]
    assert [s["signal"] for s in summaries] == ["SIGINT", "SIGINT"]
    assert [load_checkpoint(c.run_dir)["counters"]["step"] for c in cfgs] == [100, 100]
