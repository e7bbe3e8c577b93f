"""Pieces every environment family shares: which tasks an env serves, task sampling, goal modes, the
sub-env layout, the per-task vector env that Meta-World's ids return, the opt-in reward normaliser and
the read-only ``settings`` record."""

from __future__ import annotations

import functools
import inspect
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NoReturn, TypeVar

import numpy as np
from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

from bcmdp._errors import unknown
from bcmdp.context import TaskContexts
from bcmdp.suites import Suite
from bcmdp.tasks import get_task

TASK_SAMPLING = ("round-robin", "uniform")

N_VARIATIONS = 50
"""Numbered goal variations per task (Meta-World's 50; the toy has as many fixed layouts)."""

GOALS = ("resample", "fixed")
"""Goal modes: ``resample`` draws a goal variation for every episode; ``fixed`` gives every episode of a
task the one variation :func:`fixed_variation` picks for it from the goal seed."""

VECTOR_STRATEGIES = ("sync", "async")
"""How a per-task vector env runs its sub-envs: in this process, or one process per sub-env."""

RESET_OPTIONS = ("task", "variation", "goal_seed")
"""What ``reset(options=...)`` of a single env accepts (a vector env also takes ``reset_mask``)."""

_FIXED_GOAL_SALT = 0x5EED

_F = TypeVar("_F", bound=Callable[..., Any])


def keyword_names(*functions: Callable[..., Any], private: bool = False) -> list[str]:
    """The keyword parameters of ``functions`` (``self`` and ``**kwargs`` left out; ``_private`` ones
    only with ``private=True``)."""
    names: list[str] = []
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    for fn in functions:
        for name, p in inspect.signature(fn).parameters.items():
            if p.kind not in kinds or name == "self" or name in names:
                continue
            if private or not name.startswith("_"):
                names.append(name)
    return names


def checked_keywords(*more: Callable[..., Any], name: str | None = None) -> Callable[[_F], _F]:
    """Decorator: a keyword argument that neither the function nor ``more`` takes is a ``TypeError`` that
    names the closest valid one (``gym.make(id, splt="test")``: did you mean 'split'?).

    Gymnasium's ``make`` and ``make_vec`` pass every keyword through to the entry point, and a vector
    entry point hands most of them on to its sub-envs, where Python's own error would come late (in a
    worker process) or name no alternative.
    """

    def decorate(fn: _F) -> _F:
        accepted = set(keyword_names(fn, *more, private=True))
        public = keyword_names(fn, *more)
        kind = f"{name or fn.__qualname__.removesuffix('.__init__')} keyword"

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            for key in kwargs:
                if key not in accepted:
                    raise TypeError(str(unknown(kind, key, public)))
            return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


def fixed_variation(goal_seed: int, task_id: int) -> int:
    """The goal variation of task ``task_id`` under ``goals="fixed"`` and goal seed ``goal_seed``.

    The goal seed is the seed of the last seeded reset (for a vector env, the seed given to the vector
    env, so every copy of a task shares its goal). It is also the variation the ``care`` evaluation
    protocol runs with ``seed=goal_seed``, so a run trained on fixed goals is evaluated on its own goals.
    """
    rng = np.random.default_rng([int(goal_seed), int(task_id), _FIXED_GOAL_SALT])
    return int(rng.integers(N_VARIATIONS))


def goal_seed_after_reset(
    current: int | None,
    seed: int | None,
    options: Mapping[str, Any],
    goals: str,
    rng: np.random.Generator,
) -> int | None:
    """The goal seed an env holds after ``reset(seed=seed, options=options)``: ``options["goal_seed"]``,
    else the reset's seed, else the current one; an env with fixed goals that was never seeded draws
    one from its generator (an env with resampled goals consumes no randomness for it)."""
    if options.get("goal_seed") is not None:
        return int(options["goal_seed"])
    if seed is not None:
        return int(seed)
    if current is None and goals == "fixed":
        return int(rng.integers(2**63))
    return current


def check_goals(goals: str) -> str:
    if goals not in GOALS:
        raise unknown("goals mode", goals, GOALS)
    return goals


def check_vector_strategy(strategy: str) -> str:
    if strategy not in VECTOR_STRATEGIES:
        raise unknown("vector_strategy", strategy, VECTOR_STRATEGIES)
    return strategy


def env_tasks(suite: Suite, split: str | None, task: str | None) -> tuple[str, ...]:
    """The tasks an environment serves: the split's tasks, or the single ``task=`` (any task of the suite)."""
    if task is not None:
        return (task_in_suite(suite, task),)
    return suite.split(suite.default_split if split is None else split)


def task_in_suite(suite: Suite, task: str) -> str:
    """Short name of ``task``, checked to belong to ``suite`` (an unknown name is offered the suite's)."""
    try:
        name = get_task(task).name
    except ValueError:
        name = None
    if name is None or name not in suite.tasks:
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


def check_reset_options(options: Mapping[str, Any] | None, suite: Suite) -> dict[str, Any]:
    """A checked copy of a single env's ``reset(options=...)``: the keys, the task (its short name, of
    the suite), the variation and the goal seed. An env checks them before its reset changes anything
    (its seed included), so a refused reset leaves the env as it was."""
    options = check_options(options, RESET_OPTIONS)
    if options.get("task") is not None:
        options["task"] = task_in_suite(suite, options["task"])
    variation = options.get("variation")
    for task in variation if isinstance(variation, Mapping) else [""]:
        requested_variation(options, get_task(str(task)).name if task else task)
    goal_seed = options.get("goal_seed")
    if goal_seed is not None and (
        isinstance(goal_seed, bool) or not isinstance(goal_seed, int | np.integer) or goal_seed < 0
    ):
        raise ValueError(f"options['goal_seed'] must be an int of 0 or more, got {goal_seed!r}")
    return options


def reset_mask_of(options: Mapping[str, Any], n: int, first: bool) -> np.ndarray:
    """The sub-envs a vector reset resets: ``options["reset_mask"]`` (a bool array of shape ``(n,)``), or
    all of them. The first reset of a vector env must reset every sub-env: one left out would step from
    an all-zero state it never had."""
    mask = options.get("reset_mask")
    if mask is None:
        return np.ones(n, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != (n,) or mask.dtype != np.bool_:
        raise ValueError(
            f"options['reset_mask'] must be a bool array of shape ({n},), got {mask.dtype} {mask.shape}"
        )
    if first and not mask.all():
        raise ValueError(
            f"options['reset_mask'] leaves sub-envs {np.flatnonzero(~mask).tolist()} out of the first reset; "
            "they have never been reset and have no state to continue from. Reset every sub-env first "
            "(no reset_mask), then reset some of them with a mask"
        )
    return mask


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


class _PerTaskVectorEnv:
    """What bcmdp adds to Gymnasium's sync and async vector envs when each sub-env serves one task.

    ``tasks`` and ``task_ids`` name the task of each sub-env and ``settings`` the env's comparability
    record (see :func:`env_settings`); :meth:`get_resume_state` and :meth:`set_resume_state` read and
    restore every sub-env's resumable state as plain data (for exact resume without pickle, in this
    process or across processes); :meth:`reset` gives every sub-env the vector
    env's seed as its goal seed (``goals="fixed"``: one goal per task per seed, shared by copies), and
    :meth:`step` refuses actions of the wrong shape or with NaN/inf before any sub-env moves.
    """

    tasks: tuple[str, ...]
    task_ids: np.ndarray
    settings: Settings

    def _setup_tasks(self, tasks: Sequence[str], task_ids: Sequence[int]) -> None:
        self.tasks = tuple(tasks)
        self.task_ids = np.asarray(task_ids, dtype=np.int64)
        self.settings = self.get_attr("settings")[0]  # type: ignore[attr-defined]
        self._was_reset = False

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None):
        reset_mask_of(options or {}, len(self.tasks), first=not self._was_reset)
        if isinstance(seed, int | np.integer) and not isinstance(seed, bool):
            options = {"goal_seed": int(seed), **(options or {})}
        out = super().reset(seed=seed, options=options)  # type: ignore[misc]
        self._was_reset = True
        return out

    def step(self, actions: Any):
        actions = check_vector_actions(actions, (self.num_envs, *self.single_action_space.shape))  # type: ignore[attr-defined]
        return super().step(actions)  # type: ignore[misc]

    def get_resume_state(self) -> list[dict[str, Any]]:
        """Every sub-env's resumable state, in sub-env order (JSON-serialisable)."""
        return list(self.get_attr("resume_state"))  # type: ignore[attr-defined]

    def set_resume_state(self, states: Sequence[Mapping[str, Any]]) -> None:
        """Restore what :meth:`get_resume_state` returned; then ``reset()`` without a seed continues
        exactly."""
        if len(states) != len(self.tasks):
            raise ValueError(f"expected {len(self.tasks)} sub-env states, got {len(states)}")
        self.set_attr("resume_state", list(states))  # type: ignore[attr-defined]

    get_rng_state = get_resume_state  # the earlier names, kept for existing callers
    set_rng_state = set_resume_state


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def build_order(envs: Sequence[Any]) -> list[Any]:
    """``envs`` with those that need a model no earlier one needs first (``simulator_models()``).

    MT50's 50 tasks use 36 models, and neighbours often share one (coffee-button, -pull and -push): built
    side by side, the second thread would wait for the first's compile; queued after the others, it
    finds the model in the cache. The order of building changes no model, only the wall time.
    """
    first, repeats, seen = [], [], set()
    for env in envs:
        models = set(env.simulator_models()) if hasattr(env, "simulator_models") else set()
        (repeats if models & seen else first).append(env)
        seen |= models
    return first + repeats


class SyncPerTaskVectorEnv(_PerTaskVectorEnv, SyncVectorEnv):
    """A :class:`gymnasium.vector.SyncVectorEnv` with one task per sub-env (:class:`_PerTaskVectorEnv`).

    Before the first reset, the sub-envs that have a ``build_simulators()`` method (Meta-World's) build
    their simulators in a thread per core: MuJoCo releases the GIL while it compiles or loads a model,
    so MT50 starts about twice as fast on two cores. Nothing random happens there and every model is
    built as it would be one by one (``tests/envs/test_model_cache.py``), so results do not change.
    """

    def __init__(self, env_fns, tasks: Sequence[str], task_ids: Sequence[int], **kwargs: Any) -> None:
        super().__init__(env_fns, **kwargs)
        self._setup_tasks(tasks, task_ids)

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None):
        if not self._was_reset:
            self._build_simulators()
        return super().reset(seed=seed, options=options)

    def _build_simulators(self) -> None:
        envs = [env.unwrapped for env in self.envs if hasattr(env.unwrapped, "build_simulators")]
        threads = min(usable_cores(), len(envs))
        if threads < 2:
            return  # the first reset builds them, as it would anyway
        with ThreadPoolExecutor(threads, thread_name_prefix="bcmdp-build") as pool:
            for future in [pool.submit(env.build_simulators) for env in build_order(envs)]:
                future.result()

    def _add_info(
        self, vector_infos: dict[str, Any], env_info: dict[str, Any], env_num: int
    ) -> dict[str, Any]:
        """Gymnasium's ``VectorEnv._add_info`` with the same result, at a fraction of its cost.

        Gymnasium's version allocates a fresh mask array for every key of every sub-env's info on
        every step (the default of a ``dict.get``); with Meta-World's dozen info keys this saves about
        8 us per env step on MT10, 4% of a fast step (benchmarks/bench_metaworld.py: 209.5 -> 201.3 us).
        The arrays are made at a key's first value and that value decides their dtype, as there;
        ``final_obs`` and nested dicts go to Gymnasium's own code.
        """
        n = self.num_envs
        for key, value in env_info.items():
            if key == "final_obs" or isinstance(value, dict):
                super()._add_info(vector_infos, {key: value}, env_num)
                continue
            mask_key = f"_{key}"
            array = vector_infos.get(key)
            if array is None:
                kind = type(value)
                if kind in (int, float, bool) or issubclass(kind, np.number):
                    array = np.zeros(n, dtype=kind)
                elif isinstance(value, np.ndarray):
                    array = np.zeros((n, *value.shape), dtype=value.dtype)
                else:
                    array = np.full(n, fill_value=None, dtype=object)
                vector_infos[key] = array
            array[env_num] = value
            mask = vector_infos.get(mask_key)
            if mask is None:
                mask = vector_infos[mask_key] = np.zeros(n, dtype=np.bool_)
            mask[env_num] = True
        return vector_infos


class AsyncPerTaskVectorEnv(_PerTaskVectorEnv, AsyncVectorEnv):
    """A :class:`gymnasium.vector.AsyncVectorEnv` (a process per sub-env) with one task per sub-env."""

    def __init__(self, env_fns, tasks: Sequence[str], task_ids: Sequence[int], **kwargs: Any) -> None:
        super().__init__(env_fns, **kwargs)
        self._setup_tasks(tasks, task_ids)


def per_task_vector_env(
    strategy: str, env_fns: Sequence[Any], tasks: Sequence[str], task_ids: Sequence[int], **kwargs: Any
) -> SyncPerTaskVectorEnv | AsyncPerTaskVectorEnv:
    """The per-task vector env of ``strategy`` (``"sync"`` or ``"async"``) over ``env_fns``."""
    cls = SyncPerTaskVectorEnv if check_vector_strategy(strategy) == "sync" else AsyncPerTaskVectorEnv
    return cls(list(env_fns), tasks, task_ids, **kwargs)


def as_action_array(action: Any) -> np.ndarray:
    """``action`` as a float array in the dtype it was given: Meta-World steps whatever dtype it gets
    (the arithmetic of its step follows the action's dtype), so float32, float64 and other float arrays
    pass unchanged; anything else (lists, ints, bools) becomes float64, as NumPy makes a list of floats."""
    arr = np.asarray(action)
    return arr if arr.dtype.kind == "f" else arr.astype(np.float64)


def check_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """One sub-env's action as a float array of ``shape`` (:func:`as_action_array`: its own float dtype);
    a wrong shape or NaN/inf is a clear error."""
    arr = as_action_array(action)
    if arr.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(
            f"action {arr.tolist()} is not finite (NaN or inf): the simulator would silently reset its "
            "state; check the policy's output"
        )
    return arr


def check_vector_actions(actions: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A vector env's actions as a float array ``(num_envs, *action_shape)`` in their own float dtype
    (:func:`as_action_array`): no reshaping of flat or transposed arrays (which would scramble actions
    across sub-envs), no NaN/inf; errors name the sub-env."""
    arr = as_action_array(actions)
    if arr.shape != shape:
        hint = " (transposed?)" if arr.shape == shape[::-1] else ""
        raise ValueError(f"actions must have shape {shape} (one row per sub-env), got {arr.shape}{hint}")
    bad = ~np.isfinite(arr).reshape(shape[0], -1).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"the action of sub-env {i} is not finite: {arr[i].tolist()}; no sub-env was stepped"
        )
    return arr


# --------------------------------------------------------------------------------- reward normalisation

REWARD_NORMALIZATION_RATE = 0.001
"""The moving-average rate of the released code's reward normaliser (garage's ``reward_alpha``)."""
REWARD_NORMALIZATION_EPS = 1e-8


def check_normalize_reward(normalize_reward: Any) -> bool:
    """The ``normalize_reward=`` keyword, which must be a bool."""
    if not isinstance(normalize_reward, bool | np.bool_):
        raise TypeError(
            f"normalize_reward must be True or False, got {normalize_reward!r}: True scales each task's "
            "rewards by their running standard deviation (the CARE release's normaliser), False (the "
            "default) leaves them as the simulator gives them"
        )
    return bool(normalize_reward)


class RewardNormalizer:
    """The CARE release's reward normaliser, one independent stream per task (or per sub-env).

    Semantics read from mtenv's ``envs/metaworld/wrappers/normalized_env.py`` (garage's
    ``NormalizedEnv``), which mtrl wraps around each task's env in training and evaluation alike: at every
    step, ``mean <- (1 - a) mean + a r``, then ``var <- (1 - a) var + a (r - mean)**2`` (``a`` =
    :data:`REWARD_NORMALIZATION_RATE`, starting from mean 0 and variance 1), and the reward becomes
    ``r / (sqrt(var) + 1e-8)``: a scale only, no mean is subtracted. Resets do not clear the statistics;
    they live as long as the env, and are part of its resumable state and its pickle.
    """

    def __init__(self, n_streams: int) -> None:
        self.mean = np.zeros(n_streams, dtype=np.float64)
        self.var = np.ones(n_streams, dtype=np.float64)

    def __call__(self, stream: Any, reward: Any) -> Any:
        """Update stream(s) ``stream`` with ``reward`` (a float, or an array beside an index array or
        slice) and return the normalised reward(s)."""
        a = REWARD_NORMALIZATION_RATE
        mean = (1.0 - a) * self.mean[stream] + a * reward
        var = (1.0 - a) * self.var[stream] + a * np.square(reward - mean)
        self.mean[stream] = mean
        self.var[stream] = var
        return reward / (np.sqrt(var) + REWARD_NORMALIZATION_EPS)

    def get_state(self, streams: Sequence[int] | None = None) -> dict[str, list[float]]:
        """The statistics of ``streams`` (default all) as plain floats (exact through JSON)."""
        rows = slice(None) if streams is None else list(streams)
        return {"mean": self.mean[rows].tolist(), "var": self.var[rows].tolist()}

    def set_state(self, state: Mapping[str, Sequence[float]], streams: Sequence[int] | None = None) -> None:
        rows = slice(None) if streams is None else list(streams)
        n = len(self.mean[rows])
        mean = np.asarray(state["mean"], dtype=np.float64)
        var = np.asarray(state["var"], dtype=np.float64)
        if mean.shape != (n,) or var.shape != (n,):
            raise ValueError(
                f"reward normaliser state holds {mean.shape} means and {var.shape} variances, expected {n} "
                "of each: it was saved from an env with other tasks or sub-envs"
            )
        self.mean[rows], self.var[rows] = mean, var


def make_reward_normalizer(normalize_reward: Any, n_streams: int) -> RewardNormalizer | None:
    """A normaliser with ``n_streams`` streams when ``normalize_reward`` is True, else None."""
    return RewardNormalizer(n_streams) if check_normalize_reward(normalize_reward) else None


def normalizer_state(normalizer: RewardNormalizer | None, streams: Sequence[int] | None = None) -> Any:
    """What a resumable state stores for ``normalizer``: its statistics, or None when it is off."""
    return None if normalizer is None else normalizer.get_state(streams)


def restore_normalizer(
    normalizer: RewardNormalizer | None, saved: Any, streams: Sequence[int] | None = None
) -> None:
    """Restore :func:`normalizer_state`'s output; a state from an env with the other setting is an error."""
    if (normalizer is None) != (saved is None):
        was, now = saved is not None, normalizer is not None
        raise ValueError(
            f"this state comes from an env with normalize_reward={was}, but this env has "
            f"normalize_reward={now}: build the env with normalize_reward={was} to resume it"
        )
    if normalizer is not None:
        normalizer.set_state(saved, streams)


# ------------------------------------------------------------------------------------------- settings


class Settings(dict):
    """A read-only dict (``json.dumps`` takes it as is): the settings that make two numbers comparable."""

    def _read_only(self, *args: Any, **kwargs: Any) -> NoReturn:
        raise TypeError("env settings are read-only; build a new env to change them")

    __setitem__ = __delitem__ = __ior__ = clear = pop = popitem = setdefault = update = _read_only

    def __reduce__(self):
        return (Settings, (dict(self),))


def env_settings(
    family: str,
    suite: Suite,
    contexts: TaskContexts,
    goals: str,
    reward_version: str | None,
    normalize_reward: bool,
) -> Settings:
    """An env's ``settings``: family, suite, ``reward_version`` (None for the toy, which has one reward),
    ``normalize_reward``, ``goals``, and the context's (:meth:`TaskContexts.settings`)."""
    ctx = contexts.settings()
    ctx["context"] = tuple(ctx["context"])
    return Settings(
        family=family,
        suite=suite.name,
        reward_version=reward_version,
        normalize_reward=bool(normalize_reward),
        goals=goals,
        **ctx,
    )
