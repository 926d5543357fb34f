"""The model protocol that the generic IS-DESPOT* search runs on (paper Sec. III-B, III-C).

IS-DESPOT* (``planners.search``) knows nothing of driving: it plans over any POMDP that can

* sample K scenarios from its current belief, each with an importance weight
  (:meth:`DespotModel.sample_scenarios`);
* step a batch of scenarios, one action per scenario, in one vectorised call: arrays in,
  arrays out (:meth:`DespotModel.step`), optionally with per-scenario importance factors
  p/q for IS-DESPOT's proposal (Luo et al. 2018);
* hand over a pessimistic scalar that replaces a failed lower bound
  (:attr:`DespotModel.fallback_lower`).

The heuristic bounds are separate callables (:class:`BoundFn`, :class:`UpperBoundFn`)
rather than model methods, so that the planner variants of the paper (IS-DESPOTp with
hand-made bounds, HyLEAP with a network upper bound, HyPlan with the NavPPO critic and
confidence-based vertical pruning) are the same model with different bound functions. A
bound function receives *all* belief nodes created by one expansion at once, as one
:class:`BoundQuery`, so a network can evaluate them in a single batch (DESIGN.md,
"Networks"). The search calls the lower bound first and hands its values to the upper
bound (:attr:`BoundQuery.lower`); an upper bound may return its learner's confidence phi
with its values (:class:`UpperBound`), and the search then blends the lower bound itself,
``L = (1 - phi) L + phi U`` (vertical pruning, paper Sec. III-C).

Scenario states are any numpy array whose leading dimension indexes scenarios: the driving
model uses ``[K, C]`` float arrays with named columns, the Tiger test model ``[K]`` ints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "BoundFn",
    "BoundQuery",
    "DespotModel",
    "ScenarioBatch",
    "StepBatch",
    "UpperBound",
    "UpperBoundFn",
]


@dataclass(frozen=True)
class ScenarioBatch:
    """K scenarios sampled from the root belief.

    Attributes:
        states: ``[K, ...]`` scenario states (any dtype; leading dimension = scenario).
        weights: ``[K]`` non-negative importance weights b(s)/q(s) of the sampling
            distribution q (all ones for plain sampling from the belief). The search
            normalises them to sum to 1; at least one must be positive.
    """

    states: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class StepBatch:
    """Result of stepping n scenarios for one decision (one action per scenario).

    Attributes:
        next_states: ``[n, ...]`` successor states, same trailing shape and dtype as the
            input states.
        rewards: ``[n]`` float rewards of the transitions (undiscounted; the search
            discounts by gamma per depth).
        terminal: ``[n]`` bool; a terminal scenario ends after this reward and reaches no
            child belief node.
        obs_keys: ``[n]`` int64 observation keys; scenarios of one (node, action) with equal
            keys reach the same child belief node.
        importance: ``[n]`` float p/q factors of the sampled transition (IS-DESPOT), or
            ``None`` for all ones (sampling from the true transition model p).
    """

    next_states: np.ndarray
    rewards: np.ndarray
    terminal: np.ndarray
    obs_keys: np.ndarray
    importance: np.ndarray | None = None


@dataclass(frozen=True)
class BoundQuery:
    """All belief nodes created by one expansion (or the root), for one bound call.

    The scenarios of the m nodes are concatenated and grouped by node: the scenarios of
    node ``j`` are rows ``scenario_offsets[j]:scenario_offsets[j + 1]`` of ``states``,
    ``weights`` and ``scenario_ids`` (equivalently ``node_of_scenario == j``).

    Attributes:
        states: ``[S, ...]`` states of the scenarios that reached the new nodes
            (read-only view into the search's buffer).
        weights: ``[S]`` importance weights of those scenarios (the root's weights sum
            to 1; a node's weights sum to ``node_weights``).
        scenario_ids: ``[S]`` int64 root scenario index of each row (0..K-1).
        node_of_scenario: ``[S]`` int64 index in ``0..m-1`` of the node each row belongs to.
        scenario_offsets: ``[m + 1]`` int64 row offsets of the nodes' scenario groups.
        node_ids: ``[m]`` int64 rows of the new nodes in the search tree.
        parent_ids: ``[m]`` int64 tree rows of their parents (-1 for the root).
        actions: ``[m]`` int64 action that led from the parent to each node (-1 for root).
        obs_keys: ``[m]`` int64 observation key of each node (-1 for the root).
        depth: ``[m]`` int64 depth of each node (root = 0). Bound values are *local*: the
            value of the node's belief as if planning started there (not discounted by
            gamma**depth, not multiplied by the node's weight); a finite-horizon model
            uses ``depth`` to know the horizon left.
        node_weights: ``[m]`` float total scenario weight of each node.
        lower: ``[m]`` the lower-bound callback's values for these nodes (read-only); set
            only when the *upper* bound is queried (the search calls the lower bound
            first), so that an upper bound can keep ``U >= L`` (a learned ``U = max(V, L)``).
            May contain non-finite values (the search repairs them afterwards).
    """

    states: np.ndarray
    weights: np.ndarray
    scenario_ids: np.ndarray
    node_of_scenario: np.ndarray
    scenario_offsets: np.ndarray
    node_ids: np.ndarray
    parent_ids: np.ndarray
    actions: np.ndarray
    obs_keys: np.ndarray
    depth: np.ndarray
    node_weights: np.ndarray
    lower: np.ndarray | None = None

    @property
    def num_nodes(self) -> int:
        """Number m of belief nodes in the query."""
        return int(self.node_ids.shape[0])


class BoundFn(Protocol):
    """A heuristic bound on the value of belief nodes, batched over one expansion.

    Called as ``bound(query) -> values`` with ``values`` a ``[query.num_nodes]`` float
    array of local node values (see :attr:`BoundQuery.depth`). Non-finite entries are
    allowed; the search replaces them by a fallback and counts the event.
    """

    def __call__(self, query: BoundQuery) -> np.ndarray: ...


class UpperBound(NamedTuple):
    """An upper bound's values with the learner's confidence in them (vertical pruning).

    Returned by an :class:`UpperBoundFn` instead of a plain array, it makes the search
    blend the node's lower bound towards the upper one (paper Sec. III-C, Alg. 4):
    ``L = (1 - phi) L + phi U`` (:func:`planners.search.rules.vertical_pruning_lower`),
    with ``L`` the lower callback's value; the search stores ``phi`` per node
    (``TreeArrays.confidence``) and marks the nodes the blend closed
    (``TreeArrays.closed_by_confidence``).

    Attributes:
        values: ``[m]`` local upper bounds U (non-finite entries are repaired as a plain
            upper bound's are).
        confidence: ``[m]`` phi in ``[0, 1]`` per node (clipped; a non-finite phi counts
            as 0, no confidence).
    """

    values: np.ndarray
    confidence: np.ndarray


class UpperBoundFn(Protocol):
    """An upper bound, batched over one expansion: ``bound(query) -> values`` as a
    :class:`BoundFn`, or an :class:`UpperBound` (values and confidence) for vertical
    pruning. ``query.lower`` holds the lower callback's values for the same nodes."""

    def __call__(self, query: BoundQuery) -> np.ndarray | UpperBound: ...


@runtime_checkable
class DespotModel(Protocol):
    """A POMDP the IS-DESPOT* search can plan on (vectorised over scenarios).

    Scenario randomness: DESPOT fixes one random stream per scenario so that all actions
    of a scenario at one depth see the same random numbers (common random numbers make
    the tree a deterministic function of the K scenarios). The search draws
    ``[K, D, num_random]`` uniforms in [0, 1) once per search and passes the row of each
    scenario at the node's depth to :meth:`step`; a model must take all its transition
    and observation noise from them, never from a global generator.
    """

    @property
    def num_actions(self) -> int:
        """Number A of discrete actions (actions are 0..A-1)."""
        ...

    @property
    def num_random(self) -> int:
        """Number R of uniforms a scenario consumes per step (may be 0)."""
        ...

    @property
    def fallback_lower(self) -> float:
        """Finite value no belief node's value can fall below (e.g. R_min / (1 - gamma));
        replaces a non-finite lower bound."""
        ...

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        """Draw ``num_scenarios`` scenarios from the current (root) belief."""
        ...

    def step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        """Step n scenarios, each with its own action.

        Args:
            states: ``[n, ...]`` scenario states.
            actions: ``[n]`` int64 actions in 0..A-1.
            uniforms: ``[n, R]`` float uniforms in [0, 1): the scenarios' random numbers
                for this depth.
            depth: depth of the belief node being expanded (root = 0), so a model can
                index time-dependent inputs such as predicted paths.
        """
        ...
