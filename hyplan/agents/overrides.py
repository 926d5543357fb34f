"""Agent settings from the command line: ``--set model.lower_bound=crossing``.

An agent's configuration is a tree of frozen dataclasses (for the IS-DESPOT* agents
:class:`hyplan.agents.despot.DespotAgentConfig`: ``search``, ``model``, ``belief``,
``pipeline``). :func:`apply_overrides` replaces the fields named by dotted paths, each value
parsed as the type of the field's current value, and lets the dataclasses' own checks
(``__post_init__``) reject a bad value. Ablations and bound variants are runs of the same
registered method with a few fields changed; the run's manifest stores the whole resulting
config (:func:`hyplan.agents.loop.run_scenes`).

A value is parsed against the field's declared type (``int | None`` takes ``3`` or
``none``, never ``3.7``); a field whose annotation cannot be resolved falls back to the
type of its current value.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

__all__ = ["OverrideError", "apply_overrides", "parse_overrides"]

T = TypeVar("T")

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


class OverrideError(ValueError):
    """A ``--set`` option that names no field, or a value its field cannot take."""


def parse_overrides(items: Iterable[str]) -> dict[str, str]:
    """``["a.b=1", ...]`` -> ``{"a.b": "1"}``; an item without ``=`` is an error."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise OverrideError(f"--set {item!r}: expected FIELD.PATH=VALUE")
        out[key.strip()] = value.strip()
    return out


def _field_types(config: Any) -> dict[str, Any]:
    """The declared (resolved) type of each field of the dataclass ``config``."""
    try:
        return typing.get_type_hints(type(config))
    except Exception:  # an annotation that does not resolve: fall back to the value's type
        return {}


def _parse_as(declared: Any, text: str) -> Any:
    """``text`` as the declared type ``declared``; ValueError when it is not one."""
    origin = typing.get_origin(declared)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(declared)
        if text.lower() == "none" and type(None) in args:
            return None
        kinds = [a for a in args if a is not type(None)]
        errors = []
        for kind in kinds:
            try:
                return _parse_as(kind, text)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError("; ".join(errors))
    if origin is typing.Literal:
        allowed = typing.get_args(declared)
        for a in allowed:
            if str(a) == text:
                return a
        raise ValueError(f"not one of {', '.join(map(str, allowed))}")
    if origin is tuple:
        args = typing.get_args(declared)
        kind = args[0] if args else float
        return tuple(_parse_as(kind, v.strip()) for v in text.split(",") if v.strip())
    if declared is bool:
        low = text.lower()
        if low not in _TRUE | _FALSE:
            raise ValueError(f"not a boolean: {text!r} (true/false)")
        return low in _TRUE
    if declared is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"not an integer: {text!r}") from None
    if declared is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"not a number: {text!r}") from None
    if declared is str:
        return text
    if isinstance(declared, type) and issubclass(declared, enum.Enum):
        for member in declared:
            if text in (member.name, str(member.value)) or text.upper() == member.name:
                return member
        allowed = ", ".join(str(m.value) for m in declared)
        raise ValueError(f"not one of {allowed}")
    if declared is type(None):
        if text.lower() == "none":
            return None
        raise ValueError(f"only none is allowed, got {text!r}")
    raise TypeError(f"a field of type {declared} cannot be set")


def _parse_value(path: str, text: str, current: Any, declared: Any = None) -> Any:
    try:
        if declared is not None and declared is not Any:
            return _parse_as(declared, text)
        # No resolved annotation: parse as the current value's type.
        if text.lower() == "none":
            return None
        if isinstance(current, bool | int | float | str):
            return _parse_as(type(current), text)
        if current is None:
            return float(text)
        if isinstance(current, tuple):
            kind = type(current[0]) if current else float
            return tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError as err:
        raise OverrideError(f"--set {path}={text}: {err}") from None
    except TypeError as err:
        raise OverrideError(f"--set {path}: {err}") from None
    raise OverrideError(f"--set {path}: a field of type {type(current).__name__} cannot be set")


def _replace(config: Any, parts: list[str], text: str, path: str) -> Any:
    names = [f.name for f in dataclasses.fields(config)]
    head = parts[0]
    if head not in names:
        where = path[: len(path) - len(".".join(parts))].rstrip(".") or type(config).__name__
        raise OverrideError(
            f"--set {path}: {where} has no field {head!r}; its fields: {', '.join(names)}"
        )
    current = getattr(config, head)
    if len(parts) > 1:
        if not dataclasses.is_dataclass(current):
            raise OverrideError(f"--set {path}: {head!r} is a value, not a group of settings")
        value = _replace(current, parts[1:], text, path)
    elif dataclasses.is_dataclass(current):
        sub = ", ".join(f.name for f in dataclasses.fields(current))
        raise OverrideError(f"--set {path}: {head!r} is a group; set one of its fields: {sub}")
    else:
        value = _parse_value(path, text, current, _field_types(config).get(head))
    try:
        return dataclasses.replace(config, **{head: value})
    except (TypeError, ValueError) as err:
        raise OverrideError(f"--set {path}={text}: {err}") from None


def apply_overrides(config: T, overrides: Mapping[str, str] | None) -> T:
    """A copy of the dataclass ``config`` with each dotted field path set to its value."""
    if not overrides:
        return config
    if not dataclasses.is_dataclass(config):
        raise OverrideError(f"{type(config).__name__} has no settings to --set")
    for path, text in overrides.items():
        config = _replace(config, path.split("."), text, path)
    return config
