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
    close = closest(name, valid)
    hint = f"; did you mean {close!r}?" if close is not None else "."
    shown = ", ".join(repr(v) for v in valid[:12]) + (", ..." if len(valid) > 12 else "")
    return ValueError(f"unknown {kind} {name!r}{hint} Valid values: {shown}")


def closest(name: object, valid: Iterable[str]) -> str | None:
    """The valid value closest to ``name`` (``difflib``), or None when none is close."""
    close = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.5)
    return close[0] if close else None


class RenderingUnavailable(RuntimeError):
    """Offscreen rendering could not start: no usable OpenGL library for the ``MUJOCO_GL`` backend (the
    message names the package to install)."""
