"""The sweep survives its parts dying: a killed driver leaves no Ray process behind and its trainers
checkpoint; on a multi-node Ray cluster (Ray's own ``ray.cluster_utils.Cluster``: a head and two worker
nodes in this machine) cells spread over the nodes, and the cell of a node that is removed mid-cell
continues from its checkpoint on another node and ends with the records of a run left alone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from agents.run_folder import read_summary
from agents.sweep import engine
from agents.sweep.grid import Grid, expand
from agents.sweep.state import FINISHED, LOG_FILE, RUNNING, latest_step, read_state
from tests._runs import CELL_AGENT, wait_for

ray = pytest.importorskip("ray")

TRAIN = {"eval_every": 100, "eval_episodes": 1, "checkpoint_every": 50, "goals": "resample"}
TRAIN |= {"interpret": False, "tensorboard": False}


def grid(seeds=(0, 1), steps: int = 400, **train) -> Grid:
    return Grid(
        presets=("care-toy",),
        seeds=tuple(seeds),
        env_ids=("bcmdp/Toy-v0",),
        steps_per_task=(steps,),
        train={**TRAIN, **train},
        overrides=CELL_AGENT,
    )


def alive(pid: int) -> bool:
    """Whether the process runs (a zombie waiting for its parent to reap it has ended)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text[text.rindex(")") + 2] != "Z"


def in_session(session: int) -> dict[int, str]:
    """``{pid: command}`` of the live processes of ``session``."""
    found = {}
    for entry in Path("/proc").iterdir():
        try:
            text = (entry / "stat").read_text()
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = text[text.rindex(")") + 2 :].split()
        if fields[0] != "Z" and int(fields[3]) == session:
            found[int(entry.name)] = command.strip()[:120] or text[: text.rindex(")") + 1]
    return found


def curves(run_dir: Path) -> dict:
    record = json.loads((run_dir / "eval-all.json").read_text())
    return {"time_series": record["time_series"], "tasks": record["tasks"]}


def test_a_killed_driver_leaves_no_ray_process_and_its_trainer_checkpoints(tmp_path):
    root = tmp_path / "sweep"
    (cell,) = expand([grid(seeds=(0,), steps=100_000, eval_every=0, checkpoint_every=10**6)])
    cell_dir = root / cell.path
    argv = ["--root", str(root), "--presets", "care-toy", "--seeds", "0", "--env-ids", "bcmdp/Toy-v0"]
    argv += ["--steps-per-task", "100000", "--num-cpus", "1", "--no-progress"]
    argv += [f"--train={k}={v}" for k, v in {**TRAIN, "eval_every": 0, "checkpoint_every": 10**6}.items()]
    argv += [f"--set={o}" for o in CELL_AGENT]
    with open(tmp_path / "driver.log", "w") as log:
        driver = subprocess.Popen(
            [sys.executable, "-m", "agents.sweep", *argv],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        wait_for(
            "the cell to train", lambda: (latest_step(cell_dir) or 0) >= 100 or driver.poll() is not None
        )
        assert driver.poll() is None, (tmp_path / "driver.log").read_text()
        state = read_state(cell_dir)
        assert state["status"] == RUNNING
        trainer = state["pid"]
        assert not (cell_dir / "checkpoint.pt").exists()  # none before it stops: checkpoint_every is huge

        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
        # left to themselves, Ray's dashboard and runtime-env agents give up about a minute later (63 s
        # measured); the sweep's reaper stops them at once
        try:
            wait_for("Ray's processes to end", lambda: not in_session(driver.pid), timeout=20)
        except AssertionError as err:
            raise AssertionError(f"{err}: {in_session(driver.pid)}") from None
        wait_for("the trainer to stop", lambda: not alive(trainer), timeout=120)
        summary = read_summary(cell_dir)  # it was told to stop, finished its episode and checkpointed
        assert summary.step == latest_step(cell_dir) >= 100
        log_text = (cell_dir / LOG_FILE).read_text()
        assert ": finishing this episode, then writing the checkpoint" in log_text
        assert "KeyboardInterrupt" not in log_text  # nothing made it abort
        (p,) = engine.plan_cells([cell], root)
        assert (p.action, p.step) == ("resume", summary.step)
    finally:
        if driver.poll() is None:
            driver.kill()
        for pid in in_session(driver.pid):  # whatever a failure left: only this test's processes
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow  # a three-node cluster, three cells' training one after another on two cores: ~2 minutes
def test_cells_spread_over_nodes_and_a_lost_nodes_cell_continues_on_another(tmp_path, monkeypatch):
    from ray.cluster_utils import Cluster

    monkeypatch.setenv("RAY_kill_child_processes_on_worker_exit", "0")  # as docs/sweep.md asks of every node
    if ray.is_initialized():
        ray.shutdown()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0}, enable_token_auth=False)
    try:
        workers = [cluster.add_node(num_cpus=1) for _ in range(2)]
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False)
        cells = expand([grid()])
        root = tmp_path / "sweep"
        plans = engine.plan_cells(cells, root)
        outcome: list[engine.Outcome] = []
        driver = threading.Thread(target=lambda: outcome.append(engine.run_plans(plans, progress=False)))
        driver.start()

        dirs = [root / c.path for c in cells]
        wait_for("both cells to train", lambda: all((latest_step(d) or 0) >= 150 for d in dirs))
        first = [read_state(d) for d in dirs]
        nodes = {w.node_id: w for w in workers}
        assert {s["node"] for s in first} == set(nodes)  # one cell on each worker node
        lost = nodes[first[0]["node"]]
        cluster.remove_node(lost)  # mid-cell: its trainer is told to stop, and checkpoints

        driver.join(timeout=600)
        assert outcome and outcome[0].exit_code == 0, engine.summary(outcome[0]) if outcome else "no outcome"
        moved = read_state(dirs[0])
        assert (moved["status"], moved["attempt"], moved["action"]) == (FINISHED, 2, "resume")
        assert moved["node"] != first[0]["node"] and moved["node"] in nodes
        log = (dirs[0] / LOG_FILE).read_text()
        assert ": finishing this episode" in log and "resuming at step" in log
        assert read_state(dirs[1])["attempt"] == 1

        alone = tmp_path / "alone" / cells[0].path  # the same cell, left alone (run without Ray)
        assert engine.run_cell(engine.cell_spec(engine.Plan(cells[0], alone, "start"), 1, "x"))["status"] == (
            FINISHED
        )
        assert curves(dirs[0]) == curves(alone)
    finally:
        ray.shutdown()
        cluster.shutdown()
