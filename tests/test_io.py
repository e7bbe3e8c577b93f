"""Atomic writes: the old file or the new one, never a partial one, and never in place of something that is
not a regular file."""

from __future__ import annotations

import os
import socket
import stat
from pathlib import Path

import pytest

from bcmdp.io import TEMP_SUFFIX, NotARegularFile, atomic_write, check_writable


def test_atomic_write_replaces_and_is_readable(tmp_path):
    target = tmp_path / "sub" / "result.json"
    with atomic_write(target, "w") as f:
        f.write("new")
    assert target.read_text() == "new"
    assert oct(target.stat().st_mode & 0o777) == "0o644"
    assert [p.name for p in target.parent.iterdir()] == ["result.json"]


def test_failure_mid_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "ckpt.pt"
    target.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt), atomic_write(target) as f:
        f.write(b"half")
        raise KeyboardInterrupt
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def _special_files(folder: Path) -> dict[str, Path]:
    """A FIFO, a socket and a folder: things that exist and are not regular files."""
    fifo = folder / "pipe.json"
    os.mkfifo(fifo)
    sock = folder / "socket.json"
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(sock))
    server.close()  # the socket file stays
    (folder / "dir.json").mkdir()
    return {"fifo": fifo, "socket": sock, "folder": folder / "dir.json"}


@pytest.mark.parametrize("kind", ["fifo", "socket", "folder"])
def test_what_is_not_a_regular_file_is_refused_before_anything_is_written(tmp_path, kind):
    target = _special_files(tmp_path)[kind]
    before = os.lstat(target)
    ran = []
    with pytest.raises(NotARegularFile, match=f"^{target}"), atomic_write(target, "w") as f:
        ran.append(True)  # the block (the work whose result goes there) must not even start
        f.write("x")
    assert not ran
    after = os.lstat(target)
    assert (after.st_ino, stat.S_IFMT(after.st_mode)) == (before.st_ino, stat.S_IFMT(before.st_mode))
    assert not list(tmp_path.glob(f"*{TEMP_SUFFIX}"))
    with pytest.raises(NotARegularFile):
        check_writable(target)


def test_a_symlink_is_written_through_to_its_target_and_stays_a_link(tmp_path):
    real = tmp_path / "data" / "result.json"
    real.parent.mkdir()
    real.write_text("old")
    link = tmp_path / "latest.json"
    link.symlink_to(real)
    chain = tmp_path / "chain.json"
    chain.symlink_to(link)
    with atomic_write(chain, "w") as f:
        f.write("new")
    assert chain.is_symlink() and link.is_symlink()
    assert real.read_text() == "new" and not real.is_symlink()
    assert sorted(p.name for p in real.parent.iterdir()) == ["result.json"]  # no temp file left

    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "data" / "new.json")
    with atomic_write(dangling, "w") as f:
        f.write("made")
    assert dangling.is_symlink() and (tmp_path / "data" / "new.json").read_text() == "made"

    to_fifo = tmp_path / "to-fifo.json"
    to_fifo.symlink_to(_special_files(tmp_path)["fifo"])
    with pytest.raises(NotARegularFile, match="where the symlink .*to-fifo.json leads\\) is a named pipe"):
        check_writable(to_fifo)
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    with pytest.raises(NotARegularFile, match="a loop"):
        check_writable(loop)
