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
import importlib
import importlib.util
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

from hyplan.agents.overrides import OverrideError, apply_overrides, parse_overrides
from hyplan.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    config_from_dict,
    load_checkpoint,
)
from hyplan.learning.config import RESUMABLE_FIELDS, TrainConfig
from hyplan.learning.loop import (
    CHECKPOINT_NAME,
    LOG_NAME,
    PLOT_NAME,
    TRAIN_ERRORS,
    EpisodeLog,
    RunDirError,
    TrainResult,
    check_out_dir,
    check_run_dir,
    report_train_error,
    train,
    trim_log,
)
from hyplan.learning.plots import read_log

__all__ = [
    "ALIASES",
    "ConfigOption",
    "TrainStart",
    "add_config_arguments",
    "add_train_arguments",
    "build_config",
    "check_train_start",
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
    if isinstance(value, tuple | list):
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
    ``--overwrite``, ``--set`` and ``--debug``."""
    parser.usage = ("%(prog)s [--method METHOD] [--episodes N] [--out DIR] "
                    "[--resume | --overwrite] [OPTION ...]  (every option: --help)")  # fmt: skip
    add_config_arguments(parser, TrainConfig)
    run = parser.add_mutually_exclusive_group()
    run.add_argument("--resume", action="store_true",
                     help="continue the run in --out from its checkpoint, with its settings "
                          "(an option given must agree with the run's, except "
                          + ", ".join(_flag(f) for f in RESUMABLE_FIELDS) + ")")  # fmt: skip
    run.add_argument("--overwrite", action="store_true",
                     help="start afresh: delete the run in --out (checkpoint, log, curves, "
                          "episodes) first")  # fmt: skip
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="a setting of the method's own settings class, repeatable: "
             + ", ".join(f"{m} ({c})" for m, c in SETTINGS_CLASSES.items())
             + " (e.g. --set n_step=10 --set alpha_lr=3e-3)",
    )  # fmt: skip
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error instead of its one line")  # fmt: skip


def config_from_args(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """The :class:`TrainConfig` of parsed ``hyplan train`` arguments; the options not given
    keep ``base``'s values (default: the dataclass defaults).

    Without ``--backend``, several collectors run as local processes.
    """
    given = argparse.Namespace(**vars(args))
    if base is None and not hasattr(given, "backend") and getattr(given, "num_collectors", 1) > 1:
        given.backend = "process"
    options = config_options(TrainConfig)
    if base is None:
        return build_config(TrainConfig, options, given)
    values = {opt.path: _field(base, opt.path) for opt in options}
    values.update(_given(options, given))
    return _build(TrainConfig, (), values)


def _field(config: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        config = getattr(config, name)
    return config


def _given(options: list[ConfigOption], args: argparse.Namespace) -> dict[tuple[str, ...], Any]:
    """The field values of the options given on the command line."""
    return {opt.path: opt.convert(getattr(args, opt.dest))
            for opt in options if hasattr(args, opt.dest)}  # fmt: skip


def _flag(dest: str) -> str:
    """The option of a field (dotted path), its older alias where it has one."""
    return ALIASES.get(dest, ("--" + dest.replace(".", "-").replace("_", "-"),))[0]


AUTOBOTS_FIELDS: tuple[str, ...] = (
    "method", "seed", "split", "families", "out_dir", "threads", "lr", "max_wall_s",
)  # fmt: skip
"""The :class:`TrainConfig` fields that ``--method autobots`` reads; any other is refused."""

NO_INIT_FROM: tuple[str, ...] = ("autobots", "leader")
"""Methods that always start from a fresh initialisation (``--init-from`` is refused)."""


@dataclass(frozen=True)
class TrainStart:
    """A ``hyplan train`` call whose every setting was checked (:func:`check_train_start`).

    Attributes:
        config: the run's config (on ``--resume``: the run's settings, options applied).
        resume, overwrite: the run actions.
        overrides: ``--set`` settings of the method's own settings class.
        done: episodes the checkpoint to resume holds (0 for a new run).
    """

    config: TrainConfig
    resume: bool
    overwrite: bool
    overrides: dict[str, str]
    done: int = 0


def check_train_start(args: argparse.Namespace) -> TrainStart:
    """Check everything about a ``hyplan train`` call that can be checked before it
    writes anything: the settings, ``--set``, the run folder, the checkpoint to resume
    (and that the options given agree with its run), ``--init-from``, the backend.
    Changes nothing.

    Raises:
        ValueError, CheckpointError, FileNotFoundError, RunExistsError: with a one-line
            message that names the input and what to do (:func:`report_train_error`).
    """
    resume = bool(getattr(args, "resume", False))
    overwrite = bool(getattr(args, "overwrite", False))
    config = config_from_args(args)
    run_dir = Path(config.out_dir)
    done = 0
    if config.method == "autobots":
        _check_autobots(config, args, resume, overwrite)
    else:
        check_run_dir(run_dir, resume, overwrite)
        if resume:  # the run's own settings, the method included
            config, done = _resumed_config(args, run_dir)
            if done >= config.episodes:
                raise ValueError(f"--resume: the run in {run_dir} has {done} episodes of "
                                 f"--episodes {config.episodes}: pass a larger --episodes "
                                 "to train it on")  # fmt: skip
        elif config.init_from is not None:
            _check_init_from(config)
        _check_backend(config)
    if getattr(args, "set", None) and config.method not in SETTINGS_CLASSES:
        raise OverrideError(
            f"--set: method {config.method!r} has no settings beyond the options; "
            f"--set applies to {', '.join(SETTINGS_CLASSES)}"
        )
    overrides = parse_overrides(args.set) if getattr(args, "set", None) else {}
    if overrides:  # each names a field of the method's settings and a value it takes
        module = importlib.import_module(f"hyplan.learning.{config.method}")
        apply_overrides(getattr(module, SETTINGS_CLASSES[config.method])(), overrides)
    return TrainStart(config, resume, overwrite, overrides, done)


def _check_autobots(config: TrainConfig, args: argparse.Namespace, resume: bool,
                    overwrite: bool) -> None:  # fmt: skip
    if resume:
        raise ValueError("--method autobots does not resume; start it again with --overwrite")
    unread = [_flag(opt.dest) for opt in config_options(TrainConfig)
              if hasattr(args, opt.dest) and opt.path[0] not in AUTOBOTS_FIELDS]  # fmt: skip
    if unread:
        raise ValueError(
            f"--method autobots does not read {', '.join(unread)}; drop them (it reads "
            f"{', '.join(_flag(f) for f in AUTOBOTS_FIELDS[1:])})"
        )
    run_dir = Path(config.out_dir)
    check_out_dir(run_dir)
    out = run_dir / "autobots.pt"
    if out.exists() and not overwrite:
        raise ValueError(f"{out} exists; pass --overwrite to replace it")


def _resumed_config(args: argparse.Namespace, run_dir: Path) -> tuple[TrainConfig, int]:
    """The config of the run in ``run_dir`` with the options given applied, and the
    episodes its checkpoint holds; a given option that would change the run's identity
    (anything but :data:`RESUMABLE_FIELDS`) is refused by name."""
    path = run_dir / CHECKPOINT_NAME
    ckpt = load_checkpoint(path, allow_version_mismatch=True)
    done = int(ckpt.counters.get("episodes", 0))
    saved = ckpt.extra.get("train_config")
    if not isinstance(saved, dict):  # an older run: the options must give its settings
        return config_from_args(args), done
    try:
        run_config = config_from_dict(TrainConfig, saved)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: its training settings no longer make a config ({e}); "
                              "start a new run in another --out") from e  # fmt: skip
    options = config_options(TrainConfig)
    given = _given(options, args)
    conflicts = [
        f"{_flag(opt.dest)} {_shown(_field(run_config, opt.path))}, not {_shown(given[opt.path])}"
        for opt in options
        if opt.path in given and opt.path[0] not in RESUMABLE_FIELDS
        and given[opt.path] != _field(run_config, opt.path)
    ]  # fmt: skip
    if conflicts:
        raise ValueError(
            f"--resume: the run in {run_dir} was trained with {'; '.join(conflicts)}: drop "
            "these options to continue it as it was, or start a new run in another --out"
        )
    # The folder it is in now (it may have moved since, or been named relative to another
    # working folder).
    run_config = dataclasses.replace(run_config, out_dir=str(run_dir))
    return config_from_args(args, base=run_config), done


def _check_init_from(config: TrainConfig) -> None:
    """``--init-from`` names a checkpoint whose weights ``config.method`` can start from."""
    assert config.init_from is not None
    path, method = Path(config.init_from), config.method
    if method in NO_INIT_FROM:
        raise ValueError(f"--init-from: {method} always starts from a fresh initialisation; "
                         "drop --init-from")  # fmt: skip
    if not path.is_file():
        what = "a folder" if path.is_dir() else "no such file"
        raise FileNotFoundError(
            f"--init-from {path}: {what}; give a checkpoint file (a run's {CHECKPOINT_NAME} "
            f"or a shipped hyplan/checkpoints/<method>.pt)"
        )
    if method == "hylear":
        from hyplan.models.hylear import RUN_KIND

        wanted = RUN_KIND
    else:
        wanted = "navppo/*"  # any NavPPO's weights: a HyPlan run may start from NavPPO's
    kind = load_checkpoint(path, allow_version_mismatch=True).kind
    if kind != wanted and not (wanted == "navppo/*" and kind.startswith("navppo/")):
        raise CheckpointError(
            f"--init-from {path} holds {kind!r} weights, and {method} starts from "
            f"{wanted!r} ones: give a checkpoint of such a run"
        )
    if method != "hylear":  # HyLEAR's network sizes are its --set settings: checked there
        try:
            load_checkpoint(path, config=config.net, allow_version_mismatch=True)
        except CheckpointMismatchError as e:
            shown = " ".join(f"{_flag(f.replace('config.', 'net.', 1))} {_shown(a)}"
                              for f, a, _ in e.differences if f.startswith("config."))  # fmt: skip
            raise ValueError(f"--init-from {path} holds a network of other sizes ({shown}): "
                             "pass these options to start from it") from e  # fmt: skip


def _check_backend(config: TrainConfig) -> None:
    """The baselines' episode pool takes the backend
    (:func:`~hyplan.learning.episode_pool.pool_workers`); Ray must be installed for the
    others' ``--backend ray``."""
    if config.method in BASELINE_METHODS:
        from hyplan.learning.episode_pool import pool_workers

        pool_workers(config.num_collectors, config.backend, config.method, config.record)
    elif config.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError("--backend ray needs Ray, which is not installed: pip install "
                         "'hyplan[ray]', or pass --backend process")  # fmt: skip


def cmd_train(args: argparse.Namespace) -> int:
    """``hyplan train``: check the call (:func:`check_train_start`), then run the method's
    training with a progress bar on stderr and print the summary.

    Returns 2, with a one-line message on stderr, for anything the check refuses (nothing
    is written then); 130 on Ctrl-C, with a line that says how to resume. ``--debug``
    raises instead.
    """
    debug = bool(getattr(args, "debug", False))
    try:
        start = check_train_start(args)
        _make_run_dir(Path(start.config.out_dir))
    except (*TRAIN_ERRORS, OSError) as e:
        if debug:
            raise
        return report_train_error(e)
    if start.resume:
        trim_log(Path(start.config.out_dir), start.done)
    try:
        return _run(start, args)
    except (KeyboardInterrupt, Exception) as e:
        if debug or not _interrupted(e):
            raise
        print(f"\nhyplan train: interrupted; {_resume_hint(start.config)}", file=sys.stderr)
        return 130


def _make_run_dir(run_dir: Path) -> None:
    """Make the run folder once every setting is checked, before any progress is shown:
    :func:`check_out_dir` cannot see every folder that cannot be made (a virtual file
    system, a permission that ``access`` grants to root)."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"cannot make the run folder {run_dir}: {e.strerror}; give --out "
                          "another folder") from e  # fmt: skip


def _interrupted(e: BaseException) -> bool:
    """A Ctrl-C, or an error raised while one was handled (a library's broad ``except``
    that fails in turn, as TorchRL's PPO loss does when Ctrl-C lands in its forward)."""
    seen: set[int] = set()
    cur: BaseException | None = e
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, KeyboardInterrupt):
            return True
        seen.add(id(cur))
        cur = cur.__context__ or cur.__cause__
    return False


def _resume_hint(config: TrainConfig) -> str:
    """What an interrupted run left and how to go on."""
    run_dir = Path(config.out_dir)
    if config.method == "autobots":
        return f"{run_dir / 'autobots.pt'} was not written: run the command again"
    path = run_dir / CHECKPOINT_NAME
    try:
        done = load_checkpoint(path, allow_version_mismatch=True).counters.get("episodes", 0)
    except (CheckpointError, OSError):
        if not (run_dir / LOG_NAME).exists():
            return f"no episode ended in {run_dir}: run the command again"
        return (f"{run_dir} holds no checkpoint to resume: run the command again with "
                "--overwrite")  # fmt: skip
    return (f"{path} holds {done} episodes: `hyplan train --resume --out {run_dir}` "
            "continues the run from there")  # fmt: skip


def _run(start: TrainStart, args: argparse.Namespace) -> int:
    from tqdm import tqdm

    config = start.config
    if config.method == "autobots":
        return _train_autobots(config, args, start.overwrite)
    if config.method in BASELINE_METHODS:
        module = importlib.import_module(f"hyplan.learning.{config.method}")
        return module.run_from_cli(config, resume=start.resume, overwrite=start.overwrite,
                                   overrides=start.overrides)  # fmt: skip
    bar = tqdm(total=config.episodes, initial=start.done, file=sys.stderr,
               desc=f"train {config.method}")  # fmt: skip

    def progress(log: EpisodeLog) -> None:
        bar.update(1)
        bar.set_postfix(ret=f"{log.ret:.2f}", crash=int(log.crash), goal=int(log.goal))

    try:
        result = train(config, progress=progress, resume=start.resume, overwrite=start.overwrite)
    # A resumed run of another config or code version; a folder that access() allowed but
    # that cannot be made (a read-only or virtual file system).
    except (CheckpointError, RunDirError) as e:
        bar.close()  # first, so that the message gets a line of its own
        return report_train_error(e)
    finally:
        bar.close()
    return _summary(config, result)


def _train_autobots(config: TrainConfig, args: argparse.Namespace, overwrite: bool) -> int:
    """``hyplan train --method autobots``: :func:`hyplan.learning.autobots.train_autobots`
    with the TrainConfig fields it shares (``lr`` and ``max_wall_s`` only when given, as
    the NavPPO defaults do not fit it); the checkpoint is ``out_dir/autobots.pt``.
    :func:`check_train_start` refused ``--resume``, an existing checkpoint without
    ``--overwrite`` and the options it does not read."""
    import torch

    from hyplan.learning.autobots import AutobotsTrainConfig, train_autobots

    out = Path(config.out_dir) / "autobots.pt"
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
