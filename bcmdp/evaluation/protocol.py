"""The evaluation protocol: presets, the goal-variation schedule and :func:`evaluate`.

Every task of the split is run for ``episodes_per_task`` episodes of ``max_episode_steps`` steps in one
per-task vector env, all sub-envs in lockstep. An episode is a success if ``info["success"]`` is set at
any of its steps (Meta-World's convention). Goal variations are assigned by :func:`variation_schedule`:
with ``goals="resample"`` each task's 50 variations are covered without replacement (50 episodes cover
each once; fewer take a seeded subset; more cycle through fresh permutations); with ``goals="fixed"``
every episode of a task uses the one variation the seed picks for it (the CARE paper's setting).
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from bcmdp._errors import unknown
from bcmdp.envs.common import N_VARIATIONS, check_goals, check_vector_strategy, fixed_variation
from bcmdp.evaluation.policy import PolicyContext, load_policy
from bcmdp.evaluation.records import EvaluationResult, build_record
from bcmdp.evaluation.video import VideoRecorder
from bcmdp.registration import TOY_EPISODE_STEPS, resolve_id, suite_of

OUT_OF_RANGE = ("clip", "raise")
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


def variation_schedule(
    task_ids: Any, episodes: int, seed: int, goals: str = "resample"
) -> np.ndarray:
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


def _default_strategy(family: str, n_envs: int) -> str:
    """Async (a process per sub-env) for Meta-World when there is more than one core to use."""
    return "async" if family == "metaworld" and n_envs > 1 and (os.cpu_count() or 1) > 1 else "sync"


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
    env_kwargs: Mapping[str, Any] | None = None,
    out_of_range: str = "clip",
    method: str | None = None,
    progress: bool | Callable[[int, int], None] = False,
    trust_pickle: bool = False,
    policy_options: Mapping[str, str] | None = None,
    video_dir: str | os.PathLike[str] | None = None,
    video_episodes: int = 1,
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
        vector_strategy: ``"sync"`` or ``"async"`` (default: async for Meta-World on a multi-core machine).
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

    An exception the policy itself raises becomes a :class:`PolicyFailure` naming the step and episode,
    with the policy's exception (and its traceback) as ``__cause__``.
    """
    env_id = resolve_id(env_id)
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
    strategy = vector_strategy or _default_strategy(suite.family, n_tasks * envs_per_task)
    if video_dir is not None:
        strategy = _video_strategy(vector_strategy, strategy)
    make_kwargs = {
        "split": split,
        "max_episode_steps": steps,
        "goals": goals,
        "vector_strategy": strategy,
        **env_kwargs,
    }
    if envs_per_task > 1:
        make_kwargs["num_envs"] = n_tasks * envs_per_task

    render: dict[str, Any] = {} if video_dir is None else {"render_mode": "rgb_array"}  # not in the record
    envs = gym.make_vec(env_id, autoreset_mode=gym.vector.AutoresetMode.DISABLED, **make_kwargs, **render)
    recorder = None
    try:
        if video_dir is not None:
            recorder = VideoRecorder(video_dir, envs, video_episodes)
        # bcmdp's vector envs carry .tasks and .settings (both env families; see bcmdp.envs.common)
        sub_tasks = tuple(envs.tasks)  # type: ignore[attr-defined]
        settings = dict(envs.settings)  # type: ignore[attr-defined]
        context = PolicyContext(
            observation_space=envs.single_observation_space,
            action_space=envs.single_action_space,
            env_id=env_id,
            tasks=sub_tasks,
            seed=int(seed),
            env_kwargs=dict(make_kwargs),
            trust_pickle=bool(trust_pickle),
            options={str(k): str(v) for k, v in (policy_options or {}).items()},
        )
        policy_name = policy if isinstance(policy, str) else _object_name(policy)
        policy = load_policy(policy, context)
        run = _run(
            policy,
            envs,
            tasks=tasks,
            task_ids=task_ids,
            episodes=episodes,
            steps=steps,
            goals=goals,
            seed=int(seed),
            copies=envs_per_task,
            out_of_range=out_of_range,
            progress=progress,
            recorder=recorder,
        )
    finally:
        if recorder is not None:
            recorder.close()
        envs.close()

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


def _video_strategy(asked: str | None, default: str) -> str:
    """Videos render in this process: a sync vector env, said when the default would have been async."""
    if asked == "async":
        raise ValueError(
            "videos are rendered in the evaluating process and need vector_strategy='sync' (or unset); "
            "drop video_dir to evaluate with one process per sub-env"
        )
    if default == "async":
        warnings.warn(
            "recording videos: the evaluation runs its sub-envs in this process (a sync vector env) rather "
            "than one process per sub-env; the record is the same, only slower",
            stacklevel=3,
        )
    return "sync"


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


def _run(
    policy: Any,
    envs: gym.vector.VectorEnv,
    *,
    tasks: tuple[str, ...],
    task_ids: list[int],
    episodes: int,
    steps: int,
    goals: str,
    seed: int,
    copies: int,
    out_of_range: str,
    progress: Any,
    recorder: VideoRecorder | None = None,
) -> dict[str, Any]:
    n_tasks = len(tasks)
    n = envs.num_envs
    sub_tasks = tuple(envs.tasks)  # type: ignore[attr-defined]
    if n != n_tasks * copies or any(sub_tasks[i * copies] != t for i, t in enumerate(tasks)):
        raise RuntimeError(f"the vector env's sub-envs {sub_tasks} do not match the split's tasks {tasks}")
    row = np.repeat(np.arange(n_tasks), copies)  # sub-env -> task row
    copy = np.tile(np.arange(copies), n_tasks)  # sub-env -> copy index
    schedule = variation_schedule(task_ids, episodes, seed, goals)
    action_space = envs.single_action_space
    if not isinstance(action_space, gym.spaces.Box):
        raise TypeError(f"the evaluation needs a Box action space; {envs.spec} has {action_space}")
    shape = (n, *action_space.shape)
    low, high = action_space.low, action_space.high

    successes = np.zeros((n_tasks, episodes), dtype=bool)
    returns = np.zeros((n_tasks, episodes))
    lengths = np.zeros((n_tasks, episodes), dtype=np.int64)
    clipped = np.zeros(n_tasks, dtype=np.int64)
    warned = False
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
            # A full reset gives every sub-env copy 0's variations (and the seed, in round 0); copy j > 0 is
            # then reset again alone, since {task: variation} cannot tell copies of one task apart.
            for j in range(copies):
                options: dict[str, Any] = {
                    "variation": {tasks[k]: int(wanted[k * copies + j]) for k in range(n_tasks)}
                }
                if j > 0:
                    options["reset_mask"] = copy == j
                obs, info = envs.reset(seed=seed if r == 0 and j == 0 else None, options=options)
                if "variation" in info:
                    got = np.asarray(info["variation"])
                    mask = copy == j
                    if not np.array_equal(got[mask], wanted[mask]):
                        raise RuntimeError(
                            f"the env ignored options['variation']: asked for {wanted[mask].tolist()}, got "
                            f"{got[mask].tolist()}"
                        )
            if hasattr(policy, "reset"):
                _call_policy(policy.reset, np.ones(n, dtype=bool), "reset(mask)", 0, r, copies, sub_tasks)
            ret = np.zeros(n)
            hit = np.zeros(n, dtype=bool)
            length = np.zeros(n, dtype=np.int64)
            if recorder is not None:
                recorder.start(episode, valid, steps)
            for t in range(steps):
                raw = _call_policy(policy, obs, "__call__(obs)", t, r, copies, sub_tasks)
                actions = _check_actions(raw, shape, sub_tasks, t, r, copies)
                outside = (actions < low) | (actions > high)
                if outside.any():
                    bad = outside.reshape(n, -1).any(axis=1)
                    first = int(np.flatnonzero(bad)[0])
                    message = (
                        f"policy action {actions[first].tolist()} for task {sub_tasks[first]!r} at step {t} "
                        f"is outside the action space [{low.min()}, {high.max()}]"
                    )
                    if out_of_range == "raise":
                        raise PolicyError(message + " (out_of_range='raise'; use 'clip' to clip instead)")
                    if not warned:
                        warnings.warn(
                            message + "; clipped into it (counted in the record's 'clipped_actions'; pass "
                            "out_of_range='raise' to fail instead)",
                            ActionClippedWarning,
                            stacklevel=3,
                        )
                        warned = True
                    np.add.at(clipped, row[bad & valid], 1)
                    actions = np.clip(actions, low, high)
                obs, _, terminated, truncated, info = envs.step(actions.astype(action_space.dtype))
                env_steps += n
                ret += info["raw_reward"]  # the simulator's reward, whether or not the env normalises
                length += 1
                hit |= np.asarray(info["success"], dtype=np.float64) > 0
                if recorder is not None:
                    recorder.step(t + 1, hit)
                done = np.asarray(terminated) | np.asarray(truncated)
                if t < steps - 1 and done.any():
                    i = int(np.flatnonzero(done)[0])
                    raise RuntimeError(
                        f"task {sub_tasks[i]!r} ended its episode at step {t + 1} of {steps}; evaluation "
                        "runs every sub-env in lockstep and needs episodes that end by the time limit"
                    )
            if recorder is not None:
                recorder.finish()
            rows, eps = row[valid], episode[valid]
            successes[rows, eps] = hit[valid]
            returns[rows, eps] = ret[valid]
            lengths[rows, eps] = length[valid]
            advance(int(valid.sum()))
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
    }


def _call_policy(
    fn: Callable[[Any], Any], arg: Any, what: str, step: int, round_: int, copies: int, tasks: tuple[str, ...]
) -> Any:
    """``fn(arg)``; an exception from the policy's own code becomes a :class:`PolicyFailure` that says when
    it happened (the original, with its traceback, is the ``__cause__``)."""
    try:
        return fn(arg)
    except (KeyboardInterrupt, PolicyFailure):
        raise
    except Exception as err:
        shown = ", ".join(repr(t) for t in tasks[:4]) + (", ..." if len(tasks) > 4 else "")
        first = round_ * copies
        episodes = f"episode {first}" if copies == 1 else f"episodes {first}-{first + copies - 1}"
        raise PolicyFailure(
            f"the policy raised {type(err).__name__} in {what} at step {step} of {episodes} (one call for "
            f"the {len(tasks)} sub-envs, tasks {shown}): {err}"
        ) from err


def _check_actions(
    actions: Any, shape: tuple[int, ...], tasks: tuple[str, ...], step: int, round_: int, copies: int
) -> np.ndarray:
    """The policy's output as a float array of ``shape``, or a :class:`PolicyError` saying what is wrong."""
    try:
        arr = np.asarray(actions, dtype=np.float64)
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
    finite = np.isfinite(arr).reshape(shape[0], -1).all(axis=1)
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        episode = round_ * copies + (i % copies)
        raise PolicyError(
            f"policy returned a non-finite action {arr[i].tolist()} for task {tasks[i]!r} at step {step} of "
            f"episode {episode}; check the policy for NaN or inf"
        )
    return arr
