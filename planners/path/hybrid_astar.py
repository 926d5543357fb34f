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
  (:mod:`planners.path.astar_heuristic`); the weight ``w >= 1`` of ``f = g + w h`` is the only
  inflation (weighted A*);
* collision checks of the footprint as a few circles against the costmap's distance
  transform;
* an analytic expansion: a forward Dubins shot to the goal (:mod:`planners.path.dubins`), tried
  every few expansions and at every expansion near the goal, accepted when collision-free.

Poses in and out of the public API are the *footprint centre* ``(x, y, yaw)`` (the
simulator's ego state, ``envs.state.Ego``); the search converts them to the rear axle, where
the bicycle model moves on exact circles. :class:`planners.path.planner.PathPlanner` wraps
the search for the driving loop.

The hot parts are compiled (numba) twins of their numpy definitions, equal bit for bit
(``tests/planners/path/test_hybrid_astar.py``; the references run under
``envs.use_backend("numpy")``): an expansion (:func:`_expand_kernel` of
:meth:`HybridAStarPlanner._expand_numpy`), the shot's sampling and footprint check, and
the costmap's point queries. The heuristic grids are cached for all planners.
"""

from __future__ import annotations

import heapq
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from envs.backend import get_backend
from envs.config import DEFAULT_CONFIG, EgoConfig
from envs.geometry import wrap_angle
from planners.path.astar_heuristic import (
    OCTILE_RATIO,
    Heuristic,
    build_heuristic,
    heuristic_goal_cell,
)
from planners.path.costmap import Costmap, cost_kernel, distance_kernel
from planners.path.dubins import dubins_shortest, sample_dubins_fast
from planners.path.motion_primitives import make_primitives
from planners.search._numpy_order import pairwise_sum

__all__ = [
    "HybridAStarConfig",
    "HybridAStarPlanner",
    "PlanResult",
    "PlanStatus",
    "VehicleGeometry",
]

_TWO_PI = 2.0 * math.pi

# Heuristic grids by (static_key, heuristic cell m, car width m, goal cell (row, col)),
# shared by all planners of the process (see HybridAStarPlanner._heuristic_for). A grid of a
# 150 m x 60 m layout at 1 m is 72 kB, so the cache holds at most about 20 MB.
HEURISTIC_CACHE_SIZE = 256
_HEURISTICS: OrderedDict[tuple[int, float, float, tuple[int, int]], Heuristic] = OrderedDict()
_HEURISTICS_LOCK = threading.Lock()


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
    """Weighted hybrid A* on a :class:`~planners.path.costmap.Costmap` (Dolgov et al. 2010).

    Stateless between calls except for precomputed primitives; the heuristic grids live in
    a cache shared by all planners, keyed by (static costmap layer, goal cell).
    """

    def __init__(self, config: HybridAStarConfig | None = None) -> None:
        self.config = config or HybridAStarConfig()
        if self.config.heuristic_weight < 1.0:
            raise ValueError("heuristic_weight must be >= 1")
        v = self.config.vehicle
        self._offsets = v.circle_offsets_m
        self._prims = make_primitives(
            steer_rad=self.config.steer_angles_rad,
            step_length_m=self.config.step_length_m,
            collision_samples=self.config.collision_samples,
            wheelbase_m=v.wheelbase_m,
            circle_offsets_m=v.circle_offsets_m,
            steer_penalty=self.config.steer_penalty,
            steer_change_penalty=self.config.steer_change_penalty,
        )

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
        offsets = self._offsets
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

    def _all_clear(self, costmap: Costmap, rear_poses: np.ndarray, loose: bool = False) -> bool:
        """``footprint_clear(costmap, rear_poses, loose).all()``; compiled
        (:func:`_footprints_clear_kernel`) unless under ``envs.use_backend("numpy")``."""
        if get_backend() == "numba":
            clear = _footprints_clear_kernel(
                rear_poses, self._offsets, self._min_clearance(loose), costmap.distance_m,
                costmap.origin_xy[0], costmap.origin_xy[1], costmap.resolution_m,
            )  # fmt: skip
            if clear >= 0:  # else a non-finite pose: the reference raises
                return bool(clear)
        return bool(self.footprint_clear(costmap, rear_poses, loose).all())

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
        """The heuristic grid towards ``goal_xy`` (rear axle), from the shared cache.

        :func:`build_heuristic` reads only the static layer (its distance transform), the
        goal's heuristic cell (:func:`heuristic_goal_cell`), the cell edge and the car
        width, so the grid is cached under the layer's ``static_key`` and those, in one LRU
        shared by every planner of the process: the perception pipelines of all env slots
        share the static layers (``planners.pipeline``), and a layout has only a few goals
        (the route in ``goal_stride_m`` strides). A costmap without a static key (-1) is
        never cached.
        """
        cell = self.config.heuristic_resolution_m
        width = self.config.vehicle.width_m
        if costmap.static_key < 0:
            return build_heuristic(costmap, goal_xy, cell, width)
        cell_m, goal_rc = heuristic_goal_cell(costmap, goal_xy, cell)
        key = (costmap.static_key, cell_m, width, goal_rc)
        with _HEURISTICS_LOCK:
            found = _HEURISTICS.get(key)
            if found is not None:
                _HEURISTICS.move_to_end(key)
                return found
        found = build_heuristic(costmap, goal_xy, cell, width)
        with _HEURISTICS_LOCK:
            _HEURISTICS[key] = found
            if len(_HEURISTICS) > HEURISTIC_CACHE_SIZE:
                _HEURISTICS.popitem(last=False)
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
        poses, curvature = sample_dubins_fast(rear, segments, radius, cfg.check_step_m)
        if not self._all_clear(costmap, poses):
            return None
        steer = np.abs(np.arctan(curvature * cfg.vehicle.wheelbase_m))
        if get_backend() == "numba":
            costs = _footprint_costs_kernel(
                poses, self._offsets, costmap.cost, costmap.origin_xy[0], costmap.origin_xy[1],
                costmap.resolution_m, np.float32(costmap.config.lethal_cost),
            )  # fmt: skip
        else:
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
        s_rear = self._to_rear(np.asarray(start, dtype=np.float64))
        g_rear = self._to_rear(np.asarray(goal, dtype=np.float64))
        start_only = np.asarray([s_rear], dtype=np.float64)
        start_strict = self._all_clear(costmap, start_only)
        if not start_strict and not self._all_clear(costmap, start_only, loose=True):
            return self._result(t0, PlanStatus.START_IN_COLLISION, start_only, math.inf, 0)
        grace_m = 0.0 if start_strict else cfg.start_grace_m
        if not self._all_clear(costmap, np.asarray([g_rear], dtype=np.float64)):
            return self._result(t0, PlanStatus.GOAL_IN_COLLISION, start_only, math.inf, 0)
        h_grid = self._heuristic_for(costmap, (g_rear[0], g_rear[1]))
        gx, gy, gyaw = g_rear
        h0 = max(math.hypot(gx - s_rear[0], gy - s_rear[1]), h_grid.at(s_rear[0], s_rear[1]))
        if not math.isfinite(h0):
            return self._result(t0, PlanStatus.NO_PATH, start_only, math.inf, 0)
        if (
            math.hypot(gx - s_rear[0], gy - s_rear[1]) <= cfg.goal_tolerance_m
            and abs(float(wrap_angle(gyaw - s_rear[2]))) <= cfg.goal_yaw_tolerance_rad
        ):
            return self._result(t0, PlanStatus.SUCCESS, start_only, 0.0, 0)
        # Closed-set grid over the costmap's extent.
        grid = self._search_grid(costmap, h_grid, g_rear)
        best_g, closed = _search_buffers(grid.nx * grid.ny * grid.n_yaw)
        start_cell = int(_cells_numpy(grid, np.asarray(s_rear[0]), np.asarray(s_rear[1]),
                                      np.asarray(s_rear[2])))  # fmt: skip
        nodes = _Nodes(s_rear, int(np.argmin(np.abs(cfg.steer_angles_rad - start_steer_rad))),
                       start_cell)  # fmt: skip
        best_g[start_cell] = 0.0
        try:
            status, node, cost, expansions = self._search(
                costmap, nodes, g_rear, h_grid, h0, grid, best_g, closed, grace_m, t0)
            if status is _SHOT:
                shot_cost, shot_poses = cost
                rear_path = np.concatenate([self._trace_nodes(node, nodes), shot_poses])
                return self._result(t0, PlanStatus.SUCCESS, rear_path,
                                    nodes.gs[node] + shot_cost, expansions)  # fmt: skip
            return self._result(t0, status, self._trace_nodes(node, nodes), cost, expansions)
        finally:  # leave the shared buffers as found: every touched cell is in ``cells``
            touched = np.asarray(nodes.cells, dtype=np.intp)
            best_g[touched] = np.inf
            closed[touched] = False

    def _result(self, t0: float, status: PlanStatus, rear_path: np.ndarray, cost: float,
                expansions: int) -> PlanResult:
        """The :class:`PlanResult` of a search that started at ``t0`` (perf counter)."""
        return PlanResult(
            path=self._centre_path(rear_path),
            success=status is PlanStatus.SUCCESS,
            status=status,
            cost=cost if status is PlanStatus.SUCCESS else math.inf,
            expansions=expansions,
            time_ms=1e3 * (time.perf_counter() - t0),
        )

    def _trace_nodes(self, node: int, nodes: _Nodes) -> np.ndarray:
        return self._trace(node, nodes.xs, nodes.ys, nodes.yaws, nodes.parents, nodes.steer_idx)

    def _search(
        self, costmap: Costmap, nodes: _Nodes, g_rear: tuple[float, float, float],
        h_grid: Heuristic, h0: float, grid: _SearchGrid, best_g: np.ndarray,
        closed: np.ndarray, grace_m: float, t0: float,
    ) -> tuple[Any, int, Any, int]:
        """The weighted A* loop from ``nodes``' root: ``(status, node, cost, expansions)``,
        with status :data:`_SHOT` (the analytic shot from ``node`` reached the goal; cost is
        ``(shot cost, shot poses)``) or a :class:`PlanStatus` whose path ends at ``node``."""
        cfg = self.config
        gx, gy, _ = g_rear
        w = cfg.heuristic_weight
        heap: list[tuple[float, int]] = [(w * h0, 0)]
        closest, closest_h = 0, h0
        strict_clear = self._min_clearance(loose=False)
        loose_clear = self._min_clearance(loose=True)
        sx0, sy0 = nodes.xs[0], nodes.ys[0]
        expansions = 0
        deadline = t0 + cfg.max_time_ms * 1e-3
        scratch = _ExpandScratch(self._prims.end.shape[0], tuple(grid))
        while heap:
            _, node = heapq.heappop(heap)
            if closed[nodes.cells[node]]:
                continue
            closed[nodes.cells[node]] = True
            x, y, yaw = nodes.xs[node], nodes.ys[node], nodes.yaws[node]
            near_goal = math.hypot(gx - x, gy - y) < cfg.shot_always_within_m
            if expansions % cfg.shot_interval == 0 or near_goal:
                limited = not near_goal and expansions < cfg.shot_cost_limit_expansions
                shot = self._try_shot(costmap, (x, y, yaw), g_rear, cost_limited=limited)
                if shot is not None:
                    return _SHOT, node, shot, expansions
            expansions += 1
            if expansions > cfg.max_expansions:
                return PlanStatus.EXPANSION_CAP, closest, math.inf, expansions - 1
            if (expansions & 15) == 0 and time.perf_counter() > deadline:
                return PlanStatus.TIME_CAP, closest, math.inf, expansions
            in_grace = grace_m > 0.0 and math.hypot(x - sx0, y - sy0) < grace_m
            found = self._children(costmap, node, nodes, loose_clear if in_grace else strict_clear,
                                   best_g, closed, h_grid, grid, scratch)  # fmt: skip
            if found is None:
                continue
            cx, cy, cyaw, g_new, h_new, cell_new, reached, order = found
            for k in order:
                child = nodes.add(float(cx[k]), float(cy[k]), float(cyaw[k]), float(g_new[k]),
                                  node, k, int(cell_new[k]))  # fmt: skip
                best_g[nodes.cells[child]] = g_new[k]
                hk = float(h_new[k])
                if hk < closest_h:
                    closest, closest_h = child, hk
                if reached[k]:
                    return PlanStatus.SUCCESS, child, float(g_new[k]), expansions
                heapq.heappush(heap, (float(g_new[k]) + w * hk, child))
        return PlanStatus.NO_PATH, closest, math.inf, expansions

    def _children(
        self, costmap: Costmap, node: int, nodes: _Nodes, min_clear: float,
        best_g: np.ndarray, closed: np.ndarray, h_grid: Heuristic, grid: _SearchGrid,
        scratch: _ExpandScratch,
    ) -> tuple[Any, ...] | None:
        """The kept children of ``node`` (x, y, yaw, g, h, cell, reached, order), by the
        compiled kernel or the numpy reference; None when none is kept."""
        prims = self._prims
        x, y, yaw, g = nodes.xs[node], nodes.ys[node], nodes.yaws[node], nodes.gs[node]
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, s], [-s, c]])  # row vectors: p_world = p_local @ rot + t
        # The rotation stays numpy's product (BLAS, which may fuse multiply-adds)
        # under both backends, so that the kernel starts from the same circles.
        rotated = prims.check_points @ rot
        n_kept = -1  # the reference's turn (it raises for a non-finite point)
        if get_backend() == "numba":
            n_kept = _expand_kernel(
                rotated, x, y, yaw, c, s, g, nodes.steer_idx[node], min_clear,
                costmap.distance_m, costmap.cost, prims.end, prims.base_cost,
                prims.change_cost, best_g, closed, h_grid.distance_m, scratch.grid,
                scratch.out, scratch.cells, scratch.order,
            )  # fmt: skip
        if n_kept == 0:
            return None
        if n_kept > 0:
            cx, cy, cyaw, g_new, h_new, reached = scratch.out.tolist()
            return (cx, cy, cyaw, g_new, h_new, scratch.cells.tolist(), reached,
                    scratch.order[:n_kept].tolist())  # fmt: skip
        return self._expand_numpy(
            costmap, rotated, (x, y, yaw, c, s, g), nodes.steer_idx[node], min_clear,
            best_g, closed, h_grid, grid,
        )  # fmt: skip

    def _search_grid(
        self, costmap: Costmap, h_grid: Heuristic, goal: tuple[float, float, float]
    ) -> _SearchGrid:
        """The constants of a search on ``costmap`` towards the rear-axle ``goal``."""
        cfg = self.config
        ox, oy = costmap.origin_xy
        size_x, size_y = costmap.size_m
        res = cfg.xy_resolution_m
        nx, ny = max(math.ceil(size_x / res), 1), max(math.ceil(size_y / res), 1)
        return _SearchGrid(
            float(ox), float(oy), float(costmap.resolution_m), float(costmap.config.lethal_cost),
            float(cfg.step_length_m * cfg.costmap_weight), int(nx), int(ny), int(cfg.yaw_bins),
            float(res), float(_TWO_PI / cfg.yaw_bins), float(h_grid.origin_xy[0]),
            float(h_grid.origin_xy[1]), float(h_grid.cell_m), float(h_grid.slack_m),
            float(goal[0]), float(goal[1]), float(goal[2]), float(cfg.goal_tolerance_m),
            float(cfg.goal_yaw_tolerance_rad), OCTILE_RATIO,
        )  # fmt: skip

    def _expand_numpy(
        self,
        costmap: Costmap,
        rotated: np.ndarray,
        node: tuple[float, float, float, float, float, float],
        parent_steer: int,
        min_clear: float,
        best_g: np.ndarray,
        closed: np.ndarray,
        h_grid: Heuristic,
        grid: _SearchGrid,
    ) -> tuple[np.ndarray, ...] | None:
        """The children of one expansion: the numpy definition of :func:`_expand_kernel`.

        Args:
            rotated: ``[K * S * C, 2]`` the primitives' check points rotated by the node's yaw.
            node: the node's rear-axle ``(x, y, yaw, cos yaw, sin yaw, cost g)``.
            parent_steer: the node's steering index (for the steering-change penalty).
            min_clear: the clearance that the footprint circles need.
            best_g, closed: the closed-set arrays; h_grid: the heuristic; grid: the search's.
        Returns:
            None when no child is kept, else ``(x, y, yaw, g, h, cell, reached [K],
            kept indices)``.
        """
        prims = self._prims
        cfg = self.config
        x, y, yaw, c, s, g = node
        gx, gy, gyaw = grid.goal_x, grid.goal_y, grid.goal_yaw
        end = prims.end
        n_k = end.shape[0]
        circles = rotated.copy()
        circles[:, 0] += x
        circles[:, 1] += y
        clear = costmap.clearance_at(circles).reshape(n_k, -1).min(axis=1) >= min_clear
        if not clear.any():
            return None
        path_cost = costmap.cost_at(circles).reshape(n_k, -1).mean(axis=1)
        cx = x + end[:, 0] * c - end[:, 1] * s
        cy = y + end[:, 0] * s + end[:, 1] * c
        cyaw = yaw + end[:, 2]
        g_new = (
            g
            + prims.base_cost
            + prims.change_cost[parent_steer]
            + cfg.step_length_m * cfg.costmap_weight * path_cost
        )
        cell_new = _cells_numpy(grid, cx, cy, cyaw)
        keep = clear & (g_new < best_g[cell_new]) & ~closed[cell_new]
        if not keep.any():
            return None
        h_new = np.maximum(np.hypot(gx - cx, gy - cy), h_grid(cx, cy))
        keep &= np.isfinite(h_new)
        reached = (
            keep
            & (np.hypot(gx - cx, gy - cy) <= cfg.goal_tolerance_m)
            & (np.abs(wrap_angle(cyaw - gyaw)) <= cfg.goal_yaw_tolerance_rad)
        )
        return cx, cy, cyaw, g_new, h_new, cell_new, reached, np.flatnonzero(keep).tolist()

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

    def _centre_path(self, rear_path: np.ndarray) -> np.ndarray:
        """The returned path of rear-axle poses ``[F, 3]``: footprint centres, resampled;
        compiled (:func:`_centre_path_kernel`) unless under ``envs.use_backend("numpy")``."""
        if get_backend() == "numba":
            return _centre_path_kernel(
                np.ascontiguousarray(rear_path, dtype=np.float64),
                float(self.config.vehicle.rear_to_center_m), float(self.config.path_spacing_m),
            )
        return self._resample(self._to_center(rear_path))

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


# --------------------------------------------------------------------------------------------
# Compiled expansion
# --------------------------------------------------------------------------------------------


class _SearchGrid(NamedTuple):
    """Constants of one search for :func:`_expand_kernel` (a numba-compatible record).

    Attributes:
        map_x, map_y, map_res: the costmap's origin and cell edge, m.
        lethal_cost: the costmap's cost off the map.
        cost_per_m: step length x costmap weight.
        nx, ny, n_yaw, cell_m, yaw_res: the closed-set grid (its origin is the costmap's).
        h_x, h_y, h_cell, h_slack: the heuristic grid's origin, cell edge and slack, m.
        goal_x, goal_y, goal_yaw: the goal's rear-axle pose.
        goal_tol, goal_yaw_tol: the goal's tolerances, m and rad.
        h_ratio: the heuristic's octile ratio (:class:`planners.path.astar_heuristic.Heuristic`).
    """

    map_x: float
    map_y: float
    map_res: float
    lethal_cost: float
    cost_per_m: float
    nx: int
    ny: int
    n_yaw: int
    cell_m: float
    yaw_res: float
    h_x: float
    h_y: float
    h_cell: float
    h_slack: float
    goal_x: float
    goal_y: float
    goal_yaw: float
    goal_tol: float
    goal_yaw_tol: float
    h_ratio: float


def _cells_numpy(grid: _SearchGrid, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Closed-set cells of rear-axle poses (the numpy definition)."""
    ix = np.clip(((x - grid.map_x) / grid.cell_m).astype(np.intp), 0, grid.nx - 1)
    iy = np.clip(((y - grid.map_y) / grid.cell_m).astype(np.intp), 0, grid.ny - 1)
    iyaw = ((yaw % _TWO_PI) / grid.yaw_res).astype(np.intp) % grid.n_yaw
    return (iyaw * grid.ny + iy) * grid.nx + ix


_BUFFERS = threading.local()


_SHOT = object()
"""The search's status when an analytic shot reached the goal (the search loop's return)."""


class _Nodes:
    """The search's nodes as parallel lists (node = index), from the root."""

    __slots__ = ("cells", "gs", "parents", "steer_idx", "xs", "yaws", "ys")

    def __init__(self, root: tuple[float, float, float], steer: int, cell: int) -> None:
        self.xs: list[float] = [root[0]]
        self.ys: list[float] = [root[1]]
        self.yaws: list[float] = [root[2]]
        self.gs: list[float] = [0.0]
        self.parents: list[int] = [-1]
        self.steer_idx: list[int] = [steer]
        self.cells: list[int] = [cell]

    def add(self, x: float, y: float, yaw: float, g: float, parent: int, steer: int,
            cell: int) -> int:
        """Append a node; its index."""
        self.xs.append(x)
        self.ys.append(y)
        self.yaws.append(yaw)
        self.gs.append(g)
        self.parents.append(parent)
        self.steer_idx.append(steer)
        self.cells.append(cell)
        return len(self.xs) - 1


class _ExpandScratch:
    """The expansion kernel's output buffers (x, y, yaw, g, h, reached; cells; order) and
    the search grid as the plain tuple numba dispatches fastest, for one search."""

    def __init__(self, n_prims: int, grid: tuple[Any, ...]) -> None:
        self.out = np.empty((6, n_prims))
        self.cells = np.empty(n_prims, np.int64)
        self.order = np.empty(n_prims, np.int64)
        self.grid = grid


def _search_buffers(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(best_g [n] = inf, closed [n] = False)``, the closed-set arrays of a search.

    Allocating and filling them took a tenth of a millisecond per search; they are kept
    per size for all searches of this thread instead, and each search resets the cells it
    touched before it returns.
    """
    pool = getattr(_BUFFERS, "pool", None)
    if pool is None:
        pool = _BUFFERS.pool = {}
    found = pool.get(n)
    if found is None:
        found = (np.full(n, np.inf), np.zeros(n, dtype=bool))
        pool[n] = found
    return found


@njit(cache=True, error_model="numpy")
def _expand_kernel(
    rotated: np.ndarray,
    x: float,
    y: float,
    yaw: float,
    c: float,
    s: float,
    g: float,
    parent_steer: int,
    min_clear: float,
    dist: np.ndarray,
    cost: np.ndarray,
    end: np.ndarray,
    base_cost: np.ndarray,
    change_cost: np.ndarray,
    best_g: np.ndarray,
    closed: np.ndarray,
    h_dist: np.ndarray,
    grid: tuple,
    out: np.ndarray,
    out_cells: np.ndarray,
    out_order: np.ndarray,
) -> int:
    """The children of one expansion, as :meth:`HybridAStarPlanner._expand_numpy` computes them.

    Each float operation is the reference's, in its order and precision (the mean cost in
    float32 in numpy's pairwise order, the cost term in float32), so the results are equal
    bit for bit. Writes the kept children's ``(x, y, yaw, g, h, reached)`` into
    ``out [6, K]``, their closed-set cells into ``out_cells [K]`` and their indices, in
    order, into ``out_order``; returns how many were kept, or -1 for a non-finite check
    point (where the reference raises).
    """
    p = _SearchGrid(*grid)
    n_k = end.shape[0]
    per = rotated.shape[0] // n_k
    points = np.empty_like(rotated)
    for i in range(rotated.shape[0]):
        points[i, 0] = rotated[i, 0] + x
        points[i, 1] = rotated[i, 1] + y
    clearance, finite = distance_kernel(points, dist, p.map_x, p.map_y, p.map_res, True)
    if not finite:
        return -1
    clear = np.empty(n_k, np.bool_)
    any_clear = False
    for k in range(n_k):
        m = clearance[k * per]
        for j in range(1, per):
            m = min(m, clearance[k * per + j])
        clear[k] = m >= min_clear
        any_clear = any_clear or clear[k]
    if not any_clear:
        return 0
    costs = cost_kernel(points, cost, p.map_x, p.map_y, p.map_res, np.float32(p.lethal_cost))
    cost_per_m = np.float32(p.cost_per_m)
    h_rows, h_cols = h_dist.shape
    n_kept = 0
    for k in range(n_k):
        if not clear[k]:
            continue
        mean = np.float32(np.float64(pairwise_sum(costs, k * per, per, _F32_ZERO)) / per)
        g_k = g + base_cost[k] + change_cost[parent_steer, k] + np.float64(cost_per_m * mean)
        cx = x + end[k, 0] * c - end[k, 1] * s
        cy = y + end[k, 0] * s + end[k, 1] * c
        cyaw = yaw + end[k, 2]
        ix = min(max(int((cx - p.map_x) / p.cell_m), 0), p.nx - 1)
        iy = min(max(int((cy - p.map_y) / p.cell_m), 0), p.ny - 1)
        iyaw = int((cyaw % _TWO_PI) / p.yaw_res) % p.n_yaw
        cell = (iyaw * p.ny + iy) * p.nx + ix
        if not (g_k < best_g[cell]) or closed[cell]:
            continue
        euclid = np.hypot(p.goal_x - cx, p.goal_y - cy)
        col = min(max(int((cx - p.h_x) / p.h_cell), 0), h_cols - 1)
        row = min(max(int((cy - p.h_y) / p.h_cell), 0), h_rows - 1)
        h_grid = h_dist[row, col] / p.h_ratio - p.h_slack
        h_k = euclid if euclid >= h_grid else h_grid  # np.maximum without NaNs
        if not np.isfinite(h_k):
            continue
        turn = (cyaw - p.goal_yaw + np.pi) % (2.0 * np.pi) - np.pi
        reached = euclid <= p.goal_tol and abs(turn) <= p.goal_yaw_tol
        out[0, k] = cx
        out[1, k] = cy
        out[2, k] = cyaw
        out[3, k] = g_k
        out[4, k] = h_k
        out[5, k] = 1.0 if reached else 0.0
        out_cells[k] = cell
        out_order[n_kept] = k
        n_kept += 1
    return n_kept


_F32_ZERO = np.float32(-0.0)  # numpy's float32 pairwise sums start here


@njit(cache=True, error_model="numpy", inline="always")
def _circle_centres(rear_poses: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``[P * C, 2]`` the footprint circle centres of rear-axle poses ``[P, 3]``, each
    ``offsets [C]`` ahead of the axle along its heading (pose-major)."""
    n, m = rear_poses.shape[0], offsets.shape[0]
    circles = np.empty((n * m, 2))
    for i in range(n):
        c, s = np.cos(rear_poses[i, 2]), np.sin(rear_poses[i, 2])
        for j in range(m):
            circles[i * m + j, 0] = rear_poses[i, 0] + c * offsets[j]
            circles[i * m + j, 1] = rear_poses[i, 1] + s * offsets[j]
    return circles


@njit(cache=True, error_model="numpy")
def _footprints_clear_kernel(
    rear_poses: np.ndarray,
    offsets: np.ndarray,
    min_clear: float,
    dist: np.ndarray,
    map_x: float,
    map_y: float,
    map_res: float,
) -> int:
    """Whether every rear-axle pose ``[P, 3]`` keeps its footprint circles (``offsets [C]``
    ahead of the axle) ``min_clear`` from lethal cells: 1 or 0, as ``footprint_clear(...)
    .all()`` computes it, or -1 for a non-finite pose (where the reference raises)."""
    n, m = rear_poses.shape[0], offsets.shape[0]
    circles = _circle_centres(rear_poses, offsets)
    clearance, finite = distance_kernel(circles, dist, map_x, map_y, map_res, True)
    if not finite:
        return -1
    for i in range(n * m):
        if not clearance[i] >= min_clear:
            return 0
    return 1


@njit(cache=True, error_model="numpy")
def _footprint_costs_kernel(
    rear_poses: np.ndarray,
    offsets: np.ndarray,
    cost: np.ndarray,
    map_x: float,
    map_y: float,
    map_res: float,
    lethal: np.float32,
) -> np.ndarray:
    """``costmap.cost_at(planner._circles(rear_poses))``: ``float32 [P, C]``."""
    n, m = rear_poses.shape[0], offsets.shape[0]
    circles = _circle_centres(rear_poses, offsets)
    return cost_kernel(circles, cost, map_x, map_y, map_res, lethal).reshape(n, m)


@njit(cache=True, error_model="numpy")
def _interp_sorted(x: float, xp: np.ndarray, fp: np.ndarray, j: int) -> float:
    """``np.interp(x, xp, fp)`` at the index ``j`` with ``xp[j] <= x < xp[j + 1]`` (-1 before
    ``xp[0]``, ``len(xp)`` after its end), numpy's formula and special cases included."""
    n = xp.shape[0]
    if j == -1:
        return fp[0]
    if j >= n - 1:
        return fp[n - 1]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    value = slope * (x - xp[j]) + fp[j]
    if np.isnan(value):  # numpy tries from the other end
        value = slope * (x - xp[j + 1]) + fp[j + 1]
        if np.isnan(value) and fp[j] == fp[j + 1]:
            value = fp[j]
    return value


@njit(cache=True, error_model="numpy")
def _centre_path_kernel(rear: np.ndarray, rear_to_center: float, spacing: float) -> np.ndarray:
    """``HybridAStarPlanner._resample(HybridAStarPlanner._to_center(rear))``.

    The same operations: the arc length as numpy's cumulative sum, the targets as
    ``np.linspace``'s, the heading unwrapped as ``np.unwrap`` does (period 2 pi, the
    boundary case included), ``np.interp`` at each target and the heading wrapped again.
    """
    n = rear.shape[0]
    poses = np.empty((n, 3))
    for i in range(n):
        poses[i, 0] = rear[i, 0] + rear_to_center * np.cos(rear[i, 2])
        poses[i, 1] = rear[i, 1] + rear_to_center * np.sin(rear[i, 2])
        poses[i, 2] = rear[i, 2]
    if n < 2:
        return poses
    arc = np.empty(n)
    arc[0] = 0.0
    for i in range(n - 1):
        step = np.hypot(poses[i + 1, 0] - poses[i, 0], poses[i + 1, 1] - poses[i, 1])
        arc[i + 1] = step if i == 0 else arc[i] + step
    total = arc[n - 1]
    if total < 1e-9:
        return poses[:1].copy()
    m = max(math.ceil(total / spacing - 1e-9), 1)
    spacing_used = total / m
    yaw = np.empty(n)
    yaw[0] = poses[0, 2]
    correction = 0.0
    for i in range(n - 1):
        dd = poses[i + 1, 2] - poses[i, 2]
        ddmod = (dd + math.pi) % _TWO_PI - math.pi
        if ddmod == -math.pi and dd > 0:
            ddmod = math.pi
        ph = ddmod - dd
        if abs(dd) < math.pi:
            ph = 0.0
        correction = ph if i == 0 else correction + ph
        yaw[i + 1] = poses[i + 1, 2] + correction
    out = np.empty((m + 1, 3))
    for k in range(m + 1):
        x = total if k == m else k * spacing_used + 0.0
        j = np.searchsorted(arc, x, side="right") - 1
        if x > arc[n - 1]:
            j = n
        out[k, 0] = _interp_sorted(x, arc, poses[:, 0], j)
        out[k, 1] = _interp_sorted(x, arc, poses[:, 1], j)
        heading = _interp_sorted(x, arc, yaw, j)
        out[k, 2] = (heading + np.pi) % (2.0 * np.pi) - np.pi
    return out
