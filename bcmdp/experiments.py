"""Named experiments: the env and protocol settings a number is measured under, apart from the agent.

An experiment fixes what decides whether two results are comparable besides the method: the reward
functions and their normalisation, the task text and its language model, the episode length, the
goals, and how evaluations are run. ``bcmdp`` is this project's own choice; ``paper`` is the CARE
paper's experiment as far as Meta-World v3 allows (docs/fidelity.md says what v3 cannot give: the v1
simulators and their 12-d observations).

>>> get_experiment("paper").env_kwargs["descriptions"]
'mtrl'
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from bcmdp._errors import unknown
from bcmdp.embeddings import DEFAULT_MODEL, MTRL_MODEL


@dataclass(frozen=True)
class Experiment:
    """A named set of env and protocol settings."""

    name: str
    summary: str
    """One line: where the settings come from."""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keywords of every env of the experiment, training and evaluation alike (``reward_version``,
    ``normalize_reward``, ``descriptions``, ``embedding_model``, ``embedding_transform``)."""
    max_episode_steps: int = 150
    """Episode length of training and evaluation on Meta-World ids (toy ids keep their own)."""
    goals: str = "fixed"
    """``fixed`` (one goal variation per task per seed) or ``resample``."""
    eval_protocol: str = "care"
    """The ``bcmdp.evaluation`` protocol of the periodic evaluations."""
    eval_every: int = 10_000
    """Env steps per task between evaluations."""
    eval_episodes: int = 5
    """Evaluation episodes per task."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "summary": self.summary,
            "env_kwargs": dict(self.env_kwargs),
            "max_episode_steps": self.max_episode_steps,
            "goals": self.goals,
            "eval_protocol": self.eval_protocol,
            "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes,
        }


EXPERIMENTS: Mapping[str, Experiment] = MappingProxyType(
    {
        "bcmdp": Experiment(
            name="bcmdp",
            summary="bcmdp's defaults: Meta-World v3 with v2 rewards, no reward normalisation, bcmdp's own "
            "task descriptions embedded by all-MiniLM-L6-v2, 150-step episodes, one fixed goal per task "
            "and seed, 5 evaluation episodes every 10,000 steps per task",
            env_kwargs=MappingProxyType(
                {
                    "reward_version": "v2",
                    "normalize_reward": False,
                    "descriptions": "bcmdp",
                    "embedding_model": DEFAULT_MODEL,
                    "embedding_transform": "none",
                }
            ),
        ),
        "paper": Experiment(
            name="paper",
            summary="the CARE paper's experiment as far as Meta-World v3 allows: v1 rewards, rewards scaled "
            "by the released code's running standard deviation, the authors' task text and RoBERTa vectors "
            "(mtrl), 150-step episodes, one fixed goal per task and seed, 1,500 random steps (the agent "
            "presets), 5 evaluation episodes every 10,000 steps per task",
            env_kwargs=MappingProxyType(
                {
                    "reward_version": "v1",
                    "normalize_reward": True,
                    "descriptions": "mtrl",
                    "embedding_model": MTRL_MODEL,
                    "embedding_transform": "none",
                }
            ),
        ),
    }
)
"""Every experiment by name."""

DEFAULT_EXPERIMENT = "bcmdp"


def get_experiment(name: str | Experiment) -> Experiment:
    """An experiment by name; an unknown name names the closest."""
    if isinstance(name, Experiment):
        return name
    if name not in EXPERIMENTS:
        raise unknown("experiment", name, EXPERIMENTS)
    return EXPERIMENTS[name]


ENV_KEYWORDS = (
    "reward_version",
    "normalize_reward",
    "descriptions",
    "embedding_model",
    "embedding_transform",
)
"""The env keywords an experiment sets."""


def env_kwargs_for(experiment: str | Experiment, family: str) -> dict[str, Any]:
    """The experiment's env keywords for an env family. The toy family has no reward versions and no
    mtrl text: there ``reward_version`` is dropped and the context is bcmdp's own, whatever the
    experiment (its normalisation and transform still apply)."""
    kwargs = dict(get_experiment(experiment).env_kwargs)
    if family == "toy":
        kwargs.pop("reward_version", None)
        kwargs.update(descriptions="bcmdp", embedding_model=DEFAULT_MODEL)
    return kwargs
