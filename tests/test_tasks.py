"""Task metadata (bcmdp/tasks.py) checked against Meta-World itself and against its own invariants."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from bcmdp import tasks
from bcmdp.tasks import (
    METAWORLD_OBSERVATION_LAYOUT,
    METAWORLD_TASKS,
    OBJECTS,
    SKILLS,
    TOY_COLOURS,
    TOY_OBJECTS,
    TOY_OBSERVATION_LAYOUT,
    TOY_SKILLS,
    TOY_TASKS,
    UNUSED,
    all_tasks,
    all_texts,
    get_task,
)

SLOT_KEYS = ("object_1", "object_2", "goal")


def test_metaworld_names_and_order_match_all_v3_environments():
    import metaworld.env_dict as env_dict
    expected = list(env_dict.ALL_V3_ENVIRONMENTS)
    assert len(METAWORLD_TASKS) == 50
    assert [spec.env_name for spec in METAWORLD_TASKS.values()] == expected
    assert [f"{name}-v3" for name in METAWORLD_TASKS] == expected
    for name, spec in METAWORLD_TASKS.items():
        assert spec.name == name
        assert spec.family == "metaworld"


def test_tasks_module_does_not_import_metaworld():
    tree = ast.parse(Path(tasks.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module or "")
    assert not {m for m in imported if m.split(".")[0] in {"metaworld", "mujoco", "torch"}}


@pytest.mark.parametrize("spec", list(all_tasks().values()), ids=lambda s: s.name)
def test_texts_are_well_formed(spec):
    assert len(spec.paraphrases) >= 2
    for text in spec.texts:
        assert isinstance(text, str)
        assert text.strip() == text and text, f"{spec.name}: empty or padded text {text!r}"
        assert text[0].isupper() and text.endswith("."), f"{spec.name}: not a sentence: {text!r}"
    assert len(set(spec.texts)) == len(spec.texts), f"{spec.name}: a paraphrase repeats the description"
    assert spec.success


def test_all_texts_unique_across_tasks():
    every = [text for spec in all_tasks().values() for text in spec.texts]
    duplicates = {t for t in every if every.count(t) > 1}
    assert not duplicates
    # Case and punctuation must not be the only difference either.
    normalised = [re.sub(r"[^a-z ]", "", t.lower()) for t in every]
    assert len(set(normalised)) == len(normalised)


def test_near_twins_have_distinct_primary_descriptions():
    descriptions = [spec.description for spec in all_tasks().values()]
    assert len(set(descriptions)) == len(descriptions)
    pairs = [
        ("window-open", "window-close"),
        ("drawer-open", "drawer-close"),
        ("door-open", "door-close"),
        ("door-lock", "door-unlock"),
        ("faucet-open", "faucet-close"),
        ("plate-slide", "plate-slide-back"),
        ("plate-slide-side", "plate-slide-back-side"),
        ("sweep", "sweep-into"),
        ("push", "push-back"),
        ("button-press", "button-press-topdown"),
        ("handle-press", "handle-pull"),
    ]
    for a, b in pairs:
        assert get_task(a).description != get_task(b).description


@pytest.mark.parametrize("spec", list(METAWORLD_TASKS.values()), ids=lambda s: s.name)
def test_metaworld_vocabularies_and_slots(spec):
    assert spec.skills, f"{spec.name} has no skill"
    assert set(spec.skills) <= set(SKILLS), set(spec.skills) - set(SKILLS)
    assert set(spec.objects) <= set(OBJECTS), set(spec.objects) - set(OBJECTS)
    assert len(set(spec.skills)) == len(spec.skills) and len(set(spec.objects)) == len(spec.objects)
    assert set(SLOT_KEYS) <= set(spec.slots)
    assert all(spec.slots[k].strip() for k in SLOT_KEYS)
    assert spec.slots["object_1"] != UNUSED and spec.slots["goal"] != UNUSED


def test_vocabularies_are_used_and_unique():
    for vocab in (SKILLS, OBJECTS):
        assert len(set(vocab)) == len(vocab)
    used_skills = {s for spec in METAWORLD_TASKS.values() for s in spec.skills}
    used_objects = {o for spec in METAWORLD_TASKS.values() for o in spec.objects}
    assert used_skills == set(SKILLS)
    assert used_objects == set(OBJECTS)


@pytest.fixture(scope="module")
def simulated():
    """Build every Meta-World v3 env once (~10 s) and record what its observation slots hold."""
    import metaworld.env_dict as env_dict
    records = {}
    for env_name, cls in env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE.items():
        env = cls(seed=0)
        obs, _ = env.reset(seed=0)
        name = env_name.removesuffix("-v3-goal-observable")
        records[name] = {
            "n_pos": len(env._get_pos_objects()),
            "quat": np.asarray(env._get_quat_objects()),
            "obs": obs,
            "obj_init_pos": np.array(env.obj_init_pos, dtype=float),
        }
        env.close()
    return records


def test_slots_match_simulator(simulated):
    assert set(simulated) == set(METAWORLD_TASKS)
    for name, rec in simulated.items():
        spec = METAWORLD_TASKS[name]
        obs = rec["obs"]
        two_objects = rec["n_pos"] == 6
        assert rec["n_pos"] in (3, 6)
        # object_2 is "unused (zeros)" exactly when _get_pos_objects returns one position.
        assert (spec.slots["object_2"] == UNUSED) == (not two_objects), name
        if not two_objects:
            assert np.all(obs[11:18] == 0), name
        # The slot text says the quaternion is always zeros exactly when the simulator leaves it at zero.
        for slot, quat in (("object_1", rec["quat"][:4]), ("object_2", rec["quat"][4:8])):
            says_zero = "quaternion slots are always zeros" in spec.slots[slot]
            if quat.size:
                assert says_zero == bool(np.all(quat == 0)), (name, slot, quat)
        # The goal is observed at 36:39.
        assert np.any(obs[36:39] != 0), name


def _texts(name: str) -> str:
    return " ".join(get_task(name).texts).lower()


def test_direction_words_match_simulator(simulated):
    """Where a text says toward / away from the robot (the robot sits at y ~ 0), the goal lies that way."""
    checked = 0
    for name, rec in simulated.items():
        obs, text = rec["obs"], _texts(name)
        obj_y, goal_y = obs[5], obs[37]
        if "toward the robot" in text:
            assert goal_y < obj_y, name
            checked += 1
        if "away from the robot" in text:
            assert goal_y > obj_y, name
            checked += 1
    assert checked >= 8


def test_up_and_down_words_match_simulator(simulated):
    expectations = {
        "handle-press": "down",
        "handle-press-side": "down",
        "door-lock": "down",
        "handle-pull": "up",
        "handle-pull-side": "up",
        "lever-pull": "up",
        "door-unlock": "up",
        "disassemble": "up",
    }
    for name, word in expectations.items():
        obs = simulated[name]["obs"]
        assert re.search(rf"\b{word}\b", get_task(name).description.lower()), name
        if word == "down":
            assert obs[38] < obs[6], name
        else:
            assert obs[38] > obs[6], name


def test_faucet_rotation_direction_matches_simulator(simulated):
    for name in ("faucet-open", "faucet-close"):
        rec = simulated[name]
        base = rec["obj_init_pos"][:2]
        start = rec["obs"][4:6] - base
        goal = rec["obs"][36:38] - base
        turn = start[0] * goal[1] - start[1] * goal[0]  # z of the cross product, seen from above
        description = get_task(name).description
        if turn > 0:
            assert "counter-clockwise" in description, name
        else:
            assert "clockwise" in description and "counter" not in description, name
    assert "counter-clockwise" in get_task("faucet-open").description


def test_observation_layout_covers_39_dims():
    layout = METAWORLD_OBSERVATION_LAYOUT
    assert [row[0] for row in layout] == [
        "hand_pos",
        "gripper_opening",
        "object_1",
        "object_2",
        "previous_frame",
        "goal_pos",
    ]
    assert [(row[1], row[2]) for row in layout] == [(0, 3), (3, 4), (4, 11), (11, 18), (18, 36), (36, 39)]
    assert all(row[3] for row in layout)
    toy = TOY_OBSERVATION_LAYOUT
    assert toy[0][1] == 0 and toy[-1][2] == 12
    assert all(a[2] == b[1] for a, b in zip(toy, toy[1:], strict=False))


def test_get_task_by_both_names():
    for name, spec in METAWORLD_TASKS.items():
        assert get_task(name) is spec
        assert get_task(f"{name}-v3") is spec
    for name, spec in TOY_TASKS.items():
        assert get_task(name) is spec
    assert get_task("drawer-open-v3").name == "drawer-open"


@pytest.mark.parametrize(
    ("bad", "closest"),
    [("drawer-opne", "drawer-open"), ("windw-close", "window-close"), ("mirror-gren", "mirror-green")],
)
def test_unknown_task_names_the_closest(bad, closest):
    with pytest.raises(ValueError, match=re.escape(repr(closest))) as info:
        get_task(bad)
    assert "unknown task" in str(info.value)


def test_unknown_non_string_task():
    with pytest.raises(ValueError, match="unknown task"):
        get_task(3)


def test_all_tasks_order_and_all_texts():
    everything = all_tasks()
    assert list(everything) == list(METAWORLD_TASKS) + list(TOY_TASKS)
    texts = all_texts()
    assert texts == all_texts()  # stable
    assert len(set(texts)) == len(texts)
    expected = [t for spec in everything.values() for t in spec.texts]
    assert set(texts) == set(expected)
    assert list(texts) == list(dict.fromkeys(expected))
    assert texts[0] == METAWORLD_TASKS["assembly"].description


def test_toy_tasks_names_order_and_structure():
    expected = [
        f"{s}-{c}" for s in ("reach", "halfway", "mirror") for c in ("red", "green", "blue", "yellow")
    ]
    assert TOY_SKILLS == ("reach", "halfway", "mirror")
    assert TOY_COLOURS == ("red", "green", "blue", "yellow")
    assert list(TOY_TASKS) == expected
    for name, spec in TOY_TASKS.items():
        skill, colour = name.split("-")
        assert spec.env_name == name and spec.family == "toy"
        assert spec.skills == (skill,)
        assert spec.objects == (f"{colour} marker",) and spec.objects[0] in TOY_OBJECTS
        assert set(SLOT_KEYS) <= set(spec.slots)
        start = 2 + 2 * TOY_COLOURS.index(colour)
        assert f"obs[{start}:{start + 2}]" in spec.slots["object_1"]
        assert TOY_OBSERVATION_LAYOUT[1 + TOY_COLOURS.index(colour)][0] == colour


def test_toy_texts_are_compositional():
    """Within a skill, texts differ only in the colour word; across skills, the templates differ."""
    templates = {}
    for name, spec in TOY_TASKS.items():
        skill, colour = name.split("-")
        for text in spec.texts:
            assert re.search(rf"\b{colour}\b", text), text
            assert not any(re.search(rf"\b{c}\b", text) for c in TOY_COLOURS if c != colour), text
        templates.setdefault(skill, set()).add(tuple(t.replace(colour, "{c}") for t in spec.texts))
    assert all(len(forms) == 1 for forms in templates.values()), templates
    flattened = [t for forms in templates.values() for form in forms for t in form]
    assert len(set(flattened)) == len(flattened)
