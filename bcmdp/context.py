"""The context half of a bcmdp observation: which keys it holds, their spaces and their values per task.

Every environment family (Meta-World, toy) builds one :class:`TaskContexts` for its suite and merges
``contexts.observation(task_id)`` into the state observation, so the contract is written once.
"""

from __future__ import annotations

import string
from collections.abc import Iterable, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bcmdp._errors import unknown
from bcmdp.suites import Suite
from bcmdp.tasks import get_task

CONTEXT_KEYS = ("task_id", "embedding", "one_hot", "text")
"""Every context key an observation may hold."""

DEFAULT_CONTEXT = ("task_id", "embedding")
"""The default: numeric only, so Stable-Baselines3's ``MultiInputPolicy`` works as is."""

TEXT_CHARSET = frozenset(string.ascii_letters + string.digits + " .,;:'()-/")
"""Characters allowed in a description when the ``text`` key is requested (and in overrides)."""

TEXT_MAX_LENGTH = 256


def parse_context(context: str | Iterable[str] | None) -> tuple[str, ...]:
    """Normalise the ``context=`` keyword: a key, an iterable of keys, or None for the default."""
    if context is None:
        return DEFAULT_CONTEXT
    keys = (context,) if isinstance(context, str) else tuple(context)
    for key in keys:
        if key not in CONTEXT_KEYS:
            raise unknown("context key", key, CONTEXT_KEYS)
    if len(set(keys)) != len(keys):
        raise ValueError(f"context keys must not repeat, got {keys}")
    return keys


def check_descriptions(descriptions: Mapping[str, str] | None, tasks: Sequence[str]) -> dict[str, str]:
    """Validate a ``descriptions=`` override against the suite's tasks; returns it keyed by short name."""
    if not descriptions:
        return {}
    if not isinstance(descriptions, Mapping):
        raise TypeError(f"descriptions must map task names to strings, got {type(descriptions).__name__}")
    short = {get_task(t).name: t for t in tasks}
    checked = {}
    for key, text in descriptions.items():
        name = key[:-3] if isinstance(key, str) and key.endswith("-v3") else key
        if name not in short:
            raise unknown("task in descriptions=", key, list(short))
        if not isinstance(text, str) or not text.strip():
            raise ValueError(f"descriptions[{key!r}] must be a non-empty string, got {text!r}")
        bad = sorted(set(text) - TEXT_CHARSET)
        if bad or len(text) > TEXT_MAX_LENGTH:
            raise ValueError(
                f"descriptions[{key!r}] must be at most {TEXT_MAX_LENGTH} characters from letters, "
                f"digits and {''.join(sorted(TEXT_CHARSET - set(string.ascii_letters + string.digits)))!r}; "
                f"found {bad or f'length {len(text)}'}"
            )
        checked[name] = text
    return checked


class TaskContexts:
    """The context of every task of a suite, computed once and handed out per task id.

    Embeddings are computed for the suite's full task list, so a held-out task has its row even in an env
    built on the training split.
    """

    def __init__(
        self,
        suite: Suite,
        context: str | Iterable[str] | None = None,
        embedding_model: str | None = None,
        descriptions: Mapping[str, str] | None = None,
        embedding_cache_dir: str | None = None,
    ) -> None:
        self.suite = suite
        self.keys = parse_context(context)
        self.embedding_model = embedding_model
        overrides = check_descriptions(descriptions, suite.tasks)
        self.descriptions = tuple(overrides.get(t, get_task(t).description) for t in suite.tasks)
        self.embeddings: np.ndarray | None = None
        if "embedding" in self.keys:
            from bcmdp.embeddings import embed_tasks

            table = embed_tasks(
                list(suite.tasks),
                model=embedding_model,
                descriptions=overrides,
                cache_dir=embedding_cache_dir,
            )
            self.embeddings = np.ascontiguousarray(table, dtype=np.float32)
        n = suite.n_tasks
        self._values = [self._task_values(i) for i in range(n)]

    @property
    def embedding_dim(self) -> int | None:
        return None if self.embeddings is None else int(self.embeddings.shape[1])

    def spaces(self) -> dict[str, spaces.Space]:
        """The context sub-spaces, in the order of ``self.keys``."""
        n = self.suite.n_tasks
        out: dict[str, spaces.Space] = {}
        for key in self.keys:
            if key == "task_id":
                out[key] = spaces.Discrete(n)
            elif key == "embedding":
                assert self.embeddings is not None  # computed in __init__ whenever "embedding" is a key
                out[key] = spaces.Box(-1.0, 1.0, shape=self.embeddings.shape[1:], dtype=np.float32)
            elif key == "one_hot":
                out[key] = spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32)
            elif key == "text":
                out[key] = spaces.Text(max_length=TEXT_MAX_LENGTH, charset="".join(sorted(TEXT_CHARSET)))
        return out

    # gym.spaces, not spaces: inside the class, ``spaces`` names the method above.
    def observation_space(self, state_space: gym.spaces.Box) -> gym.spaces.Dict:
        return spaces.Dict({"observation": state_space, **self.spaces()})

    def _task_values(self, task_id: int) -> dict[str, object]:
        values: dict[str, object] = {}
        for key in self.keys:
            if key == "task_id":
                values[key] = np.int64(task_id)
            elif key == "embedding":
                assert self.embeddings is not None
                values[key] = np.clip(self.embeddings[task_id], -1.0, 1.0)
            elif key == "one_hot":
                values[key] = np.eye(self.suite.n_tasks, dtype=np.float32)[task_id]
            elif key == "text":
                values[key] = self.descriptions[task_id]
        return values

    def observation(self, state: np.ndarray, task_id: int) -> dict[str, object]:
        """A full observation: the state plus fresh copies of the task's context values."""
        obs: dict[str, object] = {"observation": state}
        for key, value in self._values[task_id].items():
            obs[key] = value.copy() if isinstance(value, np.ndarray) else value
        return obs
