"""Every bcmdp environment id, registered with string entry points (nothing here imports a simulator)."""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from bcmdp._errors import unknown
from bcmdp.suites import Suite, get_suite

METAWORLD_IDS = {
    "bcmdp/MT10-v0": "MT10",
    "bcmdp/MT50-v0": "MT50",
    "bcmdp/MT10-ZS-v0": "MT10-ZS",
    "bcmdp/MT50-ZS-v0": "MT50-ZS",
    "bcmdp/ML45-ZS-v0": "ML45-ZS",
    "bcmdp/MT1-v0": "MT1",
}
TOY_IDS = {"bcmdp/Toy-v0": "Toy", "bcmdp/Toy-ZS-v0": "Toy-ZS"}

METAWORLD_EPISODE_STEPS = 500
TOY_EPISODE_STEPS = 50


def all_ids() -> dict[str, str]:
    """Every registered id and the suite it builds."""
    return {**METAWORLD_IDS, **TOY_IDS}


def resolve_id(env_id: str) -> str:
    """The full bcmdp id (``"Toy-v0"`` stands for ``"bcmdp/Toy-v0"``); an unknown id names the closest."""
    ids = all_ids()
    if env_id in ids:
        return env_id
    if f"bcmdp/{env_id}" in ids:
        return f"bcmdp/{env_id}"
    raise unknown("environment id", env_id, ids)


def suite_of(env_id: str, task: str | None = None) -> Suite:
    """The :class:`~bcmdp.suites.Suite` an id serves: its tasks (``suite.tasks``, in task-id order) and
    splits (``suite.split(name)``). ``bcmdp/MT1-v0`` serves the one task ``task=`` names (required);
    for other ids a given ``task`` is checked to belong to the suite.

    >>> suite_of("bcmdp/MT10-ZS-v0").split("test")
    ('drawer-open', 'window-open')
    """
    return get_suite(all_ids()[resolve_id(env_id)], task=task)


def register_all() -> None:
    for env_id, suite in METAWORLD_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="bcmdp.envs.metaworld:MetaWorldBCMDP",
                vector_entry_point="bcmdp.envs.metaworld:make_vector_env",
                kwargs={"suite": suite},
                max_episode_steps=METAWORLD_EPISODE_STEPS,
            )
    for env_id, suite in TOY_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="bcmdp.envs.toy:ToyBCMDP",
                vector_entry_point="bcmdp.envs.toy:make_vector_env",
                kwargs={"suite": suite},
                max_episode_steps=TOY_EPISODE_STEPS,
            )
