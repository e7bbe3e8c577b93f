"""A trained agent as a bcmdp ``Policy``, and loading one from a run folder or checkpoint.

``bcmdp evaluate --policy runs/my-run`` (or ``.../checkpoint.pt``) reaches :data:`RUN_LOADER` through
the ``bcmdp.policy_loaders`` entry point this package declares in its ``pyproject.toml``; in Python::

    from agents.policy import load_run_policy
    from bcmdp.evaluation import evaluate

    record = evaluate(load_run_policy("runs/my-run"), "bcmdp/MT10-ZS-v0", split="test", protocol="care")

The agent is rebuilt from the sizes stored in the checkpoint (no environment is built) and acts
deterministically (the tanh of the policy mean), as in the paper's evaluation.

A checkpoint records where its agent fits (:func:`context_payload`): the suite's task list (what each
task id means), the observation keys and sizes, and the embedding model with the rows of the trained
tasks. Loading it for an env where it does not fit (another suite, other tasks under the same ids,
other sizes, another embedding model) is a :class:`ContextMismatch` that says which; embeddings that
differ from the trained ones are refused at the first step unless the policy option
``allow_new_embeddings=true`` asks for it (recorded in the result's ``policy_options``).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

import bcmdp
from agents.checkpoint import (
    CHECKPOINT_NAME,
    FORMAT,
    CheckpointError,
    checkpoint_path,
    load_checkpoint,
    restoring,
    to_numpy,
)
from agents.common.spaces import obs_spec
from agents.envs import evaluation_settings
from agents.policy_file import POLICY_FILE, is_policy_file, read_policy_file
from agents.registry import config_from_dict, make_agent
from agents.run_folder import read_summary
from bcmdp.embeddings import model_info

EMBEDDING_ATOL = 1e-4
"""How far an env's embedding row may be from the trained one (recomputed float32 rows differ in the
last bits across machines; rows of another model or text differ by far more)."""


class ContextMismatch(CheckpointError):
    """A trained agent evaluated where it does not fit; the message names what differs and the fix."""


class AgentPolicy:
    """``obs -> agent.act(obs, deterministic=True)`` with the ``reset(mask)`` bcmdp's evaluation calls
    (a no-op: the agents are memoryless). ``deterministic=False`` samples from the policy instead."""

    def __init__(
        self,
        agent: Any,
        name: str | None = None,
        deterministic: bool = True,
        embeddings: Mapping[int, np.ndarray] | None = None,
        embedding_model: str | None = None,
    ) -> None:
        self.agent = agent
        self.name = name or type(agent).__name__
        self.deterministic = deterministic
        self.n_tasks = int(agent.spec.n_tasks)
        self.needs_embedding = bool(agent.spec.embedding_dim)
        self.embeddings = None
        """``(n_tasks, D)`` rows the agent trained with (NaN for tasks it never saw), or None: no check."""
        if embeddings:
            table = np.full((self.n_tasks, int(agent.spec.embedding_dim)), np.nan, np.float32)
            for task_id, row in embeddings.items():
                table[int(task_id)] = row
            self.embeddings = table
        self.embedding_model = embedding_model

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        if self.needs_embedding and "embedding" not in obs:
            raise KeyError(
                f"{self.name} reads the task's language embedding, but the observation has only "
                f"{sorted(obs)}: build the env with the default context (task_id and embedding)"
            )
        task_id = np.asarray(obs["task_id"])
        if task_id.size and (task_id.max() >= self.n_tasks or task_id.min() < 0):
            raise ValueError(
                f"{self.name} was trained on a suite of {self.n_tasks} task ids, got ids "
                f"{np.unique(task_id).tolist()}: evaluate it on an env of the same suite"
            )
        if self.embeddings is not None and "embedding" in obs:
            self._check_embeddings(task_id.reshape(-1), np.asarray(obs["embedding"], np.float32))
        return self.agent.act(obs, deterministic=self.deterministic)

    def _check_embeddings(self, task_id: np.ndarray, given: np.ndarray) -> None:
        trained = self.embeddings[task_id]
        known = ~np.isnan(trained).any(axis=1)
        far = known & (np.abs(given - np.nan_to_num(trained)).max(axis=1) > EMBEDDING_ATOL)
        if far.any():
            i = int(np.flatnonzero(far)[0])
            raise ValueError(
                f"obs['embedding'] of task id {int(task_id[i])} is not the embedding {self.name} was trained "
                f"with (model {self.embedding_model}): this env describes or embeds the tasks differently "
                "(embedding_model=, descriptions=). Evaluate with the run's own context, or pass the policy "
                "option allow_new_embeddings=true (--policy-option allow_new_embeddings=true) to evaluate "
                "on these embeddings on purpose"
            )

    def reset(self, mask: np.ndarray) -> None:
        pass

    def __repr__(self) -> str:
        return f"AgentPolicy({self.name})"


def spaces_payload(observation_space: spaces.Dict, action_space: spaces.Box) -> dict[str, Any]:
    """The sizes an agent is built from, as plain data for a checkpoint."""
    spec = obs_spec(observation_space, action_space)
    return {
        "state_dim": spec.state_dim,
        "n_tasks": spec.n_tasks,
        "embedding_dim": spec.embedding_dim,
        "action_low": list(spec.action_low),
        "action_high": list(spec.action_high),
    }


def spaces_from_payload(p: dict[str, Any]) -> tuple[spaces.Dict, spaces.Box]:
    """Observation and action spaces with the stored sizes (bounds of the state are not needed)."""
    obs = {
        "observation": spaces.Box(-np.inf, np.inf, shape=(int(p["state_dim"]),), dtype=np.float64),
        "task_id": spaces.Discrete(int(p["n_tasks"])),
    }
    if int(p["embedding_dim"]):
        obs["embedding"] = spaces.Box(-np.inf, np.inf, shape=(int(p["embedding_dim"]),), dtype=np.float32)
    low = np.asarray(p["action_low"], np.float32)
    high = np.asarray(p["action_high"], np.float32)
    return spaces.Dict(obs), spaces.Box(low, high, dtype=np.float32)


def context_payload(
    suite_tasks: Sequence[str],
    observation_space: spaces.Dict,
    embedding_table: np.ndarray,
    embedding_known: np.ndarray,
    embedding_model: str | None = None,
) -> dict[str, Any]:
    """Where a trained agent fits, for its checkpoint: the suite's task list (what each task id means),
    the observation keys, and the embedding model with the rows of the tasks it trained on (and their
    sha256)."""
    ids = np.flatnonzero(np.asarray(embedding_known, bool))
    rows = np.ascontiguousarray(np.asarray(embedding_table, np.float32)[ids])
    out: dict[str, Any] = {
        "suite_tasks": list(suite_tasks),
        "observation_keys": sorted(observation_space.spaces),
        "embedding_model": None,
        "embedding_weights_sha256": None,
        "embedding_task_ids": ids.tolist(),
        "embedding_rows": rows,
        "embedding_sha256": hashlib.sha256(rows.tobytes()).hexdigest(),
    }
    if "embedding" in observation_space.spaces:
        info = model_info(embedding_model)
        out["embedding_model"] = info.get("model")
        out["embedding_weights_sha256"] = info.get("weights_sha256")
    return out


def check_fits(state: Mapping[str, Any], context: Any, allow_new_embeddings: bool = False) -> None:
    """Raise :class:`ContextMismatch` unless the checkpoint's agent fits the env of ``context`` (a
    ``bcmdp.evaluation.PolicyContext``): the same suite task list, observation keys and sizes, actions,
    and embedding model (the last may be allowed explicitly)."""
    train = json.loads(state["config"]["train"])
    fits = state.get("context") or {}
    trained_on = state.get("env_id", train["env_id"])
    env_kwargs = dict(getattr(context, "env_kwargs", {}) or {})
    env_suite = bcmdp.suite_of(context.env_id, task=env_kwargs.get("task"))
    suite_tasks = list(fits.get("suite_tasks") or bcmdp.suite_of(trained_on, task=train.get("task")).tasks)
    if list(env_suite.tasks) != suite_tasks:
        differ = next(
            (i for i, (a, b) in enumerate(zip(suite_tasks, env_suite.tasks)) if a != b),
            min(len(suite_tasks), len(env_suite.tasks)),
        )
        here = env_suite.tasks[differ] if differ < len(env_suite.tasks) else "nothing"
        there = suite_tasks[differ] if differ < len(suite_tasks) else "nothing"
        raise ContextMismatch(
            f"the run was trained on {trained_on}, whose {len(suite_tasks)} task ids mean "
            f"{_short(suite_tasks)}; {context.env_id} has {len(env_suite.tasks)} task ids and id {differ} "
            f"means {here!r} there, {there!r} in training: the agent would act on other tasks under the same "
            "ids. Evaluate it on an id of the same suite (its zero-shot id's test split for held-out tasks)"
        )
    p = state["spaces"]
    obs = context.observation_space
    keys = fits.get("observation_keys") or ["observation", "task_id"] + (
        ["embedding"] if int(p["embedding_dim"]) else []
    )
    needed = [k for k in ("observation", "task_id", "embedding") if k in keys]
    missing = [k for k in needed if k not in getattr(obs, "spaces", {})]
    if missing:
        raise ContextMismatch(
            f"the agent reads obs keys {needed}, this env's observation lacks {missing}: evaluate with the "
            "context the run trained with (bcmdp's default: task_id and embedding)"
        )
    trained_model = fits.get("embedding_model")
    if "embedding" in needed and trained_model is not None and not allow_new_embeddings:
        here_model = model_info(env_kwargs.get("embedding_model"))
        if (here_model.get("model"), here_model.get("weights_sha256")) != (
            trained_model,
            fits.get("embedding_weights_sha256"),
        ):
            hint = json.dumps({"embedding_model": trained_model})
            raise ContextMismatch(
                f"the agent was trained on embeddings of {trained_model}, this env embeds the tasks with "
                f"{here_model.get('model')}: pass --env-kwargs '{hint}', or the policy option "
                "allow_new_embeddings=true to evaluate it on the other model on purpose"
            )
    sizes = {
        "observation": (int(p["state_dim"]), int(obs["observation"].shape[-1])),
        "task_id": (int(p["n_tasks"]), int(getattr(obs["task_id"], "n", -1))),
    }
    if "embedding" in needed:
        sizes["embedding"] = (int(p["embedding_dim"]), int(obs["embedding"].shape[-1]))
    for key, (trained, here) in sizes.items():
        if trained != here:
            raise ContextMismatch(
                f"the agent's input obs[{key!r}] has size {trained}, this env's has {here}: the agent does "
                f"not fit {context.env_id} as built (check embedding_model= and context=)"
            )
    low = np.asarray(p["action_low"])
    if tuple(context.action_space.shape) != low.shape:
        raise ContextMismatch(
            f"the agent acts in {low.shape[0]} dimensions, this env in {context.action_space.shape}"
        )


def _short(names: Sequence[str]) -> str:
    return "[" + ", ".join(repr(n) for n in names[:3]) + (", ...]" if len(names) > 3 else "]")


def load_agent(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[Any, dict[str, Any]]:
    """``(agent, checkpoint)`` from a run folder, a checkpoint file written by ``agents.train`` or a policy
    file (:mod:`agents.policy_file`: only the actor and what it reads are loaded; the critics keep their
    initial weights, and the returned dict is the file's, in the checkpoint's layout)."""
    policy_file = policy_file_of(path)
    state = read_policy_file(policy_file) if policy_file else load_checkpoint(path)
    if "spaces" not in state:
        raise CheckpointError(f"{path}: the checkpoint does not record the agent's spaces; it is incomplete")
    source = policy_file or checkpoint_path(path)
    with restoring(source, "agent config"):
        config = config_from_dict(json.loads(state["config"]["agent"]))
        obs_space, act_space = spaces_from_payload(state["spaces"])
        agent = make_agent(config, obs_space, act_space, device=device, seed=0)
    with restoring(source, "agent"):
        if policy_file:
            agent.actor.load_state_dict(state["actor"]["actor"])
            agent.actor_encoder.load_state_dict(state["actor"]["actor_encoder"])
        else:
            agent.load_state_dict(state["agent"])
    return agent, state


def policy_file_of(path: str | os.PathLike[str]) -> Path | None:
    """The policy file ``path`` is, or that a run folder without a checkpoint holds (an exported run),
    else None (a checkpoint, a run folder with one, or neither)."""
    path = Path(path)
    if path.is_dir() and not (path / CHECKPOINT_NAME).is_file():
        path = path / POLICY_FILE
    return path if is_policy_file(path) else None


def load_run_policy(
    path: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    context: Any = None,
    allow_new_embeddings: bool = False,
) -> AgentPolicy:
    """A deterministic :class:`AgentPolicy` from a run folder or a checkpoint file.

    With ``context`` (a ``bcmdp.evaluation.PolicyContext``) the run is first checked to fit that env
    (:func:`check_fits`), and the policy refuses embeddings other than the trained ones unless
    ``allow_new_embeddings``."""
    agent, state = load_agent(path, device=device)
    if context is not None:
        check_fits(state, context, allow_new_embeddings=allow_new_embeddings)
    preset = json.loads(state["config"].get("preset", '"agent"'))
    name = f"{preset} ({state.get('env_id', '?')}, step {state['counters']['step']})"
    fits = to_numpy(state.get("context") or {})
    embeddings = None
    if context is not None and not allow_new_embeddings and fits.get("embedding_task_ids"):
        embeddings = dict(zip(fits["embedding_task_ids"], np.asarray(fits["embedding_rows"])))
    return AgentPolicy(agent, name=name, embeddings=embeddings, embedding_model=fits.get("embedding_model"))


def is_agents_checkpoint(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a file written by :func:`agents.checkpoint.save_checkpoint`, decided by its
    content without unpickling anything: a torch zip archive whose pickled record names the format tag."""
    try:
        with zipfile.ZipFile(path) as archive:
            records = [n for n in archive.namelist() if n.endswith("/data.pkl")]
            return len(records) == 1 and FORMAT.encode() in archive.read(records[0])
    except (OSError, zipfile.BadZipFile):
        return False


class RunLoader:
    """The ``bcmdp.policy_loaders`` entry point of this package: run folders of ``agents.train`` and
    their checkpoint files (decided by content, whatever the file is called)."""

    name = "agents"

    def claims(self, spec: str) -> bool:
        path = Path(spec)
        if policy_file_of(path) is not None:
            return True
        if path.is_dir():
            return (path / CHECKPOINT_NAME).is_file()
        return path.is_file() and is_agents_checkpoint(path)

    def load(self, spec: str, context: Any) -> AgentPolicy:
        options = dict(getattr(context, "options", {}) or {})
        unknown = sorted(set(options) - {"allow_new_embeddings"})
        if unknown:
            raise ValueError(f"the agents loader takes the policy option allow_new_embeddings, not {unknown}")
        allow = str(options.get("allow_new_embeddings", "false")).lower() in ("1", "true", "yes")
        return load_run_policy(spec, context=context, allow_new_embeddings=allow)

    def defaults(self, spec: str) -> dict[str, Any]:
        """The run's own evaluation settings (protocol, episodes, steps, goals, seed, env keywords): what
        its periodic evaluations used, so by default it is scored on its training goals. They are read
        from the checkpoint or the policy file (the agent that is evaluated), never from the editable
        ``config.json``."""
        policy_file = policy_file_of(spec)
        if policy_file is not None:
            return evaluation_settings(json.loads(read_policy_file(policy_file)["config"]["train"]))
        return evaluation_settings(read_summary(spec).train)


RUN_LOADER = RunLoader()
