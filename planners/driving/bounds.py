"""The hand-made bounds of the driving POMDP in numpy (IS-DESPOTp; REFERENCE.md 2, 3 and 8).

The readable references of the compiled bound kernels in :mod:`planners.driving._kernels`
(``tests/planners/driving/test_kernels.py`` holds them equal); :class:`DrivingModel
<planners.driving.model.DrivingModel>` picks one by the backend switch of
:mod:`envs.backend`. Both read one typed record, :class:`BoundParams`.

* :func:`lower_paper_numpy`, the paper's L_tr (Sec. III-C, "the collision penalty
  discounted by the number of steps until an exo-agent and ego-car moving towards each
  other collide first"), as the reference's particle lower bound computes it: a
  pessimistic head-on collision with the nearest approaching agent, never a goal reward
  (the definition is in the function's docstring). The default.
* :func:`lower_tr_numpy`, the "crossing" variant kept as an option: a crash only where the
  constant-velocity paths actually meet, else the value of keeping the speed to the goal,
  goal reward included (optimistic: at top speed it equals the upper bound).
* :func:`upper_heuristic_numpy`, U: gamma**(k_min - 1) R_goal, k_min the fewest decisions
  to the goal (the route's, or the model's local goal, :func:`to_goal_m`) at full
  acceleration (0 if the goal cannot be reached before the timeout);
  every other reward component is <= 0, so this bounds the value from above.

Reward terms are the simulator's (:class:`envs.config.RewardConfig` through
:meth:`BoundParams.of`). All values are per-scenario *local* values (from the scenario's
own time on).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from envs.actions import Action
from envs.config import SimConfig
from envs.state import Ego, Exo, Phase

__all__ = [
    "AWAY_TOLERANCE",
    "FORBID_EPS_MPS",
    "HEAD_ON_CONTACT_M",
    "HEAD_ON_MARGIN_MPS",
    "BoundParams",
    "collision_step_numpy",
    "grip_speed_profile",
    "head_on_steps_numpy",
    "lower_crossing_numpy",
    "lower_paper_numpy",
    "lower_tr_numpy",
    "profile_speed",
    "remaining_m",
    "steps_left",
    "to_goal_m",
    "upper_heuristic_numpy",
]


HEAD_ON_CONTACT_M = 3.25
"""[m] the reference's head-on contact distance (about half the car plus half a person)."""
HEAD_ON_MARGIN_MPS = 0.3
"""[m/s] added to the closing speed of the head-on approach (the reference's margin)."""
AWAY_TOLERANCE = 1e-6
"""An agent moves away when its direction's component along the ego heading exceeds this:
a crossing exactly perpendicular to the ego (the belief's -90 / +90 degree headings, whose
cosine is +-6e-17) counts as approaching, whatever the rounding."""


FORBID_EPS_MPS = 1e-6
"""[m/s] "at top speed" / "at standstill" of the model's forbidden commands (within this of
v_max / 0; :attr:`planners.driving.model.DrivingModelConfig.forbid_idle_changes`)."""


class BoundParams(NamedTuple):
    """Constants of the bounds of one decision (a numba-compatible record).

    Attributes:
        discount: gamma per decision.
        decision_dt_s: [s] per decision; timeout_s: [s] episode limit.
        max_speed_mps: v_max.
        root_remaining_m: route left at the root; root_s_m: the ego's S at the root (the
            route left at a scenario is ``root_remaining_m - (S - root_s_m)``).
        goal_radius_m: the goal counts within this distance.
        goal_reward, speed_weight: reward weights; crash, crash_base, crash_offset,
            crash_exponent: crash penalty -crash (base + (offset + v / v_max) ** exponent).
        ego_length_m, ego_width_m: the ego footprint.
        ltr_horizon_s: look-ahead of the "crossing" L_tr's collision test.
        accel_mps2: full acceleration (the upper bound's ramp).
        paper_lower: L_tr is the paper's head-on bound (else the "crossing" variant).
        contact_m, closing_margin_mps: the head-on bound's contact distance and speed margin.
        in_path: the head-on bound also counts agents in the ego's path that it closes in
            on, stopped or moving away (see :func:`lower_paper_numpy`).
        local_goal_m: the planner model's local goal, this far along the route from the
            root (inf: none; see :func:`to_goal_m`).
    """

    discount: float
    decision_dt_s: float
    timeout_s: float
    max_speed_mps: float
    root_remaining_m: float
    root_s_m: float
    goal_radius_m: float
    goal_reward: float
    speed_weight: float
    crash: float
    crash_base: float
    crash_offset: float
    crash_exponent: float
    ego_length_m: float
    ego_width_m: float
    ltr_horizon_s: float
    accel_mps2: float
    paper_lower: bool = True
    contact_m: float = HEAD_ON_CONTACT_M
    closing_margin_mps: float = HEAD_ON_MARGIN_MPS
    in_path: bool = True
    local_goal_m: float = math.inf

    @staticmethod
    def of(
        sim_config: SimConfig,
        discount: float,
        ltr_horizon_s: float,
        root_remaining_m: float,
        root_s_m: float,
        paper_lower: bool = True,
        contact_m: float = HEAD_ON_CONTACT_M,
        closing_margin_mps: float = HEAD_ON_MARGIN_MPS,
        in_path: bool = True,
        local_goal_m: float | None = None,
    ) -> BoundParams:
        sc, rw = sim_config, sim_config.reward
        return BoundParams(
            discount=float(discount),
            decision_dt_s=float(sc.timing.decision_dt_s),
            timeout_s=float(sc.timing.timeout_s),
            max_speed_mps=float(sc.ego.max_speed_mps),
            root_remaining_m=float(root_remaining_m),
            root_s_m=float(root_s_m),
            goal_radius_m=float(sc.events.goal_radius_m),
            goal_reward=float(rw.goal),
            speed_weight=float(rw.speed),
            crash=float(rw.crash),
            crash_base=float(rw.crash_base),
            crash_offset=float(rw.crash_offset),
            crash_exponent=float(rw.crash_exponent),
            ego_length_m=float(sc.ego.length_m),
            ego_width_m=float(sc.ego.width_m),
            ltr_horizon_s=float(ltr_horizon_s),
            accel_mps2=float(sc.ego.accel_mps2[int(Action.ACCELERATE)]),
            paper_lower=bool(paper_lower),
            contact_m=float(contact_m),
            closing_margin_mps=float(closing_margin_mps),
            in_path=bool(in_path),
            local_goal_m=math.inf if local_goal_m is None else float(local_goal_m),
        )


def grip_speed_profile(
    path_xy: np.ndarray, root_xy: np.ndarray, root_s_m: float, sim_config: SimConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The fastest speed from which the ego can still follow ``path_xy`` ahead, per path
    point: ``(s [P'], v [P'])``, s the ego's odometer S at the point (the root's S plus the
    arc length from the point nearest the root), for the points from that one on.

    ``v_i**2 = min_{j >= i} (a_lat_max / |kappa_j| + 2 b (s_j - s_i))``: braking at the
    DECELERATE rate b from point i, the car is no faster than the grip speed at every
    point ahead (:func:`envs.control.grip_speed_sq`, ``EgoConfig.max_lateral_accel_mps2``;
    inf on a straight path). A suffix minimum, computed in one pass.
    """
    from envs.control import grip_speed_sq

    path = np.asarray(path_xy, dtype=np.float64)
    ec = sim_config.ego
    if path.shape[0] < 3 or not math.isfinite(ec.max_lateral_accel_mps2):
        return np.zeros(0), np.zeros(0)
    first = int(np.argmin(np.hypot(path[:, 0] - root_xy[0], path[:, 1] - root_xy[1])))
    seg = np.hypot(*np.diff(path, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    brake = abs(float(ec.accel_mps2[int(Action.DECELERATE)]))
    grip_sq = grip_speed_sq(path, ec.max_lateral_accel_mps2)
    reach = grip_sq + 2.0 * brake * s  # v_i^2 = min_{j >= i} reach_j - 2 b s_i
    suffix = np.minimum.accumulate(reach[::-1])[::-1]
    v = np.sqrt(np.maximum(suffix - 2.0 * brake * s, 0.0))
    return np.ascontiguousarray(root_s_m + s[first:] - s[first]), np.ascontiguousarray(v[first:])


def profile_speed(s_profile: np.ndarray, v_profile: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``[n]`` the profile's speed at odometer ``s``: the value of the first profile point
    at or beyond it (the last point's beyond the end; inf for an empty profile)."""
    if s_profile.size == 0:
        return np.full(np.shape(s), np.inf)
    k = np.minimum(np.searchsorted(s_profile, s, side="left"), s_profile.size - 1)
    return v_profile[k]


def remaining_m(ego: np.ndarray, p: BoundParams) -> np.ndarray:
    """``[n]`` m of route left, from the root's value and the distance driven since.

    Args:
        ego: ``[n, len(Ego)]``.
    """
    return np.maximum(p.root_remaining_m - (ego[:, Ego.S] - p.root_s_m), 0.0)


def to_goal_m(ego: np.ndarray, p: BoundParams) -> np.ndarray:
    """``[n]`` m the ego still drives before a scenario ends with the goal reward: to the
    route's goal (its radius off), or to the model's local goal ``p.local_goal_m`` past the
    root, whichever comes first (never negative).

    Args:
        ego: ``[n, len(Ego)]``.
    """
    real = np.maximum(remaining_m(ego, p) - p.goal_radius_m, 0.0)
    local = np.maximum(p.local_goal_m - (ego[:, Ego.S] - p.root_s_m), 0.0)
    return np.minimum(real, local)


def steps_left(time_s: np.ndarray, p: BoundParams) -> np.ndarray:
    """``[n]`` decisions left before the timeout at episode times ``time_s`` [s]."""
    return np.maximum(np.ceil((p.timeout_s - time_s) / p.decision_dt_s - 1e-9), 0.0)


def collision_step_numpy(ego: np.ndarray, exo: np.ndarray, p: BoundParams) -> np.ndarray:
    """``[n]`` first decision (1-based) at which the ego footprint meets a pedestrian
    moving towards it under constant velocities, inf if none within ``ltr_horizon_s``.

    The footprints' Minkowski sum in the ego frame, the slab test over the horizon.

    Args:
        ego: ``[n, len(Ego)]``; exo: ``[n, N, len(Exo)]``.
    """
    dt = p.decision_dt_s
    yaw = ego[:, Ego.YAW]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    v = ego[:, Ego.SPEED][:, None]
    dx = exo[..., Exo.X] - ego[:, None, Ego.X]
    dy = exo[..., Exo.Y] - ego[:, None, Ego.Y]
    px, py = dx * c + dy * s, -dx * s + dy * c  # pedestrian in the ego frame
    vx = exo[..., Exo.VX] * c + exo[..., Exo.VY] * s - v
    vy = -exo[..., Exo.VX] * s + exo[..., Exo.VY] * c
    present = exo[..., Exo.PRESENT] > 0.5
    closing = present & (px * vx + py * vy < 0.0)
    half_l = 0.5 * (p.ego_length_m + exo[..., Exo.LENGTH])
    half_w = 0.5 * (p.ego_width_m + exo[..., Exo.WIDTH])
    t_lo = np.zeros_like(px)
    t_hi = np.full_like(px, p.ltr_horizon_s)
    for pos, vel, half in ((px, vx, half_l), (py, vy, half_w)):
        still = np.abs(vel) < 1e-9
        safe = np.where(still, 1.0, vel)
        t1, t2 = (-half - pos) / safe, (half - pos) / safe
        inside = np.abs(pos) <= half
        lo = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        hi = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        t_lo = np.maximum(t_lo, lo)
        t_hi = np.minimum(t_hi, hi)
    hit = closing & (t_lo <= t_hi)
    k = np.where(hit, np.maximum(np.ceil(t_lo / dt - 1e-9), 1.0), np.inf)
    return k.min(axis=1) if k.shape[1] else np.full(ego.shape[0], np.inf)


def _move_and_crash(v: np.ndarray, p: BoundParams) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's reward of one decision at constant speed ``v`` (the speed term; a
    MAINTAIN costs no action change) and its crash penalty at ``v``."""
    v_max = p.max_speed_mps
    r_move = p.speed_weight * (v - v_max) / v_max
    crash = -p.crash * (p.crash_base + (p.crash_offset + v / v_max) ** p.crash_exponent)
    return r_move, crash


def _geo(gamma: float, m: np.ndarray) -> np.ndarray:
    """sum_{k < m} gamma**k."""
    return (1.0 - gamma**m) / (1.0 - gamma)


def head_on_steps_numpy(
    ego: np.ndarray, exo: np.ndarray, goal_heading: np.ndarray, p: BoundParams
) -> np.ndarray:
    """``[n]`` fewest decisions m to a head-on collision with an approaching agent, inf if
    no agent qualifies (the definition is :func:`lower_paper_numpy`'s).

    Args:
        ego: ``[n, len(Ego)]``; exo: ``[n, N, len(Exo)]``; goal_heading: ``[n, N]`` rad.
    """
    yaw = ego[:, Ego.YAW]
    hx, hy = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    dx = exo[..., Exo.X] - ego[:, None, Ego.X]
    dy = exo[..., Exo.Y] - ego[:, None, Ego.Y]
    pre_moving = (exo[..., Exo.PHASE] == Phase.PRE) & (exo[..., Exo.PRE_SPEED] > 0.0)
    ux = np.where(pre_moving, exo[..., Exo.PRE_DX], np.cos(goal_heading))
    uy = np.where(pre_moving, exo[..., Exo.PRE_DY], np.sin(goal_heading))
    stopped = (exo[..., Exo.PHASE] == Phase.DONE) | ~(exo[..., Exo.SPEED] > 0.0)
    speed = np.where(stopped, 0.0, exo[..., Exo.SPEED])
    along_u = ux * hx + uy * hy
    approaching = ~stopped & ~(along_u > AWAY_TOLERANCE)
    v = ego[:, None, Ego.SPEED]
    in_path = (
        p.in_path
        & (np.abs(dy * hx - dx * hy) <= 0.5 * (p.ego_width_m + exo[..., Exo.WIDTH]))
        & (v > along_u * speed)  # the ego closes in on it
    )
    qualifies = (
        (exo[..., Exo.PRESENT] > 0.5)
        & (dx * hx + dy * hy > 0.0)  # ahead of the ego
        & (approaching | in_path)
    )
    gap = np.maximum(np.hypot(dx, dy) - p.contact_m, 0.0)
    closing = speed + v + p.closing_margin_mps
    steps = np.where(qualifies, np.ceil(gap / (closing * p.decision_dt_s)), np.inf)
    return steps.min(axis=1) if steps.shape[1] else np.full(ego.shape[0], np.inf)


def lower_paper_numpy(
    ego: np.ndarray, exo: np.ndarray, goal_heading: np.ndarray, time_s: np.ndarray,
    p: BoundParams,
) -> np.ndarray:  # fmt: skip
    """The paper's L_tr of each scenario ``[n]``: the crash penalty discounted by the steps
    to the first head-on collision of the ego and an agent moving towards it.

    "Moving towards each other", per exo agent j of the scenario (pedestrian or car): j
    counts when it is present and ahead (its offset from the ego centre has a positive
    component along the ego heading h) and either

    * approaches the ego: it moves (phase not DONE and its current speed v_j = SPEED > 0:
      a pedestrian waiting for its trigger, the "trigger" and hidden hypotheses, has
      stopped until it starts) and is not moving away (its direction u_j has a component
      along h of at most :data:`AWAY_TOLERANCE`; u_j is (PRE_DX, PRE_DY) for an agent
      moving before its trigger, S6's walk or a driving car, else its goal heading: the
      scenario's intention, not the step's noisy heading). A perpendicular crossing
      approaches; an agent walking with the ego does not. This is the reference's
      particle lower bound;
    * or is in the ego's path and the ego closes in on it (``p.in_path``; an addition to
      the reference, whose bound is optimistic there): its lateral offset in the ego frame
      is within half the ego's plus half its own width and v > v_j u_j . h, e.g. a
      pedestrian standing (v_j = 0), or walking away more slowly, in front of the car.

    For each such agent m_j = ceil(f max(d_j - contact_m, 0) / (v_j + v + margin)),
    f = 1 / decision_dt_s (4 Hz), d_j its distance from the ego centre, v the ego speed:
    a head-on approach whatever the agent's actual heading. With m = min_j m_j (over *all*
    qualifying agents),

        L = r(v) (1 - gamma**m) / (1 - gamma) + gamma**m crash(v),

    r(v) the simulator's reward of a decision at constant speed v (the speed term) and
    crash(v) its crash penalty at v. With no qualifying agent (none ahead, or all stopped
    or moving away off the ego's path): L = r(v) (1 - gamma**k) / (1 - gamma), k the
    decisions left before the timeout. No goal reward is ever added.

    Args:
        ego: ``[n, len(Ego)]``; exo: ``[n, N, len(Exo)]``; goal_heading: ``[n, N]`` rad;
            time_s: ``[n]`` s.
    """
    gamma = p.discount
    m = head_on_steps_numpy(ego, exo, goal_heading, p)
    r_move, crash = _move_and_crash(ego[:, Ego.SPEED], p)
    hit = np.isfinite(m)
    mm = np.where(hit, m, 0.0)
    left = steps_left(time_s, p)
    return np.where(hit, r_move * _geo(gamma, mm) + gamma**mm * crash, r_move * _geo(gamma, left))


def lower_crossing_numpy(
    ego: np.ndarray, exo: np.ndarray, time_s: np.ndarray, p: BoundParams
) -> np.ndarray:
    """The "crossing" L_tr of each scenario ``[n]``: with constant velocities (ego along
    its heading at its speed, agents at their current velocity), the first collision of the
    ego and an agent moving towards it (:func:`collision_step_numpy`) at decision k_c gives
    the speed terms of the k_c - 1 steps before plus gamma**(k_c - 1) times the crash
    penalty at the current speed. Without a collision the ego keeps its speed to the goal:
    the speed terms until then plus the discounted goal reward, if it gets there before
    the timeout.

    Args:
        ego: ``[n, len(Ego)]``; exo: ``[n, N, len(Exo)]``; time_s: ``[n]`` s.
    """
    gamma = p.discount
    dt = p.decision_dt_s
    v = ego[:, Ego.SPEED]
    left = steps_left(time_s, p)
    k_col = collision_step_numpy(ego, exo, p)
    remaining = to_goal_m(ego, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        k_goal = np.where(v > 1e-3, np.maximum(np.ceil(remaining / (v * dt)), 1.0), np.inf)
    r_speed, crash = _move_and_crash(v, p)
    crash_first = k_col <= np.minimum(k_goal, left)
    goal_first = ~crash_first & (k_goal <= left)
    k_c = np.where(np.isfinite(k_col), k_col, 1.0)
    k_g = np.where(np.isfinite(k_goal), k_goal, 1.0)
    return np.where(
        crash_first,
        r_speed * _geo(gamma, k_c - 1.0) + gamma ** (k_c - 1.0) * crash,
        np.where(
            goal_first,
            r_speed * _geo(gamma, k_g) + gamma ** (k_g - 1.0) * p.goal_reward,
            r_speed * _geo(gamma, left),
        ),
    )


def lower_tr_numpy(
    ego: np.ndarray, exo: np.ndarray, goal_heading: np.ndarray, time_s: np.ndarray,
    p: BoundParams,
) -> np.ndarray:  # fmt: skip
    """L_tr of each scenario ``[n]``: :func:`lower_paper_numpy` if ``p.paper_lower``, else
    :func:`lower_crossing_numpy` (which ignores ``goal_heading``)."""
    if p.paper_lower:
        return lower_paper_numpy(ego, exo, goal_heading, time_s, p)
    return lower_crossing_numpy(ego, exo, time_s, p)


def upper_heuristic_numpy(ego: np.ndarray, time_s: np.ndarray, p: BoundParams) -> np.ndarray:
    """The goal-reward upper bound of each scenario ``[n]`` (see the module docstring).

    Args:
        ego: ``[n, len(Ego)]``; time_s: ``[n]`` s.
    """
    dt = p.decision_dt_s
    a = p.accel_mps2
    v_max = p.max_speed_mps
    v = np.minimum(ego[:, Ego.SPEED], v_max)
    rem = to_goal_m(ego, p)
    t1 = (v_max - v) / a
    d1 = v * t1 + 0.5 * a * t1**2
    t_ramp = (-v + np.sqrt(v**2 + 2.0 * a * rem)) / a
    t_goal = np.where(rem <= d1, t_ramp, t1 + (rem - d1) / v_max)
    k_min = np.maximum(np.ceil(t_goal / dt - 1e-9), 1.0)
    reach = k_min <= steps_left(time_s, p)
    return np.where(reach, p.discount ** (k_min - 1.0) * p.goal_reward, 0.0)
