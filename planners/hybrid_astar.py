"""Weighted hybrid A* path planner of the ego car (paper Alg. 1, ``HybridAstar(c, M)``).

Follows Dolgov, Thrun, Montemerlo and Diebel, "Path planning for autonomous vehicles in
unknown semi-structured environments" (IJRR 2010), the planner the paper cites:

* continuous states ``(x, y, yaw)`` of the rear-axle centre, pruned by a discrete cell
  ``(x, y, yaw bin)``: a cell is expanded at most once, and only its cheapest entry is kept;
* forward kinematic-bicycle motion primitives (circular arcs of one step length) at a few
  steering angles, negative (right) and positive (left) alike, precomputed in the car frame
  so that an expansion is one rotate-and-translate of all primitives at once;
* cost = length x (1 + costmap cost) + steering penalty + steering-change penalty;
* heuristic = max(Euclidean distance, "holonomic with obstacles" distance)
  (:mod:`planners.astar_heuristic`); the weight ``w >= 1`` of ``f = g + w h`` is the only
  inflation (weighted A*);
* collision checks of the footprint as a few circles against the costmap's distance
  transform;
* an analytic expansion: a forward Dubins shot to the goal (:mod:`planners.dubins`), tried
  every few expansions and at every expansion near the goal, accepted when collision-free.

Poses in and out of the public API are the *footprint centre* ``(x, y, yaw)`` (the
simulator's ego state, ``envs.state.Ego``); the search converts them to the rear axle, where
the bicycle model moves on exact circles. :class:`planners.path_planner.PathPlanner` wraps
the search for the driving loop.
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
from envs.geometry import wrap_angle
from planners.astar_heuristic import Heuristic, build_heuristic
from planners.costmap import Costmap
from planners.dubins import dubins_shortest, sample_dubins
from planners.motion_primitives import make_primitives

__all__ = [
    "HybridAStarConfig",
    "HybridAStarPlanner",
    "PlanResult",
    "PlanStatus",
    "VehicleGeometry",
]

_TWO_PI = 2.0 * math.pi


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


# --------------------------------------------------------------------------------------------
# Search
# --------------------------------------------------------------------------------------------


class HybridAStarPlanner:
    """Weighted hybrid A* on a :class:`~planners.costmap.Costmap` (Dolgov et al. 2010).

    Stateless between calls except for precomputed primitives and a small cache of
    heuristic grids keyed by (static costmap layer, goal cell).
    """

    def __init__(self, config: HybridAStarConfig | None = None) -> None:
        self.config = config or HybridAStarConfig()
        if self.config.heuristic_weight < 1.0:
            raise ValueError("heuristic_weight must be >= 1")
        v = self.config.vehicle
        self._prims = make_primitives(
            steer_rad=self.config.steer_angles_rad,
            step_length_m=self.config.step_length_m,
            collision_samples=self.config.collision_samples,
            wheelbase_m=v.wheelbase_m,
            circle_offsets_m=v.circle_offsets_m,
            steer_penalty=self.config.steer_penalty,
            steer_change_penalty=self.config.steer_change_penalty,
        )
        self._heuristics: OrderedDict[tuple[int, float, int, int], Heuristic] = OrderedDict()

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

    def _heuristic_for(self, costmap: Costmap, goal_xy: tuple[float, float]) -> Heuristic:
        cell = self.config.heuristic_resolution_m
        key = (
            costmap.static_key,
            costmap.resolution_m,
            int((goal_xy[0] - costmap.origin_xy[0]) // cell),
            int((goal_xy[1] - costmap.origin_xy[1]) // cell),
        )
        found = self._heuristics.get(key)
        if found is None:
            found = build_heuristic(costmap, goal_xy, cell, self.config.vehicle.width_m)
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
            and abs(float(wrap_angle(gyaw - s_rear[2]))) <= cfg.goal_yaw_tolerance_rad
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
                & (np.abs(wrap_angle(cyaw - gyaw)) <= cfg.goal_yaw_tolerance_rad)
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
        out[:, 2] = wrap_angle(out[:, 2])
        return out
