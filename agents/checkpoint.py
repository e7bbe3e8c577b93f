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
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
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


def check_format_version(
    path: str | os.PathLike[str],
    version: Any,
    newest: int,
    what: str,
    error: type[CheckpointError] = CheckpointError,
) -> None:
    """Refuse a file whose ``format_version`` is not a number this bcmdp reads (up to ``newest``)."""
    if not isinstance(version, int) or version > newest:
        raise error(
            f"{path} has {what} format version {version!r}; this bcmdp reads up to {newest}. Upgrade bcmdp "
            "to load it."
        )


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu", mmap: bool = False
) -> dict[str, Any]:
    """Read a checkpoint file or a run folder's ``checkpoint.pt`` with ``weights_only=True``.

    Raises :class:`CheckpointError` for a corrupt or truncated file, a file that is not a bcmdp agents
    checkpoint, one written by a newer format version, or one whose counters are not a run's.
    ``mmap=True`` maps the tensors instead of reading them (for a reader that needs only the counters
    and the config).
    """
    path = checkpoint_path(path)
    if path.stat().st_size == 0:
        raise CheckpointError(
            f"{path} is empty (0 bytes), not a checkpoint: a copy or a disk that failed left it so. Resume "
            "from an intact run folder or start a new run."
        )
    try:
        data = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as err:  # truncated zip, unpickling error, a forbidden (non-weights) object, ...
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({describe_error(err)}); it may be truncated or corrupt, "
            "or not written by agents.train. Resume from an intact run folder or start a new run."
        ) from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(
            f"{path} is a torch file but not a bcmdp agents checkpoint (no format tag {FORMAT!r}); "
            "pass a run folder written by `python -m agents.train` or its checkpoint.pt"
        )
    check_format_version(path, data.get("format_version"), FORMAT_VERSION, "checkpoint")
    for key in ("config", "agent"):
        if key not in data:
            raise CheckpointError(f"{path} lacks the {key!r} section; the file is incomplete")
    if "counters" in data:
        check_counters(data, path)
    return data


def describe_error(err: BaseException, limit: int = 200) -> str:
    """``TypeName: the line of its message that says what is wrong`` (the type alone for no message;
    for a ``load_state_dict`` error, its first fault rather than its heading)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if len(lines) > 1 and lines[0].startswith("Error(s) in loading state_dict"):
        lines = lines[1:]
    return f"{type(err).__name__}: {lines[0][:limit]}" if lines else type(err).__name__


def check_counters(data: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Raise :class:`CheckpointError` unless the checkpoint's step counters are those of a run of its own
    config: whole numbers, the step within the budget (rounded up to whole episodes), the next evaluation
    and checkpoint at most one interval ahead, the evaluations at steps already trained. An edited
    counter would otherwise make a resume train past its budget, or loop for ever to catch up."""
    try:
        train = json.loads(data["config"]["train"])
        c = data["counters"]
        names = ("step", "episode", "next_eval", "next_checkpoint", "total_steps")
        values = {name: c[name] for name in names}
        horizon, budget = int(train["max_episode_steps"]), int(train["steps_per_task"])
        every = {"next_eval": int(train["eval_every"]), "next_checkpoint": int(train["checkpoint_every"])}
        evaluations = json.loads(data.get("evaluations") or "{}")
        evaluated = [int(s) for records in evaluations.values() for s, _ in records]
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"{path}: its config or counters cannot be read ({describe_error(err)}); the file was edited or "
            "is corrupt. Resume from an intact run folder or start a new run."
        ) from err
    wrong = [f"{k} {v!r}" for k, v in values.items() if isinstance(v, bool) or not isinstance(v, int)]
    if not wrong:
        step, total = values["step"], values["total_steps"]
        if horizon < 1 or total != -(-budget // horizon) * horizon:
            wrong.append(f"total_steps {total:,} (its config's budget: {budget:,} in episodes of {horizon})")
        if not 0 <= step <= total:
            wrong.append(f"step {step:,} (the budget is {total:,})")
        if not 0 <= values["episode"] <= step:
            wrong.append(f"episode {values['episode']:,} at step {step:,}")
        for name, interval in every.items():
            if not (0 if name == "next_eval" else 1) <= values[name] <= step + max(interval, 0):
                wrong.append(f"{name} {values[name]:,} at step {step:,} (every {interval:,})")
        if any(s < 0 or s > step for s in evaluated):
            wrong.append(f"evaluations at steps {sorted(set(evaluated))} beyond step {step:,}")
    if wrong:
        raise CheckpointError(
            f"{path}: its counters are not those of a run ({'; '.join(wrong)}); the file was edited or is "
            "corrupt. Resume from an intact run folder or start a new run."
        )


@contextmanager
def restoring(path: str | os.PathLike[str], what: str) -> Iterator[None]:
    """Around the code that rebuilds ``what`` (the agent, its config, the replay buffer) from the
    checkpoint ``path``: a part that does not fit (other sizes, missing or unknown keys or fields) is a
    :class:`CheckpointError` naming the file instead of a ``load_state_dict`` traceback."""
    try:
        yield
    except CheckpointError:
        raise
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError, AttributeError) as err:
        raise CheckpointError(
            f"{path}: its {what} does not fit ({describe_error(err)}); the file was edited, or written by "
            "another version of agents. Resume from an intact run folder or start a new run."
        ) from err
