"""Build and step speed of bcmdp's Meta-World envs against Meta-World's own, measured in one run.

    python benchmarks/bench_metaworld.py                 # everything (about 3 minutes on 2 cores)
    python benchmarks/bench_metaworld.py --skip-build    # stepping only

Prints: MT50 build time (all 50 sub-envs, reset once) for ``gym.make_vec("bcmdp/MT50-v0")`` and
``gym.make_vec("Meta-World/MT50")`` with the bcmdp cost broken down; MT10 sync vector-env throughput of
both with the same random actions (rounds interleaved, median reported); bcmdp MT10 async vs sync.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import bcmdp  # noqa: F401  (registers bcmdp ids)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def build_mt50() -> dict[str, float]:
    import metaworld  # noqa: F401
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from bcmdp.context import TaskContexts
    from bcmdp.envs.metaworld import variation_table
    from bcmdp.suites import SUITES

    results = {}

    def bcmdp_build():
        envs = gym.make_vec("bcmdp/MT50-v0")
        envs.reset(seed=0)
        return envs

    envs, results["bcmdp MT50 build + reset"] = timed(bcmdp_build)  # cold: first use of the tables
    envs.close()

    def compile_only():
        sims = [cls() for cls in ALL_V3_ENVIRONMENTS.values()]
        for s in sims:
            s.close()

    variation_table.cache_clear()
    _, results["  of which: variation table load"] = timed(variation_table)
    _, results["  of which: contexts (embedding table lookup)"] = timed(lambda: TaskContexts(SUITES["MT50"]))
    _, results["  of which: constructing the 50 MuJoCo envs (compile)"] = timed(compile_only)
    accounted = sum(v for k, v in results.items() if k.startswith("  of which"))
    results["  of which: the rest (50 resets, vector env, wrappers)"] = (
        results["bcmdp MT50 build + reset"] - accounted
    )

    def async_build():
        envs = gym.make_vec("bcmdp/MT50-v0", vector_strategy="async")
        envs.reset(seed=0)
        return envs

    envs, results["bcmdp MT50 build + reset, async"] = timed(async_build)
    envs.close()

    def metaworld_build():
        envs = gym.make_vec("Meta-World/MT50", seed=0)
        envs.reset(seed=0)
        return envs

    envs, results["Meta-World MT50 build + reset"] = timed(metaworld_build)
    envs.close()
    return results


def steps_per_second(envs, actions: np.ndarray) -> float:
    envs.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        envs.step(a)
    return actions.shape[0] * actions.shape[1] / (time.perf_counter() - start)


def step_mt10(n_steps: int, rounds: int) -> dict[str, float]:
    ours = gym.make_vec("bcmdp/MT10-v0")
    theirs = gym.make_vec("Meta-World/MT10", seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(n_steps, 10, 4)).astype(np.float32)
    a, b = [], []
    for _ in range(rounds):
        a.append(steps_per_second(ours, actions))
        b.append(steps_per_second(theirs, actions))
    ours.close()
    theirs.close()
    async_envs = gym.make_vec("bcmdp/MT10-v0", vector_strategy="async")
    c = [steps_per_second(async_envs, actions) for _ in range(rounds)]
    async_envs.close()
    return {
        "bcmdp MT10 sync": statistics.median(a),
        "Meta-World MT10 sync": statistics.median(b),
        "bcmdp MT10 async": statistics.median(c),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-build", action="store_true")
    parser.add_argument("--steps", type=int, default=500, help="vector steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    if not args.skip_build:
        build = build_mt50()
        print("MT50 build (all 50 sub-envs, reset once), seconds:")
        for k, v in build.items():
            print(f"  {k:55s} {v:7.2f}")
        ratio = build["Meta-World MT50 build + reset"] / build["bcmdp MT50 build + reset"]
        print(f"  speed-up over Meta-World (sync): {ratio:.1f}x")
        ratio = build["Meta-World MT50 build + reset"] / build["bcmdp MT50 build + reset, async"]
        print(f"  speed-up over Meta-World (bcmdp async): {ratio:.1f}x")

    step = step_mt10(args.steps, args.rounds)
    print(
        f"MT10 random-action throughput, env steps/s (median of {args.rounds} rounds of {args.steps} x 10):"
    )
    for k, v in step.items():
        print(f"  {k:55s} {v:9.0f}")
    print(f"  bcmdp / Meta-World (sync): {step['bcmdp MT10 sync'] / step['Meta-World MT10 sync']:.2f}")
    print(f"  bcmdp async / sync:        {step['bcmdp MT10 async'] / step['bcmdp MT10 sync']:.2f}")


if __name__ == "__main__":
    main()
