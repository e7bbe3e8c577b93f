"""The ``bcmdp`` command line: ``list``, ``describe``, ``embed``, ``demo``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

from bcmdp._errors import unknown
from bcmdp.registration import all_ids
from bcmdp.suites import SUITES, get_suite
from bcmdp.tasks import all_tasks


def _suite_for_id(env_id: str):
    ids = all_ids()
    if env_id not in ids:
        short = {i.removeprefix("bcmdp/"): i for i in ids}
        if env_id in short:
            env_id = short[env_id]
        else:
            raise unknown("environment id", env_id, ids)
    return env_id, ids[env_id]


def cmd_list(args: argparse.Namespace) -> None:
    print("Environment ids:")
    for env_id, suite_name in all_ids().items():
        if suite_name == "MT1":
            print(f"  {env_id:20s} one task (task= required), split all")
            continue
        suite = SUITES[suite_name]
        splits = ", ".join(f"{k} ({len(v)})" for k, v in suite.splits.items())
        print(f"  {env_id:20s} {suite.n_tasks:2d} tasks; splits: {splits}")
    if args.tasks:
        print("\nTasks:")
        for name, spec in all_tasks().items():
            print(f"  {name:28s} {spec.description}")


def cmd_describe(args: argparse.Namespace) -> None:
    from bcmdp.embeddings import DEFAULT_MODEL, embedding_dim

    env_id, suite_name = _suite_for_id(args.env_id)
    if suite_name == "MT1":
        if not args.task:
            raise SystemExit("bcmdp/MT1-v0 serves one task: pass --task NAME (see `bcmdp list --tasks`)")
        suite = get_suite("MT1", task=args.task)
    else:
        suite = SUITES[suite_name]
    model = args.model or DEFAULT_MODEL
    print(
        f"{env_id}: {suite.n_tasks} tasks ({suite.family}); embedding model {model} "
        f"({embedding_dim(args.model)}-d)"
    )
    for split, tasks in suite.splits.items():
        print(
            f"  split {split!r}: {len(tasks)} tasks" + (" (default)" if split == suite.default_split else "")
        )
    tasks = all_tasks()
    for task_id, name in enumerate(suite.tasks):
        spec = tasks[name]
        splits = [s for s, members in suite.splits.items() if s != "all" and name in members]
        print(f"\n[{task_id}] {name}" + (f"  ({', '.join(splits)})" if splits else ""))
        print(f"    description: {spec.description}")
        for p in spec.paraphrases:
            print(f"    paraphrase:  {p}")
        print(f"    skills: {', '.join(spec.skills)}; objects: {', '.join(spec.objects)}")
        for slot, meaning in spec.slots.items():
            print(f"    {slot}: {meaning}")


def cmd_embed(args: argparse.Namespace) -> None:
    from bcmdp.embeddings import embed_tasks

    names = list(get_suite(args.suite).tasks) if args.suite else list(all_tasks())
    start = time.perf_counter()
    table = embed_tasks(names, model=args.model, cache_dir=args.cache_dir)
    print(
        f"embedded {len(names)} task descriptions with {args.model}: {table.shape[1]}-d, "
        f"{time.perf_counter() - start:.1f} s (cached for later use)"
    )


def cmd_demo(args: argparse.Namespace) -> None:
    import gymnasium as gym
    import numpy as np

    from bcmdp.envs.metaworld import scripted_action

    envs = gym.make_vec(args.env_id, max_episode_steps=args.steps)
    obs, _ = envs.reset(seed=args.seed)
    succeeded = np.zeros(envs.num_envs, dtype=bool)
    returns = np.zeros(envs.num_envs)
    start = time.perf_counter()
    for _ in range(args.steps):
        actions = np.stack([scripted_action(t, s) for t, s in zip(envs.tasks, obs["observation"])])
        obs, reward, _, _, info = envs.step(actions)
        returns += reward
        succeeded |= info["success"] > 0
    elapsed = time.perf_counter() - start
    envs.close()
    print(f"{args.env_id}: one episode per task with Meta-World's scripted policies, seed {args.seed}")
    for task, ok, ret in zip(envs.tasks, succeeded, returns):
        print(f"  {task:24s} success={int(ok)}  return={ret:8.1f}")
    print(f"success rate {succeeded.mean():.2f}; {args.steps * len(envs.tasks) / elapsed:.0f} env steps/s")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bcmdp", description="Block contextual MDPs on Meta-World.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("list", help="environment ids, splits and (with --tasks) every task")
    p.add_argument("--tasks", action="store_true", help="also list every task with its description")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser(
        "describe", help="the tasks of an id: descriptions, skills, objects, observation slots"
    )
    p.add_argument("env_id", help="e.g. bcmdp/MT10-ZS-v0 (the bcmdp/ prefix may be left out)")
    p.add_argument("--task", help="the task, for bcmdp/MT1-v0")
    p.add_argument("--model", default=None, help="embedding model (default: the shipped all-MiniLM-L6-v2)")
    p.set_defaults(func=cmd_describe)

    p = sub.add_parser("embed", help="compute and cache the embedding table of a model")
    p.add_argument("--model", required=True, help="a Hugging Face model id or a local model folder")
    p.add_argument("--suite", default=None, help="only this suite's tasks (default: every task)")
    p.add_argument(
        "--cache-dir", default=None, help="cache folder (default: $BCMDP_CACHE_DIR or ~/.cache/bcmdp)"
    )
    p.set_defaults(func=cmd_embed)

    p = sub.add_parser("demo", help="step a Meta-World id with Meta-World's scripted policies")
    p.add_argument("env_id", nargs="?", default="bcmdp/MT10-v0")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from bcmdp.embeddings import EmbeddingError

    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, TypeError, OSError, EmbeddingError) as err:
        print(f"bcmdp {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
