"""HyLEAR's training: discrete SAC guided by IS-DESPOT (Gupta and Klusch 2023; REFERENCE.md 7).

The learner (:mod:`hyplan.models.hylear`: actor and twin Q networks on the intention image
and ``x_in``) learns off-policy from a replay buffer of single transitions, while the
executed action comes from a guidance rule (:func:`guided_action`): uniformly random for
the first ``warmup_steps`` decisions of the run, afterwards IS-DESPOTp's action
(:mod:`hyplan.agents.isdespotp`, hand-made bounds) with probability ``guide_prob`` = 0.8,
else each other action with an equal share (the reference's sampling distribution: 0.8 on
the planner's action, 0.1 on each other), or, with ``otherwise="learner"``, the learner's
own sampled action. Steering always comes from the planner's perception pipeline (hybrid
A* + pure pursuit), as at test. Every transition records which rule chose its action
(:class:`Source`). At test the actor drives alone, greedily (:mod:`hyplan.agents.hylear`).

The update is TorchRL's ``DiscreteSACLoss`` (Christodoulou 2019: target
``r + gamma (1 - terminated) sum_a pi(a|s') (min_j Q'_j(s', a) - alpha log pi(a|s'))``,
squared error on each Q net, actor ``sum_a pi (alpha log pi - min_j Q_j)``, temperature
tuned to the target entropy ``ratio * log 3``) with a ``ReplayBuffer`` over a
``LazyTensorStorage`` and Polyak target updates (``SoftUpdate``); one Adam over all
parameters (the losses touch disjoint parameters: the targets are computed without
gradient and the actor loss reads detached Q parameters).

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
count (:func:`guided_action`) of a round's episodes starts at the round's start. One
collector keeps the sequential loop, updates between decisions.

``HyLEARSettings.n_step`` > 1 (default 1, the reference's TD(0)) stores n-step
transitions, the way TorchRL's ``MultiStep`` transform does: the clipped rewards of up to
n decisions summed with discount, the input n decisions later as the next input, and
``steps_to_next_obs`` = the steps taken, so that ``DiscreteSACLoss``'s TD(0) estimator
discounts the bootstrap by ``gamma ** steps`` (the episode's end shortens the window). The
n-step return is that of the guided behaviour, uncorrected (as in n-step SAC-discrete
variants); TD(lambda) needs ordered trajectories, which a buffer of single transitions
does not give.

Simplified against the reference, and why: Polyak targets (``tau``) instead of its hard
copy every few thousand steps (the TorchRL way, ``SoftUpdate``); separate trunks for the
actor and each Q net instead of a convolution shared with Q1 (``DiscreteSACLoss`` makes
independent Q copies); a warm-up of 1000 decisions instead of SAC-discrete's usual 20 000
(ours is a run of about half an hour); the intention image instead of its bird's-eye
segmentation, and ``x_in`` (r_{t-1}, one-hot acc_{t-1}, v) instead of (reward, velocity
x / y, last action); the reward for the Q targets is clipped to [-1, 1] as the reference
does, while ``x_in``'s ``r_{t-1}`` is the unclipped training reward (as LearnerAgent
rebuilds it at test). A transition cut by the 25 s timeout has no next input and is not
stored. The replay buffer is not saved with the checkpoint (up to gigabytes of images): a
resumed run refills it to ``warmup_steps`` transitions before its next update; its
episodes continue the scene order (none is repeated), so it is not bit-exact.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import DiscreteSACLoss, SoftUpdate

from envs.actions import NUM_ACTIONS, Action
from envs.config import DISCOUNT
from envs.scenarios import Scene
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, ObservationHistory
from hyplan.agents.despot import DespotAgent, hand_made_bounds
from hyplan.agents.isdespotp import isdespotp_config
from hyplan.agents.overrides import apply_overrides
from hyplan.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    config_from_dict,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from hyplan.keys import PLANNER_STATS
from hyplan.learning.config import TrainConfig
from hyplan.learning.episode_pool import EpisodePool, pool_workers
from hyplan.learning.factories import scene_order, torch_threads
from hyplan.learning.loop import (
    CHECKPOINT_NAME,
    LOG_NAME,
    PLOT_NAME,
    TRAIN_ERRORS,
    EpisodeLog,
    TrainResult,
    check_run_dir,
    merge_phases,
    prepare_run_dir,
    report_train_error,
)
from hyplan.learning.plots import plot_curves, read_log
from hyplan.models.hylear import (
    ACTION_VALUE_KEY,
    ACTOR_KIND,
    RUN_KIND,
    HyLEARNetConfig,
    actor_net,
    make_actor,
    make_qvalue,
)
from hyplan.models.navppo import ACTION_KEY, IMAGE_KEY, X_IN_KEY, build_x_in
from hyplan.recording.outcome import roll_up

__all__ = [
    "ACTOR_KIND",
    "RUN_KIND",
    "SOURCE_KEY",
    "HyLEARResult",
    "HyLEARSettings",
    "Source",
    "collect_episode",
    "export_checkpoint",
    "guided_action",
    "make_loss",
    "run_from_cli",
    "sac_update",
    "train_hylear",
]

SOURCE_KEY = "source"  # int64 []: the Source of a transition's action


class Source(IntEnum):
    """Which rule chose an executed action in training."""

    WARMUP = 0  # uniformly random, before warmup_steps decisions of the run
    PLANNER = 1  # IS-DESPOTp's action
    OTHER = 2  # one of the actions the planner did not choose, uniformly
    LEARNER = 3  # the learner's sampled action (otherwise="learner")


@dataclass(frozen=True)
class HyLEARSettings:
    """HyLEAR's own settings (the reference's where known).

    Args:
        guide_prob: chance of executing the planner's action after the warm-up
            (reference: 0.8).
        otherwise: what runs in the other cases: ``"other"``, one of the two actions the
            planner did not pick, uniformly (the reference's 0.1 / 0.1), or ``"learner"``,
            the learner's action sampled from its policy.
        warmup_steps: decisions of uniformly random actions at the start of a run, and the
            transitions the buffer holds before the first update (SAC-discrete: 20 000;
            smaller here for a run of half an hour).
        buffer_size: replay buffer capacity, transitions (each holds two 21 kB images).
        batch_size: transitions per gradient step (SAC-discrete: 64).
        update_every: decisions per gradient step (SAC-discrete's update interval: 4).
        tau: Polyak rate of the target Q networks (``SoftUpdate``).
        target_entropy_ratio: target entropy = ratio * log(3) (SAC-discrete: 0.98).
        alpha_init: initial temperature (the reference: log alpha = 0).
        fixed_alpha: keep the temperature at ``alpha_init`` (SAC v1's fixed temperature)
            instead of tuning it to the target entropy (default False, the reference's).
            A run started from ``init_from`` then also starts at ``alpha_init`` rather
            than the loaded temperature. Why: the soft value pays ``alpha * H`` per
            decision, and with alpha 0.03 and H about 1 that exceeds the reference reward's
            step costs (0.005 / 0.01), so a longer episode is worth more than the goal;
            tuning alpha down moves its log only about lr per update.
        reward_clip: the Q targets' rewards are clipped to [-reward_clip, reward_clip]
            (reference: 1).
        n_step: decisions per stored transition (module docstring; 1: the reference's
            one-step TD target). More propagates delayed rewards (the goal, about 50
            decisions ahead) n times faster per update, at the price of the guided
            behaviour's bias.
        unobserved: the guide's action where no exo agent is visible: ``"planner"`` (the
            search's, default) or ``"accelerate"`` (the reference's training rule: it
            consults IS-DESPOT only while a pedestrian is observable and opens the throttle
            otherwise; the perception still runs for the learner's image).
        alpha_lr: the learning rate of the temperature's log (None: the run's ``lr``, one
            Adam over all parameters). The log moves about this much per update, so with
            3e-4 and a few thousand updates a learned temperature cannot follow the policy's
            entropy when the actor collapses within a few hundred updates.
        reinit_actor: with ``TrainConfig.init_from``, load the earlier phase's twin Q
            networks (and temperature) but start a freshly initialised actor, so that a
            policy collapsed onto one action (a saturated softmax has almost no gradient
            towards the others) can follow the critic again.
        max_trials: the planner's trial cap when ``TrainConfig.max_trials`` is None.
        planner_budget_s: the planner's time cap, s, set high so that the trial cap binds.
        net: the networks' sizes.
    """

    guide_prob: float = 0.8
    otherwise: Literal["other", "learner"] = "other"
    warmup_steps: int = 1000
    buffer_size: int = 50_000
    batch_size: int = 64
    update_every: int = 4
    tau: float = 0.005
    target_entropy_ratio: float = 0.98
    alpha_init: float = 1.0
    fixed_alpha: bool = False
    reward_clip: float = 1.0
    n_step: int = 1
    unobserved: Literal["planner", "accelerate"] = "planner"
    reinit_actor: bool = False
    alpha_lr: float | None = None
    max_trials: int = 3
    planner_budget_s: float = 1.0
    net: HyLEARNetConfig = field(default_factory=HyLEARNetConfig)

    def __post_init__(self) -> None:
        if not 0.0 <= self.guide_prob <= 1.0:
            raise ValueError(f"guide_prob must be in [0, 1], got {self.guide_prob}")
        if self.otherwise not in ("other", "learner"):
            raise ValueError(f"otherwise must be 'other' or 'learner', got {self.otherwise!r}")
        if self.unobserved not in ("planner", "accelerate"):
            raise ValueError(
                f"unobserved must be 'planner' or 'accelerate', got {self.unobserved!r}"
            )
        if self.warmup_steps < 0 or self.max_trials < 1 or self.planner_budget_s <= 0:
            raise ValueError("warmup_steps >= 0, max_trials >= 1, planner_budget_s > 0 required")
        if min(self.buffer_size, self.batch_size, self.update_every, self.n_step) < 1:
            raise ValueError("buffer_size, batch_size, update_every and n_step must be >= 1")
        if self.batch_size > self.buffer_size:
            raise ValueError("batch_size cannot exceed buffer_size")
        if self.alpha_lr is not None and not self.alpha_lr > 0:
            raise ValueError(f"alpha_lr must be > 0 (or None), got {self.alpha_lr}")
        if not 0.0 < self.tau <= 1.0 or self.alpha_init <= 0 or self.reward_clip <= 0:
            raise ValueError("tau in (0, 1], alpha_init > 0 and reward_clip > 0 required")
        if not 0.0 <= self.target_entropy_ratio <= 1.0:
            raise ValueError("target_entropy_ratio must be in [0, 1]")


def guided_action(
    rng: np.random.Generator,
    step: int,
    planner_acc: int,
    learner_acc: int,
    settings: HyLEARSettings,
) -> tuple[int, Source]:
    """The executed action of training decision ``step`` (0-based, counted over the run).

    Warm-up (``step < warmup_steps``): uniform over the 3 actions. After it: the planner's
    action with probability ``guide_prob``; else, by ``settings.otherwise``, one of the
    other two actions uniformly or ``learner_acc``.
    """
    if step < settings.warmup_steps:
        return int(rng.integers(NUM_ACTIONS)), Source.WARMUP
    if rng.random() < settings.guide_prob:
        return int(planner_acc), Source.PLANNER
    if settings.otherwise == "learner":
        return int(learner_acc), Source.LEARNER
    others = [a for a in range(NUM_ACTIONS) if a != int(planner_acc)]
    return int(others[int(rng.integers(len(others)))]), Source.OTHER


def make_loss(
    settings: HyLEARSettings,
    gamma: float,
    actor: ProbabilisticActor | None = None,
    qvalue: TensorDictModule | None = None,
) -> DiscreteSACLoss:
    """TorchRL's ``DiscreteSACLoss`` over the actor and twin Q networks (default: fresh
    :func:`~hyplan.models.hylear.make_actor` and :func:`~hyplan.models.hylear.make_qvalue`
    of ``settings.net``; the loss makes two independently initialised Q copies of
    ``qvalue`` and their targets).

    Squared-error Q loss (the reference's), TD(0) targets with discount ``gamma``, target
    Q networks for the targets (updated by ``SoftUpdate``), the temperature learned
    towards ``target_entropy_ratio * log 3``. The Q copies are run in a loop instead of
    ``vmap`` (the trunk's GroupNorm does not run under ``vmap``).
    """
    loss = DiscreteSACLoss(
        actor if actor is not None else make_actor(settings.net),
        qvalue if qvalue is not None else make_qvalue(settings.net), action_space="categorical",
        num_actions=NUM_ACTIONS, num_qvalue_nets=2, loss_function="l2",
        alpha_init=settings.alpha_init, target_entropy_weight=settings.target_entropy_ratio,
        fixed_alpha=settings.fixed_alpha,
        delay_qvalue=True, deactivate_vmap=True,
    )  # fmt: skip
    loss.set_keys(action=ACTION_KEY, action_value=ACTION_VALUE_KEY)
    loss.make_value_estimator(gamma=gamma)
    return loss


def sac_update(
    loss: DiscreteSACLoss,
    optimizer: torch.optim.Optimizer,
    target_updater: SoftUpdate,
    batch: TensorDict,
    max_grad_norm: float,
) -> dict[str, float]:
    """One gradient step on ``batch`` (actor, twin Q and temperature losses summed; each
    depends on its own parameters only) and one Polyak step of the targets."""
    out = loss(batch)
    total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    torch.nn.utils.clip_grad_norm_(list(loss.parameters()), max_grad_norm)
    optimizer.step()
    target_updater.step()
    return {k: float(v.detach()) for k, v in out.items()}


@dataclass
class _Episode:
    """One collected episode: its outcome and per-decision diagnostics."""

    ret: float = 0.0
    length: int = 0
    crash: bool = False
    near_miss: bool = False
    goal: bool = False
    sources: list[int] = field(default_factory=list)
    agree: list[bool] = field(default_factory=list)
    planner: dict[str, list[float]] = field(default_factory=dict)
    losses: list[dict[str, float]] = field(default_factory=list)
    image_fallbacks: int = 0


STEPS_KEY = "steps_to_next_obs"  # int64 [1]: decisions from a transition to its next input


def _transition(
    image: np.ndarray, x_in: torch.Tensor, acc: int, source: Source, reward: float,
    next_image: np.ndarray, next_x_in: torch.Tensor, terminated: bool, steps: int = 1,
) -> TensorDict:  # fmt: skip
    flag = torch.tensor([terminated])
    return TensorDict({
        IMAGE_KEY: torch.from_numpy(np.ascontiguousarray(image)), X_IN_KEY: x_in,
        ACTION_KEY: torch.tensor(acc), SOURCE_KEY: torch.tensor(int(source)),
        STEPS_KEY: torch.tensor([steps]),
        "next": {IMAGE_KEY: torch.from_numpy(np.ascontiguousarray(next_image)),
                 X_IN_KEY: next_x_in, "reward": torch.tensor([reward], dtype=torch.float32),
                 "done": flag.clone(), "terminated": flag.clone()},
    }, batch_size=[])  # fmt: skip


def collect_episode(
    sim: Simulator,
    scene: Scene,
    planner: DespotAgent,
    actor: ProbabilisticActor,
    settings: HyLEARSettings,
    rng: np.random.Generator,
    step0: int,
    store: Callable[[TensorDict], None],
    after_step: Callable[[int], dict[str, float] | None] | None = None,
    seed: int | None = None,
    gamma: float = DISCOUNT,
) -> _Episode:
    """Drive one training episode of ``scene``; store each transition.

    Per decision the planner plans (perception, belief, search), the learner's action is
    drawn, :func:`guided_action` picks the executed one, the simulator steps with the
    planner's steering, and the transition of ``settings.n_step`` decisions ago is
    completed with this one's input (its reward: the discounted sum of the clipped rewards
    in between) and passed to ``store``; at a terminal step every open transition is
    stored as terminated, and at the timeout those with a later input end at the last
    one. ``after_step(step)`` runs after each decision
    (the updates; it returns their losses or None).

    Args:
        sim: the simulator with the training reward.
        step0: decisions of the run before this episode (the warm-up counts them).
        seed: the planner's seed for this episode.
        gamma: the discount of the n-step rewards (unused for ``n_step`` = 1).
    """
    cfg = sim.config
    planner.reset(scene, seed)
    state = sim.reset([scene])
    obs = sim.observe(state)
    hist = ObservationHistory(cfg.perception.history_len, cfg.max_exo)
    hist.push(obs)
    net = actor_net(actor)
    ep = _Episode()
    prev_reward, prev_acc = 0.0, int(Action.MAINTAIN)
    # open transitions, oldest first: (image, x_in, acc, source, clipped reward)
    window: list[tuple[np.ndarray, torch.Tensor, int, Source, float]] = []

    def close(k: int, next_image: np.ndarray, next_x_in: torch.Tensor, term: bool) -> None:
        """Store the oldest open transition, ``k`` decisions long, and drop it."""
        ret = sum(gamma**i * w[4] for i, w in enumerate(window[:k]))
        store(_transition(*window[0][:4], ret, next_image, next_x_in, term, k))
        window.pop(0)

    blank = np.zeros(net.encoder.image_shape, np.uint8)
    while not state.done[0] and ep.length < cfg.timing.max_decisions:
        view = AgentObservation.from_history(scene.family, state, obs, hist)
        planner_acc, steer, rec = planner.plan(view)
        if settings.unobserved == "accelerate" and not np.any(view.exo_visible):
            planner_acc = int(Action.ACCELERATE)
        image = rec.get("image")
        if image is None:  # perception failed: the planner steers along the route
            image, ep.image_fallbacks = blank, ep.image_fallbacks + 1
        x_in = build_x_in(torch.tensor([prev_reward]), torch.tensor([prev_acc]),
                          torch.tensor([view.speed_mps]))[0]  # fmt: skip
        if len(window) == settings.n_step:
            close(settings.n_step, image, x_in, False)
        with torch.no_grad():
            logits = net(torch.from_numpy(np.ascontiguousarray(image))[None], x_in[None])[0]
        if settings.otherwise == "learner":
            learner_acc = int(torch.multinomial(torch.softmax(logits, -1), 1))
        else:
            learner_acc = int(torch.argmax(logits))
        acc, source = guided_action(rng, step0 + ep.length, planner_acc, learner_acc, settings)
        res = sim.step(state, np.array([acc], np.int64), np.array([steer]))
        reward = float(res.reward[0])
        clipped = float(np.clip(reward, -settings.reward_clip, settings.reward_clip))
        window.append((image, x_in, acc, source, clipped))
        if bool(res.terminated[0]):  # no bootstrap: the next input only fills the slot
            while window:
                close(len(window), image, x_in, True)
        ep.ret += reward
        ep.crash |= bool(res.events["crash"][0])
        ep.near_miss |= bool(res.events["near_miss"][0])
        ep.goal |= bool(res.events["goal"][0])
        ep.sources.append(int(source))
        ep.agree.append(int(torch.argmax(logits)) == planner_acc)
        for name, key in PLANNER_STATS.items():
            stats = rec.get("stats") or {}
            if key in stats:
                ep.planner.setdefault(name, []).append(float(stats[key]))
        ep.length += 1
        prev_reward, prev_acc = reward, acc
        state = res.state
        obs = sim.observe(state)
        hist.push(obs)
        if after_step is not None:
            losses = after_step(step0 + ep.length)
            if losses is not None:
                ep.losses.append(losses)
    while len(window) > 1:  # the timeout: the last decision has no next input
        last_image, last_x_in = window[-1][:2]
        close(len(window) - 1, last_image, last_x_in, False)
    out = roll_up(crash=ep.crash, near_miss=ep.near_miss, goal=ep.goal)
    ep.near_miss, ep.goal = out.near_miss, out.goal
    return ep


HyLEARResult = TrainResult
"""What :func:`train_hylear` returns (the run folder, checkpoint, log, counters and this
call's episodes)."""


def _make_planner(config: TrainConfig, settings: HyLEARSettings) -> DespotAgent:
    """IS-DESPOTp (hand-made bounds) with the run's K, depth, discount and trial cap."""
    base = isdespotp_config()
    search = dataclasses.replace(
        base.search, num_scenarios=config.num_scenarios, max_depth=config.max_depth,
        discount=config.gamma, time_budget_s=settings.planner_budget_s,
        max_trials=config.max_trials if config.max_trials is not None else settings.max_trials,
    )  # fmt: skip
    cfg = dataclasses.replace(base, search=search, seed=config.seed)
    return DespotAgent("isdespotp", cfg, config.sim_config(), bounds=hand_made_bounds)


def _identity(config: TrainConfig, settings: HyLEARSettings) -> dict[str, Any]:
    return {**config.identity(), "hylear": config_to_dict(settings)}


def _episode_log(episode: int, scene_id: str, ep: _Episode, wall_s: float) -> EpisodeLog:
    src = np.asarray(ep.sources)
    losses: dict[str, float] = {}
    for row in ep.losses:
        for k, v in row.items():
            losses[k] = losses.get(k, 0.0) + v / len(ep.losses)
    if ep.losses:
        losses["updates"] = float(len(ep.losses))
    planner = {k: float(np.mean(v)) for k, v in ep.planner.items()}
    planner["planner_share"] = float((src == Source.PLANNER).mean()) if src.size else 0.0
    planner["warmup_share"] = float((src == Source.WARMUP).mean()) if src.size else 0.0
    planner["learner_agrees"] = float(np.mean(ep.agree)) if ep.agree else 0.0
    planner["image_fallbacks"] = float(ep.image_fallbacks)
    return EpisodeLog(
        episode=episode, scene_id=scene_id, ret=ep.ret, length=ep.length, crash=ep.crash,
        near_miss=ep.near_miss, goal=ep.goal, wall_s=wall_s, losses=losses, planner=planner,
    )  # fmt: skip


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
    if config.method != "hylear":
        raise ValueError(f"train_hylear trains method 'hylear', got {config.method!r}")
    workers = pool_workers(config.num_collectors, config.backend, "hylear", record=False)
    settings = settings or HyLEARSettings()
    run_dir = Path(config.out_dir)
    prepare_run_dir(run_dir, resume, overwrite)
    with torch_threads(config.threads):
        return _train(config, settings, run_dir, resume, progress, workers, processes)


class HyLEAREpisodes:
    """An :class:`~hyplan.learning.episode_pool.EpisodeJob` of the rounds: the task
    ``(e, step0)`` drives episode ``e`` (scene ``order[e % len]``, planner seed
    ``seed + e``, guidance generator ``[seed, e]``) with the given actor weights, its
    warm-up count starting at ``step0``; returns ``(scene_id, episode, transitions
    stacked [n])``."""

    def __init__(self, config: TrainConfig, settings: HyLEARSettings) -> None:
        self.config, self.settings = config, settings

    def setup(self) -> None:
        self.actor = make_actor(self.settings.net)
        self.sim = Simulator(self.config.sim_config())
        self.planner = _make_planner(self.config, self.settings)
        self.order = scene_order(self.config)

    def __call__(self, weights: Mapping[str, torch.Tensor], task: tuple[int, int]
                 ) -> tuple[str, _Episode, TensorDict | None]:  # fmt: skip
        e, step0 = task
        actor_net(self.actor).load_state_dict(weights)
        scene = self.order[e % len(self.order)]
        rng = np.random.default_rng([self.config.seed, e])
        stored: list[TensorDict] = []
        # the learner's sampled actions (otherwise="learner") from a stream of the episode's
        # own, the same in a worker process as in the learner's (kept as it was)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(np.random.default_rng([self.config.seed, e, 1]).integers(2**31)))
            ep = collect_episode(self.sim, scene, self.planner, self.actor, self.settings, rng,
                                 step0, stored.append, None, seed=self.config.seed + e,
                                 gamma=self.config.gamma)  # fmt: skip
        batch = torch.stack(stored) if stored else None  # a few tensors through the pipe
        return scene.scene_id, ep, batch


def _train(
    config: TrainConfig, settings: HyLEARSettings, run_dir: Path, resume: bool,
    progress: Callable[[EpisodeLog], None] | None, workers: int = 1, processes: bool = True,
) -> HyLEARResult:  # fmt: skip
    torch.manual_seed(config.seed)
    loss = make_loss(settings, config.gamma)
    if settings.alpha_lr is None:
        optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    else:
        others = [p for p in loss.parameters() if p is not loss.log_alpha]
        groups = [{"params": others}]
        if isinstance(loss.log_alpha, nn.Parameter):  # not with fixed_alpha (a buffer)
            groups.append({"params": [loss.log_alpha], "lr": settings.alpha_lr})
        optimizer = torch.optim.Adam(groups, lr=config.lr)
    counters = {"episodes": 0, "frames": 0, "updates": 0, "wall_ms": 0}
    path = run_dir / CHECKPOINT_NAME
    if config.init_from is not None and not resume:  # a later phase: the networks only
        fresh_actor = loss.actor_network_params.detach().clone()
        load_checkpoint(config.init_from, config=settings.net, kind=RUN_KIND, model=loss)
        if settings.reinit_actor:
            loss.actor_network_params.data.update_(fresh_actor)
        if settings.fixed_alpha:
            loss.log_alpha.fill_(math.log(settings.alpha_init))
    # SoftUpdate's constructor copies the online Q networks into the targets: a new phase
    # starts its targets from the loaded networks, a resumed run restores its saved ones.
    updater = SoftUpdate(loss, tau=settings.tau)
    if resume:
        ckpt = load_checkpoint(path, config=settings.net, kind=RUN_KIND, model=loss,
                               optimizer=optimizer)  # fmt: skip
        saved = ckpt.extra.get("train_identity", {})
        if saved != _identity(config, settings):
            diffs = [(f"train.{k}", saved.get(k, "<missing>"), v)
                     for k, v in _identity(config, settings).items()
                     if saved.get(k, "<missing>") != v]  # fmt: skip
            raise CheckpointMismatchError(path, diffs)
        counters.update(ckpt.counters)
        if "torch" in ckpt.extra.get("rng", {}):
            torch.set_rng_state(ckpt.extra["rng"]["torch"])
    buffer = ReplayBuffer(storage=LazyTensorStorage(settings.buffer_size),
                          batch_size=settings.batch_size)  # fmt: skip
    order = scene_order(config)
    wall0, t_run = counters["wall_ms"], time.perf_counter()
    logs: list[EpisodeLog] = []
    min_fill = max(settings.batch_size, min(settings.warmup_steps, settings.buffer_size))

    def after_step(step: int) -> dict[str, float] | None:
        if step <= settings.warmup_steps or step % settings.update_every or len(buffer) < min_fill:
            return None
        counters["updates"] += 1
        return sac_update(loss, optimizer, updater, buffer.sample(), config.max_grad_norm)

    def save() -> None:
        counters["wall_ms"] = wall0 + int(1e3 * (time.perf_counter() - t_run))
        save_checkpoint(
            path, loss, settings.net, kind=RUN_KIND, optimizer=optimizer, counters=counters,
            extra={"train_identity": _identity(config, settings),
                   "train_config": config_to_dict(config),
                   "hylear": config_to_dict(settings), "rng": {"torch": torch.get_rng_state()}},
        )  # fmt: skip

    def finish(scene_id: str, ep: _Episode, wall_s: float) -> bool:
        """Count and log one episode; save when due; True when the run is done."""
        counters["episodes"] += 1
        counters["frames"] += ep.length
        log = _episode_log(counters["episodes"], scene_id, ep, wall_s)
        logs.append(log)
        with (run_dir / LOG_NAME).open("a") as fh:
            fh.write(json.dumps(dataclasses.asdict(log)) + "\n")
        if progress is not None:
            progress(log)
        out_of_time = (config.max_wall_s is not None
                       and time.perf_counter() - t_run >= config.max_wall_s)  # fmt: skip
        done = counters["episodes"] >= config.episodes or out_of_time
        if done or counters["episodes"] % config.checkpoint_every == 0:
            save()
        return done

    if workers == 1:
        sim = Simulator(config.sim_config())
        planner = _make_planner(config, settings)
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
    elif counters["episodes"] < config.episodes:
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
    if (run_dir / LOG_NAME).exists():
        plot_curves(run_dir / LOG_NAME, run_dir / PLOT_NAME)
    return HyLEARResult(run_dir, path, run_dir / LOG_NAME, dict(counters), logs)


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
    one of another config or other settings.
    """
    from tqdm import tqdm

    done = 0
    try:
        # an OverrideError or a value the settings' own checks refuse: both ValueErrors
        settings = apply_overrides(HyLEARSettings(), overrides or {})
        check_run_dir(Path(config.out_dir), resume, overwrite)
        if resume:
            ckpt = load_checkpoint(Path(config.out_dir) / CHECKPOINT_NAME,
                                   allow_version_mismatch=True)  # fmt: skip
            done = ckpt.counters.get("episodes", 0)
    except TRAIN_ERRORS as e:
        return report_train_error(e)
    bar = tqdm(total=config.episodes, initial=done, file=sys.stderr, desc="train hylear")

    def progress(log: EpisodeLog) -> None:
        bar.update(1)
        bar.set_postfix(ret=f"{log.ret:.2f}", crash=int(log.crash), goal=int(log.goal),
                        guided=f"{log.planner.get('planner_share', 0):.2f}")  # fmt: skip

    try:
        result = train_hylear(config, settings, resume=resume, overwrite=overwrite,
                              progress=progress)  # fmt: skip
    except (CheckpointError, ValueError) as e:
        bar.close()  # first, so that the message gets a line of its own
        return report_train_error(e)
    finally:
        bar.close()
    c = result.counters
    last = read_log(result.log)[-50:]

    def mean(key: str) -> float:
        return sum(float(r[key]) for r in last) / max(len(last), 1)

    print(f"hylear: {c['episodes']} episodes, {c['frames']} decisions, {c['updates']} "
          f"updates, {c['wall_ms'] / 1e3:.0f} s; last {len(last)} episodes: return "
          f"{mean('ret'):.3f}, crash {100 * mean('crash'):.0f}%, goal "
          f"{100 * mean('goal'):.0f}%")  # fmt: skip
    print(f"checkpoint: {result.checkpoint}\nlog: {result.log}")
    print(f"curves: {result.run_dir / PLOT_NAME}")
    return 0 if math.isfinite(mean("ret")) else 1
