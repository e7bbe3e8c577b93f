"""A trained agent as a bcmdp ``Policy``, and loading one from a run folder or checkpoint.

``bcmdp evaluate --policy runs/my-run`` (or ``.../checkpoint.pt``) reaches :data:`RUN_LOADER` through
the ``bcmdp.policy_loaders`` entry point this package declares in its ``pyproject.toml``; in Python::

    from agents.policy import load_run_policy
    from bcmdp.evaluation import evaluate

    record = evaluate(load_run_policy("runs/my-run"), "bcmdp/MT10-ZS-v0", split="test", protocol="care")

The agent is rebuilt from the sizes stored in the checkpoint (no environment is built) and acts
deterministically (the tanh of the policy mean), as in the paper's evaluation.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from agents.checkpoint import CHECKPOINT_NAME, FORMAT, CheckpointError, load_checkpoint
from agents.common.spaces import obs_spec
from agents.registry import config_from_dict, make_agent


class AgentPolicy:
    """``obs -> agent.act(obs, deterministic=True)`` with the ``reset(mask)`` bcmdp's evaluation calls
    (a no-op: the agents are memoryless). ``deterministic=False`` samples from the policy instead."""

    def __init__(self, agent: Any, name: str | None = None, deterministic: bool = True) -> None:
        self.agent = agent
        self.name = name or type(agent).__name__
        self.deterministic = deterministic
        self.n_tasks = int(agent.spec.n_tasks)
        self.needs_embedding = bool(agent.spec.embedding_dim)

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
        return self.agent.act(obs, deterministic=self.deterministic)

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


def load_agent(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[Any, dict[str, Any]]:
    """``(agent, checkpoint)`` from a run folder or a checkpoint file written by ``agents.train``."""
    state = load_checkpoint(path)
    if "spaces" not in state:
        raise CheckpointError(f"{path}: the checkpoint does not record the agent's spaces; it is incomplete")
    config = config_from_dict(json.loads(state["config"]["agent"]))
    obs_space, act_space = spaces_from_payload(state["spaces"])
    agent = make_agent(config, obs_space, act_space, device=device, seed=0)
    agent.load_state_dict(state["agent"])
    return agent, state


def load_run_policy(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> AgentPolicy:
    """A deterministic :class:`AgentPolicy` from a run folder or a checkpoint file."""
    agent, state = load_agent(path, device=device)
    preset = json.loads(state["config"].get("preset", '"agent"'))
    return AgentPolicy(agent, name=f"{preset} ({state.get('env_id', '?')}, step {state['counters']['step']})")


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
        if path.is_dir():
            return (path / CHECKPOINT_NAME).is_file()
        return path.is_file() and is_agents_checkpoint(path)

    def load(self, spec: str, context: Any) -> AgentPolicy:
        return load_run_policy(spec)


RUN_LOADER = RunLoader()
