"""Compiled (numba) bookkeeping of the generic IS-DESPOT* search (``planners.despot``).

The search spends most of its time outside the model when every expansion, backup and
descent is a handful of small numpy calls. These kernels do that bookkeeping on the tree's
arrays directly: grouping one expansion's stepped scenarios into children (with the
IS-DESPOT weight update and the action rewards), storing the callbacks' bounds of new
nodes, the Q-bound backup of a node (with R-DESPOT's lambda and blocking), backing up a
trial path and descending the tree by upper-bound action and WEU child.

They are model-agnostic: arrays in, arrays out, no model or callback is called here. Every
kernel computes bit for bit what the readable numpy/Python reference in ``planners.despot``
computes (``weu``, ``is_blocked``, ``propagate_weights`` and ``_Search``'s reference
methods; ``tests/planners/test_despot_kernels.py`` holds them equal): sums follow numpy's
summation order (:func:`numpy_sum`, :func:`numpy_reduceat_sum`), ``bincount``'s sequential
accumulation and Python's ``max``/``min`` tie rules, and powers of gamma come from tables
the caller builds with the same numpy or Python operation as the reference.

Tree layout (the ``_Tree`` of ``planners.despot``): node fields are rows of three blocks,
``fl`` ``[NUM_F, cap]`` float64, ``it`` ``[NUM_I, cap]`` int64 and ``bl`` ``[NUM_B, cap]``
bool, indexed by the ``F_*``, ``I_*`` and ``B_*`` constants; per-(node, action) fields are
``qf`` ``[NUM_QF, cap, A]`` float64 and ``qi`` ``[NUM_QI, cap, A]`` int64. Statistics
counters are an int64 array indexed by ``C_*``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Float node fields (rows of ``fl``).
(
    F_WEIGHT,
    F_LOWER,
    F_UPPER,
    F_UTIL_UPPER,
    F_DEFAULT_LOWER,
    F_INITIAL_UPPER,
    F_PENALTY,
) = range(7)
NUM_F = 7
# Integer node fields (rows of ``it``).
(
    I_PARENT,
    I_ACTION,
    I_OBS_KEY,
    I_DEPTH,
    I_VISITS,
    I_SCEN_START,
    I_SCEN_LEN,
    I_CHILD_START,
    I_CHILD_END,
) = range(9)
NUM_I = 9
# Bool node fields (rows of ``bl``).
B_BLOCKED, B_EXPANDED = range(2)
NUM_B = 2
# Per-(node, action) fields.
Q_LOWER, Q_UPPER, Q_REWARD = range(3)
NUM_QF = 3
QI_CSTART, QI_CEND = range(2)
NUM_QI = 2
# Statistics counters.
C_LOWER_FALLBACKS, C_UPPER_FALLBACKS, C_CLIPS, C_BLOCKED = range(4)
NUM_C = 4

# Return codes of expand_children.
EXPANDED = 0
NEED_CAPACITY = 1
BAD_REWARDS = 2
BAD_IMPORTANCE = 3
# Return codes of descend.
TRIAL_END = 0
NEED_EXPANSION = 1

CLIP_TOLERANCE = 1e-9  # despot._CLIP_TOLERANCE
_PW_BLOCK = 128  # numpy's PW_BLOCKSIZE
_FEW_KEYS = 16  # distinct observation keys sorted by insertion before falling back

_OPTS = {"cache": True, "error_model": "numpy"}


# --------------------------------------------------------------------------- summation


@njit(**_OPTS)
def _pairwise(a, lo, n):
    """numpy's pairwise summation of ``a[lo:lo + n]`` (``DOUBLE_pairwise_sum``)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    if n <= _PW_BLOCK:
        r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
        r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
        i = 8
        end = n - n % 8
        while i < end:
            j = lo + i
            r0 += a[j]
            r1 += a[j + 1]
            r2 += a[j + 2]
            r3 += a[j + 3]
            r4 += a[j + 4]
            r5 += a[j + 5]
            r6 += a[j + 6]
            r7 += a[j + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[lo + i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise(a, lo, n2) + _pairwise(a, lo + n2, n - n2)


@njit(**_OPTS)
def numpy_sum(a, lo, n):
    """``a[lo:lo + n].sum()`` in numpy's order (the identity 0 plus the pairwise sum)."""
    return 0.0 + _pairwise(a, lo, n)


@njit(**_OPTS)
def numpy_reduceat_sum(a, lo, n):
    """One segment of ``np.add.reduceat`` (first element plus the pairwise sum of the rest);
    ``n >= 1``."""
    return a[lo] + _pairwise(a, lo + 1, n - 1)


# --------------------------------------------------------------------------- expansion


@njit(**_OPTS)
def step_inputs(sid_buf, s0, n, depth, uniforms, num_actions):
    """Actions ``[A*n]`` (action-major) and uniforms ``[A*n, R]`` of one expansion: every
    scenario of the node under every action, with the scenario's numbers at ``depth``."""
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


@njit(**_OPTS)
def _sort_segment_by_key(order, lo, hi, keys):
    """Stable sort of ``order[lo:hi]`` by ``keys[order[.]]`` (``np.lexsort``'s tie rule)."""
    n = hi - lo
    if n < 2:
        return
    distinct = np.empty(_FEW_KEYS, np.int64)
    counts = np.zeros(_FEW_KEYS, np.int64)
    nd = 0
    few = True
    for j in range(lo, hi):
        k = keys[order[j]]
        pos = 0
        while pos < nd and distinct[pos] < k:
            pos += 1
        if pos < nd and distinct[pos] == k:
            counts[pos] += 1
            continue
        if nd == _FEW_KEYS:
            few = False
            break
        for q in range(nd, pos, -1):
            distinct[q] = distinct[q - 1]
            counts[q] = counts[q - 1]
        distinct[pos] = k
        counts[pos] = 1
        nd += 1
    seg = order[lo:hi].copy()
    if not few:
        perm = np.argsort(keys[seg], kind="mergesort")
        for j in range(n):
            order[lo + j] = seg[perm[j]]
        return
    if nd == 1:
        return
    start = np.empty(nd, np.int64)
    acc = 0
    for q in range(nd):
        start[q] = acc
        acc += counts[q]
    for j in range(n):
        k = keys[seg[j]]
        pos = 0
        while distinct[pos] != k:
            pos += 1
        order[lo + start[pos]] = seg[j]
        start[pos] += 1


@njit(**_OPTS)
def expand_children(
    b, fl, it, bl, qf, qi, weight_buf, sid_buf, size, entries,
    rewards, terminal, obs, ratio, has_ratio, num_actions, normalize, lam, penalty_pow,
):  # fmt: skip
    """Group one expansion's ``A*n`` stepped rows (action-major) into the children of b.

    Computes the IS-DESPOT weights (``despot.propagate_weights``), the action rewards
    ``q_reward[b]``, keeps the non-terminal rows of positive weight sorted by (action,
    observation key) and writes the children's rows (parent, action, key, depth, weight,
    scenario slice, lambda penalty) and entries (weights, root scenario ids) into the tree,
    marks b expanded and sets its child ranges.

    Args:
        penalty_pow: ``[D + 2]`` ``gamma**d`` as Python computes it (the penalty's factor).

    Returns:
        ``(code, m, total, order, meta, node_weights)``: code ``EXPANDED``, or
        ``NEED_CAPACITY`` (nothing written; make room for m nodes and total entries and
        call again), ``BAD_REWARDS`` / ``BAD_IMPORTANCE`` (a model error). ``order``
        ``[total]`` are the kept rows in child order (the caller copies the states);
        ``meta`` holds the bound query's int arrays: node ids, parents, actions, keys,
        depths (``m`` each), the scenario offsets (``m + 1``) and the node of each
        scenario (``total``); ``node_weights`` ``[m]``.
    """
    na = num_actions
    s0 = it[I_SCEN_START, b]
    n = it[I_SCEN_LEN, b]
    depth = it[I_DEPTH, b]
    w_b = fl[F_WEIGHT, b]
    rows = na * n
    empty_i = np.empty(0, np.int64)
    empty_f = np.empty(0)
    for r in range(rows):
        if not np.isfinite(rewards[r]):
            return BAD_REWARDS, 0, 0, empty_i, empty_i, empty_f
    if has_ratio:
        for r in range(rows):
            if not np.isfinite(ratio[r]) or ratio[r] < 0:
                return BAD_IMPORTANCE, 0, 0, empty_i, empty_i, empty_f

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
        _sort_segment_by_key(order, lo, total, obs)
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
        return NEED_CAPACITY, m, total, empty_i, empty_i, empty_f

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
        return EXPANDED, 0, 0, order, empty_i, empty_f

    for j in range(total):
        r = order[j]
        weight_buf[e0 + j] = w_new[r]
        sid_buf[e0 + j] = sid_buf[s0 + r % n]
    meta = np.empty(6 * m + 1 + total, np.int64)
    node_w = np.empty(m)
    child_depth = depth + 1
    for c in range(m):
        row = first_row + c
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
        meta[c] = row
        meta[m + c] = b
        meta[2 * m + c] = act
        meta[3 * m + c] = obs[r0]
        meta[4 * m + c] = child_depth
        meta[5 * m + c] = j0
        node_w[c] = cw
        for j in range(j0, j1):
            meta[6 * m + 1 + j] = c
    meta[6 * m] = total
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
    return EXPANDED, m, total, order, meta, node_w


# --------------------------------------------------------------------------- bounds


@njit(**_OPTS)
def real_violation(lower, upper):
    """U < L by more than floating-point noise (``despot._Search._real_violation``)."""
    return lower - upper > CLIP_TOLERANCE * max(1.0, abs(lower))


@njit(**_OPTS)
def store_bounds(fl, bl, first_row, m, lower_raw, upper_raw, fallback_lower, lam, counts):
    """Store the callbacks' bounds of nodes first_row..first_row+m-1: non-finite lower ->
    fallback, non-finite upper -> the lower, U raised to L (counted where it is a real
    violation), and a non-root node that cannot pay one lambda penalty blocked at birth."""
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
        if real_violation(lo, up):
            counts[C_CLIPS] += 1
        up = max(up, lo)  # np.maximum; both finite here
        fl[F_LOWER, row] = lo
        fl[F_DEFAULT_LOWER, row] = lo
        fl[F_UPPER, row] = up
        fl[F_UTIL_UPPER, row] = up
        fl[F_INITIAL_UPPER, row] = up
        if lam > 0 and first_row > 0 and up - fl[F_PENALTY, row] <= lo:
            fl[F_UPPER, row] = lo
            fl[F_UTIL_UPPER, row] = lo
            bl[B_BLOCKED, row] = True
            counts[C_BLOCKED] += 1


# --------------------------------------------------------------------------- backup


@njit(**_OPTS)
def update_node(b, fl, it, qf, gamma, lam, counts):
    """Recompute the Q bounds of expanded node b from its children; tighten L(b), U(b)
    (``despot._Search.update_node``)."""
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
        if real_violation(lower, upper):
            counts[C_CLIPS] += 1
        upper = lower
    fl[F_LOWER, b] = lower
    fl[F_UPPER, b] = upper


@njit(**_OPTS)
def backup_path(path, plen, fl, it, bl, qf, gamma, lam, counts):
    """Back the bounds up along ``path[:plen]`` (leaf to root), blocking nodes that cannot
    beat their default value (``despot._Search.backup``), then count the visits; True if a
    node got blocked."""
    any_blocked = False
    for k in range(plen - 1, -1, -1):
        b = path[k]
        if bl[B_EXPANDED, b] and not bl[B_BLOCKED, b]:
            update_node(b, fl, it, qf, gamma, lam, counts)
        if (
            lam > 0
            and b != 0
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


# --------------------------------------------------------------------------- trials


@njit(**_OPTS)
def weu_child(r0, r1, fl, it, xi, weu_pow):
    """``(row, value)`` of the highest-WEU node among rows r0..r1-1 (first on ties), with
    WEU as ``despot.weu`` computes it (root weight 1; ``weu_pow[d]`` = numpy's
    ``discount ** d``)."""
    root_gap = fl[F_UPPER, 0] - fl[F_LOWER, 0]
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
def descend(cur, plen, fresh, path, fl, it, bl, qf, qi, max_depth, prune_gap, xi, weu_pow):
    """Continue a trial from node ``cur`` (the last of ``path[:plen]``).

    Follows ``despot._Search.trial``: stop at the depth cap, a blocked node or a closed gap;
    otherwise take the action of highest Q upper bound and its child of highest WEU, and
    stop after a child whose WEU is not positive. ``fresh``: cur was just expanded (skip
    the stop tests, as the reference does after an expansion).

    Returns:
        ``(code, cur, plen)``: ``TRIAL_END``, or ``NEED_EXPANSION`` of ``cur`` (the caller
        checks the budget and node limit, expands and calls again with ``fresh``).
    """
    na = qf.shape[2]
    while True:
        if not fresh:
            if bl[B_EXPANDED, cur] or cur != 0:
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
        cur, value = weu_child(r0, r1, fl, it, xi, weu_pow)
        path[plen] = cur
        plen += 1
        if value <= 0.0:
            return TRIAL_END, cur, plen
