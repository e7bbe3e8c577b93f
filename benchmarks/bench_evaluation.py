"""Speed of ``bcmdp.evaluation.evaluate`` against the raw vector env it drives, measured in one run.

    python benchmarks/bench_evaluation.py                       # the full metaworld protocol on MT10
    python benchmarks/bench_evaluation.py --episodes 5          # 5 episodes per task (a tenth of it)
    python benchmarks/bench_evaluation.py --strategy sync async # compare vector strategies

For each vector strategy: the raw throughput of ``gym.make_vec(ENV)`` stepped with zero actions in
lockstep episodes of ``--steps`` steps (reset between episodes, as the evaluation does), measured before
and after the evaluation; then the ``metaworld`` protocol (``--episodes`` per task, default 50, x
``--steps`` steps, default 500) for the trivial all-zeros policy. Prints env steps per second of both,
their ratio, and the evaluation's wall time (and, for fewer episodes, the projected full-protocol time).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import bcmdp  # noqa: F401  (registers the ids)
from bcmdp.evaluation import evaluate


def raw_throughput(env_id: str, strategy: str, steps: int, episodes: int, seed: int) -> float:
    """Env steps per second of the bare vector env: ``episodes`` lockstep episodes of zero actions."""
    envs = gym.make_vec(
        env_id,
        max_episode_steps=steps,
        vector_strategy=strategy,
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    actions = np.zeros(envs.action_space.shape, dtype=np.float32)
    envs.reset(seed=seed)
    start = time.perf_counter()
    for episode in range(episodes):
        if episode:
            envs.reset()
        for _ in range(steps):
            envs.step(actions)
    elapsed = time.perf_counter() - start
    n = envs.num_envs
    envs.close()
    return n * steps * episodes / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="bcmdp/MT10-v0")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per task (the protocol: 50)")
    parser.add_argument("--steps", type=int, default=500, help="steps per episode (the protocol: 500)")
    parser.add_argument("--raw-episodes", type=int, default=2, help="episodes per raw-throughput measurement")
    parser.add_argument("--strategy", nargs="+", default=["async"], choices=["sync", "async"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(
        f"{args.env}: metaworld protocol, zeros policy, {args.episodes} episodes/task x {args.steps} steps "
        f"(full protocol: 50 x 500)"
    )
    for strategy in args.strategy:
        before = raw_throughput(args.env, strategy, args.steps, args.raw_episodes, args.seed)
        start = time.perf_counter()
        result = evaluate(
            "zeros",
            args.env,
            protocol="metaworld",
            episodes_per_task=args.episodes,
            max_episode_steps=args.steps,
            vector_strategy=strategy,
            seed=args.seed,
        )
        wall = time.perf_counter() - start
        after = raw_throughput(args.env, strategy, args.steps, args.raw_episodes, args.seed)
        raw = (before + after) / 2
        run = result["run"]
        eval_rate = run["env_steps"] / run["wall_s"]
        print(f"\n[{strategy}] {result['overall']['n_tasks']} sub-envs, {run['env_steps']} env steps")
        print(f"  raw vector env          {raw:9.0f} env steps/s  (before {before:.0f}, after {after:.0f})")
        print(f"  evaluate() loop         {eval_rate:9.0f} env steps/s  = {eval_rate / raw:.2f} x raw")
        print(f"  evaluate() wall time    {wall:9.1f} s (env build and close included)")
        if args.episodes != 50 or args.steps != 500:
            full = result["overall"]["n_tasks"] * 50 * 500 / eval_rate
            print(f"  projected full protocol {full:9.1f} s (50 x 500 per task at the loop's rate)")


if __name__ == "__main__":
    main()
