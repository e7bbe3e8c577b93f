"""A minimal training loop and success measure for tests and benchmarks on fast suites (the toy).

Not the trainer (``agents.train`` adds logging, evaluation through ``bcmdp.evaluation``, checkpoints
and resume); this is the paper's loop in a dozen lines: 1 env step of every task, then
``updates_per_step`` updates on a stratified batch, after ``init_steps`` uniformly random steps.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import bcmdp  # noqa: F401  (registers the environment ids)
from agents.common.buffer import ReplayBuffer
from agents.common.seeding import seed_generators
from agents.sac.agent import SACAgent
from agents.sac.config import SACConfig


def train(
    name_or_config: str | SACConfig,
    env_id: str,
    steps: int,
    seed: int = 0,
    device: str = "cpu",
    env_kwargs: dict[str, Any] | None = None,
    **changes: Any,
) -> SACAgent:
    """Train an agent for ``steps`` vector-env steps on ``gym.make_vec(env_id)``; returns the agent."""
    from agents.registry import make_agent

    envs = gym.make_vec(env_id, **(env_kwargs or {}))
    agent = make_agent(
        name_or_config, envs.single_observation_space, envs.single_action_space, device, seed, **changes
    )
    cfg = agent.config
    n = envs.num_envs
    buffer = ReplayBuffer(
        envs.single_observation_space,
        envs.single_action_space,
        min(cfg.buffer_capacity, max(steps, 1) * n + agent.spec.n_tasks),
        device=agent.device,
    )
    rng, _ = seed_generators(seed)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    obs, _ = envs.reset(seed=seed)
    valid = np.ones(n, bool)  # False for a sub-env whose next step is a NEXT_STEP autoreset
    for step in range(steps):
        if step < cfg.init_steps:
            action = rng.uniform(low, high, (n, low.shape[0])).astype(np.float32)
        else:
            action = agent.act(obs, deterministic=False)
        next_obs, reward, terminated, truncated, _ = envs.step(action)
        buffer.add(obs, action, reward, next_obs, terminated, valid=valid)
        valid = ~(terminated | truncated)
        obs = next_obs
        if step >= cfg.init_steps:
            for _ in range(cfg.updates_per_step):
                agent.update(buffer.sample(rng, cfg.batch_per_task))
    envs.close()
    agent.buffer = buffer  # type: ignore[attr-defined]  (handy for inspection in tests)
    return agent


def evaluate(
    policy: Callable[[dict[str, np.ndarray]], np.ndarray],
    env_id: str,
    episodes: int = 10,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, float]:
    """Run ``episodes`` episodes per sub-env (task) with ``policy`` (batched obs -> actions); returns the
    mean over tasks of the success rate (success at any step) and of the undiscounted episode return."""
    envs = gym.make_vec(env_id, **(env_kwargs or {}))
    n = envs.num_envs
    obs, _ = envs.reset(seed=seed)
    episode_success, episode_return = np.zeros(n), np.zeros(n)
    finished = np.zeros(n, np.int64)
    successes, returns = np.zeros(n), np.zeros(n)
    valid = np.ones(n, bool)
    while finished.min() < episodes:
        obs, reward, terminated, truncated, info = envs.step(policy(obs))
        success = np.where(info.get("_success", valid), info.get("success", 0.0), 0.0)
        episode_success = np.maximum(episode_success, success * valid)
        episode_return += reward * valid
        ended = terminated | truncated
        count = ended & (finished < episodes)
        successes += np.where(count, episode_success > 0, 0)
        returns += np.where(count, episode_return, 0.0)
        finished += count
        episode_success[ended], episode_return[ended] = 0.0, 0.0
        valid = ~ended
    envs.close()
    return {"success": float(np.mean(successes / episodes)), "return": float(np.mean(returns / episodes))}


def evaluate_success(
    agent: SACAgent, env_id: str, episodes: int = 10, seed: int = 0, env_kwargs: dict[str, Any] | None = None
) -> float:
    """Mean over tasks of the success rate of the agent's deterministic policy."""
    return evaluate(agent, env_id, episodes, seed, env_kwargs)["success"]
