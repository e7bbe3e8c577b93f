"""The ``bcmdp`` command line, run as a user runs it (a subprocess through the console script)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest


def bcmdp(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    exe = shutil.which("bcmdp") or sys.executable
    cmd = [exe, *args] if exe != sys.executable else [exe, "-m", "bcmdp.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=300)


def test_list_shows_every_id_and_split():
    out = bcmdp("list", "--tasks")
    assert out.returncode == 0, out.stderr
    for env_id in ("bcmdp/MT10-v0", "bcmdp/MT50-ZS-v0", "bcmdp/ML45-ZS-v0", "bcmdp/Toy-ZS-v0"):
        assert env_id in out.stdout
    assert "train (8), test (2)" in out.stdout
    assert "plate-slide-back" in out.stdout


def test_describe_shows_tasks_splits_and_model():
    out = bcmdp("describe", "MT10-ZS-v0")
    assert out.returncode == 0, out.stderr
    assert "all-MiniLM-L6-v2 (384-d)" in out.stdout
    assert "[4] drawer-open  (test)" in out.stdout
    assert "skills:" in out.stdout and "object_1:" in out.stdout


def test_describe_unknown_id_names_the_closest():
    out = bcmdp("describe", "bcmdp/MT10-ZZ-v0")
    assert out.returncode == 2
    assert "did you mean 'bcmdp/MT10-ZS-v0'" in out.stderr


def test_embed_computes_and_caches_a_table(tiny_model_dir, tmp_path):
    cache = tmp_path / "cache"
    out = bcmdp("embed", "--model", str(tiny_model_dir), "--suite", "MT10", "--cache-dir", str(cache))
    assert out.returncode == 0, out.stderr
    assert "embedded 10 task descriptions" in out.stdout and "32-d" in out.stdout
    files = [p for p in cache.rglob("*") if p.is_file()]
    assert files, "nothing was cached"
    from bcmdp.embeddings import embed_tasks
    from bcmdp.suites import SUITES

    table = embed_tasks(list(SUITES["MT10"].tasks), model=str(tiny_model_dir), cache_dir=str(cache))
    assert table.shape == (10, 32)
    np.testing.assert_allclose(np.linalg.norm(table, axis=1), 1.0, atol=1e-5)


def test_embed_missing_model_is_a_one_line_error(tmp_path):
    out = bcmdp("embed", "--model", str(tmp_path / "nope"), "--cache-dir", str(tmp_path))
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "error" in out.stderr


@pytest.mark.parametrize("env_id", ["bcmdp/MT10-v0"])
def test_demo_runs_the_scripted_policies(env_id):
    out = bcmdp("demo", env_id, "--steps", "150")
    assert out.returncode == 0, out.stderr
    rate = float(out.stdout.split("success rate ")[1].split(";")[0])
    assert rate >= 0.9, out.stdout
