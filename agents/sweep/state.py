"""What a cell's folder says about it, and what the sweep does with it next.

A cell's folder is a normal run folder (``config.json``, ``checkpoint.pt``, ``eval-<split>.json``, ...)
plus two files of the sweep's: ``cell.json`` (status, exit code, wall time, the tail of the log; written
atomically at each start and end) and ``cell.log`` (the trainer's output, appended per attempt).

The truth about progress is the checkpoint (what a resume continues from): its counters and the
evaluations on record decide whether the run is finished (:func:`agents.run_folder.is_finished`, the
trainer's own rule); ``cell.json`` adds what the checkpoint cannot say: that the last attempt failed, and
which sweep started it. A folder with no ``cell.json`` (a run started by hand, or adopted) is judged by
its checkpoint alone, and is never deleted. A folder whose lock a process holds is running.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.checkpoint import CheckpointError
from agents.run_folder import (
    PROGRESS_FILE,
    check_config_matches,
    describe_holder,
    lock_holder,
    read_summary,
    run_files,
)
from agents.sweep.grid import EXECUTION_OVERRIDES, Cell, GridError
from bcmdp.io import atomic_write

STATE_FILE = "cell.json"
LOG_FILE = "cell.log"
LOG_TAIL_LINES = 25
LOG_LINE_CHARS = 300

FINISHED, STOPPED, FAILED, RUNNING = "finished", "stopped", "failed", "running"
STOP_EXIT_CODES = (129, 130, 143)
"""``agents.train`` exits 128 + the signal when SIGHUP, Ctrl-C or SIGTERM stopped it with a checkpoint."""


def read_json(path: Path) -> Any:
    """The JSON in ``path``, or None when there is no such file."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, NotADirectoryError):
        return None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise GridError(
            f"{path} is not valid JSON ({err}); delete it or the folder to start the cell again"
        ) from None
    except RecursionError:
        raise GridError(
            f"{path} is nested too deeply to be a record of a run: it was edited or is damaged; put back the "
            "file the trainer or the sweep wrote, or move the folder away"
        ) from None


def read_state(run_dir: Path) -> dict[str, Any] | None:
    """The cell's ``cell.json``, or None."""
    state = read_json(run_dir / STATE_FILE)
    if state is not None and not isinstance(state, dict):
        raise GridError(f"{run_dir / STATE_FILE} is not a cell's record (a JSON object); delete it")
    return state


RUN_CONFIG_TYPES = {
    "env_id": str,
    "seed": int,
    "steps_per_task": int,
    "max_episode_steps": int,
    "split": (str, type(None)),
    "task": (str, type(None)),
    "experiment": str,
    "agent_overrides": list,
}
"""The fields of a run's ``config.json`` ``train`` section the sweep reads, and their JSON types."""
RUN_CONFIG_REQUIRED = ("env_id", "seed", "steps_per_task")


def read_run_config(path: Path, required: Sequence[str] = RUN_CONFIG_REQUIRED) -> dict[str, Any] | None:
    """A run folder's ``config.json``: None when there is none or it is another program's (no ``train``
    and ``preset``); a :class:`GridError` naming the file when it claims to be one and is malformed (a
    field of :data:`RUN_CONFIG_TYPES` of another type, or one of ``required`` missing)."""
    config = read_json(path)
    if not isinstance(config, dict) or "train" not in config or "preset" not in config:
        return None
    train = config["train"]
    problem = None
    if not isinstance(train, dict) or not isinstance(config["preset"], str):
        problem = "its 'train' is not an object or its 'preset' not a name"
    elif not isinstance(config.get("deviations") or {}, dict) or any(
        not isinstance(v, list) or len(v) != 2 for v in (config.get("deviations") or {}).values()
    ):
        problem = "its 'deviations' is not an object of [experiment's, run's] pairs"
    else:
        for key, kind in RUN_CONFIG_TYPES.items():
            if (key in train or key in required) and (
                isinstance(train.get(key), bool) or not isinstance(train.get(key), kind)
            ):
                problem = f"train.{key} is {train.get(key)!r}"
                break
        else:
            if not all(isinstance(o, str) for o in train.get("agent_overrides", [])):
                problem = "train.agent_overrides is not a list of FIELD=VALUE texts"
    if problem:
        raise GridError(
            f"{path} is not a readable agents.train config ({problem}): it was edited or is damaged; put "
            "back the file the trainer wrote, or move the folder away"
        )
    return config


def write_state(run_dir: Path, state: Mapping[str, Any]) -> None:
    with atomic_write(run_dir / STATE_FILE, "w") as fh:
        fh.write(json.dumps(dict(state), indent=1) + "\n")


def log_tail(run_dir: Path, lines: int = LOG_TAIL_LINES, since: int = 0) -> str:
    """The last ``lines`` lines of ``cell.log`` after byte ``since`` (this attempt's output)."""
    try:
        with open(run_dir / LOG_FILE, "rb") as fh:
            fh.seek(since)
            text = fh.read().decode(errors="replace")
    except FileNotFoundError:
        return ""
    tail = text.rstrip("\n").splitlines()[-lines:]
    return "\n".join(line if len(line) <= LOG_LINE_CHARS else line[:LOG_LINE_CHARS] + " ..." for line in tail)


def latest_step(run_dir: Path) -> int | None:
    """The ``step`` of the last row of the run's ``train.csv`` (cheap: reads the file's end only)."""
    path = run_dir / "train.csv"
    try:
        with open(path, "rb") as fh:
            header = fh.readline().decode()
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            lines = fh.read().decode(errors="replace").strip().splitlines()
    except FileNotFoundError:
        return None
    if not header or not lines or lines[-1].startswith(header.strip()):
        return None
    row = next(csv.reader(io.StringIO(lines[-1])), [])
    names = header.strip().split(",")
    try:
        return int(float(row[names.index("step")]))
    except (ValueError, IndexError):
        return None


def evaluation_under_way(run_dir: Path) -> tuple[str, int, int | None] | None:
    """``(split, episodes done, episodes in all)`` of the evaluation the run's trainer is in (from its
    ``progress.json``; the total None until it is known), or None when it is not evaluating."""
    try:
        evaluating = json.loads((run_dir / PROGRESS_FILE).read_text()).get("evaluating")
        return (str(evaluating["split"]), int(evaluating["episodes_done"]), evaluating["episodes"])
    except (OSError, ValueError, TypeError, KeyError, AttributeError):  # none yet, or not evaluating
        return None


def run_identity(config: Mapping[str, Any]) -> dict[str, Any]:
    """A run folder's ``config.json`` in the terms of :meth:`Cell.identity`."""
    train = config["train"]
    overrides = [o for o in train.get("agent_overrides", []) if o.split("=", 1)[0] not in EXECUTION_OVERRIDES]
    return {**train, "preset": config["preset"], "overrides": sorted(overrides)}


def mismatches(cell: Cell, config: Mapping[str, Any]) -> list[str]:
    """How a run folder's config differs from the cell (empty: it is this cell's run)."""
    have = run_identity(config)
    want = cell.identity()
    out = []
    for key, value in want.items():
        saved = have.get(key)
        if isinstance(saved, list) and isinstance(value, tuple):
            saved = tuple(saved)
        if saved != value:
            out.append(f"{key}: the run has {saved!r}, the cell {value!r}")
    # A setting the run has away from its experiment is part of what it measured, even where the cell
    # says nothing of it: the cell then has what the trainer resolves it to.
    deviations = {k: v for k, v in (config.get("deviations") or {}).items() if k not in want}
    if deviations:
        resolved = cell.settings()
        for key, (_, got) in sorted(deviations.items()):
            if resolved.get(key) != got:
                out.append(f"{key}: the run has {got!r}, the cell the experiment's {resolved.get(key)!r}")
    return out


ACTIONS = {
    "start": "start",
    "restart": "start again (the folder has no checkpoint yet)",
    "resume": "resume",
    "finished": "skip (finished)",
    "recorded": "skip (recorded)",
    "failed": "skip (failed; --retry-failed reruns it)",
    "running": "skip (running)",
}


@dataclass(frozen=True)
class Plan:
    """What the sweep will do with a cell."""

    cell: Cell
    run_dir: Path
    action: str
    """``start``, ``restart``, ``resume`` (run it) or ``finished``, ``recorded`` (finished records
    exported elsewhere), ``failed``, ``running`` (skip it)."""
    step: int = 0
    """Steps per task already trained (from the checkpoint)."""
    note: str = ""

    @property
    def runs(self) -> bool:
        return self.action in ("start", "restart", "resume")

    def describe(self) -> str:
        text = ACTIONS[self.action]
        if self.action == "resume":
            text += f" from step {self.step:,}"
        elif self.action in ("finished", "recorded"):
            text += f" at {self.step:,} steps per task"
        return text + (f" ({self.note})" if self.note else "")


def made_by_sweep(state: Mapping[str, Any], identity: Mapping[str, Any]) -> bool:
    """Whether a cell's ``cell.json`` (``state``) says a sweep started this very cell in the folder (then
    the run files there are the sweep's, and a start may delete them)."""
    return bool(state) and state.get("identity") == json.loads(json.dumps(dict(identity)))


def not_ours(run_dir: Path, cell_name: str) -> str:
    """Why the sweep does not start a cell in a folder holding a run it did not make (and has nothing to
    resume from)."""
    names = ", ".join(p.name for p in run_files(run_dir)[:4])
    return (
        f"{run_dir} holds a run's files ({names}) that no sweep started for the cell {cell_name} (its "
        "cell.json says otherwise or is missing), and no checkpoint to resume: the sweep deletes nothing it "
        "did not make. Move that folder away (or delete it if it is expendable), or change the grid"
    )


def plan(cell: Cell, root: Path, retry_failed: bool = False) -> Plan:
    """The next action for ``cell`` under the sweep ``root``; a folder that holds another run, or a run
    the sweep did not start and cannot resume, is a :class:`GridError` (nothing is overwritten that the
    sweep did not make for this cell)."""
    run_dir = root / cell.path
    holder = lock_holder(run_dir)
    if holder is not None:
        return Plan(cell, run_dir, "running", note=f"{describe_holder(holder)} holds its lock")
    config = read_run_config(run_dir / "config.json")
    if config is None and (run_dir / "config.json").exists():
        raise GridError(
            f"{run_dir} holds a config.json that is not an agents.train run's, not the cell {cell.name}'s: "
            "move that folder away, or change the grid"
        )
    if config is not None:
        wrong = mismatches(cell, config)
        if wrong:
            raise GridError(
                f"{run_dir} holds another run than the cell {cell.name}: {'; '.join(wrong)}. Move that "
                "folder away, or change the grid to match it"
            )
    state = read_state(run_dir) or {}
    summary, note = None, ""
    try:
        summary = read_summary(run_dir)
    except FileNotFoundError:
        pass
    except CheckpointError as err:  # the resume says what is wrong with it
        note = f"its checkpoint is unreadable: {err}"
    if summary is not None and config is not None:
        try:
            check_config_matches(run_dir, config, summary)
        except CheckpointError as err:
            raise GridError(str(err)) from None
    if summary is not None and summary.finished:
        return Plan(cell, run_dir, "finished", step=summary.step)
    step = summary.step if summary is not None else 0
    if state.get("status") == FAILED and not retry_failed:
        return Plan(cell, run_dir, "failed", step=step, note=f"exit code {state.get('exit_code')}")
    if summary is not None or note:
        return Plan(cell, run_dir, "resume", step=step, note=note)
    if run_files(run_dir):
        if not made_by_sweep(state, cell.identity()):
            raise GridError(not_ours(run_dir, cell.name))
        return Plan(cell, run_dir, "restart")
    return Plan(cell, run_dir, "start")
