"""Forward Dubins curves: the analytic expansion of hybrid A* (paper Alg. 1, ``HybridAstar``).

A Dubins path (Dubins 1957) is the shortest forward path of bounded curvature between two
poses: three segments, each a left arc (L), a straight (S) or a right arc (R), of one turning
radius. The six candidate words follow Shkel and Lumelsky (2001). Hybrid A*
(:mod:`planners.path.hybrid_astar`) tries a Dubins "shot" to the goal during its search and takes
it when collision-free. Poses here are rear-axle poses ``(x m, y m, yaw rad)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from envs.backend import get_backend
from envs.geometry import wrap_angle

__all__ = ["dubins_shortest", "sample_dubins", "sample_dubins_fast"]

_TWO_PI = 2.0 * math.pi


def _mod2pi(a: float) -> float:
    return a % _TWO_PI


# Curvature sign of each segment type: left (+), straight (0), right (-).
_TURN = {"L": 1.0, "S": 0.0, "R": -1.0}


def _advance(
    pose: tuple[float, float, float], kind: str, length: float, radius: float
) -> tuple[float, float, float]:
    x, y, yaw = pose
    k = _TURN[kind] / radius
    if k == 0.0:
        return (x + length * math.cos(yaw), y + length * math.sin(yaw), yaw)
    yaw1 = yaw + k * length
    return (
        x + (math.sin(yaw1) - math.sin(yaw)) / k,
        y - (math.cos(yaw1) - math.cos(yaw)) / k,
        yaw1,
    )


def _dubins_words(alpha: float, beta: float, d: float) -> list[tuple[str, float, float, float]]:
    """Candidate Dubins words ``(name, t, p, q)`` in units of the radius (Shkel & Lumelsky 2001).

    ``alpha``, ``beta`` are the start and goal headings relative to the start->goal line and
    ``d`` the distance in radii. Infeasible words are left out.
    """
    sa, ca, sb, cb = math.sin(alpha), math.cos(alpha), math.sin(beta), math.cos(beta)
    cab = math.cos(alpha - beta)
    words: list[tuple[str, float, float, float]] = []
    p2 = 2.0 + d * d - 2.0 * cab + 2.0 * d * (sa - sb)
    if p2 >= 0.0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        words.append(("LSL", _mod2pi(tmp - alpha), math.sqrt(p2), _mod2pi(beta - tmp)))
    p2 = 2.0 + d * d - 2.0 * cab + 2.0 * d * (sb - sa)
    if p2 >= 0.0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        words.append(("RSR", _mod2pi(alpha - tmp), math.sqrt(p2), _mod2pi(tmp - beta)))
    p2 = -2.0 + d * d + 2.0 * cab + 2.0 * d * (sa + sb)
    if p2 >= 0.0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        words.append(("LSR", _mod2pi(tmp - alpha), p, _mod2pi(tmp - beta)))
    p2 = d * d - 2.0 + 2.0 * cab - 2.0 * d * (sa + sb)
    if p2 >= 0.0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        words.append(("RSL", _mod2pi(alpha - tmp), p, _mod2pi(beta - tmp)))
    c = (6.0 - d * d + 2.0 * cab + 2.0 * d * (sa - sb)) / 8.0
    if abs(c) <= 1.0:
        p = _mod2pi(_TWO_PI - math.acos(c))
        t = _mod2pi(alpha - math.atan2(ca - cb, d - sa + sb) + 0.5 * p)
        words.append(("RLR", t, p, _mod2pi(alpha - beta - t + p)))
    c = (6.0 - d * d + 2.0 * cab + 2.0 * d * (sb - sa)) / 8.0
    if abs(c) <= 1.0:
        p = _mod2pi(_TWO_PI - math.acos(c))
        t = _mod2pi(-alpha + math.atan2(cb - ca, d + sa - sb) + 0.5 * p)
        words.append(("LRL", t, p, _mod2pi(beta - alpha - t + p)))
    return words


def dubins_shortest(
    start: tuple[float, float, float], goal: tuple[float, float, float], radius_m: float
) -> tuple[float, list[tuple[str, float]]] | None:
    """Shortest forward Dubins path between two rear-axle poses.

    Each candidate word is integrated to its end and kept only if it lands on the goal, so a
    numerically degenerate word can never return a wrong path.

    Returns:
        ``(length m, [(segment kind 'L'|'S'|'R', length m), ...])``, or None.
    """
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    d = math.hypot(dx, dy) / radius_m
    phi = math.atan2(dy, dx)
    alpha = _mod2pi(start[2] - phi)
    beta = _mod2pi(goal[2] - phi)
    best: tuple[float, list[tuple[str, float]]] | None = None
    for name, t, p, q in sorted(_dubins_words(alpha, beta, d), key=lambda w: w[1] + w[2] + w[3]):
        segments = [(kind, u * radius_m) for kind, u in zip(name, (t, p, q)) if u > 1e-9]
        pose = start
        for kind, length in segments:
            pose = _advance(pose, kind, length, radius_m)
        err = math.hypot(pose[0] - goal[0], pose[1] - goal[1])
        if err < 1e-3 * max(radius_m, 1.0) and abs(float(wrap_angle(pose[2] - goal[2]))) < 1e-3:
            best = (float(sum(s[1] for s in segments)), segments)
            break
    return best


def sample_dubins(
    start: tuple[float, float, float],
    segments: list[tuple[str, float]],
    radius_m: float,
    step_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses along a Dubins path, about ``step_m`` apart, the end included.

    Returns:
        ``(poses [S, 3] (x m, y m, yaw rad), curvature [S] 1/m of the segment ending there)``.
    """
    out: list[np.ndarray] = []
    curv: list[np.ndarray] = []
    pose = start
    for kind, length in segments:
        n = max(math.ceil(length / step_m), 1)
        s = np.linspace(length / n, length, n)
        k = _TURN[kind] / radius_m
        x, y, yaw = pose
        if k == 0.0:
            seg = np.stack([x + s * math.cos(yaw), y + s * math.sin(yaw), np.full(n, yaw)], axis=1)
        else:
            yaw_s = yaw + k * s
            seg = np.stack(
                [
                    x + (np.sin(yaw_s) - math.sin(yaw)) / k,
                    y - (np.cos(yaw_s) - math.cos(yaw)) / k,
                    yaw_s,
                ],
                axis=1,
            )
        out.append(seg)
        curv.append(np.full(n, k))
        pose = (float(seg[-1, 0]), float(seg[-1, 1]), float(seg[-1, 2]))
    if not out:
        return np.asarray([start], dtype=np.float64), np.zeros(1)
    return np.concatenate(out), np.concatenate(curv)


def sample_dubins_fast(
    start: tuple[float, float, float],
    segments: list[tuple[str, float]],
    radius_m: float,
    step_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_dubins` through its compiled twin :func:`_sample_kernel` (equal bit
    for bit; the reference under ``envs.use_backend("numpy")``)."""
    if get_backend() == "numpy":
        return sample_dubins(start, segments, radius_m, step_m)
    turns = np.array([_TURN[kind] for kind, _ in segments], dtype=np.float64)
    lengths = np.array([length for _, length in segments], dtype=np.float64)
    return _sample_kernel(
        float(start[0]), float(start[1]), float(start[2]), turns, lengths, float(radius_m),
        float(step_m),
    )  # fmt: skip


@njit(cache=True, error_model="numpy")
def _sample_kernel(
    x: float,
    y: float,
    yaw: float,
    turns: np.ndarray,
    lengths: np.ndarray,
    radius_m: float,
    step_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_dubins` of segments ``turns [G]`` (+1 left, 0 straight, -1 right) and
    ``lengths [G]`` m: the same operations, ``np.linspace``'s included (``i * step + start``,
    the last sample exactly the end)."""
    n_seg = turns.shape[0]
    if n_seg == 0:
        poses = np.empty((1, 3))
        poses[0, 0], poses[0, 1], poses[0, 2] = x, y, yaw
        return poses, np.zeros(1)
    counts = np.empty(n_seg, np.int64)
    for j in range(n_seg):
        counts[j] = max(math.ceil(lengths[j] / step_m), 1)
    poses = np.empty((counts.sum(), 3))
    curvature = np.empty(counts.sum())
    row = 0
    for j in range(n_seg):
        n, length = counts[j], lengths[j]
        k = turns[j] / radius_m
        first = length / n
        step = (length - first) / (n - 1) if n > 1 else 0.0
        c0, s0 = math.cos(yaw), math.sin(yaw)
        for i in range(n):
            s = length if i == n - 1 else i * step + first
            if k == 0.0:
                poses[row, 0] = x + s * c0
                poses[row, 1] = y + s * s0
                poses[row, 2] = yaw
            else:
                yaw_s = yaw + k * s
                poses[row, 0] = x + (math.sin(yaw_s) - s0) / k
                poses[row, 1] = y - (math.cos(yaw_s) - c0) / k
                poses[row, 2] = yaw_s
            curvature[row] = k
            row += 1
        x, y, yaw = poses[row - 1, 0], poses[row - 1, 1], poses[row - 1, 2]
    return poses, curvature
