"""IS-DESPOT*: the generic belief-tree search of HyPlan (paper Sec. III-B, III-C; Alg. 2, 4).

A DESPOT (Somani et al. 2013; Ye et al. 2017) is a sparse belief tree over K sampled
scenarios. Each *trial* descends from the root: at a belief node it takes the action with
the highest Q upper bound and then the observation child with the highest weighted excess
uncertainty (WEU, :func:`weu`); it stops at the depth cap D, when the WEU of the reached
node is not positive, or when the node's bound gap has closed; then the lower and upper
bounds are backed up to the root. Trials repeat until a trial cap, a wall-clock budget, a
target root gap, or until a trial can change nothing more. The chosen action is the argmax
of the root's Q lower bounds; the planner policy pi (the PPO ratio's denominator in the
paper, Sec. III-B) is a tempered softmax of the same Q lower bounds.

IS-DESPOT (Luo et al. 2018): scenarios carry importance weights; every transition
multiplies a scenario's weight by the model's p/q factor, and the children of one
(node, action) are renormalised to the parent's weight (:func:`propagate_weights`).

IS-DESPOT* (HyPlan): the search takes both bounds from callbacks that see all new nodes
of an expansion at once (one network batch). In deployment the caller passes the
confidence-blended lower bound L(b) = (1 - phi_b) L_tr(b) + phi_b U(b)
(:func:`vertical_pruning_lower`), so a confident node has a small gap and the trial ends
there (vertical pruning); in training it passes L_tr. Regularisation lambda (R-DESPOT) with
blocking of nodes that cannot beat their default value is supported (:func:`is_blocked`).

Value scale. All node values stored here are *local*: the average, over the node's
scenario weight, of the discounted return from the node's depth on, as a bound callback
returns it. DESPOT's papers and C++ code store *global* values, multiplied by the node's
weight fraction w(b)/w(root) and by gamma**depth; the conversion is applied where DESPOT's
rules need it (WEU, the lambda penalty), so the search is the same algorithm.

Storage. The tree is a set of preallocated numpy arrays (node = row, no node objects):
parent, action, observation key, depth, weight, bounds, counts, flags, per-(node, action)
Q arrays ``[N, A]``; the scenarios of a node are a contiguous slice of a scenario buffer
(states, weights, root scenario ids). The children of one expansion are contiguous rows,
sorted by (action, observation key). Arrays double when full. The bookkeeping on these
arrays (grouping an expansion into children, storing bounds, backups, the descent of a
trial) runs in the compiled kernels of ``planners._despot_kernels``; the numpy/Python
methods of ``_Search`` are their reference and build the same tree (``_COMPILED = False``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from planners import _despot_kernels as _k
from planners.model import BoundFn, BoundQuery, DespotModel, StepBatch

__all__ = [
    "DespotConfig",
    "SearchResult",
    "SearchStats",
    "StopReason",
    "TreeArrays",
    "is_blocked",
    "planner_policy",
    "propagate_weights",
    "search",
    "vertical_pruning_lower",
    "weu",
]

# U < L by less than this (relative) is floating-point noise of the backup, not a bound error.
_CLIP_TOLERANCE = _k.CLIP_TOLERANCE
# Run the bookkeeping in the compiled kernels (planners._despot_kernels); False runs the
# numpy/Python reference methods of _Search instead (tests compare the two).
_COMPILED = True


@dataclass(frozen=True)
class DespotConfig:
    """Parameters of one IS-DESPOT* search (defaults: the HyPlan reference, REFERENCE.md §3).

    Attributes:
        num_scenarios: K, scenarios sampled from the root belief.
        max_depth: D, depth cap of the tree (nodes at depth D are never expanded).
        xi: WEU rate in (0, 1]: a trial stops where the node's gap is below xi times its
            share of the root gap.
        regularization: lambda >= 0, R-DESPOT's penalty per policy-tree node, in global
            (root-weighted, discounted) value units; 0 switches regularisation off.
        discount: gamma in (0, 1], per decision step (0.25 s).
        time_budget_s: wall-clock budget of one search [s] (``time.perf_counter``).
        max_trials: trial cap (``None`` = unlimited; set it with a large budget for
            deterministic runs).
        target_gap: stop once the root's U - L is at most this (value units).
        prune_gap: epsilon of vertical pruning: a trial ends at a node with U - L <= epsilon.
        pi_temperature: temperature of the softmax over root Q lower bounds that forms pi.
        pi_floor: floor mixed into pi so that every entry is strictly positive.
        normalize_importance: renormalise the children of each (node, action) to the
            parent's weight after the p/q factors (self-normalised IS-DESPOT).
        max_nodes: initial node capacity of the tree (doubled when full).
        max_belief_nodes: stop once the tree holds this many belief nodes (``None`` = no
            limit); a trial stops expanding there, so BNN exceeds it by at most one
            expansion's children. Benchmarks use it to time trees of a given size.
    """

    num_scenarios: int = 500
    max_depth: int = 20
    xi: float = 0.95
    regularization: float = 0.0
    discount: float = 0.98
    time_budget_s: float = 0.25
    max_trials: int | None = None
    target_gap: float = 1e-6
    prune_gap: float = 1e-9
    pi_temperature: float = 0.1
    pi_floor: float = 1e-6
    normalize_importance: bool = True
    max_nodes: int = 1024
    max_belief_nodes: int | None = None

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
            "pi_temperature > 0": self.pi_temperature > 0.0,
            "pi_floor >= 0": self.pi_floor >= 0.0,
            "max_nodes >= 1": self.max_nodes >= 1,
            "max_belief_nodes is None or >= 1": self.max_belief_nodes is None
            or self.max_belief_nodes >= 1,
        }
        failed = [name for name, ok in checks.items() if not ok]
        if failed:
            raise ValueError(f"invalid DespotConfig: {', '.join(failed)}")


class StopReason(StrEnum):
    """Why the search stopped (the first condition met after a trial)."""

    TARGET_GAP = "target_gap"
    MAX_TRIALS = "max_trials"
    NODE_LIMIT = "node_limit"
    TIME_BUDGET = "time_budget"
    # The last trial expanded and blocked nothing, so every further trial would repeat it.
    STALLED = "stalled"


@dataclass(frozen=True)
class TreeArrays:
    """The belief tree of one search, trimmed to its n used nodes (row 0 = root).

    Values are local (see the module docstring). Children of an expanded node are the
    contiguous rows ``child_start[b]:child_end[b]``, sorted by (action, observation key).

    Attributes:
        parent: ``[n]`` int64 parent row (-1 for the root).
        action: ``[n]`` int64 action from the parent (-1 for the root).
        obs_key: ``[n]`` int64 observation key from the parent (-1 for the root).
        depth: ``[n]`` int64 depth (root = 0).
        weight: ``[n]`` float total scenario weight (root = 1).
        num_scenarios: ``[n]`` int64 scenarios that reach the node.
        lower: ``[n]`` float backed-up lower bound L(b).
        upper: ``[n]`` float backed-up upper bound U(b) (>= lower).
        default_lower: ``[n]`` float lower bound given by the callback at creation (the
            default value of R-DESPOT).
        initial_upper: ``[n]`` float upper bound at creation (after repair and clipping).
        visits: ``[n]`` int64 trials that passed through the node.
        blocked: ``[n]`` bool, pruned by regularisation (bounds set to the default value).
        expanded: ``[n]`` bool, the node has been expanded.
        child_start: ``[n]`` int64 first child row (-1 if not expanded).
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
    visits: np.ndarray
    blocked: np.ndarray
    expanded: np.ndarray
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


@dataclass(frozen=True)
class SearchStats:
    """Planning-effort statistics of one search (the paper's Table II) and diagnostics.

    Attributes:
        pt_ms: PT, wall time of the whole search [ms].
        ptn: PTN, number of trials.
        ptd: PTD, mean over trials of the depth of the node where the trial ended.
        bnn: BNN, number of belief nodes in the tree (root included).
        obf: OBF, observation branching factor: the number of non-root belief nodes divided
            by the number of action nodes of expanded belief nodes (expansions x A), i.e.
            the mean number of observation children per expanded action node; an action
            node whose scenarios all terminate counts with 0 children, so OBF can be < 1.
            0 when nothing was expanded.
        nnet_ms: NNET, wall time spent inside the bound callbacks [ms].
        num_expansions: belief nodes expanded.
        num_bound_calls: calls of each bound callback (root included).
        lower_fallbacks: nodes whose lower bound was non-finite (set to the model's
            ``fallback_lower``).
        upper_fallbacks: nodes whose upper bound was non-finite (set to their lower bound).
        bound_clips: times U < L was found (at creation or after a backup) and U raised to L.
        blocked_nodes: nodes blocked by regularisation.
        capacity_growths: times the preallocated storage was doubled.
        timed_out_in_trial: the budget ran out inside a trial (it was cut short).
        stop_reason: why the search stopped.
    """

    pt_ms: float
    ptn: int
    ptd: float
    bnn: int
    obf: float
    nnet_ms: float
    num_expansions: int
    num_bound_calls: int
    lower_fallbacks: int
    upper_fallbacks: int
    bound_clips: int
    blocked_nodes: int
    capacity_growths: int
    timed_out_in_trial: bool
    stop_reason: StopReason


@dataclass(frozen=True)
class SearchResult:
    """Outcome of one IS-DESPOT* search.

    Attributes:
        action: chosen action, argmax of the root Q lower bounds (ties: lowest index).
        pi: ``[A]`` planner policy, tempered softmax of the root Q lower bounds with a
            floor; sums to 1, every entry > 0.
        q_lower: ``[A]`` root Q lower bounds.
        q_upper: ``[A]`` root Q upper bounds.
        root_lower: L(root) after the search.
        root_upper: U(root) after the search.
        path_nodes: ``[P]`` int64 rows of the greedy path: from the root, the argmax-Q-lower
            action and then its heaviest observation child, down to an unexpanded node.
        path_actions: int64 action taken at each node of the path (``path_actions[0] ==
            action``); ``P - 1`` entries, or ``P`` when the last action ends every scenario.
        tree: the tree arrays, trimmed to the used nodes.
        stats: planning statistics and diagnostics.
    """

    action: int
    pi: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    root_lower: float
    root_upper: float
    path_nodes: np.ndarray
    path_actions: np.ndarray
    tree: TreeArrays
    stats: SearchStats


# --------------------------------------------------------------------------- pure functions


def weu(
    gap: np.ndarray,
    weight: np.ndarray,
    depth: np.ndarray,
    root_gap: float,
    root_weight: float,
    xi: float,
    discount: float,
) -> np.ndarray:
    """Weighted excess uncertainty of belief nodes (DESPOT, Ye et al. 2017, Sec. 5.2).

    DESPOT defines WEU(b) = eps(b) - xi * w(b)/w(root) * eps(root), with eps the gap of
    *global* bounds (multiplied by w(b)/w(root) and gamma**depth). In the local values of
    this module that is ``w/w_root * (gamma**depth * gap - xi * root_gap)``.

    Args:
        gap: ``[m]`` local bound gaps U(b) - L(b).
        weight: ``[m]`` scenario weights w(b).
        depth: ``[m]`` depths of the nodes.
        root_gap: U(root) - L(root).
        root_weight: w(root).
        xi: WEU rate.
        discount: gamma.

    Returns:
        ``[m]`` WEU values in global value units; a trial continues only into a positive one.
    """
    frac = np.asarray(weight, dtype=np.float64) / root_weight
    scaled_gap = np.power(discount, np.asarray(depth, dtype=np.float64)) * gap
    return frac * (scaled_gap - xi * root_gap)


def is_blocked(
    util_upper: np.ndarray,
    default_lower: np.ndarray,
    penalty: np.ndarray,
    count: int | np.ndarray = 1,
) -> np.ndarray:
    """R-DESPOT blocking test: True where expanding further cannot beat the default value.

    A policy subtree that improves on the default policy at b contains at least ``count``
    policy nodes, each costing lambda (the node's local ``penalty`` = lambda / (w(b)/w(root)
    * gamma**depth)). If even the unregularised upper bound minus that cost does not exceed
    the default (lower) value, b is blocked: its value is its default value.

    Args:
        util_upper: ``[m]`` unregularised local upper bounds.
        default_lower: ``[m]`` default (initial lower bound) values.
        penalty: ``[m]`` local lambda penalties per policy node.
        count: policy nodes an improvement needs (>= 1).
    """
    return np.asarray(util_upper) - np.asarray(count) * np.asarray(penalty) <= np.asarray(
        default_lower
    )


def propagate_weights(
    weights: np.ndarray, importance: np.ndarray, normalize: bool = True
) -> np.ndarray:
    """IS-DESPOT weight update of one expansion.

    Every scenario's weight is multiplied by its transition's p/q factor; with
    ``normalize`` the weights of each action are rescaled to sum to the parent's weight
    (self-normalised importance sampling: the children of one (node, action) together
    weigh as much as the node). An action whose factors are all 0 keeps weight 0.

    Args:
        weights: ``[n]`` scenario weights at the parent (sum = w(parent)).
        importance: ``[A, n]`` p/q factors of each scenario under each action.
        normalize: renormalise per action.

    Returns:
        ``[A, n]`` weights after the transition.
    """
    raw = weights[None, :] * importance
    if not normalize:
        return raw
    sums = raw.sum(axis=1, keepdims=True)
    scale = np.divide(weights.sum(), sums, out=np.zeros_like(sums), where=sums > 0)
    return raw * scale


def planner_policy(q_lower: np.ndarray, temperature: float, floor: float = 1e-6) -> np.ndarray:
    """Planner policy pi over the A actions: softmax(Q_L / temperature), floored.

    The floor keeps every entry strictly positive, since pi is the denominator of the
    planner-ratio PPO loss (paper Sec. III-B).

    Args:
        q_lower: ``[A]`` root Q lower bounds (finite).
        temperature: softmax temperature > 0 (0.1 in the reference).
        floor: probability mass added to every action before renormalising.

    Returns:
        ``[A]`` probabilities summing to 1, each > 0 (for floor > 0).
    """
    logits = np.asarray(q_lower, dtype=np.float64) / temperature
    logits = logits - logits.max()
    p = np.exp(logits)
    p /= p.sum()
    p = (p + floor) / (1.0 + floor * p.shape[0])
    return p


def vertical_pruning_lower(
    lower_tr: np.ndarray, upper: np.ndarray, confidence: np.ndarray
) -> np.ndarray:
    """Confidence-blended lower bound of HyPlan's deployment (paper Sec. III-C).

    L(b) = (1 - phi_b) L_tr(b) + phi_b U(b), phi clipped to [0, 1]: a confident learner
    shrinks the bound gap, so trials end early at familiar nodes.

    Args:
        lower_tr: ``[m]`` training lower bounds L_tr.
        upper: ``[m]`` upper bounds U (calibrated NavPPO mean).
        confidence: ``[m]`` confidences phi.
    """
    phi = np.clip(confidence, 0.0, 1.0)
    return (1.0 - phi) * lower_tr + phi * upper


# --------------------------------------------------------------------------- the tree


# Node fields: name -> (block, row in the block, fill value). The float, int and bool node
# fields are rows of three [fields, capacity] blocks and the per-action fields slices of two
# [fields, capacity, A] blocks, so the compiled kernels take the whole tree in five arrays.
_NODE_FIELDS: dict[str, tuple[str, int, float]] = {
    "parent": ("it", _k.I_PARENT, -1),
    "action": ("it", _k.I_ACTION, -1),
    "obs_key": ("it", _k.I_OBS_KEY, -1),
    "depth": ("it", _k.I_DEPTH, 0),
    "weight": ("fl", _k.F_WEIGHT, 0.0),
    "lower": ("fl", _k.F_LOWER, 0.0),
    "upper": ("fl", _k.F_UPPER, 0.0),
    "util_upper": ("fl", _k.F_UTIL_UPPER, 0.0),
    "default_lower": ("fl", _k.F_DEFAULT_LOWER, 0.0),
    "initial_upper": ("fl", _k.F_INITIAL_UPPER, 0.0),
    "penalty": ("fl", _k.F_PENALTY, 0.0),
    "visits": ("it", _k.I_VISITS, 0),
    "blocked": ("bl", _k.B_BLOCKED, False),
    "expanded": ("bl", _k.B_EXPANDED, False),
    "scen_start": ("it", _k.I_SCEN_START, 0),
    "scen_len": ("it", _k.I_SCEN_LEN, 0),
    "child_start": ("it", _k.I_CHILD_START, -1),
    "child_end": ("it", _k.I_CHILD_END, -1),
}
_ACTION_FIELDS: dict[str, tuple[str, int, float]] = {
    "q_lower": ("qf", _k.Q_LOWER, 0.0),
    "q_upper": ("qf", _k.Q_UPPER, 0.0),
    "q_reward": ("qf", _k.Q_REWARD, 0.0),
    "q_cstart": ("qi", _k.QI_CSTART, 0),
    "q_cend": ("qi", _k.QI_CEND, 0),
}
_BLOCKS: dict[str, tuple[type, int]] = {
    "fl": (np.float64, _k.NUM_F),
    "it": (np.int64, _k.NUM_I),
    "bl": (np.bool_, _k.NUM_B),
    "qf": (np.float64, _k.NUM_QF),
    "qi": (np.int64, _k.NUM_QI),
}


_POOL = threading.local()  # scenario buffers kept between searches, per thread


def _pooled_buffers(
    row_shape: tuple[int, ...], dtype: np.dtype, capacity: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scenario buffers of at least ``capacity`` rows, reused from the previous search.

    A large tree holds hundreds of thousands of scenario rows; allocating and growing them
    anew in every search cost more than the search's own work (profiled: ~1 s per episode).
    Bound callbacks must therefore not keep views of ``BoundQuery.states`` after returning.
    """
    pool: dict[tuple[object, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = getattr(
        _POOL, "buffers", {}
    )
    _POOL.buffers = pool
    key = (row_shape, np.dtype(dtype).str)
    bufs = pool.pop(key, None)
    if bufs is not None and bufs[1].shape[0] >= capacity:
        return bufs
    return (
        np.empty((capacity, *row_shape), dtype),
        np.empty(capacity, dtype=np.float64),
        np.empty(capacity, dtype=np.int64),
    )


class _Tree:
    """Preallocated storage: node arrays, per-(node, action) arrays, scenario buffer.

    The node arrays are rows of a few blocks (``fl``, ``it``, ``bl``, ``qf``, ``qi``; see
    ``planners._despot_kernels``); each field is also bound as an attribute (a view).
    """

    def __init__(
        self, capacity: int, num_actions: int, root_states: np.ndarray, entry_capacity: int
    ) -> None:
        self.num_actions = num_actions
        self.size = 0
        self.growths = 0
        self.blocks = self._new_blocks(capacity)
        self._bind()
        # Scenario buffer: a node's scenarios are the rows scen_start:scen_start+scen_len.
        self.entries = 0
        self.state_buf, self.weight_buf, self.sid_buf = _pooled_buffers(
            tuple(root_states.shape[1:]), root_states.dtype, entry_capacity
        )

    def _new_blocks(self, capacity: int) -> dict[str, np.ndarray]:
        blocks: dict[str, np.ndarray] = {}
        for name, (dtype, rows) in _BLOCKS.items():
            shape = (
                (rows, capacity)
                if name in ("fl", "it", "bl")
                else (rows, capacity, self.num_actions)
            )
            blocks[name] = np.zeros(shape, dtype=dtype)
        for fields in (_NODE_FIELDS, _ACTION_FIELDS):
            for block, row, fill in fields.values():
                if fill:
                    blocks[block][row] = fill
        return blocks

    def release(self) -> None:
        """Hand the scenario buffers back to the pool for the next search."""
        key = (tuple(self.state_buf.shape[1:]), self.state_buf.dtype.str)
        _POOL.buffers[key] = (self.state_buf, self.weight_buf, self.sid_buf)

    def _bind(self) -> None:
        # Attributes, not dict look-ups, in the hot path.
        b = self.blocks
        self.fl, self.it, self.bl, self.qf, self.qi = b["fl"], b["it"], b["bl"], b["qf"], b["qi"]
        self.arrays: dict[str, np.ndarray] = {}
        for fields in (_NODE_FIELDS, _ACTION_FIELDS):
            for name, (block, row, _) in fields.items():
                self.arrays[name] = b[block][row]
                setattr(self, name, b[block][row])

    @property
    def capacity(self) -> int:
        return int(self.fl.shape[1])

    def reserve(self, nodes: int, entries: int) -> None:
        """Make room for ``nodes`` more nodes and ``entries`` more scenario rows."""
        need = self.size + nodes
        if need > self.capacity:
            new_cap = self.capacity
            while new_cap < need:
                new_cap *= 2
            grown = self._new_blocks(new_cap)
            for name, arr in self.blocks.items():
                grown[name][:, : self.size] = arr[:, : self.size]
            self.blocks = grown
            self._bind()
            self.growths += 1
        need = self.entries + entries
        if need > self.weight_buf.shape[0]:
            new_cap = self.weight_buf.shape[0]
            while new_cap < need:
                new_cap *= 2
            for name in ("state_buf", "weight_buf", "sid_buf"):
                old = getattr(self, name)
                grown_buf = np.empty((new_cap, *old.shape[1:]), dtype=old.dtype)
                grown_buf[: self.entries] = old[: self.entries]
                setattr(self, name, grown_buf)
            self.growths += 1

    def trimmed(self) -> TreeArrays:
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
            visits=a["visits"][:n].copy(),
            blocked=a["blocked"][:n].copy(),
            expanded=a["expanded"][:n].copy(),
            child_start=a["child_start"][:n].copy(),
            child_end=a["child_end"][:n].copy(),
            q_lower=a["q_lower"][:n].copy(),
            q_upper=a["q_upper"][:n].copy(),
            q_reward=a["q_reward"][:n].copy(),
            q_num_children=(a["q_cend"][:n] - a["q_cstart"][:n]).copy(),
        )

    # Typed views bound by _bind (declared for readers and type checkers).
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
    fl: np.ndarray
    it: np.ndarray
    bl: np.ndarray
    qf: np.ndarray
    qi: np.ndarray


def _read_only(arr: np.ndarray) -> np.ndarray:
    view = arr.view()
    view.flags.writeable = False
    return view


# --------------------------------------------------------------------------- the search


class _Search:
    """State of one search run; a private helper of :func:`search`.

    ``compiled`` (default) runs the bookkeeping in the kernels of
    ``planners._despot_kernels``; ``compiled=False`` runs the numpy/Python reference
    methods (:meth:`expand`, :meth:`update_node`, :meth:`backup`, :meth:`_trial_reference`),
    which define what the kernels compute; both build the same tree.
    """

    def __init__(
        self,
        model: DespotModel,
        lower_bound: BoundFn,
        upper_bound: BoundFn,
        config: DespotConfig,
        rng: np.random.Generator,
        t_start: float,
        compiled: bool = True,
    ) -> None:
        self.model = model
        self.lower_fn = lower_bound
        self.upper_fn = upper_bound
        self.cfg = config
        self.t_start = t_start
        self.compiled = compiled
        self.num_actions = int(model.num_actions)
        if self.num_actions < 1:
            raise ValueError(f"model.num_actions must be >= 1, got {self.num_actions}")
        self.fallback_lower = float(model.fallback_lower)
        if not np.isfinite(self.fallback_lower):
            raise ValueError("model.fallback_lower must be finite")
        self.lam = config.regularization
        self.gamma = config.discount
        self._action_ids = np.arange(self.num_actions, dtype=np.int64)
        # Powers of gamma for the kernels, computed as the reference computes them: numpy's
        # power in weu, Python's float power in the lambda penalty.
        depths = np.arange(config.max_depth + 2)
        self._weu_pow = np.power(float(self.gamma), depths.astype(np.float64))
        self._penalty_pow = np.array([self.gamma ** int(d) for d in depths], dtype=np.float64)
        self._path = np.zeros(config.max_depth + 2, dtype=np.int64)
        self.counts = np.zeros(_k.NUM_C, dtype=np.int64)

        batch = model.sample_scenarios(config.num_scenarios, rng)
        states = np.asarray(batch.states)
        weights = np.asarray(batch.weights, dtype=np.float64)
        self._check_root(states, weights)
        k = states.shape[0]
        weights = weights / weights.sum()
        # One random stream per scenario: the same numbers at a depth for every action.
        num_random = int(model.num_random)
        self.uniforms = rng.random((k, config.max_depth, num_random))

        entry_cap = max(k * (1 + 4 * self.num_actions), 16)
        self.tree = _Tree(config.max_nodes, self.num_actions, states, entry_cap)
        t = self.tree
        t.state_buf[:k] = states
        t.weight_buf[:k] = weights
        t.sid_buf[:k] = np.arange(k)
        t.entries = k
        t.size = 1
        t.weight[0] = 1.0
        t.scen_start[0] = 0
        t.scen_len[0] = k
        t.penalty[0] = self.lam

        self.nnet_s = 0.0
        self.bound_calls = 0
        self.expansions = 0
        self.timed_out_in_trial = False
        if compiled:
            # The root's query: node 0, no parent, action or key, all k scenarios.
            meta = np.zeros(7 + k, dtype=np.int64)
            meta[1:4] = -1
            meta[6] = k
            self._evaluate_compiled(0, 1, 0, meta, np.ones(1))
        else:
            self._evaluate(first_row=0, num_nodes=1, first_entry=0, offsets=np.array([0, k]))

    # Statistics counters (an array the kernels add to).
    @staticmethod
    def _counter(index: int) -> property:
        def get(self: _Search) -> int:
            return int(self.counts[index])

        def put(self: _Search, value: int) -> None:
            self.counts[index] = value

        return property(get, put)

    lower_fallbacks = _counter(_k.C_LOWER_FALLBACKS)
    upper_fallbacks = _counter(_k.C_UPPER_FALLBACKS)
    clips = _counter(_k.C_CLIPS)
    blocked_nodes = _counter(_k.C_BLOCKED)

    @staticmethod
    def _check_root(states: np.ndarray, weights: np.ndarray) -> None:
        if states.ndim == 0 or states.shape[0] == 0:
            raise ValueError("the belief produced 0 scenarios; re-seed the belief")
        if weights.shape != (states.shape[0],):
            raise ValueError(
                f"scenario weights have shape {weights.shape}, expected ({states.shape[0]},)"
            )
        if not np.all(np.isfinite(weights)) or np.any(weights < 0):
            raise ValueError("scenario weights must be finite and non-negative")
        if not weights.sum() > 0:
            raise ValueError("all scenario weights are zero; re-seed the belief")

    def node_limit_reached(self) -> bool:
        limit = self.cfg.max_belief_nodes
        return limit is not None and self.tree.size >= limit

    def over_budget(self) -> bool:
        return time.perf_counter() - self.t_start >= self.cfg.time_budget_s

    # ---------------------------------------------------------------- bounds

    def _call_bounds(
        self,
        first_entry: int,
        offsets: np.ndarray,
        node_of_scenario: np.ndarray,
        node_ids: np.ndarray,
        parent_ids: np.ndarray,
        actions: np.ndarray,
        obs_keys: np.ndarray,
        depth: np.ndarray,
        node_weights: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Call the upper, then the lower bound callback once; their raw values."""
        t = self.tree
        num_nodes = node_ids.shape[0]
        ents = slice(first_entry, first_entry + int(offsets[-1]))
        states = _read_only(t.state_buf[ents])
        weights = _read_only(t.weight_buf[ents])
        scenario_ids = _read_only(t.sid_buf[ents])

        def query(upper: np.ndarray | None) -> BoundQuery:
            return BoundQuery(
                states, weights, scenario_ids, node_of_scenario, offsets, node_ids,
                parent_ids, actions, obs_keys, depth, node_weights, upper,
            )  # fmt: skip

        t0 = time.perf_counter()
        # Upper first: a pruning lower bound L = (1 - phi) L_tr + phi U reuses it.
        upper_raw = self._as_values(self.upper_fn(query(None)), num_nodes, "upper_bound")
        lower_raw = self._as_values(
            self.lower_fn(query(upper_raw.copy())), num_nodes, "lower_bound"
        )
        self.nnet_s += time.perf_counter() - t0
        self.bound_calls += 1
        return lower_raw, upper_raw

    def _evaluate(
        self, first_row: int, num_nodes: int, first_entry: int, offsets: np.ndarray
    ) -> None:
        """Call both bound callbacks once for nodes first_row..first_row+num_nodes-1."""
        t = self.tree
        rows = slice(first_row, first_row + num_nodes)
        lower_raw, upper_raw = self._call_bounds(
            first_entry,
            offsets,
            np.repeat(np.arange(num_nodes), offsets[1:] - offsets[:-1]),
            np.arange(first_row, first_row + num_nodes),
            t.parent[rows].copy(),
            t.action[rows].copy(),
            t.obs_key[rows].copy(),
            t.depth[rows].copy(),
            t.weight[rows].copy(),
        )

        # The raw arrays are only read (copied into the tree), so copy them only to repair.
        lower = lower_raw
        if not np.isfinite(lower).all():
            bad = ~np.isfinite(lower)
            lower = lower.copy()
            lower[bad] = self.fallback_lower
            self.lower_fallbacks += int(bad.sum())
        upper = upper_raw
        if not np.isfinite(upper).all():
            bad = ~np.isfinite(upper)
            upper = upper.copy()
            upper[bad] = lower[bad]
            self.upper_fallbacks += int(bad.sum())
        self.clips += int(np.count_nonzero(self._real_violation(lower, upper)))
        upper = np.maximum(upper, lower)

        t.lower[rows] = lower
        t.default_lower[rows] = lower
        t.upper[rows] = upper
        t.util_upper[rows] = upper
        t.initial_upper[rows] = upper
        if self.lam > 0 and first_row > 0:
            # A new node that cannot pay for even one policy node is blocked at birth.
            block = is_blocked(upper, lower, t.penalty[rows])
            if block.any():
                idx = np.flatnonzero(block) + first_row
                t.upper[idx] = t.lower[idx]
                t.util_upper[idx] = t.lower[idx]
                t.blocked[idx] = True
                self.blocked_nodes += int(block.sum())

    def _evaluate_compiled(
        self, first_row: int, m: int, first_entry: int, meta: np.ndarray, node_w: np.ndarray
    ) -> None:
        """:meth:`_evaluate` with the query's arrays from ``meta`` (the layout of
        ``_despot_kernels.expand_children``) and the repair and storage in a kernel."""
        lower_raw, upper_raw = self._call_bounds(
            first_entry,
            meta[5 * m : 6 * m + 1],
            meta[6 * m + 1 :],
            meta[:m],
            meta[m : 2 * m],
            meta[2 * m : 3 * m],
            meta[3 * m : 4 * m],
            meta[4 * m : 5 * m],
            node_w,
        )
        t = self.tree
        _k.store_bounds(
            t.fl, t.bl, first_row, m, lower_raw, upper_raw, self.fallback_lower,
            float(self.lam), self.counts,
        )  # fmt: skip

    @staticmethod
    def _as_values(values: object, num_nodes: int, name: str) -> np.ndarray:
        arr = np.asarray(values, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(num_nodes, float(arr))
        if arr.shape != (num_nodes,):
            raise ValueError(f"{name} returned shape {arr.shape}, expected ({num_nodes},)")
        return arr

    @staticmethod
    def _real_violation(lower: np.ndarray | float, upper: np.ndarray | float) -> np.ndarray:
        scale = np.maximum(1.0, np.abs(lower))
        return np.asarray(lower - upper > _CLIP_TOLERANCE * scale)

    # ---------------------------------------------------------------- expansion

    def _step_arrays(
        self, out: StepBatch, states_shape: tuple[int, ...], n: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """The model's step arrays with their shapes checked (a wrong shape is a model bug).

        Returns (next_states, rewards [n], terminal [n], obs_keys [n], p/q factors [n] or
        None); the values of rewards and factors are checked by the caller.
        """
        next_states = np.asarray(out.next_states)
        rewards = np.asarray(out.rewards, dtype=np.float64)
        terminal = np.asarray(out.terminal, dtype=bool)
        obs = np.asarray(out.obs_keys, dtype=np.int64)
        if next_states.shape != states_shape:
            raise ValueError(f"step: next_states shape {next_states.shape} != {states_shape}")
        for name, arr in (("rewards", rewards), ("terminal", terminal), ("obs_keys", obs)):
            if arr.shape != (n,):
                raise ValueError(f"step: {name} has shape {arr.shape}, expected ({n},)")
        ratio = None
        if out.importance is not None:
            ratio = np.asarray(out.importance, dtype=np.float64)
            if ratio.shape != (n,):
                if not np.all(np.isfinite(rewards)):  # the reference checks rewards first
                    raise ValueError("step: rewards must be finite")
                raise ValueError("step: importance must be [n], finite and non-negative")
        return next_states, rewards, terminal, obs, ratio

    def _step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Call the model's step and check its arrays (a wrong shape is a model bug).

        Returns (next_states, rewards [n], terminal [n], obs_keys [n], p/q factors [n]).
        """
        out: StepBatch = self.model.step(states, actions, uniforms, depth)
        n = actions.shape[0]
        next_states, rewards, terminal, obs, ratio = self._step_arrays(out, states.shape, n)
        if not np.all(np.isfinite(rewards)):
            raise ValueError("step: rewards must be finite")
        if ratio is None:
            ratio = np.ones(n)
        elif not np.all(np.isfinite(ratio)) or np.any(ratio < 0):
            raise ValueError("step: importance must be [n], finite and non-negative")
        return next_states, rewards, terminal, obs, ratio

    def expand(self, b: int) -> None:
        """Step all scenarios of node b under all A actions; create and bound the children.

        The reference of :meth:`_expand_compiled`.
        """
        t = self.tree
        na = self.num_actions
        s0 = int(t.scen_start[b])
        n = int(t.scen_len[b])
        depth = int(t.depth[b])
        w_b = float(t.weight[b])
        block = slice(s0, s0 + n)
        # Every scenario under every action: [A*n] rows, action-major.
        sid_b = t.sid_buf[block]
        sids = np.concatenate([sid_b] * na)
        acts = np.repeat(self._action_ids, n)
        next_states, rewards, terminal, obs, ratio = self._step(
            np.concatenate([t.state_buf[block]] * na),
            acts,
            np.concatenate([self.uniforms[sid_b, depth]] * na),
            depth,
        )
        w_new = propagate_weights(
            t.weight_buf[block], ratio.reshape(na, n), self.cfg.normalize_importance
        ).ravel()
        # Rewards carry the post-transition weight, so a reward that depends on the sampled
        # transition (a crash) is importance-corrected too.
        t.q_reward[b] = (w_new * rewards).reshape(na, n).sum(axis=1) / w_b

        keep = (~terminal & (w_new > 0)).nonzero()[0]
        t.expanded[b] = True
        self.expansions += 1
        first_row = t.size
        t.child_start[b] = first_row
        if keep.size == 0:
            t.child_end[b] = first_row
            t.q_cstart[b] = first_row
            t.q_cend[b] = first_row
            self.update_node(b)
            return

        order = keep[np.lexsort((obs[keep], acts[keep]))]  # sorted by (action, obs key)
        s_act = acts[order]
        s_obs = obs[order]
        is_start = np.empty(order.size, dtype=bool)
        is_start[0] = True
        is_start[1:] = (s_act[1:] != s_act[:-1]) | (s_obs[1:] != s_obs[:-1])
        starts = is_start.nonzero()[0]
        m = starts.size
        total = order.size
        t.reserve(m, total)

        e0 = t.entries
        t.state_buf[e0 : e0 + total] = next_states[order]
        s_w = w_new[order]
        t.weight_buf[e0 : e0 + total] = s_w
        t.sid_buf[e0 : e0 + total] = sids[order]
        t.entries = e0 + total

        rows = slice(first_row, first_row + m)
        child_w = np.add.reduceat(s_w, starts)
        child_depth = depth + 1
        t.parent[rows] = b
        t.action[rows] = s_act[starts]
        t.obs_key[rows] = s_obs[starts]
        t.depth[rows] = child_depth
        t.weight[rows] = child_w
        t.scen_start[rows] = e0 + starts
        offsets = np.empty(m + 1, dtype=np.int64)
        offsets[:m] = starts
        offsets[m] = total
        t.scen_len[rows] = offsets[1:] - offsets[:-1]
        # lambda in local units: DESPOT charges lambda per node in global units.
        t.penalty[rows] = self.lam / (child_w * self.gamma**child_depth)
        t.size = first_row + m
        t.child_end[b] = first_row + m
        child_acts = s_act[starts]
        t.q_cstart[b] = first_row + np.searchsorted(child_acts, self._action_ids, side="left")
        t.q_cend[b] = first_row + np.searchsorted(child_acts, self._action_ids, side="right")

        self._evaluate(first_row, m, e0, offsets)
        self.update_node(b)

    def _expand_compiled(self, b: int) -> None:
        """:meth:`expand` with the grouping into children, the bound repair and the backup
        of b in kernels (``_despot_kernels.expand_children``, ``store_bounds``,
        ``update_node``)."""
        t = self.tree
        na = self.num_actions
        s0 = int(t.scen_start[b])
        n = int(t.scen_len[b])
        depth = int(t.depth[b])
        acts, uniforms = _k.step_inputs(t.sid_buf, s0, n, depth, self.uniforms, na)
        states = np.concatenate([t.state_buf[s0 : s0 + n]] * na)
        out: StepBatch = self.model.step(states, acts, uniforms, depth)
        next_states, rewards, terminal, obs, ratio = self._step_arrays(out, states.shape, na * n)
        has_ratio = ratio is not None
        lam = float(self.lam)
        while True:
            code, m, total, order, meta, node_w = _k.expand_children(
                b, t.fl, t.it, t.bl, t.qf, t.qi, t.weight_buf, t.sid_buf, t.size, t.entries,
                rewards, terminal, obs, ratio if has_ratio else rewards, has_ratio, na,
                bool(self.cfg.normalize_importance), lam, self._penalty_pow,
            )  # fmt: skip
            if code != _k.NEED_CAPACITY:
                break
            t.reserve(m, total)
        if code == _k.BAD_REWARDS:
            raise ValueError("step: rewards must be finite")
        if code == _k.BAD_IMPORTANCE:
            raise ValueError("step: importance must be [n], finite and non-negative")
        self.expansions += 1
        if m > 0:
            first_row = t.size
            e0 = t.entries
            dst = t.state_buf[e0 : e0 + total]
            if next_states.dtype == dst.dtype:
                np.take(next_states, order, axis=0, out=dst, mode="clip")
            else:
                dst[...] = next_states[order]
            t.size = first_row + m
            t.entries = e0 + total
            self._evaluate_compiled(first_row, m, e0, meta, node_w)
        _k.update_node(b, t.fl, t.it, t.qf, float(self.gamma), lam, self.counts)

    # ---------------------------------------------------------------- backup

    def _child_sum(self, b: int, values: np.ndarray) -> np.ndarray:
        """``[A]``: gamma * sum over the children c of (b, a) of w(c)/w(b) * values[c]."""
        t = self.tree
        cs, ce = int(t.child_start[b]), int(t.child_end[b])
        if ce == cs:
            return np.zeros(self.num_actions)
        frac = t.weight[cs:ce] / t.weight[b]
        sums = np.bincount(
            t.action[cs:ce], weights=frac * values[cs:ce], minlength=self.num_actions
        )
        return self.gamma * sums

    def update_node(self, b: int) -> None:
        """Recompute the Q bounds of expanded node b from its children and tighten L, U.

        Bounds only tighten (L never falls, U never rises), as in DESPOT's backup, so a
        loose heuristic at a deep node cannot undo what shallower expansions proved.
        The reference of ``_despot_kernels.update_node``.
        """
        t = self.tree
        reward = t.q_reward[b]
        base = reward - t.penalty[b]
        cs, ce = int(t.child_start[b]), int(t.child_end[b])
        if ce == cs:
            q_lo = base + 0.0
            q_up = base + 0.0
        else:  # _child_sum of the lower and the upper bounds, sharing the weights
            na = self.num_actions
            frac = t.weight[cs:ce] / t.weight[b]
            acts = t.action[cs:ce]
            lo = np.bincount(acts, weights=frac * t.lower[cs:ce], minlength=na)
            up = np.bincount(acts, weights=frac * t.upper[cs:ce], minlength=na)
            q_lo = base + self.gamma * lo
            q_up = base + self.gamma * up
        t.q_lower[b] = q_lo
        t.q_upper[b] = q_up
        lower = max(float(t.lower[b]), float(q_lo.max()))
        backed_up = float(q_up.max())
        if self.lam > 0:
            # The regularised policy may stop at b and use the default policy.
            backed_up = max(backed_up, float(t.default_lower[b]))
            q_util = reward + self._child_sum(b, t.util_upper)
            t.util_upper[b] = min(float(t.util_upper[b]), float(q_util.max()))
        upper = min(float(t.upper[b]), backed_up)
        if upper < lower:
            if self._real_violation(lower, upper):
                self.clips += 1
            upper = lower
        t.lower[b] = lower
        t.upper[b] = upper

    def _block(self, b: int) -> None:
        t = self.tree
        t.lower[b] = t.default_lower[b]
        t.upper[b] = t.default_lower[b]
        t.util_upper[b] = t.default_lower[b]
        t.blocked[b] = True
        self.blocked_nodes += 1

    def backup(self, path: list[int]) -> bool:
        """Back the bounds up along a trial path (leaf to root); True if a node got blocked.

        The reference of ``_despot_kernels.backup_path``.
        """
        t = self.tree
        any_blocked = False
        for b in reversed(path):
            if t.expanded[b] and not t.blocked[b]:
                self.update_node(b)
            if (
                self.lam > 0
                and b != 0
                and not t.blocked[b]
                and bool(is_blocked(t.util_upper[b], t.default_lower[b], t.penalty[b]))
            ):
                self._block(b)
                any_blocked = True
        return any_blocked

    # ---------------------------------------------------------------- trials

    def trial(self) -> tuple[int, bool]:
        """Run one trial; return (depth where it ended, whether it changed the tree)."""
        return self._trial_compiled() if self.compiled else self._trial_reference()

    def _trial_reference(self) -> tuple[int, bool]:
        """The reference of :meth:`_trial_compiled` (numpy/Python throughout)."""
        t = self.tree
        cfg = self.cfg
        cur = 0
        path = [0]
        changed = False
        while True:
            if t.expanded[cur] or cur != 0:
                gap = t.upper[cur] - t.lower[cur]
                if t.depth[cur] >= cfg.max_depth or t.blocked[cur] or gap <= cfg.prune_gap:
                    break
            if not t.expanded[cur]:
                # The root is always expanded, so every search has Q values to act on.
                if cur != 0 and self.over_budget():
                    self.timed_out_in_trial = True
                    break
                if cur != 0 and self.node_limit_reached():
                    break
                self.expand(cur)
                changed = True
            a = int(t.q_upper[cur].argmax())
            r0, r1 = int(t.q_cstart[cur, a]), int(t.q_cend[cur, a])
            if r1 == r0:
                break  # every scenario terminated under the best action
            values = weu(
                t.upper[r0:r1] - t.lower[r0:r1],
                t.weight[r0:r1],
                t.depth[r0:r1],
                float(t.upper[0] - t.lower[0]),
                1.0,
                cfg.xi,
                self.gamma,
            )
            j = int(values.argmax())
            cur = r0 + j
            path.append(cur)
            if values[j] <= 0.0:
                break
        changed = self.backup(path) or changed
        t.visits[path] += 1
        return int(t.depth[cur]), changed

    def _trial_compiled(self) -> tuple[int, bool]:
        """One trial: the descent (``_despot_kernels.descend``) and the backup
        (``backup_path``) compiled; the budget, the node limit and expansions here."""
        t = self.tree
        cfg = self.cfg
        path = self._path
        path[0] = 0
        cur, plen = 0, 1
        fresh = changed = False
        max_depth, prune_gap, xi = int(cfg.max_depth), float(cfg.prune_gap), float(cfg.xi)
        while True:
            code, cur, plen = _k.descend(
                cur, plen, fresh, path, t.fl, t.it, t.bl, t.qf, t.qi, max_depth, prune_gap, xi,
                self._weu_pow,
            )  # fmt: skip
            if code == _k.TRIAL_END:
                break
            # The root is always expanded, so every search has Q values to act on.
            if cur != 0 and self.over_budget():
                self.timed_out_in_trial = True
                break
            if cur != 0 and self.node_limit_reached():
                break
            self._expand_compiled(cur)
            changed = fresh = True
        blocked = _k.backup_path(
            path, plen, t.fl, t.it, t.bl, t.qf, float(self.gamma), float(self.lam), self.counts
        )
        return int(t.depth[cur]), changed or blocked

    def stop_reason(self, trials: int, last_changed: bool) -> StopReason | None:
        t = self.tree
        if t.upper[0] - t.lower[0] <= self.cfg.target_gap:
            return StopReason.TARGET_GAP
        if self.cfg.max_trials is not None and trials >= self.cfg.max_trials:
            return StopReason.MAX_TRIALS
        if self.node_limit_reached():
            return StopReason.NODE_LIMIT
        if self.over_budget():
            return StopReason.TIME_BUDGET
        if not last_changed:
            return StopReason.STALLED
        return None

    def greedy_path(self) -> tuple[np.ndarray, np.ndarray]:
        t = self.tree
        nodes = [0]
        actions: list[int] = []
        cur = 0
        while t.expanded[cur]:
            a = int(np.argmax(t.q_lower[cur]))
            actions.append(a)
            r0, r1 = int(t.q_cstart[cur, a]), int(t.q_cend[cur, a])
            if r1 == r0:
                break
            cur = r0 + int(np.argmax(t.weight[r0:r1]))
            nodes.append(cur)
        return np.asarray(nodes, dtype=np.int64), np.asarray(actions, dtype=np.int64)


def search(
    model: DespotModel,
    lower_bound: BoundFn,
    upper_bound: BoundFn,
    config: DespotConfig,
    rng: np.random.Generator,
) -> SearchResult:
    """Run one IS-DESPOT* search from the model's current belief.

    Args:
        model: the POMDP (scenario sampling and batched steps).
        lower_bound: callback ``lower_bound(query) -> [m]`` for the m new nodes of one
            expansion; ``query.upper`` holds the upper callback's raw values for the same
            nodes. Pass L_tr in training, :func:`vertical_pruning_lower` of it in deployment.
        upper_bound: callback ``upper_bound(query) -> [m]`` (called first; ``query.upper``
            is None).
        config: search parameters.
        rng: generator for the scenarios and their random streams; the same seed,
            model and ``max_trials`` (with a budget that does not bind) give the same tree.

    Returns:
        The chosen action, pi, root bounds, greedy path, the tree and the statistics.

    Raises:
        ValueError: the belief gives 0 scenarios or only zero weights, or the model or a
            callback returns arrays of the wrong shape, or non-finite rewards/importance.
    """
    t_start = time.perf_counter()
    run = _Search(model, lower_bound, upper_bound, config, rng, t_start, compiled=_COMPILED)
    trials = 0
    depths: list[int] = []
    reason: StopReason | None = None
    while reason is None:
        depth, changed = run.trial()
        trials += 1
        depths.append(depth)
        reason = run.stop_reason(trials, changed)
    elapsed_ms = (time.perf_counter() - t_start) * 1e3

    t = run.tree
    q_lower = t.q_lower[0].copy()
    q_upper = t.q_upper[0].copy()
    path_nodes, path_actions = run.greedy_path()
    bnn = t.size
    action_nodes = run.expansions * run.num_actions
    stats = SearchStats(
        pt_ms=elapsed_ms,
        ptn=trials,
        ptd=float(np.mean(depths)),
        bnn=bnn,
        obf=(bnn - 1) / action_nodes if action_nodes else 0.0,
        nnet_ms=run.nnet_s * 1e3,
        num_expansions=run.expansions,
        num_bound_calls=run.bound_calls,
        lower_fallbacks=run.lower_fallbacks,
        upper_fallbacks=run.upper_fallbacks,
        bound_clips=run.clips,
        blocked_nodes=run.blocked_nodes,
        capacity_growths=t.growths,
        timed_out_in_trial=run.timed_out_in_trial,
        stop_reason=reason,
    )
    tree = t.trimmed()
    t.release()
    return SearchResult(
        action=int(np.argmax(q_lower)),
        pi=planner_policy(q_lower, config.pi_temperature, config.pi_floor),
        q_lower=q_lower,
        q_upper=q_upper,
        root_lower=float(t.lower[0]),
        root_upper=float(t.upper[0]),
        path_nodes=path_nodes,
        path_actions=path_actions,
        tree=tree,
        stats=stats,
    )
