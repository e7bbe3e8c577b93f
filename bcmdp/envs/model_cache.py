"""Compiled MuJoCo models, cached on disk in MuJoCo's binary format (``.mjb``).

Compiling an MJCF file (meshes, convex hulls, textures) is most of the time it takes to build a
Meta-World env; loading the compiled model is several times faster. :func:`load_model` returns the
model of an XML file, from ``cache_root()/mujoco-models`` when an entry exists for it, else compiled
and then stored there.

An entry's key is a SHA-256 over MuJoCo's version and the content of every file the model reads:
the XML, the files it includes (recursively) and the assets they name (meshes, textures, height
fields, skins), so editing any of them, or upgrading MuJoCo, selects a new entry. Each ``.mjb`` has
a small JSON sidecar with its size and CRC-32; a missing, truncated, unreadable or mismatching entry is
compiled again and rewritten, never an error. Writes are atomic (:func:`bcmdp.io.atomic_write`) but
not fsynced (the check above catches what a power cut may leave); a cache folder that cannot be
written is warned about once and the compiled model is used as is. :func:`load_model` may be called
from several threads (MuJoCo releases the GIL while compiling or loading); threads asking for the same
model take turns, so it is compiled once and the others read its entry.
A model loaded from an entry is MuJoCo's own serialisation of the compiled model: the same numbers,
so the same trajectories, as the XML (``tests/envs/test_model_cache.py``). A Meta-World entry takes
20 to 27 MB (meshes, textures), MT50's 1.1 GB; ``BCMDP_MODEL_CACHE=0`` turns the cache off.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings
import xml.etree.ElementTree as ElementTree
import zlib
from pathlib import Path

import mujoco
import numpy as np

from bcmdp.io import atomic_write, cache_root

FORMAT = "bcmdp-mjb-1"
"""Changes whenever the layout of an entry changes, so old entries are never misread."""
_file_digests: dict[tuple[str, int, int], str] = {}
_warned_unwritable: set[Path] = set()
_buffers = threading.local()  # per thread: the bytes of the last entry saved (see _buffer)
_key_locks: dict[str, threading.Lock] = {}
_key_locks_guard = threading.Lock()


def cache_folder() -> Path:
    """Where compiled models are kept: ``<bcmdp cache>/mujoco-models``."""
    return cache_root() / "mujoco-models"


def load_model(xml_path: str | os.PathLike[str]) -> mujoco.MjModel:
    """The compiled model of ``xml_path``: from a valid cache entry, else compiled (and cached)."""
    xml_path = Path(xml_path).resolve()
    if os.environ.get("BCMDP_MODEL_CACHE", "1") == "0":
        return mujoco.MjModel.from_xml_path(str(xml_path))
    key = model_key(xml_path)
    entry = cache_folder() / f"{key}.mjb"
    with _key_lock(key):  # a second thread asking for the same model reads the entry the first wrote
        model = _read_entry(entry)
        if model is None:
            model = mujoco.MjModel.from_xml_path(str(xml_path))
            _write_entry(entry, model, xml_path)
    return model


def _key_lock(key: str) -> threading.Lock:
    with _key_locks_guard:
        return _key_locks.setdefault(key, threading.Lock())


def model_key(xml_path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of the cache format, MuJoCo's version and the content of every file the model reads."""
    xml_path = Path(xml_path).resolve()
    digest = hashlib.sha256(f"{FORMAT}\0mujoco {mujoco.__version__}\0".encode())
    for name, content in sorted(_model_files(xml_path).items()):
        digest.update(f"{name}\0{content}\0".encode())
    return digest.hexdigest()


def _model_files(xml_path: Path) -> dict[str, str]:
    """``{path relative to the model's folder (or ``missing:<reference>``): content digest}``.

    MuJoCo resolves ``file=`` references against the main file's folder (assets also under the
    compiler's ``meshdir``/``texturedir``/``assetdir``). Every candidate that exists is hashed, the
    including file's folder too, so either reading of a nested reference is covered.
    """
    root = str(xml_path.parent)
    documents: list[tuple[str, ElementTree.ElementTree]] = []
    pending, seen = [str(xml_path)], set()
    while pending:  # the XML files: the model and what it includes, recursively
        path = pending.pop()
        if path in seen:
            continue
        seen.add(path)
        tree = ElementTree.parse(path)
        documents.append((path, tree))
        for element in tree.iter("include"):
            pending += _existing(root, path, element.get("file", ""), [""])
    prefixes = {"meshdir": [""], "texturedir": [""]}
    for _, tree in documents:
        for compiler in tree.iter("compiler"):
            for kind in prefixes:
                for attribute in (kind, "assetdir"):
                    if compiler.get(attribute):
                        prefixes[kind].append(compiler.get(attribute))
    files = {os.path.relpath(path, root): _digest(path) for path, _ in documents}
    for path, tree in documents:
        for element in tree.iter():
            reference = element.get("file")
            if reference is None or element.tag == "include":
                continue
            kind = "texturedir" if element.tag == "texture" else "meshdir"
            found = _existing(root, path, reference, prefixes[kind])
            if not found:
                files[f"missing:{reference}"] = ""
            files.update((os.path.relpath(f, root), _digest(f)) for f in found)
    return files


def _existing(root: str, including: str, reference: str, prefixes: list[str]) -> list[str]:
    """The files ``reference`` may name: under ``root`` (plus each prefix) or the including file's folder."""
    candidates = {os.path.normpath(os.path.join(root, prefix, reference)) for prefix in prefixes}
    candidates.add(os.path.normpath(os.path.join(os.path.dirname(including), reference)))
    return sorted(c for c in candidates if os.path.isfile(c))


def _digest(path: str) -> str:
    """SHA-256 of a file's bytes, remembered per (path, modification time, size) for this process."""
    stat = os.stat(path)
    key = (path, stat.st_mtime_ns, stat.st_size)
    digest = _file_digests.get(key)
    if digest is None:
        with open(path, "rb") as f:
            digest = _file_digests[key] = hashlib.sha256(f.read()).hexdigest()
    return digest


def _sidecar(entry: Path) -> Path:
    return entry.with_suffix(".json")


def _read_entry(entry: Path) -> mujoco.MjModel | None:
    """The cached model, or None if the entry is missing or does not check out."""
    try:
        expected = json.loads(_sidecar(entry).read_text())
        data = entry.read_bytes()
    except (OSError, ValueError):
        return None
    if (
        not isinstance(expected, dict)
        or expected.get("size") != len(data)
        or expected.get("crc32") != zlib.crc32(data)
    ):
        return None
    try:
        return mujoco.MjModel.from_binary_path(str(entry))
    except Exception:  # MuJoCo could not read it (damaged in place, or not an .mjb at all)
        return None


def _buffer(size: int) -> np.ndarray:
    """``size`` bytes of this thread's scratch buffer (kept, so each model does not fault in new pages)."""
    buffer = getattr(_buffers, "array", None)
    if buffer is None or buffer.size < size:
        buffer = _buffers.array = np.empty(size, dtype=np.uint8)
    return buffer[:size]


def _write_entry(entry: Path, model: mujoco.MjModel, xml_path: Path) -> None:
    data = _buffer(mujoco.mj_sizeModel(model))
    mujoco.mj_saveModel(model, None, data)
    record = {
        "size": data.nbytes,
        "crc32": zlib.crc32(data),
        "mujoco": mujoco.__version__,
        "xml": str(xml_path),
    }
    try:
        # Not fsynced: a reader checks size and CRC, so an entry a power cut left empty is just rebuilt.
        with atomic_write(entry, durable=False) as f:
            f.write(data)
        with atomic_write(_sidecar(entry), "w", durable=False) as f:
            json.dump(record, f)
    except OSError as error:
        if entry.parent not in _warned_unwritable:
            _warned_unwritable.add(entry.parent)
            warnings.warn(
                f"cannot write the MuJoCo model cache in {entry.parent} ({error}); models are compiled "
                "every time. Set BCMDP_CACHE_DIR to a writable folder to cache them.",
                stacklevel=3,
            )
