"""The planner policy pi of a finished search (paper Sec. III-B, Alg. 2).

HyPlan's training samples the executed action from pi and divides by it in the PPO ratio,
so pi must say how sure the search is of its choice. pi is a softmax of the root's Q lower
bounds (:func:`~planners.search.rules.planner_policy`) whose temperature, by default
(``PiRule.SAMPLING_ERROR``), is each action's scenario-sampling standard error of its Q
deficit to the best action, times ``pi_error_scale``, and at least ``pi_min_temperature``.

The standard errors come from the root's own scenarios at no extra model cost: scenario s
under action a returns ``v[a, s] = r[a, s] + gamma * L(child)``, r its immediate reward at
the root's expansion and L the backed-up lower bound of the child it reached (0 if it
ended), so that Q_L(a) is the weighted mean of v[a, .] (less the lambda penalty, a constant
per action). Scenarios that reach the same child share its bound, so the spread within a
child below depth 1 is not seen: the error is that of the root's one-step returns and
observation branches, a lower estimate of the full one. Where the scenarios agree (no
pedestrian in reach), the Q differences are deterministic and pi concentrates on the
argmax, as it should.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.search.config import DespotConfig, PiRule
from planners.search.rules import (
    deficit_standard_errors,
    planner_policy,
    propagate_weights,
    sampling_error_temperature,
)
from planners.search.tree import ROOT_INDEX, TreeStorage

__all__ = ["RootStep", "root_returns", "search_policy"]


@dataclass(frozen=True)
class RootStep:
    """What the root's expansion leaves for pi.

    Attributes:
        rewards: ``[A, K]`` immediate reward of root scenario s under action a.
        weights: ``[A, K]`` its weight after the transition (IS-DESPOT's p/q update).
    """

    rewards: np.ndarray
    weights: np.ndarray

    @staticmethod
    def of(
        tree: TreeStorage, rewards: np.ndarray, ratio: np.ndarray | None, normalize: bool
    ) -> RootStep:
        """From the root's stepped rows (``[A*K]``, action-major; ratio None = ones)."""
        k = int(tree.scen_len[ROOT_INDEX])
        r = np.array(rewards, dtype=np.float64).reshape(-1, k)
        w0 = tree.weight_buf[:k]  # the root's scenarios are rows 0..K-1, ids 0..K-1
        factors = np.ones_like(r) if ratio is None else np.asarray(ratio).reshape(-1, k)
        return RootStep(rewards=r, weights=propagate_weights(w0, factors, normalize))


def root_returns(tree: TreeStorage, step: RootStep, gamma: float) -> np.ndarray:
    """``[A, K]`` return of each root scenario under each action: its reward plus gamma
    times the lower bound of the child it reached (0 where it ended)."""
    values = step.rewards.copy()
    cs, ce = int(tree.child_start[ROOT_INDEX]), int(tree.child_end[ROOT_INDEX])
    if ce > cs:
        lens = tree.scen_len[cs:ce]
        e0 = int(tree.scen_start[cs])  # the children's rows are contiguous, in child order
        rows = np.repeat(np.arange(cs, ce), lens)
        sids = tree.sid_buf[e0 : e0 + rows.shape[0]]
        values[tree.action[rows], sids] += gamma * tree.lower[rows]
    return values


def search_policy(
    config: DespotConfig, q_lower: np.ndarray, tree: TreeStorage, step: RootStep | None
) -> tuple[np.ndarray, np.ndarray]:
    """``(pi [A], std_errors [A])`` of a finished search by ``config.pi_rule``.

    ``std_errors`` are the standard errors of ``Q_L(a) - Q_L(argmax)`` (zeros without a
    root step); the ``FIXED`` rule ignores them.
    """
    best = int(np.argmax(q_lower))
    if step is None:
        se = np.zeros(q_lower.shape[0])
    else:
        se = deficit_standard_errors(root_returns(tree, step, config.discount), step.weights, best)
    if config.pi_rule == PiRule.FIXED:
        temperature: float | np.ndarray = config.pi_temperature
    else:
        temperature = sampling_error_temperature(
            se, config.pi_error_scale, config.pi_min_temperature
        )
    return planner_policy(q_lower, temperature, config.pi_floor), se
