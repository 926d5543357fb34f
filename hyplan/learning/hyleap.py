"""HyLEAP's training: the network learns from the planner's root nodes (REFERENCE.md 7).

Per episode (Pusse and Klusch 2019, as the reference coded it):

1. HyLEAP's planner (:class:`hyplan.agents.hyleap.HyLEAPAgent`: IS-DESPOT, ``L = L_tr``,
   ``U = max(V_theta, L_tr)`` from the *current* network, the argmax of the root Q lower
   bounds) drives one training scene through the one episode loop
   (:func:`hyplan.agents.run_episode`);
2. the episode's root inputs (intention image, ``x_in``) are replayed through the network
   from a zero LSTM state (the states the planner's roots were evaluated with), and one
   RMSprop step minimises :func:`hyleap_loss`: the actor's cross-entropy to the planner's
   ``softmax(Q_lower(root) / 0.1)`` plus the critic's squared error to the discounted
   Monte-Carlo return (coefficient 1 each).

Run folder, checkpoint, log and resumption follow :mod:`hyplan.learning.loop` (through
:mod:`hyplan.learning.baseline_run`):
``checkpoint.pt`` (weights, RMSprop state, counters; kind ``navppo/hyleap``) every
``checkpoint_every`` episodes, at the end and when ``max_wall_s`` is spent; ``log.jsonl``
(one :class:`hyplan.learning.loop.EpisodeLog` per episode, the losses and the planner's
Table II means); ``curves.png``; ``episodes/`` (MCAP) when ``record``. Episode ``e`` drives
``scene_order(config)[e % len]`` with search seed :func:`episode_seed`, so a resumed run
continues with the next scene, never repeats one, and (with the trial cap binding) is
the same run as an uninterrupted one.

TrainConfig fields read: ``episodes``, ``lr`` (RMSprop; the reference's is 1e-4, pass
``--lr 1e-4``: the default 3e-4 is NavPPO's Adam), ``gamma`` (the return's and the search's
discount), ``max_grad_norm``, ``reward`` (the reward learned from and the ``r_{t-1}``
input), ``init_from`` (warm start from another NavPPO checkpoint's weights), ``threads``,
``seed``, ``split``, ``families``, ``num_scenarios`` (K), ``max_trials`` (the trial cap,
default :data:`TRAIN_TRIALS`), ``max_depth``, ``checkpoint_every``, ``max_wall_s``,
``out_dir``, ``record``, ``net``, ``num_collectors`` and ``backend`` (``process``: that many
episodes per round in worker processes, :mod:`hyplan.learning.episode_pool`; one update per
episode, in episode order, after each round). Not read: ``time_budget_s`` (the training
searches are trial-capped; :data:`TRAIN_SAFETY_BUDGET_S` only guards against a runaway
search), and the PPO / learner fields (``gae_lambda``, ``ppo_epochs``, ``update_every``,
``num_envs``, ``rollout_len``, ``minibatches``, the entropy terms, ``normalize_advantage``,
``mc_dropout_in_training``).

Simplified, and why: the episodes run in rounds of ``num_collectors`` (one process each)
with the weights of the round's start (the reference ran its C++ planner beside the
learner over sockets, REFERENCE.md 8); the search is trial-capped
instead of 100 ms so that the machine's load does not change what is learned (the stopping
rule of 5 root trials stays on); the node images are the project's (NodeCritic's), and
``r_{t-1}`` is the part of the reward the ego observes (speed term and action cost), as for
HyPlan's agent.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from envs.scenarios import Scene
from envs.sim import Simulator
from hyplan.agents import EpisodeOutcome, run_episode, warm_up
from hyplan.agents.base import Decision, StepRecord
from hyplan.agents.hyleap import NAME, ROOT_X_IN_KEY, HyLEAPAgent, hyleap_config
from hyplan.checkpoint import config_to_dict
from hyplan.learning.baseline_run import (
    finish_run,
    open_run,
    print_lines,
    print_summary,
    run_baseline_cli,
)
from hyplan.learning.config import TrainConfig
from hyplan.learning.episode_pool import EpisodePool, checkpoint_due
from hyplan.learning.factories import scene_order, torch_threads
from hyplan.learning.loop import (
    EPISODES_DIR,
    EpisodeLog,
    TrainingRun,
    TrainResult,
    init_weights,
    load_run,
)
from hyplan.models.navppo import NavPPO, make_navppo
from hyplan.recording import EpisodeWriter, RunWriter
from hyplan.version import code_version

__all__ = [
    "TEMPERATURE",
    "TRAIN_SAFETY_BUDGET_S",
    "TRAIN_TRIALS",
    "EpisodeData",
    "collect_episode",
    "discounted_returns",
    "episode_seed",
    "hyleap_loss",
    "planner_targets",
    "run_from_cli",
    "train_hyleap",
    "unroll",
    "update_episode",
]

TEMPERATURE = 0.1
"""Temperature of the actor's target ``softmax(Q_lower(root) / T)`` (the reference's)."""

TRAIN_TRIALS = 10
"""Trial cap of the training searches when ``TrainConfig.max_trials`` is None."""

TRAIN_SAFETY_BUDGET_S = 10.0
"""Wall-clock budget of a training search [s]: far above a capped search's time, so the
trial cap (or HyLEAP's root-trial rule, or the closed root gap) is what stops it."""


# --------------------------------------------------------------------------- the loss


def planner_targets(q_lower: torch.Tensor, temperature: float = TEMPERATURE) -> torch.Tensor:
    """``softmax(q_lower / temperature)`` over the last axis: the actor's targets ``[T, A]``."""
    if temperature <= 0.0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    return torch.softmax(q_lower / temperature, dim=-1)


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = sum_k gamma^k r_{t+k}`` to the episode's end, ``[T]`` float64.

    Raises:
        ValueError: ``rewards`` is not 1-D or not finite, or gamma outside (0, 1].
    """
    r = np.asarray(rewards, np.float64)
    if r.ndim != 1 or not np.isfinite(r).all():
        raise ValueError("rewards must be a finite 1-D array")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    out = np.empty_like(r)
    acc = 0.0
    for t in range(r.size - 1, -1, -1):
        acc = r[t] + gamma * acc
        out[t] = acc
    return out


def hyleap_loss(
    logits: torch.Tensor,
    values: torch.Tensor,
    q_lower: torch.Tensor,
    returns: torch.Tensor,
    temperature: float = TEMPERATURE,
) -> dict[str, torch.Tensor]:
    """HyLEAP's loss on one episode's roots.

    Args:
        logits: ``[T, A]`` the actor's logits at the roots.
        values: ``[T]`` the critic's values at the roots.
        q_lower: ``[T, A]`` the planner's root Q lower bounds; a row with a non-finite
            entry (a decision without a search) is left out of the actor's term.
        returns: ``[T]`` the discounted Monte-Carlo returns (:func:`discounted_returns`).
        temperature: of the targets (:func:`planner_targets`).

    Returns:
        ``{"loss_actor": mean_t CE(softmax(q_lower_t / T), softmax(logits_t)),
        "loss_critic": mean_t (values_t - returns_t)^2, "loss": their sum}`` (the actor's
        term is 0 when no row has a search).

    Raises:
        ValueError: shapes that do not match.
    """
    t = logits.shape[0]
    if logits.ndim != 2 or q_lower.shape != logits.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and q_lower {tuple(q_lower.shape)} "
                         "must both be [T, A]")  # fmt: skip
    if values.shape != (t,) or returns.shape != (t,):
        raise ValueError(f"values {tuple(values.shape)} and returns {tuple(returns.shape)} "
                         f"must be [{t}]")  # fmt: skip
    ok = torch.isfinite(q_lower).all(-1)
    if bool(ok.any()):
        target = planner_targets(q_lower[ok].to(logits.dtype), temperature)
        ce = -(target * F.log_softmax(logits[ok], dim=-1)).sum(-1).mean()
    else:
        ce = logits.sum() * 0.0
    mse = ((values - returns.to(values.dtype)) ** 2).mean()
    return {"loss_actor": ce, "loss_critic": mse, "loss": ce + mse}


def unroll(
    net: NavPPO, images: torch.Tensor, x_in: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The network over one episode's roots from a zero LSTM state, with gradients.

    Args:
        images: ``[T, 84, 84, 3]`` uint8 root intention images.
        x_in: ``[T, 5]`` root inputs ``(r_{t-1}, one-hot acc_{t-1}, v_t)``.

    Returns:
        ``(logits [T, A], values [T])``; MC dropout as the network's flag has it (off).
    """
    emb = net.encoder.module(images, x_in)  # [T, E]
    h0, c0 = net.initial_state(1)
    out, _ = net.lstm.lstm(emb.unsqueeze(0), (h0.unsqueeze(0), c0.unsqueeze(0)))
    feats = out[0]  # [T, H]
    logits = net.actor_head.module(feats)
    values = net.critic_head.module(feats).squeeze(-1)
    return logits, values


# --------------------------------------------------------------------------- episodes


@dataclass
class EpisodeData:
    """One training episode's roots, as the update needs them.

    Attributes:
        images: ``[T, 84, 84, 3]`` uint8 root images (zeros where perception failed, as
            the agent's own root evaluation then reads).
        x_in: ``[T, 5]`` float32 root inputs.
        q_lower: ``[T, A]`` root Q lower bounds (NaN rows: no search).
        returns: ``[T]`` discounted Monte-Carlo returns of the env's rewards
            (``TrainConfig.reward``) from each root on.
        values: ``[T]`` the network's root values during the episode (NaN: none).
        outcome: the episode loop's outcome.

    ``T`` counts the decisions whose root the network evaluated: a decision that raised
    (the loop's safe action; the agent's LSTM state did not advance) has no row, but its
    reward is in the returns of the rows before it.
    """

    images: np.ndarray
    x_in: np.ndarray
    q_lower: np.ndarray
    returns: np.ndarray
    values: np.ndarray
    outcome: EpisodeOutcome


def episode_seed(config: TrainConfig, episode: int) -> int:
    """The search seed of the run's episode ``episode`` (0-based): a function of both."""
    return int(np.random.default_rng([config.seed, episode]).integers(2**31))


def collect_episode(
    agent: HyLEAPAgent,
    sim: Simulator,
    scene: Scene,
    seed: int,
    gamma: float,
    writer: EpisodeWriter | None = None,
    max_steps: int | None = None,
) -> EpisodeData:
    """Drive ``scene`` with ``agent`` (the episode loop) and keep every root's inputs."""
    images: list[np.ndarray] = []
    x_in: list[np.ndarray] = []
    q_lower: list[np.ndarray] = []
    rewards: list[float] = []
    values: list[float] = []
    rooted: list[bool] = []
    blank = np.zeros((84, 84, 3), np.uint8)
    nan_q = np.full(3, np.nan)

    def on_step(rec: StepRecord, dec: Decision) -> None:
        rewards.append(float(sum(rec.reward.values())))
        info = dec.info or {}
        xi = info.get(ROOT_X_IN_KEY)
        rooted.append(xi is not None)
        if xi is None:  # act raised: no root was evaluated
            return
        images.append(blank if dec.image is None else np.asarray(dec.image, np.uint8))
        x_in.append(np.asarray(xi, np.float32))
        q = info.get("q_lower")
        q_lower.append(nan_q if q is None else np.asarray(q, np.float64))
        values.append(np.nan if dec.value is None else float(dec.value))

    out = run_episode(sim, scene, agent, writer, on_step=on_step, max_steps=max_steps,
                      seed=seed)  # fmt: skip
    if not images:
        raise RuntimeError(f"{scene.scene_id}: no decision of the episode evaluated its root")
    returns = discounted_returns(np.asarray(rewards), gamma)[np.asarray(rooted)]
    return EpisodeData(np.stack(images), np.stack(x_in), np.stack(q_lower), returns,
                       np.asarray(values), out)  # fmt: skip


def update_episode(
    net: NavPPO, optimizer: torch.optim.Optimizer, data: EpisodeData, max_grad_norm: float
) -> dict[str, float]:
    """One gradient step of :func:`hyleap_loss` on the episode's roots; the losses."""
    logits, values = unroll(net, torch.from_numpy(data.images), torch.from_numpy(data.x_in))
    returns = torch.from_numpy(data.returns).float()
    parts = hyleap_loss(logits, values, torch.from_numpy(data.q_lower).float(), returns)
    optimizer.zero_grad(set_to_none=True)
    parts["loss"].backward()
    torch.nn.utils.clip_grad_norm_(list(net.parameters()), max_grad_norm)
    optimizer.step()
    return {k: float(v.detach()) for k, v in parts.items() if k != "loss"}


# --------------------------------------------------------------------------- the run


class HyLEAPEpisodes:
    """An :class:`~hyplan.learning.episode_pool.EpisodeJob`: HyLEAP's planner drives
    episode ``e`` (scene ``order[e % len]``, search seed :func:`episode_seed`) with the
    given weights; returns ``(scene_id, EpisodeData)``.

    Args:
        config: the run.
        max_steps: decisions per episode at most (tests).
        recorder: write each episode to this run's MCAP folder (one worker only).
    """

    def __init__(self, config: TrainConfig, max_steps: int | None = None,
                 recorder: RunWriter | None = None) -> None:  # fmt: skip
        self.config, self.max_steps, self.recorder = config, max_steps, recorder

    def setup(self) -> None:
        config = self.config
        self.net = make_navppo(config.net).net.eval()
        self.net.set_mc_dropout(False)
        self.net.train_reward = config.reward  # the r_{t-1} input's terms
        self.sim = Simulator(config.sim_config())
        cfg = hyleap_config(
            num_scenarios=config.num_scenarios, time_budget_s=TRAIN_SAFETY_BUDGET_S,
            max_trials=config.max_trials or TRAIN_TRIALS, max_depth=config.max_depth,
            discount=config.gamma, seed=config.seed, frozen_critic=False,
        )  # fmt: skip
        self.agent = HyLEAPAgent(self.net, cfg, self.sim.config)
        self.order = scene_order(config)
        # numba compiles here, not inside the first episode's searches
        warm_up(self.agent, self.order[0], self.sim)

    def __call__(self, weights: Mapping[str, torch.Tensor], e: int
                 ) -> tuple[str, EpisodeData]:  # fmt: skip
        self.net.load_state_dict(weights)
        scene, seed = self.order[e % len(self.order)], episode_seed(self.config, e)
        writer = None
        if self.recorder is not None:
            writer = self.recorder.episode({"method": NAME, "scene_id": scene.scene_id,
                                            "scenario": scene.family, "split": scene.split,
                                            "seed": seed}, overwrite=True)  # fmt: skip
        with torch.no_grad():
            data = collect_episode(self.agent, self.sim, scene, seed, self.config.gamma,
                                   writer, self.max_steps)  # fmt: skip
        return scene.scene_id, data


def train_hyleap(
    config: TrainConfig,
    progress: Callable[[EpisodeLog], None] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    max_steps: int | None = None,
    processes: bool = True,
) -> TrainResult:
    """Train HyLEAP's network for ``config.episodes`` episodes (module docstring).

    Args:
        config: the run (``method="hyleap"``).
        progress: called with each episode's log line.
        resume: continue the run in ``config.out_dir`` from its checkpoint.
        overwrite: start afresh in a folder that holds a run.
        max_steps: decisions per episode at most (tests; default: the 25 s timeout).
        processes: with ``num_collectors > 1`` (``backend="process"``), drive each round's
            episodes in worker processes; False drives the same rounds in this process
            (the same run; tests).

    Raises:
        ValueError: another method, Ray, ``direct`` with several collectors, recording
            with several, both ``resume`` and ``overwrite``.
        RunExistsError: the folder holds a run and neither ``resume`` nor ``overwrite``.
        FileNotFoundError: ``resume`` without a checkpoint.
        CheckpointMismatchError: resuming another config's run, or ``init_from`` a
            checkpoint of another network config or kind.
    """
    if config.max_trials is not None and config.max_trials < 1:
        raise ValueError(f"max_trials must be >= 1, got {config.max_trials}")
    run_dir, workers = open_run(config, NAME, resume, overwrite, record=config.record)
    with torch_threads(config.threads):
        return _train(config, run_dir, progress, resume, max_steps, workers, processes)


def _train(
    config: TrainConfig,
    run_dir: Path,
    progress: Callable[[EpisodeLog], None] | None,
    resume: bool,
    max_steps: int | None,
    workers: int,
    processes: bool,
) -> TrainResult:
    torch.manual_seed(config.seed)
    modules = make_navppo(config.net)
    net = modules.net
    optimizer = torch.optim.RMSprop(net.parameters(), lr=config.lr)
    counters = {"episodes": 0, "frames": 0, "updates": 0, "wall_ms": 0}
    if resume:
        counters, _, _ = load_run(run_dir, config, modules, optimizer)
    elif config.init_from is not None:
        init_weights(config, modules)
    net.set_mc_dropout(False)
    net.train_reward = config.reward  # the r_{t-1} input's terms (trained_reward_config)
    run = TrainingRun(config, run_dir, modules, optimizer, None, list(net.parameters()), None, None,
               counters, progress)  # fmt: skip
    recorder = None
    if config.record:
        recorder = RunWriter(
            run_dir / EPISODES_DIR,
            {"code_version": code_version(), "methods": [NAME], "split": config.split,
             "train_config": config_to_dict(config), "training": True},
            exist_ok=True,
        )  # fmt: skip
    job = HyLEAPEpisodes(config, max_steps, recorder)
    done = counters["episodes"] >= config.episodes
    with EpisodePool(job, workers, processes and not done, config.threads) as pool:
        while not done:
            e0 = counters["episodes"]
            _, results, share = pool.next_round(net.state_dict(), e0, config.episodes)
            for scene_id, data in results:
                net.train()
                losses = update_episode(net, optimizer, data, config.max_grad_norm)
                net.eval()
                counters["updates"] += 1
                counters["episodes"] += 1
                counters["frames"] += int(data.outcome.steps)
                out = data.outcome
                finite = data.values[np.isfinite(data.values)]
                run.log(EpisodeLog(
                    episode=counters["episodes"], scene_id=scene_id, ret=float(out.ret),
                    length=int(out.steps), crash=bool(out.crash), near_miss=bool(out.near_miss),
                    goal=bool(out.goal), wall_s=share, losses=losses,
                    planner={**out.effort, "fallbacks": float(out.fallbacks)},
                    value_mean=float(finite.mean()) if finite.size else None,
                ))  # fmt: skip
            done = counters["episodes"] >= config.episodes or run.out_of_time()
            if done or checkpoint_due(e0, counters["episodes"], config.checkpoint_every):
                run.save()
    return finish_run(run_dir, counters, run.logs)


def run_from_cli(
    config: TrainConfig,
    resume: bool = False,
    overwrite: bool = False,
    overrides: Mapping[str, str] | None = None,
) -> int:
    """``hyplan train --method hyleap``: train, print a summary; 2 on a refused run folder,
    an unusable checkpoint or a bad config, 1 on a non-finite return, else 0
    (:func:`~hyplan.learning.baseline_run.run_baseline_cli`). HyLEAP has no settings
    beyond :class:`TrainConfig` (``overrides`` must be empty: the command refuses ``--set``
    for it first)."""

    def line(log: EpisodeLog) -> str:
        return (f"episode {log.episode} {log.scene_id}: return {log.ret:.3f}, {log.length} "
                f"steps, crash {int(log.crash)}, goal {int(log.goal)}, "
                f"{log.wall_s:.1f} s, losses {log.losses}")  # fmt: skip

    return run_baseline_cli(
        config, resume, overwrite, overrides, None,
        lambda _, show: train_hyleap(config, progress=show, resume=resume, overwrite=overwrite),
        print_lines(line), lambda result: print_summary(NAME, result),
    )  # fmt: skip
