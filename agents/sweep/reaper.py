"""Nothing of a local Ray instance outlives the sweep that started it, even when the sweep is killed.

Ray ties its head processes to the driver that started them (they get SIGKILL when it dies), but not the
agents its raylet starts (the dashboard and runtime-env agents): after a ``kill -KILL`` of the driver they
were left running for about a minute. So a sweep that starts a local Ray first starts this reaper in a
session of its own, as a plain script (the standard library only, so it is up at once)::

    python agents/sweep/reaper.py DRIVER_PID      # stdin: a pipe from the driver; prints "ready"

While the driver lives, the reaper notes every process descended from it that shares its session (Ray's
processes; the cells' trainers run in sessions of their own and are left alone: they get SIGHUP when
their worker dies, and write their checkpoints). When the pipe closes (the driver exited, however), it
kills those that are still alive. Linux only (it reads ``/proc``); elsewhere the sweep starts none.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

POLL_S = 0.5
PROC = Path("/proc")


def start() -> subprocess.Popen | None:
    """Start the reaper of this process's Ray and wait until it watches (call it before ``ray.init``: what
    the process has started before is not Ray's); None where there is no /proc. Close its stdin
    (:func:`stop`) after ``ray.shutdown()``."""
    if not (PROC / "self" / "stat").is_file():
        return None
    reaper = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), str(os.getpid())],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        start_new_session=True,  # a terminal's Ctrl-C does not reach it
    )
    assert reaper.stdout is not None
    reaper.stdout.readline()  # "ready"
    reaper.stdout.close()
    return reaper


def stop(reaper: subprocess.Popen | None) -> None:
    """Tell the reaper that the driver is done (it then kills what Ray left, if anything) and wait."""
    if reaper is None:
        return
    if reaper.stdin is not None:
        reaper.stdin.close()
    try:
        reaper.wait(timeout=10)
    except subprocess.TimeoutExpired:
        reaper.kill()


def _stat(pid: int) -> tuple[int, int, int] | None:
    """``(parent pid, session id, start time)`` of a process, or None when it is gone."""
    try:
        text = (PROC / str(pid) / "stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (command) "
    return int(fields[1]), int(fields[3]), int(fields[19])


def descendants(root: int, session: int) -> dict[int, int]:
    """``{pid: start time}`` of the processes descended from ``root`` that are in ``session``."""
    children: dict[int, list[int]] = {}
    info = {}
    for entry in PROC.iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None:
            info[int(entry.name)] = stat
            children.setdefault(stat[0], []).append(int(entry.name))
    found: dict[int, int] = {}
    todo = list(children.get(root, []))
    while todo:
        pid = todo.pop()
        todo += children.get(pid, [])
        if info[pid][1] == session:
            found[pid] = info[pid][2]
    return found


def main(argv: Sequence[str]) -> int:
    driver = int(argv[0])
    own = _stat(driver)
    if own is None:
        print("ready", flush=True)
        return 0
    session = own[1]
    before = set(descendants(driver, session))  # not Ray's: they were there before it started
    print("ready", flush=True)
    tracked: dict[int, int] = {}
    while True:
        ready, _, _ = select.select([sys.stdin], [], [], POLL_S)
        if ready and not os.read(sys.stdin.fileno(), 4096):
            break  # the driver closed the pipe or died
        tracked.update({p: t for p, t in descendants(driver, session).items() if p not in before})
    for pid, started in tracked.items():
        stat = _stat(pid)
        if stat is not None and stat[2] == started:  # the same process, not a reused pid
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
