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


@njit(cache=True)
def step_kernel(
    ego, exo, obstacles, obstacle_present, roads, road_present, goal, done,
    accel, steer, step_params, ego_k, exo_k, last, crash, near, goal_hit, off_road, impact,
    time_s, acc, reward_params, new_ego, new_exo, new_time, new_done, term, trunc, comps,
):  # fmt: skip
    """One decision for every scene; outputs are written into the given arrays.

    ``step_params``: ``tuple`` of an :class:`envs.params.StepParams` (substep dt [s],
    substeps, v_max [m/s], ego geometry [m], goal radius and near-miss margins [m]).
    Outputs: ``ego_k [B, S, E]``, ``exo_k [B, N, S, X]`` (states after each substep, valid
    up to ``last``; with a batch dimension of 1 they are scratch space reused per scene),
    ``last [B]`` the last substep run, and the event flags ``[B]``.
    Then, as Simulator.step's numpy path: the new dynamic state, terminated / truncated,
    and the reward components ``comps [B, 6]`` in the order of ``REWARD_NAMES``.
    ``reward_params``: ``tuple`` of an :class:`envs.params.RewardParams` (timeout [s], the
    reward weights and the reward's near-miss box of :class:`envs.config.RewardConfig`, the
    action costs and indices).
    The ego's motion caps the path curvature at ``max_lateral_accel / v_hi^2`` per substep
    (grip), as :func:`envs.kinematics.bicycle_substeps`.

    Work done once instead of per pair: box radii and axes (the ego's per substep, the
    obstacles' and roads' per call, an exo agent's per yaw), and the ego's motion with its
    static events (obstacles, road, goal), which depend only on the ego row, the command
    and the static arrays: kept for the last few distinct ones (a planner node's scenario
    rows mostly share one or two). Every value is computed by the same expressions as
    ``_overlap`` and the plain loops, so results are bit for bit those of computing it all
    each time.

    Why one 400-line kernel, not one kernel per phase: the hottest code of the project (the
    env, and every particle step of every planner's search through the driving model). It
    was split once into per-phase kernels under a short driver taking records, bit for bit
    equal, and measured slower: ``Simulator.step`` on 64 scenes 46-48 -> 67-69 us and the
    planner model's step on 32 rows 17-19 -> 22-23 us, because numba reference-counts each
    array handed to a phase kernel even when it is inlined (75 ``NRT_incref`` in the
    compiled step against 33). The split and its measurement:
    ``docs/results/kernel-split-equivalence/``. Its phases, in order: the ego's motion
    cache and substeps, the static events, the exo agents' substeps, the substep events
    (crash, near miss), the new state, then termination and the reward components.
    """
    p = StepParams(*step_params)
    dt = p.substep_dt_s
    ns = p.substeps
    v_max, lr, wb = p.max_speed_mps, p.rear_to_cg_m, p.wheelbase_m
    a_lat_max = p.max_lateral_accel_mps2
    length, width = p.length_m, p.width_m
    goal_r = p.goal_radius_m
    nm_front, nm_back, nm_side = p.near_miss_front_m, p.near_miss_back_m, p.near_miss_side_m
    rp = RewardParams(*reward_params)
    b_n = ego.shape[0]
    n_e = ego.shape[1]
    n_exo = exo.shape[1]
    n_x = exo.shape[2]
    n_obs = obstacles.shape[1]
    n_road = roads.shape[1]
    # The ego footprint and its near-miss box: half sizes and circumscribed radii.
    shift = 0.5 * (nm_front - nm_back)
    gl, gw = length + nm_front + nm_back, width + 2.0 * nm_side
    hl_e, hw_e, hl_g, hw_g = 0.5 * length, 0.5 * width, 0.5 * gl, 0.5 * gw
    ra_e = 0.5 * math.hypot(length, width)
    ra_g = 0.5 * math.hypot(gl, gw)
    # The reward's near-miss box (RewardConfig; larger than the event's).
    r_shift = 0.5 * (rp.near_miss_front_m - rp.near_miss_back_m)
    rl = length + rp.near_miss_front_m + rp.near_miss_back_m
    rw_ = width + 2.0 * rp.near_miss_side_m
    hl_r, hw_r = 0.5 * rl, 0.5 * rw_
    ra_r = 0.5 * math.hypot(rl, rw_)
    r_min_speed = rp.near_miss_min_speed_mps
    # Axes (cos, sin) and circumscribed radius of every obstacle, axes of every road.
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
    # Ego cache: key (ego row, accel, steer; static rows), substep states, S at the start
    # of each substep, per substep cos / sin of the yaw and the near-miss box centre, the
    # static events (obstacle hit, on road, at goal) up to the first one that ends the
    # decision, and that substep (ns when none does).
    c_key = np.empty((_EGO_CACHE, n_e + 2))
    c_idx = np.empty((_EGO_CACHE, 3), np.int64)
    c_ego = np.empty((_EGO_CACHE, ns, n_e))
    c_s0 = np.empty((_EGO_CACHE, ns))
    c_trig = np.empty((_EGO_CACHE, ns, 6))
    c_static = np.empty((_EGO_CACHE, ns, 3), np.bool_)
    c_first = np.empty(_EGO_CACHE, np.int64)
    n_cached, next_slot = 0, 0
    # Per exo slot: last box size and its radius terms, last yaw and its cos / sin.
    x_size = np.full((n_exo, 2), np.nan)
    x_rad = np.empty((n_exo, 5))  # crash, near-miss radius thresholds, half sizes, reward's
    x_yaw = np.full(n_exo, np.nan)
    x_cs = np.empty((n_exo, 2))
    for b in range(b_n):
        crash[b] = False
        near[b] = False
        goal_hit[b] = False
        off_road[b] = False
        impact[b] = 0.0
        last[b] = ns - 1
        new_time[b] = time_s[b]
        new_done[b] = done[b]
        term[b] = False
        trunc[b] = False
        for c in range(comps.shape[1]):
            comps[b, c] = 0.0
        if done[b]:
            for c in range(n_e):
                new_ego[b, c] = ego[b, c]
            for j in range(n_exo):
                for c in range(n_x):
                    new_exo[b, j, c] = exo[b, j, c]
            continue  # (a live scene's new state is written at the end)
        bb = b if ego_k.shape[0] > 1 else 0  # substep buffers: per scene, or one scratch row
        bo = b if obstacles.shape[0] > 1 else 0
        br = b if roads.shape[0] > 1 else 0
        bg = b if goal.shape[0] > 1 else 0
        a = accel[b]
        st = steer[b]
        slot = -1
        for ci in range(n_cached):
            if c_idx[ci, 0] != bo or c_idx[ci, 1] != br or c_idx[ci, 2] != bg:
                continue
            if not (_same(c_key[ci, n_e], a) and _same(c_key[ci, n_e + 1], st)):
                continue
            hit_c = True
            for c in range(n_e):
                if not _same(c_key[ci, c], ego[b, c]):
                    hit_c = False
                    break
            if hit_c:
                slot = ci
                break
        if slot < 0:
            slot = next_slot % _EGO_CACHE
            next_slot += 1
            n_cached = min(n_cached + 1, _EGO_CACHE)
            for c in range(n_e):
                c_key[slot, c] = ego[b, c]
            c_key[slot, n_e] = a
            c_key[slot, n_e + 1] = st
            c_idx[slot, 0] = bo
            c_idx[slot, 1] = br
            c_idx[slot, 2] = bg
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
            # Ego substeps (closed form per substep with the grip limit, as bicycle_substeps).
            for k in range(ns):
                c_s0[slot, k] = s if k == 0 else c_ego[slot, k - 1, ES]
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
                c_ego[slot, k, EX] = x
                c_ego[slot, k, EY] = y
                c_ego[slot, k, EYAW] = yaw
                c_ego[slot, k, ESPEED] = v_k
                c_ego[slot, k, ESTEER] = st
                c_ego[slot, k, ES] = s + dist
            # Static events at every substep, up to the first that ends the decision.
            k_static = ns
            for k in range(ns):
                ex, ey, eyaw = c_ego[slot, k, EX], c_ego[slot, k, EY], c_ego[slot, k, EYAW]
                ce, se = math.cos(eyaw), math.sin(eyaw)
                c_trig[slot, k, 0] = ce
                c_trig[slot, k, 1] = se
                c_trig[slot, k, 2] = ex + shift * ce
                c_trig[slot, k, 3] = ey + shift * se
                c_trig[slot, k, 4] = ex + r_shift * ce
                c_trig[slot, k, 5] = ey + r_shift * se
                ob_hit = False
                for m in range(n_obs):
                    if not obstacle_present[bo, m]:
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
                for r in range(n_road):
                    if not road_present[br, r]:
                        continue
                    cr, sr = rd_ax[br, r, 0], rd_ax[br, r, 1]
                    px, py = ex - roads[br, r, 0], ey - roads[br, r, 1]
                    if (
                        abs(px * cr + py * sr) <= 0.5 * roads[br, r, 3]
                        and abs(-px * sr + py * cr) <= 0.5 * roads[br, r, 4]
                    ):
                        on = True
                        break
                at_goal = math.hypot(ex - goal[bg, 0], ey - goal[bg, 1]) <= goal_r
                c_static[slot, k, 0] = ob_hit
                c_static[slot, k, 1] = on
                c_static[slot, k, 2] = at_goal
                if ob_hit or (not on) or at_goal:
                    k_static = k
                    break
            c_first[slot] = k_static
        for k in range(ns):
            ego_k[bb, k, EX] = c_ego[slot, k, EX]
            ego_k[bb, k, EY] = c_ego[slot, k, EY]
            ego_k[bb, k, EYAW] = c_ego[slot, k, EYAW]
            ego_k[bb, k, ESPEED] = c_ego[slot, k, ESPEED]
            ego_k[bb, k, ESTEER] = c_ego[slot, k, ESTEER]
            ego_k[bb, k, ES] = c_ego[slot, k, ES]
        # Exo substeps (trigger-then-cross, as exo_substeps); every column written once.
        for j in range(n_exo):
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
                    if along - pre_step * jj - c_s0[slot, jj] < trig:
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
            # Radius terms of a present agent's box (kept while its size repeats).
            if present > 0.5 and not (_same(x_size[j, 0], bl) and _same(x_size[j, 1], bw)):
                x_size[j, 0] = bl
                x_size[j, 1] = bw
                rb = 0.5 * math.hypot(bl, bw)
                x_rad[j, 0] = (ra_e + rb) * (ra_e + rb)
                x_rad[j, 1] = (ra_g + rb) * (ra_g + rb)
                x_rad[j, 2] = 0.5 * bl
                x_rad[j, 3] = 0.5 * bw
                x_rad[j, 4] = (ra_r + rb) * (ra_r + rb)
        # Events at every substep, stopping at the first terminal one (a crash makes the
        # near-miss flags moot, so the first hit ends the search). r_near: the reward's
        # near-miss box was entered above its minimum speed, at speed r_speed.
        k_static = c_first[slot]
        r_near = False
        r_speed = 0.0
        for k in range(ns):
            ex, ey = c_ego[slot, k, EX], c_ego[slot, k, EY]
            ce, se = c_trig[slot, k, 0], c_trig[slot, k, 1]
            gx, gy = c_trig[slot, k, 2], c_trig[slot, k, 3]
            rx, ry = c_trig[slot, k, 4], c_trig[slot, k, 5]
            v_k = c_ego[slot, k, ESPEED]
            check_r = v_k > r_min_speed
            hit = False
            for j in range(n_exo):
                if exo_k[bb, j, k, XPRESENT] <= 0.5:
                    continue
                bx, by = exo_k[bb, j, k, XX], exo_k[bb, j, k, XY]
                have_axes = False
                cb = sb = uu = un = nu = nn = 0.0
                dx, dy = bx - ex, by - ey
                byaw = exo_k[bb, j, k, XYAW]
                if not dx * dx + dy * dy > x_rad[j, 0]:
                    cb, sb, uu, un, nu, nn = _exo_axes(x_yaw, x_cs, j, byaw, ce, se)
                    have_axes = True
                    if not _separated(
                        dx, dy, ce, se, hl_e, hw_e, cb, sb, x_rad[j, 2], x_rad[j, 3],
                        uu, un, nu, nn,
                    ):  # fmt: skip
                        hit = True
                        break
                if not near[b]:
                    dx, dy = bx - gx, by - gy
                    if not dx * dx + dy * dy > x_rad[j, 1]:
                        if not have_axes:
                            cb, sb, uu, un, nu, nn = _exo_axes(x_yaw, x_cs, j, byaw, ce, se)
                            have_axes = True
                        if not _separated(
                            dx, dy, ce, se, hl_g, hw_g, cb, sb, x_rad[j, 2], x_rad[j, 3],
                            uu, un, nu, nn,
                        ):  # fmt: skip
                            near[b] = True
                if check_r and not r_near:
                    dx, dy = bx - rx, by - ry
                    if not dx * dx + dy * dy > x_rad[j, 4]:
                        if not have_axes:
                            cb, sb, uu, un, nu, nn = _exo_axes(x_yaw, x_cs, j, byaw, ce, se)
                        if not _separated(
                            dx, dy, ce, se, hl_r, hw_r, cb, sb, x_rad[j, 2], x_rad[j, 3],
                            uu, un, nu, nn,
                        ):  # fmt: skip
                            r_near = True
                            r_speed = v_k
            if hit or k == k_static:
                hit = hit or c_static[slot, k, 0]
                on = c_static[slot, k, 1]
                at_goal = c_static[slot, k, 2]
                last[b] = k
                crash[b] = hit
                off_road[b] = (not on) and not hit
                goal_hit[b] = at_goal and on and not hit
                impact[b] = ego_k[bb, k, ESPEED]
                break
        if crash[b]:
            near[b] = False
        # New state, termination and the reward components of the decision.
        k = last[b]
        for c in range(n_e):
            new_ego[b, c] = ego_k[bb, k, c]
        for j in range(n_exo):
            for c in range(n_x):
                new_exo[b, j, c] = exo_k[bb, j, k, c]
        new_time[b] = time_s[b] + (k + 1) * dt
        term[b] = crash[b] or off_road[b] or goal_hit[b]
        trunc[b] = (not term[b]) and new_time[b] >= rp.timeout_s - 1e-9
        new_done[b] = term[b] or trunc[b]
        comps[b, 0] = rp.goal if goal_hit[b] else 0.0
        if crash[b]:
            comps[b, 1] = -rp.crash * (
                rp.crash_base + (rp.crash_offset + impact[b] / v_max) ** rp.crash_exponent
            )
        elif r_near:
            if rp.near_miss_as_crash:
                comps[b, 2] = -rp.near_miss * (
                    rp.crash_base + (rp.crash_offset + r_speed / v_max) ** rp.crash_exponent
                )
            else:
                comps[b, 2] = -rp.near_miss
        comps[b, 3] = rp.speed * (new_ego[b, ESPEED] - v_max) / v_max
        if acc[b] == rp.accelerate:
            comps[b, 4] = -rp.accelerate_cost
        elif acc[b] == rp.decelerate:
            comps[b, 4] = -rp.decelerate_cost
        comps[b, 5] = -rp.off_road if off_road[b] else 0.0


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
