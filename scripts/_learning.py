"""Shared printing for the learning scripts: the machine and precision of a run, and the learning curve
and per-task success of a run folder."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch

from agents.common import fast_bf16
from agents.common.device import cpu_features


def precision_line(agent, device: torch.device) -> str:
    """Which dtype the updates use and the CPU they ran on, so a figure can say what produced it."""
    amx = "with AMX" if fast_bf16(torch.device("cpu")) else "without AMX"
    dtype = "bf16 autocast" if agent.bf16 else "fp32"
    cpu = cpu_features()[0]
    return f"updates in {dtype} on {device}; CPU: {cpu} ({amx}), torch threads {torch.get_num_threads()}"


def learning_curve(run_dir: str | Path, split: str) -> list[tuple[int, float]]:
    """``[(steps per task, mean success), ...]`` of one split from a run folder's ``eval.csv``."""
    with (Path(run_dir) / "eval.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    key = f"{split}/success"
    return [(int(r["step"]), float(r[key])) for r in rows if r.get(key, "") != ""]


def print_run(run_dir: str | Path) -> dict:
    """Print every split's learning curve and its final per-task success; returns the records."""
    records = json.loads((Path(run_dir) / "evaluations.json").read_text())
    for split, rec in records.items():
        series = rec["time_series"]
        print(
            f"\n== {rec['env_id']} split={split} ({rec['protocol']['name']} protocol, "
            f"{rec['protocol']['episodes_per_task']} episodes per task, seed {rec['seed']})"
        )
        print("steps/task  mean success")
        for step, success in zip(series["steps_per_task"], series["success"]):
            print(f"{step:>10,}  {success:.3f}")
        print(f"final {rec['overall']['success_rate']:.3f}, best over training {max(series['success']):.3f}")
        print("per task (final):")
        for t in rec["tasks"]:
            print(f"  {t['task']:24s} {t['success_rate']:.2f}  (return {t['mean_return']:.1f})")
    return records
