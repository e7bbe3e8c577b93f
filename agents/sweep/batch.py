"""``--batch-seeds``: a sweep's cells that differ only in their seed train in one process
(``python -m agents.train --seeds ...``, :mod:`agents.seeds`), each still in its own cell folder.

Cells group when they are the same cell but for the seed, sit in one folder (``.../s<seed>``, the
layout of :attr:`Cell.path`), and are at the same point: all to be started, or all to be resumed from
the same step. Any other cell, a group of one, and every cell whose settings cannot share one batch
(:func:`refusal`: ``compile_mode``, unstratified batches for PCGrad or sac-single) runs alone as
before. A group's trainer writes its output to ``seeds.log`` in the group's folder; when it ends, each
cell's ``cell.log`` gets that output and its ``cell.json`` the group's outcome (the trainer stops or
fails its seeds together).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from agents.batched import BatchRefusal
from agents.seeds import new_run_refusal
from agents.sweep.grid import Cell
from agents.sweep.state import Plan

GROUP_LOG = "seeds.log"
"""The output of a group's trainer, in the group's folder (each cell's ``cell.log`` gets it at the end)."""


def refusal(cell: Cell) -> BatchRefusal | None:
    """Why the seeds of ``cell``'s method cannot train as one batch (:func:`agents.seeds.new_run_refusal`
    of its config), or None."""
    return new_run_refusal(cell.config(started=True))


def seed_groups(plans: Sequence[Plan]) -> list[list[Plan]]:
    """The plans that run, in groups that can train as one batch (in the plans' order); a cell whose
    method cannot batch (:func:`refusal`) is a group of its own."""
    groups: dict[str, list[Plan]] = {}
    for p in plans:
        if not p.runs:
            continue
        if refusal(p.cell) is not None:
            groups[f"alone#{p.run_dir}"] = [p]
            continue
        identity = {k: v for k, v in p.cell.identity().items() if k != "seed"}
        resume = p.action == "resume"
        key = json.dumps([identity, str(p.run_dir.parent), resume, p.step if resume else 0], sort_keys=True)
        if p.run_dir.name != f"s{p.cell.seed}":  # not the per-seed layout: alone
            key += f"#{p.run_dir}"
        groups.setdefault(key, []).append(p)
    return list(groups.values())


def describe_groups(plans: Sequence[Plan]) -> list[str]:
    """What ``--batch-seeds`` does with the plans that run: a line per group of seeds trained in one
    process, and one per folder of seeds that run one per process because their method cannot batch."""
    lines, alone = [], {}
    for group in seed_groups(plans):
        first = group[0].cell
        seeds = ",".join(str(p.cell.seed) for p in group)
        if len(group) > 1:
            lines.append(f"batched: seeds {seeds} of {first.path.parent} in one process")
            continue
        why = refusal(first)
        if why is not None:
            alone.setdefault(first.path.parent, (why, []))[1].append(str(first.seed))
    for folder, (why, seeds_alone) in alone.items():
        lines.append(f"one per process: seeds {','.join(seeds_alone)} of {folder}, since {why.why}")
    return lines


def group_spec(group: Sequence[Plan], threads: int, cells: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What :func:`agents.sweep.engine.run_seed_group` needs: the group's folder, its cells (``cells``:
    each one's :func:`~agents.sweep.engine.cell_spec`, given its seed here) and the two command lines,
    to which the worker adds ``--seeds`` with the seeds it runs."""
    first = group[0]
    root = first.run_dir.parent
    start = first.cell.train_argv(root, threads)
    i = start.index("--seed")
    resume = first.cell.resume_argv(root)
    return {
        "root": str(root),
        "cells": [{**cell, "seed": p.cell.seed} for p, cell in zip(group, cells)],
        "start_argv": start[:i] + start[i + 2 :],
        "resume_argv": resume,
        "threads": threads,
    }
