"""The trainer: one training run of a method on a bcmdp env, with evaluations, logs, checkpoints and
exact resume. ``Trainer(TrainConfig(...)).run()``; the command line is :mod:`agents.train`.

The loop is Algorithm 1 of the CARE paper run for all tasks at once: one vector-env step (one sub-env
per task), the transitions into the per-task replay buffer, one update on 128 transitions per task.

A run folder holds ``config.json``, ``hparams.md``, ``train.csv``, ``eval.csv``, ``evaluations.json``
(a ``bcmdp.evaluation`` record per split with the learning curve), ``eval-<split>.json``, ``tb/``
(TensorBoard), ``checkpoint.pt``, ``progress.json`` (where the run is now) and, at the end, the
interpretability figures (``attention.png``, ``similarity.png``); :mod:`agents.run_folder` lists them,
and holds the lock (``run.lock``) that keeps a second trainer out of a folder while one runs there.
Ctrl-C, SIGTERM or SIGHUP finishes the current episode, writes the checkpoint and stops; a second Ctrl-C
or SIGTERM aborts at once, leaving the last good checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import signal
import sys
import threading
import time
import types
import warnings
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    load_checkpoint,
    numpy_rng_state,
    restoring,
    save_checkpoint,
    set_numpy_rng_state,
    to_numpy,
)
from agents.common.buffer import ReplayBuffer
from agents.common.config import apply_overrides
from agents.common.device import resolve_device, runtime_info
from agents.common.seeding import training_rng
from agents.envs import evaluation_settings, make_train_envs, train_suite
from agents.interpret import attention_map, buffer_states, suite_embeddings, write_figures
from agents.policy import AgentPolicy, context_payload, spaces_payload
from agents.registry import config_from_dict, get_config, make_agent, preset_for
from agents.run_folder import (
    PROGRESS_FILE,
    RESUMABLE_CHANGES,
    RunLock,
    check_run_files,
    claim_for_new_run,
    total_steps,
)
from agents.run_log import RunLogger, hparam_table
from agents.sac.agent import metric_floats
from agents.train_config import TrainConfig
from bcmdp.evaluation import (
    check_episodes_fit,
    check_settings,
    check_video_dependencies,
    evaluate,
    save_result,
    training_record,
)
from bcmdp.experiments import get_experiment
from bcmdp.io import atomic_write, remove_temp_files


def check_config(cfg: TrainConfig) -> None:
    """Check every setting of ``cfg`` before anything is built or written: the env id, split and task,
    step counts and intervals, the evaluation protocol and its settings, the vector strategies and the
    device. Errors name the option and its valid values (a setting that failed only at the first
    evaluation or checkpoint would waste the training before it)."""
    suite = train_suite(cfg.env_id, cfg.task)
    suite.split(cfg.split or suite.default_split)  # an unknown split names the closest
    for name, value, least in (
        ("steps_per_task", cfg.steps_per_task, 1),
        ("seed", cfg.seed, 0),
        ("eval_every", cfg.eval_every, 0),
        ("eval_episodes", cfg.eval_episodes, 1),
        ("checkpoint_every", cfg.checkpoint_every, 1),
        ("max_episode_steps", cfg.max_episode_steps, 1),
        ("video_every", cfg.video_every, 0),
        ("video_episodes", cfg.video_episodes, 1),
    ):
        if value is None and name == "max_episode_steps":
            continue
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{flag} must be an integer, got {value!r}")
        if value < least:
            what = "0 (only at the end) or more" if name == "eval_every" else f"at least {least}"
            raise ValueError(f"{flag} must be {what}, got {value}")
    check_settings(
        protocol=cfg.eval_protocol,
        episodes_per_task=cfg.eval_episodes,
        goals=cfg.goals,
        vector_strategy=cfg.vector_strategy,
    )
    check_episodes_fit(suite.n_tasks, cfg.eval_episodes, "--eval-episodes")
    if cfg.eval_vector_strategy is not None:
        check_settings(vector_strategy=cfg.eval_vector_strategy)
    if cfg.video_every:
        if cfg.eval_vector_strategy == "async":
            raise ValueError(
                "videos are rendered in the evaluating process: use --eval-vector-strategy sync (or leave it "
                "unset) with --video-every"
            )
        check_video_dependencies()
    resolve_device(cfg.device)


class NonFiniteTransition(FloatingPointError):
    """A NaN or inf in an action, reward or observation: the transition is not stored; the message says
    where, and that the last checkpoint is intact."""


POSTFIX_FIELDS = ("env/s", "upd/s", "train_succ", "eval_succ", "evaluating")
"""The progress bar's fields, in the order shown: the last episode's rates and success, the last
evaluation's success, and the evaluation under way."""


class StopRequest:
    """First Ctrl-C or SIGTERM: ask the loop to stop at the next episode boundary; second: abort at once.
    SIGHUP (the terminal closed, or in a sweep the trainer's parent died: its parent-death signal) asks for
    the same stop but never aborts, since it can follow a SIGTERM sent for the same event. ``says`` is
    what the first one prints after the signal's name."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self, says: str = "finishing this episode, then writing the checkpoint") -> None:
        self.signum: int | None = None
        self.says = says
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)

    def uninstall(self) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()

    def _handle(self, signum: int, frame: types.FrameType | None) -> None:
        if self.requested and signum == signal.SIGHUP:
            return
        if self.requested:
            self.uninstall()
            raise KeyboardInterrupt
        self.signum = signum
        name = signal.Signals(signum).name
        print(
            f"\n{name}: {self.says} (again aborts at once)",
            file=sys.stderr,
            flush=True,
        )


class Trainer:
    """One training run: envs, agent, buffer, logs, checkpoints. ``Trainer(cfg).run()``.

    ``resume`` continues the run folder's checkpoint exactly; ``stop_after_steps`` (tests) stops at the
    first episode boundary at or after that many steps per task as if Ctrl-C had been pressed.
    ``on_update`` (tests) sees every update's metrics (0-d tensors, as :meth:`SACAgent.update` returns
    them). A new run refuses a folder that holds a run unless ``overwrite`` is set (then the old run's
    files are deleted first), and any folder with files of a run's names that holds no run of this
    trainer. The run folder's lock is held from construction to :meth:`close`. ``make_envs`` builds the
    training envs (``make_train_envs``'s arguments; :mod:`agents.seeds` passes one that builds them in a
    subprocess).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        resume: bool = False,
        stop_after_steps: int | None = None,
        on_update: Callable[[int, dict[str, torch.Tensor]], None] | None = None,
        quiet: bool = False,
        overwrite: bool = False,
        make_envs: Callable[..., Any] = make_train_envs,
    ) -> None:
        self.quiet = quiet
        self.stop_after_steps = stop_after_steps
        self.on_update = on_update
        self.stop = StopRequest()
        self.bar: Any = None
        """The tqdm progress bar while :meth:`run` shows one."""
        self._postfix: dict[str, str] = {}
        run_dir = Path(cfg.run_dir) if cfg.run_dir else None
        state = None
        if resume:
            if run_dir is None:
                raise ValueError("--resume needs the run folder")
            state = load_checkpoint(run_dir)
            saved = TrainConfig.from_dict(json.loads(state["config"]["train"]))
            changes = {k: getattr(cfg, k) for k in RESUMABLE_CHANGES}
            changes["run_dir"] = str(run_dir)
            if cfg.steps_per_task <= 0:  # not given: keep the saved budget
                changes["steps_per_task"] = saved.steps_per_task
            cfg = dataclasses.replace(saved, **changes)
        self.suite = train_suite(cfg.env_id, cfg.task)
        self.cfg = cfg = cfg.resolved(self.suite)  # the experiment fills what is left at None
        check_config(cfg)
        self.split = cfg.split or self.suite.default_split
        self.suite.split(self.split)  # an unknown split names the closest
        self.held_out = "test" if self.suite.is_zero_shot and self.split == "train" else None
        if state is not None:
            with restoring(run_dir / CHECKPOINT_NAME, "agent config"):
                self.agent_config = config_from_dict(json.loads(state["config"]["agent"]))
                self.preset = json.loads(state["config"]["preset"])
        else:
            self.preset = preset_for(cfg.agent, self.suite)
            self.agent_config = apply_overrides(get_config(self.preset), cfg.agent_overrides)
        if run_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            env = cfg.env_id.split("/")[-1]
            run_dir = Path("runs") / f"{env}-{self.preset}-s{cfg.seed}-{stamp}"
            self.cfg = cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
        self.run_dir = run_dir
        self.lock = RunLock.acquire(run_dir)  # one writer per run folder, for the trainer's whole life
        try:
            self._open(state, overwrite, quiet, make_envs)
        except BaseException:
            self.lock.release()
            raise

    def _open(
        self, state: dict[str, Any] | None, overwrite: bool, quiet: bool, make_envs: Callable[..., Any]
    ) -> None:
        """The rest of the construction, holding the run folder's lock: the folder checked and claimed
        (or the checkpoint's run restored), envs, agent, buffer, counters and logs."""
        cfg = self.cfg
        check_run_files(self.run_dir, [self.split] + ([self.held_out] if self.held_out else []))
        if state is None:
            claim_for_new_run(self.run_dir, overwrite)
        remove_temp_files(self.run_dir)  # left by atomic writes of an earlier process that was killed

        self.device = resolve_device(cfg.device)
        self.horizon = int(cfg.max_episode_steps)
        self.total_steps = total_steps(cfg.steps_per_task, self.horizon)
        self.envs = make_envs(
            cfg.env_id, self.suite, self.split, self.horizon, cfg.goals, cfg.vector_strategy, cfg.env_kwargs()
        )
        self.tasks = tuple(self.envs.tasks)
        self.n_envs = self.envs.num_envs
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        from_checkpoint = restoring(self.run_dir / CHECKPOINT_NAME, "agent config") if state else None
        with from_checkpoint or contextlib.nullcontext():  # a resumed run's config is its checkpoint's
            self.agent = make_agent(
                self.agent_config, obs_space, act_space, device=self.device, seed=cfg.seed
            )
        self.runtimes: list[dict[str, Any]] = []
        """Where each stretch of the run trained: ``from_step`` and :func:`runtime_info`, one per process."""
        self.buffer = ReplayBuffer(
            obs_space, act_space, capacity=self.agent_config.buffer_capacity, device=self.device
        )
        self.rng = training_rng(cfg.seed)
        self.act_low = np.broadcast_to(act_space.low, act_space.shape).astype(np.float32)
        self.act_high = np.broadcast_to(act_space.high, act_space.shape).astype(np.float32)

        # counters (all in env steps per task, i.e. vector steps)
        self.step = 0
        self.episode = 0
        self.next_eval = 0
        self.next_checkpoint = cfg.checkpoint_every
        self.saved_step: int | None = None
        self.evaluations: dict[str, list[tuple[int, dict[str, Any]]]] = {}
        self.latest_success: float | None = None
        self.resumed_from: int | None = None
        if state is not None:
            self._restore(state)
        self._note_runtime()
        self.logger = RunLogger(
            self.run_dir,
            tensorboard=cfg.tensorboard,
            purge_step=self.resumed_from,
            wandb=cfg.wandb,
            wandb_project=cfg.wandb_project,
            quiet=quiet,
        )
        if self.resumed_from is not None:
            self.logger.truncate_after(self.resumed_from)

    # -- bookkeeping ---------------------------------------------------------------------------------
    def _note_runtime(self) -> None:
        """Add this process to the run's runtimes; say so when it computes in another precision than the
        process that wrote the checkpoint (the run continues, but no longer equals an uninterrupted one)."""
        runtime = runtime_info(self.device, self.agent.bf16)
        if self.runtimes and self.runtimes[-1]["precision"] != runtime["precision"]:
            last = self.runtimes[-1]
            warnings.warn(
                f"{self.run_dir} trained in {last['precision']} up to step {self.step:,} per task "
                f"(on {last.get('cpu') or last.get('gpu') or last['device']}); this process computes its "
                f"updates in {runtime['precision']} (bf16=None resolves per machine), so the "
                "continued run will not equal an uninterrupted one. config.json lists both.",
                stacklevel=3,
            )
        self.runtimes.append({"from_step": self.step, **runtime})

    def say(self, *args: Any) -> None:
        if not self.quiet:
            print(*args, flush=True)

    def hparams(self) -> str:
        table = hparam_table({"train": self.cfg, self.preset: self.agent_config})
        deviations = self.cfg.deviations()
        if deviations:
            changed = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in deviations.items())
            table += f"\n\nDeviations from the {self.cfg.experiment!r} experiment: {changed}"
        return table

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
            "env_rng": json.dumps(self.envs.get_resume_state()),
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
            "runtimes": json.dumps(self.runtimes),
            "context": context_payload(
                self.suite.tasks,
                self.envs.single_observation_space,
                self.buffer.embedding_table,
                self.buffer.embedding_known,
                embedding_model=self.cfg.embedding_model,
            ),
        }

    def save(self) -> Path:
        path = save_checkpoint(self.run_dir / CHECKPOINT_NAME, self._checkpoint_payload())
        self.saved_step = self.step
        return path

    def _restore(self, state: dict[str, Any]) -> None:
        if list(state.get("tasks", [])) != list(self.tasks):
            raise CheckpointError(
                f"the checkpoint was trained on tasks {state.get('tasks')}, "
                f"this env serves {list(self.tasks)}"
            )
        with restoring(self.run_dir / CHECKPOINT_NAME, "agent"):
            self.agent.load_state_dict(state["agent"])
        with restoring(self.run_dir / CHECKPOINT_NAME, "replay buffer"):
            self.buffer.load_state_dict(to_numpy(state["buffer"]))
        set_numpy_rng_state(self.rng, state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        env_states = json.loads(state["env_rng"])
        if len(env_states) != self.n_envs:
            raise CheckpointError(
                f"the checkpoint holds {len(env_states)} env states, the env has {self.n_envs} sub-envs"
            )
        self.envs.set_resume_state(env_states)
        self.runtimes = json.loads(state.get("runtimes", "[]"))  # absent from older checkpoints
        c = state["counters"]
        self.step, self.episode = int(c["step"]), int(c["episode"])
        self.next_eval, self.next_checkpoint = int(c["next_eval"]), int(c["next_checkpoint"])
        self.evaluations = {
            k: [(int(s), r) for s, r in v] for k, v in json.loads(state["evaluations"]).items()
        }
        if self.evaluations.get(self.split):
            self.latest_success = self.evaluations[self.split][-1][1]["overall"]["success_rate"]
        self.resumed_from = self.step
        self.saved_step = self.step

    # -- evaluation ----------------------------------------------------------------------------------
    def _video_dir(self) -> Path | None:
        """Where this evaluation's videos go, if it is the first at or after a multiple of
        ``video_every`` (decided from the previous evaluation's step, so a resumed run keeps the rule)."""
        every = self.cfg.video_every
        previous = (self.evaluations.get(self.split) or [(None, None)])[-1][0]
        if every <= 0 or (previous is not None and self.step // every <= previous // every):
            return None
        return self.run_dir / "videos" / f"step-{self.step}"

    def evaluate(self) -> None:
        policy = AgentPolicy(self.agent, name=self.preset)
        splits = [self.split] + ([self.held_out] if self.held_out else [])
        row: dict[str, Any] = {"step": self.step}
        videos = self._video_dir()
        for split in splits:
            t0 = time.perf_counter()
            progress = self._evaluation_progress(split)
            progress(0, None)  # under way before its first episodes end
            record = evaluate(
                policy,
                self.cfg.env_id,
                split=split,
                vector_strategy=self.cfg.eval_vector_strategy,
                method=f"{self.preset} (agents.train)",
                **evaluation_settings(self.cfg.to_dict()),
                video_dir=None if videos is None else videos / split,
                video_episodes=self.cfg.video_episodes,
                progress=progress,
            )
            self.evaluations.setdefault(split, []).append((self.step, dict(record)))
            prefix = "eval" if split == self.split else f"eval_{split}"
            metrics = {"success": record.success, "return": float(record["overall"]["mean_return"])}
            metrics.update({f"success/{t}": s for t, s in record.task_success.items()})
            for key, value in metrics.items():
                row[f"{split}/{key}"] = value
            row[f"{split}/wall_s"] = time.perf_counter() - t0
            self.logger.scalars(prefix, self.step, metrics)
            if split == self.split:
                self.latest_success = record.success
        self.logger.csv("eval").write(row)
        table = suite_embeddings(self.suite, self.cfg.env_kwargs())
        attention = attention_map(self.agent, table, buffer_states(self.buffer.state, self.buffer.size))
        if attention is not None:
            self.logger.attention(self.step, self.suite.tasks, attention)
        self._write_records()
        self._write_progress(None)
        self._show_progress(eval_succ=f"{self.latest_success:.2f}", evaluating=None)

    def _evaluation_progress(self, split: str) -> Callable[[int, int | None], None]:
        """What the evaluation of ``split`` calls as its episodes finish (``done`` of ``total``; None
        before it knows): the progress bar's ``evaluating`` field and :data:`PROGRESS_FILE` follow it."""

        def report(done: int, total: int | None) -> None:
            self._write_progress({"split": split, "episodes_done": done, "episodes": total})
            self._show_progress(evaluating=f"{split} {done}/{total} episodes" if total else split)

        return report

    def _write_progress(self, evaluating: dict[str, Any] | None) -> None:
        payload = {"step": self.step, "total_steps": self.total_steps, "evaluating": evaluating}
        with atomic_write(self.run_dir / PROGRESS_FILE, "w") as fh:
            fh.write(json.dumps(payload) + "\n")

    def _show_progress(self, **fields: str | None) -> None:
        """Set (or, given None, drop) fields of the progress bar's postfix and redraw it at once."""
        for key, value in fields.items():
            if value is None:
                self._postfix.pop(key, None)
            else:
                self._postfix[key] = value
        if self.bar is not None:
            shown = {k: self._postfix[k] for k in POSTFIX_FIELDS if k in self._postfix}
            self.bar.set_postfix(shown, refresh=True)

    def _write_records(self) -> None:
        out = {}
        for split, evals in self.evaluations.items():
            rec = training_record(evals)
            out[split] = rec
            save_result(rec, self.run_dir / f"eval-{split}.json")
        with atomic_write(self.run_dir / "evaluations.json", "w") as fh:
            fh.write(json.dumps(out, indent=1))

    # -- the loop ------------------------------------------------------------------------------------
    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.step < self.agent_config.init_steps:
            return self.rng.uniform(
                self.act_low, self.act_high, size=(self.n_envs, *self.act_low.shape)
            ).astype(np.float32)
        return self.agent.act(obs, deterministic=False)

    def _episode(self, bar: Any = None) -> dict[str, float]:
        """One episode of every sub-env in lockstep, one update per step after the random phase."""
        cfg = self.agent_config
        # the first reset seeds the envs; its seed is also the goal seed of fixed goals
        obs, _ = self.envs.reset(seed=self.cfg.seed if self.episode == 0 else None)
        self._check_finite("observation", obs["observation"])
        ep_return = np.zeros(self.n_envs)
        ep_success = np.zeros(self.n_envs, dtype=bool)
        sums: dict[str, torch.Tensor] = {}  # on the agent's device: read once per episode
        n_updates = 0
        t0 = time.perf_counter()
        for _ in range(self.horizon):
            action = self._act(obs)
            self._check_finite("action", action)
            next_obs, reward, terminated, truncated, info = self.envs.step(action)
            self._check_finite("reward", reward)
            self._check_finite("observation", next_obs["observation"])
            self.buffer.add(obs, action, reward, next_obs, terminated)
            ep_return += reward
            ep_success |= np.asarray(info.get("success", np.zeros(self.n_envs))) > 0
            if self.step >= cfg.init_steps:
                burst = cfg.warmup_update_burst and self.step == cfg.init_steps
                stratified = cfg.batch_sampling == "per_task"
                for _ in range(cfg.init_steps if burst else cfg.updates_per_step):
                    metrics = self.agent.update(self.buffer.sample(self.rng, cfg.batch_per_task, stratified))
                    n_updates += 1
                    for k, v in metrics.items():
                        sums[k] = sums[k] + v if k in sums else v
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
        row.update({k: v / n_updates for k, v in metric_floats(sums).items()} if n_updates else {})
        row["alpha_mean"] = float(np.mean(self.agent.temperatures()[self.envs.task_ids]))
        return row

    def _check_finite(self, what: str, values: np.ndarray) -> None:
        """Refuse a NaN/inf before it reaches the env or the replay buffer (where it would poison every
        later update)."""
        rows = np.asarray(values, dtype=np.float64).reshape(self.n_envs, -1)
        bad = ~np.isfinite(rows).all(axis=1)
        if not bad.any():
            return
        i = int(np.flatnonzero(bad)[0])
        source = (
            "the agent's networks have diverged (NaN or inf weights or losses)"
            if what == "action"
            else "the environment produced it"
        )
        kept = self.kept_checkpoint("after changing what diverged (e.g. a lower learning rate)")
        raise NonFiniteTransition(
            f"non-finite {what} {rows[i].tolist()[:6]} for task {self.tasks[i]!r} at step {self.step:,} per "
            f"task: {source}. Nothing of this step was stored; {kept}"
        )

    def kept_checkpoint(self, after: str = "after freeing space") -> str:
        """What a failed run leaves: its last good checkpoint and how to continue from it."""
        if self.saved_step is None:
            return "no checkpoint was written yet"
        return (
            f"the last checkpoint (step {self.saved_step:,}) is intact; resume from it with "
            f"--resume {self.run_dir} {after}"
        )

    def run(self) -> dict[str, Any]:
        """Train to ``steps_per_task`` (or until interrupted); returns a summary dict."""
        cfg = self.cfg
        with atomic_write(self.run_dir / "config.json", "w") as fh:
            payload = {
                "train": cfg.to_dict(),
                "preset": self.preset,
                "agent": self.agent_config.to_dict(),
                "experiment": get_experiment(cfg.experiment).to_dict(),
                "deviations": {k: list(v) for k, v in cfg.deviations().items()},
                "env_settings": dict(self.envs.settings),
                "runtimes": self.runtimes,
            }
            fh.write(json.dumps(payload, indent=1))
        self.logger.config(payload)
        table = self.hparams()
        with atomic_write(self.run_dir / "hparams.md", "w") as fh:
            fh.write(table + "\n")
        resumed = self.resumed_from is not None
        verb = f"resuming at step {self.step:,} per task" if resumed else "training"
        self.say(
            f"{verb}: {self.preset} on {cfg.env_id} split={self.split} ({self.n_envs} tasks), "
            f"{self.total_steps:,} steps per task, device {self.device}, run folder {self.run_dir}"
        )
        if not resumed:  # the table is in hparams.md; print it once per run
            self.logger.text("hparams", table)
            self.say(table)
        self.say(self.buffer.summary())
        self._write_progress(None)  # not evaluating (whatever a killed process left)

        bar = None
        if cfg.progress and not self.quiet:
            from tqdm.auto import tqdm  # optional display dependency

            bar = tqdm(
                total=self.total_steps, initial=self.step, unit="step", desc="steps/task", dynamic_ncols=True
            )
        self.bar = bar
        if self.latest_success is not None:  # a resumed run shows its last evaluation
            self._show_progress(eval_succ=f"{self.latest_success:.2f}")
        self.stop.install()
        stopped = False
        t_start, step_start = time.perf_counter(), self.step
        try:
            while True:
                done = self.step >= self.total_steps
                evals = self.evaluations.get(self.split) or [(-1, None)]
                periodic = cfg.eval_every > 0 and self.step >= self.next_eval
                if periodic or (done and evals[-1][0] != self.step):  # always one at the end
                    if done:
                        self.save()  # the training is safe before anything else can fail
                    self.evaluate()
                    while cfg.eval_every > 0 and self.next_eval <= self.step:
                        self.next_eval += cfg.eval_every
                if done:
                    break
                if self.stop.requested or (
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
                self._show_progress(
                    **{
                        "env/s": f"{row['env_steps_per_s']:.0f}",
                        "upd/s": f"{row['updates_per_s']:.1f}",
                        "train_succ": f"{row['train_success']:.2f}",
                    }
                )
            path = self.save()
        finally:
            self.stop.uninstall()
            if bar is not None:
                bar.close()
                self.bar = None
            self.logger.flush()
        wall = time.perf_counter() - t_start
        steps = self.step - step_start
        summary = {
            "run_dir": str(self.run_dir),
            "checkpoint": str(path),
            "steps_per_task": self.step,
            "stopped_early": stopped,
            "signal": signal.Signals(self.stop.signum).name if self.stop.signum is not None else None,
            "wall_s": wall,
            "env_steps_per_s": steps * self.n_envs / wall if wall > 0 else float("nan"),
            "success": self.latest_success,
        }
        if self.held_out and self.evaluations.get(self.held_out):
            summary["held_out_success"] = self.evaluations[self.held_out][-1][1]["overall"]["success_rate"]
        summary["success_goals"] = "training goals" if cfg.goals == "fixed" else "new goals"
        if stopped:
            self.say(
                f"stopped at step {self.step:,} per task; continue with: "
                f"python -m agents.train --resume {self.run_dir}"
            )
        elif cfg.interpret:
            try:
                figures = write_figures(
                    self.agent,
                    self.suite,
                    self.run_dir,
                    states=buffer_states(self.buffer.state, self.buffer.size),
                    context=self.cfg.env_kwargs(),
                )
                summary["figures"] = [str(p) for p in figures]
            except ImportError as err:  # matplotlib is optional
                self.say(f"interpretability figures skipped: {err}")
        self.say(json.dumps(summary, indent=1))
        self.say(self.success_sentence(summary))
        return summary

    def success_sentence(self, summary: dict[str, Any]) -> str:
        """What the summary's success figures are, in words: on the training goals or on new goals, and
        the command that gives the other number."""
        if summary.get("success") is None:
            return "no evaluation yet"
        cfg = self.cfg
        settings = evaluation_settings(cfg.to_dict())
        how = (
            f"protocol {settings['protocol']}, {settings['episodes_per_task']} episodes per task of "
            f"{settings['max_episode_steps']} steps, seed {settings['seed']}"
        )
        if cfg.goals == "fixed":
            lines = [
                f"success {summary['success']:.3f} on its training goals (the one goal per task that seed "
                f"{cfg.seed} fixes; {how})"
            ]
        else:
            lines = [f"success {summary['success']:.3f} on new goals drawn each episode ({how})"]
        if "held_out_success" in summary:
            lines.append(f"success {summary['held_out_success']:.3f} on the held-out {self.held_out} tasks")
        if cfg.goals == "fixed":
            lines.append(
                "on new goals (each task's 50 goal variations, Meta-World's benchmark setting): bcmdp "
                f"evaluate --policy {self.run_dir} --env {cfg.env_id} --protocol metaworld --out "
                f"{self.run_dir / 'eval-new-goals.json'}"
                + (f" (add --split {self.held_out} for the held-out tasks)" if self.held_out else "")
            )
        return "\n".join(lines)

    def close(self) -> None:
        self.envs.close()
        self.logger.close()
        self.lock.release()
