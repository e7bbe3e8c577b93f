"""Regenerate bcmdp's shipped table of Meta-World goal variations.

Meta-World builds its MT benchmarks by resetting every task 50 times to draw 50 goal variations ("rand
vecs"), which is most of the ~54 s that ``gym.make_vec("Meta-World/MT50")`` takes. bcmdp draws them
once, with Meta-World's own procedure (``metaworld.MT50(seed=SEED)``), and ships the result, so building
an environment only compiles MuJoCo models. The table also records, per variation, the goal that the
reset observation shows, from which the observation space's goal bounds are derived.

    python scripts/make_variation_table.py            # writes bcmdp/data/variations/metaworld-v3.npz
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from pathlib import Path

import numpy as np

from bcmdp.io import atomic_write

SEED = 0
OUT = Path(__file__).resolve().parents[1] / "bcmdp" / "data" / "variations" / "metaworld-v3.npz"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()

    import metaworld
    import mujoco

    start = time.perf_counter()
    benchmark = metaworld.MT50(seed=args.seed)
    arrays: dict[str, np.ndarray] = {}
    names = list(benchmark.train_classes)
    for env_name in names:
        datas = [pickle.loads(t.data) for t in benchmark.train_tasks if t.env_name == env_name]
        rand_vecs = np.stack([d["rand_vec"] for d in datas]).astype(np.float64)
        env = benchmark.train_classes[env_name]()
        env.set_task([t for t in benchmark.train_tasks if t.env_name == env_name][0])
        reset_obs = []
        for rand_vec in rand_vecs:
            env._last_rand_vec = rand_vec
            obs, _ = env.reset()
            assert np.array_equal(env._last_rand_vec, rand_vec), f"{env_name}: reset replaced the variation"
            reset_obs.append(obs)
        env.close()
        arrays[f"{env_name}/rand_vec"] = rand_vecs
        arrays[f"{env_name}/reset_obs"] = np.stack(reset_obs)
        arrays[f"{env_name}/goal_space"] = np.stack([env.goal_space.low, env.goal_space.high])
        print(f"{env_name:28s} {rand_vecs.shape}")
    meta = {
        "source": f"metaworld.MT50(seed={args.seed}) rand_vecs, {metaworld.__name__} "
        f"{__import__('importlib.metadata').metadata.version('metaworld')}, mujoco {mujoco.__version__}",
        "seed": args.seed,
        "tasks": names,
        "n_variations": 50,
    }
    arrays["meta"] = np.array(json.dumps(meta))
    with atomic_write(args.out) as f:
        np.savez_compressed(f, **arrays)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e3:.0f} kB) in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
