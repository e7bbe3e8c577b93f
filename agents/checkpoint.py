"""Training checkpoints: safe to load, written atomically, complete enough for an exact resume.

A checkpoint is one ``torch.save`` file that ``torch.load(path, weights_only=True)`` reads: tensors,
dicts, lists, tuples, ints, floats, strings and None only. Numpy arrays (the replay buffer) are stored
as tensors and turned back into arrays on load; random-generator states that are not tensors (numpy's
bit generator, the environments') are stored as JSON strings. Nothing is pickled, so loading a
checkpoint cannot run code.

The file is written to a temporary name in the same folder, flushed to disk, then renamed over the old
one (``os.replace``), so an interruption at any moment leaves the previous checkpoint intact.

Contents (``format_version`` 1)::

    format, format_version, created
    config          the TrainConfig and the agent config, as plain dicts
    agent           agent.state_dict(): networks, targets, temperatures, optimisers, noise generator
    buffer          the replay buffer's filled rings and positions
    rng             the trainer's numpy generator (JSON) and torch's global CPU generator
    env_rng         JSON: each training sub-env's random state, taken at an episode boundary
    counters        steps per task, episodes, updates, the next evaluation and checkpoint steps
    evaluations     the evaluation records so far (JSON)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from bcmdp.io import atomic_write

FORMAT = "bcmdp.agents.checkpoint"
FORMAT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and what to do."""


def checkpoint_path(path: str | os.PathLike[str]) -> Path:
    """``path`` itself if it is a file, ``path / checkpoint.pt`` if it is a run folder."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        hint = (
            " (the run folder has no checkpoint yet: a run writes one at its checkpoint interval "
            "and when it exits)"
            if path.name == CHECKPOINT_NAME
            else ""
        )
        raise FileNotFoundError(f"no checkpoint at {path}{hint}")
    return path


def to_safe(value: Any) -> Any:
    """Numpy arrays and scalars as tensors and Python numbers, recursively (for ``weights_only``)."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value).copy())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, Mapping):
        return {k: to_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(to_safe(v) for v in value)
    return value


def to_numpy(value: Any) -> Any:
    """Inverse of :func:`to_safe` for a state that wants numpy arrays (the replay buffer)."""
    if isinstance(value, torch.Tensor):
        return value.numpy()
    if isinstance(value, Mapping):
        return {k: to_numpy(v) for k, v in value.items()}
    return value


def numpy_rng_state(rng: np.random.Generator) -> str:
    return json.dumps(rng.bit_generator.state)


def set_numpy_rng_state(rng: np.random.Generator, state: str) -> None:
    rng.bit_generator.state = json.loads(state)


class _Sink:
    """The file ``torch.save`` writes to, keeping the ``OSError`` a write raised: torch's writer turns it
    into a ``RuntimeError`` that no longer says why (the disk was full)."""

    def __init__(self, fh: IO[bytes]) -> None:
        self.fh = fh
        self.error: OSError | None = None

    def write(self, data: bytes) -> int:
        try:
            return self.fh.write(data)
        except OSError as err:
            self.error = err
            raise

    def flush(self) -> None:
        self.fh.flush()


def save_checkpoint(path: str | os.PathLike[str], payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` (plus format tags) atomically to ``path``; returns the path. A file system that
    takes no more data is a ``bcmdp.io.WriteError`` naming the file; the previous checkpoint stays."""
    path = Path(path)
    data = {"format": FORMAT, "format_version": FORMAT_VERSION, "created": time.time(), **to_safe(payload)}
    with atomic_write(path) as fh:
        sink = _Sink(fh)
        try:
            torch.save(data, sink)
        except RuntimeError:
            if sink.error is None:
                raise
            raise sink.error from None
    return path


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint file or a run folder's ``checkpoint.pt`` with ``weights_only=True``.

    Raises :class:`CheckpointError` for a corrupt or truncated file, a file that is not a bcmdp agents
    checkpoint, or one written by a newer format version.
    """
    path = checkpoint_path(path)
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # truncated zip, unpickling error, a forbidden (non-weights) object, ...
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({type(err).__name__}: {str(err).splitlines()[0][:200]}); "
            "it may be truncated or corrupt, or not written by agents.train. Resume from an intact run "
            "folder or start a new run."
        ) from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(
            f"{path} is a torch file but not a bcmdp agents checkpoint (no format tag {FORMAT!r}); "
            "pass a run folder written by `python -m agents.train` or its checkpoint.pt"
        )
    version = data.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {version!r}; this bcmdp reads up to {FORMAT_VERSION}. "
            "Upgrade bcmdp to load it."
        )
    for key in ("config", "agent"):
        if key not in data:
            raise CheckpointError(f"{path} lacks the {key!r} section; the file is incomplete")
    return data
