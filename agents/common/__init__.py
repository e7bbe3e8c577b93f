"""Building blocks shared by the agents: replay buffer, batched networks, configs, devices, seeding."""

from __future__ import annotations

from typing import Any

from agents.common.config import Config, apply_overrides, field_docs
from agents.common.seeding import training_rng
from agents.common.spaces import ObsSpec, obs_spec

__all__ = [
    "Batch",
    "Config",
    "EnsembleLinear",
    "EnsembleMLP",
    "ObsSpec",
    "ReplayBuffer",
    "apply_overrides",
    "fast_bf16",
    "init_weights",
    "field_docs",
    "mlp",
    "obs_spec",
    "resolve_device",
    "training_rng",
]


def __getattr__(name: str) -> Any:
    """The names of the torch modules (buffer, device, nets), imported on first use, so that the
    configs (``agents.common.config``) load without torch."""
    if name in ("Batch", "ReplayBuffer"):
        from agents.common import buffer

        return getattr(buffer, name)
    if name in ("fast_bf16", "resolve_device"):
        from agents.common import device

        return getattr(device, name)
    if name in ("EnsembleLinear", "EnsembleMLP", "init_weights", "mlp"):
        from agents.common import nets

        return getattr(nets, name)
    raise AttributeError(f"module 'agents.common' has no attribute {name!r}")
