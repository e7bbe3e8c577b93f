"""A file system that takes no more data: every writer says which file, the command exits with the
status the docs give (74), and nothing written before is lost.

No small file system can be mounted here without root, so the tests fill the disk in two ways: an
``ENOSPC`` raised at the write call of one file (the checkpoint, the result), and a real limit from the
kernel, ``RLIMIT_FSIZE`` in a subprocess (every write past it fails with ``EFBIG``, ffmpeg's included:
Python and its children ignore ``SIGXFSZ``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import subprocess
import sys

import pytest

import bcmdp.io
from agents.checkpoint import load_checkpoint
from agents.train import main as train_main
from bcmdp.cli import main as cli_main
from bcmdp.io import WRITE_FAILED_EXIT
from tests._runs import TINY_AGENT

TRAIN = ["--env-id", "bcmdp/Toy-v0", "--agent", "care-toy", "--steps-per-task", "100", "--seed", "1"]
TRAIN += ["--eval-every", "50", "--eval-episodes", "1", "--checkpoint-every", "50", "--no-progress"]
TRAIN += ["--no-interpret", "--no-tensorboard", *[a for o in TINY_AGENT for a in ("--set", o)]]


class FullDisk:
    """A file on a disk with ``room`` bytes left: a write past it raises ``ENOSPC``, as the kernel does."""

    def __init__(self, fh, room: int) -> None:
        self.fh, self.room = fh, room

    def write(self, data):
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self.fh.write(data)

    def __getattr__(self, name):
        return getattr(self.fh, name)


def fill_disk_at(monkeypatch, module, name: str, room: int = 1000, after: int = 0) -> None:
    """The ``after``-th and later files that ``module`` writes under ``name`` through ``atomic_write`` find
    ``room`` bytes left on the disk."""
    real = bcmdp.io.atomic_write
    calls = []

    @contextlib.contextmanager
    def atomic_write(path, *args, **kwargs):
        with real(path, *args, **kwargs) as fh:
            calls.append(path)
            full = os.path.basename(path) == name and len([p for p in calls if p == path]) > after
            yield FullDisk(fh, room) if full else fh

    monkeypatch.setattr(module, "atomic_write", atomic_write)


def test_a_full_disk_while_checkpointing_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    import agents.checkpoint

    run = tmp_path / "run"
    fill_disk_at(monkeypatch, agents.checkpoint, "checkpoint.pt", after=1)  # the second one fails
    assert train_main([*TRAIN, "--run-dir", str(run)]) == WRITE_FAILED_EXIT
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err
    assert err.startswith(f"error: cannot write {run / 'checkpoint.pt'}: No space left on device")
    assert f"The last checkpoint (step 50) is intact; resume from it with --resume {run}" in err
    assert load_checkpoint(run)["counters"]["step"] == 50
    assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp")]

    monkeypatch.undo()  # space freed: the resumed run ends as a run left alone does
    assert train_main(["--resume", str(run), "--no-progress"]) == 0
    assert train_main([*TRAIN, "--run-dir", str(tmp_path / "alone")]) == 0
    resumed, alone = (json.loads((r / "eval-all.json").read_text()) for r in (run, tmp_path / "alone"))
    assert resumed["tasks"] == alone["tasks"] and resumed["time_series"] == alone["time_series"]


def test_a_full_disk_under_out_names_the_file(tmp_path, monkeypatch, capsys):
    import bcmdp.evaluation.records

    out = tmp_path / "result.json"
    out.write_text("an older result")
    fill_disk_at(monkeypatch, bcmdp.evaluation.records, "result.json")
    argv = ["evaluate", "--policy", "oracle", "--env", "Toy-v0", "--episodes", "1", "--no-progress"]
    assert cli_main([*argv, "--out", str(out)]) == WRITE_FAILED_EXIT
    err = capsys.readouterr().err.strip()
    assert err == (
        f"bcmdp evaluate: error: cannot write {out}: No space left on device; the file system takes no more "
        "data (disk full, quota or file size limit): free space there or write elsewhere"
    )
    assert out.read_text() == "an older result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_a_full_disk_while_exporting_a_policy_names_the_file(tmp_path, monkeypatch, capsys):
    import agents.policy_file
    from agents import export_policy

    run, out = tmp_path / "run", tmp_path / "care.safetensors"
    assert train_main([*TRAIN, "--steps-per-task", "50", "--run-dir", str(run)]) == 0
    out.write_text("an older policy")
    fill_disk_at(monkeypatch, agents.policy_file, out.name)
    assert export_policy.main([str(run), str(out)]) == WRITE_FAILED_EXIT
    err = capsys.readouterr().err.strip()
    assert err == (
        f"python -m agents.export_policy: error: cannot write {out}: No space left on device; the file "
        "system takes no more data (disk full, quota or file size limit): free space there or write elsewhere"
    )
    assert out.read_text() == "an older policy"
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


LIMITED = """
import resource, sys
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
from bcmdp.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _limited(limit: int, *argv: str) -> subprocess.CompletedProcess:
    """``bcmdp ARGV`` in a process whose files (and its children's) cannot grow past ``limit`` bytes."""
    return subprocess.run(
        [sys.executable, "-c", LIMITED.format(limit=limit), *argv], capture_output=True, text=True
    )


def test_a_video_on_a_full_disk_names_the_file(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    videos = tmp_path / "videos"
    argv = ["evaluate", "--policy", "oracle", "--env", "Toy-ZS-v0", "--split", "test", "--episodes", "1"]
    proc = _limited(4096, *argv, "--no-progress", "--video", str(videos), "--out", str(tmp_path / "r.json"))
    assert proc.returncode == WRITE_FAILED_EXIT, proc.stderr
    err = proc.stderr.strip()
    video = videos / "reach-yellow-episode0.mp4"  # ffmpeg truncates it without an error of its own
    assert err == (
        f"bcmdp evaluate: error: cannot write {video}: ffmpeg wrote 4,096 bytes of it and stopped, an "
        "incomplete MP4 (the file system took no more data?): free space there or write the videos elsewhere"
    )
    assert not (tmp_path / "r.json").exists() and not list(videos.iterdir())


def test_a_video_whose_writer_dies_names_the_file(tmp_path):
    """ffmpeg killed mid-video (as when it gives up on a full disk): the next frame names the video."""
    import gymnasium as gym
    import numpy as np

    from bcmdp.evaluation.video import VideoRecorder

    pytest.importorskip("imageio_ffmpeg")
    envs = gym.make_vec("bcmdp/Toy-ZS-v0", split="test", render_mode="rgb_array")
    envs.reset(seed=0)
    recorder = VideoRecorder(tmp_path, envs)
    try:
        recorder.start(np.zeros(envs.num_envs, dtype=int), np.ones(envs.num_envs, dtype=bool), steps=50)
        children = [p for p in os.listdir("/proc") if p.isdigit() and _parent(p) == os.getpid()]
        ffmpeg = [int(p) for p in children if b"ffmpeg" in open(f"/proc/{p}/cmdline", "rb").read()]
        assert len(ffmpeg) == envs.num_envs
        os.kill(ffmpeg[0], 9)
        os.waitpid(ffmpeg[0], 0)
        with pytest.raises(bcmdp.io.WriteError) as caught:
            for t in range(1, 50):
                recorder.step(t, np.zeros(envs.num_envs, dtype=bool))
    finally:
        recorder.close()
        envs.close()
    message = str(caught.value)
    assert "\n" not in message
    video = tmp_path / "reach-yellow-episode0.mp4"
    assert message.startswith(f"cannot write {video}: ffmpeg stopped writing it")
    assert "check the free space there" in message
    assert list(tmp_path.iterdir()) == []  # no partial video left


def _parent(pid: str) -> int | None:
    try:
        return int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None
