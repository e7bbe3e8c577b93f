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
so the same trajectories, as the XML (``tests/envs/test_model_cache.py``).

``textures=False`` gives the model without its textures (and without the materials' references to
them), for simulators that never render: textures only colour rendered pixels, so every other
number, and with them every trajectory, is the textured model's (tested), while the model is about
30 % smaller and compiles, loads and pages in that much faster. A textured Meta-World entry takes 20
to 27 MB (meshes, their bounding-volume trees, textures), an untextured one 15 to 16 MB; MT50's
untextured entries 0.75 GB. ``BCMDP_MODEL_CACHE=0`` turns the cache off (models are then compiled
every time, untextured ones too).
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
_buffers = threading.local()  # per thread: the bytes of the last entry read or saved (see _buffer)
_key_locks: dict[str, threading.Lock] = {}
_key_locks_guard = threading.Lock()


def cache_folder() -> Path:
    """Where compiled models are kept: ``<bcmdp cache>/mujoco-models``."""
    return cache_root() / "mujoco-models"


def load_model(xml_path: str | os.PathLike[str], *, textures: bool = True) -> mujoco.MjModel:
    """The compiled model of ``xml_path``: from a valid cache entry, else compiled (and cached).

    ``textures=False``: the model without textures, for a simulator that never renders (see above).
    """
    xml_path = Path(xml_path).resolve()
    if os.environ.get("BCMDP_MODEL_CACHE", "1") == "0":
        return compile_model(xml_path, textures=textures)
    key = model_key(xml_path, textures=textures)
    entry = cache_folder() / f"{key}.mjb"
    with _key_lock(key):  # a second thread asking for the same model reads the entry the first wrote
        model = _read_entry(entry)
        if model is None:
            model = compile_model(xml_path, textures=textures)
            _write_entry(entry, model, xml_path)
    return model


def compile_model(xml_path: str | os.PathLike[str], *, textures: bool = True) -> mujoco.MjModel:
    """``xml_path`` compiled by MuJoCo; ``textures=False`` drops its textures before compiling.

    Without textures, MuJoCo is handed the model's XML files (the main one and its includes) with
    every ``<texture>``, every material's ``texture`` and its ``<layer>`` elements taken out, in its
    virtual file system, which it reads before the disk. ``MjSpec`` could drop them too, but its
    ``compile`` holds the GIL, so threads building several models would compile one at a time.
    """
    xml_path = Path(xml_path).resolve()
    if textures:
        return mujoco.MjModel.from_xml_path(str(xml_path))
    root = xml_path.parent
    untextured = {os.path.relpath(path, root): _without_textures(tree) for path, tree in _documents(xml_path)}
    return mujoco.MjModel.from_xml_path(str(xml_path), untextured)


def _without_textures(tree: ElementTree.ElementTree) -> bytes:
    root = tree.getroot()  # a tree parsed for this call alone, so it is edited in place
    for element in list(root.iter()):
        for child in list(element):
            if child.tag == "texture" or (element.tag == "material" and child.tag == "layer"):
                element.remove(child)
        if element.tag == "material":
            element.attrib.pop("texture", None)
    return ElementTree.tostring(root)


def _key_lock(key: str) -> threading.Lock:
    with _key_locks_guard:
        return _key_locks.setdefault(key, threading.Lock())


def model_key(xml_path: str | os.PathLike[str], *, textures: bool = True) -> str:
    """Hex SHA-256 of the cache format, MuJoCo's version, the variant (``textures``) and the content
    of every file the model reads."""
    xml_path = Path(xml_path).resolve()
    digest = hashlib.sha256(f"{FORMAT}\0mujoco {mujoco.__version__}\0".encode())
    if not textures:
        digest.update(b"without textures\0")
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
    documents = _documents(xml_path)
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


def _documents(xml_path: Path) -> list[tuple[str, ElementTree.ElementTree]]:
    """The model's XML files, parsed: ``xml_path`` and what it includes, recursively."""
    root = str(xml_path.parent)
    documents: list[tuple[str, ElementTree.ElementTree]] = []
    pending, seen = [str(xml_path)], set()
    while pending:
        path = pending.pop()
        if path in seen:
            continue
        seen.add(path)
        tree = ElementTree.parse(path)
        documents.append((path, tree))
        for element in tree.iter("include"):
            pending += _existing(root, path, element.get("file", ""), [""])
    return documents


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
        with open(entry, "rb", buffering=0) as f:
            size = os.fstat(f.fileno()).st_size
            data = _buffer(size)  # reused: a fresh 20 MB of bytes per model costs its page faults
            read = f.readinto(data)
    except (OSError, ValueError):
        return None
    if (
        not isinstance(expected, dict)
        or expected.get("size") != size
        or read != size
        or expected.get("crc32") != zlib.crc32(data)
    ):
        return None
    try:
        return mujoco.MjModel.from_binary_path(str(entry))
    except Exception:  # MuJoCo could not read it (damaged in place, or not an .mjb at all)
        return None


def _buffer(size: int) -> np.ndarray:
    """``size`` bytes of this thread's scratch buffer for reading or writing an entry (kept, so each
    model does not fault in new pages)."""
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
