"""The evaluation protocol: presets, the goal-variation schedule and :func:`evaluate`.

Every task of the split is run for ``episodes_per_task`` episodes of ``max_episode_steps`` steps in one
per-task vector env, all sub-envs in lockstep. An episode is a success if ``info["success"]`` is set at
any of its steps (Meta-World's convention). Goal variations are assigned by :func:`variation_schedule`:
with ``goals="resample"`` each task's 50 variations are covered without replacement (50 episodes cover
each once; fewer take a seeded subset; more cycle through fresh permutations); with ``goals="fixed"``
every episode of a task uses the one variation the seed picks for it (the CARE paper's setting).

Episodes run in worker processes when that pays (``workers``; default: one per core for Meta-World):
the tasks are split into contiguous groups, each worker runs whole episodes of its group's sub-envs in
its own sync vector env and no step crosses a process boundary. Every worker calls the policy on the
whole batch, exactly as a single process would, with its own rows filled in and the others copied from
them; the same calls in the same order give a policy's own rows the same actions (a batched random
generator included), so the record equals the sequential one. This holds for any policy that computes
each row from that row's observation alone, which the built-in and the bundled policies do.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from bcmdp._errors import unknown
from bcmdp.envs.common import (
    N_VARIATIONS,
    as_action_array,
    check_goals,
    check_vector_strategy,
    fixed_variation,
    per_task_vector_env,
    usable_cores,
)
from bcmdp.evaluation.policy import PolicyContext, load_policy
from bcmdp.evaluation.records import EvaluationResult, build_record
from bcmdp.evaluation.video import VideoRecorder
from bcmdp.registration import TOY_EPISODE_STEPS, resolve_id, suite_of

OUT_OF_RANGE = ("clip", "raise")
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
_SCHEDULE_SALT = 0x5EED


@dataclass(frozen=True)
class EvaluationProtocol:
    """A named evaluation setting. ``max_episode_steps`` applies to Meta-World ids; toy ids keep their own
    registered episode length (50 steps) unless ``max_episode_steps`` is overridden explicitly."""

    name: str
    episodes_per_task: int
    """Episodes per task of the split."""
    max_episode_steps: int
    """Episode length on Meta-World ids."""
    goals: str
    """``"resample"``: variations covered without replacement; ``"fixed"``: one per task per seed."""
    summary: str
    """One line on what the preset is for (recorded with the result)."""


PROTOCOLS: dict[str, EvaluationProtocol] = {
    "metaworld": EvaluationProtocol(
        name="metaworld",
        episodes_per_task=50,
        max_episode_steps=500,
        goals="resample",
        summary="Meta-World's own benchmark setting: 500-step episodes, each of a task's 50 goal variations "
        "once",
    ),
    "care": EvaluationProtocol(
        name="care",
        episodes_per_task=5,
        max_episode_steps=150,
        goals="fixed",
        summary="the CARE paper (Sodhani et al. 2021): 150-step episodes, one fixed goal per task per seed, "
        "5 evaluation episodes per task",
    ),
}
DEFAULT_PROTOCOL = "metaworld"


class PolicyError(ValueError):
    """A policy that returned something the env cannot take; the message names the task and the step."""


class PolicyFailure(RuntimeError):
    """The policy itself raised an exception; the message names the step, the episode and the sub-envs'
    tasks, and ``__cause__`` is the policy's own exception (with its traceback)."""


class ActionClippedWarning(UserWarning):
    """Actions outside the action space were clipped into it (``out_of_range="clip"``)."""


def get_protocol(name: str | EvaluationProtocol) -> EvaluationProtocol:
    if isinstance(name, EvaluationProtocol):
        return name
    if name not in PROTOCOLS:
        raise unknown("evaluation protocol", name, PROTOCOLS)
    return PROTOCOLS[name]


def check_settings(
    *,
    protocol: str | EvaluationProtocol = DEFAULT_PROTOCOL,
    episodes_per_task: int | None = None,
    max_episode_steps: int | None = None,
    goals: str | None = None,
    envs_per_task: int = 1,
    vector_strategy: str | None = None,
    out_of_range: str = "clip",
) -> EvaluationProtocol:
    """Check evaluation settings before anything is built (the trainer checks its own with this before
    its first step); returns the protocol preset. Every error names the valid values."""
    preset = get_protocol(protocol)
    if out_of_range not in OUT_OF_RANGE:
        raise unknown("out_of_range", out_of_range, OUT_OF_RANGE)
    if goals is not None:
        check_goals(goals)
    if vector_strategy is not None:
        check_vector_strategy(vector_strategy)
    for name, value in (
        ("episodes_per_task", episodes_per_task),
        ("max_episode_steps", max_episode_steps),
        ("envs_per_task", envs_per_task),
    ):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"{name} must be an int, got {value!r}")
        if value < 1:
            raise ValueError(f"{name} must be at least 1, got {value}")
    return preset


EPISODE_BYTES = 150
"""Memory one episode's results take while an evaluation runs and in its record (measured: 135 bytes
per episode for 60,000 episodes of the toy, arrays and record together)."""


def check_episodes_fit(n_tasks: int, episodes: int, option: str = "episodes_per_task") -> None:
    """Refuse, before anything is built, an evaluation whose per-episode results alone would not fit in
    this machine's memory (a typo such as ``--episodes 1000000000000``); ``option`` names the setting."""
    need = int(n_tasks) * int(episodes) * EPISODE_BYTES
    have = _physical_memory()
    if have is not None and need > have:
        raise ValueError(
            f"{option}={episodes:,} on {n_tasks} tasks would hold about {_size(need)} of results in "
            f"memory, more than this machine's {_size(have)}: evaluate fewer episodes (the metaworld "
            "protocol's 50 cover each goal variation once)"
        )


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):  # not POSIX: no estimate
        return None


def _size(n: int) -> str:
    units = ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")
    value, unit = float(n), 0
    while value >= 1024 and unit < len(units) - 1:
        value, unit = value / 1024, unit + 1
    return f"{value:,.1f} {units[unit]}"


def variation_schedule(task_ids: Any, episodes: int, seed: int, goals: str = "resample") -> np.ndarray:
    """The goal variation of every evaluation episode: an ``(n_tasks, episodes)`` int array.

    Row ``i`` depends only on ``(seed, task_ids[i])``, so a task's schedule is the same whichever split it
    is evaluated in. ``resample``: the first ``episodes`` entries of a chain of seeded permutations of
    ``range(N_VARIATIONS)`` (without replacement within each block of ``N_VARIATIONS``); ``fixed``: the
    variation :func:`bcmdp.envs.common.fixed_variation` gives the task for ``seed``, repeated.
    """
    check_goals(goals)
    task_ids = np.asarray(task_ids, dtype=np.int64).reshape(-1)
    out = np.empty((len(task_ids), episodes), dtype=np.int64)
    blocks = -(-episodes // N_VARIATIONS)
    for row, task_id in enumerate(task_ids):
        if goals == "fixed":
            out[row] = fixed_variation(seed, task_id)
            continue
        rng = np.random.default_rng([int(seed), int(task_id), _SCHEDULE_SALT])
        out[row] = np.concatenate([rng.permutation(N_VARIATIONS) for _ in range(blocks)])[:episodes]
    return out


def _video_workers(workers: int | None, vector_strategy: str | None, family: str, n_tasks: int) -> int:
    """Videos render in the evaluating process: one process with a sync vector env; said when the
    default would have used several workers, refused when workers or async were asked for."""
    if vector_strategy == "async" or (workers is not None and int(workers) > 1):
        raise ValueError(
            "videos are rendered in the evaluating process and need one process with a sync vector env: "
            "leave workers and vector_strategy unset (or workers=1, vector_strategy='sync'), or drop "
            "video_dir"
        )
    if workers is None and _worker_count(None, family, n_tasks, vector_strategy) > 1:
        warnings.warn(
            "recording videos: the evaluation runs in this process rather than in one worker per core; "
            "the record is the same, only slower",
            stacklevel=3,
        )
    return 1


def _worker_count(workers: int | None, family: str, n_tasks: int, vector_strategy: str | None) -> int:
    """How many processes run episodes: ``workers`` if given, else one per core (at most one per task)
    for Meta-World, one for the toy (too fast to gain) or when a vector strategy was chosen explicitly."""
    if workers is not None:
        if int(workers) < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        if int(workers) > 1 and family == "toy":
            raise ValueError(
                f"workers={workers}: the toy family runs in one process (its vector env steps every task at "
                "once in numpy, nothing to split); leave workers unset or pass 1"
            )
        if int(workers) > 1 and vector_strategy == "async":
            raise ValueError(
                "workers > 1 runs a sync vector env in each worker; leave vector_strategy unset (or 'sync') "
                "to use workers, or pass workers=1 for one async vector env"
            )
        return min(int(workers), n_tasks)
    if family != "metaworld" or vector_strategy is not None:
        return 1
    return max(1, min(usable_cores(), n_tasks))


def evaluate(
    policy: Any,
    env_id: str,
    *,
    split: str | None = None,
    episodes_per_task: int | None = None,
    seed: int = 0,
    protocol: str | EvaluationProtocol = DEFAULT_PROTOCOL,
    max_episode_steps: int | None = None,
    goals: str | None = None,
    envs_per_task: int = 1,
    vector_strategy: str | None = None,
    workers: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    out_of_range: str = "clip",
    method: str | None = None,
    progress: bool | Callable[[int, int], None] = False,
    trust_pickle: bool = False,
    policy_options: Mapping[str, str] | None = None,
    video_dir: str | os.PathLike[str] | None = None,
    video_episodes: int = 1,
    step_timeout: float | None = None,
) -> EvaluationResult:
    """Evaluate ``policy`` on every task of ``env_id``'s ``split`` under a protocol; returns the record.

    Args:
        policy: a :class:`~bcmdp.evaluation.policy.Policy` (callable ``obs -> actions``), a Stable-Baselines3
            model, a factory, or a name for :func:`~bcmdp.evaluation.policy.load_policy` (``"random"``,
            ``"oracle"``, ``"module:attribute"``, a model path).
        env_id: a bcmdp id (``"bcmdp/MT10-ZS-v0"``; the ``bcmdp/`` prefix may be left out).
        split: the split to evaluate (default: the id's default split, ``"train"`` for zero-shot ids).
        episodes_per_task, max_episode_steps, goals: override the protocol preset (recorded as overrides).
        seed: seeds the variation schedule, the envs (sub-env ``i`` gets ``seed + i``) and built-in policies.
        protocol: ``"metaworld"`` (default) or ``"care"``, see :data:`PROTOCOLS`.
        envs_per_task: sub-envs per task (episodes run that many at a time; a multiple of rounds is best).
        vector_strategy: ``"sync"`` or ``"async"`` for the vector env (default: sync); giving one
            explicitly means one process unless ``workers`` says otherwise.
        workers: processes running episodes, each a sync vector env over a group of the tasks (default:
            one per core, at most one per task, for Meta-World; 1 for the toy). The record is the same
            for any number; a policy that cannot be pickled runs in one process, with a warning.
        env_kwargs: further keywords for ``gymnasium.make_vec`` (``context``, ``embedding_model``, ...).
        out_of_range: ``"clip"`` (default: clip into the action space, warn once, count them in the record)
            or ``"raise"`` (a :class:`PolicyError`).
        method: the label reports use for this policy (default: the policy's name).
        progress: ``True`` for a tqdm bar on stderr, or a callable ``(episodes done, total)``.
        trust_pickle: let a saved policy file be unpickled (SB3's own loader), which can run code from the
            file; by default an SB3 archive is loaded from its weights and the env's spaces only.
        policy_options: options for the policy loader (e.g. the bundled agents'
            ``allow_new_embeddings``), recorded in the result's ``policy_options``.
        video_dir: write ``<task>-episode<e>.mp4`` of the first ``video_episodes`` episodes of every task
            there (:mod:`bcmdp.evaluation.video`; the ``video`` extra). The record is the same with or
            without videos; rendering runs in this process, so the vector env is sync.
        step_timeout: seconds one call of the policy (or its ``reset``) may take; a call that takes
            longer stops the evaluation with a :class:`PolicyFailure` naming the step (POSIX, from the main
            thread: the alarm signal interrupts the policy's Python code, not a native call that never
            returns). Default: no limit.

    An exception the policy itself raises becomes a :class:`PolicyFailure` naming the step and episode,
    with the policy's exception (and its traceback) as ``__cause__``.
    """
    env_id = resolve_id(env_id)
    _check_step_timeout(step_timeout)
    preset = check_settings(
        protocol=protocol,
        episodes_per_task=episodes_per_task,
        max_episode_steps=max_episode_steps,
        goals=goals,
        envs_per_task=envs_per_task,
        vector_strategy=vector_strategy,
        out_of_range=out_of_range,
    )
    env_kwargs = dict(env_kwargs or {})
    for key in ("split", "max_episode_steps", "goals", "num_envs", "vector_strategy", "autoreset_mode"):
        if key in env_kwargs:
            raise ValueError(f"pass {key!r} to evaluate() itself, not in env_kwargs")
    suite = suite_of(env_id, task=env_kwargs.get("task"))
    split = suite.default_split if split is None else split
    if split not in suite.splits:
        raise unknown(f"split of {env_id}", split, suite.splits)
    toy = suite.family == "toy"

    overrides: dict[str, Any] = {}
    for key, value in (
        ("episodes_per_task", episodes_per_task),
        ("max_episode_steps", max_episode_steps),
        ("goals", goals),
    ):
        if value is not None and value != getattr(preset, key):
            overrides[key] = value
    episodes = int(preset.episodes_per_task if episodes_per_task is None else episodes_per_task)
    if max_episode_steps is not None:
        steps = int(max_episode_steps)
    elif toy:
        steps = TOY_EPISODE_STEPS
    else:
        steps = preset.max_episode_steps
    goals = preset.goals if goals is None else goals
    check_goals(goals)
    if episodes < 1 or steps < 1 or envs_per_task < 1:
        raise ValueError(
            f"episodes_per_task ({episodes}), max_episode_steps ({steps}) and envs_per_task "
            f"({envs_per_task}) must all be at least 1"
        )

    tasks = suite.split(split)
    task_ids = [suite.task_id(t) for t in tasks]
    n_tasks = len(tasks)
    check_episodes_fit(n_tasks, episodes)
    if video_dir is not None:  # videos render in this process: one sync vector env
        workers = _video_workers(workers, vector_strategy, suite.family, n_tasks)
    n_workers = _worker_count(workers, suite.family, n_tasks, vector_strategy)
    strategy = vector_strategy or "sync"
    make_kwargs = {
        "split": split,
        "max_episode_steps": steps,
        "goals": goals,
        "vector_strategy": strategy,
        **env_kwargs,
    }
    if envs_per_task > 1:
        make_kwargs["num_envs"] = n_tasks * envs_per_task
    episode_plan = _EpisodePlan(
        tasks=tuple(tasks),
        task_ids=tuple(task_ids),
        episodes=episodes,
        steps=steps,
        goals=goals,
        seed=int(seed),
        copies=envs_per_task,
        out_of_range=out_of_range,
        make_kwargs=make_kwargs,
        trust_pickle=bool(trust_pickle),
        policy_options={str(k): str(v) for k, v in (policy_options or {}).items()},
        step_timeout=None if step_timeout is None else float(step_timeout),
    )

    # Sub-envs build their simulators on first reset, so this env is cheap: it gives the policy its
    # context (the policy is loaded here even when workers run it, so a bad spec fails at once) and it
    # runs the episodes when they stay in this process.
    render: dict[str, Any] = {} if video_dir is None else {"render_mode": "rgb_array"}  # not in the record
    envs = gym.make_vec(env_id, autoreset_mode=gym.vector.AutoresetMode.DISABLED, **make_kwargs, **render)
    recorder = None
    try:
        if video_dir is not None:
            recorder = VideoRecorder(video_dir, envs, video_episodes)
        settings = dict(envs.settings)  # type: ignore[attr-defined]
        context = _policy_context(envs, env_id, episode_plan)
        policy_name = policy if isinstance(policy, str) else _object_name(policy)
        loaded = load_policy(policy, context)
        job = _worker_job(env_id, policy, episode_plan) if n_workers > 1 else None
        run = None if job is None else _run_in_workers(job, n_workers, envs_per_task, episode_plan, progress)
        if run is None:  # one process: asked for, or the policy cannot reach the workers (said in a warning)
            n_workers = 1
            run = _run(loaded, envs, episode_plan, progress=progress, recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
        envs.close()
    run["workers"] = n_workers

    protocol_section = {
        "name": preset.name,
        "summary": preset.summary,
        "preset": {k: v for k, v in asdict(preset).items() if k not in ("name", "summary")},
        "overrides": overrides,
        "episodes_per_task": episodes,
        "max_episode_steps": steps,
        "goals": goals,
        "success": "any step",
        "variation_coverage": "without replacement" if goals == "resample" else "one per task per seed",
        "out_of_range": out_of_range,
        "envs_per_task": envs_per_task,
    }
    return build_record(
        method=method or policy_name,
        policy=policy_name,
        env_id=env_id,
        split=split,
        seed=int(seed),
        protocol=protocol_section,
        env_kwargs=make_kwargs,
        embedding_model=env_kwargs.get("embedding_model"),
        embedding_transform=env_kwargs.get("embedding_transform", "none"),
        env_settings=settings,
        tasks=tasks,
        task_ids=task_ids,
        outcome=run,
        policy_options=context.options,
    )


def _object_name(obj: Any) -> str:
    module = getattr(obj, "__module__", None) or type(obj).__module__
    name = getattr(obj, "__qualname__", None) or type(obj).__qualname__
    return f"{module}:{name}"


def _progress_bar(progress: Any, total: int) -> tuple[Callable[[int], object], Callable[[], object]]:
    """``(advance(n), close())`` for ``progress`` (False, True for tqdm, or a callable)."""
    if callable(progress) and progress is not True:
        done = [0]

        def advance(n: int) -> None:
            done[0] += n
            progress(done[0], total)

        return advance, lambda: None
    if progress:
        try:
            from tqdm.auto import tqdm
        except ImportError:  # tqdm is in the eval extra; without it, no bar
            return lambda n: None, lambda: None
        bar = tqdm(total=total, unit="episode", desc="evaluating", file=sys.stderr, dynamic_ncols=True)
        return bar.update, bar.close
    return lambda n: None, lambda: None


@dataclass(frozen=True)
class _EpisodePlan:
    """What an evaluation runs, whichever process runs it."""

    tasks: tuple[str, ...]
    task_ids: tuple[int, ...]
    episodes: int
    steps: int
    goals: str
    seed: int
    copies: int
    out_of_range: str
    make_kwargs: Mapping[str, Any]
    """The keywords of ``gymnasium.make_vec`` (given to the policy loader as ``env_kwargs``)."""
    trust_pickle: bool
    policy_options: Mapping[str, str]
    step_timeout: float | None = None
    """Seconds a policy call may take (None: no limit)."""


def _policy_context(envs: gym.vector.VectorEnv, env_id: str, plan: _EpisodePlan) -> PolicyContext:
    """What the policy loader is told: the spaces, the sub-envs' tasks (bcmdp's vector envs carry
    ``.tasks``, both env families; see bcmdp.envs.common) and the plan's seed, env keywords and options."""
    return PolicyContext(
        observation_space=envs.single_observation_space,
        action_space=envs.single_action_space,
        env_id=env_id,
        tasks=tuple(envs.tasks),  # type: ignore[attr-defined]
        seed=plan.seed,
        env_kwargs=dict(plan.make_kwargs),
        trust_pickle=plan.trust_pickle,
        options=dict(plan.policy_options),
    )


def _sub_vector_env(envs: Any, rows: np.ndarray) -> gym.vector.VectorEnv:
    """A sync per-task vector env over the sub-envs ``rows`` of ``envs`` (a sync per-task vector env:
    the same env objects)."""
    chosen = [envs.envs[i] for i in rows]
    return per_task_vector_env(
        "sync",
        [lambda env=env: env for env in chosen],
        [envs.tasks[i] for i in rows],
        envs.task_ids[rows],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )


def _whole_batch(obs: Any, fill: np.ndarray) -> Any:
    """``obs`` of some sub-envs spread to the whole batch: row ``i`` is ``obs`` row ``fill[i]``."""
    if isinstance(obs, Mapping):
        return {k: _whole_batch(v, fill) for k, v in obs.items()}
    if isinstance(obs, np.ndarray):
        return obs[fill]
    return type(obs)(obs[i] for i in fill)  # a tuple of texts


def _run(
    policy: Any,
    envs: gym.vector.VectorEnv,
    plan: _EpisodePlan,
    *,
    progress: Any,
    rows: np.ndarray | None = None,
    recorder: VideoRecorder | None = None,
) -> dict[str, Any]:
    """Run the plan's episodes on the sub-envs ``rows`` of ``envs`` (default: all), filming them with
    ``recorder`` if given (one process only: ``rows`` None).

    The policy always sees the whole batch, in the order of ``envs``; with ``rows`` given, the rows of
    the other sub-envs are copies of this process's first row and their actions are dropped.
    """
    tasks, copies, episodes, steps = plan.tasks, plan.copies, plan.episodes, plan.steps
    n_tasks = len(tasks)
    n = envs.num_envs
    sub_tasks = tuple(envs.tasks)  # type: ignore[attr-defined]
    if n != n_tasks * copies or any(sub_tasks[i * copies] != t for i, t in enumerate(tasks)):
        raise RuntimeError(f"the vector env's sub-envs {sub_tasks} do not match the split's tasks {tasks}")
    own = np.arange(n) if rows is None else np.asarray(rows)
    runner = envs if rows is None else _sub_vector_env(envs, own)
    fill = np.zeros(n, dtype=np.int64)
    fill[own] = np.arange(len(own))
    row = np.repeat(np.arange(n_tasks), copies)  # sub-env -> task row
    copy = np.tile(np.arange(copies), n_tasks)  # sub-env -> copy index
    schedule = variation_schedule(plan.task_ids, episodes, plan.seed, plan.goals)
    action_space = envs.single_action_space
    if not isinstance(action_space, gym.spaces.Box):
        raise TypeError(f"the evaluation needs a Box action space; {envs.spec} has {action_space}")
    shape = (n, *action_space.shape)
    low, high = action_space.low, action_space.high

    successes = np.zeros((n_tasks, episodes), dtype=bool)
    returns = np.zeros((n_tasks, episodes))
    lengths = np.zeros((n_tasks, episodes), dtype=np.int64)
    clipped = np.zeros(n_tasks, dtype=np.int64)
    clip_warning = None
    rounds = -(-episodes // copies)
    advance, close_bar = _progress_bar(progress, n_tasks * episodes)
    env_steps = 0
    start = time.perf_counter()
    try:
        for r in range(rounds):
            episode = r * copies + copy  # episode index of each sub-env this round
            valid = episode < episodes  # extra sub-envs of the last round run but are not counted
            ep = np.minimum(episode, episodes - 1)
            wanted = schedule[row, ep]
            obs = info = None
            # A full reset gives every sub-env copy 0's variations (and the seeds, in round 0: sub-env i
            # gets seed + i, every one the goal seed); copy j > 0 is then reset again alone, since
            # {task: variation} cannot tell copies of one task apart.
            for j in range(copies):
                options: dict[str, Any] = {
                    "variation": {tasks[k]: int(wanted[k * copies + j]) for k in range(n_tasks)}
                }
                seeds = None
                if r == 0 and j == 0:
                    seeds = [plan.seed + int(i) for i in own]
                    options["goal_seed"] = plan.seed
                if j > 0:
                    options["reset_mask"] = copy[own] == j
                obs, info = runner.reset(seed=seeds, options=options)  # type: ignore[arg-type]
                if "variation" in info:
                    got = np.asarray(info["variation"])
                    mask = copy[own] == j
                    if not np.array_equal(got[mask], wanted[own][mask]):
                        raise RuntimeError(
                            f"the env ignored options['variation']: asked for {wanted[own][mask].tolist()}, "
                            f"got {got[mask].tolist()}"
                        )
            if hasattr(policy, "reset"):
                _call_policy(policy.reset, np.ones(n, dtype=bool), "reset(mask)", 0, r, plan, sub_tasks)
            ret = np.zeros(len(own))
            hit = np.zeros(len(own), dtype=bool)
            length = np.zeros(len(own), dtype=np.int64)
            if recorder is not None:  # only in one process (rows is None)
                recorder.start(episode, valid, steps)
            for t in range(steps):
                batch = obs if rows is None else _whole_batch(obs, fill)
                raw = _call_policy(policy, batch, "__call__(obs)", t, r, plan, sub_tasks)
                actions = _check_actions(raw, shape, sub_tasks, t, r, copies, own)[own]
                outside = (actions < low) | (actions > high)
                if outside.any():
                    bad = outside.reshape(len(own), -1).any(axis=1)
                    first = int(np.flatnonzero(bad)[0])
                    message = (
                        f"policy action {actions[first].tolist()} for task {sub_tasks[own[first]]!r} at step "
                        f"{t} is outside the action space [{low.min()}, {high.max()}]"
                    )
                    if plan.out_of_range == "raise":
                        raise PolicyError(message + " (out_of_range='raise'; use 'clip' to clip instead)")
                    if clip_warning is None:
                        clip_warning = (
                            message + "; clipped into it (counted in the record's 'clipped_actions'; pass "
                            "out_of_range='raise' to fail instead)"
                        )
                        if rows is None:
                            warnings.warn(clip_warning, ActionClippedWarning, stacklevel=3)
                    np.add.at(clipped, row[own][bad & valid[own]], 1)
                    actions = np.clip(actions, low.astype(actions.dtype), high.astype(actions.dtype))
                # in the policy's own float dtype: Meta-World's step computes in it (float64 and float32
                # actions give different trajectories)
                obs, _, terminated, truncated, info = runner.step(actions)
                env_steps += len(own)
                ret += info["raw_reward"]  # the simulator's reward, whether or not the env normalises
                length += 1
                hit |= np.asarray(info["success"], dtype=np.float64) > 0
                if recorder is not None:
                    recorder.step(t + 1, hit)
                done = np.asarray(terminated) | np.asarray(truncated)
                if t < steps - 1 and done.any():
                    i = int(own[np.flatnonzero(done)[0]])
                    raise RuntimeError(
                        f"task {sub_tasks[i]!r} ended its episode at step {t + 1} of {steps}; evaluation "
                        "runs every sub-env in lockstep and needs episodes that end by the time limit"
                    )
            if recorder is not None:
                recorder.finish()
            counted = valid[own]
            rows_, eps = row[own][counted], episode[own][counted]
            successes[rows_, eps] = hit[counted]
            returns[rows_, eps] = ret[counted]
            lengths[rows_, eps] = length[counted]
            advance(int(counted.sum()))
    finally:
        close_bar()
    return {
        "successes": successes,
        "returns": returns,
        "lengths": lengths,
        "variations": schedule,
        "clipped": clipped,
        "env_steps": env_steps,
        "wall_s": time.perf_counter() - start,
        "task_rows": np.unique(row[own]),
        "clip_warning": clip_warning,
    }


def _call_policy(
    fn: Callable[[Any], Any],
    arg: Any,
    what: str,
    step: int,
    round_: int,
    plan: _EpisodePlan,
    tasks: tuple[str, ...],
) -> Any:
    """``fn(arg)``; an exception from the policy's own code (``SystemExit`` included: a policy does not end
    the program), or a call longer than the plan's ``step_timeout``, becomes a :class:`PolicyFailure` that
    says when it happened (the original, with its traceback, is the ``__cause__``)."""
    try:
        with _deadline(plan.step_timeout):
            return fn(arg)
    except (KeyboardInterrupt, PolicyFailure):
        raise
    except (Exception, SystemExit, _StepTimeout) as err:
        shown = ", ".join(repr(t) for t in tasks[:4]) + (", ..." if len(tasks) > 4 else "")
        first = round_ * plan.copies
        episodes = f"episode {first}" if plan.copies == 1 else f"episodes {first}-{first + plan.copies - 1}"
        if isinstance(err, _StepTimeout):
            happened = f"did not return within the step timeout of {plan.step_timeout:g} s"
        else:
            happened = f"raised {type(err).__name__}"
        if isinstance(err, SystemExit):
            detail = f" (exit status {err.code!r}): a policy returns actions, it does not end the program"
        else:
            detail = f": {err}" if str(err) else ""
        raise PolicyFailure(
            f"the policy {happened} in {what} at step {step} of {episodes} (one call for the {len(tasks)} "
            f"sub-envs, tasks {shown}){detail}"
        ) from err


class _StepTimeout(BaseException):
    """A policy call ran past the step timeout (a ``BaseException``, so that the policy's own ``except
    Exception`` does not swallow it)."""

    def __str__(self) -> str:
        return ""


def _check_step_timeout(seconds: float | None) -> None:
    if seconds is None:
        return
    if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not seconds > 0:
        raise ValueError(f"step_timeout must be a positive number of seconds, got {seconds!r}")
    if not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        raise ValueError(
            "step_timeout needs the alarm signal, which only a POSIX system's main thread has: call "
            "evaluate() from the main thread, or leave step_timeout unset"
        )


@contextlib.contextmanager
def _deadline(seconds: float | None) -> Iterator[None]:
    """Raise :class:`_StepTimeout` in the block when it runs longer than ``seconds`` (None: no limit)."""
    if seconds is None:
        yield
        return

    def expire(signum: int, frame: Any) -> None:
        raise _StepTimeout

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# -- worker processes -----------------------------------------------------------------------------------
@dataclass
class _WorkerJob:
    env_id: str
    policy: bytes
    """The policy spec as given to evaluate() (a name, a factory or an object), pickled."""
    plan: _EpisodePlan
    """What to run, the env's keywords included (``plan.make_kwargs``)."""


def _worker_job(env_id: str, policy: Any, plan: _EpisodePlan) -> _WorkerJob | None:
    """The job for the workers, or None (with a warning) when the policy cannot be sent to them."""
    try:
        payload = pickle.dumps(policy)
    except Exception as err:  # anything pickle refuses: lambdas, local classes, open handles, ...
        warnings.warn(
            f"the policy cannot be pickled for worker processes ({type(err).__name__}: {err}); evaluating "
            "in one process. Pass a policy name or an importable factory ('module:attribute') to use "
            "several cores, or workers=1 to silence this.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    return _WorkerJob(env_id, payload, plan)


def _task_groups(n_tasks: int, n_workers: int) -> list[np.ndarray]:
    """Contiguous groups of task rows, as even as possible."""
    return [g for g in np.array_split(np.arange(n_tasks), n_workers) if len(g)]


def _run_in_workers(
    job: _WorkerJob, n_workers: int, copies: int, plan: _EpisodePlan, progress: Any
) -> dict[str, Any] | None:
    """Run the plan in ``n_workers`` spawned processes and merge their outcomes; None if the workers
    could not load the policy (then the caller runs it in one process, after a warning)."""
    context = multiprocessing.get_context("spawn")  # fresh interpreters: safe with threads (torch) and
    messages = context.Queue()  # the same on every platform
    groups = _task_groups(len(plan.tasks), n_workers)
    processes = []
    with _one_thread_each():
        for index, group in enumerate(groups):
            rows = (group[:, None] * copies + np.arange(copies)).reshape(-1)
            process = context.Process(target=_worker_main, args=(index, job, rows, messages), daemon=True)
            process.start()
            processes.append(process)
    advance, close_bar = _progress_bar(progress, len(plan.tasks) * plan.episodes)
    reported = [0] * len(processes)  # episodes each worker has said it finished
    outcomes: dict[int, dict[str, Any]] = {}
    started: set[int] = set()
    start = time.perf_counter()
    try:
        while len(outcomes) < len(processes):
            try:
                kind, index, payload = messages.get(timeout=1.0)
            except Exception:  # queue.Empty: check that every worker is still alive
                dead = [i for i, p in enumerate(processes) if not p.is_alive() and i not in outcomes]
                if dead:
                    i = dead[0]
                    tasks = [plan.tasks[k] for k in groups[i]]
                    raise WorkerDied(_worker_death(i, tasks, processes[i].exitcode, i in started)) from None
                continue
            if kind == "started":
                started.add(index)
            elif kind == "progress":
                advance(payload - reported[index])
                reported[index] = payload
            elif kind == "done":
                outcomes[index] = payload
            elif kind == "setup":
                warnings.warn(
                    f"the evaluation workers could not load the policy ({payload}); evaluating in one "
                    "process. Pass workers=1 to silence this.",
                    RuntimeWarning,
                    stacklevel=3,
                )
                return None
            else:  # "error": what went wrong while running, as the sequential run would have raised it
                raise payload
    finally:
        close_bar()
        for process in processes:
            if process.is_alive():
                process.terminate()
            process.join()
    return _merge(list(outcomes.values()), time.perf_counter() - start)


class WorkerDied(PolicyFailure):
    """An evaluation worker process ended without a result (it crashed, or something in it called exit);
    the message says how it ended and what to do."""


def _worker_death(index: int, tasks: list[str], exitcode: int | None, started: bool) -> str:
    """Why worker ``index`` (running ``tasks``) ended without a result, from its exit code and whether it
    had started (imported the caller's script and begun its work), and the fix."""
    shown = ", ".join(tasks[:3]) + (", ..." if len(tasks) > 3 else "")
    where = f"evaluation worker {index} (tasks {shown})"
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return (
            f"{where} was killed by {name} before it finished: a crash in native code (the policy, torch, "
            "MuJoCo) or the system's out-of-memory killer; evaluate with workers=1 to see it in this process "
            "(python -X faulthandler shows where a crash happens)"
        )
    if not started:
        return (
            f"{where} exited with status {exitcode} while starting: a script that calls evaluate() with "
            'workers needs an `if __name__ == "__main__":` guard (each worker imports the script; the '
            "worker's own error is above), or pass workers=1"
        )
    return (
        f"{where} exited with status {exitcode} before it finished: something in it (the policy, or a "
        "library it calls) ended the process; evaluate with workers=1 to see it in this process"
    )


@contextlib.contextmanager
def _one_thread_each() -> Iterator[None]:
    """Start workers with one BLAS/OpenMP thread each (unless set): the workers are the parallelism."""
    added = [k for k in _THREAD_VARIABLES if k not in os.environ]
    os.environ.update({k: "1" for k in added})
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _merge(outcomes: list[dict[str, Any]], wall_s: float) -> dict[str, Any]:
    merged = {k: outcomes[0][k].copy() for k in ("successes", "returns", "lengths", "clipped")}
    for outcome in outcomes[1:]:
        rows = outcome["task_rows"]
        for key in merged:
            merged[key][rows] = outcome[key][rows]
    warning = next((o["clip_warning"] for o in outcomes if o["clip_warning"]), None)
    if warning:
        warnings.warn(warning, ActionClippedWarning, stacklevel=4)
    return {
        **merged,
        "variations": outcomes[0]["variations"],
        "env_steps": sum(o["env_steps"] for o in outcomes),
        "wall_s": wall_s,
    }


def _worker_main(index: int, job: _WorkerJob, rows: np.ndarray, messages: Any) -> None:
    """One worker: build the env, load the policy, run the episodes of ``rows``, send the outcome."""
    messages.put(("started", index, None))
    try:
        spec = pickle.loads(job.policy)
        envs = gym.make_vec(
            job.env_id, autoreset_mode=gym.vector.AutoresetMode.DISABLED, **job.plan.make_kwargs
        )
        policy = load_policy(spec, _policy_context(envs, job.env_id, job.plan))
    except Exception as err:
        messages.put(("setup", index, f"{type(err).__name__}: {err}"))
        return
    try:
        def report(done: int, total: int) -> None:  # each finished round of this worker's episodes
            messages.put(("progress", index, done))

        outcome = _run(policy, envs, job.plan, progress=report, rows=rows)
        messages.put(("done", index, outcome))
    except Exception as err:
        try:
            pickle.dumps(err)
        except Exception:
            err = RuntimeError(f"evaluation worker {index} failed:\n{traceback.format_exc()}")
        messages.put(("error", index, err))
    finally:
        envs.close()


def _check_actions(
    actions: Any,
    shape: tuple[int, ...],
    tasks: tuple[str, ...],
    step: int,
    round_: int,
    copies: int,
    rows: np.ndarray,
) -> np.ndarray:
    """The policy's output as a float array of ``shape`` in its own float dtype (other numbers as float64,
    :func:`bcmdp.envs.common.as_action_array`), or a :class:`PolicyError` saying what is wrong."""
    try:
        arr = as_action_array(actions)
    except (TypeError, ValueError) as err:
        raise PolicyError(
            f"policy returned {type(actions).__name__} at step {step}, which is not an array of numbers "
            f"({err}); return an array of shape {shape} (one row per sub-env)"
        ) from None
    if arr.shape != shape:
        raise PolicyError(
            f"policy returned actions of shape {arr.shape} at step {step} (every task: {', '.join(tasks[:4])}"
            f"{', ...' if len(tasks) > 4 else ''}); expected {shape}: one row per sub-env, in the order of "
            "obs['task_id']"
        )
    finite = np.ones(shape[0], dtype=bool)
    finite[rows] = np.isfinite(arr[rows]).reshape(len(rows), -1).all(axis=1)  # other rows are copies
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        episode = round_ * copies + (i % copies)
        raise PolicyError(
            f"policy returned a non-finite action {arr[i].tolist()} for task {tasks[i]!r} at step {step} of "
            f"episode {episode}; check the policy for NaN or inf"
        )
    return arr
