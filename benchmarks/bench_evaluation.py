"""Wall time of the evaluation protocol: one process against worker processes, the fast step against
Meta-World's own step, measured in one run.

    python benchmarks/bench_evaluation.py                            # full metaworld protocol on MT10
    python benchmarks/bench_evaluation.py --suites MT10 MT50 --old-episodes 5
    python benchmarks/bench_evaluation.py --episodes 5               # a tenth of the protocol

For each suite, ``bcmdp.evaluation.evaluate("zeros", ..., protocol="metaworld")`` (``--episodes`` per
task, default the protocol's 50, x 500 steps) in four ways:

- new, 1 process: the fast step, ``workers=1``;
- new, N workers: the fast step, ``workers=N`` (default: the machine's cores);
- old, 1 process: ``fast_step=False`` (Meta-World's step), one sync vector env: the path before;
- old, async: ``fast_step=False`` with Gymnasium's async vector env (a process per sub-env), the
  previous default on a multi-core machine.

Prints each wall time (worker start, env build and close included), env steps per second, the full
protocol's time projected from the measured rate when fewer episodes ran, the speed-up of the workers
over one process (the goal: at least 1.8x on 2 cores) and of new over old, and whether the records are
identical (``comparable()``: the fast step gives Meta-World's numbers, workers the sequential record).

On a shared machine the workers can only be as parallel as the cores other jobs leave free, so the
script first prints how much faster the machine runs N copies of a CPU-bound loop in N processes than
one after another (N on idle cores), and repeats it after each suite.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time
from typing import Any

from _machine import cpu_description

import bcmdp  # noqa: F401  (registers the ids)
from bcmdp.evaluation import evaluate


def timed_evaluation(env_id: str, episodes: int, seed: int, **kwargs):
    start = time.perf_counter()
    result = evaluate("zeros", env_id, protocol="metaworld", episodes_per_task=episodes, seed=seed, **kwargs)
    return result, time.perf_counter() - start


def _spin(n: int = 20_000_000) -> int:
    total = 0
    for i in range(n):
        total += i
    return total


def _spin_when_told(ready: Any, go: Any) -> None:
    ready.put(None)
    go.wait()
    _spin()


def available_parallelism(workers: int) -> float:
    """How much faster ``workers`` copies of a pure-Python loop run in as many processes than in turn.

    Timed from the moment every process is up (a spawned interpreter's start-up is not parallel work),
    so this is what the cores other jobs leave free give, the ceiling of the workers' speed-up."""
    start = time.perf_counter()
    for _ in range(workers):
        _spin()
    one_by_one = time.perf_counter() - start
    context = multiprocessing.get_context("spawn")
    ready, go = context.Queue(), context.Event()
    processes = [context.Process(target=_spin_when_told, args=(ready, go)) for _ in range(workers)]
    for process in processes:
        process.start()
    for _ in processes:
        ready.get()
    start = time.perf_counter()
    go.set()
    for process in processes:
        process.join()
    return one_by_one / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", nargs="+", default=["MT10"], choices=["MT10", "MT50"])
    parser.add_argument("--episodes", type=int, default=50, help="episodes per task (the protocol: 50)")
    parser.add_argument(
        "--old-episodes", type=int, default=None, help="episodes for the old path (default: --episodes)"
    )
    parser.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    old_episodes = args.old_episodes or args.episodes
    print(f"CPU: {cpu_description()}; {args.workers} workers")
    print(f"available parallelism now: {available_parallelism(args.workers):.2f}x (ideal {args.workers}x)")

    for suite in args.suites:
        env_id = f"bcmdp/{suite}-v0"
        variants = {
            "new, 1 process": (args.episodes, {"workers": 1}),
            f"new, {args.workers} workers": (args.episodes, {"workers": args.workers}),
            "old, 1 process": (old_episodes, {"vector_strategy": "sync", "env_kwargs": {"fast_step": False}}),
            "old, async": (old_episodes, {"vector_strategy": "async", "env_kwargs": {"fast_step": False}}),
        }
        print(
            f"\n{suite}, metaworld protocol, zeros policy ({args.episodes} episodes x 500 steps per task; "
            f"old path {old_episodes}):"
        )
        results, walls = {}, {}
        for name, (episodes, kwargs) in variants.items():
            result, wall = timed_evaluation(env_id, episodes, args.seed, **kwargs)
            results[name], walls[name] = result, wall
            steps = result["run"]["env_steps"]
            projected = ""
            if episodes != 50:  # the measured rate, start-up included, over the full protocol's steps
                walls[name] = wall * 50 / episodes
                projected = f", full protocol at this rate {walls[name]:7.0f} s"
            print(f"  {name:22s} {wall:8.1f} s  {steps / wall:7.0f} env steps/s{projected}", flush=True)
        one, many = walls["new, 1 process"], walls[f"new, {args.workers} workers"]
        print(f"  workers / 1 process:      {one / many:.2f}x faster")
        print(f"  new 1 process / old 1 process: {walls['old, 1 process'] / one:.2f}x faster")
        print(f"  new workers / old async:  {walls['old, async'] / many:.2f}x faster")
        same = results["new, 1 process"].comparable() == results[f"new, {args.workers} workers"].comparable()
        print(f"  records identical, 1 process vs workers: {same}")
        print(f"  available parallelism after: {available_parallelism(args.workers):.2f}x")
        if old_episodes == args.episodes:
            old_same = all(
                results[k].comparable()["tasks"] == results["new, 1 process"].comparable()["tasks"]
                for k in variants
            )
            print(f"  per-task results identical, new vs old: {old_same}")


if __name__ == "__main__":
    main()
