"""Suites and their splits, as literal ordered tuples, with stable task ids.

A suite's task id is the task's index in the suite's FULL ordered task list (:attr:`Suite.tasks`); it never
depends on the split, so a held-out task has an id that training never saw. Splits are subsets of
:attr:`Suite.tasks` listed in suite order. ``docs/splits.md`` gives the rationale for each split, and
``tests/test_suites.py`` checks the lists against Meta-World and against the compositional rule.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from bcmdp._errors import unknown
from bcmdp.tasks import all_tasks, canonical_name, get_task

__all__ = [
    "ML45_TEST",
    "ML45_TRAIN",
    "MT10_TASKS",
    "MT10_ZS_TEST",
    "MT50_TASKS",
    "MT50_ZS_TEST",
    "SUITES",
    "TOY_TASK_NAMES",
    "TOY_ZS_TEST",
    "Suite",
    "get_suite",
    "mt1_suite",
    "suite_names",
]


class _Splits(Mapping[str, tuple[str, ...]]):
    """A read-only, picklable mapping from split name to its tasks (``MappingProxyType`` cannot pickle)."""

    __slots__ = ("_data",)

    def __init__(self, data: Mapping[str, tuple[str, ...]]) -> None:
        self._data = dict(data)

    def __getitem__(self, key: str) -> tuple[str, ...]:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return repr(self._data)

    def __reduce__(self) -> tuple[type[_Splits], tuple[dict[str, tuple[str, ...]]]]:
        return (_Splits, (self._data,))


@dataclass(frozen=True)
class Suite:
    """A named, ordered set of tasks with named splits."""

    name: str
    """``"MT10"``, ``"MT10-ZS"``, ``"Toy"``, ``"MT1"``, ..."""
    family: str
    """``"metaworld"`` or ``"toy"``."""
    tasks: tuple[str, ...]
    """The suite's FULL ordered task list (short names); a task's id is its index here."""
    splits: Mapping[str, tuple[str, ...]]
    """Named subsets of ``tasks`` in suite order. Always has ``"all"``; zero-shot suites also ``"train"``
    and ``"test"``."""
    default_split: str
    """The split an environment serves when none is asked for: ``"all"``, or ``"train"`` for zero-shot."""

    def __post_init__(self) -> None:
        tasks = tuple(canonical_name(t) for t in self.tasks)
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"suite {self.name!r} lists a task twice")
        specs = all_tasks()
        families = {specs[t].family for t in tasks}
        if families != {self.family}:
            raise ValueError(f"suite {self.name!r} is family {self.family!r} but its tasks are {families}")
        splits = {"all": tasks}
        for split, members in self.splits.items():
            members = tuple(canonical_name(t) for t in members)
            outside = [t for t in members if t not in tasks]
            if outside:
                raise ValueError(f"split {split!r} of suite {self.name!r} has tasks outside it: {outside}")
            if split == "all" and members != tasks:
                raise ValueError(f"split 'all' of suite {self.name!r} must equal its task list")
            # Splits keep suite order, whatever order they were written in.
            splits[split] = tuple(t for t in tasks if t in members)
        if self.default_split not in splits:
            raise unknown("split", self.default_split, splits)
        object.__setattr__(self, "tasks", tasks)
        object.__setattr__(self, "splits", _Splits(splits))

    @property
    def n_tasks(self) -> int:
        """Number of tasks in the suite (the size of the task-id space, whatever the split)."""
        return len(self.tasks)

    @property
    def is_zero_shot(self) -> bool:
        """Whether the suite holds tasks out of training (has ``train`` and ``test`` splits)."""
        return "train" in self.splits and "test" in self.splits

    def split(self, name: str) -> tuple[str, ...]:
        """The tasks of split ``name`` in suite order; unknown split -> ``ValueError`` naming the closest."""
        if name not in self.splits:
            raise unknown("split", name, self.splits)
        return self.splits[name]

    def task_id(self, task: str) -> int:
        """The id of ``task`` (short or ``-v3`` name) in this suite: its index in :attr:`tasks`."""
        try:
            name = canonical_name(task)
        except ValueError:
            raise unknown(f"{self.name} task", task, self.tasks) from None
        if name not in self.tasks:
            raise ValueError(
                f"task {task!r} is not in suite {self.name!r}; its {self.n_tasks} tasks are: "
                + ", ".join(self.tasks)
            )
        return self.tasks.index(name)

    def task_ids(self, split: str) -> tuple[int, ...]:
        """The ids of the tasks of ``split`` (ids are positions in the full task list)."""
        return tuple(self.tasks.index(t) for t in self.split(split))


# --------------------------------------------------------------------------------------------------
# Task lists (literal; tests compare them with metaworld.env_dict)
# --------------------------------------------------------------------------------------------------

MT10_TASKS: tuple[str, ...] = (
    "reach",
    "push",
    "pick-place",
    "door-open",
    "drawer-open",
    "drawer-close",
    "button-press-topdown",
    "peg-insert-side",
    "window-open",
    "window-close",
)
"""Meta-World's MT10_V3, in its order."""

MT50_TASKS: tuple[str, ...] = (
    "assembly",
    "basketball",
    "bin-picking",
    "box-close",
    "button-press-topdown",
    "button-press-topdown-wall",
    "button-press",
    "button-press-wall",
    "coffee-button",
    "coffee-pull",
    "coffee-push",
    "dial-turn",
    "disassemble",
    "door-close",
    "door-lock",
    "door-open",
    "door-unlock",
    "hand-insert",
    "drawer-close",
    "drawer-open",
    "faucet-open",
    "faucet-close",
    "hammer",
    "handle-press-side",
    "handle-press",
    "handle-pull-side",
    "handle-pull",
    "lever-pull",
    "pick-place-wall",
    "pick-out-of-hole",
    "pick-place",
    "plate-slide",
    "plate-slide-side",
    "plate-slide-back",
    "plate-slide-back-side",
    "peg-insert-side",
    "peg-unplug-side",
    "soccer",
    "stick-push",
    "stick-pull",
    "push",
    "push-wall",
    "push-back",
    "reach",
    "reach-wall",
    "shelf-place",
    "sweep-into",
    "sweep",
    "window-open",
    "window-close",
)
"""Meta-World's ALL_V3_ENVIRONMENTS (= MT50_V3), in its order."""

MT10_ZS_TEST: tuple[str, ...] = ("drawer-open", "window-open")
"""The pair CARE (Sodhani et al., 2021) holds out of MT10."""

MT10_ZS_TRAIN: tuple[str, ...] = (
    "reach",
    "push",
    "pick-place",
    "door-open",
    "drawer-close",
    "button-press-topdown",
    "peg-insert-side",
    "window-close",
)

ML45_TEST: tuple[str, ...] = ("bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert")
"""Meta-World's ML45_V3 test tasks, in MT50 order."""

ML45_TRAIN: tuple[str, ...] = tuple(t for t in MT50_TASKS if t not in ML45_TEST)
"""Meta-World's ML45_V3 train tasks (the other 45), in MT50 order."""

MT50_ZS_TEST: tuple[str, ...] = (
    "coffee-push",
    "door-close",
    "hand-insert",
    "drawer-open",
    "faucet-close",
    "pick-place-wall",
    "stick-pull",
    "push-back",
    "reach-wall",
    "sweep-into",
)
"""The compositional hold-out of MT50, in MT50 order. Rule (docs/splits.md): every skill and every object of
a test task occurs in some train task, and no train task has the same (skills, objects) pair, so each test
task is a new combination of known parts."""

MT50_ZS_TRAIN: tuple[str, ...] = tuple(t for t in MT50_TASKS if t not in MT50_ZS_TEST)

TOY_TASK_NAMES: tuple[str, ...] = (
    "reach-red",
    "reach-green",
    "reach-blue",
    "reach-yellow",
    "halfway-red",
    "halfway-green",
    "halfway-blue",
    "halfway-yellow",
    "mirror-red",
    "mirror-green",
    "mirror-blue",
    "mirror-yellow",
)
"""The toy family, skill-major."""

TOY_ZS_TEST: tuple[str, ...] = ("reach-yellow", "halfway-blue", "mirror-green")
"""One held-out colour per skill, a different colour each time (a Latin-square-style hold-out)."""

TOY_ZS_TRAIN: tuple[str, ...] = tuple(t for t in TOY_TASK_NAMES if t not in TOY_ZS_TEST)


def _plain(name: str, family: str, tasks: tuple[str, ...]) -> Suite:
    return Suite(name=name, family=family, tasks=tasks, splits={"all": tasks}, default_split="all")


def _zero_shot(
    name: str, family: str, tasks: tuple[str, ...], train: tuple[str, ...], test: tuple[str, ...]
) -> Suite:
    return Suite(
        name=name,
        family=family,
        tasks=tasks,
        splits={"all": tasks, "train": train, "test": test},
        default_split="train",
    )


SUITES: dict[str, Suite] = {
    "MT10": _plain("MT10", "metaworld", MT10_TASKS),
    "MT50": _plain("MT50", "metaworld", MT50_TASKS),
    "MT10-ZS": _zero_shot("MT10-ZS", "metaworld", MT10_TASKS, MT10_ZS_TRAIN, MT10_ZS_TEST),
    "MT50-ZS": _zero_shot("MT50-ZS", "metaworld", MT50_TASKS, MT50_ZS_TRAIN, MT50_ZS_TEST),
    "ML45-ZS": _zero_shot("ML45-ZS", "metaworld", MT50_TASKS, ML45_TRAIN, ML45_TEST),
    "Toy": _plain("Toy", "toy", TOY_TASK_NAMES),
    "Toy-ZS": _zero_shot("Toy-ZS", "toy", TOY_TASK_NAMES, TOY_ZS_TRAIN, TOY_ZS_TEST),
}
"""Every fixed suite by name. ``MT1`` is built per task by :func:`mt1_suite`."""


def suite_names() -> tuple[str, ...]:
    """Every suite name :func:`get_suite` accepts (``MT1`` needs ``task=``)."""
    return (*SUITES, "MT1")


def mt1_suite(task: str) -> Suite:
    """The one-task suite ``MT1`` for ``task`` (short or ``-v3`` name); its task id is 0."""
    spec = get_task(task)
    return Suite(
        name="MT1",
        family=spec.family,
        tasks=(spec.name,),
        splits={"all": (spec.name,)},
        default_split="all",
    )


def get_suite(name: str, task: str | None = None) -> Suite:
    """The suite called ``name``; ``"MT1"`` needs ``task=`` and returns :func:`mt1_suite(task) <mt1_suite>`.

    For any other suite ``task`` is optional; when given it must belong to the suite (checked, not used).
    Unknown names raise ``ValueError`` naming the closest valid suite.
    """
    if name == "MT1":
        if task is None:
            raise ValueError(
                "suite 'MT1' (bcmdp/MT1-v0) serves a single task: pass task=NAME, e.g. task='reach' "
                "(any task name from bcmdp.tasks.all_tasks(), or `bcmdp list --tasks`)"
            )
        return mt1_suite(task)
    if name not in SUITES:
        raise unknown("suite", name, suite_names())
    suite = SUITES[name]
    if task is not None:
        suite.task_id(task)
    return suite
