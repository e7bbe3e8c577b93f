"""Run folders: one writer at a time (an OS lock the kernel releases), ``--overwrite`` deletes only a run,
"finished" means the final evaluation is on record, and a run is what its checkpoint says, whatever its
``config.json`` claims. Real trainers in real processes on the toy suite; the sweep's cells run through
:func:`agents.sweep.engine.run_cell` without Ray (what a Ray task runs)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from agents.checkpoint import CheckpointError
from agents.policy import RUN_LOADER
from agents.run_folder import (
    LOCK_FILE,
    RunFolderInUse,
    RunLock,
    lock_holder,
    read_summary,
)
from agents.sweep import engine
from agents.sweep.batch import group_spec
from agents.sweep.cli import main as sweep_main
from agents.sweep.grid import Grid, GridError, expand
from agents.sweep.results import ResultsError, adopt, find_runs
from agents.sweep.state import FAILED, FINISHED, RUNNING, plan, read_state
from agents.train import main as train_main
from agents.trainer import Trainer
from tests._runs import CELL_AGENT, TINY_AGENT, tiny_config, wait_for

TOY = ["--env-id", "bcmdp/Toy-v0", "--agent", "care-toy", "--eval-episodes", "1", "--checkpoint-every", "50"]
TOY += ["--no-interpret", "--no-tensorboard", "--no-progress", *[a for o in TINY_AGENT for a in ("--set", o)]]


def toy_argv(run_dir: Path, steps: int = 100, *extra: str) -> list[str]:
    return [*TOY, "--steps-per-task", str(steps), "--eval-every", "0", "--run-dir", str(run_dir), *extra]


def start_trainer(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "agents.train", *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)


def files_of(folder: Path) -> dict[str, int]:
    """Every entry under ``folder`` (but the lock file a writer may leave) with its inode: what a deletion
    or a replacement would change."""
    return {
        str(p.relative_to(folder)): p.lstat().st_ino for p in sorted(folder.rglob("*")) if p.name != LOCK_FILE
    }


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished tiny CARE toy run (100 steps per task, one evaluation at the end)."""
    run = tmp_path_factory.mktemp("runs") / "care-s0"
    assert train_main(toy_argv(run)) == 0
    return run


def copy_run(run: Path, where: Path) -> Path:
    shutil.copytree(run, where, ignore=shutil.ignore_patterns(LOCK_FILE))
    return where


# -- one writer per run folder -----------------------------------------------------------------------------


def test_a_second_writer_is_refused_while_a_trainer_runs_and_a_killed_one_leaves_no_lock(tmp_path, capsys):
    run = tmp_path / "run"
    first = start_trainer(toy_argv(run, 100_000))
    try:
        wait_for("the first trainer's checkpoint", lambda: (run / "checkpoint.pt").is_file())
        holder = lock_holder(run)
        assert holder is not None and holder["pid"] == first.pid and holder["host"] == socket.gethostname()
        before = files_of(run)
        expected = f"error: {run} is in use: pid {first.pid} on host {socket.gethostname()} ("
        for argv in (
            ["--resume", str(run), "--steps-per-task", "50"],  # a second resume
            toy_argv(run, 50, "--overwrite"),  # a new run told to replace it
        ):
            assert train_main(argv) == 2
            err = capsys.readouterr().err.strip().splitlines()[-1]  # after the resume's note of its change
            assert err.startswith(expected), err
            assert "one process writes a run folder at a time" in err
        with pytest.raises(RunFolderInUse):
            Trainer(tiny_config(run), resume=True, quiet=True)
        assert first.poll() is None  # still training, in a folder nobody else touched
        after = files_of(run)
        assert all(name in after for name in before if not name.startswith("."))  # temp files come and go
        assert after["config.json"] == before["config.json"]
    finally:
        kill(first)
    assert lock_holder(run) is None  # SIGKILL: the kernel released it
    step = read_summary(run).step
    assert train_main(["--resume", str(run), "--steps-per-task", str(step)]) == 0  # runs the final evaluation
    assert read_summary(run).finished


def test_a_sweep_cell_leaves_a_live_writer_alone_and_never_deletes_a_run_it_did_not_start(tmp_path):
    root = tmp_path / "sweep"
    train = {"eval_every": 0, "eval_episodes": 1, "checkpoint_every": 10**6, "interpret": False}
    grid = Grid(
        presets=("care-toy",),
        seeds=(0,),
        env_ids=("bcmdp/Toy-v0",),
        steps_per_task=(300,),
        train={**train, "tensorboard": False},
        overrides=CELL_AGENT,
    )
    (cell,) = expand([grid])
    folder = root / cell.path
    spec = engine.cell_spec(engine.Plan(cell, folder, "start"), 1, "a-sweep")
    hand = start_trainer(cell.train_argv(folder, 1))  # started by hand in the cell's folder
    try:
        wait_for("the hand-started run's log", lambda: (folder / "train.csv").is_file())
        os.kill(hand.pid, signal.SIGSTOP)  # it holds the lock, and writes nothing while we look
        before = files_of(folder)
        p = plan(cell, root)
        assert p.action == "running" and f"pid {hand.pid} on host" in p.note
        state = engine.run_cell(spec)  # the cell's task starts while it runs
        assert state["status"] == RUNNING and f"pid {hand.pid} on host" in state["note"]
        assert files_of(folder) == before and not (folder / "cell.json").exists()
    finally:
        kill(hand)

    # dead before its first checkpoint: nothing to resume, and not the sweep's to delete
    before = files_of(folder)
    with pytest.raises(GridError, match="that no sweep started for the cell .* the sweep deletes nothing"):
        plan(cell, root)
    state = engine.run_cell(spec)
    assert state["status"] == FAILED and "the sweep deletes nothing it did not make" in state["error"]
    assert files_of(folder) == before


def test_a_batched_seed_group_locks_each_seeds_folder_and_writes_what_a_single_cell_writes(tmp_path):
    """``--batch-seeds``: the group's task locks every seed's folder and hands the locks to one ``--seeds``
    trainer; a folder another process holds is left alone while the others train; each trained folder
    holds the files and config a cell run alone writes."""
    train = {"eval_every": 0, "eval_episodes": 1, "checkpoint_every": 50, "interpret": False}
    grid = Grid(
        presets=("care-toy",),
        seeds=(0, 1, 2),
        env_ids=("bcmdp/Toy-v0",),
        steps_per_task=(100,),
        train={**train, "tensorboard": False},
        overrides=CELL_AGENT,
    )
    cells = expand([grid])
    plans = engine.plan_cells(cells, tmp_path / "batched")
    group = group_spec(plans, 1, [engine.cell_spec(p, 1, "a-sweep") for p in plans])
    held = RunLock.acquire(plans[2].run_dir)  # another writer has seed 2's folder
    try:
        states = engine.run_seed_group(group)
    finally:
        held.release()
    assert [s["status"] for s in states] == [FINISHED, FINISHED, RUNNING], states
    assert states[0]["batched_with"] == [cells[0].name, cells[1].name] and "--seeds" in states[0]["command"]
    assert "is in use" in states[2]["note"] and files_of(plans[2].run_dir) == {}
    alone = engine.run_cell(engine.cell_spec(engine.plan_cells(cells[:1], tmp_path / "alone")[0], 1, "b"))
    assert alone["status"] == FINISHED
    single = tmp_path / "alone" / cells[0].path
    assert set(files_of(plans[0].run_dir)) == set(files_of(single))  # progress.json, records, cell files
    batched, solo = (json.loads((d / "config.json").read_text()) for d in (plans[0].run_dir, single))
    assert {k: v for k, v in batched["train"].items() if k != "run_dir"} == {
        k: v for k, v in solo["train"].items() if k != "run_dir"
    }
    assert (batched["preset"], batched["agent"]) == (solo["preset"], solo["agent"])
    assert all(read_summary(p.run_dir).finished for p in plans[:2]) and lock_holder(plans[0].run_dir) is None

    again = engine.run_seed_group(group)  # the finished seeds are not run again; seed 2 trains now
    assert [s["status"] for s in again] == [FINISHED, FINISHED, FINISHED]
    assert "finished before this task started" in again[0]["note"]
    assert again[2]["batched_with"] == [cells[2].name]
    assert read_summary(plans[2].run_dir).finished


# -- --overwrite deletes only a run ------------------------------------------------------------------------


def test_overwrite_refuses_a_folder_that_holds_no_run_and_deletes_only_a_runs_own_files(
    tmp_path, finished_run, capsys
):
    look_alike = tmp_path / "project"
    look_alike.mkdir()
    (look_alike / "config.json").write_text(json.dumps({"lr": 3e-4, "train": "my own settings"}))
    (look_alike / "videos").mkdir()
    (look_alike / "videos" / "talk.mp4").write_bytes(b"mine")
    (look_alike / "tb").mkdir()
    before = files_of(look_alike)
    assert train_main(toy_argv(look_alike, 50, "--overwrite")) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"error: {look_alike} holds config.json, tb, videos but no agents.train run (neither the trainer's "
        "config.json nor an agents checkpoint.pt): nothing was deleted. Choose another --run-dir, or move "
        "those files away"
    )
    assert files_of(look_alike) == before

    run = copy_run(finished_run, tmp_path / "run")
    (run / "notes.txt").write_text("what I tried")
    new_goals = run / "eval-new-goals.json"  # written by `bcmdp evaluate --out`, as the summary suggests
    new_goals.write_text("{}")
    assert train_main(toy_argv(run, 50)) == 2  # a run is there: --resume or --overwrite
    assert "already holds a run" in capsys.readouterr().err
    assert train_main(toy_argv(run, 50, "--overwrite")) == 0
    assert (run / "notes.txt").read_text() == "what I tried" and new_goals.read_text() == "{}"
    assert json.loads((run / "eval-all.json").read_text())["time_series"]["steps_per_task"] == [50]
    assert read_summary(run).step == 50


def test_a_special_file_at_a_run_files_name_is_refused_before_anything_starts(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    os.mkfifo(run / "checkpoint.pt")
    assert train_main(toy_argv(run, 50, "--overwrite")) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {run / 'checkpoint.pt'} is a named pipe (FIFO), not a regular file")
    assert [p.name for p in run.iterdir() if p.name != LOCK_FILE] == ["checkpoint.pt"]
    assert stat.S_ISFIFO(os.lstat(run / "checkpoint.pt").st_mode)


# -- finished = the final evaluation is on record ------------------------------------------------------------


def test_a_cell_killed_during_its_final_evaluation_resumes_and_runs_it(tmp_path):
    train = {"eval_every": 0, "eval_episodes": 40, "checkpoint_every": 50, "interpret": False}
    grid = Grid(
        presets=("care-toy",),
        seeds=(0,),
        env_ids=("bcmdp/Toy-v0",),
        steps_per_task=(100,),
        train={**train, "tensorboard": False, "goals": "resample"},
        overrides=CELL_AGENT,
    )
    (cell,) = expand([grid])
    root = tmp_path / "killed"
    folder = root / cell.path
    spec = engine.cell_spec(engine.Plan(cell, folder, "start"), 1, "a-sweep")
    result: dict = {}
    task = threading.Thread(target=lambda: result.update(engine.run_cell(spec)))
    task.start()

    def in_final_evaluation() -> bool:
        try:
            summary = read_summary(folder)
        except (FileNotFoundError, CheckpointError):
            return False
        return summary.step == summary.total_steps and not summary.finished

    wait_for("the checkpoint written before the final evaluation", in_final_evaluation)
    os.kill(read_state(folder)["pid"], signal.SIGKILL)
    task.join(timeout=120)
    assert result["status"] == FAILED and result["exit_code"] == -signal.SIGKILL
    assert not (folder / "eval-all.json").exists()  # the final evaluation is not on record

    assert plan(cell, root).action == "failed"  # not "finished"
    retry = plan(cell, root, retry_failed=True)
    assert (retry.action, retry.step) == ("resume", 100)
    assert engine.run_cell(spec)["status"] == FINISHED
    assert plan(cell, root).action == "finished"

    full = tmp_path / "full" / cell.path
    assert engine.run_cell(engine.cell_spec(engine.Plan(cell, full, "start"), 1, "b"))["status"] == FINISHED
    record, undisturbed = (json.loads((d / "eval-all.json").read_text()) for d in (folder, full))
    assert record["time_series"] == undisturbed["time_series"] and record["tasks"] == undisturbed["tasks"]


# -- a run is what its checkpoint says ---------------------------------------------------------------------


def relabel(run: Path, preset: str | None = None, **train) -> None:
    """Edit the run's config.json: its preset and TrainConfig fields."""
    config = json.loads((run / "config.json").read_text())
    config["preset"] = preset or config["preset"]
    config["train"].update(train)
    (run / "config.json").write_text(json.dumps(config))


def test_adopt_report_and_the_sweep_refuse_a_config_that_is_not_the_checkpoints(
    tmp_path, finished_run, capsys
):
    run = copy_run(finished_run, tmp_path / "copies" / "relabelled")
    relabel(run, "sac-toy", agent="sac-toy")
    said = (
        "config.json does not describe the run its checkpoint holds (preset: config.json 'sac-toy', "
        "checkpoint 'care-toy'"
    )
    with pytest.raises(ResultsError, match=said.replace("(", r"\(")):
        adopt(run, tmp_path / "sweep")
    assert not (tmp_path / "sweep").exists()
    assert sweep_main(["adopt", str(run), "--root", str(tmp_path / "sweep")]) == 2
    err = capsys.readouterr().err.strip()
    assert said in err and "Put the run's own config.json back" in err and "\n" not in err

    second = copy_run(finished_run, tmp_path / "copies" / "relabelled-s1")
    relabel(second, "sac-toy", agent="sac-toy", seed=1)
    with pytest.raises(ResultsError, match="does not describe the run its checkpoint holds"):
        find_runs(tmp_path / "copies")
    assert sweep_main(["report", str(tmp_path / "copies"), "--no-plots"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and said in err and "\n" not in err

    grid = Grid(
        presets=("care-toy",),
        seeds=(1,),
        env_ids=("bcmdp/Toy-v0",),
        steps_per_task=(100,),
        train={"eval_every": 0, "eval_episodes": 1},
        overrides=CELL_AGENT,
    )
    (cell,) = expand([grid])
    cell_dir = tmp_path / "sweep" / cell.path
    cell_dir.parent.mkdir(parents=True)
    copy_run(finished_run, cell_dir)
    relabel(cell_dir, seed=1)  # the cell's seed on the label of a seed-0 run
    with pytest.raises(GridError, match="seed: config.json 1, checkpoint 0"):
        plan(cell, tmp_path / "sweep")


def test_evaluate_takes_the_runs_settings_from_its_checkpoint_not_its_config(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    own = RUN_LOADER.defaults(str(run))
    relabel(run, seed=7, eval_episodes=9, goals="fixed")
    assert RUN_LOADER.defaults(str(run)) == own
    assert RUN_LOADER.defaults(str(run / "checkpoint.pt")) == own
    assert (own["seed"], own["episodes_per_task"]) == (0, 1)
