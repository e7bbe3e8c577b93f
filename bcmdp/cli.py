"""The ``bcmdp`` command line: ``list``, ``describe``, ``embed``, ``demo``, ``evaluate``, ``report``."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from bcmdp._errors import RenderingUnavailable
from bcmdp.console import plain_warnings
from bcmdp.embeddings import DEFAULT_MODEL, EmbeddingError, embed_tasks, embedding_dim
from bcmdp.envs.common import N_VARIATIONS
from bcmdp.evaluation import (
    DEFAULT_PROTOCOL,
    PolicyFailure,
    evaluate,
    policy_defaults,
    save_result,
    video_name,
)
from bcmdp.evaluation.report import write_report
from bcmdp.io import WRITE_FAILED_EXIT, WriteError, check_writable, remove_temp_files, write_target
from bcmdp.registration import all_ids, resolve_id, suite_of
from bcmdp.suites import get_suite
from bcmdp.tasks import all_tasks


def cmd_list(args: argparse.Namespace) -> None:
    print("Environment ids:")
    for env_id, suite_name in all_ids().items():
        if suite_name == "MT1":
            print(f"  {env_id:20s} one task (task= required), split all")
            continue
        suite = suite_of(env_id)
        splits = ", ".join(f"{k} ({len(v)})" for k, v in suite.splits.items())
        print(f"  {env_id:20s} {suite.n_tasks:2d} tasks; splits: {splits}")
    if args.tasks:
        print("\nTasks:")
        for name, spec in all_tasks().items():
            print(f"  {name:28s} {spec.description}")


def cmd_describe(args: argparse.Namespace) -> None:
    env_id = resolve_id(args.env_id)
    suite = suite_of(env_id, task=args.task)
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
    names = list(get_suite(args.suite).tasks) if args.suite else list(all_tasks())
    start = time.perf_counter()
    table = embed_tasks(names, model=args.model, cache_dir=args.cache_dir)
    print(
        f"embedded {len(names)} task descriptions with {args.model}: {table.shape[1]}-d, "
        f"{time.perf_counter() - start:.1f} s (cached for later use)"
    )


def cmd_demo(args: argparse.Namespace) -> None:
    env_id = resolve_id(args.env_id)  # a typo names the closest id
    if suite_of(env_id, task=args.task).family != "metaworld":
        raise ValueError(
            f"demo steps Meta-World ids with Meta-World's scripted policies; for {env_id} run "
            f"`bcmdp evaluate --policy oracle --env {env_id} --out oracle.json`"
        )
    from bcmdp.envs.metaworld import scripted_action

    extra = {"task": args.task} if args.task else {}
    envs = gym.make_vec(env_id, max_episode_steps=args.steps, **extra)
    obs, info = envs.reset(seed=args.seed)
    variations = np.asarray(info["variation"])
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
    print(
        f"{env_id}: one episode per task with Meta-World's scripted policies, seed {args.seed}, "
        f"{args.steps} steps"
    )
    for task, ok, ret, variation in zip(envs.tasks, succeeded, returns, variations):
        print(f"  {task:24s} success={int(ok)}  return={ret:8.1f}  goal variation {variation}")
    print(f"success rate {succeeded.mean():.2f}; {args.steps * len(envs.tasks) / elapsed:.0f} env steps/s")
    for task, variation in zip(np.asarray(envs.tasks)[~succeeded], variations[~succeeded]):
        print(_scripted_failure(task, int(variation), args.steps, args.seed))


def _scripted_failure(task: str, variation: int, steps: int, seed: int) -> str:
    """Why a task shows success 0 in the demo: the scripted policy's own rate over the task's 50 goal
    variations at this horizon, measured now (Meta-World's scripted policies do not solve every goal;
    they are deterministic, so the demo's variation is among those it fails)."""
    record = evaluate(
        "oracle",
        "bcmdp/MT1-v0",
        env_kwargs={"task": task},
        episodes_per_task=N_VARIATIONS,
        max_episode_steps=steps,
        goals="resample",
        seed=seed,
    )
    (row,) = record["tasks"]
    failed = sorted(v for v, ok in zip(row["variations"], row["successes"]) if not ok)
    return (
        f"{task}: success 0 is Meta-World's scripted policy failing on goal variation {variation}: it solves "
        f"{N_VARIATIONS - len(failed)} of {task}'s {N_VARIATIONS} variations in {steps} steps, all but "
        f"{', '.join(map(str, failed)) or 'none'} (measured just now). --seed {seed + 1} draws other goals."
    )


def _run_settings(args: argparse.Namespace) -> tuple[dict[str, Any], str | None]:
    """The protocol settings of ``bcmdp evaluate``: the preset and the options given, or, without
    ``--protocol``, the saved run's own settings (from its policy loader's ``defaults``) under the
    options given; a run's env keywords (e.g. the task of an MT1 run) apply either way. Returns them and
    a note saying where they came from (None when nothing came from the run)."""
    settings: dict[str, Any] = {
        "protocol": args.protocol or DEFAULT_PROTOCOL,
        "episodes_per_task": args.episodes,
        "max_episode_steps": args.steps,
        "goals": args.goals,
        "seed": 0 if args.seed is None else args.seed,
        "env_kwargs": {},
    }
    found = policy_defaults(args.policy)
    if not found:
        return settings, None
    loader, run = found
    settings["env_kwargs"] = dict(run.get("env_kwargs") or {})
    if args.protocol is not None:
        return settings, None
    given = {"episodes_per_task": args.episodes, "max_episode_steps": args.steps, "goals": args.goals}
    given["seed"] = args.seed
    for key, value in run.items():
        if key != "env_kwargs" and given.get(key) is None:
            settings[key] = value
    which = (
        "its training goals (the one goal per task its seed fixes)"
        if settings["goals"] == "fixed"
        else "freshly drawn goals, as in its training evaluations"
    )
    shown = ", ".join(
        f"{k.replace('_', ' ')} {settings[k]}"
        for k in ("protocol", "episodes_per_task", "max_episode_steps", "goals", "seed")
        if settings.get(k) is not None
    )
    note = (
        f"no --protocol given: using the run's own evaluation settings ({shown}; from the {loader!r} "
        f"policy loader), so this scores it on {which}. Pass --protocol metaworld to score it on new goals "
        "(each task's 50 goal variations)."
    )
    return settings, note


def cmd_evaluate(args: argparse.Namespace) -> None:
    env_kwargs = {}
    if args.env_kwargs:
        try:
            env_kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as err:
            raise ValueError(
                f'--env-kwargs is not JSON ({err.msg}); e.g. --env-kwargs \'{{"task": "reach"}}\''
            ) from None
        if not isinstance(env_kwargs, dict):
            raise ValueError(
                '--env-kwargs must be a JSON object, e.g. \'{"context": ["task_id", "embedding"]}\''
            )
    if args.task:
        env_kwargs["task"] = args.task
    policy_options = {}
    for item in args.policy_option:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--policy-option expects KEY=VALUE, got {item!r}")
        policy_options[key] = value
    out = check_writable(args.out)  # before the evaluation, not after it
    target = write_target(out)  # a symlink is written through: its target's folder has the temp files
    remove_temp_files(target.parent, target.name)  # left by an earlier run that was killed while writing
    settings, note = _run_settings(args)
    if note:
        print(f"bcmdp evaluate: {note}", file=sys.stderr)
    try:
        result = evaluate(
            args.policy,
            args.env,
            split=args.split,
            episodes_per_task=settings["episodes_per_task"],
            seed=settings["seed"],
            protocol=settings["protocol"],
            max_episode_steps=settings["max_episode_steps"],
            goals=settings["goals"],
            envs_per_task=args.envs_per_task,
            vector_strategy=args.vector_strategy,
            workers=args.workers,
            env_kwargs={**settings["env_kwargs"], **env_kwargs},
            out_of_range=args.out_of_range,
            method=args.method,
            progress=not args.no_progress,
            trust_pickle=args.trust_pickle,
            policy_options=policy_options,
            video_dir=args.video,
            video_episodes=args.video_episodes,
            step_timeout=args.step_timeout,
        )
    except KeyboardInterrupt:
        print(f"bcmdp evaluate: interrupted; {args.out} was not written", file=sys.stderr)
        raise SystemExit(130) from None
    path = save_result(result, out)
    p = result["protocol"]
    print(
        f"{result['method']} on {result['env_id']} ({result['split']}), protocol {p['name']} "
        f"({p['episodes_per_task']} episodes/task, {p['max_episode_steps']} steps, goals {p['goals']}), "
        f"seed {result['seed']}"
    )
    for task in result["tasks"]:
        print(
            f"  {task['task']:28s} success {task['success_rate']:.2f}  return {task['mean_return']:9.1f}  "
            f"length {task['mean_length']:.0f}"
        )
    run = result["run"]
    print(
        f"mean success {result.success:.3f} over {len(result['tasks'])} tasks; "
        f"{run['env_steps_per_s']:.0f} env steps/s; wrote {path}"
    )
    if args.video:
        n = min(args.video_episodes, result["protocol"]["episodes_per_task"])
        names = [video_name(t["task"], e) for t in result["tasks"] for e in range(n)]
        print(f"videos: {len(names)} in {args.video} ({names[0]}, ...)")


def cmd_report(args: argparse.Namespace) -> None:
    md = write_report(args.results, args.out, reference=args.reference, plots=not args.no_plots)
    print(md.read_text(), end="")
    print(f"wrote {md}" + ("" if args.no_plots else f" and its plots in {md.parent}"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bcmdp", description="Block contextual MDPs on Meta-World.")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="on an error, show the full Python traceback")
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], **kwargs)

    p = command("list", help="environment ids, splits and (with --tasks) every task")
    p.add_argument("--tasks", action="store_true", help="also list every task with its description")
    p.set_defaults(func=cmd_list)

    p = command(
        "describe", help="the tasks of an id: descriptions, skills, objects, observation slots"
    )
    p.add_argument("env_id", help="e.g. bcmdp/MT10-ZS-v0 (the bcmdp/ prefix may be left out)")
    p.add_argument("--task", help="the task, for bcmdp/MT1-v0")
    p.add_argument("--model", default=None, help="embedding model (default: the shipped all-MiniLM-L6-v2)")
    p.set_defaults(func=cmd_describe)

    p = command("embed", help="compute and cache the embedding table of a model")
    p.add_argument("--model", required=True, help="a Hugging Face model id or a local model folder")
    p.add_argument("--suite", default=None, help="only this suite's tasks (default: every task)")
    p.add_argument(
        "--cache-dir", default=None, help="cache folder (default: $BCMDP_CACHE_DIR or ~/.cache/bcmdp)"
    )
    p.set_defaults(func=cmd_embed)

    p = command("demo", help="step a Meta-World id with Meta-World's scripted policies")
    p.add_argument("env_id", nargs="?", default="bcmdp/MT10-v0", help="env id (default: bcmdp/MT10-v0)")
    p.add_argument("--steps", type=int, default=150, help="steps of the one episode per task (default: 150)")
    p.add_argument("--seed", type=int, default=0, help="reset seed (default: 0)")
    p.add_argument("--task", default=None, help="the task, for bcmdp/MT1-v0")
    p.set_defaults(func=cmd_demo)

    p = command(
        "evaluate",
        help="evaluate a policy on every task of a split under a fixed protocol; writes a JSON result",
        description="Evaluate a policy on every task of an id's split (goal variations covered without "
        "replacement, success at any step) and write a versioned JSON result record.",
    )
    p.add_argument(
        "--policy",
        required=True,
        help="'module:attribute' or 'file.py:attribute' (a policy or a factory), a saved model "
        "(a run folder of an installed policy loader, a Stable-Baselines3 .zip), or 'random', 'zeros', "
        "'oracle'",
    )
    p.add_argument(
        "--env", required=True, help="env id, e.g. bcmdp/MT10-ZS-v0 (the bcmdp/ prefix may be left out)"
    )
    p.add_argument(
        "--split", default=None, help="split to evaluate (default: the id's default, 'train' for -ZS ids)"
    )
    p.add_argument(
        "--protocol",
        default=None,
        help="preset: 'metaworld' or 'care'. Not given: a saved run's own evaluation settings where its "
        "loader records them (said on stderr), else 'metaworld'",
    )
    p.add_argument("--episodes", type=int, default=None, help="episodes per task (overrides the preset)")
    p.add_argument("--steps", type=int, default=None, help="max episode steps (overrides the preset)")
    p.add_argument("--goals", default=None, help="'resample' or 'fixed' (overrides the preset)")
    p.add_argument(
        "--seed", type=int, default=None, help="evaluation seed (default: a saved run's own seed, else 0)"
    )
    p.add_argument("--task", default=None, help="the task, for bcmdp/MT1-v0")
    p.add_argument("--method", default=None, help="label for reports (default: the --policy value)")
    p.add_argument(
        "--envs-per-task", type=int, default=1, help="sub-envs per task (episodes run in parallel)"
    )
    p.add_argument(
        "--vector-strategy",
        default=None,
        help="'sync' or 'async' vector env (default: sync; giving one means one process unless --workers)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes running episodes; the record is the same for any number (default: one per core "
        "for Meta-World)",
    )
    p.add_argument(
        "--out-of-range",
        default="clip",
        help="actions outside the action space: 'clip' (default, with a warning and a count) or 'raise'",
    )
    p.add_argument("--env-kwargs", default=None, help="more make_vec keywords as a JSON object")
    p.add_argument(
        "--trust-pickle",
        action="store_true",
        help="let the policy file be unpickled (Stable-Baselines3's own loader), which runs any code the "
        "file holds: only for files you trust. Without it an SB3 .zip is loaded from its weights and the "
        "env's spaces",
    )
    p.add_argument(
        "--policy-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an option for the policy loader, recorded in the result (repeatable), e.g. the bundled "
        "agents' allow_new_embeddings=true",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--step-timeout",
        type=float,
        default=None,
        metavar="SECONDS",
        help="stop the evaluation, naming the step, when one call of the policy takes longer (default: no "
        "limit)",
    )
    p.add_argument(
        "--video",
        metavar="DIR",
        default=None,
        help="also write an MP4 of each task's first --video-episodes episodes to DIR (the video extra; "
        "the result is the same with or without videos)",
    )
    p.add_argument("--video-episodes", type=int, default=1, help="episodes recorded per task (default 1)")
    p.add_argument("--out", required=True, help="result file to write (JSON, written atomically)")
    p.set_defaults(func=cmd_evaluate)

    p = command(
        "report",
        help="Markdown table, IQM with CIs and plots from result files",
        description="Compare result files (one per method and seed): a Markdown table (success mean ± "
        "stderr, Welch's t-test mark, IQM with 95% bootstrap CI) and PNG plots.",
    )
    p.add_argument("results", nargs="+", help="result files written by `bcmdp evaluate`")
    p.add_argument("--out", required=True, help="folder for report.md and the plots")
    p.add_argument("--reference", default=None, help="method the t-test compares to (default: the best one)")
    p.add_argument("--no-plots", action="store_true", help="only the Markdown report")
    p.set_defaults(func=cmd_report)
    return parser


def _policy_frames(err: BaseException, limit: int = 6) -> str:
    """The traceback of a policy's exception without bcmdp's own frames: where in the user's code."""
    package = str(Path(__file__).resolve().parent)
    frames = [f for f in traceback.extract_tb(err.__traceback__) if not f.filename.startswith(package)]
    return "".join(traceback.format_list(frames[-limit:])).rstrip()


def _stdout_gone() -> int:
    """The reader of stdout has gone (``bcmdp describe ... | head``): stop quietly, as Unix tools do."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())  # Python's flush at exit must not fail again
    return 128 + signal.SIGPIPE


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with plain_warnings(f"bcmdp {args.command}"):
            args.func(args)
        sys.stdout.flush()
    except BrokenPipeError:
        return _stdout_gone()
    except WriteError as err:
        if args.debug:
            raise
        print(f"bcmdp {args.command}: error: {err}", file=sys.stderr)
        return WRITE_FAILED_EXIT
    except PolicyFailure as err:
        if args.debug:
            raise
        print(f"bcmdp {args.command}: error: {err}", file=sys.stderr)
        if err.__cause__ is not None:
            print("in the policy (most recent call last):", file=sys.stderr)
            print(_policy_frames(err.__cause__), file=sys.stderr)
            print("(--debug shows the full traceback)", file=sys.stderr)
        return 2
    except (ValueError, TypeError, OSError, ImportError, EmbeddingError, RenderingUnavailable) as err:
        if args.debug:
            raise
        print(f"bcmdp {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
