"""Evidence that CARE learns and uses the task metadata, on the toy family (seconds to minutes on a CPU).

a) CARE on ``bcmdp/Toy-v0`` (12 tasks): success of the deterministic policy on every task.
b) ``bcmdp/Toy-ZS-v0``: CARE and an id-only multi-task SAC (``sac-toy``: state + one-hot task id, no
   language embedding) trained on the train split, evaluated on the held-out tasks. A held-out task's
   one-hot id was never seen in training, so SAC has no way to tell what it should do; CARE reads the
   held-out task's description embedding, whose words (skill, colour) it has seen in other tasks.

    python scripts/learn_toy.py                 # both parts, seed 0
    python scripts/learn_toy.py --part b --agents care-toy sac-toy
    python scripts/learn_toy.py --part a --steps-per-task 1500 --seed 1

The evaluation is bcmdp's ``care`` protocol (fixed goal per task and seed, 5 episodes per task) on
the toy's 50-step episodes.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from agents.trainer import TrainConfig, Trainer

FAST = ("num_threads=1",)


def train(
    env_id: str,
    agent: str,
    steps_per_task: int,
    seed: int,
    run_dir: str,
    eval_every: int,
    goals: str = "resample",
) -> Trainer:
    """One quiet training run; ``goals="resample"`` (a fresh layout every episode) so that a policy must
    read the marker positions from the state rather than memorise one layout per task."""
    cfg = TrainConfig(
        env_id=env_id,
        goals=goals,
        agent=agent,
        steps_per_task=steps_per_task,
        eval_every=eval_every,
        seed=seed,
        run_dir=run_dir,
        interpret=False,
        tensorboard=False,
        progress=False,
        agent_overrides=FAST,
    )
    trainer = Trainer(cfg, quiet=True)
    try:
        trainer.run()
    finally:
        trainer.close()
    return trainer


def curve(trainer: Trainer, split: str) -> list[tuple[int, float]]:
    return [(s, r["overall"]["success_rate"]) for s, r in trainer.evaluations[split]]


def part_a(
    steps_per_task: int = 1500,
    seed: int = 0,
    eval_every: int = 250,
    root: str | None = None,
    goals: str = "fixed",
) -> dict:
    """CARE on Toy-v0 (default: the paper's fixed-goal protocol, one layout per task and seed);
    returns {"curve": [(step, success)], "final": .., "tasks": {task: success}}."""
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = str(Path(root or tmp) / f"toy-care-{goals}")
        t = train("bcmdp/Toy-v0", "care-toy", steps_per_task, seed, run_dir, eval_every, goals=goals)
    final = t.evaluations["all"][-1][1]
    return {
        "curve": curve(t, "all"),
        "final": final["overall"]["success_rate"],
        "tasks": {x["task"]: x["success_rate"] for x in final["tasks"]},
    }


def part_b(
    steps_per_task: int = 1500,
    seed: int = 0,
    eval_every: int = 500,
    root: str | None = None,
    agents: tuple[str, ...] = ("care-toy", "sac-toy"),
) -> dict:
    """CARE vs id-only SAC on Toy-ZS: {agent: {"train": curve, "test": curve, "test_tasks": {...}}}."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for agent in agents:
            t = train(
                "bcmdp/Toy-ZS-v0",
                agent,
                steps_per_task,
                seed,
                str(Path(root or tmp) / f"zs-{agent}"),
                eval_every,
            )
            test_final = t.evaluations["test"][-1][1]
            out[agent] = {
                "train": curve(t, "train"),
                "test": curve(t, "test"),
                "test_tasks": {x["task"]: x["success_rate"] for x in test_final["tasks"]},
            }
    return out


def _fmt(c: list[tuple[int, float]]) -> str:
    return "  ".join(f"{s}:{v:.2f}" for s, v in c)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("a", "b", "both"), default="both")
    p.add_argument("--steps-per-task", type=int, default=1500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run-root", default=None, help="keep the run folders here (default: temporary)")
    p.add_argument("--goals-a", default="fixed", help="part a: 'fixed' (paper protocol) or 'resample'")
    p.add_argument("--agents", nargs="+", default=["care-toy", "sac-toy"], help="part b: presets to compare")
    args = p.parse_args(argv)
    ok = True
    if args.part in ("a", "both"):
        a = part_a(args.steps_per_task, args.seed, root=args.run_root, goals=args.goals_a)
        print(
            f"a) CARE on bcmdp/Toy-v0, seed {args.seed}, {args.steps_per_task} steps per task, "
            f"goals={args.goals_a}"
        )
        print(f"   success by steps per task: {_fmt(a['curve'])}")
        print(f"   final success {a['final']:.3f} (target >= 0.9)")
        print("   per task: " + ", ".join(f"{k} {v:.1f}" for k, v in a["tasks"].items()))
        ok &= a["final"] >= 0.9
    if args.part in ("b", "both"):
        b = part_b(args.steps_per_task, args.seed, root=args.run_root, agents=tuple(args.agents))
        print(
            f"b) bcmdp/Toy-ZS-v0, seed {args.seed}, {args.steps_per_task} steps per task on the train split, "
            "goals=resample (a fresh layout every episode)"
        )
        for agent, r in b.items():
            print(f"   {agent:9s} train tasks: {_fmt(r['train'])}")
            print(f"   {agent:9s} held out:    {_fmt(r['test'])}")
            print(
                f"   {agent:9s} held out per task (final): "
                + ", ".join(f"{k} {v:.1f}" for k, v in r["test_tasks"].items())
            )
        if {"care-toy", "sac-toy"} <= set(b):
            care, sac = b["care-toy"]["test"][-1][1], b["sac-toy"]["test"][-1][1]
            print(f"   held-out success, final: CARE {care:.3f} vs id-only SAC {sac:.3f}")
            ok &= care > sac
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
