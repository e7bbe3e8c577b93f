"""Meta-World v3 tasks as block contextual MDPs. The only module of bcmdp that imports metaworld.

One :class:`MetaWorldBCMDP` serves the tasks of a suite's split, one task per episode; it builds each
task's MuJoCo model the first time the task is used. :func:`make_vector_env` builds one sub-env per task
(Gymnasium's ``vector_entry_point``). Goal variations come from the shipped table of
``scripts/make_variation_table.py`` (Meta-World's own 50 per task), so no env resets 50 times to draw them.
"""

from __future__ import annotations

import atexit
import copy
import ctypes.util
import functools
import os
import pickle
import sys
import warnings
import weakref
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import metaworld  # noqa: F401  (registers Meta-World's own ids too)
import mujoco
import numpy as np
from gymnasium import spaces
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.sawyer_xyz_env import SawyerXYZEnv
from metaworld.types import Task

from bcmdp._errors import RenderingUnavailable, unknown
from bcmdp.context import CONTEXT_KWARGS, TaskContexts
from bcmdp.envs.common import (
    N_VARIATIONS,
    Settings,
    TaskSampler,
    check_action,
    check_goals,
    check_normalize_reward,
    check_reset_options,
    check_vector_strategy,
    checked_keywords,
    env_settings,
    env_tasks,
    fixed_variation,
    goal_seed_after_reset,
    make_reward_normalizer,
    normalizer_state,
    per_task_vector_env,
    requested_variation,
    restore_normalizer,
    sub_env_tasks,
    task_in_suite,
)
from bcmdp.envs.fast_step import FastStepper, supported
from bcmdp.envs.model_cache import load_model
from bcmdp.suites import Suite, get_suite
from bcmdp.tasks import get_task

VARIATION_TABLE = Path(__file__).resolve().parents[1] / "data" / "variations" / "metaworld-v3.npz"
REWARD_VERSIONS = ("v2", "v1")
GOAL_SLICE = slice(36, 39)
_FULL_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
_SIM_EPISODE_ATTRS = (
    "_prev_obs",
    "curr_path_length",
    "_last_stable_obs",
    "_did_see_sim_exception",
    "_target_to_obj_init",  # bin-picking: its reward's margin, set at an episode's first step
)
"""What a Meta-World env changes while stepping besides the physics (restored when unpickling)."""


@functools.cache
def variation_table() -> dict[str, dict[str, np.ndarray]]:
    """The shipped goal variations: ``{env_name: {"rand_vec", "reset_obs", "goal_space"}}``."""
    if not VARIATION_TABLE.exists():
        raise FileNotFoundError(
            f"{VARIATION_TABLE} is missing; regenerate it with `python scripts/make_variation_table.py`"
        )
    table: dict[str, dict[str, np.ndarray]] = {}
    with np.load(VARIATION_TABLE) as data:
        for key in data.files:
            if "/" in key:
                env_name, field = key.split("/")
                table.setdefault(env_name, {})[field] = data[key]
    return table


def state_space(tasks: Iterable[str]) -> spaces.Box:
    """A 39-d Box that contains every observation of these tasks.

    Meta-World declares goal bounds of [0, 0] and clips step observations (not reset ones) to the
    task's ``goal_space``; here the goal bounds are the union of each task's goal space and the goals
    its reset observations show over all 50 variations. A goal coordinate that is one value ``c`` for
    every variation (assembly's goal height, for one) gets the bounds one float32 step either side of
    ``c``: Gymnasium's and Stable-Baselines3's env checkers warn about a Box dimension whose low equals
    its high, and a float32 copy of the space keeps the two apart.
    """
    hand = SawyerXYZEnv._HAND_SPACE
    block_low = np.concatenate([hand.low, [-1.0], np.full(14, -np.inf)])
    block_high = np.concatenate([hand.high, [1.0], np.full(14, np.inf)])
    goal_low, goal_high = np.full(3, np.inf), np.full(3, -np.inf)
    table = variation_table()
    for task in tasks:
        entry = table[get_task(task).env_name]
        goals = entry["reset_obs"][:, GOAL_SLICE]
        goal_low = np.minimum(goal_low, np.minimum(entry["goal_space"][0], goals.min(axis=0)))
        goal_high = np.maximum(goal_high, np.maximum(entry["goal_space"][1], goals.max(axis=0)))
    fixed = goal_low == goal_high
    value = goal_low[fixed].astype(np.float32)
    goal_low[fixed] = np.nextafter(value, np.float32(-np.inf))
    goal_high[fixed] = np.nextafter(value, np.float32(np.inf))
    low = np.concatenate([block_low, block_low, goal_low])
    high = np.concatenate([block_high, block_high, goal_high])
    return spaces.Box(low, high, dtype=np.float64)


_RENDERING: weakref.WeakSet[SawyerXYZEnv] = weakref.WeakSet()
"""Simulators that have rendered and not been closed. The simulators, not the bcmdp envs: a simulator
can outlive its env (Meta-World's envs hold reference cycles, freed only by the garbage collector,
which at interpreter exit runs after the OpenGL modules are gone)."""
_exit_hook = False


def _close_renderers() -> None:
    """Close every renderer still open when Python exits: left to garbage collection at interpreter
    teardown, MuJoCo's EGL and OSMesa contexts print tracebacks (their modules are already gone)."""
    for sim in list(_RENDERING):
        _close_sim(sim)


def _close_sim(sim: SawyerXYZEnv) -> None:
    """Close a simulator and its renderer for good.

    Gymnasium's closed viewers stay alive (Meta-World's envs hold reference cycles), and their
    ``__del__`` (and their OpenGL context's) frees the context again when the garbage collector gets to
    them, at interpreter teardown at the latest, when MuJoCo's OSMesa/EGL module globals are already
    None. They are freed here: that second free is made a no-op."""
    sim.close()
    _RENDERING.discard(sim)
    renderer = getattr(sim, "mujoco_renderer", None)
    for viewer in getattr(renderer, "_viewers", {}).values():
        viewer.free = _already_freed
        context = getattr(viewer, "opengl_context", None)
        if context is not None:
            context.free = _already_freed


def _already_freed() -> None:
    """Stands in for the ``free`` of an OpenGL context closed by :func:`_close_renderers`."""


def _track_renderer(sim: SawyerXYZEnv) -> None:
    """Remember a rendering simulator for :func:`_close_renderers`, registered at exit after the first render:
    MuJoCo's EGL backend registers its own ``eglTerminate`` when it makes its first context, and exit
    handlers run last-registered first, so the renderers close while the display is still there."""
    global _exit_hook
    if not _exit_hook:
        atexit.register(_close_renderers)
        _exit_hook = True
    _RENDERING.add(sim)


def _choose_offscreen_backend() -> None:
    """Pick an OpenGL backend for offscreen rendering when the user has not (``MUJOCO_GL``).

    Without a display, GLFW cannot start; EGL needs a GPU driver; OSMesa (Debian: ``libosmesa6``)
    renders on the CPU anywhere. PyOpenGL reads its platform once, so this runs before the first render.
    """
    if "MUJOCO_GL" in os.environ or os.environ.get("DISPLAY"):
        return
    backend = "osmesa" if ctypes.util.find_library("OSMesa") else "egl"
    os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)


def build_sim(env_cls: type[SawyerXYZEnv], **kwargs: Any) -> SawyerXYZEnv:
    """``env_cls(**kwargs)`` with its MuJoCo model from the compiled-model cache (:mod:`.model_cache`).

    Gymnasium's ``MujocoEnv.__init__`` gets its model and data from ``self._initialize_simulation()``;
    an instance attribute of that name, set before ``__init__`` runs, answers instead of the method.
    """
    sim = env_cls.__new__(env_cls)
    # A simulator without a render mode never renders: its model needs no textures (same physics).
    textures = kwargs.get("render_mode") is not None
    sim._initialize_simulation = functools.partial(_cached_simulation, sim, textures)
    env_cls.__init__(sim, **kwargs)
    del sim._initialize_simulation
    return sim


def _cached_simulation(sim: SawyerXYZEnv, textures: bool) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """What ``MujocoEnv._initialize_simulation`` returns, the model coming from the cache (with its
    textures if ``textures``): the offscreen framebuffer grown (never shrunk) to the render size, and
    fresh data."""
    model = load_model(sim.fullpath, textures=textures)
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, sim.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, sim.height)
    return model, mujoco.MjData(model)


def _rendering_error(err: BaseException) -> RenderingUnavailable:
    backend = os.environ.get("MUJOCO_GL", "unset")
    return RenderingUnavailable(
        f"offscreen rendering could not start (MUJOCO_GL={backend}: {type(err).__name__}: {err}). Rendering "
        "without a display needs an OpenGL library: on Debian or Ubuntu `apt-get install libosmesa6` (CPU "
        "rendering; with MUJOCO_GL unset bcmdp then picks osmesa itself), or a GPU driver with EGL and "
        "MUJOCO_GL=egl; MUJOCO_GL=glfw needs a display"
    )


class MetaWorldBCMDP(gym.Env):
    """A Meta-World suite (or one of its splits) as a single environment, one task per episode.

    Observations are ``Dict(observation=Box(39), **context)`` (see :mod:`bcmdp.context`). Each reset
    chooses the task (``options={"task": name}``, else the seeded task sampler) and its goal variation
    (``options={"variation": i}`` or ``{"variation": {task: i, ...}}``, else ``goals="resample"``:
    uniform over the 50, or ``"fixed"``: :func:`bcmdp.envs.common.fixed_variation` of the goal seed, which
    is the seed of the last ``reset(seed=...)`` unless ``options={"goal_seed": s}`` sets it).
    Episode length is Gymnasium's TimeLimit (``max_episode_steps``, 500 by default); ``terminated`` is
    always False, as in Meta-World.

    ``reward_version`` picks Meta-World's reward functions (``"v2"``, default, or ``"v1"``);
    ``normalize_reward=True`` scales each task's rewards by their running standard deviation as the CARE
    release does (:class:`bcmdp.envs.common.RewardNormalizer`; off by default). ``info["raw_reward"]`` is
    always the simulator's own reward, so returns and success never depend on the normaliser.
    ``embedding_transform`` and the other context keywords: see :class:`bcmdp.context.TaskContexts`.
    ``settings`` (a read-only dict that ``json.dumps`` takes) names everything that decides whether two
    numbers are comparable: reward version, normalisation, goals, context keys, descriptions source and
    hash, embedding model, transform and the served table's hash.
    ``fast_step=True`` (default) steps with :mod:`bcmdp.envs.fast_step`: Meta-World's numbers bit for
    bit at a fraction of the cost (v2 rewards; ``"v1"`` always runs Meta-World's code), so it is not a
    setting; ``fast_step=False`` calls Meta-World's own ``step``.
    """

    metadata = {"render_modes": ["rgb_array", "depth_array"], "render_fps": 80}

    @checked_keywords()
    def __init__(
        self,
        suite: str = "MT10",
        split: str | None = None,
        task: str | None = None,
        task_sampling: str = "round-robin",
        context: str | Iterable[str] | None = None,
        embedding_model: str | None = None,
        descriptions: str | Mapping[str, str] | None = None,
        embedding_cache_dir: str | None = None,
        embedding_transform: str = "none",
        goals: str = "resample",
        reward_version: str = "v2",
        normalize_reward: bool = False,
        render_mode: str | None = None,
        camera_name: str | None = None,
        width: int = 480,
        height: int = 480,
        fast_step: bool = True,
        _contexts: TaskContexts | None = None,
    ) -> None:
        self.suite: Suite = get_suite(suite, task=task)
        self.tasks = env_tasks(self.suite, split, task)
        self.goals = check_goals(goals)
        if reward_version not in REWARD_VERSIONS:
            raise unknown("reward_version", reward_version, REWARD_VERSIONS)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise unknown("render_mode", render_mode, self.metadata["render_modes"])
        if render_mode is not None:
            _choose_offscreen_backend()
        self.reward_version = reward_version
        self.fast_step = fast_step
        self.render_mode = render_mode
        self._render_kwargs = {"camera_name": camera_name, "width": width, "height": height}
        self.sampler = TaskSampler(self.tasks, task_sampling)
        self.contexts = _contexts or TaskContexts(
            self.suite, context, embedding_model, descriptions, embedding_cache_dir, embedding_transform
        )
        self.reward_normalizer = make_reward_normalizer(normalize_reward, self.suite.n_tasks)
        self.settings: Settings = env_settings(
            "metaworld", self.suite, self.contexts, goals, reward_version, normalize_reward
        )
        self.observation_space = self.contexts.observation_space(state_space(self.suite.tasks))
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self._sims: dict[str, SawyerXYZEnv] = {}
        self._steppers: dict[str, FastStepper] = {}
        self._rendered: set[str] = set()  # tasks whose renderer has started
        self._goal_seed: int | None = None
        self.task: str | None = None
        self.task_id: int | None = None
        self.variation: int | None = None

    # -- simulation -------------------------------------------------------------------------------------
    def _sim(self, task: str) -> SawyerXYZEnv:
        sim = self._sims.get(task)
        if sim is None:
            env_cls = ALL_V3_ENVIRONMENTS[get_task(task).env_name]
            sim = build_sim(
                env_cls,
                reward_function_version=self.reward_version,
                render_mode=self.render_mode,
                **self._render_kwargs,
            )
            # Episode length is the TimeLimit's job; Meta-World's own limit would raise past 500 steps.
            sim.max_path_length = sys.maxsize
            self._sims[task] = sim
            env_name = get_task(task).env_name
            # The fast step reproduces the v2 rewards; v1 stays on Meta-World's own code.
            if self.fast_step and self.reward_version == "v2" and supported(env_name):
                self._steppers[task] = FastStepper(env_name, sim.model, sim.data, vars(sim))
        return sim

    def simulator_models(self) -> list[str]:
        """The XML file of each task's simulator, in task order (what :meth:`build_simulators` loads)."""
        # Meta-World's model_name properties read nothing from the instance, only a path constant.
        return [ALL_V3_ENVIRONMENTS[get_task(task).env_name].model_name.fget(None) for task in self.tasks]

    def build_simulators(self) -> None:
        """Build the simulator of every task this env serves now rather than at each task's first reset.

        Safe to call from several threads at once for different envs (the per-task sync vector env does,
        one thread per core, before its first reset).
        """
        for task in self.tasks:
            self._sim(task)

    def _start_episode(self, task: str, variation: int) -> tuple[np.ndarray, dict[str, Any]]:
        """Meta-World's reset of ``task``'s simulator on goal ``variation``."""
        sim = self._sim(task)
        self._set_variation(sim, task, variation)
        state, sim_info = sim.reset()
        stepper = self._steppers.get(task)
        if stepper is not None:
            space = sim.sawyer_observation_space
            stepper.begin_episode(space.low, space.high)
        return state, sim_info

    @staticmethod
    def _set_variation(sim: SawyerXYZEnv, task: str, variation: int) -> None:
        env_name = get_task(task).env_name
        rand_vec = variation_table()[env_name]["rand_vec"][variation]
        data = {"env_cls": type(sim), "rand_vec": rand_vec, "partially_observable": False}
        sim.set_task(Task(env_name=env_name, data=pickle.dumps(data)))

    # -- gymnasium API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = check_reset_options(options, self.suite)  # before anything changes
        super().reset(seed=seed)
        if seed is not None:
            self.sampler.reseed()
        self._goal_seed = goal_seed_after_reset(self._goal_seed, seed, options, self.goals, self.np_random)
        task = options.get("task")
        task = self.sampler.sample(self.np_random) if task is None else task_in_suite(self.suite, task)
        variation = requested_variation(options, task)
        if variation is None:
            variation = (
                int(self.np_random.integers(N_VARIATIONS))
                if self.goals == "resample"
                else fixed_variation(self._goal_seed, self.suite.task_id(task))
            )

        state, sim_info = self._start_episode(task, variation)
        self.task, self.task_id, self.variation = task, self.suite.task_id(task), int(variation)
        info = {**sim_info, **self._task_info()}
        return self.contexts.observation(state, self.task_id), info

    def step(self, action):
        if self.task is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        action = check_action(action, self.action_space.shape)
        stepper = self._steppers.get(self.task)
        state, reward, _, _, sim_info = (stepper or self._sims[self.task]).step(action)
        info = {**sim_info, **self._task_info(), "raw_reward": float(reward)}
        if self.reward_normalizer is not None:
            reward = self.reward_normalizer(self.task_id, float(reward))
        return self.contexts.observation(state, self.task_id), float(reward), False, False, info

    def _task_info(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "task_id": self.task_id,
            "description": self.contexts.descriptions[self.task_id],
            "variation": self.variation,
        }

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to make")
            return None
        if self.task is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        sim = self._sims[self.task]
        if self.task in self._rendered:
            # Each task's simulator has its own OpenGL context and Gymnasium makes one current only when
            # it switches between one renderer's own viewers; with several (tasks, sub-envs) in a process
            # the last one made would stay current and this one would draw with its buffers.
            sim.mujoco_renderer.viewer.make_context_current()
            return sim.render()
        try:  # the first frame creates the OpenGL context, which fails without a usable library
            frame = sim.render()
        except (ImportError, OSError, RuntimeError, AttributeError, mujoco.FatalError) as err:
            raise _rendering_error(err) from err
        self._rendered.add(self.task)
        _track_renderer(sim)
        return frame

    # -- exact resume without pickle: the whole resumable state as plain, JSON-serialisable data ------
    def get_resume_state(self) -> dict[str, Any]:
        """Everything a restored env needs to continue exactly, as plain data: the random state (task
        sampler, goal draws, fixed-goal seed) and the reward normaliser's statistics (None when off).

        With :meth:`set_resume_state` at an episode boundary, a restored env continues exactly; trainers
        store this in safe (non-pickle) checkpoints.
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
        """:meth:`get_resume_state` / :meth:`set_resume_state` as an attribute, so a vector env can set
        each sub-env's state with ``set_attr("resume_state", states)``, in this process or another."""
        return self.get_resume_state()

    @resume_state.setter
    def resume_state(self, state: Mapping[str, Any]) -> None:
        self.set_resume_state(state)

    get_rng_state = get_resume_state  # the earlier names, kept for existing callers
    set_rng_state = set_resume_state

    # -- pickling: Meta-World's own pickle does not restore the physics mid-episode --------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        sims = state.pop("_sims")
        state["_sims"] = {}
        state["_steppers"] = {}
        state["_sim_state"] = None
        if self.task is not None:
            sim = sims[self.task]
            physics = np.empty(mujoco.mj_stateSize(sim.model, _FULL_STATE))
            mujoco.mj_getState(sim.model, sim.data, physics, _FULL_STATE)
            attrs = {k: copy.deepcopy(getattr(sim, k)) for k in _SIM_EPISODE_ATTRS if hasattr(sim, k)}
            state["_sim_state"] = (physics, attrs)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        sim_state = state.pop("_sim_state")
        self.__dict__.update(state)
        if sim_state is not None:
            physics, attrs = sim_state
            self._start_episode(self.task, self.variation)
            sim = self._sims[self.task]
            mujoco.mj_setState(sim.model, sim.data, physics, _FULL_STATE)
            mujoco.mj_forward(sim.model, sim.data)
            mujoco.mj_setState(sim.model, sim.data, physics, _FULL_STATE)
            for key, value in attrs.items():
                setattr(sim, key, value)

    def close(self) -> None:
        for sim in self._sims.values():
            _close_sim(sim)
        self._sims.clear()
        self._steppers.clear()
        self._rendered.clear()


@checked_keywords(MetaWorldBCMDP, name="make_vec")
def make_vector_env(
    suite: str = "MT10",
    split: str | None = None,
    task: str | None = None,
    num_envs: int = 1,
    max_episode_steps: int | None = 500,
    vector_strategy: str = "sync",
    autoreset_mode: str | gym.vector.AutoresetMode = gym.vector.AutoresetMode.NEXT_STEP,
    **env_kwargs: Any,
) -> gym.vector.VectorEnv:
    """One sub-env per task of the split (``num_envs`` a multiple of the task count: copies per task).

    Sub-env ``i`` serves one task; ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i`` (Gymnasium's
    rule), so every sub-env has its own seed stream, and gives every sub-env the goal seed ``s`` (fixed
    goals are one per task per seed). ``vector_strategy`` is ``"sync"`` or ``"async"`` (one process per
    sub-env); either way the result is a per-task vector env
    (:class:`bcmdp.envs.common.SyncPerTaskVectorEnv` or ``AsyncPerTaskVectorEnv``) with ``tasks``,
    ``task_ids`` and ``get_rng_state`` / ``set_rng_state``.
    """
    check_vector_strategy(vector_strategy)
    suite_obj = get_suite(suite, task=task)
    tasks = sub_env_tasks(env_tasks(suite_obj, split, task), num_envs)
    # Validate every keyword (and compute or fetch embeddings) once, here, not in each sub-env.
    contexts = TaskContexts(suite_obj, **{k: env_kwargs.pop(k) for k in CONTEXT_KWARGS if k in env_kwargs})
    env_kwargs.pop("task_sampling", None)  # one task per sub-env: nothing to sample
    check_normalize_reward(env_kwargs.get("normalize_reward", False))
    fns = [
        functools.partial(
            _make_sub_env,
            suite=suite,
            task=t,
            max_episode_steps=max_episode_steps,
            _contexts=contexts,
            **env_kwargs,
        )
        for t in tasks
    ]
    task_ids = [suite_obj.task_id(t) for t in tasks]
    return per_task_vector_env(vector_strategy, fns, tasks, task_ids, autoreset_mode=autoreset_mode)


def _make_sub_env(max_episode_steps: int | None, **kwargs: Any) -> gym.Env:
    env = MetaWorldBCMDP(**kwargs)
    return gym.wrappers.TimeLimit(env, max_episode_steps) if max_episode_steps else env


@functools.cache
def _scripted_policy(env_name: str):
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[env_name]()


def scripted_action(task: str, state: np.ndarray) -> np.ndarray:
    """Meta-World's hand-written policy for ``task`` applied to a 39-d state (an oracle for demos/tests)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Constant.*too high")  # Meta-World's own notice
        action = _scripted_policy(get_task(task).env_name).get_action(state)
    return np.clip(action, -1.0, 1.0).astype(np.float32)
