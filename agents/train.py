"""The training CLI: ``python -m agents.train`` (or ``bcmdp-train``).

With no arguments it trains CARE on ``bcmdp/MT10-v0`` with the paper's hyperparameters (2M env steps
per task, 150-step episodes, one fixed goal per task, evaluation every 10,000 steps per task). The loop
is Algorithm 1 of the CARE paper run for all tasks at once: one vector-env step (one sub-env per task),
the transitions into the per-task replay buffer, one update on 128 transitions per task.

    python -m agents.train --env-id bcmdp/Toy-v0 --agent care-toy --steps-per-task 5000
    python -m agents.train --env-id bcmdp/MT10-ZS-v0 --steps-per-task 100000 --run-dir runs/zs
    python -m agents.train --resume runs/zs            # continue exactly where it stopped

A run folder holds ``config.json``, ``hparams.md``, ``train.csv``, ``eval.csv``, ``evaluations.json`` (a
``bcmdp.evaluation`` record per split with the learning curve), ``tb/`` (TensorBoard),
``checkpoint.pt`` and, at the end, the interpretability figures (``attention.png``,
``similarity.png``). Ctrl-C finishes the current episode, writes the checkpoint and exits; a second
Ctrl-C aborts at once, leaving the last good checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import bcmdp
from agents.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    load_checkpoint,
    numpy_rng_state,
    save_checkpoint,
    set_numpy_rng_state,
    to_numpy,
)
from agents.common.buffer import ReplayBuffer
from agents.common.seeding import resolve_device, seed_generators
from agents.logging import RunLogger, field_docs, hparam_table
from agents.policy import AgentPolicy, spaces_payload
from agents.registry import AGENTS, PRESETS, get_config
from agents.sac.config import SACConfig


@dataclass(frozen=True)
class TrainConfig:
    """What to train on, for how long, and what to record. The agent's own hyperparameters live in its
    config (``--agent`` picks a preset, ``--set FIELD=VALUE`` changes fields of it)."""

    env_id: str = "bcmdp/MT10-v0"
    """A bcmdp id; training uses one sub-env per task of ``split``."""
    split: str | None = None
    """The training split (default: the id's default, ``train`` for zero-shot ids, whose ``test`` tasks are
    then evaluated as held out)."""
    task: str | None = None
    """The task of ``bcmdp/MT1-v0`` (required there, ignored elsewhere)."""
    agent: str = "care"
    """An agent preset (see ``agents.registry.PRESETS``), or ``care`` / ``sac`` for the paper's preset
    that fits the suite (``care-mt10`` up to 10 tasks, ``care-mt50`` beyond, ``care-toy`` on the toy)."""
    steps_per_task: int = 2_000_000
    """Env steps per task (paper: 2M). Rounded up to whole episodes."""
    seed: int = 0
    """Seeds the networks, the policy noise, buffer sampling, exploration, the envs and the fixed goals."""
    max_episode_steps: int | None = None
    """Episode length; default 150 on Meta-World ids (the paper's horizon) and 50 on toy ids."""
    goals: str = "fixed"
    """``fixed``: one goal variation per task per seed, the same one the ``care`` evaluation protocol
    uses with that seed (the paper's setting); ``resample``: a fresh variation every episode."""
    eval_every: int = 10_000
    """Evaluate every this many env steps per task (paper: 10,000), at the first episode boundary at or
    after each multiple (step 0 included), and always at the end; 0: only at the end."""
    eval_episodes: int = 5
    """Evaluation episodes per task (paper: 5)."""
    eval_protocol: str = "care"
    """The ``bcmdp.evaluation`` protocol preset of the periodic evaluations."""
    checkpoint_every: int = 50_000
    """Write ``checkpoint.pt`` every this many env steps per task (at an episode boundary) and at exit."""
    run_dir: str | None = None
    """The run folder (default: ``runs/<env>-<agent>-s<seed>-<time>``)."""
    device: str = "auto"
    """``auto`` (CUDA when present, else CPU), ``cpu``, ``cuda:0``, ..."""
    vector_strategy: str = "sync"
    """Training vector env for Meta-World ids: ``sync`` (needed for ``--resume``) or ``async``."""
    eval_vector_strategy: str | None = None
    """Evaluation vector env (default: ``bcmdp.evaluation``'s choice: async for Meta-World on several
    cores)."""
    interpret: bool = True
    """Write the attention and similarity figures at the end (CARE agents)."""
    tensorboard: bool = True
    """Also log to TensorBoard (``run_dir/tb``) when tensorboard is installed."""
    progress: bool = True
    """Show a tqdm progress bar (env steps/s, updates/s, latest success)."""
    agent_overrides: tuple[str, ...] = ()
    """``FIELD=VALUE`` changes to the agent preset (``--set batch_per_task=64``)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        kw = {f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d}
        kw["agent_overrides"] = tuple(kw.get("agent_overrides", ()))
        return cls(**kw)


# -- agent configs ------------------------------------------------------------------------------------


def resolve_preset(name: str, suite: Any) -> str:
    """A preset name; ``care``/``sac`` pick the paper's preset that fits ``suite``."""
    if name in PRESETS:
        return name
    if name in ("care", "sac"):
        if suite.family == "toy":
            return f"{name}-toy"
        return f"{name}-mt10" if suite.n_tasks <= 10 else f"{name}-mt50"
    get_config(name)  # raises with the closest names
    return name


def _parse_value(text: str, annotation: Any, current: Any) -> Any:
    """``text`` as the type of a config field (from its annotation, or its current value)."""
    if text.lower() in ("none", "null") and (current is None or "None" in str(annotation)):
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if isinstance(current, bool) or annotation in (bool, "bool"):
        if isinstance(value, str):
            value = value.lower() in ("1", "true", "yes", "on")
        return bool(value)
    if isinstance(current, tuple):
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        return tuple(value) if isinstance(value, list) else (value,)
    if isinstance(current, float) and isinstance(value, int | float):
        return float(value)
    return value


def apply_overrides(config: SACConfig, overrides: Sequence[str]) -> SACConfig:
    """``config`` with ``FIELD=VALUE`` changes (values parsed as JSON, else as text)."""
    if not overrides:
        return config
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        if key not in fields:
            import difflib

            close = difflib.get_close_matches(key, fields, n=3)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"{type(config).__name__} has no field {key!r}.{hint}")
        changes[key] = _parse_value(text.strip(), fields[key].type, getattr(config, key))
    return config.replace(**changes)


def agent_config_from_dict(d: dict[str, Any]) -> SACConfig:
    """The agent config saved in a checkpoint, as its dataclass."""
    cls = type(PRESETS[next(k for k, v in PRESETS.items() if v.name == d["name"])])
    return cls.from_dict(d)


# -- environments -------------------------------------------------------------------------------------


def _closest(kind: str, name: str, valid: Sequence[str]) -> ValueError:
    import difflib

    close = difflib.get_close_matches(name, list(valid), n=3)
    hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
    return ValueError(f"unknown {kind} {name!r}{hint} (valid: {', '.join(valid)})")


def suite_of(env_id: str, task: str | None = None):
    """The :class:`bcmdp.suites.Suite` behind a registered bcmdp id (read from Gymnasium's registry)."""
    ids = sorted(k for k in gym.registry if k.startswith("bcmdp/"))
    if env_id not in gym.registry and f"bcmdp/{env_id}" in gym.registry:
        env_id = f"bcmdp/{env_id}"
    if env_id not in ids:
        raise _closest("environment id", env_id, ids)
    suite_name = gym.spec(env_id).kwargs["suite"]
    if suite_name == "MT1":
        if task is None:
            raise ValueError("bcmdp/MT1-v0 serves one task: pass --task NAME (e.g. --task reach)")
        return bcmdp.get_suite("MT1", task=task)
    return bcmdp.get_suite(suite_name)


def _suite(cfg: TrainConfig):
    return suite_of(cfg.env_id, cfg.task)


def episode_steps(cfg: TrainConfig, suite: Any) -> int:
    if cfg.max_episode_steps is not None:
        return int(cfg.max_episode_steps)
    if suite.family == "toy":
        return int(gym.spec(cfg.env_id).max_episode_steps)  # the toy's registered 50 steps
    return 150


def env_kwargs(cfg: TrainConfig, suite: Any) -> dict[str, Any]:
    """Keywords the training env and the evaluations share (besides split, length and goals)."""
    return {"task": cfg.task} if suite.name.startswith("MT1") or cfg.env_id.startswith("bcmdp/MT1-") else {}


def make_train_envs(cfg: TrainConfig, suite: Any, split: str) -> gym.vector.VectorEnv:
    return gym.make_vec(
        cfg.env_id,
        split=split,
        max_episode_steps=episode_steps(cfg, suite),
        goals=cfg.goals,
        vector_strategy=cfg.vector_strategy,
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
        **env_kwargs(cfg, suite),
    )


def get_env_rng_state(envs: gym.vector.VectorEnv) -> list[dict[str, Any]]:
    """Each sub-env's random state (JSON-serialisable), for a natively batched env or a sync one."""
    if hasattr(envs, "get_rng_state"):
        return list(envs.get_rng_state())
    if isinstance(envs, gym.vector.SyncVectorEnv):
        return [e.unwrapped.get_rng_state() for e in envs.envs]
    return list(envs.call("get_rng_state"))


def set_env_rng_state(envs: gym.vector.VectorEnv, states: Sequence[dict[str, Any]]) -> None:
    if len(states) != envs.num_envs:
        raise CheckpointError(
            f"the checkpoint holds {len(states)} env states, the env has {envs.num_envs} sub-envs"
        )
    if hasattr(envs, "set_rng_state"):
        envs.set_rng_state(states)
    elif isinstance(envs, gym.vector.SyncVectorEnv):
        for e, s in zip(envs.envs, states):
            e.unwrapped.set_rng_state(s)
    else:
        raise CheckpointError(
            "exact resume needs per-sub-env RNG states, which an async vector env cannot set: "
            "resume with --vector-strategy sync"
        )


def fixed_variations(suite: Any, tasks: Sequence[str], seed: int) -> dict[str, int]:
    """The goal variation of each task under ``goals="fixed"``: the one the ``care`` protocol evaluates."""
    from bcmdp.evaluation import variation_schedule

    ids = [suite.task_id(t) for t in tasks]
    column = variation_schedule(ids, 1, seed, goals="fixed")[:, 0]
    return {t: int(v) for t, v in zip(tasks, column)}


# -- the trainer --------------------------------------------------------------------------------------


class _Interrupt:
    """First Ctrl-C: ask the loop to stop at the next episode boundary; second: abort at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def uninstall(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def _handle(self, signum: int, frame: types.FrameType | None) -> None:
        if self.requested:
            self.uninstall()
            raise KeyboardInterrupt
        self.requested = True
        print(
            "\nCtrl-C: finishing this episode, then writing the checkpoint (Ctrl-C again aborts at once)",
            file=sys.stderr,
            flush=True,
        )


class Trainer:
    """One training run: envs, agent, buffer, logs, checkpoints. ``Trainer(cfg).run()``.

    ``resume`` continues the run folder's checkpoint exactly; ``stop_after_steps`` (tests) stops at the
    first episode boundary at or after that many steps per task as if Ctrl-C had been pressed.
    ``on_update`` (tests) sees every update's metrics.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        resume: bool = False,
        stop_after_steps: int | None = None,
        on_update: Callable[[int, dict[str, float]], None] | None = None,
        quiet: bool = False,
    ) -> None:
        self.quiet = quiet
        self.stop_after_steps = stop_after_steps
        self.on_update = on_update
        self.interrupt = _Interrupt()
        run_dir = Path(cfg.run_dir) if cfg.run_dir else None
        state = None
        if resume:
            if run_dir is None:
                raise ValueError("--resume needs the run folder")
            state = load_checkpoint(run_dir)
            saved = TrainConfig.from_dict(json.loads(state["config"]["train"]))
            # the run folder, the display switches and the budget (steps_per_task > 0) may change on resume
            cfg = dataclasses.replace(
                saved,
                run_dir=str(run_dir),
                steps_per_task=cfg.steps_per_task if cfg.steps_per_task > 0 else saved.steps_per_task,
                progress=cfg.progress,
                interpret=cfg.interpret,
                tensorboard=cfg.tensorboard,
            )
        if cfg.steps_per_task <= 0:
            raise ValueError(f"steps_per_task must be positive, got {cfg.steps_per_task}")
        self.cfg = cfg
        self.suite = _suite(cfg)
        self.split = cfg.split or self.suite.default_split
        if self.split not in self.suite.splits:
            raise _closest(f"split of {cfg.env_id}", self.split, list(self.suite.splits))
        self.held_out = "test" if self.suite.is_zero_shot and self.split == "train" else None
        if state is not None:
            self.agent_config = agent_config_from_dict(json.loads(state["config"]["agent"]))
            self.preset = json.loads(state["config"]["preset"])
        else:
            self.preset = resolve_preset(cfg.agent, self.suite)
            self.agent_config = apply_overrides(get_config(self.preset), cfg.agent_overrides)
        if run_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            env = cfg.env_id.split("/")[-1]
            run_dir = Path("runs") / f"{env}-{self.preset}-s{cfg.seed}-{stamp}"
            self.cfg = cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
        self.run_dir = run_dir
        self.run_dir.mkdir(parents=True, exist_ok=True)

        self.device = resolve_device(cfg.device)
        self.horizon = episode_steps(cfg, self.suite)
        self.total_steps = -(-cfg.steps_per_task // self.horizon) * self.horizon
        self.envs = make_train_envs(cfg, self.suite, self.split)
        self.tasks = tuple(self.envs.tasks)
        self.n_envs = self.envs.num_envs
        self.reset_options = (
            {"variation": fixed_variations(self.suite, self.tasks, cfg.seed)}
            if cfg.goals == "fixed"
            else None
        )
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        self.agent = AGENTS[self.agent_config.name](
            self.agent_config, obs_space, act_space, device=self.device, seed=cfg.seed
        )
        self.buffer = ReplayBuffer(
            obs_space, act_space, capacity=self.agent_config.buffer_capacity, device=self.device
        )
        self.rng, _ = seed_generators(cfg.seed)
        self.act_low = np.broadcast_to(act_space.low, act_space.shape).astype(np.float32)
        self.act_high = np.broadcast_to(act_space.high, act_space.shape).astype(np.float32)

        # counters (all in env steps per task, i.e. vector steps)
        self.step = 0
        self.episode = 0
        self.next_eval = 0
        self.next_checkpoint = cfg.checkpoint_every
        self.evaluations: dict[str, list[tuple[int, dict[str, Any]]]] = {}
        self.latest_success: float | None = None
        self.resumed_from: int | None = None
        if state is not None:
            self._restore(state)
        self.logger = RunLogger(self.run_dir, tensorboard=cfg.tensorboard, purge_step=self.resumed_from)
        if self.resumed_from is not None:
            self.logger.truncate_after(self.resumed_from)

    # -- bookkeeping ---------------------------------------------------------------------------------
    def say(self, *args: Any) -> None:
        if not self.quiet:
            print(*args, flush=True)

    def hparams(self) -> str:
        return hparam_table({"train": self.cfg, self.preset: self.agent_config})

    def _checkpoint_payload(self) -> dict[str, Any]:
        return {
            "config": {
                "train": json.dumps(self.cfg.to_dict()),
                "agent": json.dumps(self.agent_config.to_dict()),
                "preset": json.dumps(self.preset),
            },
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": {"numpy": numpy_rng_state(self.rng), "torch": torch.get_rng_state()},
            "env_rng": json.dumps(get_env_rng_state(self.envs)),
            "counters": {
                "step": self.step,
                "episode": self.episode,
                "next_eval": self.next_eval,
                "next_checkpoint": self.next_checkpoint,
                "total_steps": self.total_steps,
            },
            "evaluations": json.dumps(self.evaluations),
            "spaces": spaces_payload(self.envs.single_observation_space, self.envs.single_action_space),
            "tasks": list(self.tasks),
            "env_id": self.cfg.env_id,
            "split": self.split,
        }

    def save(self) -> Path:
        return save_checkpoint(self.run_dir / CHECKPOINT_NAME, self._checkpoint_payload())

    def _restore(self, state: dict[str, Any]) -> None:
        if list(state.get("tasks", [])) != list(self.tasks):
            raise CheckpointError(
                f"the checkpoint was trained on tasks {state.get('tasks')}, "
                f"this env serves {list(self.tasks)}"
            )
        self.agent.load_state_dict(state["agent"])
        self.buffer.load_state_dict(to_numpy(state["buffer"]))
        set_numpy_rng_state(self.rng, state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        set_env_rng_state(self.envs, json.loads(state["env_rng"]))
        c = state["counters"]
        self.step, self.episode = int(c["step"]), int(c["episode"])
        self.next_eval, self.next_checkpoint = int(c["next_eval"]), int(c["next_checkpoint"])
        self.evaluations = {
            k: [(int(s), r) for s, r in v] for k, v in json.loads(state["evaluations"]).items()
        }
        if self.evaluations.get(self.split):
            self.latest_success = self.evaluations[self.split][-1][1]["overall"]["success_rate"]
        self.resumed_from = self.step

    # -- evaluation ----------------------------------------------------------------------------------
    def evaluate(self) -> None:
        from bcmdp.evaluation import evaluate

        policy = AgentPolicy(self.agent, name=self.preset)
        splits = [self.split] + ([self.held_out] if self.held_out else [])
        row: dict[str, Any] = {"step": self.step}
        for split in splits:
            t0 = time.perf_counter()
            record = evaluate(
                policy,
                self.cfg.env_id,
                split=split,
                episodes_per_task=self.cfg.eval_episodes,
                seed=self.cfg.seed,
                protocol=self.cfg.eval_protocol,
                max_episode_steps=self.horizon,
                goals=self.cfg.goals,
                vector_strategy=self.cfg.eval_vector_strategy,
                env_kwargs=env_kwargs(self.cfg, self.suite),
                method=f"{self.preset} (agents.train)",
            )
            self.evaluations.setdefault(split, []).append((self.step, dict(record)))
            prefix = "eval" if split == self.split else f"eval_{split}"
            metrics = {"success": record.success, "return": float(record["overall"]["mean_return"])}
            metrics.update({f"success/{t}": s for t, s in record.task_success.items()})
            for key, value in metrics.items():
                row[f"{split}/{key}"] = value
            row[f"{split}/wall_s"] = time.perf_counter() - t0
            if self.logger.writer is not None:
                for key, value in metrics.items():
                    self.logger.writer.add_scalar(f"{prefix}/{key}", value, self.step)
            if split == self.split:
                self.latest_success = record.success
        self.logger.csv("eval").write(row)
        self._write_records()

    def _write_records(self) -> None:
        from bcmdp.evaluation import save_result, training_record

        out = {}
        for split, evals in self.evaluations.items():
            rec = training_record(evals)
            out[split] = rec
            save_result(rec, self.run_dir / f"eval-{split}.json")
        tmp = self.run_dir / "evaluations.json.tmp"
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(self.run_dir / "evaluations.json")

    # -- the loop ------------------------------------------------------------------------------------
    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.step < self.agent_config.init_steps:
            return self.rng.uniform(
                self.act_low, self.act_high, size=(self.n_envs, *self.act_low.shape)
            ).astype(np.float32)
        return self.agent.act(obs, deterministic=False)

    def _episode(self, bar: Any) -> dict[str, float]:
        """One episode of every sub-env in lockstep, one update per step after the random phase."""
        cfg = self.agent_config
        seed = self.cfg.seed if self.episode == 0 else None
        obs, _ = self.envs.reset(seed=seed, options=self.reset_options)
        ep_return = np.zeros(self.n_envs)
        ep_success = np.zeros(self.n_envs, dtype=bool)
        sums: dict[str, float] = {}
        n_updates = 0
        t0 = time.perf_counter()
        for _ in range(self.horizon):
            action = self._act(obs)
            next_obs, reward, terminated, truncated, info = self.envs.step(action)
            self.buffer.add(obs, action, reward, next_obs, terminated)
            ep_return += reward
            ep_success |= np.asarray(info.get("success", np.zeros(self.n_envs))) > 0
            if self.step >= cfg.init_steps:
                for _ in range(cfg.updates_per_step):
                    metrics = self.agent.update(self.buffer.sample(self.rng, cfg.batch_per_task))
                    n_updates += 1
                    for k, v in metrics.items():
                        sums[k] = sums.get(k, 0.0) + v
                    if self.on_update is not None:
                        self.on_update(self.step, metrics)
            obs = next_obs
            self.step += 1
            if bar is not None:
                bar.update(1)
            if terminated.any():  # Meta-World and the toy never terminate; stay correct if one does
                break
        wall = time.perf_counter() - t0
        self.episode += 1
        row = {
            "step": self.step,
            "episode": self.episode,
            "train_success": float(ep_success.mean()),
            "train_return": float(ep_return.mean()),
            "env_steps_per_s": self.horizon * self.n_envs / wall,
            "updates_per_s": n_updates / wall,
            "wall_s": wall,
        }
        row.update({k: v / n_updates for k, v in sums.items()} if n_updates else {})
        if hasattr(self.agent, "temperatures"):
            row["alpha_mean"] = float(np.mean(self.agent.temperatures()[self.envs.task_ids]))
        return row

    def run(self) -> dict[str, Any]:
        """Train to ``steps_per_task`` (or until interrupted); returns a summary dict."""
        cfg = self.cfg
        (self.run_dir / "config.json").write_text(
            json.dumps(
                {"train": cfg.to_dict(), "preset": self.preset, "agent": self.agent_config.to_dict()},
                indent=1,
            )
        )
        table = self.hparams()
        (self.run_dir / "hparams.md").write_text(table + "\n")
        self.logger.text("hparams", table)
        verb = f"resuming at step {self.step:,} per task" if self.resumed_from is not None else "training"
        self.say(
            f"{verb}: {self.preset} on {cfg.env_id} split={self.split} ({self.n_envs} tasks), "
            f"{self.total_steps:,} steps per task, device {self.device}, run folder {self.run_dir}"
        )
        self.say(table)
        self.say(self.buffer.summary())

        bar = None
        if cfg.progress and not self.quiet:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=self.total_steps, initial=self.step, unit="step", desc="steps/task", dynamic_ncols=True
            )
        self.interrupt.install()
        stopped = False
        t_start, step_start = time.perf_counter(), self.step
        try:
            while True:
                done = self.step >= self.total_steps
                evals = self.evaluations.get(self.split) or [(-1, None)]
                periodic = cfg.eval_every > 0 and self.step >= self.next_eval
                if periodic or (done and evals[-1][0] != self.step):  # always one at the end
                    self.evaluate()
                    while cfg.eval_every > 0 and self.next_eval <= self.step:
                        self.next_eval += cfg.eval_every
                if done:
                    break
                if self.interrupt.requested or (
                    self.stop_after_steps is not None and self.step >= self.stop_after_steps
                ):
                    stopped = True
                    break
                if self.step >= self.next_checkpoint:
                    while self.next_checkpoint <= self.step:
                        self.next_checkpoint += cfg.checkpoint_every
                    self.save()
                row = self._episode(bar)
                self.logger.log("train", self.step, row)
                if bar is not None:
                    post = {
                        "env/s": f"{row['env_steps_per_s']:.0f}",
                        "upd/s": f"{row['updates_per_s']:.1f}",
                        "train_succ": f"{row['train_success']:.2f}",
                    }
                    if self.latest_success is not None:
                        post["eval_succ"] = f"{self.latest_success:.2f}"
                    bar.set_postfix(post, refresh=False)
            path = self.save()
        finally:
            self.interrupt.uninstall()
            if bar is not None:
                bar.close()
            self.logger.flush()
        wall = time.perf_counter() - t_start
        steps = self.step - step_start
        summary = {
            "run_dir": str(self.run_dir),
            "checkpoint": str(path),
            "steps_per_task": self.step,
            "stopped_early": stopped,
            "wall_s": wall,
            "env_steps_per_s": steps * self.n_envs / wall if wall > 0 else float("nan"),
            "success": self.latest_success,
        }
        if self.held_out and self.evaluations.get(self.held_out):
            summary["held_out_success"] = self.evaluations[self.held_out][-1][1]["overall"]["success_rate"]
        if stopped:
            self.say(
                f"stopped at step {self.step:,} per task; continue with: "
                f"python -m agents.train --resume {self.run_dir}"
            )
        elif cfg.interpret:
            from agents.interpret import buffer_states, write_figures

            try:
                figures = write_figures(
                    self.agent,
                    self.suite,
                    self.run_dir,
                    states=buffer_states(self.buffer.state, self.buffer.size),
                )
                summary["figures"] = [str(p) for p in figures]
            except ImportError as err:  # matplotlib is optional
                self.say(f"interpretability figures skipped: {err}")
        self.say(json.dumps(summary, indent=1))
        return summary

    def close(self) -> None:
        self.envs.close()
        self.logger.close()


# -- command line -------------------------------------------------------------------------------------


def _arg_type(annotation: Any) -> Callable[[str], Any]:
    text = str(annotation)
    if "int" in text and "str" not in text:
        return int
    if "float" in text:
        return float
    return str


def build_parser() -> argparse.ArgumentParser:
    """The CLI, generated from :class:`TrainConfig` (defaults and help text are its fields)."""
    docs = field_docs(TrainConfig)
    parser = argparse.ArgumentParser(
        prog="python -m agents.train",
        description="Train CARE or multi-task SAC on a bcmdp environment (defaults: CARE on "
        "bcmdp/MT10-v0 with the CARE paper's hyperparameters).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        if f.name == "agent_overrides":
            continue
        flag = "--" + f.name.replace("_", "-")
        if hints[f.name] is bool:
            parser.add_argument(
                flag, action=argparse.BooleanOptionalAction, default=f.default, help=docs.get(f.name)
            )
        else:
            parser.add_argument(flag, type=_arg_type(hints[f.name]), default=f.default, help=docs.get(f.name))
    parser.add_argument(
        "--set",
        dest="agent_overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change a field of the agent preset (repeatable), e.g. --set bf16=true --set n_experts=4",
    )
    parser.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR exactly")
    parser.add_argument("--list-presets", action="store_true", help="print the agent presets and exit")
    return parser


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    kw = {
        f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if f.name != "agent_overrides"
    }
    if kw.get("split") in ("", "none", "None"):
        kw["split"] = None
    return TrainConfig(**kw, agent_overrides=tuple(args.agent_overrides))


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list_presets:
        for name, config in PRESETS.items():
            print(f"{name:16s} {type(config).__name__}")
        return 0
    cfg = config_from_args(args)
    resume = args.resume is not None
    if resume:
        given = sys.argv[1:] if argv is None else list(argv)
        steps = cfg.steps_per_task if any(a.startswith("--steps-per-task") for a in given) else None
        saved = TrainConfig()
        cfg = dataclasses.replace(
            saved,
            run_dir=args.resume,
            steps_per_task=steps if steps is not None else -1,
            progress=cfg.progress,
            interpret=cfg.interpret,
            tensorboard=cfg.tensorboard,
        )
    try:
        trainer = Trainer(cfg, resume=resume)
    except (CheckpointError, FileNotFoundError, KeyError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        summary = trainer.run()
    finally:
        trainer.close()
    return 0 if summary["steps_per_task"] else 1


if __name__ == "__main__":
    sys.exit(main())
