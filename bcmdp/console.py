"""What the command lines print besides their results: notices as one plain line each.

Python shows a warning as ``path/to/module.py:184: UserWarning: message`` followed by the source line
that raised it, which is for a program's author. At a command line, :func:`plain_warnings` shows the same
warnings (those the filters let through, once each as usual) as ``<prog>: warning: message``. The library
itself keeps raising ordinary warnings, which callers filter, record or turn into errors as they like.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator
from typing import Any, TextIO


@contextlib.contextmanager
def plain_warnings(prog: str, stream: TextIO | None = None) -> Iterator[None]:
    """Within the block, each warning shown prints as one line ``<prog>: warning: <message>`` on
    ``stream`` (default: the current ``sys.stderr``)."""

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int, *rest: Any) -> None:
        print(f"{prog}: warning: {message}", file=stream or sys.stderr, flush=True)

    previous = warnings.showwarning
    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous
