"""A single Meta-World task (``bcmdp/MT1-v0``): SAC with the paper's hyperparameters should solve an
easy task such as ``reach`` in some thousands of steps. Prints the learning curve and the final success.

    python scripts/learn_single_task.py --task reach --steps 10000
    python scripts/learn_single_task.py --task push --agent care --steps 50000 --run-dir runs/push

One torch thread (``num_threads=1``); bf16 is the agent's automatic choice (``--set bf16=true`` or
``false`` forces it); the precision and the CPU are printed at the start.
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
    p.add_argument("--task", default="reach")
    p.add_argument("--agent", default="sac", help="a preset, or sac / care (the paper's MT10 presets)")
    p.add_argument("--steps", type=int, default=10_000, help="env steps (one task)")
    p.add_argument("--eval-every", type=int, default=1_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run-dir", default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    overrides = ["num_threads=1", *args.overrides]
    cfg = TrainConfig(
        env_id="bcmdp/MT1-v0",
        task=args.task,
        agent=args.agent,
        steps_per_task=args.steps,
        eval_every=args.eval_every,
        eval_episodes=10,
        seed=args.seed,
        run_dir=args.run_dir or f"runs/mt1-{args.task}-{args.agent}-s{args.seed}",
        eval_vector_strategy="sync",
        interpret=False,
        progress=not args.no_progress,
        agent_overrides=tuple(overrides),
    )
    trainer = Trainer(cfg)
    print(precision_line(trainer.agent, trainer.device))
    try:
        trainer.run()
    finally:
        trainer.close()
    records = print_run(cfg.run_dir)
    return 0 if records["all"]["overall"]["success_rate"] >= 0.8 else 1


if __name__ == "__main__":
    sys.exit(main())
