"""Compiled (numba) kernel of one simulator decision, the fast twin of the numpy path.

:meth:`envs.sim.Simulator.step` has two backends that compute the same thing: the numpy
reference (vectorised over scenes, substeps and agents; easy to read) and this kernel
(plain loops compiled by numba, which avoids numpy's per-call overhead that dominates
small batches). ``tests/envs/test_kernels.py`` holds them equal on random worlds.

Static arrays (obstacles, roads, goal) may have a batch dimension of 1, shared by every
scene: the planner's K scenario particles of one scene use that.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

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
    _XKIND,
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


@njit(cache=True, inline="always")
def _overlap(ax, ay, ayaw, al, aw, bx, by, byaw, bl, bw):
    """Separating-axis test of two oriented boxes (same rule as geometry.boxes_overlap)."""
    dx, dy = bx - ax, by - ay
    ra = 0.5 * math.hypot(al, aw)
    rb = 0.5 * math.hypot(bl, bw)
    if dx * dx + dy * dy > (ra + rb) * (ra + rb):
        return False
    ca, sa = math.cos(ayaw), math.sin(ayaw)
    cb, sb = math.cos(byaw), math.sin(byaw)
    hla, hwa, hlb, hwb = 0.5 * al, 0.5 * aw, 0.5 * bl, 0.5 * bw
    uu = abs(ca * cb + sa * sb)
    un = abs(-ca * sb + sa * cb)
    nu = abs(-sa * cb + ca * sb)
    nn = abs(sa * sb + ca * cb)
    if abs(dx * ca + dy * sa) > hla + hlb * uu + hwb * un:
        return False
    if abs(-dx * sa + dy * ca) > hwa + hlb * nu + hwb * nn:
        return False
    if abs(dx * cb + dy * sb) > hlb + hla * uu + hwa * nu:
        return False
    return not abs(-dx * sb + dy * cb) > hwb + hla * un + hwa * nn


@njit(cache=True)
def step_kernel(
    ego, exo, obstacles, obstacle_present, roads, road_present, goal, done,
    accel, steer, params, ego_k, exo_k, last, crash, near, goal_hit, off_road, impact,
    time_s, acc, rparams, new_ego, new_exo, new_time, new_done, term, trunc, comps,
):  # fmt: skip
    """One decision for every scene; outputs are written into the given arrays.

    ``params``: dt, substeps, v_max, l_r, wheelbase, length, width, goal radius,
    near-miss front, back and side margins.
    Outputs: ``ego_k [B, S, E]``, ``exo_k [B, N, S, X]`` (states after each substep, valid
    up to ``last``; with a batch dimension of 1 they are scratch space reused per scene),
    ``last [B]`` the last substep run, and the event flags ``[B]``.
    Then, as Simulator.step's numpy path: the new dynamic state, terminated / truncated,
    and the reward components ``comps [B, 6]`` in the order of ``REWARD_NAMES``.
    ``rparams``: timeout, goal, crash, crash base, offset, exponent, near miss, speed,
    action change and off-road weights; the MAINTAIN action index.
    """
    dt = params[0]
    ns = int(params[1])
    v_max, lr, wb, length, width = params[2], params[3], params[4], params[5], params[6]
    goal_r, nm_front, nm_back, nm_side = params[7], params[8], params[9], params[10]
    b_n = ego.shape[0]
    n_exo = exo.shape[1]
    ego_s_start = np.empty(ns)
    for b in range(b_n):
        crash[b] = False
        near[b] = False
        goal_hit[b] = False
        off_road[b] = False
        impact[b] = 0.0
        last[b] = ns - 1
        for c in range(ego.shape[1]):
            new_ego[b, c] = ego[b, c]
        for j in range(exo.shape[1]):
            for c in range(exo.shape[2]):
                new_exo[b, j, c] = exo[b, j, c]
        new_time[b] = time_s[b]
        new_done[b] = done[b]
        term[b] = False
        trunc[b] = False
        for c in range(comps.shape[1]):
            comps[b, c] = 0.0
        if done[b]:
            continue
        bb = b if ego_k.shape[0] > 1 else 0  # substep buffers: per scene, or one scratch row
        bo = b if obstacles.shape[0] > 1 else 0
        br = b if roads.shape[0] > 1 else 0
        bg = b if goal.shape[0] > 1 else 0
        v0 = ego[b, ESPEED]
        a = accel[b]
        if a != 0.0:
            v_lim = v_max if a >= 0.0 else 0.0
            t_sat = max((v_lim - v0) / a, 0.0)
            finite = True
        else:
            v_lim = 0.0
            t_sat = np.inf
            finite = False
        beta = math.atan(lr / wb * math.tan(steer[b]))
        yaw_per_m = math.sin(beta) / lr
        x, y, yaw, s = ego[b, EX], ego[b, EY], ego[b, EYAW], ego[b, ES]
        yaw0 = yaw
        dist_prev = 0.0
        # Ego substeps (closed form per substep, as bicycle_substeps).
        for k in range(ns):
            ego_s_start[k] = s if k == 0 else ego_k[bb, k - 1, ES]
            t = (k + 1) * dt
            t_ramp = min(t, t_sat)
            dist = v0 * t_ramp + 0.5 * a * t_ramp * t_ramp
            if finite and t > t_sat:
                dist += (t - t_sat) * v_lim
            ds = dist - dist_prev
            dist_prev = dist
            new_yaw = yaw0 + yaw_per_m * dist
            dyaw = yaw_per_m * ds
            half = 0.5 * dyaw
            sinc = 1.0 if abs(half) < 1e-12 else math.sin(half) / half
            chord = ds * sinc
            mid = new_yaw - half + beta
            x += chord * math.cos(mid)
            y += chord * math.sin(mid)
            ego_k[bb, k, EX] = x
            ego_k[bb, k, EY] = y
            ego_k[bb, k, EYAW] = new_yaw
            ego_k[bb, k, ESPEED] = min(max(v0 + a * t, 0.0), v_max)
            ego_k[bb, k, ESTEER] = steer[b]
            ego_k[bb, k, ES] = s + dist
        # Exo substeps (trigger-then-cross, as exo_substeps).
        for j in range(n_exo):
            row = exo[b, j]
            phase = row[XPHASE]
            pre = phase == P_PRE and row[XPRESENT] > 0.5
            pre_step = row[XPSPEED] * dt
            first = 0
            if pre:
                first = ns
                for jj in range(ns):
                    if row[XALONG] - pre_step * jj - ego_s_start[jj] < row[XTRIG]:
                        first = jj
                        break
            for k in range(ns):
                out = exo_k[bb, j, k]
                for c in range(row.shape[0]):
                    out[c] = row[c]
                kk = k + 1.0
                n_pre = min(kk, float(first))
                n_cross = kk - n_pre
                crossing = phase == P_CROSS or (pre and n_cross > 0)
                walked = min(row[XCSPEED] * dt * n_cross, row[XCLEFT]) if crossing else 0.0
                pre_d = pre_step * n_pre if pre else 0.0
                out[XX] = row[XX] + row[XPDX] * pre_d + row[XCDX] * walked
                out[XY] = row[XY] + row[XPDY] * pre_d + row[XCDY] * walked
                out[XALONG] = row[XALONG] - pre_d
                left = row[XCLEFT] - walked
                out[XCLEFT] = left
                done_now = crossing and left <= 1e-9
                if done_now:
                    out[XPHASE] = P_DONE
                elif crossing:
                    out[XPHASE] = P_CROSS
                if crossing and not done_now:
                    sp = row[XCSPEED]
                elif pre and not crossing:
                    sp = row[XPSPEED]
                else:
                    sp = 0.0
                if crossing:
                    ddx, ddy = row[XCDX], row[XCDY]
                else:
                    ddx, ddy = row[XPDX], row[XPDY]
                out[XSPEED] = sp
                out[XVX] = sp * ddx
                out[XVY] = sp * ddy
                if sp > 0.0:
                    out[XYAW] = math.atan2(ddy, ddx)
        # Events at every substep, stopping at the first terminal one.
        for k in range(ns):
            ex, ey, eyaw = ego_k[bb, k, EX], ego_k[bb, k, EY], ego_k[bb, k, EYAW]
            c, s_ = math.cos(eyaw), math.sin(eyaw)
            shift = 0.5 * (nm_front - nm_back)
            gx, gy = ex + shift * c, ey + shift * s_
            gl, gw = length + nm_front + nm_back, width + 2.0 * nm_side
            hit = False
            for j in range(n_exo):
                o = exo_k[bb, j, k]
                if o[XPRESENT] <= 0.5:
                    continue
                if _overlap(ex, ey, eyaw, length, width, o[XX], o[XY], o[XYAW], o[XLEN], o[XWID]):
                    hit = True
                if _overlap(gx, gy, eyaw, gl, gw, o[XX], o[XY], o[XYAW], o[XLEN], o[XWID]):
                    near[b] = True
            for m in range(obstacles.shape[1]):
                if not obstacle_present[bo, m]:
                    continue
                ob = obstacles[bo, m]
                if _overlap(ex, ey, eyaw, length, width, ob[0], ob[1], ob[2], ob[3], ob[4]):
                    hit = True
            on = False
            for r in range(roads.shape[1]):
                if not road_present[br, r]:
                    continue
                rd = roads[br, r]
                cr, sr = math.cos(rd[2]), math.sin(rd[2])
                px, py = ex - rd[0], ey - rd[1]
                if abs(px * cr + py * sr) <= 0.5 * rd[3] and abs(-px * sr + py * cr) <= 0.5 * rd[4]:
                    on = True
                    break
            at_goal = math.hypot(ex - goal[bg, 0], ey - goal[bg, 1]) <= goal_r
            if hit or (not on) or at_goal:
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
        for c in range(ego.shape[1]):
            new_ego[b, c] = ego_k[bb, k, c]
        for j in range(exo.shape[1]):
            for c in range(exo.shape[2]):
                new_exo[b, j, c] = exo_k[bb, j, k, c]
        new_time[b] = time_s[b] + (k + 1) * dt
        term[b] = crash[b] or off_road[b] or goal_hit[b]
        trunc[b] = (not term[b]) and new_time[b] >= rparams[0] - 1e-9
        new_done[b] = term[b] or trunc[b]
        comps[b, 0] = rparams[1] if goal_hit[b] else 0.0
        if crash[b]:
            comps[b, 1] = -rparams[2] * (
                rparams[3] + (rparams[4] + impact[b] / v_max) ** rparams[5]
            )
        comps[b, 2] = -rparams[6] if near[b] else 0.0
        comps[b, 3] = rparams[7] * (new_ego[b, ESPEED] - v_max) / v_max
        comps[b, 4] = -rparams[8] if acc[b] != int(rparams[10]) else 0.0
        comps[b, 5] = -rparams[9] if off_road[b] else 0.0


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
