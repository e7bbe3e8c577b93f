"""Errors that name the fix."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


def unknown(kind: str, name: object, valid: Iterable[str]) -> ValueError:
    """A ``ValueError`` for an unknown ``kind`` (task, split, suite...) that names the closest valid value.

    >>> str(unknown("split", "tset", ["train", "test"]))
    "unknown split 'tset'; did you mean 'test'? Valid values: 'train', 'test'"
    """
    valid = list(valid)
    close = difflib.get_close_matches(str(name), valid, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else "."
    shown = ", ".join(repr(v) for v in valid[:12]) + (", ..." if len(valid) > 12 else "")
    return ValueError(f"unknown {kind} {name!r}{hint} Valid values: {shown}")
