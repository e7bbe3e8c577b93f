"""Files on disk: where bcmdp caches things, and writing so that nothing half-written is left behind."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb", *, durable: bool = True) -> Iterator[IO]:
    """Open a temporary file beside ``path``; when the block ends without error, flush it to disk and
    rename it over ``path`` (``os.replace``), else delete it.

    A crash or Ctrl-C at any moment leaves either the old file or the new one, never a partial one.
    ``durable=False`` skips the ``fsync`` before the rename: after a power cut the file may then be
    empty or stale, which suits caches whose readers check what they read (and is much faster).

    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> with atomic_write(target, "w") as f:
    ...     _ = f.write("done")
    >>> target.read_text()
    'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; these are plain data files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def cache_root() -> Path:
    """bcmdp's cache folder: ``$BCMDP_CACHE_DIR``, else ``$XDG_CACHE_HOME/bcmdp``, else ``~/.cache/bcmdp``."""
    explicit = os.environ.get("BCMDP_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path("~/.cache").expanduser()) / "bcmdp"
