"""The run plumbing the baselines' training recipes share (HyLEAR, HyLEAP, LEADER).

Each baseline trains in its own module (:mod:`hyplan.learning.hylear`,
:mod:`~hyplan.learning.hyleap`, :mod:`~hyplan.learning.leader`): its loss, its collection
and its update loop. What is the same for the three lives here once, on top of the run
folder rules of :mod:`hyplan.learning.loop`:

* :func:`open_run`: the method check, the episode workers and the run folder;
* :class:`BaselineRun`: a run of a network that is not NavPPO (HyLEAR's loss module,
  LEADER's networks): resuming its checkpoint (identity check, counters, torch RNG),
  one log line per episode, the wall-clock limit and the checkpoint's save;
* :func:`finish_run`: the curves and the :class:`~hyplan.learning.loop.TrainResult`;
* :func:`run_baseline_cli`: ``hyplan train --method <baseline>``'s settings (``--set``),
  error reporting (:func:`~hyplan.learning.loop.report_train_error`), progress and
  summary, and :func:`print_summary` of the last episodes.

HyLEAP's network is NavPPO: its run uses :class:`hyplan.learning.loop.TrainingRun`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from hyplan.agents.overrides import apply_overrides
from hyplan.checkpoint import (
    CheckpointMismatchError,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from hyplan.learning.config import TrainConfig
from hyplan.learning.episode_pool import pool_workers
from hyplan.learning.loop import (
    CHECKPOINT_NAME,
    LOG_NAME,
    PLOT_NAME,
    TRAIN_ERRORS,
    EpisodeLog,
    TrainResult,
    check_run_dir,
    prepare_run_dir,
    report_train_error,
)
from hyplan.learning.plots import plot_curves, read_log

__all__ = [
    "BaselineRun",
    "finish_run",
    "json_line",
    "open_run",
    "print_lines",
    "print_summary",
    "run_baseline_cli",
]

Display = tuple[Callable[[EpisodeLog], None], Callable[[], None]]
"""A run's progress display: what shows each episode's log line, and what closes it."""


def open_run(
    config: TrainConfig,
    method: str,
    resume: bool,
    overwrite: bool,
    record: bool = False,
    extra_files: tuple[str, ...] = (),
) -> tuple[Path, int]:
    """Check that ``config`` trains ``method`` and can run as asked, then prepare its
    folder (:func:`~hyplan.learning.loop.prepare_run_dir`; ``extra_files``: the method's
    own files that ``overwrite`` removes).

    Returns:
        ``(run_dir, workers)``: the run folder and the episode workers
        (:func:`~hyplan.learning.episode_pool.pool_workers`).

    Raises:
        ValueError: another method; Ray, ``direct`` with several collectors, recording
            with several; both ``resume`` and ``overwrite``.
        RunExistsError, RunDirError, FileNotFoundError: as
            :func:`~hyplan.learning.loop.check_run_dir`.
    """
    if config.method != method:
        raise ValueError(f"train_{method} trains method {method!r}, got {config.method!r}")
    workers = pool_workers(config.num_collectors, config.backend, method, record)
    run_dir = Path(config.out_dir)
    prepare_run_dir(run_dir, resume, overwrite, extra_files=extra_files)
    return run_dir, workers


@dataclass
class BaselineRun:
    """A baseline's run in progress: its folder, checkpoint, counters and log.

    The checkpoint (``run_dir/checkpoint.pt``) holds ``model``'s state (built from
    ``net_config``), the optimizer, the counters and ``extra`` =
    ``{identity_key: identity, "train_config": ..., settings_key: settings, "rng":
    {"torch": ...}}``; a run resumes only with the same ``identity``.

    Attributes:
        kind: the checkpoint's kind (e.g. ``"hylear/run"``).
        identity: what must match for a resumed run to be the same run (the config's
            identity and the method's settings).
    """

    config: TrainConfig
    run_dir: Path
    model: nn.Module
    net_config: Any
    kind: str
    optimizer: torch.optim.Optimizer
    counters: dict[str, int]
    identity_key: str
    identity: dict[str, Any]
    settings_key: str
    settings: Any
    progress: Callable[[EpisodeLog], None] | None = None
    identity_name: str = ""
    logs: list[EpisodeLog] = dataclasses.field(default_factory=list)
    t_run: float = dataclasses.field(default_factory=time.perf_counter)

    def __post_init__(self) -> None:
        self.wall0 = self.counters["wall_ms"]

    @property
    def checkpoint(self) -> Path:
        return self.run_dir / CHECKPOINT_NAME

    def resume(self) -> None:
        """Load the run's checkpoint into the model and optimizer; restore the counters
        and the torch RNG state.

        Raises:
            CheckpointMismatchError: a checkpoint of another kind, network config or
                identity (each differing entry of the identity named).
        """
        path = self.checkpoint
        ckpt = load_checkpoint(path, config=self.net_config, kind=self.kind, model=self.model,
                               optimizer=self.optimizer)  # fmt: skip
        saved = ckpt.extra.get(self.identity_key, {})
        if saved != self.identity:
            prefix = self.identity_name or self.identity_key
            got = saved if isinstance(saved, dict) else {}
            diffs = [(f"{prefix}.{k}", got.get(k, "<missing>"), v)
                     for k, v in self.identity.items() if got.get(k, "<missing>") != v]  # fmt: skip
            raise CheckpointMismatchError(path, diffs or [(prefix, saved, self.identity)])
        self.counters.update(ckpt.counters)
        self.wall0 = self.counters["wall_ms"]
        if "torch" in ckpt.extra.get("rng", {}):
            torch.set_rng_state(ckpt.extra["rng"]["torch"])

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t_run

    def out_of_time(self) -> bool:
        return self.config.max_wall_s is not None and self.elapsed_s() >= self.config.max_wall_s

    def log(self, log: EpisodeLog) -> None:
        """Keep ``log``, append it to ``log.jsonl`` and show it (``progress``)."""
        self.logs.append(log)
        with (self.run_dir / LOG_NAME).open("a") as fh:
            fh.write(json_line(log))
        if self.progress is not None:
            self.progress(log)

    def save(self) -> None:
        """Write the checkpoint (the wall time so far added to the counters)."""
        self.counters["wall_ms"] = self.wall0 + int(1e3 * self.elapsed_s())
        save_checkpoint(
            self.checkpoint, self.model, self.net_config, kind=self.kind,
            optimizer=self.optimizer, counters=self.counters,
            extra={self.identity_key: self.identity,
                   "train_config": config_to_dict(self.config),
                   self.settings_key: config_to_dict(self.settings),
                   "rng": {"torch": torch.get_rng_state()}},
        )  # fmt: skip


def json_line(log: EpisodeLog) -> str:
    """``log`` as one line of ``log.jsonl``."""
    return json.dumps(dataclasses.asdict(log)) + "\n"


def finish_run(run_dir: Path, counters: Mapping[str, int], logs: list[EpisodeLog]) -> TrainResult:
    """Draw the run's curves (when it logged an episode) and return its result."""
    if (run_dir / LOG_NAME).exists():
        plot_curves(run_dir / LOG_NAME, run_dir / PLOT_NAME)
    return TrainResult(run_dir, run_dir / CHECKPOINT_NAME, run_dir / LOG_NAME, dict(counters),
                       logs)  # fmt: skip


def print_summary(method: str, result: TrainResult) -> int:
    """Print the run's counters and its last 50 episodes' means, and where its files are;
    returns 0, or 1 when the mean return is not finite."""
    c = result.counters
    last = read_log(result.log)[-50:] if result.log.exists() else []

    def mean(k: str) -> float:
        return sum(float(r[k]) for r in last) / max(len(last), 1)

    print(f"{method}: {c['episodes']} episodes, {c['frames']} decisions, {c['updates']} "
          f"updates, {c['wall_ms'] / 1e3:.0f} s; last {len(last)} episodes: return "
          f"{mean('ret'):.3f}, crash {100 * mean('crash'):.0f}%, goal "
          f"{100 * mean('goal'):.0f}%")  # fmt: skip
    print(f"checkpoint: {result.checkpoint}\nlog: {result.log}")
    print(f"curves: {result.run_dir / PLOT_NAME}")
    return 0 if math.isfinite(mean("ret")) else 1


def run_baseline_cli(
    config: TrainConfig,
    resume: bool,
    overwrite: bool,
    overrides: Mapping[str, str] | None,
    settings_class: type | None,
    train: Callable[[Any, Callable[[EpisodeLog], None]], TrainResult],
    progress: Callable[[int], Display],
    summary: Callable[[TrainResult], int],
) -> int:
    """``hyplan train --method <baseline>``: the settings, the run, the summary.

    Args:
        overrides: ``--set`` values of ``settings_class``'s fields.
        settings_class: the method's settings (None: it has none, and ``overrides``
            must be empty).
        train: ``train(settings, progress) -> TrainResult`` (settings None without a
            settings class).
        progress: ``progress(episodes_done) -> (show, close)``: what shows each episode's
            log line, and what ends the display (before an error message or the summary).
        summary: prints the result; its return is the exit status.

    Returns:
        ``summary``'s status, or 2 with a one-line message on stderr
        (:func:`~hyplan.learning.loop.report_train_error`) for a setting that names no
        field or takes no such value, a run folder that cannot take the run, a missing
        or unusable checkpoint, or a config the method refuses.

    Raises:
        ValueError: ``overrides`` for a method without settings (``hyplan train`` refuses
            ``--set`` for it first).
    """
    if settings_class is None and overrides:
        raise ValueError(f"{config.method} has no settings to override: {sorted(overrides)}")
    done = 0
    try:
        # an OverrideError or a value the settings' own checks refuse: both ValueErrors
        settings = (apply_overrides(settings_class(), overrides or {})
                    if settings_class is not None else None)  # fmt: skip
        check_run_dir(Path(config.out_dir), resume, overwrite)
        if resume:
            ckpt = load_checkpoint(Path(config.out_dir) / CHECKPOINT_NAME,
                                   allow_version_mismatch=True)  # fmt: skip
            done = ckpt.counters.get("episodes", 0)
    except TRAIN_ERRORS as e:
        return report_train_error(e)
    show, close = progress(done)
    try:
        result = train(settings, show)
    except TRAIN_ERRORS as e:
        close()  # first, so that the message gets a line of its own
        return report_train_error(e)
    finally:
        close()
    return summary(result)


def print_lines(line: Callable[[EpisodeLog], str]) -> Callable[[int], Display]:
    """A :func:`run_baseline_cli` progress that prints ``line(log)`` on stderr per episode."""

    def start(done: int) -> Display:
        def show(log: EpisodeLog) -> None:
            print(line(log), file=sys.stderr, flush=True)

        return show, lambda: None

    return start
