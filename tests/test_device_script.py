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
        "SEEDS": "0-1",
        "STEPS_PER_TASK": "1650",  # 150 updates after the paper's 1,500 random steps
        "UPDATES": "2",
        "ENV_STEPS": "5",
        "NO_INSTALL": "1",
        "DEADLINE_S": "1500",
        "PYTHON": sys.executable,
        "OMP_NUM_THREADS": "1",
    }
    done = subprocess.run(
        ["bash", "scripts/device_mt10.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "runs finished with exit statuses 0 0 " in done.stdout
    estimate = (out / "estimate.txt").read_text()
    for agent in ("care-mt10", "sac-notask-mt10"):
        assert f"FIT {agent} 1650" in estimate
        with tarfile.open(out / f"records-{agent}.tar.gz") as records:
            names = set(records.getnames())
        for seed in (0, 1):
            files = ("config.json", "train.csv", "eval.csv", "eval-all.json")
            assert {f"s{seed}/{n}" for n in files} <= names
        assert "seeds.json" in names
        log = (out / f"{agent}.log").read_text()
        assert f"training 2 seeds [0, 1] of {agent} on bcmdp/MT10-v0 as one batch (10 tasks each)" in log
        assert "1,650 steps per task" in log
