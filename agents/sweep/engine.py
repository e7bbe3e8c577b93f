"""Running a sweep's cells on Ray: locally by default, or on a cluster given by its address.

Each cell is a Ray task that runs ``python -m agents.train`` in a subprocess (its own session, so a
terminal's Ctrl-C reaches only the sweep) with ``cpus_per_cell`` torch, OpenMP and MKL threads, its output
appended to the cell's ``cell.log``, and ``cell.json`` written when it starts and ends. The task decides
at the moment it runs whether to start or resume (a checkpoint in the folder means resume), so a task
that Ray re-runs after a lost worker continues from the last checkpoint.

Stopping: the first Ctrl-C or SIGTERM cancels every task; a running task then sends SIGTERM to its
trainer, which finishes its episode, writes its checkpoint and exits (status ``stopped``); the sweep
waits for all of them. A second signal aborts at once (the trainers then get SIGTERM when their worker
dies, and abort in turn). A cell that fails does not stop the others.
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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from tqdm.auto import tqdm

import bcmdp
from agents.checkpoint import CHECKPOINT_NAME
from agents.sweep.batch import GROUP_LOG, group_spec, seed_groups
from agents.sweep.grid import Cell
from agents.sweep.state import (
    FAILED,
    FINISHED,
    LOG_FILE,
    RUNNING,
    STOP_EXIT_CODES,
    STOPPED,
    Plan,
    holds_run,
    latest_step,
    log_tail,
    plan,
    read_state,
    write_state,
)
from agents.trainer import StopRequest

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
    """In the trainer's process, before exec: SIGTERM it when the worker that started it dies (Linux;
    the function is looked up before the fork, so the child only calls it)."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)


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


def _running_state(
    cell: Mapping[str, Any], prior: Mapping[str, Any], action: str, command: list[str]
) -> dict[str, Any]:
    """A cell's ``cell.json`` as its trainer starts (``cell``: its name, method and identity)."""
    return {
        "cell": cell["name"],
        "method": cell["method"],
        "identity": cell["identity"],
        "status": RUNNING,
        "action": action,
        "attempt": int(prior.get("attempt", 0)) + 1,
        "command": command,
        "host": os.uname().nodename,
        "started": time.time(),
    }


def _start_trainer(command: list[str], log: Any, env: dict[str, str], cwd: Path) -> subprocess.Popen:
    """The trainer's process: output to ``log``, its own session, SIGTERM when its worker dies."""
    return subprocess.Popen(
        command,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        cwd=cwd,
        start_new_session=True,
        preexec_fn=_die_with_parent,
    )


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


def run_cell(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Run one cell to its end (or until cancelled) and return its ``cell.json`` state. Runs in a worker."""
    run_dir = Path(spec["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    prior = read_state(run_dir) or {}
    if (run_dir / CHECKPOINT_NAME).is_file():
        action, argv = "resume", list(spec["resume_argv"])
    else:
        action, argv = "start", list(spec["start_argv"]) + (["--overwrite"] if holds_run(run_dir) else [])
    command = [sys.executable, "-m", "agents.train", *argv]
    threads = str(spec["threads"])
    env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "PYTHONUNBUFFERED": "1"}
    log = run_dir / LOG_FILE
    offset = log.stat().st_size if log.exists() else 0
    state = _running_state(spec, prior, action, command)
    t0 = time.monotonic()
    with open(log, "ab") as fh:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        fh.write(
            f"\n=== {stamp} attempt {state['attempt']} on {state['host']}: {' '.join(command)}\n".encode()
        )
        fh.flush()
        proc = _start_trainer(command, fh, env, run_dir)
        state["pid"] = proc.pid
        signalled = False
        try:
            write_state(run_dir, state)
        except KeyboardInterrupt:  # cancelled just as it started: the trainer still stops cleanly
            proc.send_signal(signal.SIGTERM)
            signalled = True
        rc, signalled = _wait(proc, signalled)
    wall = time.monotonic() - t0
    # a trainer stopped before it installed its handler (still starting) dies of the signal: no loss
    stopped = rc in STOP_EXIT_CODES or (signalled and rc == -signal.SIGTERM)
    status = FINISHED if rc == 0 else STOPPED if stopped else FAILED
    state.update(
        status=status,
        exit_code=rc,
        ended=time.time(),
        wall_s=wall,
        total_wall_s=float(prior.get("total_wall_s", 0.0)) + wall,
        steps_per_task=latest_step(run_dir),
        success=final_success(run_dir),
        log_tail=log_tail(run_dir, since=offset),
    )
    write_state(run_dir, state)
    return state


def run_seed_group(spec: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Run a group's seeds in one trainer to their end (or until cancelled); returns each cell's
    ``cell.json`` state. Runs in a Ray worker."""
    root = Path(spec["root"])
    cells = spec["cells"]
    dirs = [Path(c["run_dir"]) for c in cells]
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
    if all((d / CHECKPOINT_NAME).is_file() for d in dirs):
        action, argv = "resume", list(spec["resume_argv"])
    else:
        overwrite = ["--overwrite"] if any(map(holds_run, dirs)) else []
        action, argv = "start", list(spec["start_argv"]) + overwrite
    command = [sys.executable, "-m", "agents.train", *argv]
    threads = str(spec["threads"])
    env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "PYTHONUNBUFFERED": "1"}
    log = root / GROUP_LOG
    offset = log.stat().st_size if log.exists() else 0
    states = []
    for cell, d in zip(cells, dirs):
        prior = read_state(d) or {}
        state = _running_state(cell, prior, action, command)
        state.update(
            batched_with=[c["name"] for c in cells], _prior_wall_s=float(prior.get("total_wall_s", 0.0))
        )
        states.append(state)
    t0 = time.monotonic()
    with open(log, "ab") as fh:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        fh.write(f"\n=== {stamp} on {os.uname().nodename}: {' '.join(command)}\n".encode())
        fh.flush()
        proc = _start_trainer(command, fh, env, root)
        for state, d in zip(states, dirs):
            write_state(d, {**{k: v for k, v in state.items() if not k.startswith("_")}, "pid": proc.pid})
        rc, signalled = _wait(proc)
    wall = time.monotonic() - t0
    with open(log, "rb") as fh:
        fh.seek(offset)
        output = fh.read()
    stopped = rc in STOP_EXIT_CODES or (signalled and rc == -signal.SIGTERM)
    out = []
    for state, d in zip(states, dirs):
        cell_log = d / LOG_FILE
        with open(cell_log, "ab") as fh:
            fh.write(output)
        since = cell_log.stat().st_size - len(output)
        state.update(
            status=FINISHED if rc == 0 else STOPPED if stopped else FAILED,
            exit_code=rc,
            ended=time.time(),
            wall_s=wall,
            total_wall_s=state.pop("_prior_wall_s") + wall,
            steps_per_task=latest_step(d),
            success=final_success(d),
            log_tail=log_tail(d, since=since),
            pid=proc.pid,
        )
        write_state(d, state)
        out.append(state)
    return out


# -- the driver ---------------------------------------------------------------------------------------


def plan_cells(cells: Sequence[Cell], root: str | Path, retry_failed: bool = False) -> list[Plan]:
    """Every cell's next action (checked up front: a folder holding another run is an error)."""
    root = Path(root).resolve()
    return [plan(cell, root, retry_failed) for cell in cells]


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
        return {"finished": FINISHED, "failed": FAILED, "running": RUNNING}.get(p.action, NOT_STARTED)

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
    if started_ray:
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), **kwargs)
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
                group = group_spec(unit, cpus_per_cell)
                refs[group_remote.options(name=name, **resources).remote(group)] = unit
                continue
            p = unit[0]
            spec = {
                "name": p.cell.name,
                "method": p.cell.method,
                "identity": p.cell.identity(),
                "run_dir": str(p.run_dir),
                "start_argv": p.cell.train_argv(p.run_dir, cpus_per_cell),
                "resume_argv": p.cell.resume_argv(p.run_dir),
                "threads": cpus_per_cell,
            }
            refs[remote.options(name=p.cell.name, **resources).remote(spec)] = unit
        if on_start is not None:
            on_start()
        _drive(ray, refs, outcome, out, progress)
    finally:
        if started_ray:
            ray.shutdown()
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
            bar.set_postfix_str(f"{n_done}/{len(plans)} cells", refresh=True)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        bar.write("aborted: the cells' trainers get SIGTERM as their workers stop", file=out)
    finally:
        stop.uninstall()
        bar.close()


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
