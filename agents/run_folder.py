"""A run folder as the trainer and the sweep see it: the files a run writes, whether a folder holds a run,
the lock that keeps one writer in it, what its checkpoint says, and when the run is finished.

A folder holds a run when its ``config.json`` is the trainer's or its ``checkpoint.pt`` is an agents
checkpoint, both recognised by their content, not their names. A trainer holds an exclusive ``flock(2)``
on the folder's ``run.lock`` for its whole life; the kernel releases it when the process ends, however it
ends (SIGKILL included), so a lock is never stale. The file records who holds it (pid, host, command) and
stays in the folder (deleting a lock file races with a process that is about to lock it).
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, TypeGuard

import bcmdp
from agents.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    checkpoint_path,
    describe_error,
    load_checkpoint,
)
from bcmdp.io import write_target

PROGRESS_FILE = "progress.json"
"""Where a run is now (step, budget, the evaluation under way and its episodes done), rewritten as it
moves: what a sweep shows of a cell while it evaluates."""
RUN_FILES = (
    "config.json",
    "hparams.md",
    "train.csv",
    "eval.csv",
    "evaluations.json",
    "interpret.json",
    "attention.png",
    "similarity.png",
    CHECKPOINT_NAME,
    PROGRESS_FILE,
)
"""What a run writes into its folder, besides its records (:func:`record_name`) and :data:`RUN_FOLDERS`."""
RUN_FOLDERS = ("tb", "wandb", "videos")
"""The run folder's TensorBoard, W&B and video folders."""
LOCK_FILE = "run.lock"
"""The file a writer of the folder locks (never deleted)."""
LOCK_FD_ENV = "BCMDP_RUN_LOCK_FD"
"""A process that holds a folder's lock and starts its trainer (a sweep cell) hands the lock over by
passing the locked file descriptor to the child and naming it in this environment variable (several,
comma-separated, for a trainer of several seeds' folders)."""

RESUMABLE_CHANGES = (
    "run_dir",
    "steps_per_task",
    "progress",
    "interpret",
    "tensorboard",
    "wandb",
    "wandb_project",
    "video_every",
    "video_episodes",
)
"""TrainConfig fields a resumed run may change (the run folder, the budget and display switches)."""

LOCK_RETRY_S = 0.5
"""How long a writer retries a lock that is taken before it gives up: a reader that only looks at the
lock (:func:`lock_holder`) holds it for microseconds."""


def record_name(split: str) -> str:
    """The file of a run's evaluation record of ``split``."""
    return f"eval-{split}.json"


class RunFolderInUse(BlockingIOError):
    """Another process holds the run folder's lock; the message names the folder and the holder."""


def lock_holder(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """Who holds ``run_dir``'s lock (``pid``, ``host``, ``since``, ``command`` as it recorded them; an empty
    dict while it is still writing them), or None when nobody does."""
    try:
        fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDONLY)
    except (FileNotFoundError, NotADirectoryError):
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_holder(fd)
        return None
    finally:
        os.close(fd)


def _read_holder(fd: int) -> dict[str, Any]:
    try:
        data = json.loads(os.pread(fd, 4096, 0).decode())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def describe_holder(holder: Mapping[str, Any]) -> str:
    """``pid 123 on host h (since 2026-12-22 10:00:00)``; the lock file also records its command."""
    if not holder.get("pid"):
        return "a process that is just taking it"
    since = f" (since {holder['since']})" if holder.get("since") else ""
    return f"pid {holder['pid']} on host {holder.get('host', '?')}{since}"


class RunLock:
    """An exclusive lock on a run folder, held until :meth:`release` (or until the process ends)."""

    def __init__(self, run_dir: Path, fd: int) -> None:
        self.run_dir = run_dir
        self.fd = fd

    @classmethod
    def acquire(cls, run_dir: str | os.PathLike[str], wait_s: float = LOCK_RETRY_S) -> RunLock:
        """Lock ``run_dir`` (made if missing) and record this process as the holder; a folder another
        process holds is a :class:`RunFolderInUse` once ``wait_s`` has passed. A lock handed over by the
        parent (:data:`LOCK_FD_ENV`) is taken over."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        path = write_target(run_dir / LOCK_FILE)
        fd = _handed_over(path)
        if fd is None:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = _read_holder(fd)
                    os.close(fd)
                    raise RunFolderInUse(
                        f"{run_dir} is in use: {describe_holder(holder)} holds its lock ({LOCK_FILE}), "
                        "and one process writes a run folder at a time. Wait for it to end (or stop it), or "
                        "choose another --run-dir",
                    ) from None
                time.sleep(0.02)
            except OSError as err:
                os.close(fd)
                raise OSError(
                    f"cannot lock {path}: {err.strerror}; keep run folders on a file system with file locks "
                    "(flock)"
                ) from None
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": datetime.now().isoformat(sep=" ", timespec="seconds"),
            "command": " ".join(sys.orig_argv)[:300],
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        os.set_inheritable(fd, False)  # handed over, it was inheritable; no child of this process writes
        return cls(run_dir, fd)

    def release(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def hand_over(locks: Iterable[RunLock]) -> dict[str, str]:
    """The environment that lets a child started with ``pass_fds`` of these locks' descriptors take them
    over (each when it locks that lock's folder)."""
    return {LOCK_FD_ENV: ",".join(str(lock.fd) for lock in locks)}


def _handed_over(path: Path) -> int | None:
    """The descriptor of ``path`` this process was handed (:data:`LOCK_FD_ENV`), or None; the others
    stay named there for the folders they lock."""
    fds = [int(v) for v in os.environ.pop(LOCK_FD_ENV, "").split(",") if v.isdigit()]
    found = next((fd for fd in fds if _is_open_file_of(fd, path)), None)
    rest = [str(fd) for fd in fds if fd != found]
    if rest:
        os.environ[LOCK_FD_ENV] = ",".join(rest)
    return found


def _is_open_file_of(fd: int, path: Path) -> bool:
    try:
        mine, theirs = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (mine.st_dev, mine.st_ino) == (theirs.st_dev, theirs.st_ino)


# -- what the folder holds --------------------------------------------------------------------------------


def is_train_config(config: Any) -> TypeGuard[dict[str, Any]]:
    """Whether ``config`` (a parsed ``config.json``) is one the trainer wrote."""
    return (
        isinstance(config, dict)
        and isinstance(config.get("train"), dict)
        and isinstance(config.get("preset"), str)
        and isinstance(config.get("agent"), dict)
        and all(k in config["train"] for k in ("env_id", "agent", "seed", "steps_per_task"))
    )


def read_config(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The folder's ``config.json`` if the trainer wrote it, else None (absent, unreadable or foreign)."""
    try:
        config = json.loads((Path(run_dir) / "config.json").read_text())
    except (OSError, ValueError, RecursionError):
        return None
    return config if is_train_config(config) else None


def is_run(run_dir: str | os.PathLike[str]) -> bool:
    """Whether the folder holds a run of this trainer: its own config or a readable agents checkpoint."""
    if read_config(run_dir) is not None:
        return True
    try:
        read_summary(Path(run_dir) / CHECKPOINT_NAME)
    except (FileNotFoundError, CheckpointError):
        return False
    return True


def run_files(run_dir: str | os.PathLike[str], splits: Iterable[str] | None = None) -> list[Path]:
    """The files and folders of a run present in ``run_dir``: :data:`RUN_FILES`, :data:`RUN_FOLDERS`
    and the records of ``splits`` (of any ``eval-*.json`` when not given)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = [run_dir / n for n in RUN_FILES if (run_dir / n).exists()]
    if splits is None:
        found += sorted(run_dir.glob(record_name("*")))
    else:
        found += [run_dir / record_name(s) for s in splits if (run_dir / record_name(s)).exists()]
    return found + [run_dir / d for d in RUN_FOLDERS if (run_dir / d).is_dir()]


def _run_splits(run_dir: Path) -> tuple[str, ...]:
    """The splits whose records the run in ``run_dir`` writes: every split of its env id's suite."""
    config = read_config(run_dir)
    train = config["train"] if config is not None else read_summary(run_dir).train
    suite = bcmdp.suite_of(train["env_id"], task=train.get("task"))
    return tuple(suite.splits)


def claim_for_new_run(run_dir: str | os.PathLike[str], overwrite: bool) -> None:
    """Make ``run_dir`` ready for a new run (call it holding the folder's lock): nothing of a run there, or
    with ``overwrite`` a run whose files are then deleted (only those a run writes). A folder with files of
    a run's names but no run of this trainer is refused either way: nothing in it is ours to delete."""
    run_dir = Path(run_dir)
    present = run_files(run_dir)
    if not present:
        return
    names = ", ".join(p.name for p in present[:4]) + (", ..." if len(present) > 4 else "")
    if not is_run(run_dir):
        raise FileExistsError(
            f"{run_dir} holds {names} but no agents.train run (neither the trainer's config.json nor an "
            "agents checkpoint.pt): nothing was deleted. Choose another --run-dir, or move those files away"
        )
    if not overwrite:
        raise FileExistsError(
            f"{run_dir} already holds a run ({names}): continue it with --resume {run_dir}, choose another "
            "--run-dir, or pass --overwrite to delete it and start again"
        )
    for path in run_files(run_dir, _run_splits(run_dir)):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()


def check_run_files(run_dir: str | os.PathLike[str], splits: Iterable[str]) -> None:
    """Refuse, before a run starts, a run folder where something that is not a regular file (a FIFO, a
    device, a folder) sits at the name of a file the run writes."""
    run_dir = Path(run_dir)
    for name in (*RUN_FILES, *(record_name(s) for s in splits)):
        write_target(run_dir / name)


# -- what its checkpoint says ------------------------------------------------------------------------------


def total_steps(steps_per_task: int, horizon: int) -> int:
    """The budget rounded up to whole episodes: the step a run stops at."""
    return -(-int(steps_per_task) // int(horizon)) * int(horizon)


def is_finished(trained: int, total: int, evaluated_steps: Iterable[int]) -> bool:
    """The one rule of "finished": the run has trained its ``total`` steps per task and its final
    evaluation, the one at the step it trained to, is on record. A run killed after its last checkpoint,
    during that evaluation, is not finished: a resume runs the evaluation."""
    return trained >= total and max(evaluated_steps, default=-1) >= trained


@dataclass(frozen=True)
class CheckpointSummary:
    """What a run's checkpoint says about the run, read without its networks or replay buffer."""

    path: Path
    step: int
    """Steps per task trained."""
    total_steps: int
    """Steps per task of the budget, rounded up to whole episodes."""
    evaluated: tuple[int, ...]
    """The steps of the evaluations of the training split on record."""
    train: dict[str, Any]
    """The TrainConfig."""
    preset: str
    agent: dict[str, Any]
    """The agent config."""

    @property
    def finished(self) -> bool:
        return is_finished(self.step, self.total_steps, self.evaluated)


def read_summary(path: str | os.PathLike[str]) -> CheckpointSummary:
    """The :class:`CheckpointSummary` of a checkpoint file or a run folder's ``checkpoint.pt``: a
    ``FileNotFoundError`` when there is none, a :class:`CheckpointError` when it is not a readable agents
    checkpoint, with the same checks and messages as :func:`agents.checkpoint.load_checkpoint` (counters
    edited out of the budget included). The file is memory-mapped, so only what is read here is loaded
    (not the replay buffer)."""
    path = checkpoint_path(path)
    data = load_checkpoint(path, mmap=True)
    try:
        counters, config = data["counters"], data["config"]
        evaluations = json.loads(data.get("evaluations") or "{}").get(data.get("split"), [])
        return CheckpointSummary(
            path=path,
            step=int(counters["step"]),
            total_steps=int(counters["total_steps"]),
            evaluated=tuple(int(step) for step, _ in evaluations),
            train=json.loads(config["train"]),
            preset=json.loads(config["preset"]),
            agent=json.loads(config["agent"]),
        )
    except Exception as err:  # a missing section, a config that is not JSON
        raise CheckpointError(f"{path} is not a readable checkpoint ({describe_error(err, 160)})") from err


def config_mismatches(config: Mapping[str, Any], summary: CheckpointSummary) -> list[str]:
    """How a ``config.json`` differs from its folder's checkpoint in what the run is (preset, agent config
    and every TrainConfig field a resume cannot change); empty when it is the checkpoint's own."""
    out = []
    if config.get("preset") != summary.preset:
        out.append(f"preset: config.json {config.get('preset')!r}, checkpoint {summary.preset!r}")
    train = config.get("train") or {}
    for key in sorted(set(train) | set(summary.train)):
        if key not in RESUMABLE_CHANGES and train.get(key) != summary.train.get(key):
            out.append(f"{key}: config.json {train.get(key)!r}, checkpoint {summary.train.get(key)!r}")
    agent = config.get("agent") or {}
    changed = sorted(k for k in set(agent) | set(summary.agent) if agent.get(k) != summary.agent.get(k))
    if changed:
        out.append(f"agent config ({', '.join(changed[:4])}{', ...' if len(changed) > 4 else ''})")
    return out


def check_config_matches(
    run_dir: str | os.PathLike[str], config: Mapping[str, Any], summary: CheckpointSummary | None = None
) -> None:
    """Refuse a run folder whose ``config.json`` says another run than its checkpoint (an edited label,
    or files of two runs in one folder): the checkpoint is the run. A folder without a checkpoint (an
    export of the records) has nothing to check against. ``summary``: the checkpoint's, if already read."""
    if summary is None:
        try:
            summary = read_summary(run_dir)
        except FileNotFoundError:
            return
    wrong = config_mismatches(config, summary)
    if wrong:
        raise CheckpointError(
            f"{run_dir}: config.json does not describe the run its checkpoint holds ({'; '.join(wrong[:3])}"
            f"{'; ...' if len(wrong) > 3 else ''}): it was edited, or the folder mixes two runs' files. Put "
            "the run's own config.json back, or move the folder out of the way"
        )
