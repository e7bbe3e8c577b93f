"""Seeding and device selection without global random state."""

from __future__ import annotations

import numpy as np
import torch


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` gives CUDA when present, else CPU; anything else goes to ``torch.device``."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def fast_bf16(device: torch.device) -> bool:
    """Whether ``device`` has fast bfloat16 matmuls: a CPU with AMX tiles, or a CUDA GPU with bf16."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
        return bool(probe()) if probe is not None else False
    return False


def seed_generators(
    seed: int, device: torch.device | str = "cpu"
) -> tuple[np.random.Generator, torch.Generator]:
    """A numpy Generator (buffer sampling, random exploration) and a torch Generator (network init
    and policy noise) derived from one seed through ``np.random.SeedSequence``, so the two streams are
    independent. Nothing global is touched."""
    ss = np.random.SeedSequence(seed)
    np_seed, torch_seed = ss.spawn(2)
    rng = np.random.default_rng(np_seed)
    gen = torch.Generator(device=resolve_device(device))
    gen.manual_seed(int(torch_seed.generate_state(1, dtype=np.uint64)[0] % (2**63 - 1)))
    return rng, gen
