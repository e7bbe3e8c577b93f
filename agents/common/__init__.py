"""Building blocks shared by the agents: replay buffer, batched networks, seeding, spaces."""

from agents.common.buffer import Batch, ReplayBuffer
from agents.common.nets import EnsembleLinear, EnsembleMLP, mlp, orthogonal_init
from agents.common.seeding import fast_bf16, resolve_device, seed_generators
from agents.common.spaces import ObsSpec, obs_spec

__all__ = [
    "Batch",
    "EnsembleLinear",
    "EnsembleMLP",
    "ObsSpec",
    "ReplayBuffer",
    "mlp",
    "obs_spec",
    "orthogonal_init",
    "fast_bf16",
    "resolve_device",
    "seed_generators",
]
