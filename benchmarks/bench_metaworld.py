"""Step and build speed of bcmdp's Meta-World envs against Meta-World's own and the physics floor, in one run.

    python benchmarks/bench_metaworld.py                    # everything (about 10 minutes on 2 busy cores)
    python benchmarks/bench_metaworld.py --skip-build       # stepping only
    python benchmarks/bench_metaworld.py --suites MT10 --skip-build --breakdown
    python benchmarks/bench_metaworld.py --profile pick-place   # cProfile of both step paths on one task

Stepping (per suite, sync vector envs, the same uniform random actions, rounds interleaved, median):
``gym.make_vec("bcmdp/<suite>-v0")`` (the fast step, on by default), its sub-envs stepped one by one
(what the vector env adds), the same with ``fast_step=False``
(Meta-World's own step inside bcmdp), ``gym.make_vec("Meta-World/<suite>")``, and the physics floor:
bcmdp's own simulators driven by the same actions, timing only ``mj_step`` with Meta-World's frame skip
(5). Prints env steps/s, bcmdp over Meta-World, and bcmdp's step time as a multiple of the floor's
(the issue's goals: at least 2.5x Meta-World on MT10, within 3x of the floor on the task mix).

``--breakdown``: microseconds per env step of the fast step's parts (action, ``mj_step``,
``mj_forward``, observation, reward) and of Meta-World's step, per task, in the same process.

Build (unless ``--skip-build``): all 50 MT50 sub-envs built and reset once, each variant in a fresh
process, in interleaved rounds (``--build-rounds``, the fastest counts): bcmdp with an empty
compiled-model cache (cold: compiles and fills it), bcmdp with that cache (warm), bcmdp with the cache
off (``BCMDP_MODEL_CACHE=0``: the path before the cache); then ``gym.make_vec("Meta-World/MT50")``
once. The cache lives in a temporary folder that is deleted
afterwards (it takes about 0.75 GB: the envs do not render, so their models have no textures). Goals:
warm at least 20x faster than Meta-World, cold no slower than the cache off.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time

import gymnasium as gym
import mujoco
import numpy as np
from _machine import cpu_description

import bcmdp  # noqa: F401  (registers bcmdp ids)
from bcmdp.envs.metaworld import MetaWorldBCMDP
from bcmdp.suites import SUITES


def vector_rate(envs: gym.vector.VectorEnv, actions: np.ndarray) -> float:
    """Env steps per second of ``envs`` stepped with ``actions`` (vector steps, sub-envs, 4) after a reset."""
    envs.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    return actions.shape[0] * actions.shape[1] / (time.perf_counter() - start)


def sub_env_rate(envs: gym.vector.VectorEnv, actions: np.ndarray) -> float:
    """Env steps per second of ``envs``' sub-envs stepped one by one, without the vector env around them."""
    envs.reset(seed=0)
    start = time.perf_counter()
    for step_actions in actions:
        for env, action in zip(envs.envs, step_actions):
            env.step(action)
    return actions.shape[0] * actions.shape[1] / (time.perf_counter() - start)


def floor_rate(envs: gym.vector.VectorEnv, actions: np.ndarray) -> float:
    """Env steps per second of physics alone: each sub-env's simulator moved by the same actions as
    Meta-World moves it (mocap target, gripper), timing only ``mj_step(model, data, frame_skip)``."""
    envs.reset(seed=0)
    sims = []
    for env in envs.envs:
        bcmdp_env = env.unwrapped
        sims.append(bcmdp_env._sims[bcmdp_env.task])
    physics = 0.0
    for step_actions in actions:
        for sim, action in zip(sims, step_actions):
            delta = np.clip(action[:3], -1, 1) * sim.action_scale
            sim.data.mocap_pos[0] = np.clip(sim.data.mocap_pos[0] + delta, sim.mocap_low, sim.mocap_high)
            sim.data.ctrl[:] = (action[3], -action[3])
            start = time.perf_counter()
            mujoco.mj_step(sim.model, sim.data, nstep=sim.frame_skip)
            physics += time.perf_counter() - start
    return actions.shape[0] * actions.shape[1] / physics


def stepping(suite: str, n_steps: int, rounds: int) -> dict[str, float]:
    fast = gym.make_vec(f"bcmdp/{suite}-v0")
    slow = gym.make_vec(f"bcmdp/{suite}-v0", fast_step=False)
    theirs = gym.make_vec(f"Meta-World/{suite}", seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(n_steps, fast.num_envs, 4)).astype(np.float32)
    rates: dict[str, list[float]] = {
        "bcmdp": [],
        "bcmdp sub-envs, no vector env": [],
        "bcmdp fast_step=False": [],
        "Meta-World": [],
        "floor": [],
    }
    for _ in range(rounds):
        rates["bcmdp"].append(vector_rate(fast, actions))
        rates["bcmdp sub-envs, no vector env"].append(sub_env_rate(fast, actions))
        rates["bcmdp fast_step=False"].append(vector_rate(slow, actions))
        rates["Meta-World"].append(vector_rate(theirs, actions))
        rates["floor"].append(floor_rate(fast, actions))
    for envs in (fast, slow, theirs):
        envs.close()
    return {name: statistics.median(values) for name, values in rates.items()}


def breakdown(tasks: tuple[str, ...], n_steps: int) -> dict[str, np.ndarray]:
    """Per task: microseconds per step of the fast step's parts and of Meta-World's own step."""
    parts = ("action", "mj_step", "mj_forward", "observation", "reward", "total", "Meta-World step")
    out = {}
    actions = np.random.default_rng(1).uniform(-1, 1, size=(n_steps, 4)).astype(np.float32)
    clock = time.perf_counter
    for task in tasks:
        env = MetaWorldBCMDP(suite="MT50", task=task)
        env.reset(seed=0, options={"variation": 0})
        stepper, sim = env._steppers[task], env._sims[task]
        spent = np.zeros(len(parts))
        for action in actions:
            t0 = clock()
            stepper._apply_action(action)
            t1 = clock()
            mujoco.mj_step(sim.model, sim.data, nstep=sim.frame_skip)
            t2 = clock()
            mujoco.mj_forward(sim.model, sim.data)
            t3 = clock()
            obs = stepper._observe()
            t4 = clock()
            stepper.task.evaluate(action, obs)
            t5 = clock()
            spent[:5] += (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)
        env.reset(seed=0, options={"variation": 0})
        start = clock()
        for action in actions:
            stepper.step(action)
        spent[5] = clock() - start
        env.reset(seed=0, options={"variation": 0})
        start = clock()
        for action in actions:
            sim.step(action)
        spent[6] = clock() - start
        out[task] = spent / n_steps * 1e6
        env.close()
    return {"parts": parts, **out}


def profile(task: str, n_steps: int) -> None:
    actions = np.random.default_rng(2).uniform(-1, 1, size=(n_steps, 4)).astype(np.float32)
    for fast_step in (False, True):
        env = MetaWorldBCMDP(suite="MT50", task=task, fast_step=fast_step)
        env.reset(seed=0)
        profiler = cProfile.Profile()
        profiler.enable()
        for action in actions:
            env.step(action)
        profiler.disable()
        print(
            f"\n=== cProfile, {task}, {n_steps} steps, fast_step={fast_step} (times include the profiler's)"
        )
        pstats.Stats(profiler).sort_stats("tottime").print_stats(14)


BUILD_VARIANTS = {
    "bcmdp, cache cold": {},
    "bcmdp, cache warm": {},
    "bcmdp, cache off": {"BCMDP_MODEL_CACHE": "0"},
    "Meta-World": {},
}


def build_one(variant: str) -> float:
    """Seconds to build and reset MT50 (runs in its own process)."""
    start = time.perf_counter()
    if variant == "Meta-World":
        envs = gym.make_vec("Meta-World/MT50", seed=0)
    else:
        envs = gym.make_vec("bcmdp/MT50-v0")
    envs.reset(seed=0)
    elapsed = time.perf_counter() - start
    envs.close()
    return elapsed


def _build_in_fresh_process(variant: str, cache: str) -> float:
    env = {**os.environ, "BCMDP_CACHE_DIR": cache, **BUILD_VARIANTS[variant]}
    out = subprocess.run(
        [sys.executable, __file__, "--build-one", variant],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])["seconds"]


def build_mt50(rounds: int) -> dict[str, float]:
    """Seconds to build MT50 per variant, the fastest of ``rounds`` interleaved rounds (cold, warm, off
    take turns, so a burst of other load hits them alike; each cold round starts from an empty cache
    folder); Meta-World's build, about 9x slower than any of them, once."""
    times: dict[str, list[float]] = {v: [] for v in BUILD_VARIANTS}
    for _ in range(rounds):
        with tempfile.TemporaryDirectory(prefix="bcmdp-bench-cache-") as cache:
            for variant in ("bcmdp, cache cold", "bcmdp, cache warm", "bcmdp, cache off"):
                times[variant].append(_build_in_fresh_process(variant, cache))
    times["Meta-World"].append(_build_in_fresh_process("Meta-World", tempfile.gettempdir()))
    results = {}
    for variant, seconds in times.items():
        results[variant] = min(seconds)
        each = ", ".join(f"{t:.2f}" for t in seconds)
        print(f"  {variant:30s} {results[variant]:7.2f} s   (rounds: {each})", flush=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", nargs="+", default=["MT10", "MT50"], choices=["MT10", "MT50"])
    parser.add_argument("--steps", type=int, default=200, help="vector steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--skip-build", action="store_true")
    parser.add_argument("--build-rounds", type=int, default=3, help="interleaved rounds of the MT50 build")
    parser.add_argument("--build-only", action="store_true", help="only the MT50 build comparison")
    parser.add_argument("--breakdown", action="store_true", help="per-task breakdown of a step (us)")
    parser.add_argument("--breakdown-steps", type=int, default=300)
    parser.add_argument("--profile", metavar="TASK", help="cProfile both step paths on TASK, then exit")
    parser.add_argument("--build-one", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.build_one:
        print(json.dumps({"seconds": build_one(args.build_one)}))
        return
    if args.profile:
        profile(args.profile, args.breakdown_steps)
        return

    print(f"CPU: {cpu_description()}; MuJoCo {mujoco.__version__}")
    for suite in [] if args.build_only else args.suites:
        rates = stepping(suite, args.steps, args.rounds)
        print(f"\n{suite} sync stepping, env steps/s (median, {args.rounds} x {args.steps} vector steps):")
        for name, rate in rates.items():
            print(f"  {name:30s} {rate:9.0f}   ({1e6 / rate:6.1f} us per env step)")
        print(f"  bcmdp / Meta-World:             {rates['bcmdp'] / rates['Meta-World']:.2f}x")
        print(f"  bcmdp / bcmdp fast_step=False:  {rates['bcmdp'] / rates['bcmdp fast_step=False']:.2f}x")
        print(f"  bcmdp step time / physics floor: {rates['floor'] / rates['bcmdp']:.2f}x")
        if args.breakdown:
            table = breakdown(SUITES[suite].tasks, args.breakdown_steps)
            parts = table.pop("parts")
            print(f"\n{suite} per-step breakdown, us ({args.breakdown_steps} steps per task):")
            print("  " + f"{'task':26s}" + "".join(f"{p:>14s}" for p in parts))
            for task, row in table.items():
                print("  " + f"{task:26s}" + "".join(f"{v:14.1f}" for v in row))
            mean = np.mean(list(table.values()), axis=0)
            print("  " + f"{'mean':26s}" + "".join(f"{v:14.1f}" for v in mean))

    if not args.skip_build:
        print(
            f"\nMT50 build + reset (all 50 sub-envs, reset once), each in a fresh process, fastest of "
            f"{args.build_rounds} interleaved rounds:"
        )
        build = build_mt50(args.build_rounds)
        print(f"  warm vs Meta-World:  {build['Meta-World'] / build['bcmdp, cache warm']:.1f}x faster")
        print(
            f"  cold vs cache off:   {build['bcmdp, cache cold'] / build['bcmdp, cache off']:.2f}x the time"
        )
        print(f"  cache off vs Meta-World: {build['Meta-World'] / build['bcmdp, cache off']:.1f}x faster")


if __name__ == "__main__":
    main()
