"""A training vector env in a process of its own: the K seeds of a batch (:mod:`agents.seeds`) step their
envs in parallel across the cores, each seed's in its own process (``--seed-envs async``).

:class:`EnvProcess` takes :func:`agents.envs.make_train_envs`'s arguments and serves the parts of the
vector-env API the trainer uses (``reset``, ``step``, ``tasks``, ``task_ids``, ``num_envs``, the single
spaces, ``settings``, ``get_resume_state`` / ``set_resume_state``, ``close``); ``step_send`` and
``step_recv`` split a step so that several processes step at once. The child ignores SIGINT: a Ctrl-C
in the terminal reaches the whole process group, and the trainer, not its envs, decides when to stop.
"""

from __future__ import annotations

import multiprocessing
import signal
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from agents.envs import make_train_envs

ATTRIBUTES = ("tasks", "task_ids", "num_envs", "single_observation_space", "single_action_space", "settings")
"""What the child reports once, at start."""


class EnvProcessError(RuntimeError):
    """The env process failed (its error, as text) or died."""


def _serve(conn: Connection, args: tuple[Any, ...]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        env = make_train_envs(*args)
        conn.send(("ok", {name: getattr(env, name) for name in ATTRIBUTES}))
    except Exception as err:
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    try:
        while True:
            command, args, kwargs = conn.recv()
            if command == "close":
                env.close()
                conn.send(("ok", None))
                return
            try:
                out = getattr(env, command)(*args, **kwargs)
                conn.send(("ok", out))
            except Exception as err:
                conn.send(("error", f"{type(err).__name__}: {err}"))
    except EOFError:  # the trainer is gone
        env.close()


class EnvProcess:
    """:func:`make_train_envs` (same arguments) run in a child process."""

    def __init__(self, *args: Any) -> None:
        ctx = multiprocessing.get_context("spawn")  # a fork of a process running torch threads can hang
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, args), daemon=True, name="bcmdp-seed-envs")
        self._proc.start()
        child.close()
        self._closed = False
        attributes = self._recv()
        for name in ATTRIBUTES:
            setattr(self, name, attributes[name])

    def _recv(self) -> Any:
        try:
            status, value = self._conn.recv()
        except EOFError:
            raise EnvProcessError(f"the env process exited (code {self._proc.exitcode})") from None
        if status != "ok":
            raise EnvProcessError(f"in the env process: {value}")
        return value

    def _call(self, command: str, *args: Any, **kwargs: Any) -> Any:
        self._conn.send((command, args, kwargs))
        return self._recv()

    def reset(self, seed: int | None = None, options: Any = None) -> Any:
        return self._call("reset", seed=seed, options=options)

    def step_send(self, action: np.ndarray) -> None:
        self._conn.send(("step", (action,), {}))

    def step_recv(self) -> Any:
        return self._recv()

    def step(self, action: np.ndarray) -> Any:
        self.step_send(action)
        return self.step_recv()

    def get_resume_state(self) -> Any:
        return self._call("get_resume_state")

    def set_resume_state(self, state: Any) -> None:
        self._call("set_resume_state", state)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._call("close")
        except (EnvProcessError, BrokenPipeError, OSError):
            pass
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
