"""Compiled (numba) twins of the driving model's hot numpy functions.

Each kernel computes what its numpy reference computes (``tests/planners/driving/test_kernels.py``
holds them equal); the reference stays as the readable definition, and
:class:`planners.driving.model.DrivingModel` picks one by the backend switch of
:mod:`envs.backend`. The transition kernel calls the simulator's own kernels
(``envs._kernels.step_kernel``, ``pure_pursuit_kernel``), so kinematics, collisions and
rewards keep one source of truth. Constants are typed records: :class:`TransitionParams`
(here, as only the compiled transition reads it; the numpy one reads the config),
:class:`planners.driving.bounds.BoundParams` and the simulator's
:class:`envs.params.StepParams` / :class:`envs.params.RewardParams`. A kernel takes each as a
plain tuple (``tuple(record)``) and rebuilds the record in its first lines: numba
dispatches a plain tuple through its C fast path, a namedtuple argument through a Python
one (about 7 us a call, a few times per expansion).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numba import njit

from envs._kernels import pure_pursuit_kernel, step_kernel
from envs.actions import Action
from envs.config import SimConfig
from envs.control import PurePursuitConfig
from envs.params import RewardParams, StepParams
from envs.state import Ego, Exo, Phase
from planners.driving.bounds import AWAY_TOLERANCE, FORBID_EPS_MPS, BoundParams

if TYPE_CHECKING:
    from planners.driving.model import DrivingModelConfig

__all__ = [
    "TransitionParams",
    "collision_step_kernel",
    "head_on_steps_kernel",
    "lower_tr_kernel",
    "model_step_kernel",
    "obs_keys_kernel",
    "upper_heuristic_kernel",
]

_EX, _EY, _EYAW, _ESPEED = int(Ego.X), int(Ego.Y), int(Ego.YAW), int(Ego.SPEED)
_ES = int(Ego.S)
_XX, _XY, _XVX, _XVY = int(Exo.X), int(Exo.Y), int(Exo.VX), int(Exo.VY)
_XLEN, _XWID, _XPRESENT = int(Exo.LENGTH), int(Exo.WIDTH), int(Exo.PRESENT)
_XPHASE, _XCDX, _XCDY = int(Exo.PHASE), int(Exo.CROSS_DX), int(Exo.CROSS_DY)
_XPDX, _XPDY, _XPSPEED = int(Exo.PRE_DX), int(Exo.PRE_DY), int(Exo.PRE_SPEED)
_XSPEED = int(Exo.SPEED)
_P_PRE, _P_CROSS, _P_DONE = float(Phase.PRE), float(Phase.CROSS), float(Phase.DONE)
_NE, _NX = len(Ego), len(Exo)
_PP_CACHE = 8  # steering of the last few distinct ego states kept by model_step_kernel


class TransitionParams(NamedTuple):
    """Constants of the compiled transition (a numba-compatible record), from the
    :class:`DrivingModelConfig` and the ego's :class:`~envs.config.EgoConfig`.

    Attributes:
        speed_ratio: weight the speed-change outcome by p/q (the proposal differs from p).
        q_fail: chance of a failed speed change that the sample is drawn with.
        w_fail: p/q of a failed change; w_ok: (1 - p)/(1 - q) of a successful one.
        heading_noise_rad: s; use_proposals: the heading proposal is on;
            proposal_radius_m, proposal_max_bias_rad: its reach and largest bias.
        speed_bin_mps, position_bin_m: observation bins.
        rear_to_cg_m, wheelbase_m, max_steer_rad, min_lookahead_m, lookahead_per_mps:
            pure pursuit.
        maintain: the MAINTAIN action index.
        goal_reward: the simulator's goal reward, paid where a scenario reaches the
            model's local goal (``local_goal_s`` of :func:`model_step_kernel`).
        forbid_idle_changes: an ACCELERATE at top speed or a DECELERATE at standstill
            ends the scenario with the crash penalty (the reference's forbidden actions).
        max_speed_mps: v_max (the "top speed" of the forbidden ACCELERATE).
    """

    speed_ratio: bool
    q_fail: float
    w_fail: float
    w_ok: float
    heading_noise_rad: float
    use_proposals: bool
    proposal_radius_m: float
    proposal_max_bias_rad: float
    speed_bin_mps: float
    position_bin_m: float
    rear_to_cg_m: float
    wheelbase_m: float
    max_steer_rad: float
    min_lookahead_m: float
    lookahead_per_mps: float
    maintain: int
    goal_reward: float
    forbid_idle_changes: bool
    max_speed_mps: float

    @staticmethod
    def of(config: DrivingModelConfig, sim_config: SimConfig) -> TransitionParams:
        cfg, ec = config, sim_config.ego
        pp = PurePursuitConfig()
        p_fail = cfg.speed_fail_prob
        q_fail = cfg.speed_fail_proposal if cfg.use_proposals else p_fail
        return TransitionParams(
            speed_ratio=bool(cfg.use_proposals and p_fail != q_fail),
            q_fail=float(q_fail),
            w_fail=float(p_fail / q_fail if q_fail > 0 else 1.0),
            w_ok=float((1.0 - p_fail) / (1.0 - q_fail)),
            heading_noise_rad=float(cfg.heading_noise_rad),
            use_proposals=bool(cfg.use_proposals),
            proposal_radius_m=float(cfg.proposal_radius_m),
            proposal_max_bias_rad=float(cfg.proposal_max_bias_rad),
            speed_bin_mps=float(cfg.speed_bin_mps),
            position_bin_m=float(cfg.position_bin_m),
            rear_to_cg_m=float(ec.rear_to_cg_m),
            wheelbase_m=float(ec.wheelbase_m),
            max_steer_rad=float(ec.max_steer_rad),
            min_lookahead_m=float(pp.min_lookahead_m),
            lookahead_per_mps=float(pp.lookahead_per_mps),
            maintain=int(Action.MAINTAIN),
            goal_reward=float(sim_config.reward.goal),
            forbid_idle_changes=bool(cfg.forbid_idle_changes),
            max_speed_mps=float(ec.max_speed_mps),
        )


@njit(cache=True, inline="always")
def _collision_step_row(ego, exo, ego_length, ego_width, horizon_s, dt_s):
    """``collision_step_kernel`` for one scenario: ``ego [len(Ego)]``, ``exo [N, len(Exo)]``."""
    out = np.inf
    c, s = math.cos(ego[_EYAW]), math.sin(ego[_EYAW])
    v = ego[_ESPEED]
    for j in range(exo.shape[0]):
        o = exo[j]
        if o[_XPRESENT] <= 0.5:
            continue
        dx, dy = o[_XX] - ego[_EX], o[_XY] - ego[_EY]
        px, py = dx * c + dy * s, -dx * s + dy * c
        vx = o[_XVX] * c + o[_XVY] * s - v
        vy = -o[_XVX] * s + o[_XVY] * c
        if not px * vx + py * vy < 0.0:
            continue
        t_lo, t_hi = 0.0, horizon_s
        for p, vel, half in (
            (px, vx, 0.5 * (ego_length + o[_XLEN])),
            (py, vy, 0.5 * (ego_width + o[_XWID])),
        ):
            if abs(vel) < 1e-9:
                if abs(p) > half:
                    t_lo, t_hi = np.inf, -np.inf
                continue
            t1, t2 = (-half - p) / vel, (half - p) / vel
            t_lo = max(t_lo, min(t1, t2))
            t_hi = min(t_hi, max(t1, t2))
        if t_lo <= t_hi:
            k = max(math.ceil(t_lo / dt_s - 1e-9), 1.0)
            out = min(out, k)
    return out


@njit(cache=True)
def collision_step_kernel(ego, exo, bounds):
    """First decision (1-based) of a constant-velocity collision, inf if none: the twin of
    ``driving_bounds.collision_step_numpy`` (``bounds``: ``tuple`` of a ``BoundParams``).

    ``ego``: ``[n, len(Ego)]``; ``exo``: ``[n, N, len(Exo)]``; returns ``[n]``.
    """
    n = ego.shape[0]
    out = np.empty(n)
    p = BoundParams(*bounds)
    for i in range(n):
        out[i] = _collision_step_row(
            ego[i], exo[i], p.ego_length_m, p.ego_width_m, p.ltr_horizon_s, p.decision_dt_s
        )
    return out


_MIX = np.uint64(0x9E3779B97F4A7C15)
_ABSENT = np.int64(np.iinfo(np.int64).min // 2)


@njit(cache=True)
def obs_keys_kernel(ego_speed, exo_xy, exo_present, speed_bin, position_bin):
    """The same hash as ``driving_model.obs_keys_numpy`` (speed bin, then x and y cell per
    agent)."""
    n, m = exo_xy.shape[0], exo_xy.shape[1]
    out = np.empty(n, dtype=np.uint64)
    shift = np.uint64(29)
    for i in range(n):
        h = np.uint64(0)
        h = (h ^ np.uint64(np.int64(math.floor(ego_speed[i] / speed_bin)))) * _MIX
        h ^= h >> shift
        for j in range(m):
            for d in range(2):
                if exo_present[i, j]:
                    cell = np.int64(math.floor(exo_xy[i, j, d] / position_bin))
                else:
                    cell = _ABSENT
                h = (h ^ np.uint64(cell)) * _MIX
                h ^= h >> shift
        out[i] = h
    return out.view(np.int64)


def _envs_stamp() -> str:
    """sha256 of the simulator's kernel and column sources.

    numba's cache does not notice a change in a jitted function of another file that a
    cached kernel calls (it keeps the old code), but it does hash a kernel's closure: the
    transition kernel closes over this stamp, so an edit of ``envs/_kernels.py`` or
    ``envs/state.py`` recompiles it.
    """
    import envs._kernels
    import envs.state

    h = hashlib.sha256()
    for mod in (envs._kernels, envs.state):
        h.update(Path(str(mod.__file__)).read_bytes())
    return h.hexdigest()


def _make_model_step_kernel(envs_stamp: str) -> Any:
    """The compiled transition kernel, closing over ``envs_stamp`` (see _envs_stamp).

    The factory's body is the kernel, and the kernel stays one function: it is the hot loop
    of every planner's search (one call per expansion, every particle), and handing arrays
    to phase kernels costs numba a reference-count pair each (measured on the simulator's
    step kernel, ``docs/results/kernel-split-equivalence/``: 45 % slower when split); a
    helper cached on its own would also escape the ``envs_stamp`` cache key and keep
    running stale simulator code. Its phases, in order: speed failures, pedestrian
    headings, pure-pursuit steering, the simulator's step, the local-goal check, the
    observation keys.
    """

    @njit(cache=True)
    def model_step_kernel(
        states, actions, uniforms, n_exo, transition, accel_table, path, obstacles,
        obstacle_present, roads, road_present, goal, step_params, reward_params, local_goal_s,
        grip_s, grip_v,
    ):  # fmt: skip
        """One decision of n packed scenario rows: the twin of ``DrivingModel._step_numpy``.

        Speed-failure sampling and its p/q, the walking pedestrians' heading noise and
        proposal (as ``DrivingModel._walk_headings``), pure-pursuit steering along ``path``
        (``[1, P, 2]``; computed once per distinct ego among the last few), the simulator's
        ``step_kernel`` (static arrays with batch dimension 1; ``step_params`` /
        ``reward_params`` the simulator's ``kernel_params``) and the observation hash
        (``obs_keys_kernel``). A forbidden command (``forbid_idle_changes``) ends its
        scenario with the crash penalty at the current speed. A scenario that is still
        running when its ego's odometer S reaches ``local_goal_s`` (inf: no local goal)
        ends with the goal reward if its speed is within the grip profile ``(grip_s,
        grip_v)`` there (``driving_bounds.profile_speed``; empty: no check), else with the
        off-road penalty (the car can no longer slow down for the curve ahead).

        Args:
            states: ``[n, C]`` packed rows (``StateLayout(n_exo)``); actions ``[n]`` int64;
                uniforms ``[n, 1 + 2 n_exo]``.
            transition: ``tuple`` of the model's ``TransitionParams``.
            accel_table: ``[A]`` m/s^2 acceleration of each action.
        Returns:
            ``(next_states [n, C], rewards [n], terminal [n], obs_keys [n], importance [n])``.
        """
        envs_stamp  # noqa: B018 (in the closure, so in numba's cache key)
        n = states.shape[0]
        eo, xo = 0, _NE
        go = _NE + n_exo * _NX
        to = go + n_exo
        tp = TransitionParams(*transition)
        maintain = tp.maintain
        q_fail = tp.q_fail
        speed_ratio = tp.speed_ratio
        s = tp.heading_noise_rad
        use_prop = tp.use_proposals
        radius, max_bias = tp.proposal_radius_m, tp.proposal_max_bias_rad
        ego = np.empty((n, _NE))
        exo = np.empty((n, n_exo, _NX))
        time_s = np.empty(n)
        done = np.zeros(n, dtype=np.bool_)
        executed = np.empty(n, dtype=np.int64)
        accel = np.empty(n)
        steer = np.empty(n)
        ratio = np.empty(n)
        cached = np.empty((_PP_CACHE, 4))  # X, Y, YAW, SPEED of recent distinct egos
        cached_steer = np.empty(_PP_CACHE)
        n_cached, next_slot = 0, 0
        for i in range(n):
            row = states[i]
            for c in range(_NE):
                ego[i, c] = row[eo + c]
            for j in range(n_exo):
                for c in range(_NX):
                    exo[i, j, c] = row[xo + j * _NX + c]
            time_s[i] = row[to]
            # Speed-change failure: sampled from q (proposal) or p, weighted p/q.
            a = actions[i]
            change = a != maintain
            failed = change and uniforms[i, 0] < q_fail
            r = 1.0
            if speed_ratio and change:
                r = tp.w_fail if failed else tp.w_ok
            executed[i] = maintain if failed else a
            accel[i] = accel_table[executed[i]]
            # Heading of every walking pedestrian (proposal near the car), in place.
            h = 1.0
            if s > 0.0:
                for j in range(n_exo):
                    o = exo[i, j]
                    if not (o[_XPRESENT] > 0.5 and o[_XPHASE] == _P_CROSS):
                        continue
                    u1, u2 = uniforms[i, 1 + j], uniforms[i, 1 + n_exo + j]
                    z = math.sqrt(-2.0 * math.log1p(-u1)) * math.cos(2.0 * math.pi * u2)
                    g = row[go + j]
                    mean = g
                    biased = False
                    if use_prop:
                        rx, ry = ego[i, _EX] - o[_XX], ego[i, _EY] - o[_XY]
                        if math.hypot(rx, ry) < radius:
                            d = (math.atan2(ry, rx) - g + math.pi) % (2.0 * math.pi) - math.pi
                            mean = g + min(max(d, -max_bias), max_bias)
                            biased = True
                    theta = mean + s * z
                    if biased:
                        h *= math.exp((-0.5 * ((theta - g) / s) ** 2) + 0.5 * z**2)
                    o[_XCDX] = math.cos(theta)
                    o[_XCDY] = math.sin(theta)
            ratio[i] = r * h
            # Pure pursuit, reused for an ego seen in one of the last few distinct rows (the
            # rows of a node mostly share one or two ego states).
            hit = -1
            for c in range(n_cached):
                if (
                    ego[i, _EX] == cached[c, 0]
                    and ego[i, _EY] == cached[c, 1]
                    and ego[i, _EYAW] == cached[c, 2]
                    and ego[i, _ESPEED] == cached[c, 3]
                ):
                    hit = c
                    break
            if hit >= 0:
                steer[i] = cached_steer[hit]
            else:
                steer[i] = pure_pursuit_kernel(
                    ego[i : i + 1], path, tp.rear_to_cg_m, tp.wheelbase_m, tp.max_steer_rad,
                    tp.min_lookahead_m, tp.lookahead_per_mps,
                )[0]  # fmt: skip
                slot = next_slot % _PP_CACHE
                next_slot += 1
                n_cached = min(n_cached + 1, _PP_CACHE)
                cached[slot, 0] = ego[i, _EX]
                cached[slot, 1] = ego[i, _EY]
                cached[slot, 2] = ego[i, _EYAW]
                cached[slot, 3] = ego[i, _ESPEED]
                cached_steer[slot] = steer[i]
        ns = StepParams(*step_params).substeps
        ego_k = np.empty((1, ns, _NE))
        exo_k = np.empty((1, n_exo, ns, _NX))
        last = np.empty(n, np.int64)
        crash = np.empty(n, np.bool_)
        near = np.empty(n, np.bool_)
        goal_hit = np.empty(n, np.bool_)
        off_road = np.empty(n, np.bool_)
        term = np.empty(n, np.bool_)
        trunc = np.empty(n, np.bool_)
        new_done = np.empty(n, np.bool_)
        impact = np.empty(n)
        new_time = np.empty(n)
        new_ego = np.empty((n, _NE))
        new_exo = np.empty((n, n_exo, _NX))
        comps = np.empty((n, 6))
        step_kernel(
            ego, exo, obstacles, obstacle_present, roads, road_present, goal, done, accel, steer,
            step_params, ego_k, exo_k, last, crash, near, goal_hit, off_road, impact, time_s,
            executed, reward_params, new_ego, new_exo, new_time, new_done, term, trunc, comps,
        )  # fmt: skip
        nxt = states.copy()
        rewards = np.empty(n)
        terminal = np.empty(n, np.bool_)
        exo_xy = np.empty((n, n_exo, 2))
        present = np.empty((n, n_exo), np.bool_)
        rp = RewardParams(*reward_params)
        for i in range(n):
            for c in range(_NE):
                nxt[i, eo + c] = new_ego[i, c]
            for j in range(n_exo):
                for c in range(_NX):
                    nxt[i, xo + j * _NX + c] = new_exo[i, j, c]
                exo_xy[i, j, 0] = new_exo[i, j, _XX]
                exo_xy[i, j, 1] = new_exo[i, j, _XY]
                present[i, j] = new_exo[i, j, _XPRESENT] > 0.5
            nxt[i, to] = new_time[i]
            # The simulator's reward (components summed in order), with the action cost (the
            # simulator's, per action) paid for the command, also when the change fails.
            total = 0.0
            for c in range(comps.shape[1]):
                total += comps[i, c]
            cost = 0.0
            if actions[i] == rp.accelerate:
                cost = rp.accelerate_cost
            elif actions[i] == rp.decelerate:
                cost = rp.decelerate_cost
            rewards[i] = (total - comps[i, 4]) - cost
            terminal[i] = term[i] or trunc[i]
            v0 = ego[i, _ESPEED]
            if tp.forbid_idle_changes and not terminal[i] and (
                (actions[i] == rp.accelerate and v0 >= tp.max_speed_mps - FORBID_EPS_MPS)
                or (actions[i] == rp.decelerate and v0 <= FORBID_EPS_MPS)
            ):
                v_rel = v0 / tp.max_speed_mps
                rewards[i] = -rp.crash * (
                    rp.crash_base + (rp.crash_offset + v_rel) ** rp.crash_exponent
                )
                terminal[i] = True
            if not terminal[i] and new_ego[i, _ES] >= local_goal_s:
                ok = True
                n_grip = grip_s.shape[0]
                if n_grip > 0:
                    k = min(np.searchsorted(grip_s, new_ego[i, _ES]), n_grip - 1)
                    ok = new_ego[i, _ESPEED] <= grip_v[k]
                rewards[i] += tp.goal_reward if ok else -rp.off_road
                terminal[i] = True
        keys = obs_keys_kernel(
            new_ego[:, _ESPEED], exo_xy, present, tp.speed_bin_mps, tp.position_bin_m
        )
        return nxt, rewards, terminal, keys, ratio

    return model_step_kernel


model_step_kernel = _make_model_step_kernel(_envs_stamp())


@njit(cache=True, inline="always")
def _steps_left(time_s, p):
    return max(math.ceil((p.timeout_s - time_s) / p.decision_dt_s - 1e-9), 0.0)


@njit(cache=True, inline="always")
def _remaining(ego_s, p):
    return max(p.root_remaining_m - (ego_s - p.root_s_m), 0.0)


@njit(cache=True, inline="always")
def _to_goal(ego_s, p):
    """``driving_bounds.to_goal_m`` of one scenario."""
    real = max(_remaining(ego_s, p) - p.goal_radius_m, 0.0)
    return min(real, max(p.local_goal_m - (ego_s - p.root_s_m), 0.0))


@njit(cache=True, inline="always")
def _head_on_steps_row(ego, exo, goal_heading, p):
    """``head_on_steps_kernel`` for one scenario: ``ego [len(Ego)]``, ``exo [N, len(Exo)]``,
    ``goal_heading [N]``; ``p`` a ``BoundParams``."""
    out = np.inf
    hx, hy = math.cos(ego[_EYAW]), math.sin(ego[_EYAW])
    v = ego[_ESPEED]
    for j in range(exo.shape[0]):
        o = exo[j]
        if o[_XPRESENT] <= 0.5:
            continue
        dx, dy = o[_XX] - ego[_EX], o[_XY] - ego[_EY]
        if not dx * hx + dy * hy > 0.0:
            continue
        if o[_XPHASE] == _P_PRE and o[_XPSPEED] > 0.0:
            ux, uy = o[_XPDX], o[_XPDY]
        else:
            g = goal_heading[j]
            ux, uy = math.cos(g), math.sin(g)
        stopped = o[_XPHASE] == _P_DONE or not o[_XSPEED] > 0.0
        speed = 0.0 if stopped else o[_XSPEED]
        along_u = ux * hx + uy * hy
        approaching = not stopped and not along_u > AWAY_TOLERANCE
        in_path = (
            p.in_path
            and abs(dy * hx - dx * hy) <= 0.5 * (p.ego_width_m + o[_XWID])
            and v > along_u * speed
        )
        if not (approaching or in_path):
            continue
        gap = max(math.hypot(dx, dy) - p.contact_m, 0.0)
        closing = speed + v + p.closing_margin_mps
        out = min(out, float(math.ceil(gap / (closing * p.decision_dt_s))))
    return out


@njit(cache=True)
def head_on_steps_kernel(states, n_exo, bounds):
    """Fewest decisions to a head-on collision of each packed row ``[n]`` (inf if none):
    the twin of ``driving_bounds.head_on_steps_numpy``."""
    p = BoundParams(*bounds)
    n = states.shape[0]
    out = np.empty(n)
    go = _NE + n_exo * _NX
    for i in range(n):
        row = states[i]
        exo = row[_NE:go].reshape((n_exo, _NX))
        out[i] = _head_on_steps_row(row[:_NE], exo, row[go : go + n_exo], p)
    return out


@njit(cache=True)
def lower_tr_kernel(states, n_exo, bounds):
    """L_tr of each packed scenario row ``[n]``: the twin of
    ``driving_bounds.lower_tr_numpy`` (``bounds``: ``tuple`` of a ``BoundParams``), the
    paper's head-on bound if ``paper_lower`` else the "crossing" one."""
    p = BoundParams(*bounds)
    n = states.shape[0]
    out = np.empty(n)
    gamma, dt, v_max = p.discount, p.decision_dt_s, p.max_speed_mps
    go = _NE + n_exo * _NX
    to = go + n_exo
    for i in range(n):
        row = states[i]
        ego = row[:_NE]
        exo = row[_NE:go].reshape((n_exo, _NX))
        v = ego[_ESPEED]
        steps_left = _steps_left(row[to], p)
        r_speed = p.speed_weight * (v - v_max) / v_max
        crash = -p.crash * (p.crash_base + (p.crash_offset + v / v_max) ** p.crash_exponent)
        if p.paper_lower:
            m = _head_on_steps_row(ego, exo, row[go:to], p)
            if m < np.inf:
                out[i] = r_speed * ((1.0 - gamma**m) / (1.0 - gamma)) + gamma**m * crash
            else:
                out[i] = r_speed * ((1.0 - gamma**steps_left) / (1.0 - gamma))
            continue
        k_col = _collision_step_row(ego, exo, p.ego_length_m, p.ego_width_m, p.ltr_horizon_s, dt)
        remaining = _to_goal(ego[_ES], p)
        if v > 1e-3:
            k_goal = max(math.ceil(remaining / (v * dt)), 1.0)
        else:
            k_goal = np.inf
        if k_col <= min(k_goal, steps_left):
            m = k_col - 1.0
            out[i] = r_speed * ((1.0 - gamma**m) / (1.0 - gamma)) + gamma**m * crash
        elif k_goal <= steps_left:
            out[i] = (
                r_speed * ((1.0 - gamma**k_goal) / (1.0 - gamma))
                + gamma ** (k_goal - 1.0) * p.goal_reward
            )
        else:
            out[i] = r_speed * ((1.0 - gamma**steps_left) / (1.0 - gamma))
    return out


@njit(cache=True)
def upper_heuristic_kernel(states, n_exo, bounds):
    """Goal-reward upper bound of each packed scenario row ``[n]``: the twin of
    ``driving_bounds.upper_heuristic_numpy`` (``bounds``: ``tuple`` of a ``BoundParams``)."""
    p = BoundParams(*bounds)
    n = states.shape[0]
    out = np.empty(n)
    dt, v_max, a = p.decision_dt_s, p.max_speed_mps, p.accel_mps2
    to = _NE + n_exo * _NX + n_exo
    for i in range(n):
        row = states[i]
        v = min(row[_ESPEED], v_max)
        rem = _to_goal(row[_ES], p)
        t1 = (v_max - v) / a
        d1 = v * t1 + 0.5 * a * t1**2
        if rem <= d1:
            t_goal = (-v + math.sqrt(v**2 + 2.0 * a * rem)) / a
        else:
            t_goal = t1 + (rem - d1) / v_max
        k_min = max(math.ceil(t_goal / dt - 1e-9), 1.0)
        if k_min <= _steps_left(row[to], p):
            out[i] = p.discount ** (k_min - 1.0) * p.goal_reward
        else:
            out[i] = 0.0
    return out
