"""Files on disk: where bcmdp caches things, and writing so that nothing half-written is left behind."""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

TEMP_SUFFIX = ".tmp"
"""The temporary file of ``atomic_write(path)`` is ``.<path name>.<random>.tmp`` beside ``path``."""


class NotARegularFile(FileExistsError):
    """Something other than a regular file (a folder, FIFO, device, socket, symlink loop) is where a file
    would be written: nothing is replaced, and the message names the path."""


_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a named pipe (FIFO)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISLNK, "a symlink that never reaches a file (a loop)"),
)


def write_target(path: str | os.PathLike[str]) -> Path:
    """The file a write to ``path`` replaces: ``path`` itself, or for a symlink the file it finally points
    to (written through, the link kept, as ``cp`` and editors do; a dangling link's target is created).
    A path that exists and is not a regular file is a :class:`NotARegularFile`, so that a device, a pipe
    or a folder is never replaced by a file."""
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    try:
        mode = os.lstat(target).st_mode
    except (FileNotFoundError, NotADirectoryError):  # nothing there yet (the writer says what else fails)
        return target
    if stat.S_ISREG(mode):
        return target
    kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
    via = f" (where the symlink {path} leads)" if target != path else ""
    if stat.S_ISDIR(mode):
        raise NotARegularFile(f"{target}{via} is a folder; give a file name, e.g. {target / 'result.json'}")
    raise NotARegularFile(
        f"{target}{via} is {kind}, not a regular file; bcmdp writes only regular files and replaces "
        "nothing else: give another path"
    )


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb", *, durable: bool = True) -> Iterator[IO]:
    """Open a temporary file beside ``path``; when the block ends without error, flush it to disk and
    rename it over ``path`` (``os.replace``), else delete it.

    A crash or Ctrl-C at any moment leaves either the old file or the new one, never a partial one.
    Before anything is written, ``path`` is checked with :func:`write_target`: a folder, FIFO, device or
    socket there is refused, and a symlink is written through to its target (the link stays).
    ``durable=False`` skips the ``fsync`` before the rename: after a power cut the file may then be
    empty or stale, which suits caches whose readers check what they read (and is much faster).

    A write the file system refuses (disk full, quota, file size limit) is a :class:`WriteError` that
    names ``path``.

    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> with atomic_write(target, "w") as f:
    ...     _ = f.write("done")
    >>> target.read_text()
    'done'
    """
    path = write_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; these are plain data files
        os.replace(tmp, path)
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno in NO_ROOM:
            raise write_error(path, err) from err
        raise


NO_ROOM = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
"""The errors of a file system that takes no more data: disk full, quota, a file size limit."""
WRITE_FAILED_EXIT = 74
"""The exit status of bcmdp's commands when a :class:`WriteError` stopped them (``EX_IOERR`` of
``sysexits.h``)."""


class WriteError(OSError):
    """A file could not be written because the file system takes no more data; the message names the
    file and the fix (``errno`` and ``filename`` are the original error's and the file's)."""

    def __str__(self) -> str:
        return str(self.args[0])  # OSError's own form would be "[Errno 28] None: 'path'"


def write_error(path: str | os.PathLike[str], err: OSError) -> WriteError:
    """``err``, raised while writing ``path``, as a :class:`WriteError` that names the file (an
    ``OSError`` of a failed write names none)."""
    out = WriteError(
        f"cannot write {path}: {err.strerror or err}; the file system takes no more data (disk full, quota "
        "or file size limit): free space there or write elsewhere"
    )
    out.errno, out.filename = err.errno, os.fspath(path)
    return out


def remove_temp_files(folder: str | os.PathLike[str], name: str | None = None) -> list[Path]:
    """Delete the temporary files that interrupted :func:`atomic_write` calls left in ``folder`` (only
    those of the file ``name`` when given); returns what was deleted.

    An atomic write that is killed (SIGKILL, power loss) between creating its temporary file and renaming
    it leaves that file behind; the target itself is intact. Call this when a program that owns the
    folder starts (a trainer on its run folder), not while another process may be writing there.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = f".{name if name is not None else '*'}.*{TEMP_SUFFIX}"
    removed = []
    for tmp in folder.glob(pattern):
        if tmp.is_file():
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def check_writable(path: str | os.PathLike[str]) -> Path:
    """``path`` if a file can be written there (nothing but a regular file or a symlink to one is there,
    see :func:`write_target`, and its folder exists or can be made, and takes a file), else an ``OSError``
    that says why; checked before a long computation whose result goes there."""
    path = Path(path)
    parent = write_target(path).parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as err:
        raise OSError(f"cannot write {path}: {err.strerror or err}") from None
    return path


def cache_root() -> Path:
    """bcmdp's cache folder: ``$BCMDP_CACHE_DIR``, else ``$XDG_CACHE_HOME/bcmdp``, else ``~/.cache/bcmdp``."""
    explicit = os.environ.get("BCMDP_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path("~/.cache").expanduser()) / "bcmdp"
