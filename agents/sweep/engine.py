"""Running a sweep's cells on Ray: locally by default, or on a cluster given by its address.

Each cell is a Ray task that runs ``python -m agents.train`` in a subprocess (its own session, so a
terminal's Ctrl-C reaches only the sweep) with ``cpus_per_cell`` torch, OpenMP and MKL threads, its output
appended to the cell's ``cell.log``, and ``cell.json`` written when it starts and ends. The task decides
at the moment it runs, holding the cell folder's lock (which the trainer takes over), whether to start or
resume (a checkpoint in the folder means resume), so a task that Ray re-runs after a lost worker or node
continues from the last checkpoint, and a folder that another process writes is left alone. With
``batch_seeds`` a task runs a group of cells that differ only in their seed (:mod:`agents.sweep.batch`)
in one ``--seeds`` trainer, deciding each cell in the same way, holding every cell folder's lock.

The trainer gets SIGHUP when the worker that started it dies (a parent-death signal) and stops at the end
of its episode with a checkpoint, so a killed driver or a lost node costs at most that episode. A local
Ray is started so that it does not SIGKILL the trainer first (:data:`LOCAL_RAY_CONFIG`), and with a
reaper (:mod:`agents.sweep.reaper`) that stops what Ray would leave running after a killed driver.

Stopping: the first Ctrl-C or SIGTERM cancels every task; a running task then sends SIGTERM to its
trainer, which finishes its episode, writes its checkpoint and exits (status ``stopped``); the sweep
waits for all of them. A second signal aborts the sweep at once (the trainers still finish their episode
and checkpoint as their workers die). A cell that fails does not stop the others.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import time
import types
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from tqdm.auto import tqdm

import bcmdp
from agents.checkpoint import CHECKPOINT_NAME, CheckpointError
from agents.run_folder import (
    CheckpointSummary,
    RunFolderInUse,
    RunLock,
    hand_over,
    lock_holder,
    read_summary,
    run_files,
)
from agents.sweep import reaper
from agents.sweep.batch import GROUP_LOG, group_spec, seed_groups
from agents.sweep.grid import Cell
from agents.sweep.results import recorded_run
from agents.sweep.state import (
    FAILED,
    FINISHED,
    LOG_FILE,
    RUNNING,
    STATE_FILE,
    STOP_EXIT_CODES,
    STOPPED,
    Plan,
    evaluation_under_way,
    latest_step,
    log_tail,
    made_by_sweep,
    not_ours,
    plan,
    read_state,
    write_state,
)
from agents.trainer import StopRequest
from bcmdp.io import write_target

LOCAL_RAY_CONFIG = {"kill_child_processes_on_worker_exit": False}
"""Ray kills a worker's child processes with SIGKILL when the worker exits (its driver died, its node was
lost): a cell's trainer would lose the steps since its last checkpoint. Without that, the trainer gets
SIGHUP from its parent-death signal instead, finishes its episode and checkpoints. (A cluster's nodes
take it from their own configuration: docs/sweep.md.)"""
MAX_RETRIES = 2
"""Times Ray re-runs a cell whose worker died (each rerun resumes from the checkpoint)."""
POLL_S = 1.0
NOT_STARTED = "not started"


class SweepError(RuntimeError):
    """The sweep cannot run (no Ray, a cell larger than the cluster); the message names the fix."""


# -- one cell, in a Ray worker ------------------------------------------------------------------------


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the trainer's process, before exec: SIGHUP it when the worker that started it dies (Linux; the
    function is looked up before the fork, so the child only calls it). The trainer stops at the end of
    its episode with a checkpoint; SIGHUP, unlike a second SIGTERM, never makes it abort, so the worker's
    own SIGTERM (sent when Ray stops the task) and its death count as one stop."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, signal.SIGHUP)


def _wait(proc: subprocess.Popen, signalled: bool = False) -> tuple[int, bool]:
    """Wait for the trainer; on the first interruption (the sweep cancelled the task) send it SIGTERM once,
    then keep waiting for its checkpoint. Returns its exit code and whether it was sent the signal."""
    while True:
        try:
            return proc.wait(timeout=POLL_S), signalled
        except subprocess.TimeoutExpired:
            continue
        except KeyboardInterrupt:
            if not signalled:
                proc.send_signal(signal.SIGTERM)
                signalled = True


def final_success(run_dir: Path) -> dict[str, float]:
    """``{split: final success}`` from the run's evaluation records."""
    out = {}
    for path in sorted(run_dir.glob("eval-*.json")):
        try:
            out[path.stem.removeprefix("eval-")] = float(
                json.loads(path.read_text())["overall"]["success_rate"]
            )
        except (OSError, ValueError, KeyError):
            continue
    return out


PREVIOUS_ATTEMPT_WAIT_S = 900.0
"""How long a rerun of a cell waits for the trainer of the same sweep's previous attempt to release the
folder (its worker died; it got SIGHUP and is finishing its episode and checkpoint)."""


def _node_id() -> str | None:
    """The Ray node this task runs on (None outside Ray)."""
    ray = sys.modules.get("ray")
    return ray.get_runtime_context().get_node_id() if ray is not None and ray.is_initialized() else None


def _lock_cell(run_dir: Path, spec: Mapping[str, Any]) -> RunLock:
    """The cell folder's lock (a :class:`RunFolderInUse` when another writer has it). When the holder is
    the trainer this sweep started for the cell in an attempt whose worker died, wait for it: it got its
    parent-death signal and is writing its checkpoint, which this attempt then resumes from."""
    try:
        return RunLock.acquire(run_dir)
    except RunFolderInUse:
        prior = read_state(run_dir) or {}
        holder = lock_holder(run_dir) or {}
        if not (
            prior.get("sweep") == spec["sweep"]
            and prior.get("status") == RUNNING
            and (holder.get("pid"), holder.get("host")) == (prior.get("pid"), prior.get("host"))
        ):
            raise
        return RunLock.acquire(run_dir, wait_s=PREVIOUS_ATTEMPT_WAIT_S)


def run_cell(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Run one cell to its end (or until cancelled) and return its ``cell.json`` state. Runs in a worker.

    Everything is decided when the task starts, holding the cell folder's lock, which the trainer then
    takes over: a folder another process writes is left alone (status ``running``, nothing touched); a
    finished run is not run again; a checkpoint is resumed; a folder with a run that no sweep started for
    this cell and no checkpoint is refused (nothing deleted)."""
    run_dir = Path(spec["run_dir"])
    try:
        lock = _lock_cell(run_dir, spec)
    except RunFolderInUse as busy:
        return {"cell": spec["name"], "status": RUNNING, "note": str(busy)}
    with lock:
        decision = _decide(spec, run_dir)
        if decision.state is not None:
            return decision.state
        return _run_locked(spec, run_dir, lock, decision)


@dataclass(frozen=True)
class Decision:
    """What a cell's task does, decided holding the cell folder's lock: ``start``, ``restart`` (start with
    ``--overwrite``: a run this sweep started, killed before its first checkpoint) or ``resume`` from the
    checkpoint at ``step``; or nothing, the cell's ``state`` (finished, or refused) being final."""

    action: str | None
    step: int = 0
    state: dict[str, Any] | None = None

    def argv(self, cell: Mapping[str, Any]) -> list[str]:
        """The trainer's arguments for this decision (``cell``: a :func:`cell_spec`)."""
        if self.action == "resume":
            return list(cell["resume_argv"])
        return [*cell["start_argv"], *(["--overwrite"] if self.action == "restart" else [])]


def _decide(cell: Mapping[str, Any], run_dir: Path) -> Decision:
    """The cell's :class:`Decision` (call it holding the folder's lock)."""
    write_target(run_dir / LOG_FILE)  # appended to: a FIFO or a folder there is refused up front
    write_target(run_dir / STATE_FILE)
    prior = read_state(run_dir) or {}
    try:
        summary: CheckpointSummary | None = read_summary(run_dir)
    except FileNotFoundError:
        summary = None
    except CheckpointError:  # resumed anyway: the trainer says what is wrong with it
        summary = None
    if summary is not None and summary.finished:
        return Decision(
            None,
            state={
                "cell": cell["name"],
                "status": FINISHED,
                "steps_per_task": summary.step,
                "success": final_success(run_dir),
                "note": "finished before this task started",
            },
        )
    if (run_dir / CHECKPOINT_NAME).is_file():
        return Decision("resume", step=summary.step if summary is not None else -1)
    if not run_files(run_dir):
        return Decision("start")
    if made_by_sweep(prior, cell["identity"]):
        return Decision("restart")
    error = not_ours(run_dir, cell["name"])
    return Decision(None, state={"cell": cell["name"], "status": FAILED, "exit_code": None, "error": error})


def _running_state(
    cell: Mapping[str, Any], prior: Mapping[str, Any], action: str, command: list[str]
) -> dict[str, Any]:
    """A cell's ``cell.json`` as its trainer starts (``cell``: its :func:`cell_spec`)."""
    return {
        "cell": cell["name"],
        "method": cell["method"],
        "identity": cell["identity"],
        "status": RUNNING,
        "action": "resume" if action == "resume" else "start",
        "attempt": int(prior.get("attempt", 0)) + 1,
        "command": command,
        "host": os.uname().nodename,
        "node": _node_id(),
        "sweep": cell["sweep"],
        "started": time.time(),
    }


def _start_trainer(
    command: list[str], log: Any, threads: int, cwd: Path, locks: Sequence[RunLock]
) -> subprocess.Popen:
    """The trainer's process: output to ``log``, ``threads`` threads, its own session, SIGHUP when its
    worker dies; it takes over the run folders' ``locks``."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "PYTHONUNBUFFERED": "1",
        **hand_over(locks),
    }
    return subprocess.Popen(
        command,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        cwd=cwd,
        start_new_session=True,
        preexec_fn=_die_with_parent,
        pass_fds=tuple(lock.fd for lock in locks),  # the trainer takes the folders' locks over
    )


def _ended_state(
    state: dict[str, Any],
    prior: Mapping[str, Any],
    run_dir: Path,
    rc: int,
    signalled: bool,
    wall: float,
    since: int,
) -> dict[str, Any]:
    """``state`` updated with how the trainer ended, written to the cell folder's ``cell.json``."""
    # a trainer stopped before it installed its handler (still starting) dies of the signal: no loss
    stopped = rc in STOP_EXIT_CODES or (signalled and rc == -signal.SIGTERM)
    state.update(
        status=FINISHED if rc == 0 else STOPPED if stopped else FAILED,
        exit_code=rc,
        ended=time.time(),
        wall_s=wall,
        total_wall_s=float(prior.get("total_wall_s", 0.0)) + wall,
        steps_per_task=latest_step(run_dir),
        success=final_success(run_dir),
        log_tail=log_tail(run_dir, since=since),
    )
    write_state(run_dir, state)
    return state


def _run_locked(spec: Mapping[str, Any], run_dir: Path, lock: RunLock, decision: Decision) -> dict[str, Any]:
    log = run_dir / LOG_FILE
    prior = read_state(run_dir) or {}
    command = [sys.executable, "-m", "agents.train", *decision.argv(spec)]
    offset = log.stat().st_size if log.exists() else 0
    state = _running_state(spec, prior, decision.action or "start", command)
    t0 = time.monotonic()
    with open(log, "ab") as fh:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        fh.write(
            f"\n=== {stamp} attempt {state['attempt']} on {state['host']}: {' '.join(command)}\n".encode()
        )
        fh.flush()
        proc = _start_trainer(command, fh, spec["threads"], run_dir, [lock])
        state["pid"] = proc.pid
        signalled = False
        try:
            write_state(run_dir, state)
        except KeyboardInterrupt:  # cancelled just as it started: the trainer still stops cleanly
            proc.send_signal(signal.SIGTERM)
            signalled = True
        rc, signalled = _wait(proc, signalled)
    return _ended_state(state, prior, run_dir, rc, signalled, time.monotonic() - t0, offset)


def run_seed_group(spec: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Run a group's seeds (:func:`agents.sweep.batch.group_spec`) in one trainer to their end (or until
    cancelled); returns each cell's ``cell.json`` state. Runs in a Ray worker.

    Each cell is decided as :func:`run_cell` decides it, holding its folder's lock: a folder in use is
    left alone, a finished one is not run again, one that holds another run is refused. The rest train
    together, their locks handed to the trainer; should they no longer agree on where to begin (all to
    start, or all to resume from one step), each part of them that does trains in turn."""
    locks: dict[str, RunLock] = {}
    out: dict[str, dict[str, Any]] = {}
    parts: dict[tuple[bool, int], list[tuple[Mapping[str, Any], Decision]]] = {}
    try:
        for cell in spec["cells"]:
            run_dir = Path(cell["run_dir"])
            try:
                locks[cell["name"]] = _lock_cell(run_dir, cell)
            except RunFolderInUse as busy:
                out[cell["name"]] = {"cell": cell["name"], "status": RUNNING, "note": str(busy)}
                continue
            decision = _decide(cell, run_dir)
            if decision.state is not None:
                out[cell["name"]] = decision.state
            else:
                resume = decision.action == "resume"
                parts.setdefault((resume, decision.step if resume else 0), []).append((cell, decision))
        for part in parts.values():
            states = _run_seeds(spec, part, [locks[cell["name"]] for cell, _ in part])
            out.update((cell["name"], state) for (cell, _), state in zip(part, states))
    finally:
        for lock in locks.values():
            lock.release()
    return [out[cell["name"]] for cell in spec["cells"]]


def _run_seeds(
    spec: Mapping[str, Any], part: Sequence[tuple[Mapping[str, Any], Decision]], locks: Sequence[RunLock]
) -> list[dict[str, Any]]:
    """Train the cells of ``part`` (decided alike) as one ``--seeds`` trainer; their ended states."""
    root = Path(spec["root"])
    seeds = ",".join(str(cell["seed"]) for cell, _ in part)
    if part[0][1].action == "resume":
        argv = [*spec["resume_argv"], "--seeds", seeds]
    else:
        restart = any(d.action == "restart" for _, d in part)
        argv = [*spec["start_argv"], "--seeds", seeds, *(["--overwrite"] if restart else [])]
    command = [sys.executable, "-m", "agents.train", *argv]
    log = root / GROUP_LOG
    offset = log.stat().st_size if log.exists() else 0
    names = [cell["name"] for cell, _ in part]
    priors, states = [], []
    for cell, decision in part:
        prior = read_state(Path(cell["run_dir"])) or {}
        priors.append(prior)
        state = _running_state(cell, prior, decision.action or "start", command)
        states.append({**state, "batched_with": names})
    t0 = time.monotonic()
    with open(log, "ab") as fh:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        fh.write(f"\n=== {stamp} on {os.uname().nodename}: {' '.join(command)}\n".encode())
        fh.flush()
        proc = _start_trainer(command, fh, spec["threads"], root, locks)
        signalled = False
        try:
            for state, (cell, _) in zip(states, part):
                state["pid"] = proc.pid
                write_state(Path(cell["run_dir"]), state)
        except KeyboardInterrupt:  # cancelled just as it started: the trainer still stops cleanly
            proc.send_signal(signal.SIGTERM)
            signalled = True
        rc, signalled = _wait(proc, signalled)
    wall = time.monotonic() - t0
    with open(log, "rb") as fh:
        fh.seek(offset)
        output = fh.read()
    ended = []
    for state, prior, (cell, _) in zip(states, priors, part):
        run_dir = Path(cell["run_dir"])
        with open(run_dir / LOG_FILE, "ab") as fh:
            fh.write(output)
        since = (run_dir / LOG_FILE).stat().st_size - len(output)
        ended.append(_ended_state(state, prior, run_dir, rc, signalled, wall, since))
    return ended


# -- the driver ---------------------------------------------------------------------------------------


def plan_cells(
    cells: Sequence[Cell], root: str | Path, retry_failed: bool = False, recorded: Sequence[str | Path] = ()
) -> list[Plan]:
    """Every cell's next action (checked up front: a folder holding another run is an error). A cell
    with nothing under ``root`` whose finished records are under one of the ``recorded`` folders
    (exported records, :func:`agents.sweep.results.recorded_run`) is skipped as ``recorded``."""
    root = Path(root).resolve()
    plans = [plan(cell, root, retry_failed) for cell in cells]
    for i, p in enumerate(plans):
        run = recorded_run(p.cell, recorded) if p.action == "start" and recorded else None
        if run is not None:
            plans[i] = Plan(p.cell, p.run_dir, "recorded", step=run.last_step, note=f"records in {run.path}")
    return plans


def cell_spec(p: Plan, cpus_per_cell: int, sweep_id: str) -> dict[str, Any]:
    """What :func:`run_cell` needs to run the cell of ``p`` (plain data, sent to a worker)."""
    return {
        "name": p.cell.name,
        "method": p.cell.method,
        "identity": p.cell.identity(),
        "run_dir": str(p.run_dir),
        "start_argv": p.cell.train_argv(p.run_dir, cpus_per_cell),
        "resume_argv": p.cell.resume_argv(p.run_dir),
        "threads": cpus_per_cell,
        "sweep": sweep_id,
    }


def n_tasks(cell: Cell) -> int:
    """Sub-envs (tasks) the cell trains on: env steps per vector step."""
    suite = bcmdp.suite_of(cell.env_id, task=dict(cell.train).get("task"))
    return len(suite.split(cell.split or suite.default_split))


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def describe_result(state: Mapping[str, Any]) -> str:
    """One line for a cell that ended: status, wall time, final success."""
    status = state.get("status", "?")
    text = status
    if "wall_s" in state:
        text += f" in {_duration(state['wall_s'])}"
    if state.get("steps_per_task") is not None:
        text += f" at step {state['steps_per_task']:,}"
    success = state.get("success") or {}
    if success:
        text += " (success " + ", ".join(f"{k} {v:.2f}" for k, v in success.items()) + ")"
    if status == FAILED:
        text += f", exit code {state.get('exit_code')}"
    return text


@dataclass
class Outcome:
    """What a sweep did: each cell's plan and, for the cells it ran, their final state."""

    plans: list[Plan]
    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    signum: int | None = None

    def status(self, p: Plan) -> str:
        if p.cell.name in self.results:
            return self.results[p.cell.name].get("status", FAILED)
        done = {"finished": FINISHED, "recorded": FINISHED, "failed": FAILED, "running": RUNNING}
        return done.get(p.action, NOT_STARTED)

    def failed(self) -> list[Plan]:
        return [p for p in self.plans if self.status(p) == FAILED]

    @property
    def exit_code(self) -> int:
        """0: every cell finished; 1: a cell failed; 3: cells left (running elsewhere); 128 + signal when
        stopped."""
        if self.signum is not None:
            return 128 + self.signum
        if self.failed():
            return 1
        return 0 if all(self.status(p) == FINISHED for p in self.plans) else 3


def _import_ray() -> types.ModuleType:
    try:
        import ray  # optional: the "sweep" extra
    except ImportError:
        raise SweepError(
            'the sweep runs its cells on Ray: pip install -e ".[sweep]" (or pip install ray)'
        ) from None
    return ray


def run_plans(
    plans: Sequence[Plan],
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_cell: int = 1,
    gpus_per_cell: float = 0,
    out: TextIO | None = None,
    progress: bool = True,
    on_start: Callable[[], None] | None = None,
    batch_seeds: bool = False,
) -> Outcome:
    """Run the cells whose plan says so, on Ray (a local instance unless ``address`` names a cluster, or
    the instance this process already joined), and report each as it ends. ``batch_seeds``: the cells
    that differ only in their seed train in one process each group (:mod:`agents.sweep.batch`)."""
    out = out or sys.stdout
    outcome = Outcome(list(plans))
    todo = [p for p in plans if p.runs]
    if not todo:
        return outcome
    ray = _import_ray()
    started_ray = not ray.is_initialized()
    guard = None
    if started_ray:
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        if address:
            ray.init(address=address, **kwargs)
        else:
            guard = reaper.start()  # the agents of a local Ray do not die with a killed driver
            try:
                ray.init(
                    address="local",
                    num_cpus=num_cpus or os.cpu_count(),
                    _system_config=LOCAL_RAY_CONFIG,
                    **kwargs,
                )
            except BaseException:
                reaper.stop(guard)
                raise
    sweep_id = uuid.uuid4().hex
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        gpus = ray.cluster_resources().get("GPU", 0)
        if cpus_per_cell > cpus or gpus_per_cell > gpus:
            raise SweepError(
                f"a cell asks for {cpus_per_cell} CPUs and {gpus_per_cell} GPUs; the Ray cluster has "
                f"{cpus:g} CPUs and {gpus:g} GPUs in all, so no cell could ever start"
            )
        remote, group_remote = ray.remote(run_cell), ray.remote(run_seed_group)
        resources = {
            "num_cpus": cpus_per_cell,
            "num_gpus": gpus_per_cell,
            "max_retries": MAX_RETRIES,
            "retry_exceptions": False,
        }
        refs: dict[Any, list[Plan]] = {}
        for unit in seed_groups(todo) if batch_seeds else [[p] for p in todo]:
            if len(unit) > 1:
                name = f"{unit[0].cell.name} +{len(unit) - 1} seeds"
                group = group_spec(unit, cpus_per_cell, [cell_spec(p, cpus_per_cell, sweep_id) for p in unit])
                refs[group_remote.options(name=name, **resources).remote(group)] = unit
            else:
                spec = cell_spec(unit[0], cpus_per_cell, sweep_id)
                refs[remote.options(name=unit[0].cell.name, **resources).remote(spec)] = unit
        if on_start is not None:
            on_start()
        _drive(ray, refs, outcome, out, progress)
    finally:
        if started_ray:
            ray.shutdown()
            reaper.stop(guard)
    return outcome


def _drive(
    ray: types.ModuleType, refs: dict[Any, list[Plan]], outcome: Outcome, out: TextIO, progress: bool
) -> None:
    """Wait for the tasks (each runs one cell or a group of seeds), printing a line per finished cell and
    a bar of env steps; handle signals."""
    plans = [p for unit in refs.values() for p in unit]
    tasks = {p.cell.name: n_tasks(p.cell) for p in plans}
    budget = sum(p.cell.steps_per_task * tasks[p.cell.name] for p in plans)
    done_steps = {p.cell.name: p.step for p in plans}
    bar = tqdm(
        total=budget,
        initial=sum(done_steps[n] * tasks[n] for n in done_steps),
        unit="env step",
        unit_scale=True,
        dynamic_ncols=True,
        disable=not progress,
        file=sys.stderr,
    )
    stop = StopRequest(says="every running cell finishes its episode and writes its checkpoint")
    stop.install()
    pending = list(refs)
    cancelled = False
    n_done = 0
    try:
        while pending:
            if stop.signum is not None and not cancelled:
                cancelled = True
                outcome.signum = stop.signum
                for ref in pending:
                    ray.cancel(ref)
            ready, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
            for ref in ready:
                for p, state in zip(refs[ref], _result(ray, ref, refs[ref])):
                    outcome.results[p.cell.name] = state
                    n_done += 1
                    if state.get("steps_per_task") is not None:
                        done_steps[p.cell.name] = state["steps_per_task"]
                    bar.write(f"[{n_done}/{len(plans)}] {p.cell.name}: {describe_result(state)}", file=out)
            for ref in pending:
                for p in refs[ref]:
                    step = latest_step(p.run_dir)
                    if step is not None:
                        done_steps[p.cell.name] = max(done_steps[p.cell.name], step)
            delta = min(budget, sum(done_steps[n] * tasks[n] for n in done_steps)) - bar.n
            if delta > 0:
                bar.update(delta)  # through update(), so the rate and the ETA follow
            running = [p for ref in pending for p in refs[ref]]
            status = "; ".join([f"{n_done}/{len(plans)} cells", *evaluating(running)])
            bar.set_postfix_str(status, refresh=True)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        bar.write("aborted: the cells' trainers checkpoint and stop as their workers end", file=out)
    finally:
        stop.uninstall()
        bar.close()


def evaluating(plans: Sequence[Plan]) -> list[str]:
    """``<cell>: evaluating <split> <done>/<episodes>`` for each of these cells whose trainer is in an
    evaluation (the env-step bar stands still meanwhile)."""
    out = []
    for p in plans:
        under_way = evaluation_under_way(p.run_dir)
        if under_way is not None:
            split, done, total = under_way
            out.append(f"{p.cell.name}: evaluating {split} {done}/{total if total else '?'}")
    return out


def _result(ray: types.ModuleType, ref: Any, unit: list[Plan]) -> list[dict[str, Any]]:
    """The states of a task's cells (one, or a group of seeds)."""
    try:
        result = ray.get(ref)
        return result if isinstance(result, list) else [result]
    except ray.exceptions.TaskCancelledError:
        return [{"cell": p.cell.name, "status": NOT_STARTED} for p in unit]
    except ray.exceptions.RayError as err:  # the task raised, or its worker died more than MAX_RETRIES times
        states = []
        for p in unit:
            state = read_state(p.run_dir) or {}
            state.update(
                cell=p.cell.name,
                status=FAILED,
                exit_code=None,
                error=f"{type(err).__name__}: {str(err).strip()[-2000:]}",
                log_tail=log_tail(p.run_dir),
            )
            if p.run_dir.is_dir():
                write_state(p.run_dir, state)
            states.append(state)
        return states


def summary(outcome: Outcome) -> str:
    """The closing lines: counts by status, and each failed cell with the tail of its log."""
    counts: dict[str, int] = {}
    for p in outcome.plans:
        counts[outcome.status(p)] = counts.get(outcome.status(p), 0) + 1
    lines = [f"{len(outcome.plans)} cells: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))]
    for p in outcome.failed():
        state = outcome.results.get(p.cell.name) or read_state(p.run_dir) or {}
        lines.append(
            f"FAILED {p.cell.name} (exit code {state.get('exit_code')}; log {p.run_dir / LOG_FILE}):"
        )
        if state.get("error"):
            lines.append("    " + state["error"].splitlines()[0])
        lines += ["    " + line for line in (state.get("log_tail") or "(no output)").splitlines()]
    if outcome.failed():
        lines.append("rerun the same command with --retry-failed to run the failed cells again")
    if outcome.signum is not None:
        lines.append("stopped: rerun the same command to resume every unfinished cell from its checkpoint")
    return "\n".join(lines)
