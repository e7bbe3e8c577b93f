"""The context half of a bcmdp observation: which keys it holds, their spaces and their values per task.

Every environment family (Meta-World, toy) builds one :class:`TaskContexts` for its suite and merges
``contexts.observation(task_id)`` into the state observation, so the contract is written once.
"""

from __future__ import annotations

import hashlib
import string
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bcmdp._errors import unknown
from bcmdp.embeddings import check_transform, embed_tasks, model_info, resolve_descriptions, text_sha256
from bcmdp.suites import Suite
from bcmdp.tasks import get_task

CONTEXT_KEYS = ("task_id", "embedding", "one_hot", "text")
"""Every context key an observation may hold."""

DEFAULT_CONTEXT = ("task_id", "embedding")
"""The default: numeric only, so Stable-Baselines3's ``MultiInputPolicy`` works as is."""

TEXT_CHARSET = frozenset(string.ascii_letters + string.digits + " .,;:'()-/")
"""Characters allowed in a description when the ``text`` key is requested (and in overrides)."""

TEXT_MAX_LENGTH = 256

CONTEXT_KWARGS = ("context", "embedding_model", "descriptions", "embedding_cache_dir", "embedding_transform")
"""The env keywords that choose the context: exactly the keywords of :class:`TaskContexts`."""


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


def centre(table: np.ndarray, suite: Suite) -> np.ndarray:
    """``table`` (one row per task of ``suite``) minus the mean row of the suite's training tasks (its
    default split: ``"train"`` for zero-shot suites, every task otherwise), computed in float64.

    The mean never involves a held-out task, and it is the same for every split of the suite, so a
    held-out task's vector is shifted exactly as the training tasks' are.
    """
    train = [suite.task_id(t) for t in suite.split(suite.default_split)]
    if len(train) < 2:
        raise ValueError(
            f"embedding_transform='center' on suite {suite.name} would subtract the one training task's "
            "own vector and leave zeros; use embedding_transform='none' for a one-task suite"
        )
    exact = np.asarray(table, dtype=np.float64)
    return (exact - exact[train].mean(axis=0)).astype(np.float32)


class TaskContexts:
    """The context of every task of a suite, computed once and handed out per task id.

    Args:
        suite: the suite; embeddings are computed for its full task list, so a held-out task has its row
            even in an env built on the training split.
        context: which keys the observation holds (see :func:`parse_context`).
        embedding_model: the model of the ``embedding`` key (see :func:`bcmdp.embeddings.embed_texts`):
            ``None`` for the shipped all-MiniLM-L6-v2 table, ``"mtrl-roberta"`` for the CARE authors'
            own vectors (needs ``descriptions="mtrl"``), a model folder or a Hugging Face id.
        descriptions: the text of each task: ``None`` or ``"bcmdp"`` for bcmdp's own, ``"mtrl"`` for the
            CARE authors' (Meta-World only, verbatim, see :mod:`bcmdp.mtrl`), or a mapping
            ``{task: text}`` overriding some of bcmdp's.
        embedding_cache_dir: where computed (not shipped) embeddings are cached.
        embedding_transform: ``"none"`` (default: every row as the model or table gives it, as the CARE
            paper fed its RoBERTa vectors) or ``"center"``: subtract the mean row of the suite's training
            tasks (:func:`centre`), for embeddings whose rows share one dominant direction (mtrl's raw
            RoBERTa vectors have pairwise cosine 0.997 to 0.99995). Recorded in :attr:`info`.

    The ``embedding`` space is ``Box(-1, 1)`` when every served value lies in it (the unit-norm rows of
    the default model), and unbounded otherwise (mtrl's vectors have a component near 11); values are
    served exactly, never clipped.
    """

    def __init__(
        self,
        suite: Suite,
        context: str | Iterable[str] | None = None,
        embedding_model: str | None = None,
        descriptions: str | Mapping[str, str] | None = None,
        embedding_cache_dir: str | None = None,
        embedding_transform: str = "none",
    ) -> None:
        self.suite = suite
        self.keys = parse_context(context)
        self.embedding_model = embedding_model
        self.embedding_transform = check_transform(embedding_transform)
        self.descriptions_source, texts = resolve_descriptions(descriptions, suite.tasks)
        if self.descriptions_source == "custom":
            texts = check_descriptions(texts, suite.tasks)
        self.descriptions = tuple(texts.get(t, get_task(t).description) for t in suite.tasks)
        self.embeddings: np.ndarray | None = None
        self.embedding_info: dict[str, Any] | None = None
        if "embedding" in self.keys:
            table = embed_tasks(
                list(suite.tasks),
                model=embedding_model,
                descriptions=texts,
                cache_dir=embedding_cache_dir,
            )
            if self.embedding_transform == "center":
                table = centre(table, suite)
            self.embeddings = np.ascontiguousarray(table, dtype=np.float32)
            self.embeddings.setflags(write=False)
            self.embedding_info = model_info(embedding_model, self.embedding_transform)
        n = suite.n_tasks
        self._values = [self._task_values(i) for i in range(n)]

    @property
    def embedding_dim(self) -> int | None:
        return None if self.embeddings is None else int(self.embeddings.shape[1])

    @property
    def embedding_bound(self) -> float:
        """1.0 when every served embedding value lies in [-1, 1], else infinity (an unbounded Box)."""
        if self.embeddings is None or np.abs(self.embeddings).max() <= 1.0:
            return 1.0
        return float(np.inf)

    def settings(self) -> dict[str, Any]:
        """The context half of an env's ``settings``: which keys, which text, which vectors (by hash)."""
        return {
            "context": list(self.keys),
            "descriptions": self.descriptions_source,
            "descriptions_sha256": text_sha256("\n".join(self.descriptions)),
            "embedding_model": None if self.embedding_info is None else self.embedding_info["model"],
            "embedding_transform": None if self.embeddings is None else self.embedding_transform,
            "embedding_dim": self.embedding_dim,
            "embedding_sha256": (
                None if self.embeddings is None else hashlib.sha256(self.embeddings.tobytes()).hexdigest()
            ),
        }

    def spaces(self) -> dict[str, spaces.Space]:
        """The context sub-spaces, in the order of ``self.keys``."""
        n = self.suite.n_tasks
        out: dict[str, spaces.Space] = {}
        for key in self.keys:
            if key == "task_id":
                out[key] = spaces.Discrete(n)
            elif key == "embedding":
                assert self.embeddings is not None  # computed in __init__ whenever "embedding" is a key
                bound = self.embedding_bound
                out[key] = spaces.Box(-bound, bound, shape=self.embeddings.shape[1:], dtype=np.float32)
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
                values[key] = self.embeddings[task_id].copy()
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
