"""IS-DESPOT*: the search loop of HyPlan (paper Sec. III-B, III-C; Alg. 2, 4).

A DESPOT (Somani et al. 2013; Ye et al. 2017) is a sparse belief tree over K sampled
scenarios. Each *trial* descends from the root: at a belief node it takes the action with
the highest Q upper bound and then the observation child with the highest weighted excess
uncertainty (WEU); it stops at the depth cap D, when the WEU of the reached node is not
positive, or when the node's bound gap has closed; then the lower and upper bounds are
backed up to the root. A node at the depth cap D gets U := L when it is created (DESPOT's
``InitBounds``), so trials close their gap there and go on in other branches. Trials
repeat until a trial cap, a wall-clock budget, a target root gap, a full tree storage,
until a trial can change nothing more, or (HyLEAP's rule, an option) after a number of
consecutive trials that expand nothing below the root. The chosen action is the argmax
of the root's Q lower bounds; the planner policy pi (the PPO ratio's denominator, Sec.
III-B) is a softmax of the same Q lower bounds tempered by their scenario-sampling error
(:mod:`planners.search.policy`).

IS-DESPOT (Luo et al. 2018) weights scenarios by p/q; IS-DESPOT* (HyPlan) takes both
bounds from callbacks that see all new nodes of an expansion at once (one network batch).
Vertical pruning (HyPlan's deployment, Alg. 4) is the search's own: an upper bound that
comes with its learner's confidence phi (:class:`planners.model.UpperBound`) turns the new
nodes' lower bound into ``(1 - phi) L + phi U``, and the returned tree marks the nodes the
blend closed. The rules are in :mod:`planners.search.rules`, the storage in
:mod:`planners.search.tree`.

As in mctx, the search is a few functions over preallocated arrays: :func:`search` starts
a :class:`_Run` (the tree, the random numbers, the counters), runs :func:`_trial` until
:func:`_stop_reason` says stop, and reads the result off the tree. The tree storage is
allocated once per planner (:meth:`TreeStorage.for_config`) and handed to every search,
which resets it and never grows it, so no allocation falls inside the timed loop. A trial
expands a node only if its expansion fits the storage and, at the slowest per-scenario
cost of this search's expansions of similar size, the budget. The bookkeeping on the
tree (children of an expansion, bound storage, backups, the descent) is one of two
interchangeable modules, picked once per search by the switch of :mod:`envs.backend`: the
compiled :mod:`planners.search._kernels` (``"numba"``, default) or the numpy reference
:mod:`planners.search._reference` (``"numpy"``); both build the same tree bit for bit.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from envs.backend import resolve_backend
from planners.model import BoundFn, BoundQuery, DespotModel, StepBatch, UpperBound, UpperBoundFn
from planners.search import _kernels, _reference
from planners.search.config import DespotConfig, SearchConstants, StopReason
from planners.search.policy import RootStep, search_policy
from planners.search.rules import closed_by_confidence, entropy, vertical_pruning_lower
from planners.search.tree import (
    NO_ACTION,
    NO_OBS_KEY,
    NO_PARENT,
    ROOT_INDEX,
    ROOT_WEIGHT,
    Counter,
    Descent,
    Expansion,
    TreeArrays,
    TreeStorage,
)

__all__ = ["SearchResult", "SearchStats", "bookkeeping", "root_settled", "search"]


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
        capacity_growths: times the tree storage grew during the search: always 0 (it is
            preallocated; a full storage stops the search with ``NODE_CAPACITY``).
        timed_out_in_trial: the budget ran out, or the next expansion would have overrun
            it, inside a trial (it was cut short).
        stop_reason: why the search stopped.
        pi_entropy: entropy of pi [nats], ``-sum pi log pi`` (log 3 = 1.0986: uniform).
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
    pi_entropy: float


@dataclass(frozen=True)
class SearchResult:
    """Outcome of one IS-DESPOT* search.

    Attributes:
        action: chosen action, argmax of the root Q lower bounds (ties: lowest index).
        pi: ``[A]`` planner policy, a softmax of the root Q lower bounds tempered by
            ``config.pi_rule`` (:mod:`planners.search.policy`), with a floor; sums to 1,
            every entry > 0.
        q_lower: ``[A]`` root Q lower bounds.
        q_std_error: ``[A]`` scenario-sampling standard error of ``q_lower[a] -
            q_lower[action]`` (0 at ``action``).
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
    q_std_error: np.ndarray
    q_upper: np.ndarray
    root_lower: float
    root_upper: float
    path_nodes: np.ndarray
    path_actions: np.ndarray
    tree: TreeArrays
    stats: SearchStats


def bookkeeping(backend: str | None = None) -> ModuleType:
    """The bookkeeping module of a backend (default: the switch of :mod:`envs.backend`):
    :mod:`planners.search._kernels` for ``"numba"``, :mod:`._reference` for ``"numpy"``."""
    return _kernels if resolve_backend(backend) == "numba" else _reference


class _ExpansionCost:
    """The slowest per-scenario cost [s] of this search's expansions, by node size.

    Node sizes n (scenarios) fall into power-of-two classes; the predicted cost of an
    expansion of n scenarios is n times the slowest per-scenario cost seen among nodes at
    least a quarter as large (the root, with all K, is always among them). Fixed costs per
    expansion make small nodes dear per scenario, so only similar sizes are compared.
    """

    def __init__(self) -> None:
        self.per_scenario: list[float] = []

    def add(self, n: int, seconds: float) -> None:
        i = max(n, 1).bit_length() - 1
        slots = self.per_scenario
        if len(slots) <= i:
            slots.extend([0.0] * (i + 1 - len(slots)))
        slots[i] = max(slots[i], seconds / max(n, 1))

    def predict(self, n: int) -> float:
        i = max(max(n, 1).bit_length() - 2, 0)
        return n * max(self.per_scenario[i:], default=0.0)


@dataclass
class _Run:
    """What one search carries between its functions (private to this module).

    Attributes:
        uniforms: ``[K, D, R]`` the scenarios' random numbers, drawn once per search.
        counts: ``[len(Counter)]`` int64 statistics counters the bookkeeping adds to.
        path: ``[D + 2]`` int64 rows of the current trial's path.
        cost: per-scenario expansion cost of this search, by node size.
        root_step: the root expansion's rewards and weights (for pi).
        out_of_time: an expansion was skipped because it would have overrun the budget.
        storage_full: an expansion was skipped because it might not fit the storage.
        clock: the search's clock [s] (:func:`search`'s ``clock``).
    """

    model: DespotModel
    lower_fn: BoundFn
    upper_fn: UpperBoundFn
    cfg: DespotConfig
    consts: SearchConstants
    ops: ModuleType
    t_start: float
    tree: TreeStorage
    uniforms: np.ndarray
    counts: np.ndarray = field(default_factory=lambda: np.zeros(len(Counter), dtype=np.int64))
    path: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cost: _ExpansionCost = field(default_factory=_ExpansionCost)
    root_step: RootStep | None = None
    nnet_s: float = 0.0
    bound_calls: int = 0
    expansions: int = 0
    timed_out_in_trial: bool = False
    out_of_time: bool = False
    storage_full: bool = False
    root_trials: int = 0  # consecutive trials that expanded nothing below the root
    clock: Callable[[], float] = time.perf_counter

    def over_budget(self, ahead_s: float = 0.0) -> bool:
        """The budget is spent, or would be after ``ahead_s`` more seconds."""
        return self.clock() - self.t_start + ahead_s >= self.cfg.time_budget_s

    def node_limit_reached(self) -> bool:
        limit = self.cfg.max_belief_nodes
        return limit is not None and self.tree.size >= limit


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


def _start(
    model: DespotModel,
    lower_bound: BoundFn,
    upper_bound: UpperBoundFn,
    config: DespotConfig,
    rng: np.random.Generator,
    t_start: float,
    storage: TreeStorage | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> _Run:
    """Sample the root's scenarios and their random numbers, store and bound the root
    (in ``storage``, reset; a new one sized by ``config`` if None); ``t_start`` is a
    reading of ``clock``."""
    num_actions = int(model.num_actions)
    if num_actions < 1:
        raise ValueError(f"model.num_actions must be >= 1, got {num_actions}")
    fallback_lower = float(model.fallback_lower)
    if not np.isfinite(fallback_lower):
        raise ValueError("model.fallback_lower must be finite")
    consts = SearchConstants.of(config, num_actions, fallback_lower)

    batch = model.sample_scenarios(config.num_scenarios, rng)
    states = np.asarray(batch.states)
    weights = np.asarray(batch.weights, dtype=np.float64)
    _check_root(states, weights)
    k = states.shape[0]
    weights = weights / weights.sum()
    # One random stream per scenario: the same numbers at a depth for every action.
    uniforms = rng.random((k, config.max_depth, int(model.num_random)))

    tree = TreeStorage.for_config(config, num_actions) if storage is None else storage
    if tree.num_actions != num_actions:
        raise ValueError(f"storage is for {tree.num_actions} actions, the model has {num_actions}")
    tree.reset(states)
    if not tree.has_room(1 + num_actions * k, k * (1 + num_actions)):
        raise ValueError(
            f"storage of {tree.capacity} nodes, {tree.entry_capacity} rows is too small for "
            f"the root's expansion of {k} scenarios (TreeStorage.for_config sizes it)"
        )
    tree.init_rows(ROOT_INDEX, 1)
    tree.state_buf[:k] = states
    tree.weight_buf[:k] = weights
    tree.sid_buf[:k] = np.arange(k)
    tree.entries = k
    tree.size = 1
    root = ROOT_INDEX
    tree.weight[root] = ROOT_WEIGHT
    tree.scen_start[root] = 0
    tree.scen_len[root] = k
    tree.penalty[root] = consts.lam

    run = _Run(
        model, lower_bound, upper_bound, config, consts, bookkeeping(), t_start, tree,
        uniforms, path=np.zeros(config.max_depth + 2, dtype=np.int64), clock=clock,
    )  # fmt: skip
    one = np.array([root], dtype=np.int64)
    _evaluate(
        run,
        Expansion(
            first_row=root,
            first_entry=0,
            order=np.arange(k),
            node_ids=one.copy(),
            parent_ids=np.array([NO_PARENT], dtype=np.int64),
            actions=np.array([NO_ACTION], dtype=np.int64),
            obs_keys=np.array([NO_OBS_KEY], dtype=np.int64),
            depth=np.zeros(1, dtype=np.int64),
            scenario_offsets=np.array([0, k], dtype=np.int64),
            node_of_scenario=np.zeros(k, dtype=np.int64),
            node_weights=np.ones(1),
        ),
    )
    return run


# --------------------------------------------------------------------------- bounds


def _read_only(arr: np.ndarray) -> np.ndarray:
    view = arr.view()
    view.flags.writeable = False
    return view


def _as_values(values: object, num_nodes: int, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(num_nodes, float(arr))
    if arr.shape != (num_nodes,):
        raise ValueError(f"{name} returned shape {arr.shape}, expected ({num_nodes},)")
    return arr


def _evaluate(run: _Run, new: Expansion) -> None:
    """Call the lower, then the upper bound callback once for the new nodes (the upper one
    sees the lower values); blend the lower bound where the upper one brought a
    confidence (vertical pruning); store the bounds."""
    t = run.tree
    m = new.num_nodes
    ents = slice(new.first_entry, new.first_entry + int(new.scenario_offsets[-1]))
    states = _read_only(t.state_buf[ents])
    weights = _read_only(t.weight_buf[ents])
    scenario_ids = _read_only(t.sid_buf[ents])

    def query(lower: np.ndarray | None) -> BoundQuery:
        return BoundQuery(
            states, weights, scenario_ids, new.node_of_scenario, new.scenario_offsets,
            new.node_ids, new.parent_ids, new.actions, new.obs_keys, new.depth,
            new.node_weights, lower,
        )  # fmt: skip

    t0 = run.clock()
    lower_raw = _as_values(run.lower_fn(query(None)), m, "lower_bound")
    out = run.upper_fn(query(_read_only(lower_raw)))
    phi = None
    if isinstance(out, UpperBound):
        upper_raw = _as_values(out.values, m, "upper_bound")
        phi = _as_values(out.confidence, m, "upper_bound's confidence")
        phi = np.clip(np.where(np.isfinite(phi), phi, 0.0), 0.0, 1.0)
    else:
        upper_raw = _as_values(out, m, "upper_bound")
    run.nnet_s += run.clock() - t0
    run.bound_calls += 1
    lower = lower_raw if phi is None else vertical_pruning_lower(lower_raw, upper_raw, phi)
    run.ops.store_bounds(t, new.first_row, m, lower, upper_raw, run.consts, run.counts)
    rows = slice(new.first_row, new.first_row + m)
    t.unblended_lower[rows] = lower_raw
    if phi is not None:  # a new row's confidence is 0
        t.confidence[rows] = phi


# --------------------------------------------------------------------------- expansion


def _step_arrays(
    out: StepBatch, states_shape: tuple[int, ...], n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The model's step arrays with their shapes checked (a wrong shape is a model bug).

    Returns (next_states, rewards [n], terminal [n], obs_keys [n], p/q factors [n] or
    None); the values of rewards and factors are checked by the bookkeeping.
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
            if not np.all(np.isfinite(rewards)):  # the value checks test rewards first
                raise ValueError("step: rewards must be finite")
            raise ValueError("step: importance must be [n], finite and non-negative")
    return next_states, rewards, terminal, obs, ratio


def _expand(run: _Run, b: int) -> None:
    """Step all scenarios of node b under all A actions; create and bound the children,
    then back b's Q values up from them."""
    t, ops, c = run.tree, run.ops, run.consts
    states, actions, uniforms = ops.step_inputs(t, b, run.uniforms, c)
    out: StepBatch = run.model.step(states, actions, uniforms, int(t.depth[b]))
    next_states, rewards, terminal, obs, ratio = _step_arrays(out, states.shape, actions.shape[0])
    new = ops.expand_children(t, b, rewards, terminal, obs, ratio, c)
    if b == ROOT_INDEX:
        run.root_step = RootStep.of(t, rewards, ratio, c.normalize)
    run.expansions += 1
    if new is not None:
        total = new.order.shape[0]
        dst = t.state_buf[new.first_entry : new.first_entry + total]
        if next_states.dtype == dst.dtype:
            np.take(next_states, new.order, axis=0, out=dst, mode="clip")
        else:
            dst[...] = next_states[new.order]
        _evaluate(run, new)
    ops.update_node(t, b, c, run.counts)


# --------------------------------------------------------------------------- trials


def _trial(run: _Run) -> tuple[int, bool]:
    """Run one trial; return (depth where it ended, whether it changed the tree).

    The descent and the backup are the bookkeeping's; the budget, the node limit and the
    expansions (model and callbacks) are here.
    """
    t, ops, c = run.tree, run.ops, run.consts
    path = run.path
    path[0] = ROOT_INDEX
    cur, plen = ROOT_INDEX, 1
    fresh = changed = deep = False
    while True:
        code, cur, plen = ops.descend(t, cur, plen, fresh, path, c)
        if code == Descent.TRIAL_END:
            break
        # The root is always expanded, so every search has Q values to act on.
        n = int(t.scen_len[cur])
        if cur != ROOT_INDEX:
            if run.over_budget(run.cost.predict(n)):
                run.timed_out_in_trial = run.out_of_time = True
                break
            if run.node_limit_reached():
                break
            if not t.has_room(c.num_actions * n, c.num_actions * n):
                run.storage_full = True
                break
        t0 = run.clock()
        _expand(run, cur)
        run.cost.add(n, run.clock() - t0)
        changed = fresh = True
        deep = deep or cur != ROOT_INDEX
    run.root_trials = 0 if deep else run.root_trials + 1
    blocked = ops.backup_path(t, path, plen, c, run.counts)
    return int(t.depth[cur]), changed or blocked


def root_settled(t: TreeStorage) -> bool:
    """Whether the root's best action (argmax Q lower) has a Q lower bound at least every
    other action's Q upper bound (an unexpanded root is not settled)."""
    if not t.expanded[ROOT_INDEX]:
        return False
    ql, qu = t.q_lower[ROOT_INDEX], t.q_upper[ROOT_INDEX]
    best = int(np.argmax(ql))
    others = np.delete(qu, best)
    return bool(others.size == 0 or ql[best] >= others.max())


def _stop_reason(run: _Run, trials: int, last_changed: bool) -> StopReason | None:
    t, cfg = run.tree, run.cfg
    if t.upper[ROOT_INDEX] - t.lower[ROOT_INDEX] <= cfg.target_gap:
        return StopReason.TARGET_GAP
    if cfg.stop_when_settled and root_settled(t):
        return StopReason.SETTLED
    if cfg.max_trials is not None and trials >= cfg.max_trials:
        return StopReason.MAX_TRIALS
    if run.node_limit_reached():
        return StopReason.NODE_LIMIT
    if run.storage_full:
        return StopReason.NODE_CAPACITY
    if run.out_of_time or run.over_budget():
        return StopReason.TIME_BUDGET
    root_rule = cfg.stop_after_root_trials
    if root_rule is not None and run.root_trials >= root_rule:
        return StopReason.ROOT_TRIALS
    # With HyLEAP's rule on, a root trial that changed nothing counts toward it instead.
    if not last_changed and (root_rule is None or run.root_trials == 0):
        return StopReason.STALLED
    return None


def _closed_nodes(t: TreeStorage, c: SearchConstants) -> tuple[np.ndarray, np.ndarray]:
    """``[n]`` flags of the finished tree's unexpanded nodes below the root and above the
    depth cap: ``pruned``, a closed gap (``U - L <= prune_gap``: a trial ends there), and
    ``closed_by_confidence``, closed by the confidence blend with the final root gap
    (:func:`~planners.search.rules.closed_by_confidence`)."""
    n = t.size
    depth = t.depth[:n]
    leaf = ~t.expanded[:n] & (depth > 0) & (depth < c.max_depth)
    upper = t.upper[:n]
    gap = upper - t.lower[:n]
    root_gap = float(t.upper[ROOT_INDEX] - t.lower[ROOT_INDEX])
    closed = closed_by_confidence(
        gap, upper - t.unblended_lower[:n], t.confidence[:n], t.weight[:n], depth,
        root_gap, ROOT_WEIGHT, c.xi, c.gamma,
    )  # fmt: skip
    return leaf & (gap <= c.prune_gap), leaf & closed


def _greedy_path(t: TreeStorage) -> tuple[np.ndarray, np.ndarray]:
    """From the root: the argmax-Q-lower action, then its heaviest observation child."""
    nodes = [ROOT_INDEX]
    actions: list[int] = []
    cur = ROOT_INDEX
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
    upper_bound: UpperBoundFn,
    config: DespotConfig,
    rng: np.random.Generator,
    storage: TreeStorage | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> SearchResult:
    """Run one IS-DESPOT* search from the model's current belief.

    Args:
        model: the POMDP (scenario sampling and batched steps).
        lower_bound: callback ``lower_bound(query) -> [m]`` for the m new nodes of one
            expansion (called first; ``query.lower`` is None): L_tr.
        upper_bound: callback ``upper_bound(query) -> [m]``, or an
            :class:`~planners.model.UpperBound` of values and confidences phi, which
            switches vertical pruning on for these nodes: their lower bound becomes
            ``(1 - phi) L + phi U`` (:func:`~planners.search.rules.vertical_pruning_lower`).
            ``query.lower`` holds the lower callback's values for the same nodes.
        config: search parameters.
        rng: generator for the scenarios and their random streams; the same seed,
            model and ``max_trials`` (with a budget that does not bind) give the same tree,
            on either backend.
        storage: the planner's tree storage (:meth:`TreeStorage.for_config`), reset and
            reused; None allocates one for this search. The returned tree is a copy.
        clock: what the budget, PT and NNET are read from [s]; tests pass a controlled
            clock to check the budget rule exactly.

    Returns:
        The chosen action, pi, root bounds, greedy path, the tree and the statistics.

    Raises:
        ValueError: the belief gives 0 scenarios or only zero weights, or the model or a
            callback returns arrays of the wrong shape, or non-finite rewards/importance,
            or ``storage`` does not fit the model (actions) or the root's expansion.
    """
    if not (config.pause_gc and gc.isenabled()):
        return _search(model, lower_bound, upper_bound, config, rng, storage, clock)
    # A full collection of a large process (measured: 116-149 ms in a loaded test run)
    # must not fall inside the budget; the search's own objects are freed by refcount.
    gc.disable()
    try:
        return _search(model, lower_bound, upper_bound, config, rng, storage, clock)
    finally:
        gc.enable()


def _search(
    model: DespotModel,
    lower_bound: BoundFn,
    upper_bound: UpperBoundFn,
    config: DespotConfig,
    rng: np.random.Generator,
    storage: TreeStorage | None,
    clock: Callable[[], float],
) -> SearchResult:
    t_start = clock()
    run = _start(model, lower_bound, upper_bound, config, rng, t_start, storage, clock)
    trials = 0
    depths: list[int] = []
    reason: StopReason | None = None
    while reason is None:
        depth, changed = _trial(run)
        trials += 1
        depths.append(depth)
        reason = _stop_reason(run, trials, changed)
    elapsed_ms = (clock() - t_start) * 1e3

    t = run.tree
    root = ROOT_INDEX
    q_lower = t.q_lower[root].copy()
    q_upper = t.q_upper[root].copy()
    pi, q_std_error = search_policy(config, q_lower, t, run.root_step)
    path_nodes, path_actions = _greedy_path(t)
    bnn = t.size
    action_nodes = run.expansions * run.consts.num_actions
    counts = run.counts
    stats = SearchStats(
        pt_ms=elapsed_ms,
        ptn=trials,
        ptd=float(np.mean(depths)),
        bnn=bnn,
        obf=(bnn - 1) / action_nodes if action_nodes else 0.0,
        nnet_ms=run.nnet_s * 1e3,
        num_expansions=run.expansions,
        num_bound_calls=run.bound_calls,
        lower_fallbacks=int(counts[Counter.LOWER_FALLBACKS]),
        upper_fallbacks=int(counts[Counter.UPPER_FALLBACKS]),
        bound_clips=int(counts[Counter.CLIPS]),
        blocked_nodes=int(counts[Counter.BLOCKED]),
        capacity_growths=t.growths,
        timed_out_in_trial=run.timed_out_in_trial,
        stop_reason=reason,
        pi_entropy=entropy(pi),
    )
    return SearchResult(
        action=int(np.argmax(q_lower)),
        pi=pi,
        q_lower=q_lower,
        q_std_error=q_std_error,
        q_upper=q_upper,
        root_lower=float(t.lower[root]),
        root_upper=float(t.upper[root]),
        path_nodes=path_nodes,
        path_actions=path_actions,
        tree=t.trimmed(*_closed_nodes(t, run.consts)),
        stats=stats,
    )
