"""Train Stable-Baselines3's SAC on the toy's training tasks and save it for ``bcmdp evaluate``.

    python examples/sb3_toy.py --steps 1000 --out sac_toy.zip
    bcmdp evaluate --policy sac_toy.zip --env bcmdp/Toy-ZS-v0 --split test --out sac.json

One torch thread: on a 2-core machine whose other core is busy (the env, other jobs), 1,000 toy steps
took 518 s with torch's default of two threads and 66 s with one (a loaded 2-vCPU AMD EPYC without AMX).
"""

import argparse

import gymnasium as gym
import torch
from stable_baselines3 import SAC

import bcmdp  # noqa: F401  (registers the bcmdp/... ids)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="sac_toy.zip")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = SAC("MultiInputPolicy", gym.make("bcmdp/Toy-ZS-v0"), learning_starts=100, seed=args.seed)
    model.learn(total_timesteps=args.steps)
    model.save(args.out)
    print(f"trained {args.steps} steps on the train tasks of bcmdp/Toy-ZS-v0; saved {args.out}")


if __name__ == "__main__":
    main()
