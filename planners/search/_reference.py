"""The numpy/Python bookkeeping of IS-DESPOT*: the ``"numpy"`` reference of :mod:`._kernels`.

The readable definition of what the search does to its tree: step inputs, grouping one
expansion into children (IS-DESPOT weights, action rewards, children sorted by (action,
observation key)), storing and repairing the callbacks' bounds (the gap closed at the depth
cap, as DESPOT's ``InitBounds`` does), the Q-bound backup of a node with R-DESPOT's lambda
and blocking, backing up a trial path, and the trial's descent by upper-bound action and
WEU child (Ye et al. 2017, Alg. 1-3; Luo et al. 2018).

Same functions, signatures and results as :mod:`planners.search._kernels`, which computes
the same tree bit for bit; :func:`envs.backend.use_backend` ``("numpy")`` runs these.
"""

from __future__ import annotations

import numpy as np

from planners.search.config import SearchConstants
from planners.search.rules import is_blocked, propagate_weights, real_violation, weu
from planners.search.tree import ROOT_INDEX, ROOT_WEIGHT, Counter, Descent, Expansion, TreeStorage

__all__ = [
    "backup_path",
    "descend",
    "expand_children",
    "step_inputs",
    "store_bounds",
    "update_node",
]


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
    na = c.num_actions
    block = slice(int(t.scen_start[b]), int(t.scen_start[b]) + int(t.scen_len[b]))
    sid_b = t.sid_buf[block]
    acts = np.repeat(np.arange(na, dtype=np.int64), sid_b.shape[0])
    unif = np.concatenate([uniforms[sid_b, int(t.depth[b])]] * na)
    return np.concatenate([t.state_buf[block]] * na), acts, unif


def expand_children(
    tree: TreeStorage,
    b: int,
    rewards: np.ndarray,
    terminal: np.ndarray,
    obs: np.ndarray,
    ratio: np.ndarray | None,
    c: SearchConstants,
) -> Expansion | None:
    """Store the children of node b from its stepped scenarios and mark b expanded.

    Args:
        rewards: ``[A*n]`` float; terminal ``[A*n]`` bool; obs ``[A*n]`` int64 keys;
            ratio ``[A*n]`` p/q factors or None (all ones), rows action-major.

    Returns:
        The new nodes (their scenario states are not copied yet), or None when every
        scenario ended.

    Raises:
        ValueError: non-finite rewards, or negative or non-finite importance factors.
    """
    t = tree
    na = c.num_actions
    s0, n, depth = int(t.scen_start[b]), int(t.scen_len[b]), int(t.depth[b])
    w_b = float(t.weight[b])
    block = slice(s0, s0 + n)
    if not np.all(np.isfinite(rewards)):
        raise ValueError("step: rewards must be finite")
    if ratio is None:
        ratio = np.ones(na * n)
    elif not np.all(np.isfinite(ratio)) or np.any(ratio < 0):
        raise ValueError("step: importance must be [n], finite and non-negative")
    sids = np.concatenate([t.sid_buf[block]] * na)
    acts = np.repeat(np.arange(na, dtype=np.int64), n)
    w_new = propagate_weights(t.weight_buf[block], ratio.reshape(na, n), c.normalize).ravel()
    # Rewards carry the post-transition weight, so a reward that depends on the sampled
    # transition (a crash) is importance-corrected too.
    t.q_reward[b] = (w_new * rewards).reshape(na, n).sum(axis=1) / w_b

    keep = (~terminal & (w_new > 0)).nonzero()[0]
    t.expanded[b] = True
    first_row = t.size
    t.child_start[b] = first_row
    if keep.size == 0:
        t.child_end[b] = first_row
        t.q_cstart[b] = first_row
        t.q_cend[b] = first_row
        return None

    order = keep[np.lexsort((obs[keep], acts[keep]))]  # sorted by (action, obs key)
    s_act = acts[order]
    s_obs = obs[order]
    is_start = np.empty(order.size, dtype=bool)
    is_start[0] = True
    is_start[1:] = (s_act[1:] != s_act[:-1]) | (s_obs[1:] != s_obs[:-1])
    starts = is_start.nonzero()[0]
    m = starts.size
    total = order.size
    if not t.has_room(m, total):  # the loop checks room before stepping; a bug otherwise
        raise RuntimeError(f"tree storage full: {m} nodes, {total} rows do not fit")
    t.init_rows(first_row, m)

    e0 = t.entries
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
    t.penalty[rows] = c.lam / (child_w * c.gamma**child_depth)
    t.size = first_row + m
    t.child_end[b] = first_row + m
    child_acts = s_act[starts]
    action_ids = np.arange(na, dtype=np.int64)
    t.q_cstart[b] = first_row + np.searchsorted(child_acts, action_ids, side="left")
    t.q_cend[b] = first_row + np.searchsorted(child_acts, action_ids, side="right")
    return Expansion(
        first_row=first_row,
        first_entry=e0,
        order=order,
        node_ids=np.arange(first_row, first_row + m),
        parent_ids=t.parent[rows].copy(),
        actions=t.action[rows].copy(),
        obs_keys=t.obs_key[rows].copy(),
        depth=t.depth[rows].copy(),
        scenario_offsets=offsets,
        node_of_scenario=np.repeat(np.arange(m), offsets[1:] - offsets[:-1]),
        node_weights=t.weight[rows].copy(),
    )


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
    at birth; then a node at the depth cap gets U := L (DESPOT's ``InitBounds``: its
    value is its lower bound). ``counts``: the :class:`~planners.search.tree.Counter`
    array."""
    t = tree
    rows = slice(first_row, first_row + m)
    # The raw arrays are only read (copied into the tree), so copy them only to repair.
    lower = lower_raw
    if not np.isfinite(lower).all():
        bad = ~np.isfinite(lower)
        lower = lower.copy()
        lower[bad] = c.fallback_lower
        counts[Counter.LOWER_FALLBACKS] += int(bad.sum())
    upper = upper_raw
    if not np.isfinite(upper).all():
        bad = ~np.isfinite(upper)
        upper = upper.copy()
        upper[bad] = lower[bad]
        counts[Counter.UPPER_FALLBACKS] += int(bad.sum())
    counts[Counter.CLIPS] += int(np.count_nonzero(real_violation(lower, upper)))
    upper = np.maximum(upper, lower)

    t.lower[rows] = lower
    t.default_lower[rows] = lower
    t.upper[rows] = upper
    t.util_upper[rows] = upper
    t.initial_upper[rows] = upper
    if c.lam > 0 and first_row > ROOT_INDEX:
        # A new node that cannot pay for even one policy node is blocked at birth.
        block = is_blocked(upper, lower, t.penalty[rows])
        if block.any():
            idx = np.flatnonzero(block) + first_row
            t.upper[idx] = t.lower[idx]
            t.util_upper[idx] = t.lower[idx]
            t.blocked[idx] = True
            counts[Counter.BLOCKED] += int(block.sum())
    if c.close_at_cap:
        # No trial can expand these nodes, so their gap can never close by search.
        capped = np.flatnonzero(t.depth[rows] >= c.max_depth) + first_row
        t.upper[capped] = t.lower[capped]


def _child_sum(tree: TreeStorage, b: int, values: np.ndarray, c: SearchConstants) -> np.ndarray:
    """``[A]``: gamma * sum over the children k of (b, a) of w(k)/w(b) * values[k]."""
    t = tree
    cs, ce = int(t.child_start[b]), int(t.child_end[b])
    if ce == cs:
        return np.zeros(c.num_actions)
    frac = t.weight[cs:ce] / t.weight[b]
    sums = np.bincount(t.action[cs:ce], weights=frac * values[cs:ce], minlength=c.num_actions)
    return c.gamma * sums


def update_node(tree: TreeStorage, b: int, c: SearchConstants, counts: np.ndarray) -> None:
    """Recompute the Q bounds of expanded node b from its children and tighten L, U.

    Bounds only tighten (L never falls, U never rises), as in DESPOT's backup, so a
    loose heuristic at a deep node cannot undo what shallower expansions proved.
    """
    t = tree
    reward = t.q_reward[b]
    base = reward - t.penalty[b]
    cs, ce = int(t.child_start[b]), int(t.child_end[b])
    if ce == cs:
        q_lo = base + 0.0
        q_up = base + 0.0
    else:  # _child_sum of the lower and the upper bounds, sharing the weights
        frac = t.weight[cs:ce] / t.weight[b]
        acts = t.action[cs:ce]
        lo = np.bincount(acts, weights=frac * t.lower[cs:ce], minlength=c.num_actions)
        up = np.bincount(acts, weights=frac * t.upper[cs:ce], minlength=c.num_actions)
        q_lo = base + c.gamma * lo
        q_up = base + c.gamma * up
    t.q_lower[b] = q_lo
    t.q_upper[b] = q_up
    lower = max(float(t.lower[b]), float(q_lo.max()))
    backed_up = float(q_up.max())
    if c.lam > 0:
        # The regularised policy may stop at b and use the default policy.
        backed_up = max(backed_up, float(t.default_lower[b]))
        q_util = reward + _child_sum(t, b, t.util_upper, c)
        t.util_upper[b] = min(float(t.util_upper[b]), float(q_util.max()))
    upper = min(float(t.upper[b]), backed_up)
    if upper < lower:
        if real_violation(lower, upper):
            counts[Counter.CLIPS] += 1
        upper = lower
    t.lower[b] = lower
    t.upper[b] = upper


def backup_path(
    tree: TreeStorage, path: np.ndarray, plen: int, c: SearchConstants, counts: np.ndarray
) -> bool:
    """Back the bounds up along ``path[:plen]`` (leaf to root), blocking nodes that cannot
    beat their default value, then count the visits; True if a node got blocked."""
    t = tree
    nodes = [int(b) for b in path[:plen]]
    any_blocked = False
    for b in reversed(nodes):
        if t.expanded[b] and not t.blocked[b]:
            update_node(t, b, c, counts)
        if (
            c.lam > 0
            and b != ROOT_INDEX
            and not t.blocked[b]
            and bool(is_blocked(t.util_upper[b], t.default_lower[b], t.penalty[b]))
        ):
            t.lower[b] = t.default_lower[b]
            t.upper[b] = t.default_lower[b]
            t.util_upper[b] = t.default_lower[b]
            t.blocked[b] = True
            counts[Counter.BLOCKED] += 1
            any_blocked = True
    t.visits[nodes] += 1
    return any_blocked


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
    root = ROOT_INDEX
    while True:
        if not fresh:
            if t.expanded[cur] or cur != root:
                gap = t.upper[cur] - t.lower[cur]
                if t.depth[cur] >= c.max_depth or t.blocked[cur] or gap <= c.prune_gap:
                    return Descent.TRIAL_END, cur, plen
            if not t.expanded[cur]:
                return Descent.NEED_EXPANSION, cur, plen
        fresh = False
        a = int(t.q_upper[cur].argmax())
        r0, r1 = int(t.q_cstart[cur, a]), int(t.q_cend[cur, a])
        if r1 == r0:
            return Descent.TRIAL_END, cur, plen  # every scenario terminated under the best action
        values = weu(
            t.upper[r0:r1] - t.lower[r0:r1],
            t.weight[r0:r1],
            t.depth[r0:r1],
            float(t.upper[root] - t.lower[root]),
            ROOT_WEIGHT,
            c.xi,
            c.gamma,
        )
        j = int(values.argmax())
        cur = r0 + j
        path[plen] = cur
        plen += 1
        if values[j] <= 0.0:
            return Descent.TRIAL_END, cur, plen
