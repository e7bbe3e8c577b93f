"""Policy files: a trained agent's actor and what it reads, in a small safetensors file with no pickle.

A training checkpoint (``checkpoint.pt``) holds everything a resume needs, the replay buffer included
(hundreds of MB). A policy file holds what acting needs: the actor's weights and those of the network
it reads (the shared encoder, or the actor's own), plus, in the file's JSON header, the agent config,
the spaces' sizes, the run's TrainConfig (its evaluation settings are the file's defaults) and where
the agent fits (the suite's task list, observation keys, embedding model; the trained tasks' embedding
rows are a tensor). ``bcmdp evaluate --policy FILE`` loads it through the ``agents`` policy loader.

The format is `safetensors <https://github.com/huggingface/safetensors>`_: an 8-byte header length, a
JSON header naming each tensor's dtype, shape and byte range, then the raw bytes. Reading it parses
JSON and copies bytes; nothing is unpickled, so a policy file cannot run code.

Tensors: ``actor.<name>`` (the actor's ``state_dict``), ``actor_encoder.<name>`` (the network the actor
reads: the encoder it shares with the critics, or its own), ``context.embedding_rows``. Metadata: the
key ``bcmdp`` holds the JSON header (``format``, ``format_version`` and the rest, below).
"""

from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

import bcmdp
from agents.checkpoint import CheckpointError, check_format_version, load_checkpoint
from bcmdp.io import atomic_write

POLICY_FILE = "policy.safetensors"
"""The name a run's exported policy has beside its records."""
POLICY_FORMAT = "bcmdp.agents.policy"
POLICY_FORMAT_VERSION = 1
_MAX_HEADER_BYTES = 100 * 2**20
"""A safetensors header longer than this is not one of ours (the JSON of a policy file is a few KB)."""
_NETS = ("actor", "actor_encoder")


class PolicyFileError(CheckpointError):
    """A policy file that cannot be used; the message names the file and what to do."""


def policy_payload(
    state: Mapping[str, Any], run_dir: str | None = None
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors and JSON header of a policy file, from a training checkpoint's contents. ``run_dir``:
    what the header's training config names as the run's folder instead of the path it trained in (an
    export's relative one)."""
    nets = state["agent"]["nets"]
    # the network the actor reads: its own stack when it has one, else the encoder it shares
    reads = "actor_encoder." if any(k.startswith("actor_encoder.") for k in nets) else "encoder."
    tensors = {k: v for k, v in nets.items() if k.startswith("actor.")}
    tensors.update({"actor_encoder." + k[len(reads) :]: v for k, v in nets.items() if k.startswith(reads)})
    context = dict(state.get("context") or {})
    rows = context.pop("embedding_rows", None)
    if rows is not None and rows.numel():
        tensors["context.embedding_rows"] = rows
    header = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "created": time.time(),
        "bcmdp_version": bcmdp.__version__,
        "preset": json.loads(state["config"]["preset"]),
        "agent": json.loads(state["config"]["agent"]),
        "train": json.loads(state["config"]["train"]),
        "spaces": state["spaces"],
        "env_id": state.get("env_id"),
        "split": state.get("split"),
        "tasks": list(state.get("tasks", [])),
        "step": int(state["counters"]["step"]),
        "context": context,
    }
    if run_dir is not None:
        header["train"]["run_dir"] = run_dir
    return {k: v.detach().contiguous() for k, v in tensors.items()}, header


def export_policy(
    run: str | os.PathLike[str], out: str | os.PathLike[str] | None = None, run_dir: str | None = None
) -> Path:
    """Write the policy file of a run folder's (or checkpoint file's) agent to ``out`` (default: the run
    folder's ``policy.safetensors``), atomically; returns its path. ``run_dir``: what the header's training
    config names as the run's folder instead of the path it trained in (an export's relative one)."""
    run = Path(run)
    path = Path(out) if out is not None else (run if run.is_dir() else run.parent) / POLICY_FILE
    write_policy(path, *policy_payload(load_checkpoint(run), run_dir))
    return path


def write_policy(
    path: str | os.PathLike[str], tensors: Mapping[str, torch.Tensor], header: dict[str, Any]
) -> None:
    """Write a policy file from :func:`policy_payload`'s tensors and header, atomically."""
    data = save_safetensors(dict(tensors), metadata={"bcmdp": json.dumps(header)})
    with atomic_write(path) as fh:
        fh.write(data)


def same_policy(
    path: str | os.PathLike[str], tensors: Mapping[str, torch.Tensor], header: dict[str, Any]
) -> bool:
    """Whether the policy file at ``path`` holds these tensors and this header, its creation time aside."""
    theirs = policy_header(path)
    if theirs is None:
        return False
    try:
        stored = load_safetensors(Path(path).read_bytes())
    except Exception:  # a damaged file is not the same policy
        return False
    ours = json.loads(json.dumps(header))  # as the file would hold it (tuples as lists)
    theirs.pop("created", None)
    ours.pop("created", None)
    if theirs != ours:
        return False
    return stored.keys() == tensors.keys() and all(torch.equal(stored[k], tensors[k]) for k in tensors)


def policy_header(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The JSON header of a policy file, read from the file's first bytes; None for any other file."""
    try:
        with open(path, "rb") as fh:
            (size,) = struct.unpack("<Q", fh.read(8))
            if size > _MAX_HEADER_BYTES:
                return None
            meta = json.loads(fh.read(size)).get("__metadata__") or {}
            header = json.loads(meta["bcmdp"])
    except (OSError, struct.error, ValueError, KeyError, TypeError, AttributeError):
        return None
    return header if isinstance(header, dict) and header.get("format") == POLICY_FORMAT else None


def is_policy_file(path: str | os.PathLike[str]) -> bool:
    return Path(path).is_file() and policy_header(path) is not None


def read_policy_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A policy file as a checkpoint-like dict: ``config`` (JSON strings, as a checkpoint has them),
    ``spaces``, ``env_id``, ``split``, ``tasks``, ``counters["step"]``, ``context`` (with its embedding
    rows) and ``actor``: ``{"actor": state_dict, "actor_encoder": state_dict}``."""
    header = policy_header(path)
    if header is None:
        raise PolicyFileError(
            f"{path} is not a bcmdp policy file (a safetensors file whose header names {POLICY_FORMAT!r}); "
            "export one from a run folder with `python -m agents.export_policy RUN_DIR`"
        )
    check_format_version(path, header.get("format_version"), POLICY_FORMAT_VERSION, "policy", PolicyFileError)
    try:
        tensors = load_safetensors(Path(path).read_bytes())
    except Exception as err:  # truncated or damaged byte ranges
        raise PolicyFileError(f"{path} is damaged ({type(err).__name__}: {err}); export it again") from err
    nets: dict[str, dict[str, torch.Tensor]] = {name: {} for name in _NETS}
    for key, value in tensors.items():
        net, _, name = key.partition(".")
        if net in nets:
            nets[net][name] = value
    context = dict(header["context"])
    if "context.embedding_rows" in tensors:
        context["embedding_rows"] = tensors["context.embedding_rows"]
    return {
        "config": {k: json.dumps(header[k]) for k in ("train", "agent", "preset")},
        "spaces": header["spaces"],
        "env_id": header["env_id"],
        "split": header["split"],
        "tasks": header["tasks"],
        "counters": {"step": header["step"]},
        "context": context,
        "actor": nets,
    }
