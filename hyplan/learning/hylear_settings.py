"""HyLEAR's own training settings (Gupta and Klusch 2023; REFERENCE.md 7): the guidance
rule, the replay buffer, the SAC update's rates and the planner's trial cap, beside the
run's :class:`~hyplan.learning.config.TrainConfig` (``hyplan train --method hylear --set
FIELD=VALUE``). The recipe: :mod:`hyplan.learning.hylear`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from hyplan.models.hylear import HyLEARNetConfig

__all__ = ["HyLEARSettings"]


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
        n_step: decisions per stored transition (:mod:`hyplan.learning.hylear_collect`;
            1: the reference's one-step TD target). More propagates delayed rewards (the
            goal, about 50 decisions ahead) n times faster per update, at the price of the
            guided behaviour's bias.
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
