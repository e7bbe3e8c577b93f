"""The training command line: ``python -m agents.train`` (or ``bcmdp-train``).

With no arguments it trains CARE on ``bcmdp/MT10-v0`` with the paper's hyperparameters (2M env steps
per task, 150-step episodes, one fixed goal per task, evaluation every 10,000 steps per task)::

    python -m agents.train --env-id bcmdp/Toy-v0 --agent care-toy --steps-per-task 5000
    python -m agents.train --env-id bcmdp/MT10-ZS-v0 --steps-per-task 100000 --run-dir runs/zs
    python -m agents.train --resume runs/zs            # continue exactly where it stopped

The flags are generated from :class:`agents.trainer.TrainConfig` (names, defaults and help text are its
fields); ``--set FIELD=VALUE`` changes a field of the agent preset. Exit status: 0 when the run reached
its budget, 2 for a usage or input error (a damaged checkpoint included), 1 when training diverged (a NaN
or inf, never stored; the last checkpoint is kept), 74 when a file of the run could not be written (disk
full; the last good checkpoint is kept), 128 + the signal number when Ctrl-C (130), SIGTERM (143) or
SIGHUP (129: its terminal closed, or the sweep worker that started it died) stopped it early with a
checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from agents.train_config import TrainConfig
from bcmdp.console import plain_warnings
from bcmdp.io import WRITE_FAILED_EXIT, WriteError

PROG = "python -m agents.train"


@dataclass(frozen=True)
class TrainArgs:
    """Train a method on a bcmdp environment (defaults: CARE on bcmdp/MT10-v0 with the CARE paper's
    hyperparameters)."""

    config: Annotated[TrainConfig, tyro.conf.arg(name="")]
    resume: str | None = None
    """Continue the run in this folder exactly (its config is the saved one; ``--steps-per-task`` extends
    the budget)."""
    overwrite: bool = False
    """Start a new run in a ``--run-dir`` that already holds one, deleting the files the old run wrote
    (nothing else; a folder that holds no run of this trainer is refused)."""
    list_presets: bool = False
    """Print the agent presets and exit."""
    seeds: str | None = None
    """Train these seeds of the run as one batch in one process (``0-9``, ``0,3,5``): each seed exactly
    as alone, in its own run folder ``RUN_DIR/s<seed>``, its networks and envs batched with the others'
    (docs/agents.md, "Seeds as one batch"). ``--resume RUN_DIR`` continues all of them."""
    seed_envs: Literal["sync", "async"] = "sync"
    """With ``--seeds``: ``sync`` steps every seed's envs in this process, ``async`` each seed's in a
    process of its own, all at once (for Meta-World on several cores)."""


def parse(argv: Sequence[str]) -> TrainArgs:
    """The parsed command line (``SystemExit`` on ``--help`` or a usage error, as argparse does)."""
    return tyro.cli(TrainArgs, args=list(argv), prog=PROG)


def given_fields(argv: Sequence[str]) -> set[str]:
    """The TrainConfig fields named on the command line (``--steps-per-task 5``, ``--no-progress``,
    ``--set ...`` for ``agent_overrides``)."""
    names = {f.name: f.name for f in dataclasses.fields(TrainConfig)}
    flags = {"--" + n.replace("_", "-"): n for n in names} | {"--no-" + n.replace("_", "-"): n for n in names}
    flags["--set"] = "agent_overrides"
    out = set()
    for token in argv:
        flag = token.split("=", 1)[0]
        if flag in flags:
            out.add(flags[flag])
    return out


def resumed_config(run_dir: str, cfg: TrainConfig, given: set[str]) -> tuple[TrainConfig, list[str]]:
    """The config to resume ``run_dir`` with: the saved one, with the fields a resume may change applied
    from the command line. A given field that would change anything else is an error naming it (nothing
    is silently ignored). Returns the config and notes on what was applied."""
    from agents.checkpoint import load_checkpoint
    from agents.run_folder import RESUMABLE_CHANGES, is_finished, total_steps

    state = load_checkpoint(run_dir)
    saved = TrainConfig.from_dict(json.loads(state["config"]["train"]))
    conflicts, notes = [], []
    changes: dict[str, object] = {"run_dir": run_dir}
    for name in sorted(given):
        value, old = getattr(cfg, name), getattr(saved, name)
        if name in RESUMABLE_CHANGES:
            changes[name] = value
            if value != old and name != "run_dir":
                notes.append(f"{name}: {old!r} -> {value!r}")
        elif value != old:
            conflicts.append(f"--{name.replace('_', '-')} {value!r} (the run has {old!r})")
    if conflicts:
        raise ValueError(
            f"{run_dir} was started with other settings; a resume continues the saved run and can change "
            f"only {', '.join(RESUMABLE_CHANGES)}. Conflicting: {'; '.join(conflicts)}. Start a new run "
            "with another --run-dir to train with them."
        )
    if "steps_per_task" not in given:
        changes["steps_per_task"] = -1  # the trainer keeps the saved budget
    step, total = int(state["counters"]["step"]), int(state["counters"]["total_steps"])
    if "steps_per_task" in given:
        total = total_steps(cfg.steps_per_task, saved.max_episode_steps or 1)
    evaluations = json.loads(state.get("evaluations") or "{}").get(state.get("split"), [])
    if is_finished(step, total, [int(s) for s, _ in evaluations]):
        raise RunFinished(
            f"{run_dir} is finished: it trained {step:,} steps per task (its budget). To train it further, "
            f"give a larger budget: {PROG} --resume {run_dir} --steps-per-task {2 * step}"
        )
    return dataclasses.replace(saved, **changes), notes


class RunFinished(Exception):
    """``--resume`` of a run that has already reached the budget asked for."""


def main(argv: Sequence[str] | None = None) -> int:
    with plain_warnings(PROG):
        return _main(list(sys.argv[1:] if argv is None else argv))


def _main(argv: list[str]) -> int:
    args = parse(argv)  # --help and usage errors end here, before torch is imported
    from agents.registry import PRESETS
    from agents.seeds import MANIFEST
    from agents.trainer import NonFiniteTransition, Trainer

    if args.list_presets:
        for name, config in PRESETS.items():
            print(f"{name:16s} {type(config).__name__}")
        return 0
    if args.seeds is not None or (args.resume is not None and (Path(args.resume) / MANIFEST).is_file()):
        return train_seeds(args, argv)
    cfg = args.config
    try:
        if args.resume is not None:
            cfg, notes = resumed_config(args.resume, cfg, given_fields(argv))
            for note in notes:
                print(f"resume: {note}", file=sys.stderr)
        trainer = Trainer(cfg, resume=args.resume is not None, overwrite=args.overwrite)
    except RunFinished as done:
        print(done, file=sys.stderr)
        return 0
    except Exception as err:
        return _refused(err)
    try:
        summary = trainer.run()
    except NonFiniteTransition as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except WriteError as err:
        kept = trainer.kept_checkpoint()
        print(f"error: {err}. {kept[0].upper()}{kept[1:]}", file=sys.stderr)
        return WRITE_FAILED_EXIT
    finally:
        trainer.close()
    if summary["stopped_early"]:
        signum = trainer.stop.signum
        return 128 + int(signum) if signum is not None else 128 + int(signal.SIGINT)
    return 0


def _refused(err: Exception) -> int:
    """A run that could not start: one line and its exit status (74 for a file that could not be
    written, 2 for an input error); anything else is a bug and raised."""
    from agents.checkpoint import CheckpointError
    from agents.run_folder import RunFolderInUse

    if isinstance(err, WriteError):
        print(f"error: {err}", file=sys.stderr)
        return WRITE_FAILED_EXIT
    input_errors = (
        CheckpointError,
        FileNotFoundError,
        FileExistsError,
        RunFolderInUse,
        KeyError,
        ValueError,
        TypeError,
    )
    if isinstance(err, input_errors):
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"error: {message}", file=sys.stderr)
        return 2
    raise err


def train_seeds(args: TrainArgs, argv: Sequence[str]) -> int:
    """``--seeds`` (or ``--resume`` of a K-seed run): the seeds as one :class:`SeedTrainer`; the exit
    status is :func:`main`'s."""
    from agents.seeds import SeedTrainer, parse_seeds, read_manifest, seed_run_dirs, write_manifest
    from agents.trainer import NonFiniteTransition

    given = given_fields(argv)
    try:
        if args.resume is not None:
            root = Path(args.resume)
            if args.seeds is not None:  # these seeds' folders (a sweep resumes the group it runs)
                seeds = list(parse_seeds(args.seeds))
                run_dirs = [root / f"s{s}" for s in seeds]
            else:
                seeds, run_dirs = read_manifest(root)
            cfgs, finished = [], []
            for run_dir in run_dirs:
                try:
                    cfg, notes = resumed_config(str(run_dir), args.config, given)
                except RunFinished as done:
                    finished.append(str(done))
                    continue
                cfgs.append(cfg)
            if finished and not cfgs:
                print(finished[0].replace(str(run_dirs[0]), str(root)), file=sys.stderr)
                return 0
            if finished:
                raise ValueError(
                    f"some seeds of {root} are finished and others not: resume the others one by one"
                )
            for note in notes:
                print(f"resume: {note}", file=sys.stderr)
        else:
            if "seed" in given:
                raise ValueError("give either --seed (one run) or --seeds (several in one process), not both")
            seeds = list(parse_seeds(args.seeds or ""))
            root, run_dirs = seed_run_dirs(args.config, seeds)
            cfgs = [dataclasses.replace(args.config, seed=s, run_dir=str(d)) for s, d in zip(seeds, run_dirs)]
        trainer = SeedTrainer(
            cfgs, resume=args.resume is not None, overwrite=args.overwrite, seed_envs=args.seed_envs
        )
    except Exception as err:
        return _refused(err)
    try:
        write_manifest(root, seeds, run_dirs)
        summaries = trainer.run()
    except NonFiniteTransition as err:
        print(f"error: {err}", file=sys.stderr)
        print(
            f"the other seeds stopped with it, each at its last checkpoint ({PROG} --resume {root} "
            "continues them all)",
            file=sys.stderr,
        )
        return 1
    except WriteError as err:
        kept = "; ".join(f"seed {t.cfg.seed}: {t.kept_checkpoint()}" for t in trainer.trainers)
        print(f"error: {err}. The seeds stopped together ({kept})", file=sys.stderr)
        return WRITE_FAILED_EXIT
    finally:
        trainer.close()
    if any(s["stopped_early"] for s in summaries):
        signum = trainer.trainers[0].stop.signum
        return 128 + int(signum) if signum is not None else 128 + int(signal.SIGINT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
