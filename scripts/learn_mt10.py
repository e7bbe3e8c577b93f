"""CARE on Meta-World MT10: train, then print the learning curve and the per-task success.

The CARE paper trains 2M steps per task (10 seeds); a 2-vCPU machine affords a few tens of thousands,
so this is a check that learning starts, not a reproduction of the paper's table. Everything else is
the paper's setting (150-step episodes, one fixed goal per task, batch 128 x 10, 1500 random steps,
evaluation on 5 episodes per task). Run it with, e.g.::

    python scripts/learn_mt10.py --steps-per-task 20000 --eval-every 2500 --run-dir runs/mt10-care-s0
    python scripts/learn_mt10.py --resume runs/mt10-care-s0      # continue an interrupted run

Extra ``--set FIELD=VALUE`` arguments change the agent preset. The script adds ``num_threads=1`` (the
faster setting on a 2-core machine whose other core steps the envs) and leaves bf16 to the agent's
automatic choice: bf16 autocast where the device has fast bf16 matmuls (a CPU with AMX, a bf16 GPU),
fp32 elsewhere (without AMX, bf16 made CARE updates 2.6x slower); ``--set bf16=true`` or ``false``
forces it. The precision and the CPU are printed at the start.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _learning import precision_line, print_run  # noqa: E402

from agents.trainer import TrainConfig, Trainer  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-id", default="bcmdp/MT10-v0")
    p.add_argument("--agent", default="care-mt10")
    p.add_argument("--steps-per-task", type=int, default=20_000)
    p.add_argument("--eval-every", type=int, default=2_500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run-dir", default="runs/mt10-care-s0")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--resume", action="store_true", help="continue the run folder's checkpoint")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    overrides = ["num_threads=1", *args.overrides]
    cfg = TrainConfig(
        env_id=args.env_id,
        agent=args.agent,
        steps_per_task=args.steps_per_task,
        eval_every=args.eval_every,
        seed=args.seed,
        run_dir=args.run_dir,
        eval_vector_strategy="sync",
        progress=not args.no_progress,
        agent_overrides=tuple(overrides),
    )
    trainer = Trainer(cfg, resume=args.resume)
    print(precision_line(trainer.agent, trainer.device))
    try:
        trainer.run()
    finally:
        trainer.close()
    print_run(args.run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
