"""How the trainer meets bcmdp: which suite an env id serves, the episode length, and the per-task
vector env it trains on (all through bcmdp's public API)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

import bcmdp
from bcmdp.experiments import ENV_KEYWORDS
from bcmdp.suites import Suite

PAPER_EPISODE_STEPS = 150
"""Episode length of the CARE paper's Meta-World runs (Meta-World itself uses 500)."""


def train_suite(env_id: str, task: str | None) -> Suite:
    """The suite behind ``env_id``; ``task`` is required by ``bcmdp/MT1-v0`` and refused elsewhere (a
    suite's tasks are its splits')."""
    suite = bcmdp.suite_of(env_id, task=task)
    if task is not None and suite.name != "MT1":
        raise ValueError(
            f"--task applies to bcmdp/MT1-v0 only ({bcmdp.resolve_id(env_id)} trains on its split's tasks); "
            f"for one task alone use --env-id bcmdp/MT1-v0 --task {task}"
        )
    return suite


def episode_steps(
    suite: Suite, env_id: str, max_episode_steps: int | None, metaworld_default: int = PAPER_EPISODE_STEPS
) -> int:
    """The training episode length: ``max_episode_steps`` when given, else ``metaworld_default`` (the
    paper's 150) on Meta-World ids and the registered length (50) on toy ids."""
    if max_episode_steps is not None:
        return int(max_episode_steps)
    if suite.family == "toy":
        return int(gym.spec(bcmdp.resolve_id(env_id)).max_episode_steps)
    return int(metaworld_default)


def env_kwargs(suite: Suite) -> dict[str, Any]:
    """Keywords the training env and the evaluations share besides split, length and goals: the one task
    of ``bcmdp/MT1-v0``, nothing elsewhere."""
    return {"task": suite.tasks[0]} if suite.name == "MT1" else {}


def evaluation_settings(train: Mapping[str, Any]) -> dict[str, Any]:
    """The ``bcmdp.evaluation.evaluate`` settings of a run's periodic evaluations, from its TrainConfig
    (as a dict): the protocol preset, episodes, the training episode length, the training goal mode, the
    run's seed (with ``goals="fixed"`` the seed picks the goals, so these are its training goals) and
    the env keywords. One home for what the trainer runs and what ``bcmdp evaluate --policy RUN_DIR``
    uses by default."""
    suite = train_suite(train["env_id"], train.get("task"))
    return {
        "protocol": train["eval_protocol"],
        "episodes_per_task": int(train["eval_episodes"]),
        "max_episode_steps": episode_steps(suite, train["env_id"], train.get("max_episode_steps")),
        "goals": train["goals"],
        "seed": int(train["seed"]),
        "env_kwargs": {**env_kwargs(suite), **experiment_env_kwargs(train)},
    }


def experiment_env_kwargs(train: Mapping[str, Any]) -> dict[str, Any]:
    """The experiment's env keywords (rewards, normalisation, context) a run was trained with, from its
    resolved TrainConfig (as a dict); runs from before experiments existed have none."""
    return {k: train[k] for k in ENV_KEYWORDS if train.get(k) is not None}


def make_train_envs(
    env_id: str,
    suite: Suite,
    split: str,
    horizon: int,
    goals: str,
    vector_strategy: str,
    experiment_kwargs: dict[str, Any],
) -> gym.vector.VectorEnv:
    """One sub-env per task of ``split``, episodes of ``horizon`` steps, no autoreset (the trainer resets
    every sub-env at once at the episode boundary), with the experiment's env keywords (rewards,
    normalisation, context). On both env families the result has ``tasks``,
    ``task_ids`` and ``get_rng_state`` / ``set_rng_state``; ``reset(seed=s)`` fixes goals (``goals="fixed"``)
    to those the ``care`` evaluation protocol runs with seed ``s``."""
    return gym.make_vec(
        bcmdp.resolve_id(env_id),
        split=split,
        max_episode_steps=horizon,
        goals=goals,
        vector_strategy=vector_strategy,
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
        **env_kwargs(suite),
        **experiment_kwargs,
    )
