"""The sweep command line: ``python -m agents.sweep`` (or ``bcmdp-sweep``).

::

    python -m agents.sweep --root runs/toy --presets care-toy sac-toy --seeds 0-4 \\
        --env-ids bcmdp/Toy-v0 --steps-per-task 3000            # run a grid (again: skip / resume)
    python -m agents.sweep --config sweep.toml --dry-run       # what each cell would do
    python -m agents.sweep report runs/toy                     # the paper's tables, curves, heatmaps
    python -m agents.sweep export runs/toy docs/results/toy    # the small records, for committing
    python -m agents.sweep adopt RUN_DIR --root runs/mt10      # link a hand-started run in as a cell
    python -m agents.sweep adopt RUN_DIR --root runs/mt10 --config sweeps/mt10-100k.toml  # of a labelled grid

Exit status of a run: 0 when every cell is finished, 1 when a cell failed, 2 for a bad grid, 3 when cells
are left (running in another process), 128 + the signal when Ctrl-C or SIGTERM stopped it. ``report`` and
``export``: 0, 2 for folders they cannot read, 74 when a file cannot be written (disk full).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from agents.policy_file import POLICY_FILE
from agents.sweep import engine
from agents.sweep.batch import describe_groups
from agents.sweep.grid import Grid, GridError, expand, load_file, parse_budget, parse_seeds
from agents.sweep.report import write_sweep_report
from agents.sweep.results import ResultsError, add_policies, adopt, export
from bcmdp.console import plain_warnings
from bcmdp.io import WRITE_FAILED_EXIT, NotARegularFile, WriteError

PROG = "python -m agents.sweep"
COMMANDS = {
    "run": "run a grid of trainer runs on Ray (the default when no command is named; options above)",
    "report": "the paper's tables, learning curves and heatmaps from run folders",
    "export": "copy the finished runs' small records and final policies, for committing",
    "adopt": "make run folders started by hand cells of a sweep (a link, the run untouched)",
}
"""Each command of the sweep's command line, with the line ``--help`` gives it."""


def run_parser() -> argparse.ArgumentParser:
    listing = "\n".join(f"  {name:8s}{line}" for name, line in COMMANDS.items())
    p = argparse.ArgumentParser(
        prog=f"{PROG} [run]",
        usage=f"{PROG} [run] [options]\n       {PROG} {{report,export,adopt}} ... (see commands below)",
        description="Run a grid of trainer runs (presets x seeds x env ids x splits x budgets x\n"
        "experiments) on Ray, one cell per CPU core. Rerunning skips finished cells and resumes the others.",
        epilog=f"commands:\n{listing}\n\n`{PROG} COMMAND --help` shows a command's own options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", help="a sweep file (TOML, see docs/sweep.md); command-line lists add a grid")
    p.add_argument("--root", help="the sweep's folder (each cell's run folder is under it)")
    p.add_argument(
        "--presets",
        nargs="+",
        default=[],
        metavar="NAME",
        help="agent presets, family names (care, sac) or patterns ('*-toy')",
    )
    p.add_argument("--seeds", nargs="+", default=[], metavar="SEEDS", help="seeds: 0 1 2, 0-4 or 0,3")
    p.add_argument("--env-ids", nargs="+", default=[], metavar="ID", help="bcmdp env ids")
    p.add_argument(
        "--splits", nargs="+", default=[], metavar="SPLIT", help="training splits (default: each id's)"
    )
    p.add_argument("--steps-per-task", nargs="+", default=[], metavar="N", help="budgets: 100000, 100k, 2M")
    p.add_argument(
        "--experiments", nargs="+", default=[], metavar="NAME", help="bcmdp, paper (default bcmdp)"
    )
    p.add_argument(
        "--train",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a TrainConfig field for every cell (repeatable): --train eval_every=500",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="an agent-preset field for every cell, as agents.train's --set (repeatable)",
    )
    p.add_argument("--label", help="the method's name in folders and tables (default: the preset)")
    p.add_argument("--dry-run", action="store_true", help="print each cell and what it would do; run nothing")
    p.add_argument("--retry-failed", action="store_true", help="run cells whose last attempt failed again")
    p.add_argument(
        "--recorded",
        nargs="+",
        default=[],
        metavar="DIR",
        help="folders of exported records (agents.sweep export, e.g. docs/results/sweep-mt10): a cell with "
        "nothing under --root whose finished records are there is skipped",
    )
    p.add_argument(
        "--address", help="join this Ray cluster (e.g. 10.0.0.1:6379 or auto) instead of a local one"
    )
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: all)")
    p.add_argument(
        "--cpus-per-cell", type=int, default=1, help="CPUs (and torch threads) per cell (default 1)"
    )
    p.add_argument("--gpus-per-cell", type=float, default=0, help="GPUs per cell (default 0; 0.5 shares one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (one line per finished cell)")
    p.add_argument(
        "--batch-seeds",
        action="store_true",
        help="train the cells that differ only in their seed in one process per group (agents.train "
        "--seeds); cells whose settings --seeds refuses run one per process",
    )
    return p


def _pairs(items: Sequence[str], flag: str) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise GridError(f"{flag} expects FIELD=VALUE, got {item!r}")
        out[key.strip().replace("-", "_")] = value.strip()
    return out


def grids_from_args(args: argparse.Namespace) -> tuple[list[Grid], str | None]:
    """The grids a command line names: the sweep file's, plus one from the list options."""
    grids, root = load_file(args.config) if args.config else ([], None)
    listed = any((args.presets, args.seeds, args.env_ids, args.steps_per_task))
    if listed or not grids:
        sets = _pairs(args.set, "--set")
        grids.append(
            Grid(
                presets=tuple(args.presets),
                seeds=parse_seeds(args.seeds),
                env_ids=tuple(args.env_ids),
                splits=tuple(args.splits),
                steps_per_task=tuple(parse_budget(b) for b in args.steps_per_task),
                experiments=tuple(args.experiments),
                train=_pairs(args.train, "--train"),
                overrides=tuple(f"{k}={v}" for k, v in sets.items()),
                label=args.label,
            )
        )
    elif args.set or args.train or args.splits or args.experiments or args.label:
        raise GridError(
            "--set, --train, --splits, --experiments and --label shape a command-line grid: give its "
            "--presets, --seeds, --env-ids and --steps-per-task too, or put them in the sweep file"
        )
    return grids, args.root or root


def cmd_run(argv: Sequence[str]) -> int:
    args = run_parser().parse_args(argv)
    try:
        grids, root = grids_from_args(args)
        if root is None:
            raise GridError('give the sweep\'s folder: --root DIR (or root = "DIR" in the sweep file)')
        if args.address and not Path(root).is_absolute():
            raise GridError(
                f"--root {root!r} is relative: on a cluster every worker must see the same folder, so give "
                "an absolute path on storage all nodes share"
            )
        if args.cpus_per_cell < 1 or args.gpus_per_cell < 0:
            raise GridError("--cpus-per-cell is at least 1 and --gpus-per-cell at least 0")
        cells = expand(grids)
        plans = engine.plan_cells(cells, root, retry_failed=args.retry_failed, recorded=args.recorded)
    except (GridError, ResultsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    width = max(len(p.cell.name) for p in plans)
    counts: dict[str, int] = {}
    for p in plans:
        counts[p.action] = counts.get(p.action, 0) + 1
    if args.dry_run:
        for p in plans:
            print(f"{p.cell.name:{width}s}  {p.describe()}")
    print(
        f"{len(plans)} cells under {Path(root).resolve()}: "
        + ", ".join(f"{n} {a}" for a, n in sorted(counts.items())),
        flush=True,
    )
    if args.batch_seeds:
        for line in describe_groups(plans):
            print(f"--batch-seeds {line}", flush=True)
    if args.dry_run:
        return 0
    try:
        outcome = engine.run_plans(
            plans,
            address=args.address,
            num_cpus=args.num_cpus,
            cpus_per_cell=args.cpus_per_cell,
            gpus_per_cell=args.gpus_per_cell,
            progress=not args.no_progress,
            batch_seeds=args.batch_seeds,
        )
    except engine.SweepError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(engine.summary(outcome))
    return outcome.exit_code


def cmd_report(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog=f"{PROG} report",
        description="The paper's tables from run folders: any folders holding agents.train runs (a sweep's "
        "root, hand-started runs, exported records), grouped by suite, split, budget and experiment.",
    )
    p.add_argument("roots", nargs="+", help="folders searched (recursively) for run folders")
    p.add_argument("--out", help="folder for report.md and the PNGs (default: ROOT/report)")
    p.add_argument("--reference", help="the method the t-tests compare against (default: the suite's CARE)")
    p.add_argument(
        "--include-unfinished",
        action="store_true",
        help="also report runs that have not reached their budget (marked)",
    )
    p.add_argument("--no-plots", action="store_true", help="only the Markdown")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else Path(args.roots[0]) / "report"
    try:
        md = write_sweep_report(
            args.roots,
            out,
            reference=args.reference,
            include_unfinished=args.include_unfinished,
            plots=not args.no_plots,
        )
    except (ResultsError, GridError, NotARegularFile) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except WriteError as err:
        print(f"error: {err}", file=sys.stderr)
        return WRITE_FAILED_EXIT
    print(f"wrote {md}")
    return 0


def cmd_export(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog=f"{PROG} export",
        description="Copy the small records of every finished run under ROOT (config.json, eval-*.json, "
        "eval.csv, train.csv, cell.json; no checkpoints, logs or TensorBoard files) to DEST, keeping the "
        "folder layout, with each run's final policy as policy.safetensors (the actor and what it reads, "
        "from its checkpoint; `bcmdp evaluate --policy DEST/.../policy.safetensors` scores it).",
    )
    p.add_argument("root")
    p.add_argument("dest")
    p.add_argument(
        "--include-unfinished", action="store_true", help="also copy runs still short of their budget"
    )
    p.add_argument(
        "--policies-only",
        action="store_true",
        help="add only the final policies, to records exported before the export wrote them, from runs "
        "trained again with the code that made the records: each run's eval-*.json must equal DEST's apart "
        "from their run block (time, speed, machine), or nothing is written",
    )
    args = p.parse_args(argv)
    if args.policies_only and args.include_unfinished:
        print(
            "error: --policies-only adds the policies of finished runs; drop --include-unfinished",
            file=sys.stderr,
        )
        return 2
    try:
        if args.policies_only:
            added = add_policies(args.root, args.dest)
            for path in added:
                print(path / POLICY_FILE)
            print(f"{len(added)} policies under {args.dest}, each from the run that gives its records back")
            return 0
        copied = export(args.root, args.dest, include_unfinished=args.include_unfinished)
    except (ResultsError, GridError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except WriteError as err:
        print(f"error: {err}", file=sys.stderr)
        return WRITE_FAILED_EXIT
    for path in copied:
        print(path)
    with_policy = sum((path / POLICY_FILE).is_file() for path in copied)
    print(f"{len(copied)} runs exported to {args.dest} ({with_policy} with their final policy)")
    return 0


def cmd_adopt(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog=f"{PROG} adopt",
        description="Make run folders started by hand cells of a sweep: each is linked (a symlink) at the "
        "folder its config names under ROOT, so the sweep reports it, skips it when finished and resumes it "
        "when not. The run folder itself is not touched.",
    )
    p.add_argument("runs", nargs="+", help="run folders written by agents.train")
    p.add_argument("--root", required=True, help="the sweep's folder")
    p.add_argument(
        "--config",
        help="the sweep file: each run must be one of its cells (needed for a run that set fields away "
        "from its experiment, which only a labelled grid names)",
    )
    args = p.parse_args(argv)
    try:
        cells = expand(load_file(args.config)[0]) if args.config else None
        for run in args.runs:
            link = adopt(run, args.root, cells)
            print(f"{link} -> {Path(run).resolve()}")
    except (ResultsError, GridError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in COMMANDS else "run"
    rest = argv[1:] if argv and argv[0] in COMMANDS else argv
    with plain_warnings(f"{PROG} {command}"):
        return {"run": cmd_run, "report": cmd_report, "export": cmd_export, "adopt": cmd_adopt}[command](rest)


if __name__ == "__main__":
    sys.exit(main())
