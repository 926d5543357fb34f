"""The hand-made bounds of the driving POMDP in numpy (IS-DESPOTp; REFERENCE.md 3 and 8).

The readable references of the compiled bound kernels in :mod:`planners._driving_kernels`
(``tests/planners/test_kernels.py`` holds them equal); :class:`DrivingModel
<planners.driving_model.DrivingModel>` picks one by the backend switch of
:mod:`envs.backend`. Both read one typed record, :class:`BoundParams`.

* :func:`lower_tr_numpy`, L_tr: with constant velocities (ego along its heading at its
  speed, pedestrians at their current velocity), the first collision of the ego and a
  pedestrian moving towards each other happens at decision k_c; the value is then the speed
  terms of the k_c - 1 steps before plus gamma**(k_c - 1) times the crash penalty at the
  current speed. Without a collision the ego keeps its speed to the goal: the speed terms
  until then plus the discounted goal reward, if it gets there before the timeout.
* :func:`upper_heuristic_numpy`, U: gamma**(k_min - 1) R_goal, k_min the fewest decisions
  to the goal at full acceleration (0 if the goal cannot be reached before the timeout);
  every other reward component is <= 0, so this bounds the value from above.

All values are per-scenario *local* values (from the scenario's own time on).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from envs.actions import Action
from envs.config import SimConfig
from envs.state import Ego, Exo

__all__ = [
    "BoundParams",
    "collision_step_numpy",
    "lower_tr_numpy",
    "remaining_m",
    "steps_left",
    "upper_heuristic_numpy",
]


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
        ltr_horizon_s: look-ahead of L_tr's collision test.
        accel_mps2: full acceleration (the upper bound's ramp).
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

    @staticmethod
    def of(
        sim_config: SimConfig,
        discount: float,
        ltr_horizon_s: float,
        root_remaining_m: float,
        root_s_m: float,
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
        )


def remaining_m(ego: np.ndarray, p: BoundParams) -> np.ndarray:
    """``[n]`` m of route left, from the root's value and the distance driven since.

    Args:
        ego: ``[n, len(Ego)]``.
    """
    return np.maximum(p.root_remaining_m - (ego[:, Ego.S] - p.root_s_m), 0.0)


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


def lower_tr_numpy(
    ego: np.ndarray, exo: np.ndarray, time_s: np.ndarray, p: BoundParams
) -> np.ndarray:
    """L_tr of each scenario ``[n]`` (see the module docstring).

    Args:
        ego: ``[n, len(Ego)]``; exo: ``[n, N, len(Exo)]``; time_s: ``[n]`` s.
    """
    gamma = p.discount
    dt = p.decision_dt_s
    v_max = p.max_speed_mps
    v = ego[:, Ego.SPEED]
    left = steps_left(time_s, p)
    k_col = collision_step_numpy(ego, exo, p)
    remaining = np.maximum(remaining_m(ego, p) - p.goal_radius_m, 0.0)
    with np.errstate(divide="ignore"):
        k_goal = np.where(v > 1e-3, np.maximum(np.ceil(remaining / (v * dt)), 1.0), np.inf)
    r_speed = p.speed_weight * (v - v_max) / v_max

    def geo(m: np.ndarray) -> np.ndarray:
        return (1.0 - gamma**m) / (1.0 - gamma)

    crash = -p.crash * (p.crash_base + (p.crash_offset + v / v_max) ** p.crash_exponent)
    crash_first = k_col <= np.minimum(k_goal, left)
    goal_first = ~crash_first & (k_goal <= left)
    k_c = np.where(np.isfinite(k_col), k_col, 1.0)
    k_g = np.where(np.isfinite(k_goal), k_goal, 1.0)
    return np.where(
        crash_first,
        r_speed * geo(k_c - 1.0) + gamma ** (k_c - 1.0) * crash,
        np.where(
            goal_first,
            r_speed * geo(k_g) + gamma ** (k_g - 1.0) * p.goal_reward,
            r_speed * geo(left),
        ),
    )


def upper_heuristic_numpy(ego: np.ndarray, time_s: np.ndarray, p: BoundParams) -> np.ndarray:
    """The goal-reward upper bound of each scenario ``[n]`` (see the module docstring).

    Args:
        ego: ``[n, len(Ego)]``; time_s: ``[n]`` s.
    """
    dt = p.decision_dt_s
    a = p.accel_mps2
    v_max = p.max_speed_mps
    v = np.minimum(ego[:, Ego.SPEED], v_max)
    rem = np.maximum(remaining_m(ego, p) - p.goal_radius_m, 0.0)
    t1 = (v_max - v) / a
    d1 = v * t1 + 0.5 * a * t1**2
    t_ramp = (-v + np.sqrt(v**2 + 2.0 * a * rem)) / a
    t_goal = np.where(rem <= d1, t_ramp, t1 + (rem - d1) / v_max)
    k_min = np.maximum(np.ceil(t_goal / dt - 1e-9), 1.0)
    reach = k_min <= steps_left(time_s, p)
    return np.where(reach, p.discount ** (k_min - 1.0) * p.goal_reward, 0.0)
