"""Checkpoint format: weights plus the config and code version that made them (DESIGN.md,
"Checkpoints").

A checkpoint is one ``torch.save`` file of plain data (loaded with ``weights_only=True``,
so opening a file never runs code from it):

    schema_version  int, :data:`SCHEMA_VERSION` of this module when written
    code_version    str, the ``hyplan`` package version (``"0+unknown"`` if not installed)
    kind            str, what the weights are, e.g. ``"navppo/hyplan"``
    config_type     str, qualified name of the config dataclass
    config          dict, ``dataclasses.asdict`` of the config (tuples stored as lists)
    model           dict[str, Tensor], the model's ``state_dict``
    optimizer       dict or None, the optimizer's ``state_dict``
    counters        dict[str, int], e.g. episodes, updates, env steps
    extra           dict, free metadata (plain data only)

Loading checks everything a silent mismatch could corrupt and raises one error that
names each difference: :class:`CheckpointMismatchError` for schema, code version, kind,
config type or any config field, and :class:`NonFiniteWeightsError` for NaN / inf weights.
A file that is not a checkpoint at all raises :class:`CheckpointError` (their base).
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

from hyplan.version import package_version

SCHEMA_VERSION: int = 1
"""Layout version of the checkpoint file; bump when the keys above change."""

_T = TypeVar("_T")


def code_version() -> str:
    """The package version a checkpoint records (:func:`hyplan.version.package_version`)."""
    return package_version()


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used."""


class CheckpointMismatchError(CheckpointError):
    """The checkpoint was made by another config, code version, schema or kind.

    Attributes:
        differences: ``(field, in_checkpoint, expected)`` per difference; ``field`` is a
            dotted name such as ``"config.lstm_hidden"`` or ``"code_version"``.
    """

    def __init__(self, path: str | os.PathLike[str], differences: list[tuple[str, Any, Any]]):
        self.path = str(path)
        self.differences = differences
        lines = "; ".join(f"{f}: checkpoint has {a!r}, expected {b!r}" for f, a, b in differences)
        hint = ""
        if any(f.startswith(("schema_version", "code_version")) for f, _, _ in differences):
            hint = "; it was written by another version of hyplan: train it again with this one"
        super().__init__(f"checkpoint {self.path} does not match: {lines}{hint}")


class NonFiniteWeightsError(CheckpointError):
    """The checkpoint holds NaN or infinite weights.

    Attributes:
        names: the ``state_dict`` entries with non-finite values.
    """

    def __init__(self, path: str | os.PathLike[str], names: list[str]):
        self.path = str(path)
        self.names = names
        shown = ", ".join(names[:10]) + (f" (+{len(names) - 10} more)" if len(names) > 10 else "")
        super().__init__(f"checkpoint {self.path} has NaN/inf weights in: {shown}; the "
                         "training diverged: use an earlier checkpoint or train again")


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint (see the module docstring for the fields)."""

    model: dict[str, torch.Tensor]
    config: dict[str, Any]
    config_type: str
    kind: str
    code_version: str
    schema_version: int
    optimizer: dict[str, Any] | None = None
    counters: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def _plain(value: Any) -> Any:
    """Config values as plain data: tuples to lists, recursively (stable to compare)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _type_name(obj: object) -> str:
    t = type(obj)
    return f"{t.__module__}.{t.__qualname__}"


MOVED_CONFIG_TYPES: dict[str, str] = {
    "planners.autobots.AutobotsConfig": "planners.path.autobots.AutobotsConfig",
}
"""Config classes that moved to another module, by the name a checkpoint saved before the
move records (the planners/ layout put the predictor under ``planners/path/``): the same
class, so such a checkpoint still loads; any other name must match exactly."""


def _same_type(saved: str, config: object) -> bool:
    return MOVED_CONFIG_TYPES.get(saved, saved) == _type_name(config)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A (nested, frozen) dataclass config as plain data."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"config must be a dataclass instance, got {type(config).__name__}")
    return _plain(dataclasses.asdict(config))


def config_from_dict(cls: type[_T], data: Mapping[str, Any]) -> _T:
    """Rebuild a dataclass config from :func:`config_to_dict`'s output.

    Lists become tuples and nested dataclass fields are rebuilt, so that the result
    equals the config that was saved.
    """
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name not in data:
            continue
        value = data[f.name]
        hint = hints.get(f.name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            value = config_from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


def _dict_differences(saved: Any, expected: Any, prefix: str) -> list[tuple[str, Any, Any]]:
    if isinstance(saved, dict) and isinstance(expected, dict):
        out: list[tuple[str, Any, Any]] = []
        for key in sorted(set(saved) | set(expected)):
            a = saved.get(key, "<missing>")
            b = expected.get(key, "<missing>")
            out += _dict_differences(a, b, f"{prefix}.{key}")
        return out
    same = saved == expected or (
        isinstance(saved, float) and isinstance(expected, float) and math.isclose(saved, expected)
    )
    return [] if same else [(prefix, saved, expected)]


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    config: Any,
    *,
    kind: str,
    optimizer: torch.optim.Optimizer | None = None,
    counters: Mapping[str, int] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (a crash mid-write leaves the old file intact).

    Args:
        path: the file to write; parent folders are created.
        model: its ``state_dict`` is saved (moved to CPU).
        config: the dataclass config that built ``model``.
        kind: what the weights are, e.g. ``"navppo/hyplan"``.
        optimizer, counters, extra: saved when given.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "schema_version": SCHEMA_VERSION,
        "code_version": code_version(),
        "kind": str(kind),
        "config_type": _type_name(config),
        "config": config_to_dict(config),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "counters": {str(k): int(v) for k, v in (counters or {}).items()},
        "extra": _plain(dict(extra or {})),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


_WANTED = "give a .pt file written by `hyplan train` (or a shipped one)"

_KEYS = ("schema_version", "code_version", "kind", "config_type", "config", "model",
         "optimizer", "counters", "extra")  # fmt: skip


def _read(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    """The checkpoint's payload; :class:`CheckpointError` for anything but a checkpoint.

    A file that is missing or cannot be opened raises ``OSError`` from ``open``. Random
    bytes, a truncated file or a pickle of anything but plain data (torch's
    ``UnpicklingError`` under ``weights_only=True``) become one :class:`CheckpointError`
    that names the file; the torch error is chained, never advised around.
    """
    with path.open("rb") as fh:  # a missing or unreadable file raises here, as OSError
        try:
            with warnings.catch_warnings():
                # torch warns on a pickle protocol it did not write before it refuses such
                # a file: the refusal below names the file; the warning adds nothing.
                warnings.filterwarnings("ignore", message="Detected pickle protocol",
                                        category=UserWarning)
                raw = torch.load(fh, map_location=map_location, weights_only=True)
        except Exception as e:  # UnpicklingError, RuntimeError, OSError, EOFError, ...
            raise CheckpointError(
                f"{path} is not a readable HyPlan checkpoint ({type(e).__name__}); the file "
                f"is damaged or of another kind: {_WANTED}"
            ) from e
    if not isinstance(raw, dict) or "schema_version" not in raw:
        raise CheckpointError(f"{path} is not a HyPlan checkpoint (no schema_version): {_WANTED}")
    if raw["schema_version"] == SCHEMA_VERSION:
        missing = [k for k in _KEYS if k not in raw]
        if missing:
            raise CheckpointError(
                f"{path} is not a HyPlan checkpoint (no {', '.join(missing)}): {_WANTED}"
            )
    return raw


def load_checkpoint(
    path: str | os.PathLike[str],
    *,
    config: Any | None = None,
    kind: str | None = None,
    model: nn.Module | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    allow_version_mismatch: bool = False,
    map_location: str | torch.device = "cpu",
) -> Checkpoint:
    """Read and check a checkpoint; load it into ``model`` / ``optimizer`` when given.

    Args:
        path: the file.
        config: the expected config; every field must match (type and values).
        kind: the expected kind.
        model: receives the weights (strict ``load_state_dict``).
        optimizer: receives the optimizer state (the checkpoint must have one).
        allow_version_mismatch: accept a checkpoint of another code version (the schema
            version must still match).
        map_location: device for the loaded tensors.

    Raises:
        CheckpointMismatchError: schema, code version, kind, config type or config fields
            differ; the message names each.
        NonFiniteWeightsError: a weight is NaN or infinite; the message names the tensors.
        CheckpointError: the file is not a checkpoint (random bytes, truncated, another
            pickle; the message names the file), or an optimizer state is asked for but
            missing. The errors above subclass it.
        OSError: the file is missing or cannot be read.
    """
    raw = _read(Path(path), map_location)
    diffs: list[tuple[str, Any, Any]] = []
    if raw["schema_version"] != SCHEMA_VERSION:
        diffs.append(("schema_version", raw["schema_version"], SCHEMA_VERSION))
        raise CheckpointMismatchError(path, diffs)  # other fields may not even exist
    running = code_version()
    if not allow_version_mismatch and raw["code_version"] != running:
        diffs.append(("code_version", raw["code_version"], running))
    if kind is not None and raw["kind"] != kind:
        diffs.append(("kind", raw["kind"], kind))
    if config is not None:
        if not _same_type(raw["config_type"], config):
            diffs.append(("config_type", raw["config_type"], _type_name(config)))
        diffs += _dict_differences(raw["config"], config_to_dict(config), "config")
    if diffs:
        raise CheckpointMismatchError(path, diffs)

    state: dict[str, torch.Tensor] = raw["model"]
    bad = [
        k
        for k, v in state.items()
        if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    if bad:
        raise NonFiniteWeightsError(path, bad)

    ckpt = Checkpoint(
        model=state,
        config=raw["config"],
        config_type=raw["config_type"],
        kind=raw["kind"],
        code_version=raw["code_version"],
        schema_version=raw["schema_version"],
        optimizer=raw["optimizer"],
        counters=dict(raw["counters"]),
        extra=dict(raw["extra"]),
    )
    if model is not None:
        model.load_state_dict(state, strict=True)
    if optimizer is not None:
        if ckpt.optimizer is None:
            raise CheckpointError(f"{path} has no optimizer state")
        optimizer.load_state_dict(ckpt.optimizer)
    return ckpt
