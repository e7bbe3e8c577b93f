"""End-to-end training throughput on MT10: env steps/s of ``agents.train``'s loop, measured in one run.

Two phases of the same run, one sub-env per task, 150-step episodes:

- the random phase (uniform actions, no updates): the env + replay-buffer cost alone;
- the learning phase (one CARE update of 128 x 10 transitions per vector step): the training speed.

Prints env steps/s (all tasks together), vector steps/s (= env steps per task per second) and updates/s
of each phase, plus the thread count and precision, so figures from different machines compare.

    python benchmarks/bench_train.py                         # CARE, 1 thread, bf16 automatic
    python benchmarks/bench_train.py --bf16 false --threads 2

``--bf16 auto`` (the default) is the agent's own choice: bf16 autocast on a CPU with AMX or a bf16 GPU,
fp32 elsewhere. The header names the CPU, whether it has AMX and the precision used.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

from _learning import precision_line  # noqa: E402

from agents.trainer import TrainConfig, Trainer  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-id", default="bcmdp/MT10-v0")
    p.add_argument("--agent", default="care")
    p.add_argument("--episodes", type=int, default=2, help="learning-phase episodes to time (150 steps each)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--bf16", choices=("auto", "true", "false"), default="auto", help="bf16 autocast")
    args = p.parse_args(argv)
    horizon = 150
    overrides = [f"init_steps={horizon}", f"num_threads={args.threads}"]
    if args.bf16 != "auto":
        overrides.append(f"bf16={args.bf16}")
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
        f"bf16 {args.bf16}, "
        f"device {trainer.device}, os.cpu_count() {os.cpu_count()}; build {build:.1f} s"
    )
    print(precision_line(trainer.agent, trainer.device))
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
