"""Building blocks shared by the agents: replay buffer, batched networks, configs, devices, seeding."""

from agents.common.buffer import Batch, ReplayBuffer
from agents.common.config import Config, apply_overrides, field_docs
from agents.common.device import fast_bf16, resolve_device
from agents.common.nets import EnsembleLinear, EnsembleMLP, init_weights, mlp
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
