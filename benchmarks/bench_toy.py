"""Steps per second of the toy envs on one CPU core.

Measures the natively batched per-task vector env (``gym.make_vec("bcmdp/Toy-v0", ...)``) at several sizes
and, as the baseline in the same run, Gymnasium's ``SyncVectorEnv`` over the single env
(``vectorization_mode="sync"``). Actions are drawn up front; autoresets are included (every 50 steps).

    python benchmarks/bench_toy.py [--seconds 2] [--sizes 12 120 1200]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import gymnasium as gym
import numpy as np

import bcmdp  # noqa: F401  (registers the ids)
from bcmdp.envs.toy import oracle_action


def steps_per_second(env: gym.vector.VectorEnv, seconds: float) -> float:
    n = env.num_envs
    actions = np.random.default_rng(0).uniform(-1, 1, size=(100, n, 2)).astype(np.float32)
    env.reset(seed=0)
    for a in actions[:10]:  # warm up
        env.step(a)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for a in actions:
            env.step(a)
        steps += len(actions) * n
    return steps / (time.perf_counter() - start)


def oracle_steps_per_second(env: gym.vector.VectorEnv, seconds: float) -> float:
    """Env plus the scripted oracle (policy cost included), the loop an evaluation runs."""
    obs, _ = env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            obs, *_ = env.step(oracle_action(obs))
        steps += 100 * env.num_envs
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="measuring time per configuration")
    parser.add_argument("--sizes", type=int, nargs="+", default=[12, 120, 1200], help="numbers of sub-envs")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    print(f"python {platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}")
    print(f"pinned to cores {cores}; {args.seconds:g} s per configuration; random actions unless noted")
    print(f"{'env':<44}{'num_envs':>9}{'steps/s':>14}")
    baseline = {}
    for n in args.sizes:
        if n > 120:
            continue
        sync = gym.make_vec("bcmdp/Toy-v0", num_envs=n, vectorization_mode="sync")
        baseline[n] = steps_per_second(sync, args.seconds)
        print(f"{'SyncVectorEnv(ToyBCMDP) [baseline]':<44}{n:>9}{baseline[n]:>14,.0f}")
        sync.close()
    for n in args.sizes:
        vec = gym.make_vec("bcmdp/Toy-v0", num_envs=n)
        sps = steps_per_second(vec, args.seconds)
        ratio = f"  ({sps / baseline[n]:.1f}x baseline)" if n in baseline else ""
        print(f"{'ToyVectorEnv (batched numpy)':<44}{n:>9}{sps:>14,.0f}{ratio}")
        osps = oracle_steps_per_second(vec, args.seconds)
        print(f"{'ToyVectorEnv + oracle_action':<44}{n:>9}{osps:>14,.0f}")
        vec.close()


if __name__ == "__main__":
    main()
