"""HyLEAR's training: discrete SAC guided by IS-DESPOT (Gupta and Klusch 2023; REFERENCE.md 7).

The learner (:mod:`hyplan.models.hylear`: actor and twin Q networks on the intention image
and ``x_in``) learns off-policy from a replay buffer of single transitions, while the
executed action comes from a guidance rule: mostly IS-DESPOTp's action after a random
warm-up (:mod:`hyplan.learning.hylear_collect`). At test the actor drives alone, greedily
(:mod:`hyplan.agents.hylear`). The update is TorchRL's ``DiscreteSACLoss`` with a
``ReplayBuffer`` over a ``LazyTensorStorage`` (:mod:`hyplan.learning.hylear_loss`); the
settings are :class:`~hyplan.learning.hylear_settings.HyLEARSettings`. This module is the
recipe: the run, its export and its command; the run plumbing is the baselines' shared one
(:mod:`hyplan.learning.baseline_run`).

TrainConfig fields read: ``episodes``, ``lr``, ``gamma`` (SAC and planner discount),
``max_grad_norm``, ``reward`` (the training reward; evaluation keeps the env default),
``seed`` (scene order, planner, guidance, torch), ``split``, ``families``,
``num_scenarios``, ``max_trials`` (None: :attr:`HyLEARSettings.max_trials`), ``max_depth``,
``checkpoint_every``, ``max_wall_s``, ``out_dir``, ``threads``, ``init_from`` (a HyLEAR
run checkpoint, kind :data:`RUN_KIND`: a later training phase starts from its actor, twin
Q networks and temperature, its targets a copy of those Q networks, with a fresh optimizer
and an empty buffer).
Not read: the NavPPO and
PPO fields, ``time_budget_s`` (the search is trial-capped under the non-binding
:attr:`HyLEARSettings.planner_budget_s`, so that the machine's load does not change what
is learned), ``record`` (no MCAP episodes).

``num_collectors`` N > 1 with ``backend="process"``: the episodes run in rounds of N in
worker processes (:mod:`hyplan.learning.episode_pool`), each with the actor's weights of
the round's start; the learner then adds each episode's transitions to the buffer and
runs the SAC updates that episode's decisions call for (one per ``update_every``
decisions after the warm-up, as in one process), in episode order. So the updates follow
their episode instead of interleaving with its decisions, and the warm-up's decision
count (:func:`~hyplan.learning.hylear_collect.guided_action`) of a round's episodes starts
at the round's start. One collector keeps the sequential loop, updates between decisions.

Simplified against the reference, and why: a warm-up of 1000 decisions instead of
SAC-discrete's usual 20 000 (ours is a run of about half an hour); the intention image
instead of its bird's-eye segmentation, and ``x_in`` (r_{t-1}, one-hot acc_{t-1}, v)
instead of (reward, velocity x / y, last action). The replay buffer is not saved with the
checkpoint (up to gigabytes of images): a resumed run refills it to ``warmup_steps``
transitions before its next update; its episodes continue the scene order (none is
repeated), so it is not bit-exact.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import DiscreteSACLoss, SoftUpdate

from envs.config import DISCOUNT
from envs.sim import Simulator
from hyplan.checkpoint import (
    CheckpointMismatchError,
    config_from_dict,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from hyplan.learning.baseline_run import (
    BaselineRun,
    Display,
    finish_run,
    open_run,
    print_summary,
    run_baseline_cli,
)
from hyplan.learning.config import TrainConfig
from hyplan.learning.episode_pool import EpisodePool
from hyplan.learning.factories import scene_order, torch_threads
from hyplan.learning.hylear_collect import (
    SOURCE_KEY as SOURCE_KEY,
)
from hyplan.learning.hylear_collect import (
    STEPS_KEY as STEPS_KEY,
)
from hyplan.learning.hylear_collect import (
    CollectedEpisode,
    HyLEAREpisodes,
    collect_episode,
    episode_log,
    make_planner,
)
from hyplan.learning.hylear_collect import (
    Source as Source,
)
from hyplan.learning.hylear_collect import (
    guided_action as guided_action,
)
from hyplan.learning.hylear_loss import make_loss, sac_update
from hyplan.learning.hylear_settings import HyLEARSettings
from hyplan.learning.loop import EpisodeLog, TrainResult, merge_phases
from hyplan.models.hylear import ACTOR_KIND, RUN_KIND, actor_net

__all__ = [
    "HyLEARResult",
    "export_checkpoint",
    "run_from_cli",
    "train_hylear",
]
# The settings, the SAC update and the collection live in hylear_settings, hylear_loss and
# hylear_collect; their names stay importable from here (they are not re-documented here).

_make_planner = make_planner  # the name earlier scripts import (docs/results/learned-baselines)

HyLEARResult = TrainResult
"""What :func:`train_hylear` returns (the run folder, checkpoint, log, counters and this
call's episodes)."""


def train_hylear(
    config: TrainConfig,
    settings: HyLEARSettings | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: Callable[[EpisodeLog], None] | None = None,
    processes: bool = True,
) -> HyLEARResult:
    """Train HyLEAR for ``config.episodes`` episodes in ``config.out_dir`` (module docstring).
    ``processes=False`` drives the rounds of ``num_collectors > 1`` in this process (the
    same run; tests).

    The run folder holds ``checkpoint.pt`` (kind :data:`RUN_KIND`: the loss module's
    state, the optimizer, counters episodes / frames / updates / wall_ms, the torch RNG
    state), ``log.jsonl`` (one :class:`~hyplan.learning.loop.EpisodeLog` per episode;
    ``planner`` holds the shares of planner-chosen and warm-up actions, how often the
    learner's greedy action equals the planner's, and the planner's Table II means) and
    ``curves.png``.

    Raises:
        RunExistsError: the folder holds a run, and neither ``resume`` nor ``overwrite``.
        FileNotFoundError: ``resume`` without a checkpoint.
        CheckpointMismatchError: resuming a run of another config, settings or kind.
        ValueError: ``config.method`` is not ``"hylear"``; both ``resume`` and ``overwrite``;
            Ray, or ``direct`` with several collectors.
    """
    run_dir, workers = open_run(config, "hylear", resume, overwrite)
    settings = settings or HyLEARSettings()
    with torch_threads(config.threads):
        return _train(config, settings, run_dir, resume, progress, workers, processes)


def _optimizer(loss: DiscreteSACLoss, settings: HyLEARSettings, lr: float
               ) -> torch.optim.Optimizer:  # fmt: skip
    """One Adam over the loss module's parameters, the temperature's at ``alpha_lr``."""
    if settings.alpha_lr is None:
        return torch.optim.Adam(loss.parameters(), lr=lr)
    others = [p for p in loss.parameters() if p is not loss.log_alpha]
    groups = [{"params": others}]
    if isinstance(loss.log_alpha, nn.Parameter):  # not with fixed_alpha (a buffer)
        groups.append({"params": [loss.log_alpha], "lr": settings.alpha_lr})
    return torch.optim.Adam(groups, lr=lr)


def _init_from(loss: DiscreteSACLoss, path: str | Path, settings: HyLEARSettings) -> None:
    """A later phase: the networks (and temperature) of ``path``'s run, not its state."""
    fresh_actor = loss.actor_network_params.detach().clone()
    load_checkpoint(path, config=settings.net, kind=RUN_KIND, model=loss)
    if settings.reinit_actor:
        loss.actor_network_params.data.update_(fresh_actor)
    if settings.fixed_alpha:
        loss.log_alpha.fill_(math.log(settings.alpha_init))


def _train(
    config: TrainConfig, settings: HyLEARSettings, run_dir: Path, resume: bool,
    progress: Callable[[EpisodeLog], None] | None, workers: int = 1, processes: bool = True,
) -> HyLEARResult:  # fmt: skip
    torch.manual_seed(config.seed)
    loss = make_loss(settings, config.gamma)
    optimizer = _optimizer(loss, settings, config.lr)
    counters = {"episodes": 0, "frames": 0, "updates": 0, "wall_ms": 0}
    if config.init_from is not None and not resume:
        _init_from(loss, config.init_from, settings)
    # SoftUpdate's constructor copies the online Q networks into the targets: a new phase
    # starts its targets from the loaded networks, a resumed run restores its saved ones.
    updater = SoftUpdate(loss, tau=settings.tau)
    run = BaselineRun(config, run_dir, loss, settings.net, RUN_KIND, optimizer, counters,
                      "train_identity", _identity(config, settings), "hylear", settings,
                      progress, identity_name="train")  # fmt: skip
    if resume:
        run.resume()
    buffer = ReplayBuffer(storage=LazyTensorStorage(settings.buffer_size),
                          batch_size=settings.batch_size)  # fmt: skip
    min_fill = max(settings.batch_size, min(settings.warmup_steps, settings.buffer_size))

    def after_step(step: int) -> dict[str, float] | None:
        if step <= settings.warmup_steps or step % settings.update_every or len(buffer) < min_fill:
            return None
        counters["updates"] += 1
        return sac_update(loss, optimizer, updater, buffer.sample(), config.max_grad_norm)

    def finish(scene_id: str, ep: CollectedEpisode, wall_s: float) -> bool:
        """Count and log one episode; save when due; True when the run is done."""
        counters["episodes"] += 1
        counters["frames"] += ep.length
        run.log(episode_log(counters["episodes"], scene_id, ep, wall_s))
        done = counters["episodes"] >= config.episodes or run.out_of_time()
        if done or counters["episodes"] % config.checkpoint_every == 0:
            run.save()
        return done

    if workers == 1:
        _sequential(config, settings, loss, buffer, counters, after_step, finish)
    elif counters["episodes"] < config.episodes:
        _rounds(config, settings, loss, buffer, counters, after_step, finish, workers, processes)
    return finish_run(run_dir, counters, run.logs)


AfterStep = Callable[[int], "dict[str, float] | None"]
"""The updates after decision ``step`` of the run (their losses, or None)."""
Finish = Callable[[str, CollectedEpisode, float], bool]
"""Count, log and (when due) save an episode; True when the run is done."""


def _sequential(
    config: TrainConfig, settings: HyLEARSettings, loss: DiscreteSACLoss, buffer: ReplayBuffer,
    counters: dict[str, int], after_step: AfterStep, finish: Finish,
) -> None:  # fmt: skip
    """One collector: the episodes one after the other, the updates between decisions."""
    sim = Simulator(config.sim_config())
    planner = make_planner(config, settings)
    order = scene_order(config)
    while counters["episodes"] < config.episodes:
        e = counters["episodes"]
        scene = order[e % len(order)]
        t_ep = time.perf_counter()
        # One generator per episode: a resumed run draws what the uninterrupted one would.
        rng = np.random.default_rng([config.seed, e])
        ep = collect_episode(sim, scene, planner, loss.actor_network, settings, rng,
                             counters["frames"], buffer.add, after_step,
                             seed=config.seed + e, gamma=config.gamma)  # fmt: skip
        if finish(scene.scene_id, ep, time.perf_counter() - t_ep):
            break


def _rounds(
    config: TrainConfig, settings: HyLEARSettings, loss: DiscreteSACLoss, buffer: ReplayBuffer,
    counters: dict[str, int], after_step: AfterStep, finish: Finish, workers: int,
    processes: bool,
) -> None:  # fmt: skip
    """Several collectors: rounds of episodes with the round's actor weights, then each
    episode's transitions and updates in episode order."""
    with EpisodePool(HyLEAREpisodes(config, settings), workers, processes,
                     config.threads) as pool:  # fmt: skip
        done = False
        while not done:
            step0 = counters["frames"]
            _, results, share = pool.next_round(
                actor_net(loss.actor_network).state_dict(), counters["episodes"],
                config.episodes, task=lambda e, step0=step0: (e, step0),
            )  # fmt: skip
            for scene_id, ep, batch in results:
                t_up = time.perf_counter()
                if batch is not None:
                    buffer.extend(batch)
                start = counters["frames"]
                for step in range(start + 1, start + ep.length + 1):
                    losses = after_step(step)
                    if losses is not None:
                        ep.losses.append(losses)
                done = finish(scene_id, ep, share + time.perf_counter() - t_up)
                if done:
                    break


def _identity(config: TrainConfig, settings: HyLEARSettings) -> dict[str, Any]:
    return {**config.identity(), "hylear": config_to_dict(settings)}


def export_checkpoint(
    run_checkpoint: str | Path, out_path: str | Path, earlier: Sequence[str | Path] = ()
) -> Path:
    """Write a run's actor alone (kind :data:`ACTOR_KIND`, no optimizer): the shipped form.

    The counters (Table I's training time: ``wall_ms``), the training config and the
    HyLEAR settings travel along.

    Args:
        earlier: the checkpoints (HyLEAR run or shipped) of the earlier phases of these
            weights (a run started with ``init_from``), oldest first: their counters are
            added to the run's, so that the training time covers every phase;
            ``extra["phases"]`` lists each phase's counters, training config and settings
            (as :func:`hyplan.learning.loop.export_checkpoint` does).
    """
    ckpt = load_checkpoint(run_checkpoint, kind=RUN_KIND, allow_version_mismatch=True)
    settings = config_from_dict(HyLEARSettings, ckpt.extra.get("hylear", {}))
    loss = make_loss(settings, float(ckpt.extra.get("train_config", {}).get("gamma", DISCOUNT)))
    loss.load_state_dict(ckpt.model, strict=True)
    net = actor_net(loss.actor_network)
    extra = {k: v for k, v in ckpt.extra.items() if k != "rng"}
    counters = dict(ckpt.counters)
    if earlier:
        prevs = []
        for prev_path in earlier:
            prevs.append(load_checkpoint(prev_path, allow_version_mismatch=True))
            if prevs[-1].kind not in (RUN_KIND, ACTOR_KIND):
                raise CheckpointMismatchError(
                    Path(prev_path), [("kind", prevs[-1].kind, f"{RUN_KIND} or {ACTOR_KIND}")]
                )
        counters, extra["phases"] = merge_phases(ckpt, prevs, ("train_config", "hylear"))
    return save_checkpoint(out_path, net, settings.net, kind=ACTOR_KIND,
                           counters=counters, extra=extra)  # fmt: skip


def run_from_cli(
    config: TrainConfig,
    resume: bool = False,
    overwrite: bool = False,
    overrides: Mapping[str, str] | None = None,
) -> int:
    """``hyplan train --method hylear [--set FIELD=VALUE ...]``: train with
    :class:`HyLEARSettings` (the defaults, with ``overrides`` applied), a progress bar on
    stderr, then print the summary.

    Returns 0, 1 when the last episodes' mean return is not finite, or 2 (a message on
    stderr) for a setting that names no field or takes no such value, a run folder that
    holds a run without ``--resume`` / ``--overwrite``, a missing checkpoint to resume or
    one of another config or other settings
    (:func:`~hyplan.learning.baseline_run.run_baseline_cli`).
    """

    def bar(done: int) -> Display:
        from tqdm import tqdm

        shown = tqdm(total=config.episodes, initial=done, file=sys.stderr, desc="train hylear")

        def show(log: EpisodeLog) -> None:
            shown.update(1)
            shown.set_postfix(ret=f"{log.ret:.2f}", crash=int(log.crash), goal=int(log.goal),
                              guided=f"{log.planner.get('planner_share', 0):.2f}")  # fmt: skip

        return show, shown.close

    return run_baseline_cli(
        config, resume, overwrite, overrides, HyLEARSettings,
        lambda settings, show: train_hylear(config, settings, resume=resume,
                                            overwrite=overwrite, progress=show),
        bar, lambda result: print_summary("hylear", result),
    )  # fmt: skip
