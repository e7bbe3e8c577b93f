"""A preallocated multi-task replay buffer with stratified (per-task) sampling.

Layout: one ring per task id, so arrays are ``(n_tasks, capacity_per_task, ...)``. The task id of a
transition is its ring index; the language embedding is never copied per transition: the buffer keeps
one ``(n_tasks, D)`` table (filled from the observations it is given, or passed in) and looks rows up at
sample time. States are stored as float32 (the networks' precision).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from agents.common.device import resolve_device
from agents.common.spaces import obs_spec


@dataclass(frozen=True)
class Batch:
    """One sampled minibatch, task-major (all rows of the first present task, then the next, ...).

    ``obs`` and ``next_obs`` are dicts shaped like a batched bcmdp observation: ``observation``
    ``(B, S)`` float32, ``task_id`` ``(B,)`` int64 and, when the buffer knows the embeddings,
    ``embedding`` ``(B, D)`` float32 and the table it was looked up in, ``embedding_table``
    ``(n_tasks, D)`` (``embedding == embedding_table[task_id]``), so that a network of the context alone
    can run once per task (:func:`agents.sac.parts.per_task`). ``done`` is 1.0 only for a true
    termination (a time-limit truncation is not a terminal state and must not be stored as one).
    """

    obs: dict[str, torch.Tensor]
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: dict[str, torch.Tensor]
    done: torch.Tensor

    @property
    def task_id(self) -> torch.Tensor:
        return self.obs["task_id"]

    def __len__(self) -> int:
        return int(self.action.shape[0])


class ReplayBuffer:
    """Stratified multi-task replay buffer.

    Args:
        observation_space: a bcmdp Dict observation space (single or batched).
        action_space: the Box action space (single or batched).
        capacity: total number of transitions, split evenly over the ``n_tasks`` rings (each ring keeps
            its task's most recent ``capacity // n_tasks`` transitions).
        n_tasks: size of the task-id space; defaults to the space's ``Discrete(n)``.
        device: where sampled tensors go (``"auto"``: CUDA when present).
        embedding_table: optional ``(n_tasks, D)`` table; otherwise rows are taken from the
            ``embedding`` key of the observations passed to :meth:`add`.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        capacity: int,
        n_tasks: int | None = None,
        device: str | torch.device = "cpu",
        embedding_table: np.ndarray | None = None,
    ) -> None:
        spec = obs_spec(observation_space, action_space)
        self.n_tasks = int(n_tasks if n_tasks is not None else spec.n_tasks)
        if capacity < self.n_tasks:
            raise ValueError(f"capacity {capacity} is smaller than the number of tasks {self.n_tasks}")
        self.capacity_per_task = int(capacity) // self.n_tasks
        self.device = resolve_device(device)
        n, c = self.n_tasks, self.capacity_per_task
        self.state = np.zeros((n, c, spec.state_dim), np.float32)
        self.next_state = np.zeros((n, c, spec.state_dim), np.float32)
        self.action = np.zeros((n, c, spec.action_dim), np.float32)
        self.reward = np.zeros((n, c), np.float32)
        self.done = np.zeros((n, c), np.float32)
        self.pos = np.zeros(n, np.int64)
        self.size = np.zeros(n, np.int64)
        self.embedding_dim = spec.embedding_dim
        self.embedding_table = np.zeros((n, spec.embedding_dim), np.float32)
        self.embedding_known = np.zeros(n, bool)
        if embedding_table is not None:
            self.set_embedding_table(embedding_table)
        self._table_t: torch.Tensor | None = None

    # -- filling -----------------------------------------------------------------------------------
    def set_embedding_table(self, table: np.ndarray) -> None:
        """Use ``table[task_id]`` as every transition's embedding (shape ``(n_tasks, D)``)."""
        table = np.asarray(table, np.float32)
        if table.shape != self.embedding_table.shape:
            raise ValueError(
                f"embedding table must have shape {self.embedding_table.shape}, got {table.shape}"
            )
        self.embedding_table[...] = table
        self.embedding_known[:] = True
        self._table_t = None

    def add(
        self,
        obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: dict[str, np.ndarray],
        done: np.ndarray,
        valid: np.ndarray | None = None,
    ) -> None:
        """Store one vector-env step (``N`` rows). ``next_obs`` must be the true successor (under
        autoreset, the final observation, not the reset one); ``done`` is ``terminated`` (not
        ``truncated``); rows with ``valid == False`` (e.g. the reset step of a NEXT_STEP autoreset)
        are skipped."""
        task = np.asarray(obs["task_id"], np.int64).reshape(-1)
        rows = np.arange(task.shape[0]) if valid is None else np.flatnonzero(np.asarray(valid, bool))
        if rows.size == 0:
            return
        task = task[rows]
        if task.min() < 0 or task.max() >= self.n_tasks:
            raise ValueError(f"task ids must lie in [0, {self.n_tasks}), got {np.unique(task)}")
        if "embedding" in obs and not self.embedding_known[task].all():
            emb = np.asarray(obs["embedding"], np.float32)[rows]
            new = ~self.embedding_known[task]
            self.embedding_table[task[new]] = emb[new]
            self.embedding_known[task[new]] = True
            self._table_t = None
        # rank of each row among the rows of its task in this call (copies per task)
        counts = np.bincount(task, minlength=self.n_tasks)
        order = np.argsort(task, kind="stable")
        starts = np.cumsum(counts) - counts
        rank = np.empty_like(task)
        rank[order] = np.arange(task.size) - starts[task[order]]
        slot = (self.pos[task] + rank) % self.capacity_per_task
        self.state[task, slot] = np.asarray(obs["observation"])[rows]
        self.next_state[task, slot] = np.asarray(next_obs["observation"])[rows]
        self.action[task, slot] = np.asarray(action)[rows]
        self.reward[task, slot] = np.asarray(reward)[rows]
        self.done[task, slot] = np.asarray(done)[rows]
        self.pos = (self.pos + counts) % self.capacity_per_task
        self.size = np.minimum(self.size + counts, self.capacity_per_task)

    # -- sampling ----------------------------------------------------------------------------------
    @property
    def tasks_present(self) -> np.ndarray:
        """Task ids with at least one stored transition (a zero-shot train split holds a subset)."""
        return np.flatnonzero(self.size > 0)

    def __len__(self) -> int:
        return int(self.size.sum())

    def sample(self, rng: np.random.Generator, batch_per_task: int, stratified: bool = True) -> Batch:
        """``batch_per_task * len(tasks_present)`` transitions drawn with replacement, as tensors on the
        buffer's device. ``stratified``: ``batch_per_task`` from every task that has data, uniformly
        within its ring (bcmdp, the paper's "128 per task"); otherwise uniformly from all stored
        transitions, whatever their task (the released code's single buffer)."""
        tasks = self.tasks_present
        if tasks.size == 0:
            raise ValueError("the replay buffer is empty")
        if stratified:
            u = rng.random((tasks.size, batch_per_task))
            t_idx = np.repeat(tasks, batch_per_task)
            i_idx = (u * self.size[tasks, None]).astype(np.int64).reshape(-1)
        else:
            sizes = self.size[tasks]
            ends = np.cumsum(sizes)
            flat = (rng.random(tasks.size * batch_per_task) * ends[-1]).astype(np.int64)
            ring = np.searchsorted(ends, flat, side="right")
            t_idx = tasks[ring]
            i_idx = flat - (ends[ring] - sizes[ring])
        dev = self.device
        flat = t_idx * self.capacity_per_task + i_idx

        def to(x: np.ndarray) -> torch.Tensor:
            # to a GPU through pinned memory, asynchronously (torch reuses a pinned block only once the
            # copy out of it is done)
            t = torch.from_numpy(x)
            return t.pin_memory().to(dev, non_blocking=True) if dev.type == "cuda" else t

        def rows(a: np.ndarray) -> torch.Tensor:  # the batch's rows of an (n_tasks, capacity, ...) array
            return to(np.take(a.reshape(-1, *a.shape[2:]), flat, axis=0))

        task_t = to(t_idx)
        obs = {"observation": rows(self.state), "task_id": task_t}
        next_obs = {"observation": rows(self.next_state), "task_id": task_t}
        if self.embedding_dim and self.embedding_known[tasks].all():
            if self._table_t is None:
                self._table_t = torch.from_numpy(self.embedding_table.copy()).to(dev)
            emb = self._table_t.index_select(0, task_t)  # 7x faster than indexing with [task_t] here
            obs["embedding"] = next_obs["embedding"] = emb
            obs["embedding_table"] = next_obs["embedding_table"] = self._table_t
        return Batch(
            obs=obs,
            action=rows(self.action),
            reward=rows(self.reward),
            next_obs=next_obs,
            done=rows(self.done),
        )

    # -- accounting and checkpoints ----------------------------------------------------------------
    @property
    def nbytes(self) -> int:
        """Bytes held by the preallocated arrays."""
        arrays = (self.state, self.next_state, self.action, self.reward, self.done, self.embedding_table)
        return int(sum(a.nbytes for a in arrays))

    def summary(self) -> str:
        """One printable line: capacity, layout and memory."""
        return (
            f"ReplayBuffer: {self.n_tasks} tasks x {self.capacity_per_task:,} transitions "
            f"(state {self.state.shape[-1]}, action {self.action.shape[-1]}, float32; embeddings as one "
            f"{self.embedding_table.shape} table, looked up by task id): {self.nbytes / 2**20:,.1f} MiB"
        )

    _ARRAYS = ("state", "next_state", "action", "reward", "done")

    def state_dict(self) -> dict[str, Any]:
        """Numpy arrays (only the filled prefix of each ring) plus positions, for checkpoints."""
        m = int(self.size.max()) if self.size.size else 0
        out: dict[str, Any] = {k: getattr(self, k)[:, :m].copy() for k in self._ARRAYS}
        out.update(
            pos=self.pos.copy(),
            size=self.size.copy(),
            capacity_per_task=np.int64(self.capacity_per_task),
            embedding_table=self.embedding_table.copy(),
            embedding_known=self.embedding_known.copy(),
        )
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["capacity_per_task"]) != self.capacity_per_task:
            raise ValueError(
                f"checkpoint buffer has {int(state['capacity_per_task'])} transitions per task, "
                f"this one {self.capacity_per_task}: build the buffer with the same capacity"
            )
        for k in self._ARRAYS:
            arr = np.asarray(state[k])
            target = getattr(self, k)
            target[...] = 0
            target[:, : arr.shape[1]] = arr
        self.pos[...] = np.asarray(state["pos"])
        self.size[...] = np.asarray(state["size"])
        self.embedding_table[...] = np.asarray(state["embedding_table"])
        self.embedding_known[...] = np.asarray(state["embedding_known"])
        self._table_t = None
