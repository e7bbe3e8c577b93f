"""The prepared GPU check (scripts/device_mt10.sh): its wheels pin what this environment runs, and the
whole script works end to end on the CPU as its own dry run (slow)."""

from __future__ import annotations

import importlib.metadata
import os
import re
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_device_wheels_pin_the_versions_installed_here():
    script = (ROOT / "scripts" / "device_wheels.sh").read_text()
    pins = dict(re.findall(r"\b([a-z][a-z0-9-]*)==([0-9][0-9a-z.]*)", script))
    assert {"metaworld", "mujoco", "gymnasium", "tyro", "stable-baselines3"} <= set(pins)
    for name, version in pins.items():
        assert importlib.metadata.version(name) == version, f"{name}: device wheel {version} != installed"


@pytest.mark.slow
def test_device_script_dry_run_on_the_cpu(tmp_path):
    out, runs = tmp_path / "out", tmp_path / "runs"
    env = {
        **os.environ,
        "OUT": str(out),
        "RUN_ROOT": str(runs),
        "DEVICE": "cpu",
        "STEPS_PER_TASK": "1650",  # 150 updates after the paper's 1,500 random steps
        "UPDATES": "2",
        "NO_INSTALL": "1",
        "DEADLINE_S": "900",
        "PYTHON": sys.executable,
        "OMP_NUM_THREADS": "1",
    }
    done = subprocess.run(
        ["bash", "scripts/device_mt10.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "run finished with exit status 0" in done.stdout
    assert "care (fp32)" in (out / "bench_updates.txt").read_text()
    with tarfile.open(out / "records.tar.gz") as records:
        names = set(records.getnames())
    assert {"config.json", "train.csv", "eval.csv", "eval-all.json", "evaluations.json"} <= names
    log = (out / "run.log").read_text()
    assert "care-mt10 on bcmdp/MT10-v0 split=all (10 tasks), 1,650 steps per task, device cpu" in log
    assert "| train | `experiment` | 'paper' |" in log and "| train | `vector_strategy` | 'async' |" in log
