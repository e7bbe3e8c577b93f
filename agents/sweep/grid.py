"""The grid of a sweep: which cells exist, checked before anything runs.

A cell is one trainer run: (preset, seed, env id, split, budget in steps per task, experiment), plus any
TrainConfig fields (``train``) and agent-preset changes (``overrides``, the trainer's ``--set``) shared
by the grid it came from. A grid is the cross product of its lists; a sweep is the union of its grids.

Every name is checked here, against the same registries the trainer uses (presets, env ids, splits,
experiments, TrainConfig fields and each preset's fields), so a typo fails before the first cell starts,
naming the closest valid value.
"""

from __future__ import annotations

import dataclasses
import difflib
import fnmatch
import hashlib
import itertools
import re
import tomllib
import typing
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path, PurePosixPath
from typing import Any

import bcmdp
from agents.common.config import apply_overrides, parse_field_value
from agents.envs import train_suite
from agents.registry import PRESETS, get_config, preset_for
from agents.trainer import TrainConfig, check_config
from bcmdp.experiments import DEFAULT_EXPERIMENT

SWEEP_FIELDS = ("agent", "env_id", "split", "seed", "steps_per_task", "experiment", "agent_overrides")
"""TrainConfig fields that are axes of the grid (not ``train`` entries)."""
OWNED_FIELDS = ("run_dir", "progress")
"""TrainConfig fields the sweep sets itself for every cell."""
EXECUTION_FIELDS = (
    "checkpoint_every",
    "device",
    "vector_strategy",
    "eval_vector_strategy",
    "interpret",
    "tensorboard",
)
"""TrainConfig fields that change how a cell runs, not what it measures: they are passed when a cell
starts, never part of its identity or its folder name (a run adopted with other values still matches)."""
EXECUTION_OVERRIDES = ("num_threads",)
"""Agent fields of the same kind (``num_threads`` is set from the cell's CPUs)."""
DEFAULT_TRAIN = {"eval_vector_strategy": "sync", "interpret": True, "tensorboard": True}
"""Execution settings of a cell unless its grid gives others: evaluation envs in the cell's own process
(one CPU per cell; the async evaluation would start a process per task)."""

GRID_KEYS = (
    "presets",
    "seeds",
    "env_ids",
    "splits",
    "steps_per_task",
    "experiments",
    "train",
    "set",
    "label",
)
"""Keys of a grid (a ``[[grid]]`` table of a sweep file, or the top level of one)."""
FILE_KEYS = (*GRID_KEYS, "root", "grid")


class GridError(ValueError):
    """A sweep grid that cannot run; the message names the entry and the fix."""


def _closest(kind: str, name: str, valid: Iterable[str]) -> GridError:
    valid = list(valid)
    close = difflib.get_close_matches(str(name), valid, n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(map(repr, close))}?" if close else "."
    shown = ", ".join(map(repr, valid[:16])) + (", ..." if len(valid) > 16 else "")
    return GridError(f"unknown {kind} {name!r}{hint} Valid: {shown}")


def budget_name(steps: int) -> str:
    """``100000`` -> ``100k``, ``2000000`` -> ``2M``; other values as digits."""
    if steps % 1_000_000 == 0:
        return f"{steps // 1_000_000}M"
    if steps % 1000 == 0:
        return f"{steps // 1000}k"
    return str(steps)


def parse_budget(text: str | int) -> int:
    """``"100k"``, ``"2M"``, ``"1500"`` or an int -> steps per task."""
    if isinstance(text, int) and not isinstance(text, bool):
        value = text
    else:
        m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kKmM]?)\s*", str(text))
        if not m:
            raise GridError(f"steps per task {text!r} is not a number (write 100000, 100k or 2M)")
        scale = {"": 1, "k": 1000, "m": 1_000_000}[m.group(2).lower()]
        exact = Fraction(m.group(1)) * scale  # exact: a float would round large budgets
        if exact.denominator != 1:
            raise GridError(f"steps per task {text!r} is not a whole number of steps")
        value = int(exact)
    if value <= 0:
        raise GridError(f"steps per task must be positive, got {text!r}")
    return value


MAX_SEEDS = 10_000
"""Seeds a range may name (more is a typo: each seed is a training run)."""


def parse_seeds(items: Sequence[str | int]) -> tuple[int, ...]:
    """Seeds from ints, ``"3"``, ranges ``"0-4"`` (inclusive) and comma lists ``"0,2,5"``."""
    out: list[int] = []
    seen: set[int] = set()
    for item in items:
        if isinstance(item, int) and not isinstance(item, bool):
            parts = [str(item)]
        else:
            parts = [p for p in str(item).split(",") if p.strip()]
        for part in parts:
            m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
            if not m:
                raise GridError(f"seed {part!r} is not a non-negative integer or a range like 0-4")
            lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
            if hi < lo:
                raise GridError(f"seed range {part!r} is empty (write low-high)")
            if hi - lo >= MAX_SEEDS:
                raise GridError(f"seed range {part!r} has {hi - lo + 1:,} seeds; at most {MAX_SEEDS:,} do")
            out += [s for s in range(lo, hi + 1) if s not in seen]
            seen.update(range(lo, hi + 1))
    return tuple(out)


@dataclass(frozen=True)
class Cell:
    """One trainer run of the sweep."""

    preset: str
    seed: int
    env_id: str
    split: str | None
    steps_per_task: int
    experiment: str
    train: tuple[tuple[str, Any], ...] = ()
    """TrainConfig fields of the cell that change what it measures (sorted by name)."""
    execution: tuple[tuple[str, Any], ...] = ()
    """TrainConfig fields that only change how it runs (:data:`EXECUTION_FIELDS`)."""
    overrides: tuple[str, ...] = ()
    """``FIELD=VALUE`` changes to the preset (the trainer's ``--set``)."""
    label: str | None = None
    """The method's name in folders and tables; None: the preset, with its overrides if any."""

    @property
    def method(self) -> str:
        return self.label or method_label(self.preset, self.overrides)

    @property
    def path(self) -> PurePosixPath:
        """The cell's folder under the sweep root:
        ``<env>[_<split>]/<method>/<experiment>/<budget>/s<seed>``."""
        env = self.env_id.removeprefix("bcmdp/") + (f"_{self.split}" if self.split else "")
        return PurePosixPath(
            env, self.method, self.experiment, budget_name(self.steps_per_task), f"s{self.seed}"
        )

    @property
    def name(self) -> str:
        return str(self.path)

    def identity(self) -> dict[str, Any]:
        """What decides the cell's numbers: compared with a run folder's config before it is resumed."""
        return {
            "preset": self.preset,
            "seed": self.seed,
            "env_id": self.env_id,
            "split": self.split,
            "steps_per_task": self.steps_per_task,
            "experiment": self.experiment,
            "overrides": sorted(self.overrides),
            **dict(self.train),
        }

    def settings(self) -> dict[str, Any]:
        """The cell's TrainConfig as the trainer resolves it (every setting it leaves to its experiment
        filled in for its env family)."""
        return self.config().to_dict()

    def config(self, started: bool = False) -> TrainConfig:
        """The cell's resolved TrainConfig; ``started``: with its execution fields and preset changes too,
        as its trainer is started."""
        train = dict(self.train)
        extra = {**dict(self.execution), "agent_overrides": self.overrides} if started else {}
        config = TrainConfig(
            env_id=self.env_id,
            split=self.split,
            agent=self.preset,
            steps_per_task=self.steps_per_task,
            seed=self.seed,
            experiment=self.experiment,
            **train,
            **extra,
        )
        return config.resolved(train_suite(self.env_id, train.get("task")))

    def check(self) -> None:
        """Refuse, naming the cell, what its trainer would refuse at its start: the trainer's own
        :func:`agents.trainer.check_config` on the cell's config (intervals, episodes, goals, protocol,
        vector strategies, device), so that no cell fails after others have run."""
        try:
            check_config(self.config(started=True))
        except (KeyError, TypeError, ValueError) as err:
            reason = err.args[0] if err.args else err
            raise GridError(f"{self.name}: agents.train would refuse it: {reason}") from None

    def train_argv(self, run_dir: str | Path, threads: int) -> list[str]:
        """``python -m agents.train`` arguments that start this cell in ``run_dir``."""
        argv = [
            "--agent", self.preset,
            "--env-id", self.env_id,
            "--seed", str(self.seed),
            "--steps-per-task", str(self.steps_per_task),
            "--experiment", self.experiment,
            "--run-dir", str(run_dir),
            "--no-progress",
        ]  # fmt: skip
        if self.split is not None:
            argv += ["--split", self.split]
        for name, value in (*self.train, *self.execution):
            argv += _flag(name, value)
        for item in self.overrides:
            argv += ["--set", item]
        if not any(o.split("=", 1)[0] == "num_threads" for o in self.overrides):
            argv += ["--set", f"num_threads={threads}"]
        return argv

    def resume_argv(self, run_dir: str | Path) -> list[str]:
        """``python -m agents.train`` arguments that continue this cell's run (its saved config wins)."""
        argv = ["--resume", str(run_dir), "--steps-per-task", str(self.steps_per_task), "--no-progress"]
        for name, value in self.execution:
            if name in ("interpret", "tensorboard"):  # the execution fields a resume may change
                argv += _flag(name, value)
        return argv


def _flag(name: str, value: Any) -> list[str]:
    flag = "--" + name.replace("_", "-")
    if isinstance(value, bool):
        return [flag if value else "--no-" + name.replace("_", "-")]
    return [flag, str(value)]


def method_label(preset: str, overrides: Sequence[str]) -> str:
    """A preset's name with its changes: ``care-toy+hidden_dim=32`` (a short hash when that is long)."""
    changes = sorted(o for o in overrides if o.split("=", 1)[0] not in EXECUTION_OVERRIDES)
    if not changes:
        return preset
    text = ",".join(changes)
    if len(text) <= 40 and re.fullmatch(r"[A-Za-z0-9_.,=+-]+", text):
        return f"{preset}+{text}"
    return f"{preset}+{hashlib.sha1(text.encode()).hexdigest()[:8]}"


@dataclass(frozen=True)
class Grid:
    """Lists whose cross product is a set of cells (unparsed names, checked by :func:`expand`)."""

    presets: tuple[str, ...] = ()
    """Preset names (``care-mt10``), family names resolved per env (``care`` -> ``care-toy`` on the
    toy), or shell patterns over the preset names (``*-toy``)."""
    seeds: tuple[int, ...] = ()
    env_ids: tuple[str, ...] = ()
    splits: tuple[str, ...] = ()
    """Training splits; none given: the env id's default."""
    steps_per_task: tuple[int, ...] = ()
    experiments: tuple[str, ...] = ()
    """Experiment names (``bcmdp.experiments``); none given: the trainer's default."""
    train: Mapping[str, Any] = field(default_factory=dict)
    """TrainConfig fields for every cell (values typed, or text as on the command line)."""
    overrides: tuple[str, ...] = ()
    label: str | None = None

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], where: str) -> Grid:
        """A grid from a sweep file's table (TOML types, or text as on the command line)."""
        for key in d:
            if key not in GRID_KEYS:
                raise _closest(f"key in {where}", key, GRID_KEYS)
        listed = {
            k: _as_list(d.get(k, []), f"{where}: {k}", str)
            for k in ("presets", "env_ids", "splits", "experiments")
        }
        sets = d.get("set", {})
        if not isinstance(sets, Mapping):
            raise GridError(f"{where}: 'set' is a table of agent fields (set = {{ hidden_dim = 32 }})")
        train = d.get("train", {})
        if not isinstance(train, Mapping):
            raise GridError(
                f"{where}: 'train' is a table of TrainConfig fields (train = {{ eval_every = 500 }})"
            )
        budgets = _as_list(d.get("steps_per_task", []), f"{where}: steps_per_task", str | int)
        label = d.get("label")
        if label is not None and not isinstance(label, str):
            raise GridError(f"{where}: 'label' is a name, got {label!r}")
        return cls(
            presets=tuple(map(str, listed["presets"])),
            seeds=parse_seeds(_as_list(d.get("seeds", []), f"{where}: seeds", str | int)),
            env_ids=tuple(map(str, listed["env_ids"])),
            splits=tuple(map(str, listed["splits"])),
            steps_per_task=tuple(map(parse_budget, budgets)),
            experiments=tuple(map(str, listed["experiments"])),
            train=dict(train),
            overrides=tuple(f"{k}={_text(v)}" for k, v in sets.items()),
            label=label,
        )

    def merged(self, defaults: Grid) -> Grid:
        """This grid with every list it leaves empty taken from ``defaults`` (the file's top level)."""
        return Grid(
            presets=self.presets or defaults.presets,
            seeds=self.seeds or defaults.seeds,
            env_ids=self.env_ids or defaults.env_ids,
            splits=self.splits or defaults.splits,
            steps_per_task=self.steps_per_task or defaults.steps_per_task,
            experiments=self.experiments or defaults.experiments,
            train={**defaults.train, **self.train},
            overrides=(*defaults.overrides, *self.overrides),
            label=self.label or defaults.label,
        )


def _as_list(value: Any, where: str, kind: Any) -> list[Any]:
    """``value`` as a list of ``kind`` (a single value is a list of one)."""
    items = list(value) if isinstance(value, list | tuple) else [value]
    bad = [v for v in items if isinstance(v, bool) or not isinstance(v, kind)]
    if bad:
        what = "names (strings)" if kind is str else "whole numbers or strings"
        raise GridError(f"{where}: expected a list of {what}, got {value!r}")
    return items


def _text(value: Any) -> str:
    """A TOML value as ``--set`` text (lists as comma lists, booleans lower case)."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return ",".join(_text(v) for v in value)
    return str(value)


def load_file(path: str | Path) -> tuple[list[Grid], str | None]:
    """The grids of a sweep file and its ``root`` (None when it names none).

    The top level is a grid; each ``[[grid]]`` table is a further grid whose missing keys come from the
    top level (when a file has ``[[grid]]`` tables, the top level alone is not run)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GridError(f"no sweep file {path}") from None
    except IsADirectoryError:
        raise GridError(f"{path} is a folder; give the sweep file (TOML)") from None
    except UnicodeDecodeError as err:
        raise GridError(
            f"{path} is not UTF-8 text (byte {err.object[err.start]:#04x} at offset {err.start}), so not a "
            "TOML file; save it as UTF-8"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise GridError(f"{path} is not valid TOML: {err}") from None
    for key in data:
        if key not in FILE_KEYS:
            raise _closest(f"key in {path}", key, FILE_KEYS)
    top = {k: v for k, v in data.items() if k not in ("root", "grid")}
    base = Grid.from_mapping(top, str(path))
    blocks = data.get("grid", [])
    if not isinstance(blocks, list) or not all(isinstance(b, Mapping) for b in blocks):
        raise GridError(f"{path}: write each grid as a [[grid]] table")
    grids = [Grid.from_mapping(b, f"{path} [[grid]] {i + 1}").merged(base) for i, b in enumerate(blocks)]
    root = data.get("root")
    if root is not None and not isinstance(root, str):
        raise GridError(f'{path}: root is a folder name, root = "runs/my-sweep"; got {root!r}')
    return grids or [base], root


def _train_fields() -> dict[str, Any]:
    hints = typing.get_type_hints(TrainConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(TrainConfig)}


def _typed_train(name: str, value: Any) -> Any:
    fields = _train_fields()
    allowed = [n for n in fields if n not in SWEEP_FIELDS + OWNED_FIELDS]
    if name not in allowed:
        if name in SWEEP_FIELDS:
            raise GridError(f"{name!r} is an axis of the grid, not a 'train' field: give it as a grid list")
        if name in OWNED_FIELDS:
            raise GridError(f"{name!r} is set by the sweep for each cell; remove it from 'train'")
        raise _closest("TrainConfig field", name, allowed)
    text = value if isinstance(value, str) else _text(value)
    try:
        return parse_field_value(name, text, fields[name])  # None (text "none") leaves the experiment's
    except ValueError as err:
        raise GridError(str(err).replace("--set", "train")) from None


def _presets_for(pattern: str, suite: Any) -> list[str]:
    if any(c in pattern for c in "*?["):
        found = fnmatch.filter(PRESETS, pattern)
        if not found:
            raise GridError(f"preset pattern {pattern!r} matches no preset; presets: {', '.join(PRESETS)}")
        return found
    try:
        return [preset_for(pattern, suite)]
    except KeyError as err:
        raise GridError(err.args[0]) from None


def _grid_cells(grid: Grid, where: str) -> Iterator[Cell]:
    """The cells of one grid, each name checked."""
    missing = [
        k
        for k, v in (
            ("presets", grid.presets),
            ("seeds", grid.seeds),
            ("env_ids", grid.env_ids),
            ("steps_per_task", grid.steps_per_task),
        )
        if not v
    ]
    if missing:
        raise GridError(
            f"{where} is empty: it has no {', '.join(missing)} (a sweep needs at least one preset, seed, "
            "env id and budget, e.g. --presets care-toy --seeds 0 --env-ids bcmdp/Toy-v0 "
            "--steps-per-task 2000)"
        )
    if grid.label is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.+=-]*", grid.label):
        raise GridError(f"label {grid.label!r}: use letters, digits and . _ + = - (it names folders)")
    experiments = grid.experiments or (DEFAULT_EXPERIMENT,)
    for experiment in experiments:
        try:
            bcmdp.get_experiment(experiment)
        except ValueError as err:
            raise GridError(str(err)) from None
    typed = {k: v for k, v in ((k, _typed_train(k, v)) for k, v in grid.train.items()) if v is not None}
    execution = tuple(
        sorted({**DEFAULT_TRAIN, **{k: v for k, v in typed.items() if k in EXECUTION_FIELDS}}.items())
    )
    measured = tuple(sorted((k, v) for k, v in typed.items() if k not in EXECUTION_FIELDS))
    for env_id, split in itertools.product(grid.env_ids, grid.splits or (None,)):
        try:
            full_id = bcmdp.resolve_id(env_id)
            suite = train_suite(full_id, dict(measured).get("task"))
            if split is not None:
                suite.split(split)
        except ValueError as err:
            raise GridError(f"{env_id}: {err}") from None
        presets = [preset for pattern in grid.presets for preset in _presets_for(pattern, suite)]
        for preset in presets:
            try:
                apply_overrides(get_config(preset), grid.overrides)
            except (KeyError, ValueError) as err:
                raise GridError(f"preset {preset!r}: {err.args[0]}") from None
        for preset, budget, experiment, seed in itertools.product(
            presets, grid.steps_per_task, experiments, grid.seeds
        ):
            yield Cell(
                preset=preset,
                seed=seed,
                env_id=full_id,
                split=split,
                steps_per_task=budget,
                experiment=experiment,
                train=measured,
                execution=execution,
                overrides=tuple(grid.overrides),
                label=grid.label,
            )


def expand(grids: Sequence[Grid]) -> list[Cell]:
    """Every cell of the grids, in order, each checked; a :class:`GridError` names the first fault.

    Duplicate cells (the same folder with the same settings) are kept once; the same folder with other
    settings is an error (give one grid a ``label``)."""
    cells: dict[PurePosixPath, Cell] = {}
    for n, grid in enumerate(grids, 1):
        for cell in _grid_cells(grid, f"grid {n}" if len(grids) > 1 else "the grid"):
            cell.check()
            old = cells.setdefault(cell.path, cell)
            if old.identity() != cell.identity():
                raise GridError(
                    f"two cells share the folder {cell.path} with different settings "
                    f"({_difference(old, cell)}); give one of their grids a label"
                )
    if not cells:
        raise GridError("the grid is empty")
    return list(cells.values())


def _difference(a: Cell, b: Cell) -> str:
    ia, ib = a.identity(), b.identity()
    keys = sorted(set(ia) | set(ib))
    return "; ".join(f"{k}: {ia.get(k)!r} vs {ib.get(k)!r}" for k in keys if ia.get(k) != ib.get(k))
