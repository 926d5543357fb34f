"""Storage of the IS-DESPOT* belief tree: preallocated arrays, node = row (as mctx's ``Tree``).

Node fields are rows of three blocks, ``node_float`` ``[NodeFloat, cap]``, ``node_int``
``[NodeInt, cap]`` and ``node_bool`` ``[NodeBool, cap]``; per-(node, action) fields are
rows of ``action_float`` ``[ActionFloat, cap, A]`` and ``action_int`` ``[ActionInt, cap, A]``.
The IntEnums name the rows; every field is also bound as a view attribute
(``tree.lower``, ``tree.q_upper``), so the numpy reference reads like the algorithm and
the compiled kernels take the whole tree in five arrays. The scenarios of a node are the
contiguous rows ``scen_start:scen_start + scen_len`` of a scenario buffer (states, weights,
root scenario ids). The arrays are allocated once per planner and never grow.

Values are *local* (see :mod:`planners.search.rules`). Row :data:`ROOT_INDEX` is the root;
the children of an expanded node are contiguous rows sorted by (action, observation key).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from planners.search.config import DespotConfig

__all__ = [
    "NO_ACTION",
    "NO_CHILDREN",
    "NO_OBS_KEY",
    "NO_PARENT",
    "ROOT_INDEX",
    "ROOT_WEIGHT",
    "ActionFloat",
    "ActionInt",
    "Counter",
    "Descent",
    "Expansion",
    "NodeBool",
    "NodeFloat",
    "NodeInt",
    "QueryRow",
    "TreeArrays",
    "TreeStorage",
]

ROOT_INDEX = 0  # row of the root
ROOT_WEIGHT = 1.0  # total scenario weight of the root (its scenario weights are normalised)
NO_PARENT = -1  # parent of the root
NO_ACTION = -1  # action that led to the root
NO_OBS_KEY = -1  # observation key of the root
NO_CHILDREN = -1  # child_start / child_end of a node not expanded yet


class NodeFloat(IntEnum):
    """Rows of ``node_float`` (float64 per node)."""

    WEIGHT = 0  # total scenario weight w(b)
    LOWER = 1  # backed-up lower bound L(b)
    UPPER = 2  # backed-up upper bound U(b)
    UTIL_UPPER = 3  # unregularised upper bound (R-DESPOT)
    DEFAULT_LOWER = 4  # the lower bound at creation (R-DESPOT's default value)
    INITIAL_UPPER = 5  # the upper bound at creation (after repair and clipping)
    PENALTY = 6  # lambda in local units: lambda / (w(b) gamma**depth)
    CONFIDENCE = 7  # phi of the vertical-pruning blend at creation (0: none)
    UNBLENDED_LOWER = 8  # the lower callback's value at creation, before the blend


class NodeInt(IntEnum):
    """Rows of ``node_int`` (int64 per node)."""

    PARENT = 0
    ACTION = 1
    OBS_KEY = 2
    DEPTH = 3
    VISITS = 4
    SCEN_START = 5  # first row of the node's scenarios in the scenario buffer
    SCEN_LEN = 6
    CHILD_START = 7  # first child row (NO_CHILDREN if not expanded)
    CHILD_END = 8  # one past the last child row


class NodeBool(IntEnum):
    """Rows of ``node_bool``."""

    BLOCKED = 0
    EXPANDED = 1


class ActionFloat(IntEnum):
    """Rows of ``action_float`` (float64 per node and action)."""

    Q_LOWER = 0
    Q_UPPER = 1
    Q_REWARD = 2  # weighted mean immediate reward


class ActionInt(IntEnum):
    """Rows of ``action_int``: the children of (node, action) are rows CHILD_START:CHILD_END."""

    CHILD_START = 0
    CHILD_END = 1


class Counter(IntEnum):
    """Entries of a search's statistics counters (an int64 array the bookkeeping adds to)."""

    LOWER_FALLBACKS = 0
    UPPER_FALLBACKS = 1
    CLIPS = 2
    BLOCKED = 3


class QueryRow(IntEnum):
    """Rows of the ``[QueryRow, m]`` int64 block in which the compiled expansion returns
    the new nodes' query arrays (one array to hand back instead of five: numba boxes each
    returned array for about a microsecond)."""

    NODE_ID = 0
    PARENT = 1
    ACTION = 2
    OBS_KEY = 3
    DEPTH = 4


class Descent(IntEnum):
    """What a trial's descent asks of the search loop."""

    TRIAL_END = 0  # the trial is over: back it up
    NEED_EXPANSION = 1  # expand the current node, then descend on


# Field name -> (block, row, fill of a new row).
_NODE_FIELDS: dict[str, tuple[str, int, float]] = {
    "parent": ("node_int", NodeInt.PARENT, NO_PARENT),
    "action": ("node_int", NodeInt.ACTION, NO_ACTION),
    "obs_key": ("node_int", NodeInt.OBS_KEY, NO_OBS_KEY),
    "depth": ("node_int", NodeInt.DEPTH, 0),
    "weight": ("node_float", NodeFloat.WEIGHT, 0.0),
    "lower": ("node_float", NodeFloat.LOWER, 0.0),
    "upper": ("node_float", NodeFloat.UPPER, 0.0),
    "util_upper": ("node_float", NodeFloat.UTIL_UPPER, 0.0),
    "default_lower": ("node_float", NodeFloat.DEFAULT_LOWER, 0.0),
    "initial_upper": ("node_float", NodeFloat.INITIAL_UPPER, 0.0),
    "penalty": ("node_float", NodeFloat.PENALTY, 0.0),
    "confidence": ("node_float", NodeFloat.CONFIDENCE, 0.0),
    "unblended_lower": ("node_float", NodeFloat.UNBLENDED_LOWER, 0.0),
    "visits": ("node_int", NodeInt.VISITS, 0),
    "blocked": ("node_bool", NodeBool.BLOCKED, False),
    "expanded": ("node_bool", NodeBool.EXPANDED, False),
    "scen_start": ("node_int", NodeInt.SCEN_START, 0),
    "scen_len": ("node_int", NodeInt.SCEN_LEN, 0),
    "child_start": ("node_int", NodeInt.CHILD_START, NO_CHILDREN),
    "child_end": ("node_int", NodeInt.CHILD_END, NO_CHILDREN),
    "q_lower": ("action_float", ActionFloat.Q_LOWER, 0.0),
    "q_upper": ("action_float", ActionFloat.Q_UPPER, 0.0),
    "q_reward": ("action_float", ActionFloat.Q_REWARD, 0.0),
    "q_cstart": ("action_int", ActionInt.CHILD_START, 0),
    "q_cend": ("action_int", ActionInt.CHILD_END, 0),
}
# Block name -> (dtype, rows, per action).
_BLOCKS: dict[str, tuple[type, int, bool]] = {
    "node_float": (np.float64, len(NodeFloat), False),
    "node_int": (np.int64, len(NodeInt), False),
    "node_bool": (np.bool_, len(NodeBool), False),
    "action_float": (np.float64, len(ActionFloat), True),
    "action_int": (np.int64, len(ActionInt), True),
}


@dataclass(frozen=True)
class TreeArrays:
    """The belief tree of one search, trimmed to its n used nodes (row 0 = root).

    Values are local (see :mod:`planners.search.rules`). Children of an expanded node are
    the contiguous rows ``child_start[b]:child_end[b]``, sorted by (action, observation key).

    Attributes:
        parent: ``[n]`` int64 parent row (:data:`NO_PARENT` = -1 for the root).
        action: ``[n]`` int64 action from the parent (:data:`NO_ACTION` = -1 for the root).
        obs_key: ``[n]`` int64 observation key from the parent (:data:`NO_OBS_KEY` = -1
            for the root).
        depth: ``[n]`` int64 depth (root = 0).
        weight: ``[n]`` float total scenario weight (root = 1).
        num_scenarios: ``[n]`` int64 scenarios that reach the node.
        lower: ``[n]`` float backed-up lower bound L(b).
        upper: ``[n]`` float backed-up upper bound U(b) (>= lower).
        default_lower: ``[n]`` float lower bound given by the callback at creation (the
            default value of R-DESPOT).
        initial_upper: ``[n]`` float upper bound at creation (after repair and clipping).
        confidence: ``[n]`` float phi of the vertical-pruning blend at creation, in
            ``[0, 1]`` (0 where the upper bound came without a confidence).
        unblended_lower: ``[n]`` float the lower callback's value at creation, before the
            blend (as returned: may be non-finite where ``default_lower`` is the fallback).
        visits: ``[n]`` int64 trials that passed through the node.
        blocked: ``[n]`` bool, blocked by regularisation (bounds set to the default value).
        expanded: ``[n]`` bool, the node has been expanded.
        pruned: ``[n]`` bool, an unexpanded node below the root and above the depth cap
            whose bound gap is closed (U - L <= ``DespotConfig.prune_gap``): a trial ends
            there (at the cap the search closes every gap, so those are left out).
        closed_by_confidence: ``[n]`` bool, an unexpanded node below the root and above
            the depth cap that the confidence blend closed at the end of the search
            (:func:`~planners.search.rules.closed_by_confidence` with the final root gap).
        child_start: ``[n]`` int64 first child row (:data:`NO_CHILDREN` = -1 if not
            expanded).
        child_end: ``[n]`` int64 one past the last child row (-1 if not expanded).
        q_lower: ``[n, A]`` float Q lower bounds (meaningful where ``expanded``).
        q_upper: ``[n, A]`` float Q upper bounds.
        q_reward: ``[n, A]`` float weighted mean immediate reward of each action.
        q_num_children: ``[n, A]`` int64 observation children of each action node.
    """

    parent: np.ndarray
    action: np.ndarray
    obs_key: np.ndarray
    depth: np.ndarray
    weight: np.ndarray
    num_scenarios: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    default_lower: np.ndarray
    initial_upper: np.ndarray
    confidence: np.ndarray
    unblended_lower: np.ndarray
    visits: np.ndarray
    blocked: np.ndarray
    expanded: np.ndarray
    pruned: np.ndarray
    closed_by_confidence: np.ndarray
    child_start: np.ndarray
    child_end: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    q_reward: np.ndarray
    q_num_children: np.ndarray

    @property
    def num_nodes(self) -> int:
        """Number n of belief nodes."""
        return int(self.parent.shape[0])


class Expansion(NamedTuple):
    """The m new nodes of one expansion (or the root), as stored, for one bound query.

    The children's scenario rows are ``first_entry .. first_entry + total - 1`` of the
    scenario buffer, grouped by node; the query's arrays are those of
    :class:`planners.model.BoundQuery`.

    Attributes:
        first_row: tree row of the first new node (the m nodes are contiguous rows).
        first_entry: first scenario-buffer row of their scenarios.
        order: ``[total]`` int64 rows of the stepped batch kept, in child order (the loop
            copies the successor states in this order).
        node_ids, parent_ids, actions, obs_keys, depth: ``[m]`` int64.
        scenario_offsets: ``[m + 1]`` int64 offsets of the nodes' scenario groups.
        node_of_scenario: ``[total]`` int64 node (0..m-1) of each scenario row.
        node_weights: ``[m]`` float total scenario weight of each node.
    """

    first_row: int
    first_entry: int
    order: np.ndarray
    node_ids: np.ndarray
    parent_ids: np.ndarray
    actions: np.ndarray
    obs_keys: np.ndarray
    depth: np.ndarray
    scenario_offsets: np.ndarray
    node_of_scenario: np.ndarray
    node_weights: np.ndarray

    @property
    def num_nodes(self) -> int:
        return int(self.node_ids.shape[0])


class TreeStorage:
    """The preallocated tree: node blocks, per-action blocks and the scenario buffer.

    Allocated once (per planner, :meth:`for_config`) and reused by every search: a search
    calls :meth:`reset` (O(1): nothing is cleared, since every row is written whole when
    its node is created, :meth:`init_rows`) and never grows the arrays; when the next
    expansion might not fit (:meth:`has_room`), the search stops with
    ``StopReason.NODE_CAPACITY``. Memory is reserved with ``np.empty``, so only the rows a
    search touched are resident. Bound callbacks must not keep views of
    ``BoundQuery.states`` after returning: the next search overwrites the buffer.

    Args:
        capacity: node rows.
        num_actions: A.
        entry_capacity: scenario-buffer rows.

    ``size`` nodes and ``entries`` scenario rows are in use; ``growths`` is 0 (the arrays
    never grow; kept for the statistics); ``allocations`` counts the allocations of the
    state buffer (1 per state row shape and dtype seen).
    """

    def __init__(self, capacity: int, num_actions: int, entry_capacity: int) -> None:
        if capacity < 1 or num_actions < 1 or entry_capacity < 1:
            raise ValueError("TreeStorage needs capacity, num_actions, entry_capacity >= 1")
        self.num_actions = int(num_actions)
        self.size = 0
        self.entries = 0
        self.growths = 0
        self.allocations = 0
        self.blocks: dict[str, np.ndarray] = {}
        for name, (dtype, rows, per_action) in _BLOCKS.items():
            shape = (rows, capacity, num_actions) if per_action else (rows, capacity)
            self.blocks[name] = np.empty(shape, dtype=dtype)
        self._bind()
        self.weight_buf = np.empty(entry_capacity, dtype=np.float64)
        self.sid_buf = np.empty(entry_capacity, dtype=np.int64)
        self.state_buf = np.empty((entry_capacity, 0), dtype=np.float64)

    @staticmethod
    def for_config(config: DespotConfig, num_actions: int) -> TreeStorage:
        """A storage of ``config.max_nodes`` nodes and ``config.max_scenario_rows`` rows,
        raised to what the root's expansion needs (``1 + A * K`` nodes, ``K * (1 + A)``
        rows)."""
        k, a = int(config.num_scenarios), int(num_actions)
        nodes = max(int(config.max_nodes), 1 + a * k)
        return TreeStorage(nodes, a, max(int(config.max_scenario_rows), k * (1 + a)))

    def _bind(self) -> None:
        # Attributes, not dict look-ups, in the hot path.
        b = self.blocks
        self.node_float, self.node_int, self.node_bool = (
            b["node_float"], b["node_int"], b["node_bool"],
        )  # fmt: skip
        self.action_float, self.action_int = b["action_float"], b["action_int"]
        self.arrays: dict[str, np.ndarray] = {}
        for name, (block, row, _) in _NODE_FIELDS.items():
            self.arrays[name] = b[block][row]
            setattr(self, name, b[block][row])

    def reset(self, root_states: np.ndarray) -> None:
        """Empty the tree for a new search whose root holds ``root_states`` ``[K, ...]``.

        The state buffer is reallocated only when the state rows' shape or dtype change
        (a planner keeps one model type, so once).
        """
        row_shape, dtype = tuple(root_states.shape[1:]), root_states.dtype
        buf = self.state_buf
        if self.allocations == 0 or buf.shape[1:] != row_shape or buf.dtype != dtype:
            self.state_buf = np.empty((self.entry_capacity, *row_shape), dtype=dtype)
            self.allocations += 1
        self.size = 0
        self.entries = 0

    def init_rows(self, first: int, count: int) -> None:
        """Write the defaults of a new node into rows ``first .. first + count - 1``."""
        rows = slice(first, first + count)
        for arr in self.blocks.values():
            arr[:, rows] = 0
        for block, row, fill in _NODE_FIELDS.values():
            if fill:
                self.blocks[block][row, rows] = fill

    def has_room(self, nodes: int, entries: int) -> bool:
        """True if ``nodes`` more nodes and ``entries`` more scenario rows fit."""
        return self.size + nodes <= self.capacity and self.entries + entries <= self.entry_capacity

    def copy(self) -> TreeStorage:
        """An independent copy (blocks and scenario buffers)."""
        new = object.__new__(TreeStorage)
        new.num_actions, new.size, new.growths = self.num_actions, self.size, self.growths
        new.allocations = self.allocations
        new.blocks = {name: arr.copy() for name, arr in self.blocks.items()}
        new._bind()
        new.entries = self.entries
        new.state_buf = self.state_buf.copy()
        new.weight_buf = self.weight_buf.copy()
        new.sid_buf = self.sid_buf.copy()
        return new

    @property
    def capacity(self) -> int:
        """Node rows."""
        return int(self.node_float.shape[1])

    @property
    def entry_capacity(self) -> int:
        """Scenario-buffer rows."""
        return int(self.weight_buf.shape[0])

    def trimmed(self, pruned: np.ndarray, closed_by_confidence: np.ndarray) -> TreeArrays:
        """Copies of the used rows, as the search returns them, with the search's ``[n]``
        flags of its pruned nodes and of those the confidence closed."""
        n = self.size
        a = self.arrays
        return TreeArrays(
            parent=a["parent"][:n].copy(),
            action=a["action"][:n].copy(),
            obs_key=a["obs_key"][:n].copy(),
            depth=a["depth"][:n].copy(),
            weight=a["weight"][:n].copy(),
            num_scenarios=a["scen_len"][:n].copy(),
            lower=a["lower"][:n].copy(),
            upper=a["upper"][:n].copy(),
            default_lower=a["default_lower"][:n].copy(),
            initial_upper=a["initial_upper"][:n].copy(),
            confidence=a["confidence"][:n].copy(),
            unblended_lower=a["unblended_lower"][:n].copy(),
            visits=a["visits"][:n].copy(),
            blocked=a["blocked"][:n].copy(),
            expanded=a["expanded"][:n].copy(),
            pruned=np.asarray(pruned, dtype=bool),
            closed_by_confidence=np.asarray(closed_by_confidence, dtype=bool),
            child_start=a["child_start"][:n].copy(),
            child_end=a["child_end"][:n].copy(),
            q_lower=a["q_lower"][:n].copy(),
            q_upper=a["q_upper"][:n].copy(),
            q_reward=a["q_reward"][:n].copy(),
            q_num_children=(a["q_cend"][:n] - a["q_cstart"][:n]).copy(),
        )

    # Views bound by _bind (declared for readers and type checkers): [cap] per node,
    # [cap, A] per node and action.
    parent: np.ndarray
    action: np.ndarray
    obs_key: np.ndarray
    depth: np.ndarray
    weight: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    util_upper: np.ndarray
    default_lower: np.ndarray
    initial_upper: np.ndarray
    penalty: np.ndarray
    confidence: np.ndarray
    unblended_lower: np.ndarray
    visits: np.ndarray
    blocked: np.ndarray
    expanded: np.ndarray
    scen_start: np.ndarray
    scen_len: np.ndarray
    child_start: np.ndarray
    child_end: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    q_reward: np.ndarray
    q_cstart: np.ndarray
    q_cend: np.ndarray
    node_float: np.ndarray
    node_int: np.ndarray
    node_bool: np.ndarray
    action_float: np.ndarray
    action_int: np.ndarray
