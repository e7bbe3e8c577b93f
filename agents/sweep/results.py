"""Run folders as results: found under any folder, read from their own files, exported, adopted.

A run folder is any folder with an ``agents.train`` ``config.json`` and at least one ``eval-<split>.json``
record; its config says its preset, seed, env, experiment and budget, so runs started by hand, sweep
cells and exported records are read alike. Where the folder has a checkpoint, the config must describe
the run the checkpoint holds (an edited label is refused); otherwise only the export reads it (for the
policy file).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import bcmdp
from agents.checkpoint import CHECKPOINT_NAME, CheckpointError, load_checkpoint
from agents.common.config import apply_overrides
from agents.policy_file import POLICY_FILE, export_policy, policy_payload, same_policy, write_policy
from agents.registry import config_from_dict, get_config
from agents.run_folder import check_config_matches, is_finished, is_train_config, total_steps
from agents.sweep.grid import Cell, GridError, budget_name, method_label
from agents.sweep.state import (
    RUN_CONFIG_REQUIRED,
    STATE_FILE,
    mismatches,
    read_run_config,
    read_state,
)
from bcmdp.evaluation import ResultFileError, comparable, load_result
from bcmdp.experiments import ENV_KEYWORDS
from bcmdp.io import atomic_write

EXPORT_FILES = ("config.json", "eval.csv", "train.csv", STATE_FILE)
"""What :func:`export` copies besides the ``eval-<split>.json`` records (all small text files)."""


class ResultsError(ValueError):
    """Run folders that cannot be read or written as asked; the message names the folder and the fix."""


@dataclass
class Run:
    """One run folder, read."""

    path: Path
    config: dict[str, Any]
    records: dict[str, dict[str, Any]]
    """``{split: evaluation record with its time series}``."""
    state: dict[str, Any] = field(default_factory=dict)
    """The sweep's ``cell.json`` when the run is a sweep cell."""
    folder_method: str | None = None
    """The method its folder names when it sits at a cell's place under a sweep root (an adopted run's
    link, or an export of one): ``.../<method>/<experiment>/<budget>/s<seed>``."""
    new_goals: dict[str, dict[str, Any]] = field(default_factory=dict)
    """``{split: record}`` of its final policy scored under the ``metaworld`` protocol (each episode on
    another of the task's goal variations; ``bcmdp evaluate --protocol metaworld``), where it has one."""

    @property
    def train(self) -> dict[str, Any]:
        return self.config["train"]

    @property
    def preset(self) -> str:
        return self.config["preset"]

    @property
    def method(self) -> str:
        """The method's name: the sweep cell's label, else the one its cell folder names, else the
        preset with its changes and any rewards or context it has away from its experiment's
        (``bcmdp.experiments.ENV_KEYWORDS``), so that such a run is never reported as one more seed of
        the experiment's own method; and in every case with each agent field it ran away from what its
        preset means today (:func:`preset_deviations`), so that a run made before a preset changed is
        never one more seed of the changed preset."""
        named = self.state.get("method") or self.folder_method
        if named:
            label = named
        else:
            label = method_label(self.preset, self.train.get("agent_overrides", ()))
            label = "+".join([label, *(f"{k}={new}" for k, _, new in context_deviations(self.config))])
        return "+".join([label, *(f"{k}={ran}" for k, _, ran in preset_deviations(self.config))])

    @property
    def env_id(self) -> str:
        return self.train["env_id"]

    @property
    def seed(self) -> int:
        return int(self.train["seed"])

    @property
    def experiment(self) -> str:
        return self.train.get("experiment", "bcmdp")

    @property
    def budget(self) -> int:
        return int(self.train["steps_per_task"])

    @property
    def total_steps(self) -> int:
        """The budget rounded up to whole episodes (where the trainer stops)."""
        return total_steps(self.budget, int(self.train["max_episode_steps"]))

    @property
    def last_step(self) -> int:
        return max((max(r["time_series"]["steps_per_task"]) for r in self.records.values()), default=0)

    @property
    def finished(self) -> bool:
        """Its final evaluation is on record (the trainer's rule, read from the records alone)."""
        return is_finished(self.last_step, self.total_steps, [self.last_step])

    def wall_time(self) -> tuple[float | None, bool]:
        """``(seconds, exact)``: the wall time of all its attempts from the sweep's record, else (not
        exact) the sum of its episodes' and evaluations' times from the CSV logs, which leaves out
        start-up and checkpoints; None without the training log (the evaluations alone would be a
        small part of the run passed off as all of it)."""
        if "total_wall_s" in self.state:
            return float(self.state["total_wall_s"]), True
        if not (self.path / "train.csv").is_file():
            return None, False
        total = 0.0
        for name, column in (("train.csv", "wall_s"), ("eval.csv", None)):
            try:
                with open(self.path / name, newline="") as fh:
                    for row in csv.DictReader(fh):
                        keys = [column] if column else [k for k in row if k.endswith("/wall_s")]
                        total += sum(float(row[k]) for k in keys if row.get(k))
            except (FileNotFoundError, ValueError):
                continue
        return (total or None), False


def context_deviations(config: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(field, experiment's value, run's value)`` for each reward or context setting
    (``bcmdp.experiments.ENV_KEYWORDS``) a run's ``config.json`` has away from its experiment. Records
    written before the trainer stopped listing them carry settings the env family does not take, as
    None: not a deviation."""
    deviations = sorted((config.get("deviations") or {}).items())
    return [(k, old, new) for k, (old, new) in deviations if k in ENV_KEYWORDS and new is not None]


def preset_deviations(config: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(field, the preset's value today, the run's)`` for each agent field a run's ``config.json`` ran
    away from its preset with its ``--set`` changes as defined now. A field the preset gained after the run
    was made is missing from its config, which therefore ran the field's default (what the field was
    added to keep): ``care-mtrl-*`` runs made before ``actor_attention`` and ``target_context`` ran
    ``shared`` and ``copy``. None for a config that no longer reads (a preset or field since removed)."""
    try:
        today = apply_overrides(get_config(config["preset"]), config["train"].get("agent_overrides", ()))
        ran = config_from_dict(config["agent"])
    except (KeyError, TypeError, ValueError):
        return []
    names = [f.name for f in dataclasses.fields(today)] if type(ran) is type(today) else []
    return [(n, getattr(today, n), getattr(ran, n)) for n in names if getattr(today, n) != getattr(ran, n)]


def read_run(path: Path) -> Run | None:
    """The run in ``path``, or None when the folder holds no trainer run with an evaluation. A
    ``config.json`` that says another run than the folder's checkpoint is a :class:`ResultsError`."""
    try:
        config = read_run_config(path / "config.json", (*RUN_CONFIG_REQUIRED, "max_episode_steps"))
    except GridError as err:
        raise ResultsError(str(err)) from None
    if not is_train_config(config):
        return None
    _check_against_checkpoint(path, config)
    records, new_goals = {}, {}
    for rec_path in sorted(path.glob("eval-*.json")):
        try:
            record = load_result(rec_path)
        except ResultFileError as err:
            raise ResultsError(str(err)) from None
        if record.get("time_series"):
            records[record["split"]] = dict(record)
        elif record["protocol"]["name"] == "metaworld":
            new_goals[record["split"]] = dict(record)
    if not records:
        return None
    try:
        state = read_state(path) or {}
    except GridError as err:
        raise ResultsError(str(err)) from None
    return Run(path, config, records, state, new_goals=new_goals)


def _check_against_checkpoint(path: Path, config: dict[str, Any]) -> None:
    try:
        check_config_matches(path, config)
    except CheckpointError as err:
        raise ResultsError(str(err)) from None


def find_runs(*roots: str | os.PathLike[str]) -> list[Run]:
    """Every run folder under ``roots`` (symlinks followed, each folder once however it is reached),
    in path order."""
    seen: set[Path] = set()
    runs = []
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            raise ResultsError(f"{root} is not a folder")
        for here, dirs, files in os.walk(root, followlinks=True):
            real = Path(here).resolve()
            if real in seen:  # reached again through a link (or a link loop)
                dirs[:] = []
                continue
            seen.add(real)
            dirs[:] = sorted(d for d in dirs if d != "tb")
            run = read_run(Path(here)) if "config.json" in files else None
            if run is not None:
                run.folder_method = _folder_method(run, Path(here).relative_to(root))
                runs.append(run)
    return runs


def _folder_method(run: Run, where: Path) -> str | None:
    """The method named by ``where`` if it is the run's cell folder (``<env>/<method>/<experiment>/
    <budget>/s<seed>``, as a sweep lays them out), else None."""
    split = run.train.get("split")
    env = run.env_id.removeprefix("bcmdp/") + (f"_{split}" if split else "")
    parts = where.parts
    if len(parts) < 5 or parts[-5] != env:
        return None
    if parts[-3:] != (run.experiment, budget_name(run.budget), f"s{run.seed}"):
        return None
    return parts[-4]


def export(
    root: str | os.PathLike[str], dest: str | os.PathLike[str], include_unfinished: bool = False
) -> list[Path]:
    """Copy each finished run's small records (``eval-<split>.json``, :data:`EXPORT_FILES`) from under
    ``root`` to the same relative folder under ``dest``, with its final policy
    (:data:`agents.policy_file.POLICY_FILE`, from its checkpoint; a run without one, e.g. an export,
    keeps the policy file it has, if any); returns the folders written."""
    root, dest = Path(root), Path(dest)
    if dest.resolve() == root.resolve() or root.resolve() in dest.resolve().parents:
        raise ResultsError(f"export into another folder than the sweep's own ({root})")
    out = []
    for run in find_runs(root):
        if not (run.finished or include_unfinished):
            continue
        target = dest / run.path.relative_to(root)
        names = [p.name for p in sorted(run.path.glob("eval-*.json"))] + [
            n for n in EXPORT_FILES if (run.path / n).is_file()
        ]
        if not (run.path / CHECKPOINT_NAME).is_file() and (run.path / POLICY_FILE).is_file():
            names.append(POLICY_FILE)  # an exported run's policy, copied as it is
        relative = run.path.relative_to(root).as_posix()
        here = _machine_paths(run, root, relative)
        for name in names:
            with open(run.path / name, "rb") as src, atomic_write(target / name) as dst:
                if name.endswith(".json"):
                    dst.write(_exported_record(src.read().decode(), relative, here).encode())
                else:
                    shutil.copyfileobj(src, dst)
        if (run.path / CHECKPOINT_NAME).is_file():
            export_policy(run.path, target / POLICY_FILE, run_dir=relative)
        out.append(target)
    return out


def add_policies(root: str | os.PathLike[str], dest: str | os.PathLike[str]) -> list[Path]:
    """Add to records exported before their runs' policies were (``dest``) the final policy of each
    finished run under ``root`` that trained them again. Each such run must give back the records at its
    place under ``dest``: its ``config.json`` and ``eval-<split>.json`` records, as :func:`export` would
    write them, equal the ones there apart from what says when, how fast and on which machine it ran (a
    config's ``runtimes``, a record's ``run`` block), and every training record there has its own. Every
    run is checked and its policy built before anything is written; a policy already there is left as it
    is when it is the same (so a stopped call can be run again) and refused when not. Returns the folders
    that hold the runs' policies."""
    root, dest = Path(root), Path(dest)
    if dest.resolve() == root.resolve() or root.resolve() in dest.resolve().parents:
        raise ResultsError(f"add policies to records outside the sweep's own folder ({root})")
    planned: list[tuple[Path, dict[str, Any], dict[str, Any]]] = []
    done: list[Path] = []
    for run in find_runs(root):
        if not run.finished:
            continue
        relative = run.path.relative_to(root).as_posix()
        target = dest / relative
        ours_names = {p.name for p in run.path.glob("eval-*.json")}
        for theirs in sorted(target.glob("eval-*.json")):
            if theirs.name not in ours_names and _read_json(theirs).get("time_series") is not None:
                raise ResultsError(
                    f"{theirs} is a training record that {run.path} did not write: it is not the run that "
                    "made these records; nothing was written"
                )
        here = _machine_paths(run, root, relative)
        for name in ["config.json", *sorted(ours_names)]:
            if not (target / name).is_file():
                raise ResultsError(
                    f"{target / name} does not exist: --policies-only adds policies to records exported "
                    f"before; export {root} without it to copy new runs"
                )
            ours = json.loads(_exported_record((run.path / name).read_text(), relative, here))
            theirs = _read_json(target / name)
            if name == "config.json":  # where the run trained; the records' run blocks, when and how fast
                ours.pop("runtimes", None)
                theirs.pop("runtimes", None)
            else:
                ours, theirs = comparable(ours), comparable(theirs)
            where = _first_difference(ours, theirs)
            if where is not None:
                raise ResultsError(
                    f"{run.path / name} does not reproduce {target / name} (they differ at {where}): "
                    f"train the run again with the code, settings and versions that made it; nothing was "
                    "written"
                )
        try:
            tensors, header = policy_payload(load_checkpoint(run.path), relative)
        except CheckpointError as err:
            raise ResultsError(f"{run.path}: {err}; nothing was written") from err
        if (target / POLICY_FILE).is_file():
            if not same_policy(target / POLICY_FILE, tensors, header):
                raise ResultsError(
                    f"{target / POLICY_FILE} holds another policy than {run.path}'s final one; delete it "
                    "to replace it; nothing was written"
                )
            done.append(target)
            continue
        planned.append((target, tensors, header))
    if not planned and not done:
        raise ResultsError(f"no finished run under {root}")
    for target, tensors, header in planned:
        write_policy(target / POLICY_FILE, tensors, header)
    return sorted(done + [target for target, _, _ in planned])


def _read_json(path: Path) -> dict[str, Any]:
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ResultsError(f"{path} cannot be read as JSON ({err}); restore it from git") from err
    if not isinstance(record, dict):
        raise ResultsError(f"{path} is not a record (a JSON object); restore it from git")
    return record


def _first_difference(a: Any, b: Any, where: str = "") -> str | None:
    """The path of the first leaf where JSON values ``a`` and ``b`` differ (``tasks[3].success_rate``), or
    None where they are equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                return f"{where}.{key}".lstrip(".")
            found = _first_difference(a[key], b[key], f"{where}.{key}")
            if found is not None:
                return found
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where} (length {len(a)} against {len(b)})".lstrip(".")
        for i, (x, y) in enumerate(zip(a, b)):
            found = _first_difference(x, y, f"{where}[{i}]")
            if found is not None:
                return found
        return None
    return None if a == b and type(a) is type(b) else (where.lstrip(".") or "the top level")


def _machine_paths(run: Run, root: Path, relative: str) -> dict[str, str]:
    """The absolute paths an exported record of ``run`` may hold, each with what the export writes: the
    run's folder (as reached, resolved, and as its trainer and sweep recorded it) as its place under the
    sweep's root, the root as ``.``, and the interpreter (this one and the one the sweep recorded) as
    ``python``."""
    paths = {str(root.absolute()): ".", str(root.resolve()): "."}
    recorded = [run.train.get("run_dir"), (run.state.get("command") or [None])[0]]
    for path, name in zip(recorded, (relative, "python")):
        if isinstance(path, str) and os.path.isabs(path):
            paths[path] = name
    paths.update({str(run.path.absolute()): relative, str(run.path.resolve()): relative})
    if sys.executable:
        paths[sys.executable] = "python"
    return paths


def _exported_record(text: str, relative: str, paths: Mapping[str, str]) -> str:
    """A JSON record as exported: a run config's ``run_dir`` and a sweep state's interpreter set outright,
    then every other mention of ``paths`` (a log tail's) rewritten by :func:`portable`."""
    record = json.loads(text)
    if isinstance(record.get("train"), dict) and "run_dir" in record["train"]:  # config.json
        record["train"]["run_dir"] = relative
    if isinstance(record.get("command"), list) and record["command"]:  # the sweep's cell.json
        record["command"][0] = "python"
    ending = "\n" if text.endswith("\n") else ""
    return portable(json.dumps(record, indent=1) + ending, paths)


_PATH_CHAR = r"[\w~-]"


def portable(text: str, paths: Mapping[str, str]) -> str:
    """``text`` (JSON) with each absolute path of ``paths`` written as its replacement, longest first,
    where it stands as a whole path or as a path's leading folders (not inside another path or name):
    an exported record names its own folder relative to the sweep's root (``Toy-v0/care-toy/bcmdp/2k/s0``)
    and the interpreter as ``python``, so committed records hold no machine's folders."""
    for path in sorted((p for p in paths if p), key=len, reverse=True):
        replacement = json.dumps(paths[path])[1:-1].replace("\\", "\\\\")  # re.sub reads backslashes
        before = rf"(?<!{_PATH_CHAR})(?<![./])"
        after = rf"(?!{_PATH_CHAR}|\.\w|\\u)"  # a longer name, an extension, an escaped letter
        text = re.sub(before + re.escape(json.dumps(path)[1:-1]) + after, replacement, text)
    return text


def recorded_run(cell: Cell, dirs: Sequence[str | os.PathLike[str]]) -> Run | None:
    """The finished run of ``cell`` among exported records (``agents.sweep export``): the folder at the
    cell's place under one of ``dirs`` whose config is the cell's, with its preset as defined today, and
    whose final evaluation is on record; None where there is none. A folder there with other settings or
    short of its budget is not the cell's (the cell is then trained)."""
    for d in dirs:
        path = Path(d) / cell.path
        if not (path / "config.json").is_file():
            continue
        run = read_run(path)
        if run is None or mismatches(cell, run.config) or preset_deviations(run.config) or not run.finished:
            continue
        return run
    return None


def cell_of(config: dict[str, Any]) -> Cell:
    """The sweep cell a hand-started run is (preset and changes, seed, env, split, budget, experiment)."""
    train = config["train"]
    overrides = tuple(o for o in train.get("agent_overrides", ()) if not o.startswith("num_threads="))
    deviations = config.get("deviations") or {}
    return Cell(
        train=tuple(sorted((k, v[1]) for k, v in deviations.items() if v[1] is not None)),
        preset=config["preset"],
        seed=int(train["seed"]),
        env_id=bcmdp.resolve_id(train["env_id"]),
        split=train.get("split"),
        steps_per_task=int(train["steps_per_task"]),
        experiment=train.get("experiment", "bcmdp"),
        overrides=overrides,
    )


def adopt(
    run_dir: str | os.PathLike[str], root: str | os.PathLike[str], cells: Sequence[Cell] | None = None
) -> Path:
    """Link ``run_dir`` into the sweep ``root`` at the folder of the cell it is; returns the link.

    ``cells``: the sweep's cells (its file's grids, expanded); the run must be one of them, which is
    how a run that set fields away from its experiment (``config.json``'s ``deviations``) finds its
    labelled cell. Without ``cells`` the cell is read from the run's config alone, which cannot name
    such a run's folder, so it is refused rather than filed as the experiment's own cell.
    """
    run_dir = Path(run_dir).resolve()
    config = read_run_config(run_dir / "config.json")
    if not is_train_config(config):
        raise ResultsError(f"{run_dir} has no agents.train config.json; adopt a run folder")
    _check_against_checkpoint(run_dir, config)
    if cells is None:
        cell = cell_of(config)
        changed = [f"{k}: {old!r} -> {new!r}" for k, old, new in context_deviations(config)]
        if changed:
            raise ResultsError(
                f"{run_dir} is not the {cell.experiment!r} experiment's own cell: its rewards or context "
                f"differ ({'; '.join(changed)}); adopt it with --config SWEEP_FILE, whose grid names its "
                "cell (the fields in `train` and a `label`)"
            )
    else:
        matching = [c for c in cells if not mismatches(c, config)]
        if len(matching) != 1:
            near = min(cells, key=lambda c: len(mismatches(c, config)), default=None)
            why = "" if near is None else f"; nearest {near.name}: {'; '.join(mismatches(near, config))}"
            raise ResultsError(
                f"{run_dir} is {len(matching)} of the sweep's {len(cells)} cells, not one{why}"
            )
        (cell,) = matching
    link = Path(root) / cell.path
    if link.is_symlink() and link.resolve() == run_dir:
        return link
    if link.exists() or link.is_symlink():
        raise ResultsError(f"{link} already exists; the sweep has its own run of that cell")
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(run_dir, target_is_directory=True)
    return link
