"""Compiled (numba) bookkeeping of IS-DESPOT*: the ``"numba"`` twin of :mod:`._reference`.

The search spends most of its time outside the model when every expansion, backup and
descent is a handful of small numpy calls. These kernels do that bookkeeping on the tree's
blocks directly (:class:`~planners.search.tree.TreeStorage`): grouping one expansion's
stepped scenarios into children (with the IS-DESPOT weight update and the action rewards),
storing the callbacks' bounds of new nodes (the gap closed at the depth cap), the Q-bound
backup of a node (with R-DESPOT's lambda and blocking), backing up a trial path and
descending the tree by upper-bound action and WEU child. They are model-agnostic: arrays
in, arrays out; no model or callback is called here.

The public functions (``step_inputs``, ``expand_children``, ``store_bounds``,
``update_node``, ``backup_path``, ``descend``) take the tree and the search's
:class:`~planners.search.config.SearchConstants`, with the same signatures and results as
those of :mod:`planners.search._reference`; the loop picks one module by
:func:`envs.backend.get_backend`. Every kernel computes bit for bit what the reference
computes (``tests/planners/test_despot_kernels.py`` holds them equal, tree for tree): sums
follow numpy's summation order (:mod:`planners.search._numpy_order`),
``bincount``'s sequential accumulation and Python's ``max``/``min`` tie rules, and powers of
gamma come from the tables of ``SearchConstants``, built with the reference's operations.

Block rows are the IntEnums of :mod:`planners.search.tree`, read here as plain ints
(``F_*`` = :class:`NodeFloat`, ``I_*`` = :class:`NodeInt`, ``B_*`` = :class:`NodeBool`,
``Q_*`` = :class:`ActionFloat`, ``QI_*`` = :class:`ActionInt`, ``C_*`` = :class:`Counter`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from planners.search._numpy_order import numpy_reduceat_sum, numpy_sum, sort_segment_by_key
from planners.search.config import SearchConstants
from planners.search.rules import CLIP_TOLERANCE
from planners.search.tree import (
    NO_ACTION,
    NO_CHILDREN,
    NO_OBS_KEY,
    NO_PARENT,
    ROOT_INDEX,
    ActionFloat,
    ActionInt,
    Counter,
    Descent,
    Expansion,
    NodeBool,
    NodeFloat,
    NodeInt,
    QueryRow,
    TreeStorage,
)

__all__ = [
    "backup_path",
    "descend",
    "expand_children",
    "step_inputs",
    "store_bounds",
    "update_node",
]

# numba freezes global ints as constants: the block rows, by name.
F_WEIGHT, F_LOWER, F_UPPER = int(NodeFloat.WEIGHT), int(NodeFloat.LOWER), int(NodeFloat.UPPER)
F_UTIL_UPPER, F_PENALTY = int(NodeFloat.UTIL_UPPER), int(NodeFloat.PENALTY)
F_DEFAULT_LOWER, F_INITIAL_UPPER = int(NodeFloat.DEFAULT_LOWER), int(NodeFloat.INITIAL_UPPER)
I_PARENT, I_ACTION, I_OBS_KEY = int(NodeInt.PARENT), int(NodeInt.ACTION), int(NodeInt.OBS_KEY)
I_DEPTH, I_VISITS = int(NodeInt.DEPTH), int(NodeInt.VISITS)
I_SCEN_START, I_SCEN_LEN = int(NodeInt.SCEN_START), int(NodeInt.SCEN_LEN)
I_CHILD_START, I_CHILD_END = int(NodeInt.CHILD_START), int(NodeInt.CHILD_END)
B_BLOCKED, B_EXPANDED = int(NodeBool.BLOCKED), int(NodeBool.EXPANDED)
Q_LOWER, Q_UPPER, Q_REWARD = (
    int(ActionFloat.Q_LOWER), int(ActionFloat.Q_UPPER), int(ActionFloat.Q_REWARD),
)  # fmt: skip
QI_CSTART, QI_CEND = int(ActionInt.CHILD_START), int(ActionInt.CHILD_END)
C_LOWER_FALLBACKS, C_UPPER_FALLBACKS = int(Counter.LOWER_FALLBACKS), int(Counter.UPPER_FALLBACKS)
C_CLIPS, C_BLOCKED = int(Counter.CLIPS), int(Counter.BLOCKED)
ROOT = ROOT_INDEX
NO_KIDS, NO_PAR, NO_ACT, NO_OBS = NO_CHILDREN, NO_PARENT, NO_ACTION, NO_OBS_KEY
R_NODE_ID, R_PARENT, R_ACTION = int(QueryRow.NODE_ID), int(QueryRow.PARENT), int(QueryRow.ACTION)
R_OBS_KEY, R_DEPTH = int(QueryRow.OBS_KEY), int(QueryRow.DEPTH)
TRIAL_END, NEED_EXPANSION = int(Descent.TRIAL_END), int(Descent.NEED_EXPANSION)

# Return codes of _expand_children.
EXPANDED = 0
NEED_CAPACITY = 1
BAD_REWARDS = 2
BAD_IMPORTANCE = 3

_OPTS = {"cache": True, "error_model": "numpy"}
NUM_QUERY_ROWS = len(QueryRow)


# --------------------------------------------------------------------------- expansion


@njit(**_OPTS)
def _step_inputs(sid_buf, s0, n, depth, uniforms, num_actions):
    """Actions ``[A*n]`` (action-major) and uniforms ``[A*n, R]`` of one expansion."""
    total = num_actions * n
    acts = np.empty(total, np.int64)
    nr = uniforms.shape[2]
    unif = np.empty((total, nr))
    for a in range(num_actions):
        for i in range(n):
            r = a * n + i
            acts[r] = a
            sid = sid_buf[s0 + i]
            for k in range(nr):
                unif[r, k] = uniforms[sid, depth, k]
    return acts, unif


def step_inputs(
    tree: TreeStorage, b: int, uniforms: np.ndarray, c: SearchConstants
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model's inputs to expand node b: every scenario under every action.

    Args:
        uniforms: ``[K, D, R]`` the search's random numbers.

    Returns:
        ``(states [A*n, ...], actions [A*n] int64, uniforms [A*n, R])``, action-major.
    """
    t = tree
    s0, n = int(t.scen_start[b]), int(t.scen_len[b])
    acts, unif = _step_inputs(t.sid_buf, s0, n, int(t.depth[b]), uniforms, c.num_actions)
    return np.concatenate([t.state_buf[s0 : s0 + n]] * c.num_actions), acts, unif


@njit(**_OPTS)
def _init_row(row, fl, it, bl, qf, qi):
    """The defaults of a new node in row ``row`` (``TreeStorage.init_rows``)."""
    for k in range(fl.shape[0]):
        fl[k, row] = 0.0
    for k in range(it.shape[0]):
        it[k, row] = 0
    for k in range(bl.shape[0]):
        bl[k, row] = False
    for k in range(qf.shape[0]):
        for a in range(qf.shape[2]):
            qf[k, row, a] = 0.0
    for k in range(qi.shape[0]):
        for a in range(qi.shape[2]):
            qi[k, row, a] = 0
    it[I_PARENT, row] = NO_PAR
    it[I_ACTION, row] = NO_ACT
    it[I_OBS_KEY, row] = NO_OBS
    it[I_CHILD_START, row] = NO_KIDS
    it[I_CHILD_END, row] = NO_KIDS


@njit(**_OPTS)
def _expand_children(
    b, fl, it, bl, qf, qi, weight_buf, sid_buf, size, entries,
    rewards, terminal, obs, ratio, has_ratio, num_actions, normalize, lam, penalty_pow,
):  # fmt: skip
    """Group one expansion's ``A*n`` stepped rows (action-major) into the children of b.

    Computes the IS-DESPOT weights (``rules.propagate_weights``), the action rewards
    ``q_reward[b]``, keeps the non-terminal rows of positive weight sorted by (action,
    observation key) and writes the children's rows (parent, action, key, depth, weight,
    scenario slice, lambda penalty) and entries (weights, root scenario ids) into the tree,
    marks b expanded and sets its child ranges. Every field of a new row is written
    (``_init_row``), since the storage is reused without clearing.

    Returns:
        ``(code, m, total, order, query, offsets, node_of_scenario, node_weights)``: code
        ``EXPANDED``, or ``NEED_CAPACITY`` (nothing written: m nodes and total entries
        do not fit), ``BAD_REWARDS`` / ``BAD_IMPORTANCE`` (a model error); ``query``
        ``[QueryRow, m]`` the new nodes' ids, parents, actions, keys and depths; the other
        arrays as in :class:`~planners.search.tree.Expansion`.

    One kernel on purpose: it is bit-exact with the numpy reference
    (``_reference.expand_children``, held equal by tests/planners/test_despot_kernels.py)
    phase by phase, weights, rewards, the sort, the row writes, and runs once per expansion
    on arrays a split would hand from phase to phase (a reference-count pair each in numba).
    """
    na = num_actions
    s0 = it[I_SCEN_START, b]
    n = it[I_SCEN_LEN, b]
    depth = it[I_DEPTH, b]
    w_b = fl[F_WEIGHT, b]
    rows = na * n
    ei = np.empty(0, np.int64)
    eq = np.empty((NUM_QUERY_ROWS, 0), np.int64)
    ef = np.empty(0)
    for r in range(rows):
        if not np.isfinite(rewards[r]):
            return BAD_REWARDS, 0, 0, ei, eq, ei, ei, ef
    if has_ratio:
        for r in range(rows):
            if not np.isfinite(ratio[r]) or ratio[r] < 0:
                return BAD_IMPORTANCE, 0, 0, ei, eq, ei, ei, ef

    # propagate_weights: raw = w * importance, renormalised per action to the parent.
    w_new = np.empty(rows)
    for a in range(na):
        for i in range(n):
            w = weight_buf[s0 + i]
            w_new[a * n + i] = w * ratio[a * n + i] if has_ratio else w * 1.0
    if normalize:
        w_sum = numpy_sum(weight_buf, s0, n)
        for a in range(na):
            s = numpy_sum(w_new, a * n, n)
            scale = w_sum / s if s > 0 else 0.0
            for r in range(a * n, a * n + n):
                w_new[r] = w_new[r] * scale

    # Kept rows, action-major, each action's rows stably sorted by observation key.
    order = np.empty(rows, np.int64)
    total = 0
    for a in range(na):
        lo = total
        for r in range(a * n, a * n + n):
            if not terminal[r] and w_new[r] > 0:
                order[total] = r
                total += 1
        sort_segment_by_key(order, lo, total, obs)
    order = order[:total]
    starts = np.empty(total + 1, np.int64)
    m = 0
    for j in range(total):
        r = order[j]
        if j == 0 or r // n != order[j - 1] // n or obs[r] != obs[order[j - 1]]:
            starts[m] = j
            m += 1
    starts[m] = total
    first_row = size
    e0 = entries
    if m > 0 and (first_row + m > fl.shape[1] or e0 + total > weight_buf.shape[0]):
        return NEED_CAPACITY, m, total, ei, eq, ei, ei, ef

    # Rewards carry the post-transition weight.
    wr = np.empty(rows)
    for r in range(rows):
        wr[r] = w_new[r] * rewards[r]
    for a in range(na):
        qf[Q_REWARD, b, a] = numpy_sum(wr, a * n, n) / w_b
    bl[B_EXPANDED, b] = True
    it[I_CHILD_START, b] = first_row
    it[I_CHILD_END, b] = first_row + m
    if m == 0:
        for a in range(na):
            qi[QI_CSTART, b, a] = first_row
            qi[QI_CEND, b, a] = first_row
        return EXPANDED, 0, 0, order, eq, ei, ei, ef

    for j in range(total):
        r = order[j]
        weight_buf[e0 + j] = w_new[r]
        sid_buf[e0 + j] = sid_buf[s0 + r % n]
    query = np.empty((NUM_QUERY_ROWS, m), np.int64)
    offsets = np.empty(m + 1, np.int64)
    node_of = np.empty(total, np.int64)
    node_w = np.empty(m)
    child_depth = depth + 1
    for c in range(m):
        row = first_row + c
        _init_row(row, fl, it, bl, qf, qi)
        j0 = starts[c]
        j1 = starts[c + 1]
        r0 = order[j0]
        act = r0 // n
        cw = numpy_reduceat_sum(weight_buf, e0 + j0, j1 - j0)
        it[I_PARENT, row] = b
        it[I_ACTION, row] = act
        it[I_OBS_KEY, row] = obs[r0]
        it[I_DEPTH, row] = child_depth
        fl[F_WEIGHT, row] = cw
        it[I_SCEN_START, row] = e0 + j0
        it[I_SCEN_LEN, row] = j1 - j0
        # lambda in local units: DESPOT charges lambda per node in global units.
        fl[F_PENALTY, row] = lam / (cw * penalty_pow[child_depth])
        query[R_NODE_ID, c] = row
        query[R_PARENT, c] = b
        query[R_ACTION, c] = act
        query[R_OBS_KEY, c] = obs[r0]
        query[R_DEPTH, c] = child_depth
        offsets[c] = j0
        node_w[c] = cw
        for j in range(j0, j1):
            node_of[j] = c
    offsets[m] = total
    # q_cstart / q_cend: searchsorted of the children's actions (left / right).
    c = 0
    for a in range(na):
        while c < m and it[I_ACTION, first_row + c] < a:
            c += 1
        qi[QI_CSTART, b, a] = first_row + c
        e = c
        while e < m and it[I_ACTION, first_row + e] <= a:
            e += 1
        qi[QI_CEND, b, a] = first_row + e
    return EXPANDED, m, total, order, query, offsets, node_of, node_w


def expand_children(
    tree: TreeStorage,
    b: int,
    rewards: np.ndarray,
    terminal: np.ndarray,
    obs: np.ndarray,
    ratio: np.ndarray | None,
    c: SearchConstants,
) -> Expansion | None:
    """Store the children of node b from its stepped scenarios (``A*n`` rows,
    action-major) and mark b expanded; the reference is
    :func:`planners.search._reference.expand_children`.

    Args:
        rewards: ``[A*n]`` float; terminal ``[A*n]`` bool; obs ``[A*n]`` int64 keys;
            ratio ``[A*n]`` p/q factors or None (all ones).

    Returns:
        The new nodes (their scenario states are not copied yet), or None when every
        scenario ended.

    Raises:
        ValueError: non-finite rewards, or negative or non-finite importance factors.
    """
    t = tree
    has_ratio = ratio is not None
    out = _expand_children(
        b, t.node_float, t.node_int, t.node_bool, t.action_float, t.action_int,
        t.weight_buf, t.sid_buf, t.size, t.entries, rewards, terminal, obs,
        ratio if has_ratio else rewards, has_ratio, c.num_actions, c.normalize, c.lam,
        c.penalty_pow,
    )  # fmt: skip
    code, m, total = out[0], out[1], out[2]
    if code == NEED_CAPACITY:  # the loop checks room before stepping; a bug otherwise
        raise RuntimeError(f"tree storage full: {m} nodes, {total} rows do not fit")
    if code == BAD_REWARDS:
        raise ValueError("step: rewards must be finite")
    if code == BAD_IMPORTANCE:
        raise ValueError("step: importance must be [n], finite and non-negative")
    if m == 0:
        return None
    first_row, first_entry = t.size, t.entries
    t.size = first_row + m
    t.entries = first_entry + total
    order, query, offsets, node_of, node_w = out[3:]
    return Expansion(
        first_row, first_entry, order, query[R_NODE_ID], query[R_PARENT], query[R_ACTION],
        query[R_OBS_KEY], query[R_DEPTH], offsets, node_of, node_w,
    )  # fmt: skip


# --------------------------------------------------------------------------- bounds


@njit(**_OPTS)
def _real_violation(lower, upper):
    """U < L by more than floating-point noise (``rules.real_violation``)."""
    return lower - upper > CLIP_TOLERANCE * max(1.0, abs(lower))


@njit(**_OPTS)
def _store_bounds(
    fl, it, bl, first_row, m, lower_raw, upper_raw, fallback_lower, lam, close_at, counts
):
    """``close_at``: the depth at which U := L (a depth no node reaches: off)."""
    for j in range(m):
        row = first_row + j
        lo = lower_raw[j]
        if not np.isfinite(lo):
            lo = fallback_lower
            counts[C_LOWER_FALLBACKS] += 1
        up = upper_raw[j]
        if not np.isfinite(up):
            up = lo
            counts[C_UPPER_FALLBACKS] += 1
        if _real_violation(lo, up):
            counts[C_CLIPS] += 1
        up = max(up, lo)  # np.maximum; both finite here
        fl[F_LOWER, row] = lo
        fl[F_DEFAULT_LOWER, row] = lo
        fl[F_UPPER, row] = up
        fl[F_UTIL_UPPER, row] = up
        fl[F_INITIAL_UPPER, row] = up
        if lam > 0 and first_row > ROOT and up - fl[F_PENALTY, row] <= lo:
            fl[F_UPPER, row] = lo
            fl[F_UTIL_UPPER, row] = lo
            bl[B_BLOCKED, row] = True
            counts[C_BLOCKED] += 1
        if it[I_DEPTH, row] >= close_at:
            fl[F_UPPER, row] = fl[F_LOWER, row]


def store_bounds(
    tree: TreeStorage,
    first_row: int,
    m: int,
    lower_raw: np.ndarray,
    upper_raw: np.ndarray,
    c: SearchConstants,
    counts: np.ndarray,
) -> None:
    """Store the callbacks' bounds ``[m]`` of nodes first_row..first_row+m-1: non-finite
    lower -> the fallback, non-finite upper -> the lower, U raised to L (counted where it
    is a real violation), and a non-root node that cannot pay one lambda penalty blocked
    at birth; then a node at the depth cap gets U := L (DESPOT's ``InitBounds``).
    ``counts``: the :class:`~planners.search.tree.Counter` array."""
    close_at = c.max_depth if c.close_at_cap else np.iinfo(np.int64).max
    _store_bounds(
        tree.node_float, tree.node_int, tree.node_bool, first_row, m, lower_raw, upper_raw,
        c.fallback_lower, c.lam, close_at, counts,
    )  # fmt: skip


# --------------------------------------------------------------------------- backup


@njit(**_OPTS)
def _update_node(b, fl, it, qf, gamma, lam, counts):
    na = qf.shape[2]
    cs = it[I_CHILD_START, b]
    ce = it[I_CHILD_END, b]
    w_b = fl[F_WEIGHT, b]
    lo = np.zeros(na)
    up = np.zeros(na)
    ut = np.zeros(na)
    for c in range(cs, ce):
        a = it[I_ACTION, c]
        frac = fl[F_WEIGHT, c] / w_b
        lo[a] += frac * fl[F_LOWER, c]
        up[a] += frac * fl[F_UPPER, c]
        if lam > 0:
            ut[a] += frac * fl[F_UTIL_UPPER, c]
    pen = fl[F_PENALTY, b]
    q_lo_max = 0.0
    q_up_max = 0.0
    q_ut_max = 0.0
    for a in range(na):
        reward = qf[Q_REWARD, b, a]
        base = reward - pen
        if ce == cs:
            ql = base + 0.0
            qu = base + 0.0
            qt = reward + 0.0
        else:
            ql = base + gamma * lo[a]
            qu = base + gamma * up[a]
            qt = reward + gamma * ut[a]
        qf[Q_LOWER, b, a] = ql
        qf[Q_UPPER, b, a] = qu
        if a == 0 or ql > q_lo_max:
            q_lo_max = ql
        if a == 0 or qu > q_up_max:
            q_up_max = qu
        if a == 0 or qt > q_ut_max:
            q_ut_max = qt
    # Python's max(x, y) / min(x, y) keep x on ties.
    lower = fl[F_LOWER, b]
    if q_lo_max > lower:
        lower = q_lo_max
    backed_up = q_up_max
    if lam > 0:
        # The regularised policy may stop at b and use the default policy.
        if fl[F_DEFAULT_LOWER, b] > backed_up:
            backed_up = fl[F_DEFAULT_LOWER, b]
        if q_ut_max < fl[F_UTIL_UPPER, b]:
            fl[F_UTIL_UPPER, b] = q_ut_max
    upper = fl[F_UPPER, b]
    if backed_up < upper:
        upper = backed_up
    if upper < lower:
        if _real_violation(lower, upper):
            counts[C_CLIPS] += 1
        upper = lower
    fl[F_LOWER, b] = lower
    fl[F_UPPER, b] = upper


def update_node(tree: TreeStorage, b: int, c: SearchConstants, counts: np.ndarray) -> None:
    """Recompute the Q bounds of expanded node b from its children; tighten L(b), U(b)."""
    _update_node(b, tree.node_float, tree.node_int, tree.action_float, c.gamma, c.lam, counts)


@njit(**_OPTS)
def _backup_path(path, plen, fl, it, bl, qf, gamma, lam, counts):
    any_blocked = False
    for k in range(plen - 1, -1, -1):
        b = path[k]
        if bl[B_EXPANDED, b] and not bl[B_BLOCKED, b]:
            _update_node(b, fl, it, qf, gamma, lam, counts)
        if (
            lam > 0
            and b != ROOT
            and not bl[B_BLOCKED, b]
            and fl[F_UTIL_UPPER, b] - fl[F_PENALTY, b] <= fl[F_DEFAULT_LOWER, b]
        ):
            d = fl[F_DEFAULT_LOWER, b]
            fl[F_LOWER, b] = d
            fl[F_UPPER, b] = d
            fl[F_UTIL_UPPER, b] = d
            bl[B_BLOCKED, b] = True
            counts[C_BLOCKED] += 1
            any_blocked = True
    for k in range(plen):
        it[I_VISITS, path[k]] += 1
    return any_blocked


def backup_path(
    tree: TreeStorage, path: np.ndarray, plen: int, c: SearchConstants, counts: np.ndarray
) -> bool:
    """Back the bounds up along ``path[:plen]`` (leaf to root), blocking nodes that cannot
    beat their default value, then count the visits; True if a node got blocked."""
    t = tree
    blocked = _backup_path(
        path, plen, t.node_float, t.node_int, t.node_bool, t.action_float, c.gamma, c.lam,
        counts,
    )  # fmt: skip
    return bool(blocked)


# --------------------------------------------------------------------------- trials


@njit(**_OPTS)
def _weu_child(r0, r1, fl, it, xi, weu_pow):
    """``(row, value)`` of the highest-WEU node among rows r0..r1-1 (first on ties), with
    WEU as ``rules.weu`` computes it (root weight 1; ``weu_pow[d]`` = numpy's
    ``discount ** d``)."""
    root_gap = fl[F_UPPER, ROOT] - fl[F_LOWER, ROOT]
    excess = xi * root_gap
    best = r0
    best_v = 0.0
    for c in range(r0, r1):
        gap = fl[F_UPPER, c] - fl[F_LOWER, c]
        v = (fl[F_WEIGHT, c] / 1.0) * (weu_pow[it[I_DEPTH, c]] * gap - excess)
        if c == r0 or v > best_v:
            best = c
            best_v = v
    return best, best_v


@njit(**_OPTS)
def _descend(cur, plen, fresh, path, fl, it, bl, qf, qi, max_depth, prune_gap, xi, weu_pow):
    na = qf.shape[2]
    while True:
        if not fresh:
            if bl[B_EXPANDED, cur] or cur != ROOT:
                gap = fl[F_UPPER, cur] - fl[F_LOWER, cur]
                if it[I_DEPTH, cur] >= max_depth or bl[B_BLOCKED, cur] or gap <= prune_gap:
                    return TRIAL_END, cur, plen
            if not bl[B_EXPANDED, cur]:
                return NEED_EXPANSION, cur, plen
        fresh = False
        a = 0
        best = qf[Q_UPPER, cur, 0]
        for k in range(1, na):
            if qf[Q_UPPER, cur, k] > best:
                best = qf[Q_UPPER, cur, k]
                a = k
        r0 = qi[QI_CSTART, cur, a]
        r1 = qi[QI_CEND, cur, a]
        if r1 == r0:
            return TRIAL_END, cur, plen  # every scenario terminated under the best action
        cur, value = _weu_child(r0, r1, fl, it, xi, weu_pow)
        path[plen] = cur
        plen += 1
        if value <= 0.0:
            return TRIAL_END, cur, plen


def descend(
    tree: TreeStorage, cur: int, plen: int, fresh: bool, path: np.ndarray, c: SearchConstants
) -> tuple[int, int, int]:
    """Continue a trial from node ``cur`` (the last of ``path[:plen]``).

    Stop at the depth cap, a blocked node or a closed gap; otherwise take the action of
    highest Q upper bound and its child of highest WEU, and stop after a child whose WEU
    is not positive. ``fresh``: cur was just expanded (skip the stop tests).

    Returns:
        ``(code, cur, plen)`` with code a :class:`~planners.search.tree.Descent`:
        ``TRIAL_END``, or ``NEED_EXPANSION`` of ``cur`` (the caller checks the budget and
        the node limit, expands and calls again with ``fresh``).
    """
    t = tree
    code, cur, plen = _descend(
        cur, plen, fresh, path, t.node_float, t.node_int, t.node_bool, t.action_float,
        t.action_int, c.max_depth, c.prune_gap, c.xi, c.weu_pow,
    )  # fmt: skip
    return int(code), int(cur), int(plen)
