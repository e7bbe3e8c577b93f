"""Sweep throughput: env steps per hour of the same cells run three ways, measured in one run.

- **sweep**: ``agents.sweep`` running the cells side by side, one CPU and one torch thread each (its
  default: one cell per core);
- **one after the other, 1 thread**: the same cells run one at a time, one torch thread each (a shell
  loop over ``python -m agents.train``);
- **one after the other, 2 threads**: the same cells one at a time, two torch threads each (one run
  using the whole machine).

Every mode runs the same cells (same presets, seeds, budgets) through the sweep's own cell task on one
local Ray instance, from start-up to the final evaluation, in fresh folders; the figure is the cells'
env steps (steps per task x tasks) per hour of wall time. The CPU, the load average and the core count
are printed beside it: on a machine shared with other jobs the figures are lower bounds and the ratios
are what compares.

    python benchmarks/bench_sweep.py                                   # 2 toy CARE cells, 600 steps
    python benchmarks/bench_sweep.py --preset care-mt10 --env-id bcmdp/MT10-v0 --steps-per-task 450
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import tempfile
import time
from pathlib import Path

import ray

from agents.sweep import engine
from agents.sweep.grid import Grid, expand


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def learning_rate(run_dir: Path) -> float:
    """Mean env steps/s of the run's learning episodes (train.csv), start-up and evaluations left out."""
    with open(run_dir / "train.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("updates_per_s") and float(r["updates_per_s"]) > 0]
    return sum(float(r["env_steps_per_s"]) for r in rows) / len(rows) if rows else float("nan")


def run_mode(cells, root: Path, cpus_per_cell: int, one_at_a_time: bool) -> tuple[float, list[float]]:
    """Wall seconds to run ``cells`` under ``root``, and each cell's learning-phase env steps/s."""
    plans = engine.plan_cells(cells, root)
    t0 = time.perf_counter()
    batches = [[p] for p in plans] if one_at_a_time else [plans]
    for batch in batches:
        with open(os.devnull, "w") as quiet:
            outcome = engine.run_plans(batch, cpus_per_cell=cpus_per_cell, progress=False, out=quiet)
        if outcome.exit_code != 0:
            raise SystemExit(engine.summary(outcome))
    wall = time.perf_counter() - t0
    return wall, [learning_rate(p.run_dir) for p in plans]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="care-toy")
    p.add_argument("--env-id", default="bcmdp/Toy-v0")
    p.add_argument("--steps-per-task", type=int, default=600)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="one cell per seed (default 2 cells)")
    p.add_argument("--repeats", type=int, default=1, help="run the three modes this many times, interleaved")
    args = p.parse_args(argv)
    grid = Grid(
        presets=(args.preset,),
        seeds=tuple(args.seeds),
        env_ids=(args.env_id,),
        steps_per_task=(args.steps_per_task,),
        train={"eval_every": 0, "interpret": False, "tensorboard": False},
    )
    cells = expand([grid])
    env_steps = sum(c.steps_per_task * engine.n_tasks(c) for c in cells)
    modes = [
        ("sweep: side by side, 1 thread each", 1, False),
        ("one after the other, 1 thread each", 1, True),
        ("one after the other, 2 threads each", 2, True),
    ]
    print(
        f"CPU: {cpu_name()}; {os.cpu_count()} logical cores; load average before "
        f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}"
    )
    print(
        f"{len(cells)} cells of {args.preset} on {args.env_id}, {args.steps_per_task:,} steps per task each "
        f"({env_steps:,} env steps in all, evaluation only at the end), Ray with 2 CPUs"
    )
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    results: dict[str, list[tuple[float, list[float]]]] = {name: [] for name, _, _ in modes}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for rep in range(args.repeats):
                for k, (name, cpus, serial) in enumerate(modes):
                    results[name].append(run_mode(cells, Path(tmp) / f"r{rep}-m{k}", cpus, serial))
    finally:
        ray.shutdown()
    print(f"load average after {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    base = None
    header = f"{'mode':40s} {'wall s':>8s} {'env steps/hour':>15s} {'x sweep':>8s}"
    print(f"{header} {'learning env steps/s per cell':>31s}")
    for name, _, _ in modes:
        walls = [w for w, _ in results[name]]
        wall = sum(walls) / len(walls)
        per_hour = env_steps / wall * 3600
        base = base or per_hour
        rates = [r for _, rs in results[name] for r in rs]
        print(
            f"{name:40s} {wall:8.1f} {per_hour:15,.0f} {per_hour / base:8.2f} "
            f"{' '.join(f'{r:.0f}' for r in rates):>31s}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
