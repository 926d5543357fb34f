"""The training loop of HyPlan and of the NavPPO / NavA2C learners (paper Alg. 3, Sect. III-B).

``train(TrainConfig(method=...))`` collects over the training scenes in a seeded order
(:mod:`hyplan.learning.factories`) and updates NavPPO:

* ``"hyplan"`` (Alg. 3): IS-DESPOT* drives (``L = L_tr``, the NavPPO critic as ``U``)
  one scene at a time; the action is sampled from the planner's ``pi^{IS-DESPOT*}``;
  after every ``update_every`` whole episodes NavPPO minimises the planner-ratio PPO loss
  (:class:`hyplan.loss.PlannerRatioPPOLoss`) for ``ppo_epochs``.
* ``"navppo"`` / ``"nava2c"`` (REFERENCE.md section 7): the NavPPO actor drives (speed
  only, steering from the pipeline) ``num_envs`` scenes at once; each
  ``[num_envs, rollout_len]`` batch is one update
  (:func:`hyplan.learning.batches.update_batch`: recurrent GAE over the batch, epochs over
  minibatches of whole slots) with TorchRL's ``ClipPPOLoss`` (GAE) or ``A2CLoss``
  (Monte-Carlo returns).

A run folder holds ``checkpoint.pt`` (weights, optimizer, counters, RNG states, the
learners' scene cursor; see :mod:`hyplan.checkpoint`), ``log.jsonl`` (one
:class:`EpisodeLog` per finished episode), ``curves.png`` and, when recording,
``episodes/``. A folder that already holds a run is refused unless the call resumes it or
overwrites it. ``resume=True`` continues a stopped run with the torch / planner RNG
states and counters restored. HyPlan: the next scene is a function of the episodes done,
so on one collector a continuation with a non-binding planning budget is bit-exact. The
learners: each collector resumes at the next scene of its part of the order (no scene is
repeated); the episodes in flight at the checkpoint are dropped and the new slots start
afresh, so the continuation is not bit-exact (the weights and counters are).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from envs.scenarios import Scene
from hyplan.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    config_from_dict,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from hyplan.keys import PLANNER_PI_KEY, PLANNER_VALUE_KEY, planner_stat_key
from hyplan.learning.batches import EpisodeTracker, training_dropout, update_batch
from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import (
    make_collector,
    make_loss,
    make_policy,
    scene_order,
    torch_threads,
)
from hyplan.learning.plots import plot_curves
from hyplan.learning.recording import _episode_recorder, _record_episode
from hyplan.loss import compute_advantage, total_loss
from hyplan.models.navppo import NavPPO, NavPPOConfig, NavPPOModules, make_navppo
from hyplan.recording.outcome import roll_up_events

__all__ = [
    "CHECKPOINT_NAME",
    "LOG_NAME",
    "PLOT_NAME",
    "EpisodeLog",
    "RunDirError",
    "RunExistsError",
    "TRAIN_ERRORS",
    "TrainResult",
    "TrainingRun",
    "check_out_dir",
    "check_run_dir",
    "checkpoint_kind",
    "export_checkpoint",
    "init_weights",
    "load_run",
    "prepare_run_dir",
    "report_train_error",
    "train",
    "trim_log",
    "update",
]

CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.jsonl"
PLOT_NAME = "curves.png"
EPISODES_DIR = "episodes"
SCENE_STARTS_KEY = "scene_starts"
"""Checkpoint ``extra`` entry of the learners: ``[num_collectors]`` scenes each started."""
_PLANNER_PREFIX = planner_stat_key("")


@dataclass(frozen=True)
class EpisodeLog:
    """One line of ``log.jsonl``: an episode's outcome, the update's losses, planner stats.

    ``wall_s``: HyPlan, the episode's collection and update; the learners, the wall time
    (collection and updates) since the previous batch in which an episode ended, shared
    equally among the episodes that ended in this one (the column sums to the run's time).
    ``losses``: the update that followed the episode (HyPlan: empty between updates) or,
    for the learners, the update on the batch it ended in.
    """

    episode: int
    scene_id: str
    ret: float
    length: int
    crash: bool
    near_miss: bool
    goal: bool
    wall_s: float
    losses: dict[str, float]
    planner: dict[str, float]
    value_mean: float | None = None


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns."""

    run_dir: Path
    checkpoint: Path
    log: Path
    counters: dict[str, int]
    episodes: list[EpisodeLog]


class RunDirError(ValueError):
    """The run folder cannot be made or written (a file, under a file, not writable)."""


class RunExistsError(FileExistsError):
    """The run folder already holds a run, and the call neither resumes nor overwrites it.

    Attributes:
        run_dir: the folder.
        found: the run's files found there (e.g. ``["checkpoint.pt", "log.jsonl"]``).
    """

    def __init__(self, run_dir: Path, found: list[str]) -> None:
        self.run_dir = run_dir
        self.found = found
        super().__init__(f"{run_dir} already holds a training run ({', '.join(found)})")


TRAIN_ERRORS: tuple[type[Exception], ...] = (
    RunExistsError, CheckpointError, FileNotFoundError, ValueError,
)  # fmt: skip
"""What keeps a training run from starting, reported by :func:`report_train_error`."""


def checkpoint_kind(method: str) -> str:
    """Checkpoint ``kind`` of a method's NavPPO weights, e.g. ``"navppo/hyplan"``."""
    return f"navppo/{method}"


def _episode_stats(ep: TensorDictBase) -> dict[str, Any]:
    nxt = ep.get("next")
    ev = nxt.get("events")
    out = roll_up_events({k: bool(ev.get(k).any()) for k in ("crash", "near_miss", "goal")})
    return {
        "ret": float(nxt.get("reward").sum()),
        "length": int(ep.batch_size[0]),
        "crash": out.crash,
        "near_miss": out.near_miss,
        "goal": out.goal,
    }


def _planner_stats(ep: TensorDictBase) -> dict[str, float]:
    """Episode means of the planner's per-decision outputs, ``pi`` excepted."""
    out: dict[str, float] = {}
    for key in ep.keys():  # noqa: SIM118 (a TensorDict's top-level keys)
        if isinstance(key, str) and key.startswith(_PLANNER_PREFIX) and key != PLANNER_PI_KEY:
            out[key.removeprefix(_PLANNER_PREFIX)] = float(ep.get(key).float().mean())
    return out


def update(
    config: TrainConfig,
    loss_module: Any,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    episodes: list[TensorDictBase],
    dropout_net: NavPPO | None = None,
) -> dict[str, float]:
    """``config.epochs`` gradient steps over the episodes (advantages fixed before the first).

    Args:
        dropout_net: switch this network's MC dropout on for the gradient steps (not for
            the advantages, computed before with the network as it is).

    Returns:
        The loss module's outputs averaged over the episodes and the steps.
    """
    for ep in episodes:
        compute_advantage(ep, loss_module.value_estimator)
    sums: dict[str, float] = {}
    with training_dropout(dropout_net):
        for _ in range(config.epochs):
            _episode_step(config, loss_module, optimizer, params, episodes, sums)
    return {k: v / config.epochs for k, v in sums.items()}


def _episode_step(
    config: TrainConfig,
    loss_module: Any,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    episodes: list[TensorDictBase],
    sums: dict[str, float],
) -> None:
    """One gradient step over ``episodes`` (their losses averaged), adding to ``sums``."""
    optimizer.zero_grad(set_to_none=True)
    total = torch.zeros(())
    for ep in episodes:
        out = loss_module(ep)
        total = total + total_loss(out) / len(episodes)
        for k, v in out.items():
            if isinstance(k, str):
                sums[k] = sums.get(k, 0.0) + float(v.detach()) / len(episodes)
    total.backward()
    torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
    optimizer.step()


def _rng_state(policy: Any) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if hasattr(policy, "rng_state"):
        state["policy"] = policy.rng_state()
    return state


def report_train_error(err: Exception) -> int:
    """``hyplan train``'s one-line message on stderr for a run that cannot start (a folder
    holding a run, a missing or unusable checkpoint, a bad setting); returns the exit
    status 2. The methods' ``run_from_cli`` catch :data:`TRAIN_ERRORS` with it."""
    import sys

    hint = ("; pass --resume to continue it or --overwrite to start afresh"
            if isinstance(err, RunExistsError) else "")  # fmt: skip
    print(f"hyplan train: error: {err}{hint}", file=sys.stderr)
    return 2


def check_run_dir(run_dir: Path, resume: bool = False, overwrite: bool = False) -> None:
    """Raise if a run in ``run_dir`` cannot start as asked; changes nothing.

    Raises:
        RunDirError: ``run_dir`` is a file, lies under a file, or cannot be written.
        RunExistsError: ``run_dir`` holds a checkpoint or a log, and neither ``resume``
            nor ``overwrite`` is set.
        FileNotFoundError: ``resume`` without a checkpoint.
        ValueError: both ``resume`` and ``overwrite``.
    """
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    check_out_dir(run_dir)
    if resume:
        if not (run_dir / CHECKPOINT_NAME).exists():
            raise FileNotFoundError(
                f"no checkpoint {run_dir / CHECKPOINT_NAME} to resume; start the run "
                "without --resume (or give --out the folder of the run)"
            )
        return
    found = [n for n in (CHECKPOINT_NAME, LOG_NAME) if (run_dir / n).exists()]
    if found and not overwrite:
        raise RunExistsError(run_dir, found)


def check_out_dir(run_dir: Path) -> None:
    """Raise :class:`RunDirError` unless ``run_dir`` is a folder this process can write, or
    can be made in the nearest folder above it that exists; changes nothing."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"the run folder {run_dir} is a file; give --out a folder (new, "
                          "or holding a run)")  # fmt: skip
    above = run_dir
    while not above.exists() and above != above.parent:
        above = above.parent
    if not above.is_dir():
        raise RunDirError(f"cannot make the run folder {run_dir}: {above} is a file; give "
                          "--out another folder")  # fmt: skip
    if not os.access(above, os.W_OK | os.X_OK):
        raise RunDirError(f"cannot write the run folder {run_dir}: {above} is not writable; "
                          "give --out another folder")  # fmt: skip


def prepare_run_dir(run_dir: Path, resume: bool, overwrite: bool,
                    extra_files: tuple[str, ...] = ()) -> None:
    """Check ``run_dir`` (:func:`check_run_dir`); with ``overwrite`` remove its run (the
    checkpoint, log, curves, recorded episodes and a method's ``extra_files``)."""
    check_run_dir(run_dir, resume, overwrite)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # e.g. a read-only file system that access() did not see
        raise RunDirError(f"cannot make the run folder {run_dir}: {e.strerror}; give --out "
                          "another folder") from e  # fmt: skip
    if overwrite:
        for name in (CHECKPOINT_NAME, LOG_NAME, PLOT_NAME, *extra_files):
            (run_dir / name).unlink(missing_ok=True)
        shutil.rmtree(run_dir / EPISODES_DIR, ignore_errors=True)


def trim_log(run_dir: Path, episodes: int) -> int:
    """Keep the log lines of the first ``episodes`` episodes of ``run_dir``'s log (the
    checkpoint's count), dropping the ones after it and a torn last line: an interrupted
    run logged episodes that its checkpoint does not hold, and a resumed run logs them
    again. Returns the number of lines dropped."""
    path = run_dir / LOG_NAME
    if not path.exists():
        return 0
    keep: list[str] = []
    lines = path.read_text().splitlines()
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and int(row.get("episode", 0)) <= episodes:
            keep.append(line)
    if len(keep) < len(lines):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(f"{line}\n" for line in keep))
        os.replace(tmp, path)
    return len(lines) - len(keep)


def load_run(
    run_dir: Path, config: TrainConfig, modules: NavPPOModules, optimizer: torch.optim.Optimizer
) -> tuple[dict[str, int], dict[str, Any], dict[str, Any]]:
    """Counters, RNG states and the checkpoint's ``extra`` of the run to resume."""
    path = run_dir / CHECKPOINT_NAME
    ckpt = load_checkpoint(
        path, config=config.net, kind=checkpoint_kind(config.method), model=modules.net,
        optimizer=optimizer,
    )  # fmt: skip
    saved = ckpt.extra.get("train_identity", {})
    if saved != config.identity():
        diffs = [
            (f"train.{k}", saved.get(k, "<missing>"), v)
            for k, v in config.identity().items()
            if saved.get(k, "<missing>") != v
        ]
        raise CheckpointMismatchError(path, diffs or [("train", saved, config.identity())])
    return dict(ckpt.counters), dict(ckpt.extra.get("rng", {})), dict(ckpt.extra)


def init_weights(config: TrainConfig, modules: NavPPOModules) -> None:
    """``config.init_from``'s network weights into ``modules`` (a warm start: the
    optimizer, counters and RNG start afresh). The network config must match."""
    assert config.init_from is not None
    ckpt = load_checkpoint(config.init_from, config=config.net, allow_version_mismatch=True)
    _require_navppo_kind(ckpt.kind, config.init_from)
    modules.net.load_state_dict(ckpt.model, strict=True)


def _require_navppo_kind(kind: str, path: str | Path) -> None:
    """Raise :class:`CheckpointMismatchError` unless ``kind`` is a NavPPO network's."""
    if not kind.startswith("navppo/"):
        raise CheckpointMismatchError(Path(path), [("kind", kind, "navppo/*")])


def train(
    config: TrainConfig,
    progress: Callable[[EpisodeLog], None] | None = None,
    resume: bool = False,
    overwrite: bool = False,
) -> TrainResult:
    """Train NavPPO by ``config.method`` for ``config.episodes`` episodes (paper Alg. 3).

    Args:
        config: the run.
        progress: called with each episode's log line (the CLI draws a progress bar).
        resume: continue the run in ``config.out_dir`` from its checkpoint.
        overwrite: start afresh in a folder that holds a run (its checkpoint, log, curves
            and recorded episodes are deleted first).

    Returns:
        The run folder, checkpoint and log paths, the counters and this call's episodes.

    Raises:
        RunExistsError: ``config.out_dir`` holds a checkpoint or a log and neither
            ``resume`` nor ``overwrite`` is set (nothing is changed).
        RunDirError: ``config.out_dir`` is a file, lies under one or cannot be written.
        FileNotFoundError: ``resume`` without a checkpoint.
        CheckpointMismatchError: resuming a run of another config, kind or code version.
        ValueError: both ``resume`` and ``overwrite``; ``method="autobots"`` (the predictor
            trains with :func:`hyplan.learning.autobots.train_autobots`).
    """
    if config.method == "autobots":
        raise ValueError("train() trains NavPPO; AutoBots trains with "
                         "hyplan.learning.autobots.train_autobots (hyplan train --method autobots)")
    run_dir = Path(config.out_dir)
    prepare_run_dir(run_dir, resume, overwrite)
    # The direct backend collects in this process: it gets the collectors' thread count.
    threads = config.threads if config.backend == "direct" else None
    with torch_threads(threads):
        return _train(config, run_dir, progress, resume)


@dataclass
class TrainingRun:
    """What both training loops share: the run's objects, counters and its save."""

    config: TrainConfig
    run_dir: Path
    modules: NavPPOModules
    optimizer: torch.optim.Optimizer
    loss_module: Any
    params: list[torch.nn.Parameter]
    policy: Any
    collector: Any
    counters: dict[str, int]
    progress: Callable[[EpisodeLog], None] | None
    logs: list[EpisodeLog] = dataclasses.field(default_factory=list)
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    t_run: float = dataclasses.field(default_factory=time.perf_counter)

    def __post_init__(self) -> None:
        self.wall0 = self.counters["wall_ms"]

    @property
    def dropout_net(self) -> NavPPO | None:
        """The network whose MC dropout the updates switch on (``mc_dropout_in_training``)."""
        return self.modules.net if self.config.mc_dropout_in_training else None

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t_run

    def out_of_time(self) -> bool:
        return self.config.max_wall_s is not None and self.elapsed_s() >= self.config.max_wall_s

    def log(self, log: EpisodeLog) -> None:
        self.logs.append(log)
        with (self.run_dir / LOG_NAME).open("a") as fh:
            fh.write(json.dumps(dataclasses.asdict(log)) + "\n")
        if self.progress is not None:
            self.progress(log)

    def save(self) -> None:
        self.counters["wall_ms"] = self.wall0 + int(1e3 * self.elapsed_s())
        save_checkpoint(
            self.run_dir / CHECKPOINT_NAME, self.modules.net, self.config.net,
            kind=checkpoint_kind(self.config.method), optimizer=self.optimizer,
            counters=self.counters,
            extra={
                "train_identity": self.config.identity(),
                "train_config": config_to_dict(self.config),
                "rng": _rng_state(self.policy),
                **self.extra,
            },
        )  # fmt: skip


def _train(
    config: TrainConfig,
    run_dir: Path,
    progress: Callable[[EpisodeLog], None] | None,
    resume: bool,
) -> TrainResult:
    torch.manual_seed(config.seed)
    modules = make_navppo(config.net)
    optimizer = torch.optim.Adam(modules.net.parameters(), lr=config.lr)
    counters = {"episodes": 0, "frames": 0, "updates": 0, "wall_ms": 0}
    rng: dict[str, Any] = {}
    saved: dict[str, Any] = {}
    if resume:
        counters, rng, saved = load_run(run_dir, config, modules, optimizer)
    elif config.init_from is not None:
        init_weights(config, modules)
    order = scene_order(config)
    n = config.num_collectors if config.backend != "direct" else 1
    starts = list(saved.get(SCENE_STARTS_KEY, [0] * n))
    if config.batched:
        pool = order
    else:  # one scene after the other: the next scene is a function of the episodes done
        start = counters["episodes"] % len(order)
        pool = order[start:] + order[:start]

    policy = make_policy(config, modules)
    collector = make_collector(config, modules, policy, pool, starts if config.batched else None)
    # Restore the RNG streams after the collector's construction, which draws from them.
    if "torch" in rng:
        torch.set_rng_state(rng["torch"])
    if "policy" in rng and hasattr(policy, "set_rng_state"):
        policy.set_rng_state(rng["policy"])
    run = TrainingRun(
        config, run_dir, modules, optimizer, make_loss(config, modules),
        list(modules.net.parameters()), policy, collector, counters, progress,
    )  # fmt: skip
    try:
        if config.backend == "ray":
            # Ray's remote collectors start from the policy's weights only once they are
            # sent (TorchRL warns when iteration starts before the first sync).
            collector.update_policy_weights_()
        if counters["episodes"] < config.episodes:
            if config.batched:
                _batch_loop(run, pool, starts)
            else:
                _episode_loop(run, pool)
    finally:
        collector.shutdown()
    if (run_dir / LOG_NAME).exists():
        plot_curves(run_dir / LOG_NAME, run_dir / PLOT_NAME)
    return TrainResult(run_dir, run_dir / CHECKPOINT_NAME, run_dir / LOG_NAME, counters, run.logs)


def _episode_loop(run: TrainingRun, pool: list[Scene]) -> None:
    """HyPlan: one whole episode per batch, an update after every ``update_every``."""
    config, counters = run.config, run.counters
    pending: list[TensorDictBase] = []
    recorder = _episode_recorder(config, run.run_dir)
    t_ep = time.perf_counter()
    for batch in run.collector:
        ep = batch.reshape(-1) if batch.batch_dims > 1 else batch
        stats = _episode_stats(ep)
        scene = pool[int(ep.get("scene_index")[0])] if config.num_collectors == 1 else None
        scene_id = scene.scene_id if scene is not None else "?"  # workers: own slices
        pending.append(ep)
        if recorder is not None and scene is not None:
            _record_episode(recorder, ep, scene, config)
        losses: dict[str, float] = {}
        if len(pending) >= config.update_every:
            losses = update(config, run.loss_module, run.optimizer, run.params, pending,
                            run.dropout_net)
            counters["updates"] += 1
            pending = []
            if config.backend != "direct":
                run.collector.update_policy_weights_()
        counters["episodes"] += 1
        counters["frames"] += stats["length"]
        value = ep.get(PLANNER_VALUE_KEY, None)
        run.log(EpisodeLog(
            episode=counters["episodes"], scene_id=scene_id, wall_s=time.perf_counter() - t_ep,
            losses=losses, planner=_planner_stats(ep),
            value_mean=float(value.nanmean()) if value is not None else None, **stats,
        ))  # fmt: skip
        t_ep = time.perf_counter()
        done = counters["episodes"] >= config.episodes or run.out_of_time()
        if done or counters["episodes"] % config.checkpoint_every == 0:
            run.save()
        if done:
            break


def _batch_loop(run: TrainingRun, order: list[Scene], starts: list[int]) -> None:
    """NavPPO / NavA2C: ``[num_envs, rollout_len]`` batches, an update after each.

    Every episode that ends in a batch gets its log line (with that batch's update
    losses); the checkpoint is written when the episode count passes a multiple of
    ``checkpoint_every``, at the end and when out of time. It stores each collector's
    count of started scenes (:data:`SCENE_STARTS_KEY`): a resumed run's collectors start
    at the next scene of the order; the episodes in flight at the checkpoint are dropped.
    """
    config, counters = run.config, run.counters
    recorder = _episode_recorder(config, run.run_dir)
    tracker = EpisodeTracker(len(starts), keep_steps=recorder is not None, starts=starts)
    run.extra[SCENE_STARTS_KEY] = tracker.scene_starts
    t_batch = time.perf_counter()
    for batch in run.collector:
        finished = tracker.add(batch)
        coef = config.entropy_coef_at(counters["episodes"])
        losses = update_batch(config, run.loss_module, run.optimizer, run.params, batch, coef,
                              run.dropout_net)
        counters["updates"] += 1
        counters["frames"] += int(batch.numel())
        if config.backend != "direct":
            run.collector.update_policy_weights_()
        before = counters["episodes"]
        if finished:  # the batches since the last episode end, shared among these episodes
            wall_s = (time.perf_counter() - t_batch) / len(finished)
            t_batch = time.perf_counter()
        for ep in finished:
            scene = order[ep.scene]
            if recorder is not None and ep.steps is not None:
                _record_episode(recorder, ep.steps, scene, config)
            counters["episodes"] += 1
            run.log(EpisodeLog(
                episode=counters["episodes"], scene_id=scene.scene_id, ret=ep.ret,
                length=ep.length, crash=ep.crash, near_miss=ep.near_miss, goal=ep.goal,
                wall_s=wall_s, losses=losses, planner={},
            ))  # fmt: skip
        done = counters["episodes"] >= config.episodes or run.out_of_time()
        every = config.checkpoint_every
        if done or counters["episodes"] // every > before // every:
            run.save()
        if done:
            break


def export_checkpoint(
    run_checkpoint: str | Path, out_path: str | Path, earlier: Sequence[str | Path] = ()
) -> Path:
    """Write a run's weights without the optimizer state (the shipped form, ~2.5 MB).

    The config, kind, counters and the run's training config travel along; the code
    version is the running one (the weights are the same bits).

    Args:
        earlier: the checkpoints of the earlier phases of these weights (a run started
            with ``init_from`` another's, of any NavPPO kind: a HyPlan run may start from
            NavPPO's weights), oldest first: their counters (episodes,
            frames, updates, wall time) are added to the run's, so Table I's training
            time covers every phase; ``extra["phases"]`` lists each phase's counters and
            training config (:func:`merge_phases`).
    """
    ckpt = load_checkpoint(run_checkpoint, allow_version_mismatch=True)
    net_config = config_from_dict(NavPPOConfig, ckpt.config)
    modules = make_navppo(net_config)
    modules.net.load_state_dict(ckpt.model, strict=True)
    extra = {k: v for k, v in ckpt.extra.items() if k != "rng"}
    counters = dict(ckpt.counters)
    if earlier:
        prevs = []
        for path in earlier:
            prevs.append(load_checkpoint(path, allow_version_mismatch=True))
            _require_navppo_kind(prevs[-1].kind, path)
        counters, extra["phases"] = merge_phases(ckpt, prevs)
    return save_checkpoint(
        out_path, modules.net, net_config, kind=ckpt.kind, counters=counters, extra=extra
    )


def merge_phases(
    ckpt: Any, earlier: Sequence[Any], keys: Sequence[str] = ("train_config",)
) -> tuple[dict[str, int], list[dict[str, Any]]]:
    """The counters of a run and of the earlier phases of its weights, summed, and the
    list of every phase, oldest first (Table I's training time covers them all).

    Each phase is recorded as ``{"kind", "counters", <keys of its extra>}``; an earlier
    checkpoint that is itself an export with ``extra["phases"]`` contributes its own
    phases (each phase appears once, however many exports it went through).

    Args:
        ckpt: the run's checkpoint (the last phase).
        earlier: the earlier phases' checkpoints, oldest first.
        keys: the ``extra`` entries each phase record keeps.
    """
    def record(c: Any) -> dict[str, Any]:
        return {"kind": c.kind, "counters": dict(c.counters),
                **{k: c.extra.get(k) for k in keys}}  # fmt: skip

    counters = {k: int(v) for k, v in ckpt.counters.items()}
    phases: list[dict[str, Any]] = []
    for prev in earlier:
        phases += prev.extra.get("phases") or [record(prev)]
        for k, v in prev.counters.items():
            counters[k] = counters.get(k, 0) + int(v)
    return counters, [*phases, record(ckpt)]
