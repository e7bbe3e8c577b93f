"""Pieces every environment family shares: which tasks an env serves, task sampling, sub-env layout."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bcmdp._errors import unknown
from bcmdp.suites import Suite, get_suite
from bcmdp.tasks import get_task

TASK_SAMPLING = ("round-robin", "uniform")

N_VARIATIONS = 50
"""Numbered goal variations per task (Meta-World's 50; the toy has as many fixed layouts)."""


def resolve_suite(suite: str, task: str | None) -> Suite:
    """The suite object for an id's ``suite`` kwarg (MT1 needs ``task=``)."""
    return get_suite(suite, task=task) if suite == "MT1" else get_suite(suite)


def env_tasks(suite: Suite, split: str | None, task: str | None) -> tuple[str, ...]:
    """The tasks an environment serves: the split's tasks, or the single ``task=`` (any task of the suite)."""
    if task is not None:
        return (task_in_suite(suite, task),)
    return suite.split(suite.default_split if split is None else split)


def task_in_suite(suite: Suite, task: str) -> str:
    """Short name of ``task``, checked to belong to ``suite``."""
    name = get_task(task).name
    if name not in suite.tasks:
        raise unknown(f"task for suite {suite.name}", task, suite.tasks)
    return name


class TaskSampler:
    """Chooses the task of each episode: ``round-robin`` (from a seeded random start) or ``uniform``."""

    def __init__(self, tasks: tuple[str, ...], mode: str = "round-robin") -> None:
        if mode not in TASK_SAMPLING:
            raise unknown("task_sampling", mode, TASK_SAMPLING)
        self.tasks = tasks
        self.mode = mode
        self._next: int | None = None

    def reseed(self) -> None:
        """Forget the round-robin position; the next draw picks a new random start."""
        self._next = None

    def sample(self, rng: np.random.Generator) -> str:
        if self.mode == "uniform":
            return self.tasks[int(rng.integers(len(self.tasks)))]
        if self._next is None:
            self._next = int(rng.integers(len(self.tasks)))
        task = self.tasks[self._next]
        self._next = (self._next + 1) % len(self.tasks)
        return task


def sub_env_tasks(tasks: tuple[str, ...], num_envs: int) -> list[str]:
    """The task of each sub-env of a per-task vector env.

    ``num_envs=1`` (Gymnasium's default) means one sub-env per task; a multiple of the task count means
    that many copies of each task, grouped by task; anything else is an error.
    """
    n = len(tasks)
    if num_envs == 1 or num_envs == n:
        return list(tasks)
    if num_envs <= 0 or num_envs % n:
        raise ValueError(
            f"num_envs={num_envs} does not fit the {n} tasks of this split: leave num_envs at 1 for one "
            f"sub-env per task, or pass a multiple of {n} for copies of each task "
            f"(or use vectorization_mode='sync'/'async' for copies of the task-sampling env)"
        )
    copies = num_envs // n
    return [t for t in tasks for _ in range(copies)]


def check_options(options: Mapping[str, Any] | None, valid: Sequence[str]) -> dict[str, Any]:
    """A copy of ``reset(options=...)``; an unknown key names the closest valid one."""
    options = dict(options or {})
    for key in options:
        if key not in valid:
            raise unknown("reset option", key, valid)
    return options


def requested_variation(options: Mapping[str, Any], task: str) -> int | None:
    """The goal variation ``options["variation"]`` asks for ``task``: an int, the ``task`` entry of a
    ``{task: int}`` mapping (one vector reset serving every sub-env), or None."""
    variation = options.get("variation")
    if isinstance(variation, Mapping):
        variation = {get_task(str(k)).name: v for k, v in variation.items()}.get(task)
    if variation is None:
        return None
    if (
        isinstance(variation, bool)
        or not isinstance(variation, int | np.integer)
        or not 0 <= variation < N_VARIATIONS
    ):
        raise ValueError(f"options['variation'] must be an int in [0, {N_VARIATIONS}), got {variation!r}")
    return int(variation)
