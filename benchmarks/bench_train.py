"""End-to-end training throughput on MT10: env steps/s of ``agents.train``'s loop, measured in one run.

Two phases of the same run, one sub-env per task, 150-step episodes:

- the random phase (uniform actions, no updates): the env + replay-buffer cost alone;
- the learning phase (one CARE update of 128 x 10 transitions per vector step): the training speed.

Prints env steps/s (all tasks together), vector steps/s (= env steps per task per second) and updates/s
of each phase, plus the thread count and precision, so figures from different machines compare.

    python benchmarks/bench_train.py                         # CARE, bf16, 1 thread
    python benchmarks/bench_train.py --fp32 --threads 2
"""

from __future__ import annotations

import argparse
import csv
import os
import tempfile
import time

import torch

from agents.trainer import TrainConfig, Trainer


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-id", default="bcmdp/MT10-v0")
    p.add_argument("--agent", default="care")
    p.add_argument("--episodes", type=int, default=2, help="learning-phase episodes to time (150 steps each)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--fp32", action="store_true")
    args = p.parse_args(argv)
    horizon = 150
    overrides = [f"init_steps={horizon}", f"num_threads={args.threads}", f"bf16={str(not args.fp32).lower()}"]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            env_id=args.env_id,
            agent=args.agent,
            steps_per_task=10**9,
            eval_every=0,
            run_dir=os.path.join(tmp, "run"),
            interpret=False,
            tensorboard=False,
            progress=False,
            agent_overrides=tuple(overrides),
        )
        t0 = time.perf_counter()
        trainer = Trainer(cfg, stop_after_steps=horizon * (1 + args.episodes), quiet=True)
        build = time.perf_counter() - t0
        try:
            trainer.run()
        finally:
            trainer.close()
        with open(os.path.join(tmp, "run", "train.csv"), newline="") as fh:
            rows = list(csv.DictReader(fh))
    n = trainer.n_envs
    print(
        f"{args.env_id}, {trainer.preset}, {n} sub-envs (sync), "
        f"batch {trainer.agent_config.batch_per_task} x {n}, "
        f"{'fp32' if args.fp32 else 'bf16 autocast'}, torch threads {torch.get_num_threads()}, "
        f"device {trainer.device}, os.cpu_count() {os.cpu_count()}; build {build:.1f} s"
    )
    print(f"{'phase':28s} {'env steps/s':>12s} {'vector steps/s':>15s} {'updates/s':>10s}")
    random_phase, learning = rows[0], rows[1:]
    for label, sel in (
        ("random actions, no updates", [random_phase]),
        ("learning (1 update/step)", learning),
    ):
        wall = sum(float(r["wall_s"]) for r in sel)
        steps = horizon * len(sel)
        upd = sum(float(r["updates_per_s"]) * float(r["wall_s"]) for r in sel)
        print(f"{label:28s} {steps * n / wall:12.1f} {steps / wall:15.2f} {upd / wall:10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
