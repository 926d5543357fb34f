"""Parameters of one IS-DESPOT* search and the reasons it stops (paper Sec. III-B, III-C)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple

import numpy as np

from envs.config import DISCOUNT

__all__ = ["DespotConfig", "PiRule", "SearchConstants", "StopReason"]


class PiRule(StrEnum):
    """How the planner policy pi is formed from the root's Q lower bounds
    (:func:`planners.search.rules.planner_policy`)."""

    # Temperature per action: the scenario-sampling standard error of its Q deficit to the
    # best action, times DespotConfig.pi_error_scale, at least pi_min_temperature.
    SAMPLING_ERROR = "sampling_error"
    # One fixed temperature, DespotConfig.pi_temperature (the rule before issue 9).
    FIXED = "fixed"


@dataclass(frozen=True)
class DespotConfig:
    """Parameters of one IS-DESPOT* search (defaults: the HyPlan reference, REFERENCE.md §3).

    Attributes:
        num_scenarios: K, scenarios sampled from the root belief.
        max_depth: D, depth cap of the tree: nodes at depth D are never expanded, and (as
            DESPOT's ``InitBounds`` does) their upper bound is set to their lower bound
            when they are created, so that their value is their lower bound and trials go
            on in other branches.
        xi: WEU rate in (0, 1]: a trial stops where the node's gap is below xi times its
            share of the root gap.
        regularization: lambda >= 0, R-DESPOT's penalty per policy-tree node, in global
            (root-weighted, discounted) value units; 0 switches regularisation off.
        discount: gamma in (0, 1], per decision step (0.25 s); default
            :data:`envs.config.DISCOUNT`, the project's one value.
        time_budget_s: wall-clock budget of one search [s] (``time.perf_counter``, or the
            ``clock`` passed to :func:`~planners.search.loop.search`).
        max_trials: trial cap (``None`` = unlimited; set it with a large budget for
            deterministic runs).
        target_gap: stop once the root's U - L is at most this (value units).
        stop_when_settled: stop once the root's choice is settled: the best action's Q
            lower bound is at least every other action's Q upper bound, so no further
            trial can change the action (the search's L and U stay bounds of the values).
            The paper's description of vertical pruning (Sec. III-C: a confident,
            maximal value at a root child "terminates the whole planning trial, selects
            this action ... the final selection ... would not have changed"); off by
            default (DESPOT stops on the root gap or the budget).
        prune_gap: epsilon of vertical pruning: a trial ends at a node with U - L <= epsilon.
        pi_rule: how pi is formed from the root Q lower bounds (:class:`PiRule`):
            ``SAMPLING_ERROR`` (default) divides each action's deficit to the best action
            by ``max(pi_min_temperature, pi_error_scale * SE)``, SE the scenario-sampling
            standard error of that deficit; ``FIXED`` divides by ``pi_temperature``.
        pi_temperature: the temperature of the ``FIXED`` rule (value units).
        pi_error_scale: c of the ``SAMPLING_ERROR`` rule: an action one standard error
            below the best has odds exp(-1 / c) against it (0.5: e^-2 = 0.14).
        pi_min_temperature: the least temperature of the ``SAMPLING_ERROR`` rule (value
            units): Q differences well below it count as ties (a tenth of the 0.01 cost
            of accelerating, ``envs.config.RewardConfig.action_change``).
        pi_floor: floor mixed into pi so that every entry is strictly positive.
        normalize_importance: renormalise the children of each (node, action) to the
            parent's weight after the p/q factors (self-normalised IS-DESPOT).
        close_gap_at_depth_cap: U := L for nodes at depth D (DESPOT's rule); ``False``
            keeps their gap open (the behaviour before issue 9, for comparisons only: the
            search then stalls at the cap with most of its budget unused).
        max_nodes: node rows of the tree storage (:class:`~planners.search.tree.TreeStorage`),
            allocated once per storage and never grown; at least ``1 + A * K`` rows are
            allocated (the root's expansion always fits). The search stops with
            ``NODE_CAPACITY`` when the next expansion might not fit. A K = 500, 0.25 s
            driving search used at most 6,903 nodes (measured).
        max_scenario_rows: rows of the storage's scenario buffer (states, weights, ids;
            each node holds its scenarios' rows), at least ``K * (1 + A)``; the same
            search used at most 225,614 rows (392 bytes each for the driving model).
        max_belief_nodes: stop once the tree holds this many belief nodes (``None`` = no
            limit); a trial stops expanding there, so BNN exceeds it by at most one
            expansion's children. Benchmarks use it to time trees of a given size.
        pause_gc: pause Python's cyclic garbage collector during the search
            (``gc.disable``), so that a collection runs after it instead of inside the
            budget (a full one took 116-149 ms in a loaded test process).
        stop_after_root_trials: HyLEAP's stopping rule (Pusse and Klusch 2019;
            REFERENCE.md section 3): stop after this many consecutive *root trials*,
            trials that expand no belief node below the root (the descent ends at the
            root or at one of its children without expanding it). ``None`` (default) is
            off. When set, such a trial that changed nothing counts toward this rule
            instead of stopping the search as ``STALLED``; with ``regularization = 0``
            the extra trials repeat it (the descent is deterministic), so the tree and
            the action are those of the ``STALLED`` stop, with ``n - 1`` more trials.
    """

    num_scenarios: int = 500
    max_depth: int = 20
    xi: float = 0.95
    regularization: float = 0.0
    discount: float = DISCOUNT
    time_budget_s: float = 0.25
    max_trials: int | None = None
    target_gap: float = 1e-6
    prune_gap: float = 1e-9
    pi_rule: PiRule = PiRule.SAMPLING_ERROR
    pi_temperature: float = 0.1
    pi_error_scale: float = 0.5
    pi_min_temperature: float = 1e-3
    pi_floor: float = 1e-6
    normalize_importance: bool = True
    close_gap_at_depth_cap: bool = True
    max_nodes: int = 1 << 16
    max_scenario_rows: int = 1 << 19
    max_belief_nodes: int | None = None
    pause_gc: bool = True
    stop_after_root_trials: int | None = None
    stop_when_settled: bool = False

    def __post_init__(self) -> None:
        checks = {
            "num_scenarios >= 1": self.num_scenarios >= 1,
            "max_depth >= 1": self.max_depth >= 1,
            "0 < xi <= 1": 0.0 < self.xi <= 1.0,
            "regularization >= 0": self.regularization >= 0.0,
            "0 < discount <= 1": 0.0 < self.discount <= 1.0,
            "time_budget_s >= 0": self.time_budget_s >= 0.0,
            "max_trials is None or >= 1": self.max_trials is None or self.max_trials >= 1,
            "target_gap >= 0": self.target_gap >= 0.0,
            "prune_gap >= 0": self.prune_gap >= 0.0,
            "pi_rule is a PiRule": self.pi_rule in tuple(PiRule),
            "pi_temperature > 0": self.pi_temperature > 0.0,
            "pi_error_scale > 0": self.pi_error_scale > 0.0,
            "pi_min_temperature > 0": self.pi_min_temperature > 0.0,
            "pi_floor >= 0": self.pi_floor >= 0.0,
            "max_nodes >= 1": self.max_nodes >= 1,
            "max_scenario_rows >= 1": self.max_scenario_rows >= 1,
            "max_belief_nodes is None or >= 1": self.max_belief_nodes is None
            or self.max_belief_nodes >= 1,
            "stop_after_root_trials is None or >= 1": self.stop_after_root_trials is None
            or self.stop_after_root_trials >= 1,
        }
        failed = [name for name, ok in checks.items() if not ok]
        if failed:
            raise ValueError(f"invalid DespotConfig: {', '.join(failed)}")


class StopReason(StrEnum):
    """Why the search stopped (the first condition met after a trial)."""

    TARGET_GAP = "target_gap"
    # DespotConfig.stop_when_settled: the best root action's Q lower bound reached every
    # other action's Q upper bound.
    SETTLED = "settled"
    MAX_TRIALS = "max_trials"
    NODE_LIMIT = "node_limit"
    # The tree storage is full: the next expansion might not fit (it never grows).
    NODE_CAPACITY = "node_capacity"
    TIME_BUDGET = "time_budget"
    # The last trial expanded and blocked nothing, so every further trial would repeat it.
    STALLED = "stalled"
    # DespotConfig.stop_after_root_trials consecutive trials expanded nothing below the
    # root (HyLEAP's rule).
    ROOT_TRIALS = "root_trials"


class SearchConstants(NamedTuple):
    """What the bookkeeping of one search reads, fixed for the search (both backends).

    Attributes:
        num_actions: A.
        gamma: the discount.
        lam: lambda, the regularisation penalty (0: off).
        xi: WEU rate.
        max_depth: D.
        prune_gap: vertical pruning's epsilon.
        normalize: self-normalised importance weights.
        close_at_cap: U := L for new nodes at depth D.
        fallback_lower: the model's replacement of a non-finite lower bound.
        weu_pow: ``[D + 2]`` ``gamma**d`` by numpy's power, as :func:`~.rules.weu` takes it.
        penalty_pow: ``[D + 2]`` ``gamma**d`` by Python's float power, as the lambda
            penalty takes it (the two can differ in the last bit).
    """

    num_actions: int
    gamma: float
    lam: float
    xi: float
    max_depth: int
    prune_gap: float
    normalize: bool
    close_at_cap: bool
    fallback_lower: float
    weu_pow: np.ndarray
    penalty_pow: np.ndarray

    @staticmethod
    def of(config: DespotConfig, num_actions: int, fallback_lower: float) -> SearchConstants:
        gamma = config.discount
        depths = np.arange(config.max_depth + 2)
        return SearchConstants(
            num_actions=int(num_actions),
            gamma=float(gamma),
            lam=float(config.regularization),
            xi=float(config.xi),
            max_depth=int(config.max_depth),
            prune_gap=float(config.prune_gap),
            normalize=bool(config.normalize_importance),
            close_at_cap=bool(config.close_gap_at_depth_cap),
            fallback_lower=float(fallback_lower),
            weu_pow=np.power(float(gamma), depths.astype(np.float64)),
            penalty_pow=np.array([gamma ** int(d) for d in depths], dtype=np.float64),
        )
