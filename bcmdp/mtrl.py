"""The CARE authors' own task context, as released with their code (facebookresearch/mtrl, MIT licence).

``bcmdp/data/mtrl/`` holds, byte for byte, mtrl's Meta-World env configs (whose ``description:`` block is
the text the paper embedded) and the 768-d RoBERTa vectors its CARE read, beside mtrl's ``LICENSE``, a
``NOTICE.md`` saying what was copied from which commit, and ``manifest.json`` with each file's sha256.
This module checks those hashes before it reads a file, maps the v1 task names to bcmdp's (v3) names and
hands out the text verbatim (typos included) and the vectors exactly as released. No vector is centred,
normalised or otherwise changed here. Environments reach it through ``descriptions="mtrl"`` and
``embedding_model="mtrl-roberta"``; see ``docs/contexts.md``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bcmdp.tasks import get_task

__all__ = [
    "DATA_DIR",
    "MODEL",
    "SOURCE",
    "MtrlDataError",
    "descriptions",
    "descriptions_for",
    "manifest",
    "vectors",
]

DATA_DIR = Path(__file__).resolve().parent / "data" / "mtrl"
SOURCE = "mtrl"
"""The ``descriptions=`` value that selects mtrl's text."""
MODEL = "mtrl-roberta"
"""The ``embedding_model=`` value that selects mtrl's RoBERTa vectors."""
V1_SUFFIX = "-v1"

_ENTRY = re.compile(r"^  ([a-z0-9-]+-v1): (.+)$")


class MtrlDataError(RuntimeError):
    """A shipped mtrl file is missing, altered or not in the form bcmdp expects."""


def _unreadable(path: Path, exc: Exception) -> str:
    return f"could not read {str(path)!r} ({exc}); restore bcmdp/data/mtrl from git"


@functools.cache
def manifest() -> dict[str, Any]:
    """``bcmdp/data/mtrl/manifest.json``: source files and their sha256, name mapping, model facts."""
    path = DATA_DIR / "manifest.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise MtrlDataError(_unreadable(path, exc)) from exc


def _verified_bytes(name: str) -> bytes:
    """The bytes of a shipped file, after checking them against the manifest's sha256."""
    entries = {f["file"]: f for f in manifest()["files"]}
    path = DATA_DIR / name
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MtrlDataError(_unreadable(path, exc)) from exc
    if hashlib.sha256(data).hexdigest() != entries[name]["sha256"]:
        raise MtrlDataError(
            f"{str(path)!r} does not match its sha256 in manifest.json: it is not the file released by "
            "mtrl; restore bcmdp/data/mtrl from git"
        )
    return data


def v3_name(v1_name: str) -> str:
    """bcmdp's short name of a Meta-World v1 task name (``"door-close-v1"`` -> ``"door-close"``)."""
    if not v1_name.endswith(V1_SUFFIX):
        raise MtrlDataError(f"mtrl task name {v1_name!r} does not end in {V1_SUFFIX!r}")
    return get_task(v1_name[: -len(V1_SUFFIX)]).name


def parse_descriptions(text: str) -> dict[str, str]:
    """The ``description:`` block of an mtrl env config, keyed by v1 name, values verbatim.

    The block is a flat list of ``  name-v1: plain text`` lines; anything a plain YAML scalar could not
    hold unchanged (a quote, ``": "``, ``" #"``) is refused rather than guessed at.
    """
    lines = text.splitlines()
    try:
        start = lines.index("description:") + 1
    except ValueError as exc:
        raise MtrlDataError("the mtrl env config has no top-level 'description:' block") from exc
    out: dict[str, str] = {}
    for line in lines[start:]:
        if not line.startswith(" "):
            break
        match = _ENTRY.match(line)
        value = match.group(2) if match else ""
        if not match or value[0] in "'\"" or ": " in value or " #" in value or value != value.strip():
            raise MtrlDataError(f"unexpected line in the mtrl description block: {line!r}")
        out[match.group(1)] = value
    if not out:
        raise MtrlDataError("the mtrl description block is empty")
    return out


@functools.cache
def _descriptions() -> dict[str, str]:
    raw = parse_descriptions(_verified_bytes(manifest()["descriptions_file"]).decode("utf-8"))
    return {v3_name(k): v for k, v in raw.items()}


def descriptions() -> dict[str, str]:
    """mtrl's text for each of the 50 Meta-World tasks, keyed by bcmdp's short name, in mtrl's order."""
    return dict(_descriptions())


def descriptions_for(task_names: Sequence[str]) -> dict[str, str]:
    """mtrl's text for each of ``task_names`` (bcmdp or v3 names); the toy family has none."""
    texts = _descriptions()
    out = {}
    for task in task_names:
        spec = get_task(task)
        if spec.name not in texts:
            raise ValueError(
                f"descriptions='mtrl' has no text for {spec.name!r}: mtrl describes the 50 Meta-World tasks "
                f"only, not the {spec.family} family; leave descriptions unset (bcmdp's own text) for it"
            )
        out[spec.name] = texts[spec.name]
    return out


@functools.cache
def _vectors() -> dict[str, np.ndarray]:
    name = manifest()["vectors_file"]
    raw = json.loads(_verified_bytes(name).decode("utf-8"))
    dim = int(manifest()["dim"])
    out = {}
    for key, values in raw.items():
        exact = np.asarray(values, dtype=np.float64)
        vec = exact.astype(np.float32)
        if exact.shape != (dim,) or not np.array_equal(vec.astype(np.float64), exact):
            raise MtrlDataError(
                f"the vector of {key!r} in {name!r} is not {dim} float32 values (shape {exact.shape})"
            )
        vec.setflags(write=False)
        out[v3_name(key)] = vec
    if set(out) != set(_descriptions()):
        raise MtrlDataError(f"{name!r} and the description file name different tasks")
    return out


def vectors() -> dict[str, np.ndarray]:
    """mtrl's RoBERTa vector of each of the 50 tasks (read-only float32 ``(768,)``, exactly as released),
    keyed by bcmdp's short name, in the order of :func:`descriptions`."""
    vecs = _vectors()
    return {t: vecs[t] for t in _descriptions()}
