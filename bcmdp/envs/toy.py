"""A MuJoCo-free block contextual MDP family with the same contract as the Meta-World environments.

The arena is the square ``[-1, 1]^2``. Each episode places an agent point, four coloured markers (red,
green, blue, yellow) and a goal uniformly at random. The 12-d state is the same for every task, but which
slots matter, and how, depends on the task (the "block" of the BC-MDP):

====================  ====================================
slots                 content
====================  ====================================
``0:2``               agent xy
``2:4``               red marker xy
``4:6``               green marker xy
``6:8``               blue marker xy
``8:10``              yellow marker xy
``10:12``             goal xy
====================  ====================================

A task ``f"{skill}-{colour}"`` with marker ``m`` and goal ``g`` has the target ``m`` (``reach``),
``(m + g) / 2`` (``halfway``) or ``-m`` (``mirror``). The agent moves by ``0.1 * clip(action, -1, 1)`` per
step and stays in the arena; the reward is ``-distance(agent, target)`` every step and the episode is a
success (``info["success"] == 1.0``) at any step where that distance is below 0.1. ``terminated`` is always
False (as in Meta-World): episodes end by the registered 50-step time limit.

Like a Meta-World task, every toy task has ``N_VARIATIONS = 50`` numbered goal variations: fixed layouts
(agent start, markers and goal) drawn from ``np.random.default_rng([variation, skill * 4 + colour,
12345])``, the same on every machine and in both toy suites. ``reset(options={"variation": i})`` starts
the episode from variation ``i``; ``options={"variation": {task: i, ...}}`` lets one vector reset give each
sub-env its task's entry (tasks missing from the mapping draw as usual). An explicit variation wins over
``goals`` and consumes no randomness. Without one, ``goals="fixed"`` picks the variation
:func:`bcmdp.envs.common.fixed_variation` gives the task for the goal seed (as on Meta-World), and
``goals="resample"`` draws a fresh random layout (a continuum, not one of the 50; ``info["variation"]``
is then ``-1``).

:class:`ToyBCMDP` is the single environment (one task per episode); :func:`make_vector_env` builds the
per-task vector environment, natively batched in numpy (:class:`ToyVectorEnv`). :func:`oracle_action`
is a scripted policy that solves every task from the state and the task id.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from bcmdp._errors import unknown
from bcmdp.context import TaskContexts
from bcmdp.envs.common import (
    Settings,
    TaskSampler,
    check_action,
    check_goals,
    check_options,
    check_reset_options,
    check_vector_actions,
    check_vector_strategy,
    checked_keywords,
    env_settings,
    env_tasks,
    fixed_variation,
    goal_seed_after_reset,
    make_reward_normalizer,
    normalizer_state,
    requested_variation,
    reset_mask_of,
    restore_normalizer,
    sub_env_tasks,
    task_in_suite,
)
from bcmdp.suites import get_suite

SKILLS = ("reach", "halfway", "mirror")
"""Toy skills, in the order of the suite's task list."""
COLOURS = ("red", "green", "blue", "yellow")
"""Marker colours, in the order of their state slots."""

STATE_DIM = 12
ARENA = 1.0
"""The agent stays in ``[-ARENA, ARENA]^2``."""
SPAWN = 0.9
"""Markers, goal and the agent's start are drawn from ``[-SPAWN, SPAWN]^2``."""
MIN_SEPARATION = 0.3
"""Minimum distance between any two of the four markers and the goal."""
MIN_START_DISTANCE = 0.3
"""The agent starts at least this far from the task's target (no episode is solved at reset)."""
STEP_SIZE = 0.1
SUCCESS_RADIUS = 0.1
NO_VARIATION = -1
"""``info["variation"]`` of an episode whose layout was drawn fresh rather than picked by number."""
_VARIATION_SALT = 12345

_MARKER_WEIGHT = np.array([1.0, 0.5, -1.0])
"""target = _MARKER_WEIGHT[skill] * marker + _GOAL_WEIGHT[skill] * goal."""
_GOAL_WEIGHT = np.array([0.0, 0.5, 0.0])
_RENDER_SIZE = 96
_RENDER_COLOURS = {
    "red": (220, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 80, 220),
    "yellow": (230, 200, 30),
}


def parse_task(task: str) -> tuple[int, int]:
    """``(skill index, colour index)`` of a toy task name such as ``"halfway-blue"``."""
    skill, _, colour = task.rpartition("-")
    if skill not in SKILLS or colour not in COLOURS:
        raise ValueError(f"{task!r} is not a toy task: expected '<skill>-<colour>' with skill in {SKILLS}")
    return SKILLS.index(skill), COLOURS.index(colour)


def _target(state: np.ndarray, skill: int, colour: int) -> np.ndarray:
    marker = state[2 + 2 * colour : 4 + 2 * colour]
    return _MARKER_WEIGHT[skill] * marker + _GOAL_WEIGHT[skill] * state[10:12]


def _batch_targets(states: np.ndarray, skill: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """Targets of a batch: ``states`` (N, 12), ``skill`` and ``colour`` (N,) integer arrays."""
    cols = 2 + 2 * colour[:, None] + np.arange(2)
    markers = np.take_along_axis(states, cols, axis=1)
    return _MARKER_WEIGHT[skill][:, None] * markers + _GOAL_WEIGHT[skill][:, None] * states[:, 10:12]


def _distance(delta: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (one formula for the single and the batched env)."""
    return np.sqrt(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1])


def sample_layout(rng: np.random.Generator, skill: int, colour: int) -> np.ndarray:
    """A fresh 12-d state: markers and goal ``MIN_SEPARATION`` apart, the agent away from the target."""
    while True:
        points = rng.uniform(-SPAWN, SPAWN, size=(5, 2))
        diff = points[:, None, :] - points[None, :, :]
        dist = np.sqrt((diff * diff).sum(-1)) + np.eye(5)
        if dist.min() >= MIN_SEPARATION:
            break
    state = np.empty(STATE_DIM, dtype=np.float64)
    state[2:] = points.reshape(-1)
    target = _target(state, skill, colour)
    while True:
        agent = rng.uniform(-SPAWN, SPAWN, size=2)
        if _distance(agent - target) >= MIN_START_DISTANCE:
            break
    state[0:2] = agent
    return state


def variation_layout(task: str, variation: int) -> np.ndarray:
    """The 12-d start state of goal variation ``variation`` (0..49) of a toy task (a fresh copy)."""
    skill, colour = parse_task(task)
    return _variation_layout(skill, colour, variation).copy()


@functools.cache
def _variation_layout(skill: int, colour: int, variation: int) -> np.ndarray:
    rng = np.random.default_rng([variation, skill * len(COLOURS) + colour, _VARIATION_SALT])
    state = sample_layout(rng, skill, colour)
    state.setflags(write=False)
    return state


def render_state(state: np.ndarray, size: int = _RENDER_SIZE) -> np.ndarray:
    """An RGB image (``size`` x ``size`` x 3, uint8) of a state: markers as coloured discs, the goal as a
    black ring, the agent as a dark grey disc. The task's target is not drawn."""
    centres = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    x = centres[None, :]
    y = centres[::-1, None]
    img = np.full((size, size, 3), 245, dtype=np.uint8)

    def disc(xy: np.ndarray, radius: float) -> np.ndarray:
        return (x - xy[0]) ** 2 + (y - xy[1]) ** 2 <= radius**2

    goal = state[10:12]
    ring = disc(goal, 0.09) & ~disc(goal, 0.05)
    img[ring] = (0, 0, 0)
    for i, colour in enumerate(COLOURS):
        img[disc(state[2 + 2 * i : 4 + 2 * i], 0.06)] = _RENDER_COLOURS[colour]
    img[disc(state[0:2], 0.05)] = (70, 70, 70)
    return img


def _state_space() -> spaces.Box:
    return spaces.Box(-ARENA, ARENA, shape=(STATE_DIM,), dtype=np.float64)


def _check_render_mode(render_mode: str | None, modes: Sequence[str]) -> None:
    if render_mode is not None and render_mode not in modes:
        raise unknown("render_mode", render_mode, modes)


class ToyBCMDP(gym.Env):
    """The single toy environment: one task per episode, drawn by a seeded task sampler.

    Args:
        suite: ``"Toy"`` or ``"Toy-ZS"``.
        split: the split whose tasks the sampler draws from (default: the suite's default split).
        task: serve this one task only (any task of the suite).
        task_sampling: ``"round-robin"`` (from a seeded random start) or ``"uniform"``.
        context, embedding_model, descriptions, embedding_cache_dir, embedding_transform: the context
            half of the observation, see :class:`bcmdp.context.TaskContexts` (the toy has no mtrl text).
        goals: ``"resample"`` draws a new layout every episode; ``"fixed"`` gives every episode of a task
            the variation :func:`bcmdp.envs.common.fixed_variation` picks from the goal seed (the seed of
            the last ``reset(seed=...)``, or ``options={"goal_seed": s}``).
        normalize_reward: scale each task's rewards by their running standard deviation, as the CARE
            release does on Meta-World (:class:`bcmdp.envs.common.RewardNormalizer`); off by default.
            ``info["raw_reward"]`` always holds the unscaled reward.
        render_mode: ``None`` or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    @checked_keywords()
    def __init__(
        self,
        suite: str = "Toy",
        split: str | None = None,
        task: str | None = None,
        task_sampling: str = "round-robin",
        context: str | Iterable[str] | None = None,
        embedding_model: str | None = None,
        descriptions: str | Mapping[str, str] | None = None,
        embedding_cache_dir: str | None = None,
        embedding_transform: str = "none",
        goals: str = "resample",
        normalize_reward: bool = False,
        render_mode: str | None = None,
    ) -> None:
        _check_render_mode(render_mode, self.metadata["render_modes"])
        check_goals(goals)
        self.suite = get_suite(suite, task=task)
        self.tasks = env_tasks(self.suite, split, task)
        self.sampler = TaskSampler(self.tasks, task_sampling)
        self.contexts = TaskContexts(
            self.suite,
            context=context,
            embedding_model=embedding_model,
            descriptions=descriptions,
            embedding_cache_dir=embedding_cache_dir,
            embedding_transform=embedding_transform,
        )
        self.reward_normalizer = make_reward_normalizer(normalize_reward, self.suite.n_tasks)
        self.settings: Settings = env_settings(
            "toy", self.suite, self.contexts, goals, None, normalize_reward
        )
        self.goals = goals
        self.render_mode = render_mode
        self.observation_space = self.contexts.observation_space(_state_space())
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._codes = {t: parse_task(t) for t in self.suite.tasks}
        self._goal_seed: int | None = None
        self._state: np.ndarray | None = None
        self._target = np.zeros(2)
        self._task = self.tasks[0]
        self._task_id = self.suite.task_id(self._task)
        self._variation = NO_VARIATION

    # -- exact resume without pickle: the whole resumable state as plain, JSON-serialisable data ------
    def get_resume_state(self) -> dict[str, Any]:
        """Everything a restored env needs to continue exactly, as plain data: generator, task sampler
        position, goal seed and the reward normaliser's statistics (None when off).

        With :meth:`set_resume_state` at an episode boundary, a restored env continues exactly.
        """
        return {
            "np_random": self.np_random.bit_generator.state,
            "sampler_next": self.sampler._next,
            "goal_seed": self._goal_seed,
            "reward_normalizer": normalizer_state(self.reward_normalizer),
        }

    def set_resume_state(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`get_resume_state` returned."""
        restore_normalizer(self.reward_normalizer, state.get("reward_normalizer"))
        self.np_random.bit_generator.state = dict(state["np_random"])
        self.sampler._next = state["sampler_next"]
        self._goal_seed = state["goal_seed"]

    @property
    def resume_state(self) -> dict[str, Any]:
        """:meth:`get_resume_state` / :meth:`set_resume_state` as an attribute (vector envs set it per
        sub-env)."""
        return self.get_resume_state()

    @resume_state.setter
    def resume_state(self, state: Mapping[str, Any]) -> None:
        self.set_resume_state(state)

    get_rng_state = get_resume_state  # the earlier names, kept for existing callers
    set_rng_state = set_resume_state

    @property
    def task(self) -> str:
        """The task of the current episode."""
        return self._task

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start an episode; ``options={"task": name}`` picks its task (the sampler is not advanced) and
        ``options={"variation": i}`` (or ``{"variation": {task: i}}``) its goal variation."""
        options = check_reset_options(options, self.suite)  # before anything changes
        super().reset(seed=seed)
        if seed is not None:
            self.sampler.reseed()
        self._goal_seed = goal_seed_after_reset(self._goal_seed, seed, options, self.goals, self.np_random)
        if options.get("task") is not None:
            task = task_in_suite(self.suite, options["task"])
        else:
            task = self.sampler.sample(self.np_random)
        self._task = task
        self._task_id = self.suite.task_id(task)
        skill, colour = self._codes[task]
        variation = requested_variation(options, task)
        if variation is None and self.goals == "fixed":
            variation = fixed_variation(self._goal_seed, self._task_id)
        self._variation = NO_VARIATION if variation is None else variation
        if variation is not None:
            state = _variation_layout(skill, colour, variation).copy()
        else:
            state = sample_layout(self.np_random, skill, colour)
        self._state = state
        self._target = _target(state, skill, colour)
        return self._observation(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("ToyBCMDP.step() called before reset()")
        action = check_action(action, self.action_space.shape).astype(np.float64)
        agent = self._state[0:2] + STEP_SIZE * np.clip(action, -1.0, 1.0)
        self._state[0:2] = np.clip(agent, -ARENA, ARENA)
        distance = float(_distance(self._state[0:2] - self._target))
        success = float(distance < SUCCESS_RADIUS)
        reward = -distance
        info = self._info(success=success, raw_reward=reward)
        if self.reward_normalizer is not None:
            reward = float(self.reward_normalizer(self._task_id, reward))
        return self._observation(), reward, False, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._state is None:
            raise RuntimeError("ToyBCMDP.render() called before reset()")
        return render_state(self._state)

    def _observation(self) -> dict[str, Any]:
        return self.contexts.observation(self._state.copy(), self._task_id)

    def _info(self, **extra: float) -> dict[str, Any]:
        return {
            "task": self._task,
            "task_id": self._task_id,
            "description": self.contexts.descriptions[self._task_id],
            "variation": self._variation,
            **extra,
        }


class ToyVectorEnv(VectorEnv):
    """The per-task toy vector environment, every sub-env stepped at once with numpy array operations.

    Sub-env ``i`` serves task ``tasks[i]`` for ever (see :func:`bcmdp.envs.common.sub_env_tasks`) and has
    its own random generator; ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i`` (as Gymnasium's vector
    envs do), so sub-env ``i`` follows exactly the trajectory of ``ToyBCMDP(suite, task=tasks[i])`` reset
    with seed ``s + i`` and given the same actions, across autoresets too. Episodes are truncated after
    ``max_episode_steps``; autoreset follows ``autoreset_mode`` (``NEXT_STEP``, Gymnasium's default,
    ``SAME_STEP`` or ``DISABLED``). With ``normalize_reward=True`` each sub-env has its own normaliser
    stream, as each sub-env of the Meta-World vector env has its own.
    """

    @checked_keywords()
    def __init__(
        self,
        suite: str = "Toy",
        split: str | None = None,
        num_envs: int = 1,
        max_episode_steps: int = 50,
        task: str | None = None,
        task_sampling: str = "round-robin",
        context: str | Iterable[str] | None = None,
        embedding_model: str | None = None,
        descriptions: str | Mapping[str, str] | None = None,
        embedding_cache_dir: str | None = None,
        embedding_transform: str = "none",
        goals: str = "resample",
        normalize_reward: bool = False,
        render_mode: str | None = None,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
    ) -> None:
        _check_render_mode(render_mode, ToyBCMDP.metadata["render_modes"])
        check_goals(goals)
        if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int | np.integer):
            raise TypeError(f"max_episode_steps must be an int, got {max_episode_steps!r}")
        if max_episode_steps <= 0:
            raise ValueError(f"max_episode_steps must be positive, got {max_episode_steps}")
        if not isinstance(autoreset_mode, AutoresetMode):
            valid = [m.value for m in AutoresetMode]
            if autoreset_mode not in valid:
                raise unknown("autoreset_mode", autoreset_mode, valid)
            autoreset_mode = AutoresetMode(autoreset_mode)
        self.autoreset_mode = autoreset_mode
        self.suite = get_suite(suite, task=task)
        self.split_tasks = env_tasks(self.suite, split, task)
        self.tasks = tuple(sub_env_tasks(self.split_tasks, num_envs))
        self.num_envs = len(self.tasks)
        self.max_episode_steps = int(max_episode_steps)
        self.goals = goals
        self.render_mode = render_mode
        self.metadata = {**ToyBCMDP.metadata, "autoreset_mode": autoreset_mode}
        self.contexts = TaskContexts(
            self.suite,
            context=context,
            embedding_model=embedding_model,
            descriptions=descriptions,
            embedding_cache_dir=embedding_cache_dir,
            embedding_transform=embedding_transform,
        )
        self.settings: Settings = env_settings(
            "toy", self.suite, self.contexts, goals, None, normalize_reward
        )
        self.single_observation_space = self.contexts.observation_space(_state_space())
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

        n = self.num_envs
        self.task_ids = np.array([self.suite.task_id(t) for t in self.tasks], dtype=np.int64)
        codes = np.array([parse_task(t) for t in self.tasks], dtype=np.int64).reshape(n, 2)
        self._skill, self._colour = codes[:, 0].copy(), codes[:, 1].copy()
        self._samplers = [TaskSampler((t,), task_sampling) for t in self.tasks]
        self.reward_normalizer = make_reward_normalizer(normalize_reward, n)
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._goal_seed: int | None = None
        self._states = np.zeros((n, STATE_DIM), dtype=np.float64)
        self._targets = np.zeros((n, 2), dtype=np.float64)
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._variation = np.full(n, NO_VARIATION, dtype=np.int64)
        self._autoreset = np.zeros(n, dtype=bool)
        self._needs_reset = True

        per_env = [self.contexts.observation(None, int(i)) for i in self.task_ids]
        self._context: dict[str, Any] = {}
        for key in self.contexts.keys:
            values = [o[key] for o in per_env]
            self._context[key] = tuple(values) if key == "text" else np.stack(values)
        self._info_task = np.array(self.tasks, dtype=object)
        self._info_description = np.array(
            [self.contexts.descriptions[i] for i in self.task_ids], dtype=object
        )
        self._all = np.ones(n, dtype=bool)

    # --- exact resume without pickle -----------------------------------------------------------------

    def get_resume_state(self) -> list[dict[str, Any]]:
        """One JSON-serialisable dict per sub-env: generator, sampler position, goal seed and the
        sub-env's reward normaliser statistics (None when off).

        With :meth:`set_resume_state` at an episode boundary (then ``reset()`` without a seed), a restored
        env continues exactly as the original would have.
        """
        return [
            {
                "np_random": None if rng is None else rng.bit_generator.state,
                "sampler_next": sampler._next,
                "goal_seed": self._goal_seed,
                "reward_normalizer": normalizer_state(self.reward_normalizer, [i]),
            }
            for i, (rng, sampler) in enumerate(zip(self._rngs, self._samplers))
        ]

    def set_resume_state(self, state: Sequence[Mapping[str, Any]]) -> None:
        """Restore what :meth:`get_resume_state` returned (one entry per sub-env)."""
        if len(state) != self.num_envs:
            raise ValueError(f"expected {self.num_envs} sub-env RNG states, got {len(state)}")
        for i, s in enumerate(state):
            restore_normalizer(self.reward_normalizer, s.get("reward_normalizer"), [i])
        for i, s in enumerate(state):
            if s["np_random"] is None:
                self._rngs[i] = None
            else:
                rng, _ = seeding.np_random(0)
                rng.bit_generator.state = dict(s["np_random"])
                self._rngs[i] = rng
            self._samplers[i]._next = s["sampler_next"]
            self._goal_seed = s["goal_seed"]

    get_rng_state = get_resume_state  # the earlier names, kept for existing callers
    set_rng_state = set_resume_state

    # --- Gymnasium API -------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset all sub-envs (or those of ``options["reset_mask"]``); ``seed=s`` seeds sub-env i with s+i.

        ``options["variation"]``: an int for every reset sub-env, or ``{task: int}`` per task."""
        n = self.num_envs
        options = check_options(options, ("reset_mask", "variation", "goal_seed"))
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, int | np.integer) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(
                    f"seed must be an int or a list of num_envs={n} seeds, got length {len(seeds)}"
                )
        mask = reset_mask_of(options, n, first=self._needs_reset)
        variations = [requested_variation(options, self.tasks[i]) for i in range(n)]
        for i in np.flatnonzero(mask):
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(seeds[i])
                self._samplers[i].reseed()
        base_seed = seed if isinstance(seed, int | np.integer) and not isinstance(seed, bool) else None
        first = self._rngs[int(np.flatnonzero(mask)[0])]
        self._goal_seed = goal_seed_after_reset(self._goal_seed, base_seed, options, self.goals, first)
        for i in np.flatnonzero(mask):
            self._reset_sub_env(i, variations[i])
        self._autoreset[mask] = False
        self._needs_reset = False
        info = self._base_info(mask)
        return self._observation(), info

    def step(self, actions: np.ndarray) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray, dict]:
        if self._needs_reset:
            raise RuntimeError("ToyVectorEnv.step() called before reset()")
        n = self.num_envs
        actions = check_vector_actions(actions, (n, *self.single_action_space.shape)).astype(np.float64)
        autoreset = self._autoreset
        if self.autoreset_mode == AutoresetMode.DISABLED and autoreset.any():
            raise RuntimeError(
                f"sub-envs {np.flatnonzero(autoreset).tolist()} have ended; with autoreset_mode=DISABLED "
                "call reset(options={'reset_mask': ...}) first"
            )
        states = self._states
        agent = states[:, 0:2] + STEP_SIZE * np.clip(actions, -1.0, 1.0)
        np.clip(agent, -ARENA, ARENA, out=agent)
        states[:, 0:2] = agent
        distance = _distance(agent - self._targets)
        raw = -distance  # the reward before any normalisation (zeroed below where a sub-env resets)
        success = (distance < SUCCESS_RADIUS).astype(np.float64)
        self._elapsed += 1
        terminated = np.zeros(n, dtype=bool)
        truncated = self._elapsed >= self.max_episode_steps
        info: dict[str, Any]

        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            if autoreset.any():
                reset_ids = np.flatnonzero(autoreset)
                for i in reset_ids:
                    self._reset_sub_env(i)
                raw[reset_ids] = 0.0
                truncated[reset_ids] = False
                success[reset_ids] = 0.0
                stepped = ~autoreset
            else:
                stepped = self._all
            info = self._base_info(self._all)
            info["success"], info["_success"] = success, stepped.copy()
            info["raw_reward"], info["_raw_reward"] = raw, stepped.copy()
            obs = self._observation()
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            stepped = self._all
            info = self._base_info(self._all)
            info["success"], info["_success"] = success, self._all.copy()
            info["raw_reward"], info["_raw_reward"] = raw, self._all.copy()
            done = truncated | terminated
            if done.any():
                done_ids = np.flatnonzero(done)
                final = self._observation()
                final_obs = np.full(n, None, dtype=object)
                for i in done_ids:
                    final_obs[i] = {k: v[i] for k, v in final.items()}
                final_info = self._base_info(done)
                final_info["success"], final_info["_success"] = success.copy(), done.copy()
                final_info["raw_reward"], final_info["_raw_reward"] = raw.copy(), done.copy()
                for i in done_ids:
                    self._reset_sub_env(i)
                info["success"] = np.where(done, 0.0, success)
                info["_success"] = ~done
                info["raw_reward"] = np.where(done, 0.0, raw)
                info["_raw_reward"] = ~done
                info["final_obs"], info["_final_obs"] = final_obs, done.copy()
                info["final_info"], info["_final_info"] = final_info, done.copy()
            obs = self._observation()
        else:
            stepped = self._all
            info = self._base_info(self._all)
            info["success"], info["_success"] = success, self._all.copy()
            info["raw_reward"], info["_raw_reward"] = raw, self._all.copy()
            obs = self._observation()

        rewards = raw.copy()
        if self.reward_normalizer is not None:
            rows = slice(None) if stepped.all() else np.flatnonzero(stepped)
            rewards[rows] = self.reward_normalizer(rows, raw[rows])
        self._autoreset = truncated | terminated
        return obs, rewards, terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One frame per sub-env (like :class:`gymnasium.vector.SyncVectorEnv`) in ``rgb_array`` mode."""
        if self.render_mode != "rgb_array":
            return None
        if self._needs_reset:
            raise RuntimeError("ToyVectorEnv.render() called before reset()")
        return tuple(render_state(s) for s in self._states)

    # --- internals -----------------------------------------------------------------------------------

    def _reset_sub_env(self, i: int, variation: int | None = None) -> None:
        rng = self._rngs[i]
        self._samplers[i].sample(rng)  # draws exactly what ToyBCMDP(task=...)'s sampler draws
        skill, colour = int(self._skill[i]), int(self._colour[i])
        if variation is None and self.goals == "fixed":
            variation = fixed_variation(self._goal_seed, int(self.task_ids[i]))
        self._variation[i] = NO_VARIATION if variation is None else variation
        if variation is not None:
            state = _variation_layout(skill, colour, variation).copy()
        else:
            state = sample_layout(rng, skill, colour)
        self._states[i] = state
        self._targets[i] = _target(state, skill, colour)
        self._elapsed[i] = 0

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {"observation": self._states.copy()}
        for key, value in self._context.items():
            obs[key] = value if key == "text" else value.copy()
        return obs

    def _base_info(self, mask: np.ndarray) -> dict[str, Any]:
        mask = np.asarray(mask, dtype=bool)
        return {
            "task": self._info_task.copy(),
            "_task": mask.copy(),
            "task_id": self.task_ids.copy(),
            "_task_id": mask.copy(),
            "description": self._info_description.copy(),
            "_description": mask.copy(),
            "variation": self._variation.copy(),
            "_variation": mask.copy(),
        }


@checked_keywords(ToyVectorEnv, name="make_vec")
def make_vector_env(
    suite: str = "Toy",
    split: str | None = None,
    num_envs: int = 1,
    max_episode_steps: int = 50,
    vector_strategy: str = "sync",
    autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
    **kwargs: Any,
) -> ToyVectorEnv:
    """The registered ``vector_entry_point``: one sub-env per task of the split (or copies per task).

    ``vector_strategy`` (``"sync"`` or ``"async"``) is accepted for parity with the Meta-World ids and
    validated, but the toy env is always the natively batched :class:`ToyVectorEnv` (one process; it is
    faster than either). Other keyword arguments are those of :class:`ToyVectorEnv`.
    """
    check_vector_strategy(vector_strategy)
    return ToyVectorEnv(
        suite=suite,
        split=split,
        num_envs=num_envs,
        max_episode_steps=max_episode_steps,
        autoreset_mode=autoreset_mode,
        **kwargs,
    )


@functools.cache
def _suite_codes(suite: str) -> np.ndarray:
    """``(skill, colour)`` of every task of a toy suite, indexed by task id."""
    codes = np.array([parse_task(t) for t in get_suite(suite).tasks], dtype=np.int64)
    codes.setflags(write=False)
    return codes


def oracle_action(obs: Mapping[str, Any], suite: str = "Toy") -> np.ndarray:
    """The scripted oracle: a step straight at the task's target, from the state slots and the task id.

    ``obs`` is a single observation or a batch (as a vector env returns it); it needs ``observation``
    and either ``task_id`` or ``one_hot``. Returns float32 actions of shape (2,) or (N, 2).
    """
    state = np.asarray(obs["observation"], dtype=np.float64)
    single = state.ndim == 1
    states = state.reshape(-1, STATE_DIM)
    if "task_id" in obs:
        task_ids = np.asarray(obs["task_id"], dtype=np.int64).reshape(-1)
    elif "one_hot" in obs:
        task_ids = np.asarray(obs["one_hot"]).reshape(len(states), -1).argmax(-1)
    else:
        raise KeyError("oracle_action needs the 'task_id' or 'one_hot' context key in the observation")
    codes = _suite_codes(suite)
    skill, colour = codes[task_ids, 0], codes[task_ids, 1]
    delta = _batch_targets(states, skill, colour) - states[:, 0:2]
    actions = np.clip(delta / STEP_SIZE, -1.0, 1.0).astype(np.float32)
    return actions[0] if single else actions
