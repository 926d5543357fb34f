"""Hybrid A*'s motion primitives: kinematic-bicycle arcs (paper Alg. 1, ``HybridAstar``).

Each primitive drives one step length forward at a fixed steering angle, which on the
bicycle model is a circular arc of the rear axle. All are precomputed once in the parent's
rear-axle frame (end poses, footprint circles to check, fine poses for the returned path,
costs) so that :class:`planners.path.hybrid_astar.HybridAStarPlanner` expands a node with one
rotate-and-translate of all primitives at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MotionPrimitives", "make_primitives"]


@dataclass(frozen=True)
class MotionPrimitives:
    """Motion primitives in the rear-axle frame of the parent pose.

    Attributes:
        end: ``[K, 3]`` end pose (dx, dy, dyaw) of each steering angle.
        check_points: ``[K * S * C, 2]`` footprint circle centres at the S check poses,
            where both the clearance and the cost are read (the cost under the whole
            footprint matters: the bumper meets a predicted pedestrian first).
        fine: ``[K, F, 3]`` poses every ~0.25 m for the returned path.
        base_cost: ``[K]`` length plus steering penalty.
        change_cost: ``[K, K]`` steering-change penalty from parent angle to child angle.
    """

    end: np.ndarray
    check_points: np.ndarray
    fine: np.ndarray
    base_cost: np.ndarray
    change_cost: np.ndarray


def _arc_poses(steer: np.ndarray, s: np.ndarray, wheelbase_m: float) -> np.ndarray:
    """Rear-axle poses ``[K, len(s), 3]`` after driving arc lengths ``s`` at steering ``steer``.

    The curvature ``tan(delta) / L`` keeps its sign, so right turns (negative angles) curve
    right; the straight case is the limit taken explicitly to avoid 0 / 0.
    """
    k = np.tan(steer)[:, None] / wheelbase_m
    s = s[None, :]
    dyaw = k * s
    straight = np.abs(k) < 1e-9
    safe_k = np.where(straight, 1.0, k)
    dx = np.where(straight, s, np.sin(dyaw) / safe_k)
    dy = np.where(straight, 0.0, (1.0 - np.cos(dyaw)) / safe_k)
    return np.stack([dx, dy, np.broadcast_to(dyaw, dx.shape)], axis=-1)


def make_primitives(
    *,
    steer_rad: np.ndarray,
    step_length_m: float,
    collision_samples: int,
    wheelbase_m: float,
    circle_offsets_m: np.ndarray,
    steer_penalty: float,
    steer_change_penalty: float,
) -> MotionPrimitives:
    """The primitives of one step length at each steering angle.

    Args:
        steer_rad: ``[K]`` rad steering angles (negative = right).
        step_length_m: arc length of each primitive.
        collision_samples: check poses ``S`` per primitive, evenly along it, the end included.
        wheelbase_m: rear to front axle.
        circle_offsets_m: ``[C]`` m footprint circle centres ahead of the rear axle.
        steer_penalty: cost per metre per radian of steering.
        steer_change_penalty: cost per radian of steering change between primitives.
    """
    s_check = step_length_m * np.arange(1, collision_samples + 1) / collision_samples
    poses = _arc_poses(steer_rad, s_check, wheelbase_m)  # [K, S, 3]
    offsets = circle_offsets_m  # [C]
    cos_y, sin_y = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    circles = np.stack(
        [
            poses[..., None, 0] + cos_y[..., None] * offsets,
            poses[..., None, 1] + sin_y[..., None] * offsets,
        ],
        axis=-1,
    )  # [K, S, C, 2]
    n_fine = max(math.ceil(step_length_m / 0.25), 1)
    fine = _arc_poses(steer_rad, step_length_m * np.arange(1, n_fine + 1) / n_fine, wheelbase_m)
    base = step_length_m * (1.0 + steer_penalty * np.abs(steer_rad))
    change = steer_change_penalty * np.abs(steer_rad[None, :] - steer_rad[:, None])
    return MotionPrimitives(
        end=poses[:, -1, :].copy(),
        check_points=circles.reshape(-1, 2),
        fine=fine,
        base_cost=base,
        change_cost=change,
    )
