"""K seeds of one run in one process: ``python -m agents.train --seeds 0-9``.

Each seed is a complete :class:`~agents.trainer.Trainer` with its own run folder, config, envs, replay
buffer, random streams, evaluations, logs and checkpoints, built and run exactly as a run of that seed
alone. What the seeds share is the work that batches: every env step of all seeds is one step of one
vector env (:class:`SeedEnvs`), and every exploration action and SAC update of all seeds is one call of
one batched agent (:class:`agents.batched.SeedBatch`).

The seeds' trainers run their own unchanged loops in threads, in lockstep: a trainer that reaches a
batched operation (``envs.reset``, ``envs.step``, ``agent.act``, ``agent.update``) hands its part to a
:class:`Lockstep` and waits; the last seed to arrive runs the operation for all of them. Only one
thread runs at a time (the others wait in the lockstep), so the trainers never touch anything
concurrently and each one's code runs in the order it runs alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import sys
import threading
import types
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from agents.batched import BatchRefusal, SeedBatch, SeedBatchError, batch_refusal, detached_state
from agents.common.config import apply_overrides
from agents.common.spaces import ObsSpec
from agents.env_process import EnvProcess
from agents.envs import make_train_envs, train_suite
from agents.registry import METHODS, get_config, make_agent, preset_for
from agents.sac.parts import MeanGradient
from agents.train_config import TrainConfig
from agents.trainer import StopRequest, Trainer
from bcmdp.io import atomic_write

SEED_ENVS = ("sync", "async")
"""Where the seeds' envs run: in this process, or each seed's in a process of its own."""
MANIFEST = "seeds.json"
"""The file in a K-seed run's folder that lists its seeds and their run folders (``--resume`` reads it)."""


def parse_seeds(spec: str) -> tuple[int, ...]:
    """``"0-9"``, ``"0,3,5"`` or ``"0-2,7"`` as a tuple of distinct seeds, in the order given."""
    seeds: list[int] = []
    for part in str(spec).replace(" ", "").split(","):
        try:
            if "-" in part[1:]:
                first, last = (int(x) for x in part.split("-", 1))
                if last < first:
                    raise ValueError
                seeds.extend(range(first, last + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise ValueError(
                f"--seeds {spec!r}: give seeds as a range and/or a list of non-negative integers, e.g. "
                "--seeds 0-9 or --seeds 0,3,5"
            ) from None
    if any(s < 0 for s in seeds):
        raise ValueError(f"--seeds {spec!r}: seeds must be 0 or more")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {spec!r} names a seed twice: each seed is one run")
    return tuple(seeds)


def new_run_refusal(cfg: TrainConfig) -> BatchRefusal | None:
    """Why the seeds of a new run of ``cfg`` cannot train as one batch
    (:func:`agents.batched.batch_refusal` of the agent config and the method's gradient rule the trainer
    would build), or None; known before any run folder is touched."""
    suite = train_suite(cfg.env_id, cfg.task)
    config = apply_overrides(get_config(preset_for(cfg.agent, suite)), cfg.agent_overrides)
    spec = ObsSpec(1, len(suite.tasks), 1, action_dim=1, action_low=(-1.0,), action_high=(1.0,))
    parts = METHODS[config.name].build(spec, config)  # the gradient rule does not depend on the sizes
    return batch_refusal(config, parts.gradient or MeanGradient())


def seed_run_dirs(cfg: TrainConfig, seeds: Sequence[int]) -> tuple[Path, list[Path]]:
    """The folder of a K-seed run and each seed's run folder in it (``s<seed>``, the sweep's layout):
    ``cfg.run_dir``, or ``runs/<env>-<preset>-seeds<first>-<last>-<time>``."""
    if cfg.run_dir:
        root = Path(cfg.run_dir)
    else:
        preset = preset_for(cfg.agent, train_suite(cfg.env_id, cfg.task))
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        root = Path("runs") / f"{cfg.env_id.split('/')[-1]}-{preset}-seeds{seeds[0]}-{seeds[-1]}-{stamp}"
    return root, [root / f"s{s}" for s in seeds]


class SeedAborted(RuntimeError):
    """Raised in a seed's thread when another seed failed: the batch cannot go on without it."""


class Lockstep:
    """Where K seed threads meet: :meth:`call` hands in one seed's part of an operation; the last seed
    to arrive runs ``fn`` on all K parts (in seed order) and every seed gets its own result back.

    A thread holds the lockstep's lock (:meth:`turn`) whenever it runs, and gives it up only while it
    waits in :meth:`call`, so exactly one seed's code runs at a time."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.cond = threading.Condition(threading.RLock())
        self._parts: dict[int, Any] = {}
        self._op: str | None = None
        self._round = 0
        self._results: tuple[list[Any] | None, BaseException | None] = (None, None)
        self.failure: str | None = None

    def turn(self) -> Any:
        """The context in which a seed's thread runs (``with lockstep.turn(): trainer.run()``)."""
        return self.cond

    def call(self, op: str, k: int, part: Any, fn: Callable[[list[Any]], list[Any]]) -> Any:
        with self.cond:
            if self.failure is not None:
                raise SeedAborted(self.failure)
            if self._op is not None and self._op != op:
                raise RuntimeError(
                    f"the seeds fell out of step: seed {k} asks for {op}, others for {self._op}"
                )
            self._op = op
            self._parts[k] = part
            this = self._round
            if len(self._parts) == self.k:
                parts = [self._parts[i] for i in range(self.k)]
                self._parts, self._op = {}, None
                try:
                    self._results = (fn(parts), None)
                except BaseException as err:  # every seed sees the failure of the shared operation
                    self._results = (None, err)
                self._round += 1
                self.cond.notify_all()
            while self._round == this:
                if self.failure is not None:
                    raise SeedAborted(self.failure)
                self.cond.wait()
            results, error = self._results
            if error is not None:
                raise error
            assert results is not None
            return results[k]

    def abort(self, why: str) -> None:
        """Release every waiting seed with :class:`SeedAborted` (``why``: what failed)."""
        with self.cond:
            if self.failure is None:
                self.failure = why
            self.cond.notify_all()


class SeedEnvs:
    """The K seeds' training envs as one vector env: ``reset`` and ``step`` take and return one entry
    per seed. Each seed's envs are the per-task vector env its run builds alone (its own seed streams
    and fixed goals), in this process or (:class:`~agents.env_process.EnvProcess`) in one of its own,
    in which case every seed's step runs at once."""

    def __init__(self, envs: Sequence[Any]) -> None:
        self.envs = list(envs)

    def reset(self, seeds: Sequence[int | None]) -> list[Any]:
        return [env.reset(seed=s) for env, s in zip(self.envs, seeds)]

    def step(self, actions: Sequence[np.ndarray]) -> list[Any]:
        if all(isinstance(env, EnvProcess) for env in self.envs):  # every process steps at once
            for env, action in zip(self.envs, actions):
                env.step_send(action)
            return [env.step_recv() for env in self.envs]
        return [env.step(a) for env, a in zip(self.envs, actions)]

    def close(self) -> None:
        for env in self.envs:
            env.close()


class _SeedEnv:
    """Seed ``k``'s view of the batch's envs: ``reset`` and ``step`` go through the lockstep; everything
    else is the seed's own vector env."""

    def __init__(self, batch: SeedTrainer, k: int, env: Any) -> None:
        self._batch, self._k, self._env = batch, k, env

    def reset(self, seed: int | None = None, options: Any = None) -> Any:
        if options is not None:
            raise ValueError("a batched seed's envs reset with a seed only (the trainer's reset)")
        return self._batch.lockstep.call("reset", self._k, seed, self._batch.envs.reset)

    def step(self, action: np.ndarray) -> Any:
        return self._batch.lockstep.call("step", self._k, action, self._batch.step_all)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


class _SeedAgent:
    """Seed ``k``'s view of the batched agent: exploration and updates go through the lockstep; acting
    deterministically (evaluation), temperatures and everything else are the seed's own agent."""

    def __init__(self, batch: SeedTrainer, k: int, agent: Any, spaces: tuple[Any, Any]) -> None:
        self._batch, self._k, self._agent, self._spaces = batch, k, agent, spaces

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickled (for evaluation workers) as a standalone copy of the seed's agent: its own tensors,
        not views of the batch's stacks (which would carry every seed's storage along)."""
        agent = self._agent
        return (_standalone_agent, (agent.config, self._spaces, detached_state(agent), str(agent.device)))

    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        if deterministic:
            return self._agent.act(obs, deterministic=True)
        return self._batch.lockstep.call("act", self._k, obs, self._batch.agents.act)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self._agent.act(obs, deterministic=True)

    def update(self, batch: Any) -> dict[str, Any]:
        return self._batch.lockstep.call("update", self._k, batch, self._batch.agents.update)

    def state_dict(self) -> dict[str, Any]:
        return detached_state(self._agent)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        raise RuntimeError("a batched seed's state is loaded before the batch is built")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._agent, name)


class SeedTrainer:
    """K trainers of one config that differ only in ``seed`` and ``run_dir``, trained as one batch.

    ``cfgs``: each seed's :class:`TrainConfig`; ``resume`` continues each seed's run folder;
    ``seed_envs``: ``sync`` (every seed's envs in this process) or ``async`` (a process per seed, all
    stepping at once); the other arguments are :class:`Trainer`'s, per seed (``on_update(k, step,
    metrics)`` sees seed ``k``'s updates). Raises :class:`agents.batched.SeedBatchError` for a method
    that cannot be batched."""

    def __init__(
        self,
        cfgs: Sequence[TrainConfig],
        resume: bool = False,
        stop_after_steps: int | None = None,
        on_update: Callable[[int, int, dict[str, Any]], None] | None = None,
        quiet: bool = False,
        overwrite: bool = False,
        seed_envs: str = "sync",
    ) -> None:
        if seed_envs not in SEED_ENVS:
            raise ValueError(f"--seed-envs must be one of {', '.join(SEED_ENVS)}, got {seed_envs!r}")
        if not cfgs:
            raise ValueError("no seeds to train")
        first = cfgs[0]
        for cfg in cfgs[1:]:
            if dataclasses.replace(cfg, seed=first.seed, run_dir=first.run_dir) != first:
                raise ValueError("the seeds of a batch must share every setting but seed and run_dir")
        if len({c.seed for c in cfgs}) != len(cfgs) or len({c.run_dir for c in cfgs}) != len(cfgs):
            raise ValueError("each seed of a batch needs its own seed and run folder")
        refused = None if resume else new_run_refusal(first)
        if refused is not None:  # before a folder is claimed (with --overwrite, its old run deleted)
            raise SeedBatchError(str(refused))
        self.quiet = quiet
        self.trainers: list[Trainer] = []
        before = FolderSnapshot([Path(c.run_dir) for c in cfgs if c.run_dir])
        try:
            for k, cfg in enumerate(cfgs):
                hook = None if on_update is None else _seed_hook(on_update, k)
                self.trainers.append(
                    Trainer(
                        cfg,
                        resume=resume,
                        stop_after_steps=stop_after_steps,
                        on_update=hook,
                        quiet=True,
                        overwrite=overwrite,
                        make_envs=EnvProcess if seed_envs == "async" else make_train_envs,
                    )
                )
            steps = {t.step for t in self.trainers}
            if len(steps) != 1:
                raise ValueError(
                    f"the seeds' checkpoints are at different steps ({sorted(steps)}): resume each seed "
                    "on its own (python -m agents.train --resume RUN_DIR/s<seed>)"
                )
            self.agents = SeedBatch([t.agent for t in self.trainers])
        except BaseException:
            self.close()
            before.take_back()  # a refused batch leaves the folders as they were
            raise
        self.k = len(self.trainers)
        self.lockstep = Lockstep(self.k)
        self.envs = SeedEnvs([t.envs for t in self.trainers])
        self._stop_signal: int | None = None
        for k, t in enumerate(self.trainers):
            spaces = (t.envs.single_observation_space, t.envs.single_action_space)
            t.agent = _SeedAgent(self, k, t.agent, spaces)  # type: ignore[assignment]
            t.envs = _SeedEnv(self, k, t.envs)  # type: ignore[assignment]
        self.bar: Any = None

    @property
    def seeds(self) -> list[int]:
        return [t.cfg.seed for t in self.trainers]

    def step_all(self, actions: list[np.ndarray]) -> list[Any]:
        """One step of every seed's envs; a stop asked for by a signal reaches every seed here, while all
        of them wait, so that they all stop at the same episode boundary."""
        out = self.envs.step(actions)
        if self._stop_signal is not None:
            for t in self.trainers:
                t.stop.signum = self._stop_signal
        if self.bar is not None:
            self.bar.update(1)
        return out

    def _handle(self, signum: int, frame: types.FrameType | None) -> None:
        if self._stop_signal is not None and signum == signal.SIGHUP:  # as for one run: never aborts
            return
        if self._stop_signal is not None:
            self.lockstep.abort(f"aborted by {signal.Signals(signum).name}")
            raise KeyboardInterrupt
        self._stop_signal = signum
        print(
            f"\n{signal.Signals(signum).name}: every seed finishes this episode, then writes its checkpoint "
            "(again aborts at once)",
            file=sys.stderr,
            flush=True,
        )

    def run(self) -> list[dict[str, Any]]:
        """Train every seed to its budget (or until stopped); returns each seed's :meth:`Trainer.run`
        summary. A seed that fails stops the others (each keeps its last checkpoint) and its error is
        raised here."""
        first = self.trainers[0]
        self.say(
            f"training {self.k} seeds {self.seeds} of {first.preset} on {first.cfg.env_id} as one batch "
            f"({first.n_envs} tasks each), {first.total_steps:,} steps per task, device {first.device}; "
            f"run folders {', '.join(str(t.run_dir) for t in self.trainers)}"
        )
        if first.cfg.progress and not self.quiet:
            from tqdm.auto import tqdm  # optional display dependency

            self.bar = tqdm(total=first.total_steps, initial=first.step, unit="step", desc="steps/task")
        summaries: list[dict[str, Any] | None] = [None] * self.k
        errors: list[BaseException | None] = [None] * self.k

        def work(k: int) -> None:
            with self.lockstep.turn():
                try:
                    summaries[k] = self.trainers[k].run()
                except BaseException as err:
                    errors[k] = err
                    if not isinstance(err, SeedAborted):
                        self.lockstep.abort(f"seed {self.seeds[k]} failed: {err}")

        threads = [
            threading.Thread(target=work, args=(k,), daemon=True, name=f"seed-{s}")
            for k, s in enumerate(self.seeds)
        ]
        previous = {}
        if threading.current_thread() is threading.main_thread():
            previous = {s: signal.signal(s, self._handle) for s in StopRequest.SIGNALS}
        try:
            for t in threads:
                t.start()
            for t in threads:
                while t.is_alive():
                    t.join(0.1)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            if self.bar is not None:
                self.bar.close()
        failed = [(k, e) for k, e in enumerate(errors) if e is not None and not isinstance(e, SeedAborted)]
        if failed:
            k, err = failed[0]
            raise err
        out = [s for s in summaries if s is not None]
        for t, s in zip(self.trainers, out):
            self.say(f"seed {t.cfg.seed}: {t.success_sentence(s).splitlines()[0]} ({t.run_dir})")
        return out

    def say(self, *args: Any) -> None:
        if not self.quiet:
            print(*args, flush=True)

    def close(self) -> None:
        for t in self.trainers:
            t.close()


class FolderSnapshot:
    """Which of ``folders`` (and of their parents) exist, and what each holds, before an attempt to build
    a batch, so that a refused attempt can take back what it added."""

    def __init__(self, folders: Sequence[Path]) -> None:
        self.entries = {f: set(os.listdir(f)) if f.is_dir() else None for f in folders}
        parents = {p for f in folders for p in (f.parent, *f.parent.parents) if not p.exists()}
        self.made_parents = sorted(parents, key=lambda p: len(p.parts), reverse=True)

    def take_back(self) -> None:
        """Delete what was added since: a folder that did not exist, or the new entries of one that did,
        then the parents that did not exist if nothing else is in them."""
        for folder, before in self.entries.items():
            if before is None:
                shutil.rmtree(folder, ignore_errors=True)
                continue
            for name in set(os.listdir(folder)) - before if folder.is_dir() else ():
                path = folder / name
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    path.unlink(missing_ok=True)
        for parent in self.made_parents:
            with contextlib.suppress(OSError):  # not empty: something else is in it now
                parent.rmdir()


def _standalone_agent(config: Any, spaces: tuple[Any, Any], state: dict[str, Any], device: str) -> Any:
    agent = make_agent(config, *spaces, device=device)
    agent.load_state_dict(state)
    return agent


def _seed_hook(
    on_update: Callable[[int, int, dict[str, Any]], None], k: int
) -> Callable[[int, dict[str, Any]], None]:
    return lambda step, metrics: on_update(k, step, metrics)


def write_manifest(root: Path, seeds: Sequence[int], run_dirs: Sequence[Path]) -> None:
    """``root/seeds.json``: the seeds of a K-seed run and their run folders (relative to ``root``)."""
    root.mkdir(parents=True, exist_ok=True)
    with atomic_write(root / MANIFEST, "w") as fh:
        payload = {"seeds": list(seeds), "run_dirs": [os.path.relpath(d, root) for d in run_dirs]}
        fh.write(json.dumps(payload, indent=1))


def read_manifest(root: Path) -> tuple[list[int], list[Path]]:
    data = json.loads((root / MANIFEST).read_text())
    return [int(s) for s in data["seeds"]], [root / d for d in data["run_dirs"]]
