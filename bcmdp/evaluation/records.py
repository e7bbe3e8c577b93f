"""Result records: the JSON document an evaluation produces, checked on the way in and out.

A record is a plain JSON object (see ``result.schema.json`` beside this file and ``docs/evaluation.md``).
Everything in it except the ``run`` section (wall-clock time, throughput, creation date, host software)
is a function of the policy, the env id, the protocol and the seed, so two evaluations with the same
inputs give records that :func:`comparable` maps to equal objects.

Records are written atomically (a temporary file in the same folder, then ``os.replace``), so an
interrupted run leaves either the previous file or none, never half a record.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import platform
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import bcmdp
from bcmdp.embeddings import model_info
from bcmdp.io import atomic_write
from bcmdp.registration import suite_of

SCHEMA = "bcmdp.evaluation.result"
SCHEMA_VERSION = 1
"""Bumped whenever a field changes meaning or a required field is added."""
SCHEMA_FILE = Path(__file__).with_name("result.schema.json")

_REQUIRED = {
    "schema": str,
    "schema_version": int,
    "method": str,
    "policy": str,
    "env_id": str,
    "split": str,
    "seed": int,
    "protocol": dict,
    "env_kwargs": dict,
    "versions": dict,
    "embedding_model": dict,
    "tasks": list,
    "overall": dict,
}
_TASK_REQUIRED = {
    "task": str,
    "task_id": int,
    "episodes": int,
    "success_rate": (int, float),
    "mean_return": (int, float),
    "mean_length": (int, float),
    "variations": list,
    "successes": list,
    "returns": list,
}
_PROTOCOL_REQUIRED = {"name": str, "episodes_per_task": int, "max_episode_steps": int, "goals": str}


class ResultFileError(ValueError):
    """A result file that cannot be read as a bcmdp result record; the message names the file and the fix."""


class EvaluationResult(dict):
    """A result record (a ``dict``, so ``json.dump`` takes it as is) with a few conveniences."""

    @property
    def success(self) -> float:
        """Mean success rate over the tasks (each task weighs the same)."""
        return float(self["overall"]["success_rate"])

    @property
    def task_success(self) -> dict[str, float]:
        """``{task: success rate}`` in the split's order."""
        return {t["task"]: float(t["success_rate"]) for t in self["tasks"]}

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the record to ``path`` atomically; returns the path."""
        return save_result(self, path)

    def comparable(self) -> dict[str, Any]:
        """The record without its ``run`` section: equal for equal inputs."""
        return comparable(self)


def comparable(record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` without the parts that change from run to run (the ``run`` section)."""
    return {k: v for k, v in record.items() if k != "run"}


def _type_name(t: type | tuple[type, ...]) -> str:
    if isinstance(t, tuple):
        return " or ".join(x.__name__ for x in t)
    return t.__name__


def _check_fields(obj: Mapping[str, Any], required: Mapping[str, Any], where: str) -> None:
    for key, kind in required.items():
        if key not in obj:
            raise ValueError(f"{where} has no {key!r}")
        value = obj[key]
        if isinstance(value, bool) and kind is not bool or not isinstance(value, kind):
            raise ValueError(f"{where}[{key!r}] should be {_type_name(kind)}, got {type(value).__name__}")


def validate_record(record: Any) -> None:
    """Raise ``ValueError`` naming the first thing that makes ``record`` not a valid result record."""
    if not isinstance(record, Mapping):
        raise ValueError(f"a result record is a JSON object, got {type(record).__name__}")
    if record.get("schema") != SCHEMA:
        raise ValueError(
            f"not a bcmdp result record (its 'schema' is {record.get('schema')!r}, not {SCHEMA!r})"
        )
    version = record.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ValueError(
            f"result schema version {version!r} is not the version this bcmdp reads ({SCHEMA_VERSION}); "
            "re-run the evaluation with this version, or read it with the bcmdp that wrote it"
        )
    _check_fields(record, _REQUIRED, "record")
    _check_fields(record["protocol"], _PROTOCOL_REQUIRED, "record['protocol']")
    if not record["tasks"]:
        raise ValueError("record['tasks'] is empty")
    for i, task in enumerate(record["tasks"]):
        where = f"record['tasks'][{i}]"
        if not isinstance(task, Mapping):
            raise ValueError(f"{where} should be an object")
        _check_fields(task, _TASK_REQUIRED, where)
        n = task["episodes"]
        for key in ("variations", "successes", "returns"):
            if len(task[key]) != n:
                raise ValueError(f"{where}[{key!r}] has {len(task[key])} entries for {n} episodes")
        if not 0.0 <= task["success_rate"] <= 1.0:
            raise ValueError(f"{where}['success_rate'] = {task['success_rate']} is outside [0, 1]")
        _check_episodes(task, where)
    if "success_rate" not in record["overall"]:
        raise ValueError("record['overall'] has no 'success_rate'")
    _check_tasks(record)
    _check_protocol_ran(record)
    overall = record["overall"]["success_rate"]
    mean = sum(t["success_rate"] for t in record["tasks"]) / len(record["tasks"])
    if not isinstance(overall, int | float) or isinstance(overall, bool) or abs(overall - mean) > _TOLERANCE:
        raise ValueError(
            f"record['overall']['success_rate'] = {overall} is not the mean of its tasks' success rates "
            f"({mean:.6g}); the record was edited or is corrupt"
        )
    series = record.get("time_series")
    if series is not None:
        check_time_series(series, [t["task"] for t in record["tasks"]])
        _check_curve_ends_at_final(record, series)


_TOLERANCE = 1e-6
"""How far a stored mean may be from the mean of the values it summarises (rounding in the JSON)."""


def _check_episodes(task: Mapping[str, Any], where: str) -> None:
    """Per-episode values in range, and the task's success rate the mean of its episodes."""
    successes, returns = task["successes"], task["returns"]
    if task["episodes"] < 1:
        raise ValueError(f"{where}['episodes'] = {task['episodes']}; a task needs at least one episode")
    if any(s not in (0, 1) or isinstance(s, float) and s not in (0.0, 1.0) for s in successes):
        raise ValueError(f"{where}['successes'] must hold 0 or 1 per episode, got {successes[:8]}")
    if any(isinstance(r, bool) or not isinstance(r, int | float) or not math.isfinite(r) for r in returns):
        raise ValueError(f"{where}['returns'] must be finite numbers")
    mean = sum(successes) / len(successes)
    if abs(task["success_rate"] - mean) > _TOLERANCE:
        raise ValueError(
            f"{where}['success_rate'] = {task['success_rate']} is not the mean of its episodes' successes "
            f"({mean:.6g}); the record was edited or is corrupt"
        )


def _check_tasks(record: Mapping[str, Any]) -> None:
    """The record's tasks are exactly its env id's split, each once, under its own task id."""
    names = [t["task"] for t in record["tasks"]]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"record['tasks'] lists {repeated} more than once")
    try:
        suite = suite_of(record["env_id"], task=(record.get("env_kwargs") or {}).get("task"))
        split = suite.split(record["split"])
    except (ValueError, KeyError) as err:
        raise ValueError(f"record names an env id and split bcmdp does not know: {err}") from None
    foreign = [n for n in names if n not in split]
    missing = [n for n in split if n not in names]
    if foreign or missing:
        raise ValueError(
            f"record['tasks'] do not match split {record['split']!r} of {record['env_id']}"
            + (f": not in the split {foreign}" if foreign else "")
            + (f"; missing {missing}" if missing else "")
        )
    for task in record["tasks"]:
        if task["task_id"] != suite.task_id(task["task"]):
            raise ValueError(
                f"record's task {task['task']!r} has task_id {task['task_id']}; in {record['env_id']} it is "
                f"{suite.task_id(task['task'])}"
            )


def _check_protocol_ran(record: Mapping[str, Any]) -> None:
    """The record's tasks ran what its protocol section says (the report titles tables from it): that
    many episodes per task, each to the episode length, one goal per task under fixed goals; and the env
    keywords and settings agree with it."""
    p = record["protocol"]
    episodes, steps, goals = p["episodes_per_task"], p["max_episode_steps"], p["goals"]
    for i, task in enumerate(record["tasks"]):
        where = f"record['tasks'][{i}] ({task['task']})"
        if task["episodes"] != episodes:
            raise ValueError(
                f"{where} has {task['episodes']} episodes; its protocol says {episodes} per task: the record "
                "was edited or is corrupt"
            )
        if abs(task["mean_length"] - steps) > _TOLERANCE:
            raise ValueError(
                f"{where} has a mean episode length of {task['mean_length']}; its protocol's episodes are "
                f"{steps} steps: the record was edited or is corrupt"
            )
        if goals == "fixed" and len(set(task["variations"])) > 1:
            raise ValueError(
                f"{where} ran goal variations {sorted(set(task['variations']))}; its protocol's fixed goals "
                "are one per task: the record was edited or is corrupt"
            )
    ran = {"split": record["split"], "max_episode_steps": steps, "goals": goals}
    for section in ("env_kwargs", "env_settings"):
        given = record.get(section) or {}
        for key, value in ran.items():
            if key in given and given[key] != value:
                raise ValueError(
                    f"record[{section!r}][{key!r}] is {given[key]!r}, but the record is of {key} {value!r}: "
                    "the record was edited or is corrupt"
                )
    overall = record["overall"]
    for key, value in (("n_tasks", len(record["tasks"])), ("n_episodes", episodes * len(record["tasks"]))):
        if key in overall and overall[key] != value:
            raise ValueError(
                f"record['overall'][{key!r}] is {overall[key]!r}; the tasks hold {value}: the record was "
                "edited or is corrupt"
            )


def _check_curve_ends_at_final(record: Mapping[str, Any], series: Mapping[str, Any]) -> None:
    """A learning curve's last point is the record's own (final) evaluation."""
    last = series["success"][-1]
    final = record["overall"]["success_rate"]
    if abs(last - final) > _TOLERANCE:
        raise ValueError(
            f"time_series ends at success {last} (step {series['steps_per_task'][-1]}), but the record's own "
            f"(final) success is {final}: the curve's last point must be the final evaluation; the record "
            "was edited or is corrupt"
        )
    rates = {t["task"]: t["success_rate"] for t in record["tasks"]}
    for task, values in (series.get("task_success") or {}).items():
        if abs(values[-1] - rates[task]) > _TOLERANCE:
            raise ValueError(
                f"time_series['task_success'][{task!r}] ends at {values[-1]}, but the record's own success "
                f"of {task!r} is {rates[task]}: the record was edited or is corrupt"
            )


def check_time_series(series: Any, tasks: Sequence[str] | None = None) -> None:
    """Check a ``time_series`` section: equal lengths, increasing steps, successes in [0, 1]."""
    if not isinstance(series, Mapping) or "steps_per_task" not in series or "success" not in series:
        raise ValueError("time_series must be an object with 'steps_per_task' and 'success' lists")
    steps, success = series["steps_per_task"], series["success"]
    if not isinstance(steps, list) or not isinstance(success, list):
        raise ValueError("time_series['steps_per_task'] and ['success'] must be lists")
    if any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in steps):
        raise ValueError("time_series['steps_per_task'] must hold whole numbers of steps (0 or more)")
    if not steps or len(steps) != len(success):
        raise ValueError(
            f"time_series has {len(steps)} steps and {len(success)} success values; they must match (and "
            "not be empty)"
        )
    if any(b <= a for a, b in zip(steps, steps[1:])):
        raise ValueError("time_series['steps_per_task'] must be strictly increasing")
    if any(not (_is_number(s) and 0.0 <= s <= 1.0) for s in success):
        raise ValueError("time_series['success'] values must be numbers in [0, 1]")
    per_task = series.get("task_success")
    if per_task is not None:
        if not isinstance(per_task, Mapping):
            raise ValueError("time_series['task_success'] must be an object of {task: [success, ...]}")
        if tasks is not None and set(per_task) - set(tasks):
            raise ValueError(
                f"time_series['task_success'] names tasks not in the record: {set(per_task) - set(tasks)}"
            )
        for task, values in per_task.items():
            if not isinstance(values, list) or len(values) != len(steps):
                raise ValueError(
                    f"time_series['task_success'][{task!r}] must be a list of {len(steps)} values"
                )
            if any(not (_is_number(s) and 0.0 <= s <= 1.0) for s in values):
                raise ValueError(f"time_series['task_success'][{task!r}] values must be numbers in [0, 1]")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _jsonable(value: Any) -> Any:
    """``value`` with numpy scalars and arrays, tuples and paths turned into JSON types; NaN kept out."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bool | str) or value is None:
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _jsonable(value.tolist())
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "value") and isinstance(value.value, str | int):  # enums
        return value.value
    return repr(value)


def save_result(record: Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """Validate ``record`` and write it to ``path`` atomically (temp file, then ``os.replace``)."""
    record = _jsonable(record)
    validate_record(record)
    path = Path(path)
    text = json.dumps(record, indent=1, allow_nan=False) + "\n"
    with atomic_write(path, "w") as f:
        f.write(text)
    return path


def load_result(path: str | os.PathLike[str]) -> EvaluationResult:
    """Read and check a result file; a :class:`ResultFileError` says which file and what to do."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ResultFileError(f"{path}: no such result file; check the path") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ResultFileError(
            f"{path}: cannot read it ({err}); pass a JSON file written by `bcmdp evaluate`"
        ) from None
    try:
        record = json.loads(text)
    except json.JSONDecodeError as err:
        raise ResultFileError(
            f"{path}: not JSON ({err.msg} at line {err.lineno}); pass a file written by `bcmdp evaluate`"
        ) from None
    try:
        validate_record(record)
    except ValueError as err:
        raise ResultFileError(f"{path}: {err}; pass a file written by `bcmdp evaluate`") from None
    return EvaluationResult(record)


def with_time_series(
    record: Mapping[str, Any],
    steps_per_task: Sequence[int],
    success: Sequence[float],
    task_success: Mapping[str, Sequence[float]] | None = None,
) -> EvaluationResult:
    """A copy of ``record`` with a learning curve: mean success after ``steps_per_task[i]`` steps per task.

    The curve's last point should be the evaluation ``record`` itself reports (the "final" figure).
    """
    series: dict[str, Any] = {
        "steps_per_task": [int(s) for s in steps_per_task],
        "success": [float(s) for s in success],
    }
    if task_success is not None:
        series["task_success"] = {t: [float(x) for x in v] for t, v in task_success.items()}
    check_time_series(series, [t["task"] for t in record["tasks"]])
    out = EvaluationResult(record)
    out["time_series"] = series
    return out


def training_record(evaluations: Sequence[tuple[int, Mapping[str, Any]]]) -> EvaluationResult:
    """One record for a training run from its periodic evaluations ``[(steps_per_task, record), ...]``.

    The last evaluation is the record's own figures ("final"); every evaluation becomes a point of the
    time series, so the report can also show the best mean over training.
    """
    if not evaluations:
        raise ValueError("training_record needs at least one (steps_per_task, record) pair")
    evaluations = sorted(evaluations, key=lambda e: e[0])
    final = evaluations[-1][1]
    tasks = [t["task"] for t in final["tasks"]]
    per_task: dict[str, list[float]] = {t: [] for t in tasks}
    for _, rec in evaluations:
        rates = {t["task"]: t["success_rate"] for t in rec["tasks"]}
        for t in tasks:
            per_task[t].append(float(rates[t]))
    return with_time_series(
        final,
        [s for s, _ in evaluations],
        [float(r["overall"]["success_rate"]) for _, r in evaluations],
        per_task,
    )


def versions(
    embedding_model: str | None = None, embedding_transform: str = "none"
) -> tuple[dict[str, str | None], dict[str, Any]]:
    """``(package versions, embedding model info)`` for the record."""

    def dist(name: str) -> str | None:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    out = {
        "bcmdp": bcmdp.__version__,
        "metaworld": dist("metaworld"),
        "mujoco": dist("mujoco"),
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }
    return out, _jsonable(model_info(embedding_model, embedding_transform))


def build_record(
    *,
    method: str,
    policy: str,
    env_id: str,
    split: str,
    seed: int,
    protocol: Mapping[str, Any],
    env_kwargs: Mapping[str, Any],
    embedding_model: str | None,
    embedding_transform: str,
    env_settings: Mapping[str, Any] | None,
    tasks: Sequence[str],
    task_ids: Sequence[int],
    outcome: Mapping[str, Any],
    policy_options: Mapping[str, str] | None = None,
) -> EvaluationResult:
    """The validated record of one evaluation from what it ran (``outcome``: per task and episode
    ``successes``, ``returns``, ``lengths``, ``variations``; per task ``clipped``; ``env_steps``,
    ``wall_s``, the number of ``workers`` that ran it) and how (the protocol section, the env keywords,
    the embedding model, and the env's own ``settings``: rewards, normalisation, context; what decides
    whether two numbers are comparable)."""
    per_task = []
    for i, (task, task_id) in enumerate(zip(tasks, task_ids)):
        successes, returns = np.asarray(outcome["successes"][i]), np.asarray(outcome["returns"][i])
        per_task.append(
            {
                "task": task,
                "task_id": int(task_id),
                "episodes": int(successes.size),
                "success_rate": float(np.mean(successes)),
                "mean_return": float(np.mean(returns)),
                "std_return": float(np.std(returns)),
                "mean_length": float(np.mean(outcome["lengths"][i])),
                "variations": np.asarray(outcome["variations"][i]).tolist(),
                "successes": successes.astype(int).tolist(),
                "returns": [round(float(r), 6) for r in returns],
                "clipped_actions": int(outcome["clipped"][i]),
            }
        )
    package_versions, embedding = versions(embedding_model, embedding_transform)
    wall = float(outcome["wall_s"])
    record = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "method": method,
        "policy": policy,
        "policy_options": dict(policy_options or {}),
        "env_id": env_id,
        "split": split,
        "seed": int(seed),
        "protocol": dict(protocol),
        "env_kwargs": _jsonable(dict(env_kwargs)),
        "env_settings": _jsonable(dict(env_settings or {})),
        "versions": package_versions,
        "embedding_model": embedding,
        "tasks": per_task,
        "overall": {
            "success_rate": float(np.mean([t["success_rate"] for t in per_task])),
            "mean_return": float(np.mean([t["mean_return"] for t in per_task])),
            "n_tasks": len(per_task),
            "n_episodes": int(sum(t["episodes"] for t in per_task)),
            "clipped_actions": int(sum(t["clipped_actions"] for t in per_task)),
        },
        "time_series": None,
        "run": {
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "wall_s": round(wall, 3),
            "env_steps": int(outcome["env_steps"]),
            "env_steps_per_s": round(int(outcome["env_steps"]) / max(wall, 1e-9), 1),
            "workers": int(outcome.get("workers", 1)),
            "platform": platform.platform(),
        },
    }
    record = _jsonable(record)
    validate_record(record)
    return EvaluationResult(record)
