"""Compiled (numba) kernel of one simulator decision, the fast twin of the numpy path.

:meth:`envs.sim.Simulator.step` has two backends that compute the same thing (picked by
:mod:`envs.backend`): the numpy reference (vectorised over scenes, substeps and agents;
easy to read) and this kernel (plain loops compiled by numba, which avoids numpy's per-call
overhead that dominates small batches). ``tests/envs/test_kernels.py`` holds them equal on
random worlds and holds the kernel's shortcuts (shared per-row work) exact.
The kernel's constants are the typed records :class:`envs.params.StepParams` and
:class:`envs.params.RewardParams` (named fields, no positional float arrays), passed as plain
tuples for numba's fast dispatch and rebuilt as records in the kernel's first lines.

Static arrays (obstacles, roads, goal) may have a batch dimension of 1, shared by every
scene: the planner's K scenario particles of one scene use that.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from envs.params import RewardParams, StepParams
from envs.state import Ego, Exo, Phase

# numba needs plain ints for the columns.
EX, EY, EYAW, ESPEED, ESTEER, ES = (
    int(c) for c in (Ego.X, Ego.Y, Ego.YAW, Ego.SPEED, Ego.STEER, Ego.S)
)
(
    XX,
    XY,
    XYAW,
    XSPEED,
    XVX,
    XVY,
    XLEN,
    XWID,
    XKIND,
    XPRESENT,
    XPHASE,
    XALONG,
    XTRIG,
    XPDX,
    XPDY,
    XPSPEED,
    XCDX,
    XCDY,
    XCSPEED,
    XCLEFT,
) = (int(c) for c in Exo)
P_PRE, P_CROSS, P_DONE = int(Phase.PRE), int(Phase.CROSS), int(Phase.DONE)
NX_NAMED = len(Exo)  # the columns above, 0 .. NX_NAMED - 1


@njit(cache=True, inline="always")
def _cross_terms(ca, sa, cb, sb):
    """``|u_a.u_b|, |u_a.n_b|, |n_a.u_b|, |n_a.n_b|`` of two boxes' unit axes."""
    uu = abs(ca * cb + sa * sb)
    un = abs(-ca * sb + sa * cb)
    nu = abs(-sa * cb + ca * sb)
    nn = abs(sa * sb + ca * cb)
    return uu, un, nu, nn


@njit(cache=True, inline="always")
def _exo_axes(x_yaw, x_cs, j, byaw, ce, se):
    """Exo box j's unit axis (cos, sin) at yaw ``byaw``, recomputed only when its yaw
    changed (cached in ``x_yaw``/``x_cs``), and its cross terms with the ego's axis."""
    if not _same(x_yaw[j], byaw):
        x_yaw[j] = byaw
        x_cs[j, 0] = math.cos(byaw)
        x_cs[j, 1] = math.sin(byaw)
    cb, sb = x_cs[j, 0], x_cs[j, 1]
    uu, un, nu, nn = _cross_terms(ce, se, cb, sb)
    return cb, sb, uu, un, nu, nn


@njit(cache=True, inline="always")
def _separated(dx, dy, ca, sa, hla, hwa, cb, sb, hlb, hwb, uu, un, nu, nn):
    """Whether one of the four edge normals separates the boxes (``d = b - a``)."""
    if abs(dx * ca + dy * sa) > hla + hlb * uu + hwb * un:
        return True
    if abs(-dx * sa + dy * ca) > hwa + hlb * nu + hwb * nn:
        return True
    if abs(dx * cb + dy * sb) > hlb + hla * uu + hwa * nu:
        return True
    return abs(-dx * sb + dy * cb) > hwb + hla * un + hwa * nn


@njit(cache=True, inline="always")
def _overlap(ax, ay, ayaw, al, aw, bx, by, byaw, bl, bw):
    """Separating-axis test of two oriented boxes (same rule as geometry.boxes_overlap).

    The kernel runs the same steps with each box's radius and axes computed once.
    """
    dx, dy = bx - ax, by - ay
    ra = 0.5 * math.hypot(al, aw)
    rb = 0.5 * math.hypot(bl, bw)
    if dx * dx + dy * dy > (ra + rb) * (ra + rb):
        return False
    ca, sa = math.cos(ayaw), math.sin(ayaw)
    cb, sb = math.cos(byaw), math.sin(byaw)
    uu, un, nu, nn = _cross_terms(ca, sa, cb, sb)
    return not _separated(
        dx, dy, ca, sa, 0.5 * al, 0.5 * aw, cb, sb, 0.5 * bl, 0.5 * bw, uu, un, nu, nn
    )


@njit(cache=True, inline="always")
def _same(a, b):
    """``a`` and ``b`` are the same number, signed zeros told apart (a NaN never is)."""
    return a == b and (a != 0.0 or math.copysign(1.0, a) == math.copysign(1.0, b))


_EGO_CACHE = 4  # ego motions (and their static events) of the last few distinct rows kept


class StepWorld(NamedTuple):
    """The world arrays one decision reads (a :class:`~envs.state.WorldState`'s fields).

    ``ego [B, E]``, ``exo [B, N, X]``; the static ``obstacles [B or 1, M, 5]``,
    ``obstacle_present [B or 1, M]``, ``roads [B or 1, R, 5]``, ``road_present
    [B or 1, R]``, ``goal [B or 1, 2]`` (batch dimension 1: shared by every scene);
    ``done [B]`` bool and ``time_s [B]`` s.
    """

    ego: np.ndarray
    exo: np.ndarray
    obstacles: np.ndarray
    obstacle_present: np.ndarray
    roads: np.ndarray
    road_present: np.ndarray
    goal: np.ndarray
    done: np.ndarray
    time_s: np.ndarray


class StepCommand(NamedTuple):
    """The command of each scene ``[B]``: ``accel`` m/s^2 (of the executed action),
    ``steer`` rad and ``acc`` the action index that the action cost is paid for."""

    accel: np.ndarray
    steer: np.ndarray
    acc: np.ndarray


class StepOutputs(NamedTuple):
    """The arrays :func:`step_kernel` writes, allocated by the caller.

    ``ego_k [B or 1, S, E]``, ``exo_k [B or 1, N, S, X]``: the states after each substep,
    valid up to ``last`` (with a batch dimension of 1 they are scratch space reused per
    scene); ``last [B]`` int64 the last substep run; the event flags ``crash``, ``near``,
    ``goal_hit``, ``off_road`` ``[B]`` bool and the crash's ``impact [B]`` m/s; the new
    dynamic state ``new_ego [B, E]``, ``new_exo [B, N, X]``, ``new_time [B]``,
    ``new_done [B]``; ``term`` / ``trunc [B]`` (terminated, truncated) and the reward
    components ``comps [B, 6]`` in the order of ``REWARD_NAMES``.
    """

    ego_k: np.ndarray
    exo_k: np.ndarray
    last: np.ndarray
    crash: np.ndarray
    near: np.ndarray
    goal_hit: np.ndarray
    off_road: np.ndarray
    impact: np.ndarray
    new_ego: np.ndarray
    new_exo: np.ndarray
    new_time: np.ndarray
    new_done: np.ndarray
    term: np.ndarray
    trunc: np.ndarray
    comps: np.ndarray


class _EgoBoxes(NamedTuple):
    """The ego footprint (``_e``), the event's near-miss box (``_g``) and the reward's
    (``_r``): half length and width [m], circumscribed radius ``ra`` [m], and the boxes'
    centre shift forward of the ego's centre [m]."""

    hl_e: float
    hw_e: float
    ra_e: float
    shift: float
    hl_g: float
    hw_g: float
    ra_g: float
    r_shift: float
    hl_r: float
    hw_r: float
    ra_r: float


class _EgoCache(NamedTuple):
    """The ego motions of the last few distinct rows (``_EGO_CACHE`` slots ``C``).

    ``key [C, E + 2]`` (ego row, accel, steer), ``idx [C, 3]`` (the static rows: obstacles,
    roads, goal), ``ego [C, S, E]`` the substep states, ``s0 [C, S]`` S at the start of each
    substep, ``trig [C, S, 6]`` per substep cos / sin of the yaw and the centres of the
    event's and the reward's near-miss boxes, ``static [C, S, 3]`` the static events
    (obstacle hit, on road, at goal) up to the first that ends the decision, ``first [C]``
    that substep (S when none does), ``fill [2]`` the slots in use and the next to write.
    """

    key: np.ndarray
    idx: np.ndarray
    ego: np.ndarray
    s0: np.ndarray
    trig: np.ndarray
    static: np.ndarray
    first: np.ndarray
    fill: np.ndarray


class _ExoCache(NamedTuple):
    """Per exo slot: the last box size ``dims [N, 2]`` and its radius terms ``rad [N, 5]``
    (crash and near-miss radius thresholds, half sizes, the reward's threshold), the last
    yaw ``yaw [N]`` and its cos / sin ``cs [N, 2]``."""

    dims: np.ndarray
    rad: np.ndarray
    yaw: np.ndarray
    cs: np.ndarray


class _Static(NamedTuple):
    """The static arrays of a call (:class:`StepWorld`'s) with ``ob_ax [B or 1, M, 3]``
    each obstacle's axis (cos, sin) and circumscribed radius, ``rd_ax [B or 1, R, 2]``
    each road's axis."""

    obstacles: np.ndarray
    obstacle_present: np.ndarray
    ob_ax: np.ndarray
    roads: np.ndarray
    road_present: np.ndarray
    rd_ax: np.ndarray
    goal: np.ndarray


@njit(cache=True)
def _ego_boxes(p, rp):
    """The :class:`_EgoBoxes` of a :class:`StepParams` and a :class:`RewardParams` (the
    reward's near-miss box of ``RewardConfig`` is larger than the event's)."""
    length, width = p.length_m, p.width_m
    nm_front, nm_back, nm_side = p.near_miss_front_m, p.near_miss_back_m, p.near_miss_side_m
    shift = 0.5 * (nm_front - nm_back)
    gl, gw = length + nm_front + nm_back, width + 2.0 * nm_side
    r_shift = 0.5 * (rp.near_miss_front_m - rp.near_miss_back_m)
    rl = length + rp.near_miss_front_m + rp.near_miss_back_m
    rw_ = width + 2.0 * rp.near_miss_side_m
    return _EgoBoxes(
        0.5 * length, 0.5 * width, 0.5 * math.hypot(length, width), shift,
        0.5 * gl, 0.5 * gw, 0.5 * math.hypot(gl, gw),
        r_shift, 0.5 * rl, 0.5 * rw_, 0.5 * math.hypot(rl, rw_),
    )  # fmt: skip


@njit(cache=True)
def _statics(obstacles, obstacle_present, roads, road_present, goal):
    """The :class:`_Static` of a call: the static arrays with the axes (cos, sin) and
    circumscribed radius of every obstacle, the axes of every road."""
    n_obs, n_road = obstacles.shape[1], roads.shape[1]
    ob_ax = np.empty((obstacles.shape[0], n_obs, 3))
    for i in range(obstacles.shape[0]):
        for m in range(n_obs):
            ob_ax[i, m, 0] = math.cos(obstacles[i, m, 2])
            ob_ax[i, m, 1] = math.sin(obstacles[i, m, 2])
            ob_ax[i, m, 2] = 0.5 * math.hypot(obstacles[i, m, 3], obstacles[i, m, 4])
    rd_ax = np.empty((roads.shape[0], n_road, 2))
    for i in range(roads.shape[0]):
        for r in range(n_road):
            rd_ax[i, r, 0] = math.cos(roads[i, r, 2])
            rd_ax[i, r, 1] = math.sin(roads[i, r, 2])
    return _Static(obstacles, obstacle_present, ob_ax, roads, road_present, rd_ax, goal)


@njit(cache=True)
def _new_caches(ns, n_e, n_exo):
    """An empty :class:`_EgoCache` and :class:`_ExoCache` for one call."""
    ego = _EgoCache(
        np.empty((_EGO_CACHE, n_e + 2)), np.empty((_EGO_CACHE, 3), np.int64),
        np.empty((_EGO_CACHE, ns, n_e)), np.empty((_EGO_CACHE, ns)),
        np.empty((_EGO_CACHE, ns, 6)), np.empty((_EGO_CACHE, ns, 3), np.bool_),
        np.empty(_EGO_CACHE, np.int64), np.zeros(2, np.int64),
    )  # fmt: skip
    exo = _ExoCache(
        np.full((n_exo, 2), np.nan), np.empty((n_exo, 5)), np.full(n_exo, np.nan),
        np.empty((n_exo, 2)),
    )  # fmt: skip
    return ego, exo


@njit(cache=True, inline="always")
def _cache_slot(key, idx, fill, ego, b, a, st, bo, br, bg):
    """``(slot, fresh)``: the slot of the ego cache (its ``key``, ``idx`` and ``fill``)
    that holds ego row ``b``, this command and these static rows, else a new slot (the
    oldest one reused) keyed by them, whose motion is to be computed (``fresh``)."""
    n_e = ego.shape[1]
    for ci in range(fill[0]):
        if idx[ci, 0] != bo or idx[ci, 1] != br or idx[ci, 2] != bg:
            continue
        if not (_same(key[ci, n_e], a) and _same(key[ci, n_e + 1], st)):
            continue
        hit_c = True
        for c in range(n_e):
            if not _same(key[ci, c], ego[b, c]):
                hit_c = False
                break
        if hit_c:
            return ci, False
    slot = fill[1] % _EGO_CACHE
    fill[1] += 1
    fill[0] = min(fill[0] + 1, _EGO_CACHE)
    for c in range(n_e):
        key[slot, c] = ego[b, c]
    key[slot, n_e] = a
    key[slot, n_e + 1] = st
    idx[slot, 0] = bo
    idx[slot, 1] = br
    idx[slot, 2] = bg
    return slot, True


@njit(cache=True, inline="always")
def _ego_substeps(ego, b, a, st, p, ego_k, s0, slot):
    """Ego row ``b``'s substeps (closed form per substep with the grip limit, as
    :func:`envs.kinematics.bicycle_substeps`): writes the states ``ego_k[slot] [S, E]`` and
    S at the start of each substep ``s0[slot] [S]``. ``p``: a :class:`StepParams`."""
    dt, ns = p.substep_dt_s, p.substeps
    v_max, lr, wb = p.max_speed_mps, p.rear_to_cg_m, p.wheelbase_m
    a_lat_max = p.max_lateral_accel_mps2
    v0 = ego[b, ESPEED]
    if a != 0.0:
        v_lim = v_max if a >= 0.0 else 0.0
        t_sat = max((v_lim - v0) / a, 0.0)
        finite = True
    else:
        v_lim = 0.0
        t_sat = np.inf
        finite = False
    beta_cmd = math.atan(lr / wb * math.tan(st))
    kappa_cmd = math.sin(beta_cmd) / lr
    x, y, yaw, s = ego[b, EX], ego[b, EY], ego[b, EYAW], ego[b, ES]
    dist_prev = 0.0
    for k in range(ns):
        s0[slot, k] = s if k == 0 else ego_k[slot, k - 1, ES]
        t = (k + 1) * dt
        t_ramp = min(t, t_sat)
        dist = v0 * t_ramp + 0.5 * a * t_ramp * t_ramp
        if finite and t > t_sat:
            dist += (t - t_sat) * v_lim
        ds = dist - dist_prev
        dist_prev = dist
        v_k = min(max(v0 + a * t, 0.0), v_max)
        v_start = min(max(v0 + a * (t - dt), 0.0), v_max)
        v_hi = max(v_start, v_k)
        kappa, beta = kappa_cmd, beta_cmd
        if v_hi > 0.0:
            kappa_max = a_lat_max / (v_hi * v_hi)
            if abs(kappa_cmd) > kappa_max:
                kappa = math.copysign(kappa_max, kappa_cmd)
                beta = math.asin(min(max(lr * kappa, -1.0), 1.0))
        dyaw = kappa * ds
        yaw += dyaw
        half = 0.5 * dyaw
        sinc = 1.0 if abs(half) < 1e-12 else math.sin(half) / half
        chord = ds * sinc
        mid = yaw - half + beta
        x += chord * math.cos(mid)
        y += chord * math.sin(mid)
        ego_k[slot, k, EX] = x
        ego_k[slot, k, EY] = y
        ego_k[slot, k, EYAW] = yaw
        ego_k[slot, k, ESPEED] = v_k
        ego_k[slot, k, ESTEER] = st
        ego_k[slot, k, ES] = s + dist


@njit(cache=True, inline="always")
def _static_events(ego_k, trig, static, slot, sa, bo, br, bg, boxes, goal_r):
    """The static events (obstacle hit, on road, at goal) of the ego's substeps
    ``ego_k[slot] [S, E]`` against the static rows ``bo``, ``br``, ``bg`` of the
    :class:`_Static` ``sa``, up to the first that ends the decision; returns that substep
    (S when none does).

    Writes ``static[slot] [S, 3]`` and, per substep, the ego's axis and the near-miss box
    centres ``trig[slot] [S, 6]`` (of every substep up to that one)."""
    ns = ego_k.shape[1]
    hl_e, hw_e, ra_e = boxes.hl_e, boxes.hw_e, boxes.ra_e
    obstacles, roads, ob_ax, rd_ax = sa.obstacles, sa.roads, sa.ob_ax, sa.rd_ax
    for k in range(ns):
        ex, ey, eyaw = ego_k[slot, k, EX], ego_k[slot, k, EY], ego_k[slot, k, EYAW]
        ce, se = math.cos(eyaw), math.sin(eyaw)
        trig[slot, k, 0] = ce
        trig[slot, k, 1] = se
        trig[slot, k, 2] = ex + boxes.shift * ce
        trig[slot, k, 3] = ey + boxes.shift * se
        trig[slot, k, 4] = ex + boxes.r_shift * ce
        trig[slot, k, 5] = ey + boxes.r_shift * se
        ob_hit = False
        for m in range(obstacles.shape[1]):
            if not sa.obstacle_present[bo, m]:
                continue
            dx, dy = obstacles[bo, m, 0] - ex, obstacles[bo, m, 1] - ey
            rb = ob_ax[bo, m, 2]
            if dx * dx + dy * dy > (ra_e + rb) * (ra_e + rb):
                continue
            cb, sb = ob_ax[bo, m, 0], ob_ax[bo, m, 1]
            uu, un, nu, nn = _cross_terms(ce, se, cb, sb)
            hlb, hwb = 0.5 * obstacles[bo, m, 3], 0.5 * obstacles[bo, m, 4]
            if not _separated(dx, dy, ce, se, hl_e, hw_e, cb, sb, hlb, hwb, uu, un, nu, nn):
                ob_hit = True
                break
        on = False
        for r in range(roads.shape[1]):
            if not sa.road_present[br, r]:
                continue
            cr, sr = rd_ax[br, r, 0], rd_ax[br, r, 1]
            px, py = ex - roads[br, r, 0], ey - roads[br, r, 1]
            if (
                abs(px * cr + py * sr) <= 0.5 * roads[br, r, 3]
                and abs(-px * sr + py * cr) <= 0.5 * roads[br, r, 4]
            ):
                on = True
                break
        at_goal = math.hypot(ex - sa.goal[bg, 0], ey - sa.goal[bg, 1]) <= goal_r
        static[slot, k, 0] = ob_hit
        static[slot, k, 1] = on
        static[slot, k, 2] = at_goal
        if ob_hit or (not on) or at_goal:
            return k
    return ns


@njit(cache=True, inline="always")
def _exo_substeps(exo, b, s0, slot, dt, exo_k, bb):
    """The exo agents' substeps (trigger-then-cross, as :func:`envs.kinematics.exo_substeps`):
    from scene ``b``'s ``exo[b] [N, X]`` and the ego's S at the start of each substep
    ``s0[slot] [S]``, writes every column of ``exo_k[bb] [N, S, X]`` once."""
    ns = s0.shape[1]
    n_x = exo.shape[2]
    for j in range(exo.shape[1]):
        phase = exo[b, j, XPHASE]
        present = exo[b, j, XPRESENT]
        pre = phase == P_PRE and present > 0.5
        p_speed = exo[b, j, XPSPEED]
        pre_step = p_speed * dt
        along, trig = exo[b, j, XALONG], exo[b, j, XTRIG]
        first = 0
        if pre:
            first = ns
            for jj in range(ns):
                if along - pre_step * jj - s0[slot, jj] < trig:
                    first = jj
                    break
        x0, y0, yaw_in = exo[b, j, XX], exo[b, j, XY], exo[b, j, XYAW]
        bl, bw, kind = exo[b, j, XLEN], exo[b, j, XWID], exo[b, j, XKIND]
        pdx, pdy, cdx, cdy = exo[b, j, XPDX], exo[b, j, XPDY], exo[b, j, XCDX], exo[b, j, XCDY]
        cspeed, cleft = exo[b, j, XCSPEED], exo[b, j, XCLEFT]
        yaw_pre, yaw_cross = yaw_in, yaw_in
        have_pre, have_cross = False, False
        for k in range(ns):
            kk = k + 1.0
            n_pre = min(kk, float(first))
            n_cross = kk - n_pre
            crossing = phase == P_CROSS or (pre and n_cross > 0)
            walked = min(cspeed * dt * n_cross, cleft) if crossing else 0.0
            pre_d = pre_step * n_pre if pre else 0.0
            left = cleft - walked
            done_now = crossing and left <= 1e-9
            if done_now:
                phase_k = float(P_DONE)
            elif crossing:
                phase_k = float(P_CROSS)
            else:
                phase_k = phase
            if crossing and not done_now:
                sp = cspeed
            elif pre and not crossing:
                sp = p_speed
            else:
                sp = 0.0
            if crossing:
                ddx, ddy = cdx, cdy
            else:
                ddx, ddy = pdx, pdy
            yaw_k = yaw_in
            if sp > 0.0:
                if crossing:
                    if not have_cross:
                        yaw_cross = math.atan2(ddy, ddx)
                        have_cross = True
                    yaw_k = yaw_cross
                else:
                    if not have_pre:
                        yaw_pre = math.atan2(ddy, ddx)
                        have_pre = True
                    yaw_k = yaw_pre
            exo_k[bb, j, k, XX] = x0 + pdx * pre_d + cdx * walked
            exo_k[bb, j, k, XY] = y0 + pdy * pre_d + cdy * walked
            exo_k[bb, j, k, XYAW] = yaw_k
            exo_k[bb, j, k, XSPEED] = sp
            exo_k[bb, j, k, XVX] = sp * ddx
            exo_k[bb, j, k, XVY] = sp * ddy
            exo_k[bb, j, k, XLEN] = bl
            exo_k[bb, j, k, XWID] = bw
            exo_k[bb, j, k, XKIND] = kind
            exo_k[bb, j, k, XPRESENT] = present
            exo_k[bb, j, k, XPHASE] = phase_k
            exo_k[bb, j, k, XALONG] = along - pre_d
            exo_k[bb, j, k, XTRIG] = trig
            exo_k[bb, j, k, XPDX] = pdx
            exo_k[bb, j, k, XPDY] = pdy
            exo_k[bb, j, k, XPSPEED] = p_speed
            exo_k[bb, j, k, XCDX] = cdx
            exo_k[bb, j, k, XCDY] = cdy
            exo_k[bb, j, k, XCSPEED] = cspeed
            exo_k[bb, j, k, XCLEFT] = left
            for c in range(NX_NAMED, n_x):
                exo_k[bb, j, k, c] = exo[b, j, c]


@njit(cache=True, inline="always")
def _exo_radii(exo, b, dims, rad, boxes):
    """The radius terms ``rad [N, 5]`` of each present agent's box in scene ``b``, kept
    with its size ``dims [N, 2]`` and recomputed only where the size changed."""
    for j in range(exo.shape[1]):
        bl, bw = exo[b, j, XLEN], exo[b, j, XWID]
        if exo[b, j, XPRESENT] > 0.5 and not (_same(dims[j, 0], bl) and _same(dims[j, 1], bw)):
            dims[j, 0] = bl
            dims[j, 1] = bw
            rb = 0.5 * math.hypot(bl, bw)
            rad[j, 0] = (boxes.ra_e + rb) * (boxes.ra_e + rb)
            rad[j, 1] = (boxes.ra_g + rb) * (boxes.ra_g + rb)
            rad[j, 2] = 0.5 * bl
            rad[j, 3] = 0.5 * bw
            rad[j, 4] = (boxes.ra_r + rb) * (boxes.ra_r + rb)


@njit(cache=True, inline="always")
def _substep_events(ego_k, trig, static, slot, k_static, exo_k, bb, xc, boxes, r_min_speed):
    """The events of one decision: the exo agents against the ego at every substep,
    stopping at the first terminal one (a crash, or the static event of substep
    ``k_static``; a crash makes the near-miss flags moot, so the first hit ends the search).

    ``ego_k``, ``trig``, ``static``: the ego cache's, read at ``slot``; ``exo_k[bb]
    [N, S, X]``; ``xc`` the :class:`_ExoCache`. Returns ``(last, crash, near, goal_hit,
    off_road, impact, r_near, r_speed)``: the last substep run, the event flags (``near``
    before a crash clears it), the crash's impact speed [m/s], and whether the reward's
    near-miss box was entered above ``r_min_speed``, at speed ``r_speed``.
    """
    ns = ego_k.shape[1]
    hl_e, hw_e, hl_g, hw_g = boxes.hl_e, boxes.hw_e, boxes.hl_g, boxes.hw_g
    hl_r, hw_r = boxes.hl_r, boxes.hw_r
    x_rad = xc.rad
    near = False
    r_near = False
    r_speed = 0.0
    for k in range(ns):
        ex, ey = ego_k[slot, k, EX], ego_k[slot, k, EY]
        ce, se = trig[slot, k, 0], trig[slot, k, 1]
        gx, gy = trig[slot, k, 2], trig[slot, k, 3]
        rx, ry = trig[slot, k, 4], trig[slot, k, 5]
        v_k = ego_k[slot, k, ESPEED]
        check_r = v_k > r_min_speed
        hit = False
        for j in range(exo_k.shape[1]):
            if exo_k[bb, j, k, XPRESENT] <= 0.5:
                continue
            bx, by = exo_k[bb, j, k, XX], exo_k[bb, j, k, XY]
            have_axes = False
            cb = sb = uu = un = nu = nn = 0.0
            dx, dy = bx - ex, by - ey
            byaw = exo_k[bb, j, k, XYAW]
            if not dx * dx + dy * dy > x_rad[j, 0]:
                cb, sb, uu, un, nu, nn = _exo_axes(xc.yaw, xc.cs, j, byaw, ce, se)
                have_axes = True
                if not _separated(
                    dx, dy, ce, se, hl_e, hw_e, cb, sb, x_rad[j, 2], x_rad[j, 3],
                    uu, un, nu, nn,
                ):  # fmt: skip
                    hit = True
                    break
            if not near:
                dx, dy = bx - gx, by - gy
                if not dx * dx + dy * dy > x_rad[j, 1]:
                    if not have_axes:
                        cb, sb, uu, un, nu, nn = _exo_axes(xc.yaw, xc.cs, j, byaw, ce, se)
                        have_axes = True
                    if not _separated(
                        dx, dy, ce, se, hl_g, hw_g, cb, sb, x_rad[j, 2], x_rad[j, 3],
                        uu, un, nu, nn,
                    ):  # fmt: skip
                        near = True
            if check_r and not r_near:
                dx, dy = bx - rx, by - ry
                if not dx * dx + dy * dy > x_rad[j, 4]:
                    if not have_axes:
                        cb, sb, uu, un, nu, nn = _exo_axes(xc.yaw, xc.cs, j, byaw, ce, se)
                    if not _separated(
                        dx, dy, ce, se, hl_r, hw_r, cb, sb, x_rad[j, 2], x_rad[j, 3],
                        uu, un, nu, nn,
                    ):  # fmt: skip
                        r_near = True
                        r_speed = v_k
        if hit or k == k_static:
            hit = hit or static[slot, k, 0]
            on = static[slot, k, 1]
            at_goal = static[slot, k, 2]
            off = (not on) and not hit
            goal_hit = at_goal and on and not hit
            return k, hit, near, goal_hit, off, ego_k[slot, k, ESPEED], r_near, r_speed
    return ns - 1, False, near, False, False, 0.0, r_near, r_speed


@njit(cache=True, inline="always")
def _clear_outputs(w, o, ns):
    """Every scene's outputs before its decision: no event, substep ``ns - 1``, zero reward
    components, its time and done flag kept; a scene already done keeps its state too."""
    for b in range(w.ego.shape[0]):
        o.crash[b] = False
        o.near[b] = False
        o.goal_hit[b] = False
        o.off_road[b] = False
        o.impact[b] = 0.0
        o.last[b] = ns - 1
        o.new_time[b] = w.time_s[b]
        o.new_done[b] = w.done[b]
        o.term[b] = False
        o.trunc[b] = False
        for c in range(o.comps.shape[1]):
            o.comps[b, c] = 0.0
        if w.done[b]:
            for c in range(w.ego.shape[1]):
                o.new_ego[b, c] = w.ego[b, c]
            for j in range(w.exo.shape[1]):
                for c in range(w.exo.shape[2]):
                    o.new_exo[b, j, c] = w.exo[b, j, c]


@njit(cache=True, inline="always")
def _take_substep(ego_k, exo_k, bb, k, new_ego, new_exo, b):
    """Scene ``b``'s new state: substep ``k`` of the substep buffers' row ``bb``."""
    for c in range(new_ego.shape[1]):
        new_ego[b, c] = ego_k[bb, k, c]
    for j in range(new_exo.shape[1]):
        for c in range(new_exo.shape[2]):
            new_exo[b, j, c] = exo_k[bb, j, k, c]


@njit(cache=True, inline="always")
def _end_decision(w, o, acc, r_near, r_speed, p, rp):
    """Every live scene's time, termination (a crash, off-road or goal terminates, the
    timeout truncates) and reward components ``o.comps [B, 6]`` (``REWARD_NAMES``' order)
    from its events and new state; ``acc [B]`` the action indices, ``r_near``, ``r_speed
    [B]`` the reward's near miss and its speed. ``p``, ``rp``: the
    :class:`StepParams` and :class:`RewardParams`."""
    v_max = p.max_speed_mps
    for b in range(w.ego.shape[0]):
        if w.done[b]:
            continue
        o.new_time[b] = w.time_s[b] + (o.last[b] + 1) * p.substep_dt_s
        o.term[b] = o.crash[b] or o.off_road[b] or o.goal_hit[b]
        o.trunc[b] = (not o.term[b]) and o.new_time[b] >= rp.timeout_s - 1e-9
        o.new_done[b] = o.term[b] or o.trunc[b]
        o.comps[b, 0] = rp.goal if o.goal_hit[b] else 0.0
        if o.crash[b]:
            o.comps[b, 1] = -rp.crash * (
                rp.crash_base + (rp.crash_offset + o.impact[b] / v_max) ** rp.crash_exponent
            )
        elif r_near[b]:
            if rp.near_miss_as_crash:
                o.comps[b, 2] = -rp.near_miss * (
                    rp.crash_base + (rp.crash_offset + r_speed[b] / v_max) ** rp.crash_exponent
                )
            else:
                o.comps[b, 2] = -rp.near_miss
        o.comps[b, 3] = rp.speed * (o.new_ego[b, ESPEED] - v_max) / v_max
        if acc[b] == rp.accelerate:
            o.comps[b, 4] = -rp.accelerate_cost
        elif acc[b] == rp.decelerate:
            o.comps[b, 4] = -rp.decelerate_cost
        o.comps[b, 5] = -rp.off_road if o.off_road[b] else 0.0


@njit(cache=True)
def step_kernel(world, command, step_params, reward_params, out):
    """One decision for every scene; outputs are written into the given arrays.

    Args:
        world: ``tuple`` of a :class:`StepWorld` (the state's arrays).
        command: ``tuple`` of a :class:`StepCommand` (accel, steer, action index).
        step_params: ``tuple`` of an :class:`envs.params.StepParams` (substep dt [s],
            substeps, v_max [m/s], ego geometry [m], goal radius and near-miss margins [m]).
        reward_params: ``tuple`` of an :class:`envs.params.RewardParams` (timeout [s], the
            reward weights and the reward's near-miss box of
            :class:`envs.config.RewardConfig`, the action costs and indices).
        out: ``tuple`` of a :class:`StepOutputs`: as Simulator.step's numpy path, the
            substep states, the events, the new dynamic state, terminated / truncated and
            the reward components.

    The records travel as plain tuples (numba dispatches a plain tuple through its C fast
    path, a namedtuple argument through a Python one) and are rebuilt here. Per scene, in
    order: the ego's substeps and their static events (:func:`_ego_substeps`,
    :func:`_static_events`), the exo agents' substeps (:func:`_exo_substeps`), the events
    against them (:func:`_substep_events`) and the new state; then termination and the
    reward components of every scene (:func:`_end_decision`). The
    ego's motion caps the path curvature at ``max_lateral_accel / v_hi^2`` per substep
    (grip), as :func:`envs.kinematics.bicycle_substeps`.

    The phase kernels are inlined (``inline="always"``) and take the few arrays they use,
    indexed by scene and cache slot, not views or whole records: each array handed to a
    function or sliced costs a reference-count pair, and per scene that made the step
    about 1.5 times slower.

    Work done once instead of per pair: box radii and axes (the ego's per substep, the
    obstacles' and roads' per call, an exo agent's per yaw), and the ego's motion with its
    static events (obstacles, road, goal), which depend only on the ego row, the command
    and the static arrays: kept for the last few distinct ones (a planner node's scenario
    rows mostly share one or two). Every value is computed by the same expressions as
    ``_overlap`` and the plain loops, so results are bit for bit those of computing it all
    each time.
    """
    w, cmd, o = StepWorld(*world), StepCommand(*command), StepOutputs(*out)
    p, rp = StepParams(*step_params), RewardParams(*reward_params)
    ns, dt = p.substeps, p.substep_dt_s
    boxes = _ego_boxes(p, rp)
    sa = _statics(w.obstacles, w.obstacle_present, w.roads, w.road_present, w.goal)
    cache, xc = _new_caches(ns, w.ego.shape[1], w.exo.shape[1])
    c_key, c_idx, c_fill, c_ego, c_s0 = cache.key, cache.idx, cache.fill, cache.ego, cache.s0
    c_trig, c_static, c_first = cache.trig, cache.static, cache.first
    ego, exo, ego_k, exo_k = w.ego, w.exo, o.ego_k, o.exo_k
    b_n = ego.shape[0]
    r_near = np.zeros(b_n, np.bool_)
    r_speed = np.zeros(b_n)
    _clear_outputs(w, o, ns)
    for b in range(b_n):
        if w.done[b]:
            continue
        bb = b if ego_k.shape[0] > 1 else 0  # substep buffers: per scene, or one scratch row
        bo = b if sa.obstacles.shape[0] > 1 else 0
        br = b if sa.roads.shape[0] > 1 else 0
        bg = b if sa.goal.shape[0] > 1 else 0
        a, st = cmd.accel[b], cmd.steer[b]
        slot, fresh = _cache_slot(c_key, c_idx, c_fill, ego, b, a, st, bo, br, bg)
        if fresh:
            _ego_substeps(ego, b, a, st, p, c_ego, c_s0, slot)
            c_first[slot] = _static_events(
                c_ego, c_trig, c_static, slot, sa, bo, br, bg, boxes, p.goal_radius_m
            )
        for k in range(ns):
            for c in (EX, EY, EYAW, ESPEED, ESTEER, ES):
                ego_k[bb, k, c] = c_ego[slot, k, c]
        _exo_substeps(exo, b, c_s0, slot, dt, exo_k, bb)
        _exo_radii(exo, b, xc.dims, xc.rad, boxes)
        k, hit, near, goal_hit, off, impact, r_near[b], r_speed[b] = _substep_events(
            c_ego, c_trig, c_static, slot, c_first[slot], exo_k, bb, xc, boxes,
            rp.near_miss_min_speed_mps,
        )  # fmt: skip
        o.last[b] = k
        o.crash[b] = hit
        o.near[b] = near and not hit
        o.goal_hit[b] = goal_hit
        o.off_road[b] = off
        o.impact[b] = impact
        _take_substep(ego_k, exo_k, bb, k, o.new_ego, o.new_exo, b)
    _end_decision(w, o, cmd.acc, r_near, r_speed, p, rp)


@njit(cache=True)
def pure_pursuit_kernel(ego, path, rear_to_cg, wheelbase, max_steer, min_ld, ld_per_mps):
    """Pure-pursuit steering ``[B]``, the same rule as :func:`envs.control.pure_pursuit`.

    ``path``: ``[B, P, 2]`` or ``[1, P, 2]`` shared by every scene.
    """
    b_n = ego.shape[0]
    p_n = path.shape[1]
    out = np.empty(b_n)
    for b in range(b_n):
        pb = b if path.shape[0] > 1 else 0
        yaw = ego[b, EYAW]
        c, s = math.cos(yaw), math.sin(yaw)
        rx, ry = ego[b, EX] - rear_to_cg * c, ego[b, EY] - rear_to_cg * s
        nearest, best = 0, np.inf
        for p in range(p_n):
            d = math.hypot(path[pb, p, 0] - rx, path[pb, p, 1] - ry)
            if d < best:
                best, nearest = d, p
        ld = max(min_ld, ld_per_mps * ego[b, ESPEED])
        target = p_n - 1
        for p in range(nearest, p_n):
            if math.hypot(path[pb, p, 0] - rx, path[pb, p, 1] - ry) >= ld:
                target = p
                break
        tx, ty = path[pb, target, 0] - rx, path[pb, target, 1] - ry
        alpha = (math.atan2(ty, tx) - yaw + math.pi) % (2.0 * math.pi) - math.pi
        ld_eff = max(math.hypot(tx, ty), 1e-3)
        delta = math.atan2(2.0 * wheelbase * math.sin(alpha), ld_eff)
        out[b] = min(max(delta, -max_steer), max_steer)
    return out
