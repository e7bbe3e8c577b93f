"""What every frozen config dataclass of the agents shares: copies, plain-dict round trips, the field
docstrings (help text and the logged hyperparameter table) and typed ``FIELD=VALUE`` changes."""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import json
import types
import typing
from collections.abc import Sequence
from typing import Any, Self


class Config:
    """Mixin for a frozen dataclass of hyperparameters."""

    def replace(self, **changes: Any) -> Self:
        """A copy with some fields changed (checked like construction)."""
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def to_dict(self) -> dict[str, Any]:
        """Every field as JSON-friendly data (what checkpoints, run folders and tables store)."""
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Self:
        """Inverse of :meth:`to_dict` (lists become tuples where the field is a tuple). Keys that are not
        fields of ``cls`` are an error naming them (a config from another version or another method)."""
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{cls.__name__} has no field(s) {unknown}; the saved config is not one")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> the docstring written under it, for a dataclass and its dataclass bases."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        body = ast.parse(inspect.cleandoc("\n" + source) if source[:1].isspace() else source).body[0].body
        for node, nxt in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def parse_field_value(name: str, text: str, annotation: Any) -> Any:
    """``text`` (from ``--set name=text``) converted to the field's annotated type, or a ``ValueError``
    that names the field, the expected type and the value.

    Values are read as JSON where that parses (``4``, ``0.01``, ``true``, ``[0.9, 0.999]``), else as
    plain text; ``none``/``null`` is None where the field allows it; a comma list is a tuple.
    """
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    try:
        return _convert(value, annotation, text)
    except (TypeError, ValueError) as err:
        raise ValueError(f"--set {name}={text}: {err}") from None


def _convert(value: Any, annotation: Any, text: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and (value is None or str(value).lower() in ("none", "null")):
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(value, arg, text)
            except (TypeError, ValueError) as err:
                errors.append(str(err))
        raise ValueError("; ".join(errors))
    if annotation is bool:
        if isinstance(value, bool):
            return value
        if str(value).lower() in ("1", "true", "yes", "on"):
            return True
        if str(value).lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected true or false, got {text!r}")
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"expected an integer, got {text!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"expected a number, got {text!r}")
        return float(value)
    if annotation is str:
        return text if not isinstance(value, str) else value
    if origin is tuple:
        items = value if isinstance(value, list) else [v for v in str(text).split(",") if v]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(_json_or_text(v), args[0], str(v)) for v in items)
        if len(items) != len(args):
            raise ValueError(f"expected {len(args)} comma-separated values, got {text!r}")
        return tuple(_convert(_json_or_text(v), a, str(v)) for v, a in zip(items, args))
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise ValueError(f"expected a JSON object, got {text!r}")
        return value
    raise TypeError(f"fields of type {annotation} cannot be set from the command line")


def _json_or_text(v: Any) -> Any:
    if not isinstance(v, str):
        return v
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def apply_overrides(config: Any, overrides: Sequence[str]) -> Any:
    """``config`` with ``FIELD=VALUE`` changes, each value checked against the field's annotation; an
    unknown field names the closest ones."""
    if not overrides:
        return config
    hints = typing.get_type_hints(type(config))
    fields = {f.name for f in dataclasses.fields(config)}
    changes = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        if key not in fields:
            close = difflib.get_close_matches(key, sorted(fields), n=3)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"{type(config).__name__} has no field {key!r}.{hint}")
        changes[key] = parse_field_value(key, text.strip(), hints[key])
    return config.replace(**changes)
