"""Pure pursuit: steering towards a look-ahead point on a path (Coulter 1992).

Vectorised over scenes; the planners follow their hybrid A* paths with it, the agents
(``hyplan.agents``) the route, and the episode loop's safe action steers with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs.config import EgoConfig
from envs.geometry import wrap_angle
from envs.state import Ego


@dataclass(frozen=True)
class PurePursuitConfig:
    min_lookahead_m: float = 4.0
    lookahead_per_mps: float = 0.5  # look-ahead grows with speed: L_d = max(min, k v)


def pure_pursuit(
    ego: np.ndarray, path: np.ndarray, cfg_ego: EgoConfig, cfg: PurePursuitConfig | None = None
) -> np.ndarray:
    """Steering angles ``[B]`` (rad, within the bound) that follow ``path``.

    Args:
        ego: ``[B, len(Ego)]``.
        path: ``[B, P, 2]`` m (or ``[P, 2]`` shared by all scenes), ordered along the path.
    The target is the first path point at least ``L_d`` ahead of the rear axle's nearest
    path point; ``delta = atan(2 L sin(alpha) / L_d)`` with ``alpha`` the wrapped bearing
    of the target relative to the heading (wrapping avoids a reference-code bug).
    Runs the compiled twin (``envs._kernels``) or, under ``envs.use_backend("numpy")``,
    :func:`pure_pursuit_numpy`, the reference.
    """
    from envs._kernels import pure_pursuit_kernel
    from envs.backend import get_backend

    if get_backend() == "numpy":
        return pure_pursuit_numpy(ego, path, cfg_ego, cfg)
    cfg = cfg or PurePursuitConfig()
    if path.ndim == 2:
        path = path[None]
    return pure_pursuit_kernel(
        np.ascontiguousarray(ego, dtype=np.float64), np.ascontiguousarray(path, dtype=np.float64),
        cfg_ego.rear_to_cg_m, cfg_ego.wheelbase_m, cfg_ego.max_steer_rad, cfg.min_lookahead_m,
        cfg.lookahead_per_mps,
    )  # fmt: skip


def pure_pursuit_numpy(
    ego: np.ndarray, path: np.ndarray, cfg_ego: EgoConfig, cfg: PurePursuitConfig | None = None
) -> np.ndarray:
    """The vectorised reference of :func:`pure_pursuit`."""
    cfg = cfg or PurePursuitConfig()
    if path.ndim == 2:
        path = path[None]
    yaw = ego[:, Ego.YAW]
    c, s = np.cos(yaw), np.sin(yaw)
    rear = ego[:, [Ego.X, Ego.Y]] - cfg_ego.rear_to_cg_m * np.stack([c, s], axis=1)
    d = path - rear[:, None, :]  # [B, P, 2]
    dist = np.hypot(d[..., 0], d[..., 1])
    nearest = dist.argmin(axis=1)
    ld = np.maximum(cfg.min_lookahead_m, cfg.lookahead_per_mps * ego[:, Ego.SPEED])
    p = np.arange(path.shape[1])[None, :]
    candidate = (p >= nearest[:, None]) & (dist >= ld[:, None])
    target = np.where(candidate.any(axis=1), candidate.argmax(axis=1), path.shape[1] - 1)
    tgt = np.take_along_axis(d, target[:, None, None], axis=1)[:, 0]  # [B, 2]
    alpha = wrap_angle(np.arctan2(tgt[:, 1], tgt[:, 0]) - yaw)
    ld_eff = np.maximum(np.hypot(tgt[:, 0], tgt[:, 1]), 1e-3)
    delta = np.arctan2(2.0 * cfg_ego.wheelbase_m * np.sin(alpha), ld_eff)
    return np.clip(delta, -cfg_ego.max_steer_rad, cfg_ego.max_steer_rad)


def safe_steer(ego: np.ndarray, route: np.ndarray, cfg_ego: EgoConfig) -> float:
    """The fallback steering of one ego ``[len(Ego)]`` along ``route`` ``[P, 2]``: pure
    pursuit, 0 (the wheel held straight) where it fails, is not finite, or the route has
    fewer than two points. The one rule of every safe action (the episode loop, the TorchRL
    policy, the planner's fallbacks)."""
    route = np.asarray(route)
    if route.ndim != 2 or route.shape[0] < 2:
        return 0.0
    try:
        steer = float(pure_pursuit(np.asarray(ego)[None], route, cfg_ego)[0])
    except Exception:  # a malformed route must not end the run
        return 0.0
    return steer if math.isfinite(steer) else 0.0


def path_curvature(path: np.ndarray) -> np.ndarray:
    """Signed curvature ``[B, P]`` (1/m, > 0 turning left) at the points of ``path [B, P, 2]``
    (or ``[P, 2]``, giving ``[P]``): the heading change between the neighbouring segments
    over their mean length; 0 at the ends and where a segment has no length (a route padded
    with its last point)."""
    single = path.ndim == 2
    if single:
        path = path[None]
    d = np.diff(path, axis=1)  # [B, P-1, 2]
    seg = np.hypot(d[..., 0], d[..., 1])
    heading = np.arctan2(d[..., 1], d[..., 0])
    turn = wrap_angle(heading[:, 1:] - heading[:, :-1])
    mean = 0.5 * (seg[:, 1:] + seg[:, :-1])
    ok = (seg[:, 1:] > 1e-9) & (seg[:, :-1] > 1e-9)
    kappa = np.zeros(path.shape[:2])
    kappa[:, 1:-1] = np.where(ok, turn / np.where(ok, mean, 1.0), 0.0)
    return kappa[0] if single else kappa


def grip_speed_sq(path: np.ndarray, max_lateral_accel_mps2: float) -> np.ndarray:
    """``[B, P]`` (or ``[P]``) (m/s)^2: the squared grip speed ``a_lat_max / |kappa|`` at the
    points of ``path [B, P, 2]`` (or ``[P, 2]``), the fastest the car takes each point's
    curvature (:func:`path_curvature`) with lateral acceleration ``max_lateral_accel_mps2``
    (REFERENCE.md 1, "Grip"); inf where the path is straight (``|kappa| <= 1e-9``). The one
    formula of the env's curve speed limit and the planner's grip profile."""
    kappa = np.abs(path_curvature(path))
    with np.errstate(divide="ignore"):
        return np.where(kappa > 1e-9, max_lateral_accel_mps2 / np.maximum(kappa, 1e-12), np.inf)


def curve_speed_limit(
    ego: np.ndarray,
    path: np.ndarray,
    cfg_ego: EgoConfig,
    brake_mps2: float,
    grip_fraction: float = 1.0,
    lead_m: np.ndarray | float = 0.0,
) -> np.ndarray:
    """``[B]`` m/s: the highest speed from which the car, braking at ``brake_mps2`` after
    covering ``lead_m`` more metres, is at every point of ``path`` ahead no faster than
    that point's grip speed ``sqrt(grip_fraction * a_lat_max / |kappa|)``
    (:func:`grip_speed_sq`, ``EgoConfig.max_lateral_accel_mps2``): REFERENCE.md 1,
    "Grip". ``inf`` where nothing ahead binds (a straight path, or no grip limit).

    Args:
        ego: ``[B, len(Ego)]``; path ``[B, P, 2]`` or ``[P, 2]`` m.
        grip_fraction: the share of the grip limit to plan with (< 1 leaves a margin for
            the path follower's overshoot).
        lead_m: ``[B]`` or a float: distance covered before braking (a decision's travel).
    """
    if path.ndim == 2:
        path = path[None]
    a_max = grip_fraction * cfg_ego.max_lateral_accel_mps2
    d = path - ego[:, None, [Ego.X, Ego.Y]]
    nearest = np.hypot(d[..., 0], d[..., 1]).argmin(axis=1)  # [B]
    seg = np.hypot(*np.diff(path, axis=1).transpose(2, 0, 1))  # [B or 1, P-1]
    s = np.concatenate([np.zeros((seg.shape[0], 1)), np.cumsum(seg, axis=1)], axis=1)
    s = np.broadcast_to(s, (ego.shape[0], s.shape[1]))
    ahead = s - np.take_along_axis(s, nearest[:, None], axis=1)  # [B, P] m along the path
    v_grip_sq = grip_speed_sq(path, a_max)
    gap = np.maximum(ahead - np.asarray(lead_m, dtype=np.float64).reshape(-1, 1), 0.0)
    limit_sq = np.where(ahead >= 0.0, v_grip_sq + 2.0 * brake_mps2 * gap, np.inf)
    return np.sqrt(limit_sq.min(axis=1))
