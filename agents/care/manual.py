"""Hand-made maps of tasks to CARE's encoders (the CARE paper's "Manually mapping tasks to encoders"
ablation, appendix section "Ablations" and its table of the MT10 mapping): each encoder stands for a
skill or an object read off the task descriptions, and a task attends uniformly over the encoders of
the skills and objects it mentions, with zero weight on every other encoder.

``MAPPINGS[name]`` is ``(suite, encoders)``: ``encoders`` is the paper's table as written, one row per
encoder (what it stands for, the tasks mapped to it). Task ids are positions in the bcmdp suite's task
order (``bcmdp.get_suite(suite).tasks``; the zero-shot suite of the same family shares its ids).
"""

from __future__ import annotations

import numpy as np

import bcmdp

MT10_ENCODERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("skill: close", ("drawer-close", "window-close")),
    ("skill: open", ("door-open", "drawer-open", "window-open")),
    ("skill: push", ("push", "door-open", "drawer-open", "window-open")),
    ("skill: any remaining skills", ("reach", "pick-place", "button-press-topdown", "peg-insert-side")),
    ("object: drawer", ("drawer-open", "drawer-close")),
    ("object: goal", ("reach", "push", "pick-place", "peg-insert-side")),
    ("object: puck", ("push", "pick-place")),
    ("object: window", ("window-open", "window-close")),
    ("object: any remaining objects", ("door-open", "button-press-topdown", "peg-insert-side")),
)
"""The CARE paper's table "Mapping between the encoders and skills/objects and tasks for MT10
environments", row by row (9 encoders; the released code's ``task_to_encoder_cluster`` for MT10 has the
same 9 clusters)."""

TOY_ENCODERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("skill: reach", ("reach-red", "reach-green", "reach-blue", "reach-yellow")),
    ("skill: halfway", ("halfway-red", "halfway-green", "halfway-blue", "halfway-yellow")),
    ("skill: mirror", ("mirror-red", "mirror-green", "mirror-blue", "mirror-yellow")),
    ("object: red marker", ("reach-red", "halfway-red", "mirror-red")),
    ("object: green marker", ("reach-green", "halfway-green", "mirror-green")),
    ("object: blue marker", ("reach-blue", "halfway-blue", "mirror-blue")),
    ("object: yellow marker", ("reach-yellow", "halfway-yellow", "mirror-yellow")),
)
"""bcmdp's map for the toy family by the paper's recipe (not from the paper): one encoder per skill and
one per marker colour."""

MAPPINGS = {"mt10": ("MT10", MT10_ENCODERS), "toy": ("Toy", TOY_ENCODERS)}


def mapping_weights(name: str) -> np.ndarray:
    """``(n_tasks, n_encoders)`` attention weights of mapping ``name``: uniform over each task's listed
    encoders, zero elsewhere; rows in the suite's task-id order."""
    if name not in MAPPINGS:
        raise KeyError(f"no manual mapping {name!r}; known: {', '.join(MAPPINGS)}")
    suite, encoders = MAPPINGS[name]
    tasks = bcmdp.get_suite(suite).tasks
    unknown = {t for _, members in encoders for t in members} - set(tasks)
    if unknown:
        raise ValueError(f"mapping {name!r} names tasks that {suite} does not have: {sorted(unknown)}")
    listed = np.array([[task in members for _, members in encoders] for task in tasks], dtype=np.float32)
    return listed / listed.sum(1, keepdims=True)
