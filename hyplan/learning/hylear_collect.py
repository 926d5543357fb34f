"""HyLEAR's collection: the guided behaviour and its transitions (Gupta and Klusch 2023;
REFERENCE.md 7).

The executed action comes from a guidance rule (:func:`guided_action`): uniformly random
for the first ``warmup_steps`` decisions of the run, afterwards IS-DESPOTp's action
(:mod:`hyplan.agents.isdespotp`, hand-made bounds; :func:`make_planner`) with probability
``guide_prob`` = 0.8, else each other action with an equal share (the reference's sampling
distribution: 0.8 on the planner's action, 0.1 on each other), or, with
``otherwise="learner"``, the learner's own sampled action. Steering always comes from the
planner's perception pipeline (hybrid A* + pure pursuit), as at test. Every transition
records which rule chose its action (:class:`Source`).

``HyLEARSettings.n_step`` > 1 (default 1, the reference's TD(0)) stores n-step
transitions, the way TorchRL's ``MultiStep`` transform does: the clipped rewards of up to
n decisions summed with discount, the input n decisions later as the next input, and
``steps_to_next_obs`` = the steps taken, so that ``DiscreteSACLoss``'s TD(0) estimator
discounts the bootstrap by ``gamma ** steps`` (the episode's end shortens the window). The
n-step return is that of the guided behaviour, uncorrected (as in n-step SAC-discrete
variants); TD(lambda) needs ordered trajectories, which a buffer of single transitions
does not give.

The reward for the Q targets is clipped to [-1, 1] as the reference does, while
``x_in``'s ``r_{t-1}`` is the unclipped training reward (as LearnerAgent rebuilds it at
test). A transition cut by the 25 s timeout has no next input and is not stored.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.modules import ProbabilisticActor

from envs.actions import NUM_ACTIONS, Action
from envs.config import DISCOUNT
from envs.scenarios import Scene
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, ObservationHistory
from hyplan.agents.despot import DespotAgent, hand_made_bounds
from hyplan.agents.isdespotp import isdespotp_config
from hyplan.keys import PLANNER_STATS
from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import scene_order
from hyplan.learning.hylear_settings import HyLEARSettings
from hyplan.learning.loop import EpisodeLog
from hyplan.models.hylear import actor_net, make_actor
from hyplan.models.navppo import ACTION_KEY, IMAGE_KEY, X_IN_KEY, build_x_in
from hyplan.recording.outcome import roll_up

__all__ = [
    "SOURCE_KEY",
    "STEPS_KEY",
    "CollectedEpisode",
    "HyLEAREpisodes",
    "Source",
    "collect_episode",
    "episode_log",
    "guided_action",
    "make_planner",
]

SOURCE_KEY = "source"  # int64 []: the Source of a transition's action


class Source(IntEnum):
    """Which rule chose an executed action in training."""

    WARMUP = 0  # uniformly random, before warmup_steps decisions of the run
    PLANNER = 1  # IS-DESPOTp's action
    OTHER = 2  # one of the actions the planner did not choose, uniformly
    LEARNER = 3  # the learner's sampled action (otherwise="learner")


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


@dataclass
class CollectedEpisode:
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
) -> CollectedEpisode:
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
    ep = CollectedEpisode()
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


def make_planner(config: TrainConfig, settings: HyLEARSettings) -> DespotAgent:
    """IS-DESPOTp (hand-made bounds) with the run's K, depth, discount and trial cap."""
    base = isdespotp_config()
    search = dataclasses.replace(
        base.search, num_scenarios=config.num_scenarios, max_depth=config.max_depth,
        discount=config.gamma, time_budget_s=settings.planner_budget_s,
        max_trials=config.max_trials if config.max_trials is not None else settings.max_trials,
    )  # fmt: skip
    cfg = dataclasses.replace(base, search=search, seed=config.seed)
    return DespotAgent("isdespotp", cfg, config.sim_config(), bounds=hand_made_bounds)


def episode_log(episode: int, scene_id: str, ep: CollectedEpisode, wall_s: float) -> EpisodeLog:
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
        self.planner = make_planner(self.config, self.settings)
        self.order = scene_order(self.config)

    def __call__(self, weights: Mapping[str, torch.Tensor], task: tuple[int, int]
                 ) -> tuple[str, CollectedEpisode, TensorDict | None]:  # fmt: skip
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
