"""``hyplan train``: the command line is :class:`~hyplan.learning.config.TrainConfig`.

One mapping (:func:`config_options`) turns every dataclass field into one option, and
:func:`config_from_args` reads the parsed options back through the same mapping:

* the name: ``field_name`` -> ``--field-name``; a nested config is prefixed by its field
  (``net.lstm_hidden`` -> ``--net-lstm-hidden``); :data:`ALIASES` keeps older spellings;
* the type from the annotation: ``int``, ``float``, ``str``; ``X | None`` also takes
  ``none``; a ``Literal`` gives the choices; ``tuple[X, ...]`` takes several values; a
  ``bool`` is ``--flag`` / ``--no-flag``;
* the help text from the ``Attributes`` (or ``Args``) section of the class docstring.

Options not given stay at the dataclass default, so the defaults live in one place. Not
fields, but run actions: ``--resume`` continues the run in ``--out``, ``--overwrite``
replaces it; without either an existing run is refused and nothing in it is touched.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import re
import sys
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hyplan.agents.overrides import OverrideError, parse_overrides
from hyplan.checkpoint import CheckpointError, load_checkpoint
from hyplan.learning.config import TrainConfig
from hyplan.learning.loop import (
    CHECKPOINT_NAME,
    PLOT_NAME,
    EpisodeLog,
    RunExistsError,
    TrainResult,
    check_run_dir,
    report_train_error,
    train,
)
from hyplan.learning.plots import read_log

__all__ = [
    "ALIASES",
    "ConfigOption",
    "add_config_arguments",
    "add_train_arguments",
    "build_config",
    "cmd_train",
    "config_from_args",
    "config_options",
    "field_docs",
]

ALIASES: dict[str, tuple[str, ...]] = {
    "out_dir": ("--out",),
    "time_budget_s": ("--time-budget",),
}
"""Extra option strings of a field (dotted path), kept from earlier command lines."""

BASELINE_METHODS: tuple[str, ...] = ("hyleap", "leader", "hylear")
"""Methods trained by their own module ``hyplan.learning.<method>``, whose
``run_from_cli(config, resume, overwrite, overrides) -> int`` is the command."""

SETTINGS_CLASSES: dict[str, str] = {"hylear": "HyLEARSettings", "leader": "LeaderSettings"}
"""The baselines with settings of their own beyond :class:`TrainConfig` (``--set``), the
class in ``hyplan.learning.<method>``."""

_SECTIONS = ("Attributes:", "Args:")
_ENTRY = re.compile(r"^(\w+(?:\s*,\s*\w+)*)\s*:\s*(.*)$")


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its text in the ``Attributes:`` / ``Args:`` section of the docstring.

    An entry may document several fields at once (``a, b, c: ...``); continuation lines
    are indented deeper than the entry; a line indented less than the entries ends the
    section.
    """
    docs: dict[str, str] = {}
    names: list[str] = []
    indent: int | None = None
    in_section = False
    for line in inspect.cleandoc(cls.__doc__ or "").splitlines():
        stripped = line.strip()
        depth = len(line) - len(line.lstrip())
        if stripped in _SECTIONS:
            in_section, indent, names = True, None, []
        elif not in_section or not stripped:
            continue
        elif indent is None or depth == indent:
            indent = depth
            match = _ENTRY.match(stripped)
            names = [n.strip() for n in match.group(1).split(",")] if match else []
            docs.update(dict.fromkeys(names, match.group(2) if match else ""))
        elif depth > indent:
            for n in names:
                docs[n] = f"{docs[n]} {stripped}"
        else:
            in_section = False
    return docs


@dataclass(frozen=True)
class ConfigOption:
    """One command-line option of one config field.

    Attributes:
        path: the field's path from the top config, e.g. ``("net", "lstm_hidden")``.
        flags: option strings, the derived one first.
        kwargs: ``argparse.ArgumentParser.add_argument`` keywords (without defaults).
        convert: parsed value -> field value (lists to tuples, ``[]`` to None).
        default: the field's default (shown in the help).
    """

    path: tuple[str, ...]
    flags: tuple[str, ...]
    kwargs: dict[str, Any]
    convert: Callable[[Any], Any]
    default: Any

    @property
    def dest(self) -> str:
        return ".".join(self.path)


def _scalar(tp: Any, optional: bool) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        if optional and text.lower() == "none":
            return None
        return tp(text)

    parse.__name__ = getattr(tp, "__name__", "value")  # argparse names it in errors
    return parse


def _type_kwargs(hint: Any) -> tuple[dict[str, Any], Callable[[Any], Any]]:
    """argparse keywords and the value conversion of one annotation."""
    args = typing.get_args(hint)
    optional = typing.get_origin(hint) in (types.UnionType, typing.Union) and type(None) in args
    if optional:
        (hint,) = [a for a in args if a is not type(None)]
        args = typing.get_args(hint)
    origin = typing.get_origin(hint)
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}, bool
    if origin is typing.Literal:
        return {"choices": args, "type": _scalar(type(args[0]), optional)}, lambda v: v
    if origin is tuple:
        elem = args[0]
        kw = {"nargs": "*", "type": _scalar(elem, False)}
        return kw, (lambda v: tuple(v) or None) if optional else tuple
    if hint in (int, float, str):
        return {"type": _scalar(hint, optional)}, lambda v: v
    raise TypeError(f"no command-line mapping for the annotation {hint!r}")


def _shown(value: Any) -> str:
    """A default as it would be typed on the command line."""
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return " ".join(map(str, value))
    return str(value)


def config_options(cls: type, prefix: tuple[str, ...] = ()) -> list[ConfigOption]:
    """One :class:`ConfigOption` per field of the dataclass ``cls``.

    A field whose annotation is a dataclass contributes its own fields under its name
    (with that class's defaults); the docs of a field are read from its own class.
    """
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    out: list[ConfigOption] = []
    for f in dataclasses.fields(cls):
        path = (*prefix, f.name)
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            out += config_options(hint, path)
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kwargs, convert = _type_kwargs(hint)
        text = docs.get(f.name, "").replace("``", "")
        kwargs["help"] = f"{text} (default: {_shown(default)})".replace("%", "%%")
        if "action" not in kwargs and "choices" not in kwargs:
            kwargs["metavar"] = f.name.upper()
        flags = ("--" + "-".join(path).replace("_", "-"), *ALIASES.get(".".join(path), ()))
        out.append(ConfigOption(path, flags, kwargs, convert, default))
    return out


def add_config_arguments(parser: argparse.ArgumentParser, cls: type) -> list[ConfigOption]:
    """Add one option per field of ``cls`` to ``parser``; unset options stay unset."""
    options = config_options(cls)
    groups: dict[tuple[str, ...], Any] = {(): parser}
    for opt in options:
        owner = opt.path[:-1]
        if owner not in groups:  # a nested config: its own section of the help
            groups[owner] = parser.add_argument_group(f"{'.'.join(owner)} (--{'-'.join(owner)}-*)")
        groups[owner].add_argument(
            *opt.flags, dest=opt.dest, default=argparse.SUPPRESS, **opt.kwargs
        )
    return options


def build_config(cls: type, options: list[ConfigOption], args: argparse.Namespace) -> Any:
    """The config of the options given in ``args``; the others keep their defaults."""
    given: dict[tuple[str, ...], Any] = {
        opt.path: opt.convert(getattr(args, opt.dest)) for opt in options if hasattr(args, opt.dest)
    }
    return _build(cls, (), given)


def _build(cls: type, prefix: tuple[str, ...], given: dict[tuple[str, ...], Any]) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        path = (*prefix, f.name)
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            if any(p[: len(path)] == path for p in given):
                kwargs[f.name] = _build(hint, path, given)
        elif path in given:
            kwargs[f.name] = given[path]
    return cls(**kwargs)


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``hyplan train``: every :class:`TrainConfig` field, ``--resume``,
    ``--overwrite``."""
    add_config_arguments(parser, TrainConfig)
    run = parser.add_mutually_exclusive_group()
    run.add_argument("--resume", action="store_true",
                     help="continue the run in --out from its checkpoint")  # fmt: skip
    run.add_argument("--overwrite", action="store_true",
                     help="start afresh: delete the run in --out (checkpoint, log, curves, "
                          "episodes) first")  # fmt: skip
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="a setting of the method's own settings class, repeatable: "
             + ", ".join(f"{m} ({c})" for m, c in SETTINGS_CLASSES.items())
             + " (e.g. --set n_step=10 --set alpha_lr=3e-3)",
    )  # fmt: skip


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed ``hyplan train`` arguments.

    Without ``--backend``, several collectors run as local processes.
    """
    given = argparse.Namespace(**vars(args))
    if not hasattr(given, "backend") and getattr(given, "num_collectors", 1) > 1:
        given.backend = "process"
    return build_config(TrainConfig, config_options(TrainConfig), given)


def cmd_train(args: argparse.Namespace) -> int:
    """``hyplan train``: run :func:`train` with a tqdm bar on stderr; print the summary.

    Returns 2, with a one-line message on stderr, for a run folder that holds a run
    (without ``--resume`` / ``--overwrite``), a missing or unusable checkpoint, or a
    resumed run of another config.
    """
    from tqdm import tqdm

    try:
        config = config_from_args(args)
    except ValueError as e:
        return report_train_error(e)
    resume, overwrite = bool(args.resume), bool(getattr(args, "overwrite", False))
    if config.method == "autobots":
        return _train_autobots(config, args, overwrite)
    overrides: dict[str, str] = {}
    if getattr(args, "set", None):
        try:
            if config.method not in SETTINGS_CLASSES:
                raise OverrideError(
                    f"--set: method {config.method!r} has no settings beyond the options; "
                    f"--set applies to {', '.join(SETTINGS_CLASSES)}"
                )
            overrides = parse_overrides(args.set)
        except OverrideError as e:
            return report_train_error(e)
    if config.method in BASELINE_METHODS:
        import importlib

        module = importlib.import_module(f"hyplan.learning.{config.method}")
        return module.run_from_cli(config, resume=resume, overwrite=overwrite,
                                   overrides=overrides)  # fmt: skip
    run_dir = Path(config.out_dir)
    try:
        check_run_dir(run_dir, resume, overwrite)
        done = 0
        if resume:
            ckpt = load_checkpoint(run_dir / CHECKPOINT_NAME, allow_version_mismatch=True)
            done = ckpt.counters.get("episodes", 0)
    except (RunExistsError, CheckpointError, FileNotFoundError) as e:
        return report_train_error(e)
    bar = tqdm(total=config.episodes, initial=done, file=sys.stderr,
               desc=f"train {config.method}")  # fmt: skip

    def progress(log: EpisodeLog) -> None:
        bar.update(1)
        bar.set_postfix(ret=f"{log.ret:.2f}", crash=int(log.crash), goal=int(log.goal))

    try:
        result = train(config, progress=progress, resume=resume, overwrite=overwrite)
    except CheckpointError as e:  # a resumed run of another config or code version
        bar.close()  # first, so that the message gets a line of its own
        return report_train_error(e)
    finally:
        bar.close()
    return _summary(config, result)


def _train_autobots(config: TrainConfig, args: argparse.Namespace, overwrite: bool) -> int:
    """``hyplan train --method autobots``: :func:`hyplan.learning.autobots.train_autobots`
    with the TrainConfig fields it shares (``lr`` and ``max_wall_s`` only when given, as
    the NavPPO defaults do not fit it); the checkpoint is ``out_dir/autobots.pt``."""
    import torch

    from hyplan.learning.autobots import AutobotsTrainConfig, train_autobots

    out = Path(config.out_dir) / "autobots.pt"
    if args.resume:
        print("hyplan train: error: --method autobots does not resume", file=sys.stderr)
        return 2
    if out.exists() and not overwrite:
        print(f"hyplan train: error: {out} exists; pass --overwrite to replace it",
              file=sys.stderr)  # fmt: skip
        return 2
    given = {"seed": config.seed, "split": config.split, "families": config.families}
    if hasattr(args, "lr"):
        given["lr"] = config.lr
    if hasattr(args, "max_wall_s") and config.max_wall_s is not None:
        given["max_wall_s"] = config.max_wall_s
    ab = dataclasses.replace(AutobotsTrainConfig(), **given)
    torch.set_num_threads(config.threads)

    def progress(step: int, parts: dict[str, float]) -> None:
        print(f"step {step}: loss {parts['total']:.2f} nll {parts['nll']:.2f} "
              f"ade {parts['ade']:.3f} m fde {parts['fde']:.3f} m", file=sys.stderr)  # fmt: skip

    result = train_autobots(ab, out, progress=progress)
    print(f"autobots: {result.windows} windows ({result.agents} agents), {result.steps} steps, "
          f"record {result.record_s:.0f} s, train {result.train_s:.0f} s")  # fmt: skip
    print(f"checkpoint: {result.checkpoint}")
    last = result.log[-1] if result.log else None
    return 0 if last is None or math.isfinite(last[1]) else 1


def _summary(config: TrainConfig, result: TrainResult) -> int:
    c = result.counters
    last = read_log(result.log)[-50:]

    def mean(k: str) -> float:
        return sum(float(r[k]) for r in last) / max(len(last), 1)

    print(
        f"{config.method}: {c['episodes']} episodes, {c['frames']} decisions, "
        f"{c['updates']} updates, {c['wall_ms'] / 1e3:.0f} s; last {len(last)} episodes: "
        f"return {mean('ret'):.3f}, crash {100 * mean('crash'):.0f}%, "
        f"goal {100 * mean('goal'):.0f}%"
    )
    print(f"checkpoint: {result.checkpoint}\nlog: {result.log}")
    print(f"curves: {result.run_dir / PLOT_NAME}")
    return 0 if math.isfinite(mean("ret")) else 1
