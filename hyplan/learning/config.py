"""The one config of a training run (paper Alg. 3; REFERENCE.md sections 4 and 7).

:class:`TrainConfig` is flat except for the network sizes (``net``, a
:class:`~hyplan.models.navppo.NavPPOConfig`). It is also the command line: ``hyplan
train`` derives one option per field from the annotations and the ``Attributes`` section
below (:mod:`hyplan.learning.cli`), so a field documented here is a flag there.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from envs.config import DEFAULT_CONFIG, DISCOUNT, RewardConfig, SimConfig
from hyplan.checkpoint import config_to_dict
from hyplan.models.navppo import NavPPOConfig

__all__ = ["BACKENDS", "METHODS", "RESUMABLE_FIELDS", "Backend", "Method", "TrainConfig"]

Method = Literal["hyplan", "navppo", "nava2c", "autobots", "hyleap", "leader", "hylear"]
Backend = Literal["direct", "process", "ray"]
RewardName = Literal["hybrid", "reference", "legacy"]
METHODS: tuple[str, ...] = typing.get_args(Method)
BACKENDS: tuple[str, ...] = typing.get_args(Backend)
RESUMABLE_FIELDS: tuple[str, ...] = (
    "episodes", "out_dir", "checkpoint_every", "max_wall_s", "record", "threads",
    "planner_envs",
)  # fmt: skip
"""Fields that may change between a run and its resumption (not part of its identity)."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        method: ``hyplan`` (IS-DESPOT* drives, planner-ratio PPO), ``navppo`` (ClipPPO),
            ``nava2c`` (A2C) or ``autobots`` (the exo-path predictor,
            :mod:`hyplan.learning.autobots`: records the split's scenes and fits AutoBots;
            it reads ``seed``, ``split``, ``families``, ``out_dir``, ``threads`` and, when
            given, ``lr`` and ``max_wall_s``; its checkpoint is ``out_dir/autobots.pt``), or
            one of the hybrid baselines ``hyleap``, ``leader``, ``hylear`` (each trained by
            its own module :mod:`hyplan.learning.<method>`, which documents the fields it
            reads).
        episodes: episodes to train in total, the stopping rule of every method (a resumed
            run continues to this count). The learners count the episodes that end
            (``("next", "done")``) in each ``[num_envs, rollout_len]`` batch and stop after
            the batch in which the count reaches this number, so they may end a few over.
        lr: Adam learning rate.
        gamma: discount of GAE and of the planner (paper: 0.98).
        gae_lambda: GAE lambda of HyPlan and NavPPO (NavA2C uses Monte-Carlo returns).
        ppo_epochs: epochs over each update's data (HyPlan and NavPPO; NavA2C: 1).
        update_every: HyPlan: episodes per update (1 = after every episode, as in Alg. 3);
            the learners update after every batch.
        num_envs: NavPPO / NavA2C: ``B`` scenes stepped together by each collector's env
            (one policy call per step for all of them); HyPlan drives one scene.
        rollout_len: NavPPO / NavA2C: ``T`` steps per scene slot in each batch, so a batch
            is ``[num_envs, rollout_len]`` (``num_envs * rollout_len`` decisions) and may
            hold the end of one episode and the start of the next in a slot.
        minibatches: NavPPO: minibatches per epoch, each a random set of whole slots
            (``[num_envs / minibatches, rollout_len]``; the LSTM needs contiguous time);
            at most ``num_envs``. NavA2C takes one gradient step over the whole batch.
        entropy_coef: entropy bonus of the baselines (reference: 0.01); HyPlan has none.
        entropy_coef_final: the entropy bonus at the end of the run, reached linearly over
            the episodes (coefficient after ``e`` of ``episodes`` episodes: ``entropy_coef +
            (entropy_coef_final - entropy_coef) * e / episodes``; a resumed run with another
            ``episodes`` follows the new schedule from its count on); None keeps it constant.
        normalize_advantage: NavPPO / NavA2C: standardise the advantages over each whole
            batch before its epochs (as most PPO implementations do); off reproduces the
            reference's raw advantages.
        max_grad_norm: gradient norm clip per update step.
        init_from: start from this checkpoint's network weights (a run's or a shipped
            one; the network config must match) instead of a fresh initialisation: a
            second training phase with other settings. The optimizer, the counters and
            the scene order start afresh (use another ``seed`` for other scenes).
        mc_dropout_in_training: switch the network's MC-dropout layers on for the gradient
            steps (standard MC dropout; the advantages are computed with them off). Off
            by default, as the paper trains (the layers are on only at calibration and
            deployment).
        reward: the reward the networks learn from (evaluation always uses the env's
            default): ``"hybrid"`` (the default env reward, the reference's hybrid reward
            for its hybrid planners' networks: a near miss at speed costs a crash, only
            ACCELERATE is charged, standing still costs 7e-4 per decision), ``"reference"``
            (the reference's per-step reward, REFERENCE.md 2, as the planner model's
            :meth:`envs.config.RewardConfig.reference`: no near-miss term, -0.01 for
            ACCELERATE and DECELERATE alike, speed term 0.5 (v - v_max) / v_max / 100) or
            ``"legacy"`` (:meth:`envs.config.RewardConfig.legacy`).
        num_collectors: collector workers (> 1: one process each, or Ray actors).
        backend: ``direct`` (in-process), ``process`` or ``ray``.
        threads: torch threads of each collecting process (the worker processes, or this
            process with backend ``direct``); the learner process of the worker backends
            keeps TorchRL's choice.
        seed: seeds torch, the scene order and the planner.
        split: scene split to train on.
        families: scenario families (None = all).
        num_scenarios: K of IS-DESPOT* during HyPlan training.
        time_budget_s: planning budget per decision during HyPlan training, s.
        max_trials: trial cap of the search (None = budget only).
        max_depth: D of the search.
        planner_envs: HyPlan: scenes each collector drives at once; with more than one,
            their searches run in lockstep threads whose critic calls share one forward
            pass per round (:mod:`hyplan.agents.lockstep`). The searches' budgets then
            count each other's time (a search's wall time spans its round, about B times
            its own work), so more than one needs ``max_trials`` and a ``time_budget_s``
            that does not bind. Episodes end
            out of scene order: a resumed run starts at the scene after the episodes
            done, so the scenes in flight at the checkpoint may be driven again or
            skipped.
        checkpoint_every: write the checkpoint every this many episodes (and at the end).
        max_wall_s: stop (with a checkpoint) after this much wall time in this call, s.
        out_dir: the run folder (checkpoint, log, curves, episodes).
        record: write every training episode to MCAP under ``out_dir/episodes`` (every
            backend; HyPlan with one collector only).
        net: NavPPO sizes.
    """

    method: Method = "navppo"
    episodes: int = 200
    lr: float = 3e-4
    gamma: float = DISCOUNT
    gae_lambda: float = 0.9
    ppo_epochs: int = 4
    update_every: int = 1
    num_envs: int = 16
    rollout_len: int = 32
    minibatches: int = 4
    entropy_coef: float = 0.01
    entropy_coef_final: float | None = None
    normalize_advantage: bool = False
    max_grad_norm: float = 1.0
    reward: RewardName = "hybrid"
    init_from: str | None = None
    mc_dropout_in_training: bool = False
    num_collectors: int = 1
    backend: Backend = "direct"
    threads: int = 1
    seed: int = 0
    split: str = "train"
    families: tuple[str, ...] | None = None
    num_scenarios: int = 100
    time_budget_s: float = 0.075
    max_trials: int | None = None
    max_depth: int = 20
    planner_envs: int = 1
    checkpoint_every: int = 10
    max_wall_s: float | None = None
    out_dir: str = "runs/train"
    record: bool = True
    net: NavPPOConfig = field(default_factory=NavPPOConfig)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        _at_least(1, episodes=self.episodes, ppo_epochs=self.ppo_epochs,
                  update_every=self.update_every, num_collectors=self.num_collectors,
                  threads=self.threads, checkpoint_every=self.checkpoint_every,
                  num_envs=self.num_envs, rollout_len=self.rollout_len,
                  minibatches=self.minibatches, planner_envs=self.planner_envs,
                  num_scenarios=self.num_scenarios, max_depth=self.max_depth,
                  max_trials=self.max_trials)  # fmt: skip
        _at_least(0, seed=self.seed, entropy_coef=self.entropy_coef,
                  entropy_coef_final=self.entropy_coef_final)  # fmt: skip
        for name in ("lr", "max_grad_norm", "time_budget_s", "max_wall_s"):
            value = getattr(self, name)
            if value is not None and not value > 0.0:  # NaN fails too
                raise ValueError(f"{name} must be > 0, got {value}")
        if self.backend == "direct" and self.num_collectors > 1:
            raise ValueError("backend='direct' runs one collector; use 'process' or 'ray'")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        if self.method == "hyplan" and self.planner_envs > 1 and self.max_trials is None:
            raise ValueError(
                f"planner_envs={self.planner_envs} plans the scenes' searches in lockstep, so "
                "their wall-clock budgets count each other's time: set max_trials (a trial "
                "cap, with a time budget that does not bind)"
            )

    def sim_config(self) -> SimConfig:
        """The training env's simulator configuration (``reward`` applied)."""
        if self.reward == "hybrid":
            return DEFAULT_CONFIG
        return dataclasses.replace(DEFAULT_CONFIG, reward=RewardConfig.named(self.reward))

    @property
    def batched(self) -> bool:
        """True for the learners, which collect ``[num_envs, rollout_len]`` batches;
        HyPlan collects and updates per episode."""
        return self.method != "hyplan"

    @property
    def frames_per_batch(self) -> int:
        """Decisions per collected batch of the learners: ``num_envs * rollout_len``."""
        return self.num_envs * self.rollout_len

    @property
    def update_minibatches(self) -> int:
        """Minibatches per epoch: one for A2C, else ``minibatches`` capped at ``num_envs``."""
        return 1 if self.method == "nava2c" else min(self.minibatches, self.num_envs)

    def entropy_coef_at(self, episodes_done: int) -> float:
        """The entropy bonus of an update after ``episodes_done`` episodes (linear anneal)."""
        if self.entropy_coef_final is None or self.episodes == 0:
            return self.entropy_coef
        frac = min(1.0, episodes_done / self.episodes)
        return self.entropy_coef + (self.entropy_coef_final - self.entropy_coef) * frac

    @property
    def epochs(self) -> int:
        """Epochs per update: one for A2C, ``ppo_epochs`` otherwise."""
        return 1 if self.method == "nava2c" else self.ppo_epochs

    def identity(self) -> dict[str, Any]:
        """The fields a resumed run must share with the stopped one."""
        d = config_to_dict(self)
        for k in RESUMABLE_FIELDS:
            d.pop(k)
        return d


def _at_least(low: float, **values: float | None) -> None:
    """Raise ``ValueError`` naming the first of ``values`` below ``low`` (None passes)."""
    for name, value in values.items():
        if value is not None and not value >= low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
