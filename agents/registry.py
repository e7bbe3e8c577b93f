"""Named presets and ``make_agent``: the one place that maps a name to a config and a config to an
agent class."""

from __future__ import annotations

import difflib
from typing import Any

import torch
from gymnasium import spaces

from agents.baselines import TaskEncoderSACAgent, TaskEncoderSACConfig
from agents.care import CAREAgent, CAREConfig
from agents.sac import SACAgent, SACConfig

# Small, fast-learning settings for tests on the toy suite (not a paper setting; measured in
# docs/agents.md, the "Presets" paragraph). The toy's reward is -distance after the move, so the greedy
# step is already optimal and a short horizon (discount 0.5) loses nothing while making the critic's
# target nearly a regression of the next reward; 12 tasks multiplexed through one network need more
# width (256) and larger steps (lr 3e-3, tau 0.02) than one task; a low initial temperature (0.01)
# keeps the entropy bonus from swamping a reward whose action effect is only 0.1 per step.
_TOY = {
    "hidden_dim": 256,
    "hidden_layers": 2,
    "batch_per_task": 64,
    "init_steps": 100,
    "discount": 0.5,
    "tau": 0.02,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "init_temperature": 0.01,
}

PRESETS: dict[str, SACConfig] = {
    # the paper's settings (appendix tables 1, 2 and 8)
    "sac-mt10": SACConfig(),
    "sac-mt50": SACConfig(),
    "care-mt10": CAREConfig.for_suite(10),
    "care-mt50": CAREConfig.for_suite(50),
    # the reference implementation's choices where it differs from the paper
    "care-mt10-ref": CAREConfig.for_suite(
        10, attention="mlp", context_losses=("critic",), encoder_losses=("critic",)
    ),
    "care-mt50-ref": CAREConfig.for_suite(
        50, attention="mlp", context_losses=("critic",), encoder_losses=("critic",)
    ),
    # baselines (appendix table 3)
    "sac-te-mt10": TaskEncoderSACConfig(),
    "sac-te-mt50": TaskEncoderSACConfig(),
    # fast settings for the toy suite (tests, smoke runs)
    "sac-toy": SACConfig(**_TOY),
    "care-toy": CAREConfig(n_experts=4, mixture_mlp=False, **_TOY),
}
"""Preset name -> frozen config. Derive variants with ``PRESETS[name].replace(field=value)``."""

AGENTS: dict[str, type[SACAgent]] = {"sac": SACAgent, "care": CAREAgent, "sac-te": TaskEncoderSACAgent}
"""``config.name`` -> agent class."""


def get_config(name: str, **changes: Any) -> SACConfig:
    """A preset by name, with optional field changes; an unknown name lists the closest ones."""
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=3)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        raise KeyError(f"unknown agent preset {name!r}.{hint} Known: {', '.join(PRESETS)}")
    return PRESETS[name].replace(**changes) if changes else PRESETS[name]


def make_agent(
    name_or_config: str | SACConfig,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: str | torch.device = "auto",
    seed: int = 0,
    **changes: Any,
) -> SACAgent:
    """Build an agent from a preset name (``"care-mt10"``) or a config, and a bcmdp env's spaces."""
    config = get_config(name_or_config, **changes) if isinstance(name_or_config, str) else name_or_config
    if changes and not isinstance(name_or_config, str):
        config = config.replace(**changes)
    if config.name not in AGENTS:
        raise KeyError(f"no agent class for config name {config.name!r}; known: {', '.join(AGENTS)}")
    return AGENTS[config.name](config, observation_space, action_space, device=device, seed=seed)
