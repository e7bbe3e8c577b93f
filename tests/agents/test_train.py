"""The trainer: CLI, run folder, logs, hyperparameter table, safe checkpoints, clear errors."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import bcmdp
from agents import checkpoint as ckpt
from agents.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from agents.common.config import apply_overrides, field_docs
from agents.registry import PRESETS, preset_for
from agents.run_log import CSVLog, hparam_table
from agents.train import main
from agents.trainer import TrainConfig
from tests._runs import tiny_config

TINY = [
    "--set", "hidden_dim=32",
    "--set", "hidden_layers=1",
    "--set", "batch_per_task=8",
    "--set", "init_steps=40",
    "--set", "n_experts=3",
    "--set", "buffer_capacity=12000",
    "--set", "num_threads=1",
]  # fmt: skip


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_cli_trains_a_zero_shot_toy_run_and_writes_the_run_folder(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["--env-id", "bcmdp/Toy-ZS-v0", "--agent", "care-toy", "--steps-per-task", "100"]
    argv += ["--eval-every", "50", "--eval-episodes", "2", "--run-dir", str(run), "--no-progress", *TINY]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "ReplayBuffer:" in out and "MiB" in out  # buffer memory printed at start
    assert "| care-toy | `n_experts` | 3 |" in out  # the hyperparameter table, with the override
    assert "Number k of state encoders" in out  # ... and the field's docstring

    for name in ("config.json", "hparams.md", "train.csv", "eval.csv", "checkpoint.pt", "evaluations.json"):
        assert (run / name).is_file(), name
    for name in ("attention.png", "similarity.png"):
        assert (run / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert any((run / "tb").iterdir())  # TensorBoard events

    train = _rows(run / "train.csv")
    assert [int(r["step"]) for r in train] == [50, 100]
    assert float(train[-1]["updates_per_s"]) > 0 and "critic_loss" in train[-1]
    evals = _rows(run / "eval.csv")
    assert [int(r["step"]) for r in evals] == [0, 50, 100]
    # zero-shot id: trained on "train", evaluated on the train tasks and the held-out ones
    held_out = bcmdp.get_suite("Toy-ZS").split("test")
    assert all(f"test/success/{t}" in evals[0] for t in held_out)
    assert "train/success" in evals[0]
    records = json.loads((run / "evaluations.json").read_text())
    assert records["test"]["time_series"]["steps_per_task"] == [0, 50, 100]
    assert [t["task"] for t in records["test"]["tasks"]] == list(held_out)

    data = torch.load(run / "checkpoint.pt", weights_only=True)  # safe to load
    assert data["format"] == ckpt.FORMAT and data["counters"]["step"] == 100
    assert isinstance(data["buffer"]["state"], torch.Tensor)
    assert json.loads(data["config"]["train"])["env_id"] == "bcmdp/Toy-ZS-v0"

    att = np.asarray(json.loads((run / "interpret.json").read_text())["attention"])
    assert att.shape == (12, 3)
    np.testing.assert_allclose(att.sum(1), 1.0, rtol=1e-5)


def test_corrupt_truncated_and_foreign_checkpoints_give_clear_errors(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", {"config": {}, "agent": {"w": np.ones(3, np.float32)}})
    assert load_checkpoint(good)["agent"]["w"].tolist() == [1.0, 1.0, 1.0]

    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "garbage.pt")
    raw = good.read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(tmp_path / "cut.pt")
    torch.save({"state_dict": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a bcmdp agents checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save({"format": ckpt.FORMAT, "format_version": 99, "config": {}, "agent": {}}, tmp_path / "new.pt")
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(tmp_path / "new.pt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "empty-run")
    (tmp_path / "empty-run").mkdir()
    with pytest.raises(FileNotFoundError, match="run folder has no checkpoint yet"):
        load_checkpoint(tmp_path / "empty-run")


def test_a_failed_checkpoint_write_leaves_the_previous_one(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "checkpoint.pt", {"config": {}, "agent": {"v": 1}})

    def broken_save(obj, fh):
        fh.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"config": {}, "agent": {"v": 2}})
    monkeypatch.undo()
    assert load_checkpoint(path)["agent"]["v"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary file left


class _Pickled:
    """Any class instance: torch.load(weights_only=True) must refuse to rebuild it."""


def test_pickled_objects_are_refused_by_the_loader(tmp_path):
    torch.save(
        {"format": ckpt.FORMAT, "format_version": 1, "config": {}, "agent": _Pickled()}, tmp_path / "x.pt"
    )
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "x.pt")


def test_agent_overrides_are_typed_and_unknown_fields_name_the_closest():
    cfg = apply_overrides(
        PRESETS["care-mt10"], ["bf16=true", "n_experts=4", "tau=0.01", "context_losses=critic", "top_k=2"]
    )
    assert (cfg.bf16, cfg.n_experts, cfg.tau, cfg.context_losses, cfg.top_k) == (
        True,
        4,
        0.01,
        ("critic",),
        2,
    )
    assert isinstance(cfg.tau, float)
    with pytest.raises(ValueError, match="Did you mean n_experts"):
        apply_overrides(PRESETS["care-mt10"], ["n_expert=4"])
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        apply_overrides(PRESETS["care-mt10"], ["bf16"])
    # every value is checked against the field's annotation before anything runs
    for bad, fragment in (
        ("batch_per_task=abc", "batch_per_task=abc: expected an integer"),
        ("batch_per_task=1.5", "expected an integer"),
        ("tau=fast", "expected a number"),
        ("bf16=maybe", "expected true or false"),
        ("actor_betas=0.9", "expected 2 comma-separated values"),
        ("top_k=two", "expected an integer"),
    ):
        with pytest.raises(ValueError, match=fragment):
            apply_overrides(PRESETS["care-mt10"], [bad])
    changed = apply_overrides(PRESETS["care-mt10"], ["top_k=none", "actor_betas=0.5,0.9"])
    assert changed.actor_betas == (0.5, 0.9) and changed.top_k is None


def test_care_and_sac_pick_the_paper_preset_for_the_suite():
    assert preset_for("care", bcmdp.get_suite("MT10")) == "care-mt10"
    assert preset_for("care", bcmdp.get_suite("MT50")) == "care-mt50"
    assert preset_for("sac", bcmdp.get_suite("MT10-ZS")) == "sac-mt10"
    assert preset_for("care", bcmdp.get_suite("Toy")) == "care-toy"
    assert PRESETS[preset_for("care", bcmdp.get_suite("MT10"))].n_experts == 6
    with pytest.raises(KeyError, match="care-mt10"):
        preset_for("care-mt1O", bcmdp.get_suite("MT10"))


def test_defaults_are_the_papers_and_help_shows_every_field(capsys, monkeypatch):
    cfg = TrainConfig().resolved(bcmdp.get_suite("MT10"))  # the experiment fills what is left at None
    assert (cfg.env_id, cfg.agent, cfg.steps_per_task, cfg.eval_every, cfg.eval_episodes) == (
        "bcmdp/MT10-v0",
        "care",
        2_000_000,
        10_000,
        5,
    )
    assert (cfg.max_episode_steps, cfg.goals, cfg.eval_protocol) == (150, "fixed", "care")
    paper = TrainConfig(experiment="paper").resolved(bcmdp.get_suite("MT10"))
    assert (paper.reward_version, paper.normalize_reward, paper.descriptions, paper.embedding_model) == (
        "v1",
        True,
        "mtrl",
        "mtrl-roberta",
    )
    assert paper.deviations() == {} and cfg.deviations() == {}
    mixed = TrainConfig(experiment="paper", descriptions="bcmdp").resolved(bcmdp.get_suite("MT10"))
    assert mixed.deviations() == {"descriptions": ("mtrl", "bcmdp")}
    monkeypatch.setenv("COLUMNS", "400")  # one help line per flag
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    docs = field_docs(TrainConfig)
    assert set(docs) >= {"env_id", "steps_per_task", "eval_every", "checkpoint_every"}
    for name in ("--env-id", "--steps-per-task", "--eval-every", "--resume", "--set", "--no-interpret"):
        assert name in text
    assert "paper: 10,000" in " ".join(text.split())
    table = hparam_table({"train": cfg})
    assert table.count("\n") == len(docs) + 1 - ("agent_overrides" not in docs)


def test_unknown_env_id_and_bad_resume_exit_with_a_message(tmp_path, capsys):
    assert main(["--env-id", "bcmdp/MT11-v0", "--no-progress"]) == 2
    assert "MT10" in capsys.readouterr().err
    assert main(["--resume", str(tmp_path)]) == 2
    assert "no checkpoint yet" in capsys.readouterr().err


def test_csv_log_grows_columns_and_truncates_after_a_step(tmp_path):
    log = CSVLog(tmp_path / "x.csv")
    log.write({"step": 1, "a": 0.5})
    log.write({"step": 2, "a": 0.25, "b": 3})
    log.write({"step": 3, "a": float("nan")})
    rows = _rows(tmp_path / "x.csv")
    assert [r["b"] for r in rows] == ["", "3", ""] and rows[2]["a"] == ""
    again = CSVLog(tmp_path / "x.csv")  # reopened by a resumed run
    assert again.truncate_after("step", 2) == 1
    assert [r["step"] for r in _rows(tmp_path / "x.csv")] == ["1", "2"]


def _script(name: str):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_script_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_care_reaches_90_percent_success_on_the_toy_suite(tmp_path):
    """scripts/learn_toy.py part a: CARE on bcmdp/Toy-v0, 1500 steps per task (a few minutes on 2 cores)."""
    result = _script("learn_toy").part_a(steps_per_task=1500, seed=0, eval_every=500, root=str(tmp_path))
    assert result["final"] >= 0.9, result


def test_cli_resume_extends_a_finished_run(tmp_path):
    run = tmp_path / "run"
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "care-toy", "--steps-per-task", "50", "--eval-every", "0"]
    assert main([*argv, "--run-dir", str(run), "--no-progress", "--no-interpret", *TINY]) == 0
    assert [r["step"] for r in _rows(run / "train.csv")] == ["50"]
    assert main(["--resume", str(run), "--steps-per-task=100", "--no-progress", "--no-interpret"]) == 0
    assert [r["step"] for r in _rows(run / "train.csv")] == ["50", "100"]
    data = load_checkpoint(run)
    assert data["counters"]["step"] == 100
    # the agent config came from the checkpoint, not from the preset's defaults
    assert json.loads(data["config"]["agent"])["hidden_dim"] == 32


def test_a_non_finite_transition_is_never_stored(tmp_path):
    from agents.trainer import NonFiniteTransition, Trainer

    trainer = Trainer(tiny_config(tmp_path / "run"), quiet=True)
    real_step = trainer.envs.step

    def blows_up_at_step_60(actions):  # the simulator of task 2 returns a NaN reward once
        obs, reward, terminated, truncated, info = real_step(actions)
        if trainer.step == 60:
            reward = reward.copy()
            reward[2] = np.nan
        return obs, reward, terminated, truncated, info

    trainer.envs.step = blows_up_at_step_60
    message = (
        r"non-finite reward \[nan\] for task 'reach-blue' at step 60 per task: the environment produced "
        r"it. Nothing of this step was stored; the last checkpoint \(step 50\) is intact"
    )
    with pytest.raises(NonFiniteTransition, match=message):
        trainer.run()
    trainer.close()
    assert trainer.buffer.size.tolist() == [60] * 12 and np.isfinite(trainer.buffer.reward).all()
    assert load_checkpoint(tmp_path / "run")["counters"]["step"] == 50


def test_diverged_networks_stop_the_run_before_the_env_steps(tmp_path):
    from agents.trainer import NonFiniteTransition, Trainer

    trainer = Trainer(tiny_config(tmp_path / "run"), quiet=True)
    with torch.no_grad():
        for p in trainer.agent.actor.parameters():
            p.fill_(float("nan"))
    with pytest.raises(NonFiniteTransition, match="non-finite action .* networks have diverged"):
        trainer.run()  # random actions for the 20 init steps, then the actor acts
    trainer.close()
    assert trainer.buffer.size.tolist() == [20] * 12


def test_the_run_is_checkpointed_before_anything_after_training_can_fail(tmp_path):
    from agents.trainer import Trainer

    run = tmp_path / "run"
    trainer = Trainer(tiny_config(run, steps_per_task=50, checkpoint_every=10**6), quiet=True)
    (run / "eval-all.json").mkdir()  # the final evaluation's record cannot be written there
    with pytest.raises(OSError):
        trainer.run()
    trainer.close()
    assert load_checkpoint(run)["counters"]["step"] == 50  # the training is not lost
    (run / "eval-all.json").rmdir()
    assert main(["--resume", str(run)]) == 0  # a resume runs the missing final evaluation
    assert json.loads((run / "eval-all.json").read_text())["time_series"]["steps_per_task"] == [50]


def test_the_summary_names_what_its_success_is_measured_on(tmp_path, capsys):
    argv = ["--env-id", "bcmdp/Toy-ZS-v0", "--agent", "care-toy", "--steps-per-task", "50"]
    argv += ["--eval-every", "0", "--eval-episodes", "1", "--run-dir", str(tmp_path / "r"), "--no-progress"]
    assert main([*argv, *TINY]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "on its training goals (the one goal per task that seed 0 fixes; protocol care" in out
    assert "on the held-out test tasks" in out
    assert f"bcmdp evaluate --policy {tmp_path / 'r'} --env bcmdp/Toy-ZS-v0 --protocol metaworld" in out
    summary = json.loads(out[out.index("{") : out.index("}") + 1])
    assert summary["success_goals"] == "training goals"


def test_a_sac_run_writes_no_meaningless_similarity_figure(tmp_path):
    run = tmp_path / "sac"
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "sac-toy", "--steps-per-task", "50", "--eval-every", "0"]
    argv += ["--eval-episodes", "1", "--run-dir", str(run), "--no-progress", "--no-tensorboard"]
    argv += ["--set", "hidden_dim=16", "--set", "init_steps=20", "--set", "batch_per_task=8"]
    assert main([*argv, "--set", "num_threads=1", "--set", "buffer_capacity=2400"]) == 0
    assert (run / "interpret.json").is_file()
    assert not (run / "similarity.png").exists() and not (run / "attention.png").exists()


def test_the_progress_bar_follows_each_evaluation_and_ends_on_the_final_one(tmp_path, capsys):
    """While it evaluates, the bar says which split and how many episodes are done; after the final
    evaluation its last line shows that evaluation's success (not the one before it)."""
    from agents.run_folder import PROGRESS_FILE
    from agents.trainer import Trainer

    run = tmp_path / "run"
    cfg = tiny_config(run, steps_per_task=100, eval_every=50, eval_episodes=2, progress=True)
    trainer = Trainer(cfg)
    summary = trainer.run()
    trainer.close()
    err = capsys.readouterr().err
    assert "evaluating=all" in err and "evaluating=all 12/24 episodes" in err
    final = err.rindex("evaluating=all 24/24 episodes")  # the final evaluation's last round
    after = err[final:].split("\r")[1:]  # the redraws after it
    assert after and all(f"eval_succ={summary['success']:.2f}" in line for line in after)
    assert "evaluating" not in after[-1]
    assert [int(r["step"]) for r in _rows(run / "eval.csv")] == [0, 50, 100]
    progress = json.loads((run / PROGRESS_FILE).read_text())
    assert progress == {"step": 100, "total_steps": 100, "evaluating": None}


def test_the_trainers_notices_are_plain_lines(tmp_path, capsys, monkeypatch):
    """A notice of the trainer's (here: TensorBoard missing, made so by hiding its module) prints as one
    line ``python -m agents.train: warning: ...`` rather than a Python warning with its source."""
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # `import` of it now fails
    argv = ["--env-id", "bcmdp/Toy-v0", "--agent", "care-toy", "--steps-per-task", "50", "--eval-every", "0"]
    argv += ["--eval-episodes", "1", "--run-dir", str(tmp_path / "r"), "--no-progress", "--no-interpret"]
    assert main([*argv, *TINY]) == 0
    err = capsys.readouterr().err.splitlines()
    assert "python -m agents.train: warning: tensorboard is not installed; logging to CSV only" in err
    assert not [line for line in err if "UserWarning" in line or "run_log.py" in line]


@pytest.mark.slow
def test_the_documented_metaworld_check_trains_and_its_numbers_move(tmp_path):
    """docs/training.md's "A Meta-World check in minutes", run as written: CARE on MT10 evaluates at
    steps 0, 300, ..., 1500, its policy changes between evaluations (the random phase ends at 150), its
    temperature falls and its critics' values rise (success is not asserted: at this budget it hinges on
    the CPU's rounding)."""
    doc = (Path(__file__).parents[2] / "docs" / "training.md").read_text()
    (command,) = [line for line in doc.splitlines() if "--run-dir runs/mt10-check" in line]
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, check=True, capture_output=True)
    run = tmp_path / "runs" / "mt10-check"
    evals = _rows(run / "eval.csv")
    assert [int(r["step"]) for r in evals] == [0, 300, 600, 900, 1200, 1500]
    returns = [float(r["all/return"]) for r in evals]
    assert all(a != b for a, b in zip(returns, returns[1:])), returns  # a new policy at every evaluation
    train = _rows(run / "train.csv")
    alpha = [float(r["alpha_mean"]) for r in train]
    q = [float(r["q_mean"]) for r in train if r.get("q_mean")]
    assert float(train[0]["updates_per_s"]) == 0 and all(float(r["updates_per_s"]) > 0 for r in train[1:])
    assert alpha == sorted(alpha, reverse=True) and alpha[-1] < 0.8 * alpha[0], alpha
    assert len(q) == len(train) - 1 and q[-1] > 2 * q[0], q
