"""Suites and splits (bcmdp/suites.py): counts, order, stable ids, Meta-World's lists, the zero-shot rule."""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import pytest

from bcmdp.suites import (
    MT50_ZS_TEST,
    SUITES,
    Suite,
    get_suite,
    mt1_suite,
)
from bcmdp.tasks import METAWORLD_TASKS, TOY_TASKS, get_task

ZERO_SHOT = ("MT10-ZS", "MT50-ZS", "ML45-ZS", "Toy-ZS")
PLAIN = ("MT10", "MT50", "Toy")
DOCS = Path(__file__).resolve().parents[1] / "docs" / "splits.md"


def _short(names):
    return [n.removesuffix("-v3") for n in names]


def test_suite_keys():
    assert list(SUITES) == ["MT10", "MT50", "MT10-ZS", "MT50-ZS", "ML45-ZS", "Toy", "Toy-ZS"]
    for name, suite in SUITES.items():
        assert suite.name == name


@pytest.mark.parametrize(
    ("name", "n", "train", "test"),
    [
        ("MT10", 10, None, None),
        ("MT50", 50, None, None),
        ("MT10-ZS", 10, 8, 2),
        ("ML45-ZS", 50, 45, 5),
        ("Toy", 12, None, None),
        ("Toy-ZS", 12, 9, 3),
    ],
)
def test_counts(name, n, train, test):
    suite = SUITES[name]
    assert suite.n_tasks == n == len(suite.tasks) == len(suite.split("all"))
    if train is None:
        assert set(suite.splits) == {"all"} and suite.default_split == "all"
        assert not suite.is_zero_shot
    else:
        assert len(suite.split("train")) == train and len(suite.split("test")) == test
        assert suite.default_split == "train" and suite.is_zero_shot


def test_mt50_zs_size():
    suite = SUITES["MT50-ZS"]
    assert 8 <= len(suite.split("test")) <= 12
    assert len(suite.split("train")) + len(suite.split("test")) == 50


@pytest.mark.parametrize("name", list(SUITES))
def test_splits_partition_and_keep_suite_order(name):
    suite = SUITES[name]
    assert suite.split("all") == suite.tasks
    assert len(set(suite.tasks)) == len(suite.tasks)
    for split, members in suite.splits.items():
        assert isinstance(members, tuple)
        positions = [suite.tasks.index(t) for t in members]
        assert positions == sorted(positions), f"{name}/{split} is not in suite order"
    if name in ZERO_SHOT:
        train, test = set(suite.split("train")), set(suite.split("test"))
        assert not train & test
        assert train | test == set(suite.tasks)
        assert set(suite.splits) == {"all", "train", "test"}


def test_metaworld_orders_match_metaworld():
    import metaworld.env_dict as env_dict
    assert list(SUITES["MT10"].tasks) == _short(env_dict.MT10_V3)
    assert list(SUITES["MT50"].tasks) == _short(env_dict.ALL_V3_ENVIRONMENTS)
    assert list(SUITES["MT50"].tasks) == _short(env_dict.MT50_V3)
    for name in ("MT50-ZS", "ML45-ZS"):
        assert SUITES[name].tasks == SUITES["MT50"].tasks
    assert SUITES["MT10-ZS"].tasks == SUITES["MT10"].tasks
    assert set(SUITES["MT10"].tasks) <= set(SUITES["MT50"].tasks)
    assert list(SUITES["MT50"].tasks) == list(METAWORLD_TASKS)


def test_ml45_matches_metaworld():
    import metaworld.env_dict as env_dict
    suite = SUITES["ML45-ZS"]
    assert set(suite.split("train")) == set(_short(env_dict.ML45_V3["train"]))
    assert set(suite.split("test")) == set(_short(env_dict.ML45_V3["test"]))
    assert suite.split("test") == ("bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert")


def test_mt10_zs_holds_out_the_care_pair():
    suite = SUITES["MT10-ZS"]
    assert suite.split("test") == ("drawer-open", "window-open")
    assert suite.split("train") == tuple(t for t in SUITES["MT10"].tasks if t not in suite.split("test"))


def test_toy_suites():
    assert SUITES["Toy"].tasks == tuple(TOY_TASKS) == SUITES["Toy-ZS"].tasks
    assert SUITES["Toy"].family == SUITES["Toy-ZS"].family == "toy"
    assert SUITES["Toy-ZS"].split("test") == ("reach-yellow", "halfway-blue", "mirror-green")
    for name in ("MT10", "MT50", "MT10-ZS", "MT50-ZS", "ML45-ZS"):
        assert SUITES[name].family == "metaworld"


@pytest.mark.parametrize("name", list(SUITES))
def test_task_ids_are_stable_across_splits(name):
    suite = SUITES[name]
    for split in suite.splits:
        ids = suite.task_ids(split)
        assert [suite.tasks[i] for i in ids] == list(suite.split(split))
        for task in suite.split(split):
            assert suite.task_id(task) == suite.tasks.index(task)
            if suite.family == "metaworld":
                assert suite.task_id(f"{task}-v3") == suite.task_id(task)


def test_task_ids_agree_between_plain_and_zero_shot_suites():
    pairs = [("MT10", "MT10-ZS"), ("MT50", "MT50-ZS"), ("MT50", "ML45-ZS"), ("Toy", "Toy-ZS")]
    for plain, zero_shot in pairs:
        for task in SUITES[zero_shot].tasks:
            assert SUITES[zero_shot].task_id(task) == SUITES[plain].task_id(task)
    # A held-out task keeps its full-list id: drawer-open is 4 in MT10 whichever split serves it.
    assert SUITES["MT10-ZS"].task_id("drawer-open") == 4
    assert SUITES["MT10-ZS"].task_ids("test") == (4, 8)


def _signature(task):
    spec = get_task(task)
    return (frozenset(spec.skills), frozenset(spec.objects))


@pytest.mark.parametrize("name", ["MT50-ZS", "Toy-ZS", "MT10-ZS"])
def test_compositional_rule(name):
    """Every skill and object of a test task occurs in some train task, in a combination train never has."""
    suite = SUITES[name]
    train, test = suite.split("train"), suite.split("test")
    train_skills = {s for t in train for s in get_task(t).skills}
    train_objects = {o for t in train for o in get_task(t).objects}
    train_signatures = {_signature(t) for t in train}
    for task in test:
        spec = get_task(task)
        assert set(spec.skills) <= train_skills, (task, set(spec.skills) - train_skills)
        assert set(spec.objects) <= train_objects, (task, set(spec.objects) - train_objects)
        assert _signature(task) not in train_signatures, f"{task} has the same skills+objects as a train task"


def test_toy_zs_holds_out_one_colour_per_skill():
    test = SUITES["Toy-ZS"].split("test")
    skills = [t.split("-")[0] for t in test]
    colours = [t.split("-")[1] for t in test]
    assert sorted(skills) == sorted(set(skills)) == ["halfway", "mirror", "reach"]
    assert len(set(colours)) == 3


def test_splits_doc_lists_mt50_zs_test_tasks():
    text = DOCS.read_text()
    assert "MT50-ZS" in text
    listed = re.findall(r"^\|\s*`([a-z-]+)`\s*\|", text, flags=re.M)
    assert [t for t in listed if t in MT50_ZS_TEST] == list(MT50_ZS_TEST)
    for task in MT50_ZS_TEST:
        assert f"`{task}`" in text


@pytest.mark.parametrize(("bad", "closest"), [("tset", "test"), ("trian", "train"), ("al", "all")])
def test_unknown_split_names_closest(bad, closest):
    with pytest.raises(ValueError, match=re.escape(f"did you mean {closest!r}")):
        SUITES["MT10-ZS"].split(bad)


@pytest.mark.parametrize(("bad", "closest"), [("MT10-Z", "MT10-ZS"), ("mt50", "MT50"), ("Toy-Z", "Toy-ZS")])
def test_unknown_suite_names_closest(bad, closest):
    with pytest.raises(ValueError, match=re.escape(f"did you mean {closest!r}")):
        get_suite(bad)


def test_task_not_in_suite_is_a_clear_error():
    with pytest.raises(ValueError, match=r"'hammer' is not in suite 'MT10'"):
        SUITES["MT10"].task_id("hammer")
    with pytest.raises(ValueError, match=r"did you mean 'drawer-open'"):
        SUITES["MT10"].task_id("drawer-opne")
    with pytest.raises(ValueError, match=r"not in suite 'Toy'"):
        SUITES["Toy"].task_id("reach")


def test_mt1_requires_a_task():
    with pytest.raises(ValueError, match="task="):
        get_suite("MT1")
    suite = get_suite("MT1", task="drawer-open-v3")
    assert suite == mt1_suite("drawer-open")
    assert suite.name == "MT1" and suite.tasks == ("drawer-open",) and suite.family == "metaworld"
    assert dict(suite.splits) == {"all": ("drawer-open",)} and suite.default_split == "all"
    assert suite.task_id("drawer-open") == 0 and suite.n_tasks == 1
    assert mt1_suite("mirror-blue").family == "toy"
    with pytest.raises(ValueError, match="did you mean 'drawer-open'"):
        get_suite("MT1", task="drawer-opn")


def test_get_suite_returns_the_fixed_suites():
    for name, suite in SUITES.items():
        assert get_suite(name) is suite
    assert get_suite("MT10", task="reach") is SUITES["MT10"]
    with pytest.raises(ValueError, match="not in suite"):
        get_suite("MT10", task="hammer")


def test_suite_validation():
    with pytest.raises(ValueError, match="outside"):
        Suite("X", "metaworld", ("reach", "push"), {"all": ("reach", "push"), "test": ("hammer",)}, "all")
    with pytest.raises(ValueError, match="twice"):
        Suite("X", "metaworld", ("reach", "reach"), {"all": ("reach", "reach")}, "all")
    with pytest.raises(ValueError, match="family"):
        Suite("X", "toy", ("reach",), {"all": ("reach",)}, "all")
    with pytest.raises(ValueError, match="did you mean 'train'"):
        Suite("X", "metaworld", ("reach",), {"all": ("reach",), "train": ("reach",)}, "trainn")
    # Splits are re-ordered into suite order and stored read-only.
    suite = Suite(
        "X", "metaworld", ("reach", "push"), {"all": ("reach", "push"), "t": ("push", "reach")}, "all"
    )
    assert suite.split("t") == ("reach", "push")
    with pytest.raises(TypeError):
        suite.splits["t"] = ()


@pytest.mark.parametrize("name", list(SUITES))
def test_suites_pickle(name):
    suite = SUITES[name]
    clone = pickle.loads(pickle.dumps(suite))
    assert clone == suite
    assert dict(clone.splits) == dict(suite.splits)
    assert clone.split(clone.default_split) == suite.split(suite.default_split)
    mt1 = get_suite("MT1", task="reach")
    assert pickle.loads(pickle.dumps(mt1)) == mt1
