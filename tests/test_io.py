"""Atomic writes: the old file or the new one, never a partial one."""

from __future__ import annotations

import pytest

from bcmdp.io import atomic_write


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
