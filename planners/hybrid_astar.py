"""Weighted hybrid A* path planner of the ego car (paper Alg. 1, ``HybridAstar(c, M)``).

Follows Dolgov, Thrun, Montemerlo and Diebel, "Path planning for autonomous vehicles in
unknown semi-structured environments" (IJRR 2010), the planner the paper cites:

* continuous states ``(x, y, yaw)`` of the rear-axle centre, pruned by a discrete cell
  ``(x, y, yaw bin)``: a cell is expanded at most once, and only its cheapest entry is kept;
* forward kinematic-bicycle motion primitives (circular arcs of one step length) at a few
  steering angles, negative (right) and positive (left) alike, precomputed in the car frame
  so that an expansion is one rotate-and-translate of all primitives at once;
* cost = length x (1 + costmap cost) + steering penalty + steering-change penalty;
* heuristic = max(Euclidean distance, "holonomic with obstacles" distance): an 8-connected
  Dijkstra from the goal on a coarse grid of the cells the rear axle can occupy, scaled so
  that it never exceeds the Euclidean length of a path (see :func:`_holonomic_distance`);
  the weight ``w >= 1`` of ``f = g + w h`` is the only inflation (weighted A*);
* collision checks of the footprint as a few circles against the costmap's distance
  transform;
* an analytic expansion: a forward Dubins shot to the goal (Dubins 1957), tried every few
  expansions and at every expansion near the goal, accepted when collision-free.

Poses in and out of the public API are the *footprint centre* ``(x, y, yaw)`` (the
simulator's ego state, ``envs.state.Ego``); the search converts them to the rear axle, where
the bicycle model moves on exact circles.

:class:`PathPlanner` wraps the search for the driving loop: it keeps the current path and
replans only when that path becomes invalid.
"""

from __future__ import annotations

import heapq
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from envs.config import DEFAULT_CONFIG, EgoConfig
from planners.costmap import Costmap

__all__ = [
    "HybridAStarConfig",
    "HybridAStarPlanner",
    "PathPlanner",
    "PathPlannerConfig",
    "PlanResult",
    "PlanStatus",
    "VehicleGeometry",
    "dubins_shortest",
    "sample_dubins",
]

_TWO_PI = 2.0 * math.pi
# Worst ratio of the 8-connected grid (octile) distance to the Euclidean one, reached at
# 22.5 degrees: (sqrt(2) - 1) * sin(22.5 deg) + cos(22.5 deg). Dividing by it keeps the
# grid heuristic below the straight-line length in open space.
_OCTILE_RATIO = (math.sqrt(2.0) - 1.0) * math.sin(math.pi / 8) + math.cos(math.pi / 8)


@dataclass(frozen=True)
class VehicleGeometry:
    """Footprint and steering of the ego (defaults equal ``envs.config.EgoConfig``).

    Attributes:
        length_m, width_m: footprint rectangle.
        wheelbase_m: rear to front axle.
        rear_to_center_m: from the rear axle forward to the footprint centre, which is the
            pose that the API takes and returns.
        max_steer_rad: steering bound (+-).
        n_circles: circles that cover the footprint in the collision check.
    """

    length_m: float = DEFAULT_CONFIG.ego.length_m
    width_m: float = DEFAULT_CONFIG.ego.width_m
    wheelbase_m: float = DEFAULT_CONFIG.ego.wheelbase_m
    rear_to_center_m: float = DEFAULT_CONFIG.ego.rear_to_cg_m
    max_steer_rad: float = DEFAULT_CONFIG.ego.max_steer_rad
    n_circles: int = 4

    @classmethod
    def from_ego(cls, ego: EgoConfig, n_circles: int = 4) -> VehicleGeometry:
        """The geometry of the simulator's ego configuration."""
        return cls(ego.length_m, ego.width_m, ego.wheelbase_m, ego.rear_to_cg_m,
                   ego.max_steer_rad, n_circles)  # fmt: skip

    @property
    def circle_offsets_m(self) -> np.ndarray:
        """``[C]`` m, circle centres ahead of the rear axle, evenly along the footprint."""
        seg = self.length_m / self.n_circles
        rear_bumper = self.rear_to_center_m - 0.5 * self.length_m
        return rear_bumper + seg * (np.arange(self.n_circles) + 0.5)

    @property
    def circle_radius_m(self) -> float:
        """Radius that covers a ``length / C`` by ``width`` slice of the footprint."""
        return math.hypot(0.5 * self.length_m / self.n_circles, 0.5 * self.width_m)

    @property
    def min_turn_radius_m(self) -> float:
        """Rear-axle turning radius at full steering."""
        return self.wheelbase_m / math.tan(self.max_steer_rad)


@dataclass(frozen=True)
class HybridAStarConfig:
    """Search parameters of :class:`HybridAStarPlanner`.

    Attributes:
        vehicle: footprint and steering.
        xy_resolution_m: cell edge of the closed-set grid.
        yaw_bins: heading cells (72 = 5 degrees).
        steer_fractions: steering angles of the primitives as fractions of the maximum; dense
            near 0 so that lane changes are smooth, the full lock for sharp corners.
        step_length_m: arc length of one primitive; longer than the cell diagonal, so a
            child never lands in its parent's cell.
        collision_samples: poses per primitive checked for collision.
        heuristic_weight: ``w`` of ``f = g + w h`` (>= 1).
        steer_penalty: cost per metre per radian of steering.
        steer_change_penalty: cost per radian of steering change between primitives.
        costmap_weight: multiplier of the costmap cost per metre driven.
        collision_margin_m: extra clearance beyond the footprint circles.
        goal_tolerance_m: distance of the rear axle to the goal's rear axle that counts as reached.
        goal_yaw_tolerance_rad: heading error that counts as reached.
        shot_interval: try the analytic shot every this many expansions...
        shot_always_within_m: ...and at every expansion closer than this to the goal.
        shot_turn_radius_m: Dubins turning radius of the shot (above the minimum, for comfort).
        shot_max_detour: reject shots longer than this times the straight distance (+5 m),
            which would loop around on the road.
        shot_max_cell_cost: reject shots that cross a cell dearer than this (a predicted
            exo path) unless closer than ``shot_always_within_m`` to the goal: the shot only
            checks lethal collisions, so without this limit it would drive straight through
            soft costs that the search would go around; near the goal there is no room left
            to go around, and a goal inside a soft cost must stay reachable.
        shot_cost_limit_expansions: after this many expansions any collision-free shot is
            taken: a pedestrian predicted to cross the whole road is a soft wall the search
            cannot go around, and exploring the whole area in front of it would spend the
            time cap; the speed planner, not the path, handles that pedestrian.
        start_grace_m: a start whose footprint circles are too close to a lethal cell but
            whose footprint does not overlap it (circles of half the width, no margin), as
            happens after a tracking error beside a parked car, is planned from anyway:
            within this distance of the start the looser check applies.
        check_step_m: spacing of the collision checks along the analytic shot and paths.
        heuristic_resolution_m: cell edge of the holonomic-with-obstacles heuristic grid.
        max_expansions: expansion cap.
        max_time_ms: wall-clock cap of one search.
        path_spacing_m: spacing of the returned path.
    """

    vehicle: VehicleGeometry = field(default_factory=VehicleGeometry)
    xy_resolution_m: float = 1.0
    yaw_bins: int = 72
    steer_fractions: tuple[float, ...] = (-1.0, -0.4, -0.12, 0.0, 0.12, 0.4, 1.0)
    step_length_m: float = 1.6
    collision_samples: int = 3
    heuristic_weight: float = 1.5
    steer_penalty: float = 0.3
    steer_change_penalty: float = 1.0
    costmap_weight: float = 1.0
    collision_margin_m: float = 0.1
    goal_tolerance_m: float = 1.0
    goal_yaw_tolerance_rad: float = math.radians(10.0)
    shot_interval: int = 4
    shot_always_within_m: float = 12.0
    shot_turn_radius_m: float = 6.0
    shot_max_detour: float = 1.5
    shot_max_cell_cost: float = 0.5
    shot_cost_limit_expansions: int = 48
    start_grace_m: float = 3.0
    check_step_m: float = 0.5
    heuristic_resolution_m: float = 1.0
    max_expansions: int = 3000
    max_time_ms: float = 50.0
    path_spacing_m: float = 0.5

    @property
    def steer_angles_rad(self) -> np.ndarray:
        """``[K]`` rad, the primitives' steering angles (negative = right)."""
        return np.asarray(self.steer_fractions, dtype=np.float64) * self.vehicle.max_steer_rad


class PlanStatus(Enum):
    """Why a search ended."""

    SUCCESS = "success"
    START_IN_COLLISION = "start_in_collision"
    GOAL_IN_COLLISION = "goal_in_collision"
    NO_PATH = "no_path"  # the goal is unreachable or the open set ran empty
    EXPANSION_CAP = "expansion_cap"
    TIME_CAP = "time_cap"


@dataclass(frozen=True)
class PlanResult:
    """Outcome of one search.

    Attributes:
        path: ``[P, 3]`` footprint-centre poses (x m, y m, yaw rad), ``path_spacing_m`` apart,
            from the start; on failure the path to the explored pose closest to the goal
            (at least the start), so the caller still has something to brake along.
        success: whether ``path`` reaches the goal.
        status: why the search ended.
        cost: cost of the path (``inf`` on failure).
        expansions: nodes expanded.
        time_ms: wall-clock time of the search.
    """

    path: np.ndarray
    success: bool
    status: PlanStatus
    cost: float
    expansions: int
    time_ms: float


def _mod2pi(a: float) -> float:
    return a % _TWO_PI


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + math.pi) % _TWO_PI - math.pi


# --------------------------------------------------------------------------------------------
# Dubins curves (forward-only analytic expansion)
# --------------------------------------------------------------------------------------------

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
        if err < 1e-3 * max(radius_m, 1.0) and abs(float(_wrap(pose[2] - goal[2]))) < 1e-3:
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


# --------------------------------------------------------------------------------------------
# Heuristic
# --------------------------------------------------------------------------------------------


def _holonomic_distance(free: np.ndarray, goal_rc: tuple[int, int], cell_m: float) -> np.ndarray:
    """8-connected Dijkstra distance m from the goal cell over ``free`` cells (inf elsewhere).

    Pure Python on flat indices of a grid padded with a blocked ring, so no bounds checks are
    needed. The grid is coarse (about 1 m) and only the road cells are free, so this takes a
    few milliseconds; the planner caches it per (static layer, goal cell).
    """
    h, w = free.shape
    wp = w + 2
    open_flat = np.zeros((h + 2, wp), dtype=bool)
    open_flat[1:-1, 1:-1] = free
    is_free = open_flat.ravel().tolist()
    dist = [math.inf] * ((h + 2) * wp)
    start = (goal_rc[0] + 1) * wp + goal_rc[1] + 1
    result = np.full((h, w), np.inf)
    if not is_free[start]:
        return result
    diag = cell_m * math.sqrt(2.0)
    steps = (
        (1, cell_m), (-1, cell_m), (wp, cell_m), (-wp, cell_m),
        (wp + 1, diag), (wp - 1, diag), (-wp + 1, diag), (-wp - 1, diag),
    )  # fmt: skip
    dist[start] = 0.0
    heap = [(0.0, start)]
    pop, push = heapq.heappop, heapq.heappush
    while heap:
        d, i = pop(heap)
        if d > dist[i]:
            continue
        for off, c in steps:
            j = i + off
            nd = d + c
            if is_free[j] and nd < dist[j]:
                dist[j] = nd
                push(heap, (nd, j))
    result[:] = np.asarray(dist).reshape(h + 2, wp)[1:-1, 1:-1]
    return result


@dataclass(frozen=True)
class _Heuristic:
    """Admissible-in-open-space lower bound of the path length to the goal, on a coarse grid."""

    origin_xy: tuple[float, float]
    cell_m: float
    distance_m: np.ndarray  # [Hh, Wh] m, inf where the goal cannot be reached
    slack_m: float

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        h, w = self.distance_m.shape
        col = np.clip(((x - self.origin_xy[0]) / self.cell_m).astype(np.intp), 0, w - 1)
        row = np.clip(((y - self.origin_xy[1]) / self.cell_m).astype(np.intp), 0, h - 1)
        return self.distance_m[row, col] / _OCTILE_RATIO - self.slack_m


def _build_heuristic(
    costmap: Costmap, goal_xy: tuple[float, float], config: HybridAStarConfig
) -> _Heuristic:
    """Holonomic-with-obstacles distance from the goal for the rear-axle point.

    A collision-free pose has its rear axle at least half the car width from every lethal
    cell (the disc of that radius around the rear axle lies inside the footprint). A coarse
    cell is free if any fine cell in it satisfies that with one fine cell of tolerance:
    a permissive free set, so "unreachable" here means unreachable for the car, and the
    grid distance between cell centres (divided by the octile ratio, minus one coarse cell
    diagonal: half a diagonal each for the start's and the goal's offset from their cell
    centres) stays below the length of any car path in open space. Around obstacles the
    same bound holds up to the grid's corner cutting, which the tests check empirically.
    """
    fine = costmap.resolution_m
    factor = max(round(config.heuristic_resolution_m / fine), 1)
    cell_m = factor * fine
    threshold = 0.5 * config.vehicle.width_m - fine
    ok = costmap.distance_m >= threshold
    h, w = ok.shape
    hh, wh = -(-h // factor), -(-w // factor)
    padded = np.zeros((hh * factor, wh * factor), dtype=bool)
    padded[:h, :w] = ok
    coarse_free = padded.reshape(hh, factor, wh, factor).any(axis=(1, 3))
    goal_rc = (
        min(max(int((goal_xy[1] - costmap.origin_xy[1]) / cell_m), 0), hh - 1),
        min(max(int((goal_xy[0] - costmap.origin_xy[0]) / cell_m), 0), wh - 1),
    )
    coarse_free[goal_rc] = True
    distance = _holonomic_distance(coarse_free, goal_rc, cell_m)
    distance.setflags(write=False)
    return _Heuristic(costmap.origin_xy, cell_m, distance, math.sqrt(2.0) * cell_m)


# --------------------------------------------------------------------------------------------
# Search
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Primitives:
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


def _make_primitives(config: HybridAStarConfig) -> _Primitives:
    v = config.vehicle
    steer = config.steer_angles_rad
    step = config.step_length_m
    s_check = step * np.arange(1, config.collision_samples + 1) / config.collision_samples
    poses = _arc_poses(steer, s_check, v.wheelbase_m)  # [K, S, 3]
    offsets = v.circle_offsets_m  # [C]
    cos_y, sin_y = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    circles = np.stack(
        [
            poses[..., None, 0] + cos_y[..., None] * offsets,
            poses[..., None, 1] + sin_y[..., None] * offsets,
        ],
        axis=-1,
    )  # [K, S, C, 2]
    n_fine = max(math.ceil(step / 0.25), 1)
    fine = _arc_poses(steer, step * np.arange(1, n_fine + 1) / n_fine, v.wheelbase_m)
    base = step * (1.0 + config.steer_penalty * np.abs(steer))
    change = config.steer_change_penalty * np.abs(steer[None, :] - steer[:, None])
    return _Primitives(
        end=poses[:, -1, :].copy(),
        check_points=circles.reshape(-1, 2),
        fine=fine,
        base_cost=base,
        change_cost=change,
    )


class HybridAStarPlanner:
    """Weighted hybrid A* on a :class:`~planners.costmap.Costmap` (Dolgov et al. 2010).

    Stateless between calls except for precomputed primitives and a small cache of
    heuristic grids keyed by (static costmap layer, goal cell).
    """

    def __init__(self, config: HybridAStarConfig | None = None) -> None:
        self.config = config or HybridAStarConfig()
        if self.config.heuristic_weight < 1.0:
            raise ValueError("heuristic_weight must be >= 1")
        self._prims = _make_primitives(self.config)
        self._heuristics: OrderedDict[tuple[int, float, int, int], _Heuristic] = OrderedDict()

    # -- geometry helpers ---------------------------------------------------------------

    def _to_rear(self, pose: np.ndarray) -> tuple[float, float, float]:
        r = self.config.vehicle.rear_to_center_m
        x, y, yaw = (float(v) for v in pose[:3])
        return (x - r * math.cos(yaw), y - r * math.sin(yaw), yaw)

    def _to_center(self, rear: np.ndarray) -> np.ndarray:
        r = self.config.vehicle.rear_to_center_m
        out = rear.copy()
        out[:, 0] += r * np.cos(rear[:, 2])
        out[:, 1] += r * np.sin(rear[:, 2])
        return out

    def _circles(self, rear_poses: np.ndarray) -> np.ndarray:
        """Footprint circle centres ``[P, C, 2]`` m of rear-axle poses ``[P, 3]``."""
        offsets = self.config.vehicle.circle_offsets_m
        c, s = np.cos(rear_poses[:, 2:3]), np.sin(rear_poses[:, 2:3])
        return np.stack([rear_poses[:, 0:1] + c * offsets, rear_poses[:, 1:2] + s * offsets], -1)

    def footprint_clear(
        self, costmap: Costmap, rear_poses: np.ndarray, loose: bool = False
    ) -> np.ndarray:
        """Whether each rear-axle pose ``[P, 3]`` keeps the footprint off lethal cells, ``[P]``.

        ``loose`` checks circles of half the car width without margin: it misses the corners
        but never reports a footprint that is clear by the strict check as colliding.
        """
        clear = costmap.clearance_at(self._circles(rear_poses))
        return np.all(clear >= self._min_clearance(loose), axis=1)

    def _min_clearance(self, loose: bool) -> float:
        v = self.config.vehicle
        if loose:
            return 0.5 * v.width_m
        return v.circle_radius_m + self.config.collision_margin_m

    def centers_clear(self, costmap: Costmap, center_poses: np.ndarray) -> np.ndarray:
        """:meth:`footprint_clear` for footprint-centre poses ``[P, 3]``."""
        return self.footprint_clear(costmap, self._center_to_rear_many(center_poses))

    def _center_to_rear_many(self, center_poses: np.ndarray) -> np.ndarray:
        r = self.config.vehicle.rear_to_center_m
        poses = np.asarray(center_poses, dtype=np.float64).reshape(-1, 3).copy()
        poses[:, 0] -= r * np.cos(poses[:, 2])
        poses[:, 1] -= r * np.sin(poses[:, 2])
        return poses

    def heuristic(self, costmap: Costmap, goal: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Heuristic m ``[P]`` of footprint-centre poses ``[P, 3]`` towards ``goal`` (x, y, yaw)."""
        gx, gy, _ = self._to_rear(np.asarray(goal, dtype=np.float64))
        rear = self._center_to_rear_many(poses)
        h_grid = self._heuristic_for(costmap, (gx, gy))
        return np.maximum(
            np.hypot(rear[:, 0] - gx, rear[:, 1] - gy), h_grid(rear[:, 0], rear[:, 1])
        )

    def _heuristic_for(self, costmap: Costmap, goal_xy: tuple[float, float]) -> _Heuristic:
        cell = self.config.heuristic_resolution_m
        key = (
            costmap.static_key,
            costmap.resolution_m,
            int((goal_xy[0] - costmap.origin_xy[0]) // cell),
            int((goal_xy[1] - costmap.origin_xy[1]) // cell),
        )
        found = self._heuristics.get(key)
        if found is None:
            found = _build_heuristic(costmap, goal_xy, self.config)
            self._heuristics[key] = found
            if len(self._heuristics) > 16:
                self._heuristics.popitem(last=False)
        else:
            self._heuristics.move_to_end(key)
        return found

    # -- analytic shot ------------------------------------------------------------------

    def _try_shot(
        self,
        costmap: Costmap,
        rear: tuple[float, float, float],
        goal: tuple[float, float, float],
        cost_limited: bool,
    ) -> tuple[float, np.ndarray] | None:
        """Collision-free Dubins shot ``(cost, rear poses [S, 3])`` from ``rear`` to ``goal``.

        With ``cost_limited``, shots across cells dearer than ``shot_max_cell_cost`` fail.
        """
        cfg = self.config
        radius = max(cfg.shot_turn_radius_m, cfg.vehicle.min_turn_radius_m)
        shot = dubins_shortest(rear, goal, radius)
        if shot is None:
            return None
        length, segments = shot
        straight = math.hypot(goal[0] - rear[0], goal[1] - rear[1])
        if length > cfg.shot_max_detour * straight + 5.0:
            return None
        poses, curvature = sample_dubins(rear, segments, radius, cfg.check_step_m)
        if not self.footprint_clear(costmap, poses).all():
            return None
        steer = np.abs(np.arctan(curvature * cfg.vehicle.wheelbase_m))
        costs = costmap.cost_at(self._circles(poses))
        if cost_limited and float(costs.max()) > cfg.shot_max_cell_cost:
            return None
        mean_cost = float(costs.mean())
        turns = sum(1 for i in range(1, len(segments)) if segments[i][0] != segments[i - 1][0])
        steer_delta = float(np.arctan(cfg.vehicle.wheelbase_m / radius))
        cost = (
            length * (1.0 + cfg.costmap_weight * mean_cost)
            + cfg.steer_penalty * float(np.mean(steer)) * length
            + cfg.steer_change_penalty * steer_delta * turns
        )
        return cost, poses

    # -- main search --------------------------------------------------------------------

    def plan(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        costmap: Costmap,
        start_steer_rad: float = 0.0,
    ) -> PlanResult:
        """Plan a forward path from ``start`` to ``goal``.

        Args:
            start: ``[3]`` footprint-centre pose (x m, y m, yaw rad).
            goal: ``[3]`` footprint-centre pose; reached within ``goal_tolerance_m`` and
                ``goal_yaw_tolerance_rad``.
            costmap: the map, lethal cells and predicted-path costs.
            start_steer_rad: the current steering angle, so that the first primitive pays
                the steering-change penalty from it.
        Returns:
            A :class:`PlanResult`; never raises for an infeasible problem.
        """
        t0 = time.perf_counter()
        cfg = self.config
        prims = self._prims
        s_rear = self._to_rear(np.asarray(start, dtype=np.float64))
        g_rear = self._to_rear(np.asarray(goal, dtype=np.float64))

        def finish(
            status: PlanStatus, rear_path: np.ndarray, cost: float, expansions: int
        ) -> PlanResult:
            path = self._resample(self._to_center(rear_path))
            return PlanResult(
                path=path,
                success=status is PlanStatus.SUCCESS,
                status=status,
                cost=cost if status is PlanStatus.SUCCESS else math.inf,
                expansions=expansions,
                time_ms=1e3 * (time.perf_counter() - t0),
            )

        start_only = np.asarray([s_rear], dtype=np.float64)
        start_strict = bool(self.footprint_clear(costmap, start_only)[0])
        if not start_strict and not self.footprint_clear(costmap, start_only, loose=True)[0]:
            return finish(PlanStatus.START_IN_COLLISION, start_only, math.inf, 0)
        grace_m = 0.0 if start_strict else cfg.start_grace_m
        if not self.footprint_clear(costmap, np.asarray([g_rear]))[0]:
            return finish(PlanStatus.GOAL_IN_COLLISION, start_only, math.inf, 0)
        h_grid = self._heuristic_for(costmap, (g_rear[0], g_rear[1]))
        gx, gy, gyaw = g_rear
        h0 = max(
            math.hypot(gx - s_rear[0], gy - s_rear[1]),
            float(h_grid(np.asarray([s_rear[0]]), np.asarray([s_rear[1]]))[0]),
        )
        if not math.isfinite(h0):
            return finish(PlanStatus.NO_PATH, start_only, math.inf, 0)
        if (
            math.hypot(gx - s_rear[0], gy - s_rear[1]) <= cfg.goal_tolerance_m
            and abs(float(_wrap(gyaw - s_rear[2]))) <= cfg.goal_yaw_tolerance_rad
        ):
            return finish(PlanStatus.SUCCESS, start_only, 0.0, 0)

        # Closed-set grid over the costmap's extent.
        ox, oy = costmap.origin_xy
        size_x, size_y = costmap.size_m
        res = cfg.xy_resolution_m
        nx, ny = max(math.ceil(size_x / res), 1), max(math.ceil(size_y / res), 1)
        n_yaw = cfg.yaw_bins
        yaw_res = _TWO_PI / n_yaw
        best_g = np.full(nx * ny * n_yaw, np.inf)
        closed = np.zeros(nx * ny * n_yaw, dtype=bool)

        def cell_of(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
            ix = np.clip(((x - ox) / res).astype(np.intp), 0, nx - 1)
            iy = np.clip(((y - oy) / res).astype(np.intp), 0, ny - 1)
            iyaw = ((yaw % _TWO_PI) / yaw_res).astype(np.intp) % n_yaw
            return (iyaw * ny + iy) * nx + ix

        # Node storage as parallel lists: node = index.
        xs: list[float] = [s_rear[0]]
        ys: list[float] = [s_rear[1]]
        yaws: list[float] = [s_rear[2]]
        gs: list[float] = [0.0]
        parents: list[int] = [-1]
        steer_idx: list[int] = [int(np.argmin(np.abs(cfg.steer_angles_rad - start_steer_rad)))]
        cells: list[int] = [
            int(cell_of(np.asarray(s_rear[0]), np.asarray(s_rear[1]), np.asarray(s_rear[2])))
        ]
        best_g[cells[0]] = 0.0
        w = cfg.heuristic_weight
        heap: list[tuple[float, int]] = [(w * h0, 0)]
        closest, closest_h = 0, h0

        end = prims.end
        check_local = prims.check_points
        n_k = end.shape[0]
        strict_clear = self._min_clearance(loose=False)
        loose_clear = self._min_clearance(loose=True)
        sx0, sy0 = s_rear[0], s_rear[1]
        step_len = cfg.step_length_m
        cm_weight = cfg.costmap_weight
        expansions = 0
        deadline = t0 + cfg.max_time_ms * 1e-3

        while heap:
            _, node = heapq.heappop(heap)
            if closed[cells[node]]:
                continue
            closed[cells[node]] = True
            x, y, yaw, g = xs[node], ys[node], yaws[node], gs[node]
            dist_goal = math.hypot(gx - x, gy - y)

            near_goal = dist_goal < cfg.shot_always_within_m
            if expansions % cfg.shot_interval == 0 or near_goal:
                limited = not near_goal and expansions < cfg.shot_cost_limit_expansions
                shot = self._try_shot(costmap, (x, y, yaw), g_rear, cost_limited=limited)
                if shot is not None:
                    shot_cost, shot_poses = shot
                    rear_path = np.concatenate(
                        [self._trace(node, xs, ys, yaws, parents, steer_idx), shot_poses]
                    )
                    return finish(PlanStatus.SUCCESS, rear_path, g + shot_cost, expansions)

            expansions += 1
            if expansions > cfg.max_expansions:
                return finish(
                    PlanStatus.EXPANSION_CAP,
                    self._trace(closest, xs, ys, yaws, parents, steer_idx),
                    math.inf,
                    expansions - 1,
                )
            if (expansions & 15) == 0 and time.perf_counter() > deadline:
                return finish(
                    PlanStatus.TIME_CAP,
                    self._trace(closest, xs, ys, yaws, parents, steer_idx),
                    math.inf,
                    expansions,
                )

            in_grace = grace_m > 0.0 and math.hypot(x - sx0, y - sy0) < grace_m
            min_clear = loose_clear if in_grace else strict_clear
            c, s = math.cos(yaw), math.sin(yaw)
            rot = np.array([[c, s], [-s, c]])  # row vectors: p_world = p_local @ rot + t
            circles = check_local @ rot
            circles[:, 0] += x
            circles[:, 1] += y
            clear = costmap.clearance_at(circles).reshape(n_k, -1).min(axis=1) >= min_clear
            if not clear.any():
                continue
            path_cost = costmap.cost_at(circles).reshape(n_k, -1).mean(axis=1)
            cx = x + end[:, 0] * c - end[:, 1] * s
            cy = y + end[:, 0] * s + end[:, 1] * c
            cyaw = yaw + end[:, 2]
            g_new = (
                g
                + prims.base_cost
                + prims.change_cost[steer_idx[node]]
                + step_len * cm_weight * path_cost
            )
            cell_new = cell_of(cx, cy, cyaw)
            keep = clear & (g_new < best_g[cell_new]) & ~closed[cell_new]
            if not keep.any():
                continue
            h_new = np.maximum(np.hypot(gx - cx, gy - cy), h_grid(cx, cy))
            keep &= np.isfinite(h_new)
            reached = (
                keep
                & (np.hypot(gx - cx, gy - cy) <= cfg.goal_tolerance_m)
                & (np.abs(_wrap(cyaw - gyaw)) <= cfg.goal_yaw_tolerance_rad)
            )
            for k in np.flatnonzero(keep).tolist():
                child = len(xs)
                xs.append(float(cx[k]))
                ys.append(float(cy[k]))
                yaws.append(float(cyaw[k]))
                gs.append(float(g_new[k]))
                parents.append(node)
                steer_idx.append(k)
                cell = int(cell_new[k])
                cells.append(cell)
                best_g[cell] = g_new[k]
                hk = float(h_new[k])
                if hk < closest_h:
                    closest, closest_h = child, hk
                if reached[k]:
                    return finish(
                        PlanStatus.SUCCESS,
                        self._trace(child, xs, ys, yaws, parents, steer_idx),
                        float(g_new[k]),
                        expansions,
                    )
                heapq.heappush(heap, (float(g_new[k]) + w * hk, child))

        return finish(
            PlanStatus.NO_PATH,
            self._trace(closest, xs, ys, yaws, parents, steer_idx),
            math.inf,
            expansions,
        )

    def _trace(
        self,
        node: int,
        xs: list[float],
        ys: list[float],
        yaws: list[float],
        parents: list[int],
        steer_idx: list[int],
    ) -> np.ndarray:
        """Rear-axle poses ``[F, 3]`` from the root to ``node``, densified by the primitives."""
        chain: list[int] = []
        while node >= 0:
            chain.append(node)
            node = parents[node]
        chain.reverse()
        root = chain[0]
        pieces = [np.asarray([[xs[root], ys[root], yaws[root]]])]
        fine = self._prims.fine
        for child in chain[1:]:
            p = parents[child]
            local = fine[steer_idx[child]]
            c, s = math.cos(yaws[p]), math.sin(yaws[p])
            piece = np.empty_like(local)
            piece[:, 0] = xs[p] + local[:, 0] * c - local[:, 1] * s
            piece[:, 1] = ys[p] + local[:, 0] * s + local[:, 1] * c
            piece[:, 2] = yaws[p] + local[:, 2]
            pieces.append(piece)
        return np.concatenate(pieces)

    def _resample(self, poses: np.ndarray) -> np.ndarray:
        """Poses ``[P, 3]`` every ``path_spacing_m`` of arc length (the end pose included)."""
        if len(poses) < 2:
            return poses.copy()
        seg = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
        s = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(s[-1])
        if total < 1e-9:
            return poses[:1].copy()
        n = max(math.ceil(total / self.config.path_spacing_m - 1e-9), 1)
        targets = np.linspace(0.0, total, n + 1)
        yaw = np.unwrap(poses[:, 2])
        out = np.stack(
            [
                np.interp(targets, s, poses[:, 0]),
                np.interp(targets, s, poses[:, 1]),
                np.interp(targets, s, yaw),
            ],
            axis=1,
        )
        out[:, 2] = _wrap(out[:, 2])
        return out


# --------------------------------------------------------------------------------------------
# Stateful replanning wrapper
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PathPlannerConfig:
    """When :class:`PathPlanner` keeps its path.

    Attributes:
        search: the hybrid A* parameters.
        max_drift_m: replan when the ego is farther than this from the path.
        max_yaw_drift_rad: replan when the ego's heading differs more from the nearest pose.
        goal_shift_m: replan when the goal moved farther than this from the path's end.
    """

    search: HybridAStarConfig = field(default_factory=HybridAStarConfig)
    max_drift_m: float = 1.0
    max_yaw_drift_rad: float = math.radians(30.0)
    goal_shift_m: float = 5.0


class PathPlanner:
    """The paper's ``PathPlanner`` module with path reuse between decisions.

    Replanning every 0.25 s would make the path (and the steering) jitter and cost time;
    the path is kept while it stays valid: it exists and reached its goal, the ego is on it,
    the goal has not moved away from its end, and its remaining part does not touch a lethal
    cell of the new costmap. Predicted-path costs are soft, so they alone never force a replan.
    """

    def __init__(self, config: PathPlannerConfig | None = None) -> None:
        self.config = config or PathPlannerConfig()
        self.search = HybridAStarPlanner(self.config.search)
        self.path: np.ndarray | None = None
        self.last_result: PlanResult | None = None

    def reset(self) -> None:
        """Forget the current path (new episode)."""
        self.path = None
        self.last_result = None

    def _nearest(self, pose: np.ndarray) -> tuple[int, float]:
        assert self.path is not None
        d = np.hypot(self.path[:, 0] - pose[0], self.path[:, 1] - pose[1])
        i = int(np.argmin(d))
        return i, float(d[i])

    def is_valid(self, ego_pose: np.ndarray, goal: np.ndarray, costmap: Costmap) -> bool:
        """Whether the current path can still be followed from ``ego_pose`` to ``goal``."""
        cfg = self.config
        if self.path is None or self.last_result is None or not self.last_result.success:
            return False
        i, drift = self._nearest(ego_pose)
        if drift > cfg.max_drift_m:
            return False
        if abs(float(_wrap(self.path[i, 2] - ego_pose[2]))) > cfg.max_yaw_drift_rad:
            return False
        if math.hypot(self.path[-1, 0] - goal[0], self.path[-1, 1] - goal[1]) > cfg.goal_shift_m:
            return False
        return bool(self.search.centers_clear(costmap, self.path[i:]).all())

    def update(
        self, ego_pose: np.ndarray, goal: np.ndarray, costmap: Costmap
    ) -> tuple[np.ndarray, bool]:
        """The path to follow from now on, and whether it was replanned.

        Args:
            ego_pose: ``[3]`` footprint-centre pose (x m, y m, yaw rad).
            goal: ``[3]`` footprint-centre goal pose.
            costmap: this decision's costmap.
        Returns:
            ``(path [P, 3] from the pose nearest the ego onward, replanned)``. After a failed
            search the path is the partial one of :class:`PlanResult` (check
            ``last_result.success``).
        """
        ego_pose = np.asarray(ego_pose, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        if self.is_valid(ego_pose, goal, costmap):
            i, _ = self._nearest(ego_pose)
            assert self.path is not None
            return self.path[i:], False
        result = self.search.plan(ego_pose, goal, costmap)
        self.last_result = result
        self.path = result.path
        return result.path, True
