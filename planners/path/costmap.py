"""Costmap of the ego's path planner (paper Alg. 1, module PathPlanner: "M <- generate costmap").

The paper's path planner plans on a costmap "representing c, P^exo_1..P^exo_n": the static
scene (road, sidewalks, parked cars) enriched with the exo agents' predicted paths. This
module builds that grid in two layers:

* a **static layer**, built once per scene layout from oriented rectangles: a class raster
  (outside / road / sidewalk / obstacle) that the intention-image renderer reuses, the
  lethal mask (everything that is not road), the Euclidean distance of every cell to the
  nearest lethal cell (``cv2.distanceTransform``) and a small soft inflation cost that keeps
  the path off the kerb and the parked cars;
* a **dynamic layer** of predicted exo paths, drawn with ``cv2`` as thick polylines whose
  cost decays with the prediction time index. It is soft (never lethal), so the planner may
  still pass behind a pedestrian; it is cheap to add on top of a cached static layer
  (:meth:`Costmap.with_predictions`), because the distance transform depends on the lethal
  mask only.

The point queries (:meth:`Costmap.cost_at`, :meth:`Costmap.distance_at`,
:meth:`Costmap.clearance_at`) are compiled twins of numpy references, equal bit for bit,
and the predicted layer is drawn and summed only on the box its strokes can touch.

Grid convention: cell ``(row, col)`` covers ``x in [ox + col r, ox + (col + 1) r)`` and
``y in [oy + row r, oy + (row + 1) r)``, where ``(ox, oy)`` is ``origin_xy`` (the corner of
the map with the smallest x and y) and ``r`` the resolution in metres per cell. Arrays are
indexed ``[row, col]`` = ``[y, x]``, so row 0 is the *bottom* of the map; a renderer that
wants +y up flips the rows. A cell belongs to a rectangle when its centre lies inside the
(closed) rectangle.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import IntEnum

import cv2
import numpy as np
from numba import njit

from envs.backend import get_backend
from envs.scenarios import SurfaceKind

__all__ = [
    "CellClass",
    "Costmap",
    "CostmapConfig",
    "LayoutKind",
    "build_costmap",
    "build_static_costmap",
    "rasterize_rectangles",
]


# The kind of a static layout rectangle is the simulator's (one fact, one place).
LayoutKind = SurfaceKind


class CellClass(IntEnum):
    """Class of a costmap cell (``Costmap.classes``); the renderer colours by it."""

    OUTSIDE = 0  # not covered by any layout rectangle (buildings, off the map)
    ROAD = 1
    SIDEWALK = 2
    OBSTACLE = 3


# Later kinds overwrite earlier ones where rectangles overlap. Road over sidewalk lets a
# crossing road cut through the sidewalk rectangles of an intersection; obstacles win over
# everything because a parked car on the curb (scenario S8) must stay an obstacle.
_PAINT_ORDER: tuple[tuple[LayoutKind, CellClass], ...] = (
    (LayoutKind.SIDEWALK, CellClass.SIDEWALK),
    (LayoutKind.ROAD, CellClass.ROAD),
    (LayoutKind.OBSTACLE, CellClass.OBSTACLE),
)

# Distinct key per static layer, so planners can cache what depends on the lethal mask only
# (the holonomic heuristic). ``id()`` of an array is not safe: ids are reused after GC.
_static_keys = itertools.count()


@dataclass(frozen=True)
class CostmapConfig:
    """Weights of the costmap. Costs are dimensionless multipliers of the metres driven.

    Attributes:
        sidewalk_lethal: sidewalks are not drivable for the ego in this benchmark, so they
            are lethal by default; when False they cost ``sidewalk_cost`` instead.
        sidewalk_cost: cost of a sidewalk cell when ``sidewalk_lethal`` is False.
        lethal_cost: value stored in ``cost`` at lethal cells (finite, to keep sums finite).
        inflation_radius_m: free cells closer than this to a lethal cell pay a soft cost
            that falls linearly from ``inflation_cost`` (at the lethal cell) to 0.
        inflation_cost: peak of that inflation cost.
        prediction_cost: cost of a predicted exo position at time index 0.
        prediction_decay: factor per time index (``cost_t = prediction_cost * decay**t``):
            far-future predictions are less certain and matter less.
        prediction_radius_m: radius around the predicted path that carries its cost
            (pedestrian radius plus a safety margin).
        prediction_min_cost: predicted points cheaper than this are not drawn.
    """

    sidewalk_lethal: bool = True
    sidewalk_cost: float = 50.0
    lethal_cost: float = 1000.0
    inflation_radius_m: float = 1.5
    inflation_cost: float = 1.0
    prediction_cost: float = 5.0
    prediction_decay: float = 0.9
    prediction_radius_m: float = 1.0
    prediction_min_cost: float = 0.05


@dataclass(frozen=True)
class Costmap:
    """A 2D cost grid with its static layers; all arrays are read-only and ``[H, W]``.

    Attributes:
        origin_xy: ``(x, y)`` m of the map corner with the smallest coordinates.
        resolution_m: cell edge, m.
        classes: ``uint8 [H, W]`` :class:`CellClass` of each cell.
        lethal: ``bool [H, W]``, cells the ego footprint must never touch.
        distance_m: ``float32 [H, W]`` m, distance from each cell centre to the nearest
            lethal cell centre (0 at lethal cells; cells beyond the map border are lethal).
        static_cost: ``float32 [H, W]``, the static layer (lethal cells = ``lethal_cost``).
        cost: ``float32 [H, W]``, static plus predicted-path cost, capped at ``lethal_cost``.
        config: the weights used to build it.
        static_key: identifies the static layer; equal keys mean equal lethal masks.
    """

    origin_xy: tuple[float, float]
    resolution_m: float
    classes: np.ndarray
    lethal: np.ndarray
    distance_m: np.ndarray
    static_cost: np.ndarray
    cost: np.ndarray
    config: CostmapConfig = field(default_factory=CostmapConfig)
    static_key: int = -1

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` = (rows along y, columns along x)."""
        return (int(self.lethal.shape[0]), int(self.lethal.shape[1]))

    @property
    def size_m(self) -> tuple[float, float]:
        """``(width along x, height along y)`` in m."""
        h, w = self.shape
        return (w * self.resolution_m, h * self.resolution_m)

    def world_to_cell(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices of world points.

        Args:
            points: ``[..., 2]`` m.
        Returns:
            ``(rows, cols, inside)``: int ``[...]`` indices clipped into the grid, and bool
            ``[...]`` whether the point lies on the map at all.
        """
        p = np.asarray(points, dtype=np.float64)
        col = np.floor((p[..., 0] - self.origin_xy[0]) / self.resolution_m).astype(np.intp)
        row = np.floor((p[..., 1] - self.origin_xy[1]) / self.resolution_m).astype(np.intp)
        h, w = self.shape
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        return np.clip(row, 0, h - 1), np.clip(col, 0, w - 1), inside

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates (``x [W]``, ``y [H]``) m of the cell centres."""
        h, w = self.shape
        x = self.origin_xy[0] + (np.arange(w) + 0.5) * self.resolution_m
        y = self.origin_xy[1] + (np.arange(h) + 0.5) * self.resolution_m
        return x, y

    def cost_at(self, points: np.ndarray) -> np.ndarray:
        """Cost ``float32 [...]`` of the cell under each point ``[..., 2]`` (off map: lethal).

        Compiled (:func:`cost_kernel`); :func:`cost_at_reference` is the numpy definition
        (run under ``envs.use_backend("numpy")``).
        """
        if get_backend() == "numpy" or self.cost.dtype != np.float32:
            return cost_at_reference(self, points)
        p = np.ascontiguousarray(points, dtype=np.float64)
        out = cost_kernel(
            p.reshape(-1, 2), self.cost, self.origin_xy[0], self.origin_xy[1],
            self.resolution_m, np.float32(self.config.lethal_cost),
        )  # fmt: skip
        return out.reshape(p.shape[:-1])

    def class_at(self, points: np.ndarray) -> np.ndarray:
        """:class:`CellClass` ``uint8 [...]`` of the cell under each point ``[..., 2]``."""
        row, col, inside = self.world_to_cell(points)
        return np.where(inside, self.classes[row, col], np.uint8(CellClass.OUTSIDE))

    def is_lethal_at(self, points: np.ndarray) -> np.ndarray:
        """Whether each point ``[..., 2]`` lies in a lethal cell or off the map."""
        row, col, inside = self.world_to_cell(points)
        return ~inside | self.lethal[row, col]

    def distance_at(self, points: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of ``distance_m`` at points ``[..., 2]``; 0 off the map.

        Compiled (:func:`distance_kernel`); :func:`distance_at_reference` is the numpy
        definition: it runs under ``envs.use_backend("numpy")`` and for non-finite points
        (where it raises ``IndexError``).
        """
        return self._distance_query(points, False, distance_at_reference)

    def clearance_at(self, points: np.ndarray) -> np.ndarray:
        """Approximate distance m ``[...]`` from points ``[..., 2]`` to the nearest lethal *area*.

        ``distance_m`` is measured between cell centres; the lethal cell's own area starts
        half a cell earlier, hence the shift. Negative inside lethal cells and off the map.
        Compiled like :meth:`distance_at`; :func:`clearance_at_reference` is the definition.
        """
        return self._distance_query(points, True, clearance_at_reference)

    def _distance_query(
        self, points: np.ndarray, clearance: bool,
        reference: Callable[[Costmap, np.ndarray], np.ndarray],
    ) -> np.ndarray:  # fmt: skip
        """:func:`distance_kernel` at ``points`` (``clearance``: shifted by half a cell),
        or ``reference`` under the numpy backend and for non-finite points."""
        if get_backend() == "numpy":
            return reference(self, points)
        p = np.ascontiguousarray(points, dtype=np.float64)
        out, finite = distance_kernel(
            p.reshape(-1, 2), self.distance_m, self.origin_xy[0], self.origin_xy[1],
            self.resolution_m, clearance,
        )  # fmt: skip
        if not finite:
            return reference(self, p)
        return out.reshape(p.shape[:-1])

    def with_predictions(
        self,
        exo_paths: np.ndarray | None,
        time_window: PredictionTimeWindow | None = None,
    ) -> Costmap:
        """A new costmap: this one's static layer plus the predicted exo paths.

        Args:
            exo_paths: ``[N, T, 2]`` m predicted positions at time indices ``0..T-1``
                (non-finite rows = no prediction, e.g. an unseen agent), or None.
            time_window: draw only the predicted points the ego can reach about when the
                agent is there (see :func:`time_gate`); None draws every point.
        Returns:
            A costmap that shares the static arrays and has a new ``cost``.
        """
        if exo_paths is None or np.size(exo_paths) == 0:
            return replace(self, cost=self.static_cost)
        exo_paths = np.asarray(exo_paths, dtype=np.float64)
        if time_window is not None:
            exo_paths = time_gate(exo_paths, time_window)
        lethal = np.float32(self.config.lethal_cost)
        if get_backend() == "numpy":
            dynamic = _draw_predictions(
                exo_paths, self.shape, self.origin_xy, self.resolution_m, self.config
            )
            cost = np.minimum(self.static_cost + dynamic, lethal)
        else:
            # The reference's arithmetic, on the drawn box only: elsewhere the predicted
            # cost is 0 and the cell holds the capped static cost.
            cost = _capped_static_cost(self).copy()
            drawn = _draw_predictions_boxed(
                exo_paths, self.shape, self.origin_xy, self.resolution_m, self.config
            )
            if drawn is not None:
                dynamic, box = drawn
                cost[box] = np.minimum(self.static_cost[box] + dynamic, lethal)
        cost.setflags(write=False)
        return replace(self, cost=cost)


_CAPPED: OrderedDict[int, np.ndarray] = OrderedDict()
_CAPPED_LOCK = threading.Lock()


def _capped_static_cost(costmap: Costmap) -> np.ndarray:
    """``min(static_cost + 0, lethal_cost)``, the cost of a map without predictions, kept
    per static layer (``static_key``; the last 64)."""
    key = costmap.static_key
    with _CAPPED_LOCK:
        found = _CAPPED.get(key) if key >= 0 else None
    if found is None:
        zero, lethal = np.float32(0.0), np.float32(costmap.config.lethal_cost)
        found = np.minimum(costmap.static_cost + zero, lethal)
        found.setflags(write=False)
        if key >= 0:
            with _CAPPED_LOCK:
                _CAPPED[key] = found
                if len(_CAPPED) > 64:
                    _CAPPED.popitem(last=False)
    return found


@dataclass(frozen=True)
class PredictionTimeWindow:
    """Which predicted points matter to the ego now (time-aware prediction costs).

    Attributes:
        ego_xy: ``[2]`` m ego position; ego_speed_mps: its speed.
        dt_s: time between predicted points (index t is at ``t * dt_s``).
        window_s: a point is kept when the ego's arrival time there, distance /
            ``max(speed, min_speed_mps)``, is within this of the point's time.
        min_speed_mps: floor of the speed in the arrival time (a stopped ego still plans).
    """

    ego_xy: tuple[float, float]
    ego_speed_mps: float
    dt_s: float
    window_s: float
    min_speed_mps: float = 2.0


def time_gate(exo_paths: np.ndarray, window: PredictionTimeWindow) -> np.ndarray:
    """``exo_paths [N, T, 2]`` with the points outside the time window set to NaN.

    A crossing pedestrian's predicted line spans the road; without the gate a path
    planner pays for (and detours around) the positions the pedestrian will hold long
    after the ego has passed, or has long left.
    """
    paths = np.array(exo_paths, dtype=np.float64, copy=True)
    d = np.hypot(paths[..., 0] - window.ego_xy[0], paths[..., 1] - window.ego_xy[1])
    t_arrive = d / max(float(window.ego_speed_mps), window.min_speed_mps)
    t_point = np.arange(paths.shape[-2]) * window.dt_s
    paths[np.abs(t_arrive - t_point) > window.window_s] = np.nan
    return paths


def cost_at_reference(costmap: Costmap, points: np.ndarray) -> np.ndarray:
    """The numpy definition of :meth:`Costmap.cost_at` (the tests hold the two equal)."""
    row, col, inside = costmap.world_to_cell(points)
    return np.where(inside, costmap.cost[row, col], np.float32(costmap.config.lethal_cost))


def distance_at_reference(costmap: Costmap, points: np.ndarray) -> np.ndarray:
    """The numpy definition of :meth:`Costmap.distance_at`."""
    p = np.asarray(points, dtype=np.float64)
    h, w = costmap.shape
    # Continuous cell coordinates with cell centres at integers.
    u = (p[..., 0] - costmap.origin_xy[0]) / costmap.resolution_m - 0.5
    v = (p[..., 1] - costmap.origin_xy[1]) / costmap.resolution_m - 0.5
    inside = (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    u = np.clip(u, 0.0, w - 1.0)
    v = np.clip(v, 0.0, h - 1.0)
    c0 = np.minimum(np.floor(u).astype(np.intp), max(w - 2, 0))
    r0 = np.minimum(np.floor(v).astype(np.intp), max(h - 2, 0))
    c1 = np.minimum(c0 + 1, w - 1)
    r1 = np.minimum(r0 + 1, h - 1)
    fu = u - c0
    fv = v - r0
    d = costmap.distance_m
    top = d[r0, c0] * (1.0 - fu) + d[r0, c1] * fu
    bottom = d[r1, c0] * (1.0 - fu) + d[r1, c1] * fu
    return np.where(inside, top * (1.0 - fv) + bottom * fv, 0.0)


def clearance_at_reference(costmap: Costmap, points: np.ndarray) -> np.ndarray:
    """The numpy definition of :meth:`Costmap.clearance_at`."""
    d = distance_at_reference(costmap, points) - 0.5 * costmap.resolution_m
    _, _, inside = costmap.world_to_cell(points)
    return np.where(inside, d, -costmap.resolution_m)


# The kernels repeat the references' float operations one by one, in the same order and
# precision (float32 grid values promoted to float64 before the products), so their results
# are equal bit for bit; a cell index is compared as a float, which for finite and
# non-finite points alike gives the references' inside test.


@njit(cache=True, error_model="numpy")
def cost_kernel(
    points: np.ndarray, cost: np.ndarray, ox: float, oy: float, res: float, lethal: np.float32
) -> np.ndarray:
    """:func:`cost_at_reference` of ``points [n, 2]`` -> ``float32 [n]``."""
    h, w = cost.shape
    out = np.empty(points.shape[0], np.float32)
    for i in range(points.shape[0]):
        col = np.floor((points[i, 0] - ox) / res)
        row = np.floor((points[i, 1] - oy) / res)
        if col >= 0 and col < w and row >= 0 and row < h:
            out[i] = cost[int(row), int(col)]
        else:
            out[i] = lethal
    return out


@njit(cache=True, error_model="numpy")
def distance_kernel(
    points: np.ndarray, dist: np.ndarray, ox: float, oy: float, res: float, clearance: bool
) -> tuple[np.ndarray, bool]:
    """:func:`distance_at_reference` (or, with ``clearance``, :func:`clearance_at_reference`)
    of ``points [n, 2]`` -> ``(float64 [n], whether every point was finite)``."""
    h, w = dist.shape
    c_max = max(w - 2, 0)
    r_max = max(h - 2, 0)
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        px, py = points[i, 0], points[i, 1]
        if not (np.isfinite(px) and np.isfinite(py)):
            return out, False
        tx = (px - ox) / res
        ty = (py - oy) / res
        u = tx - 0.5
        v = ty - 0.5
        value = 0.0
        if u > -0.5 and u < w - 0.5 and v > -0.5 and v < h - 0.5:
            u = min(max(u, 0.0), w - 1.0)
            v = min(max(v, 0.0), h - 1.0)
            c0 = min(int(np.floor(u)), c_max)
            r0 = min(int(np.floor(v)), r_max)
            c1 = min(c0 + 1, w - 1)
            r1 = min(r0 + 1, h - 1)
            fu = u - c0
            fv = v - r0
            top = np.float64(dist[r0, c0]) * (1.0 - fu) + np.float64(dist[r0, c1]) * fu
            bottom = np.float64(dist[r1, c0]) * (1.0 - fu) + np.float64(dist[r1, c1]) * fu
            value = top * (1.0 - fv) + bottom * fv
        if clearance:
            col = np.floor(tx)
            row = np.floor(ty)
            if col >= 0 and col < w and row >= 0 and row < h:
                value = value - 0.5 * res
            else:
                value = -res
        out[i] = value
    return out, True


def _grid_shape(size_m: tuple[float, float], resolution_m: float) -> tuple[int, int]:
    # A tiny epsilon so that 100 m / 0.25 m gives 400 cells, not 401, under float rounding.
    w = math.ceil(size_m[0] / resolution_m - 1e-9)
    h = math.ceil(size_m[1] / resolution_m - 1e-9)
    return (max(h, 1), max(w, 1))


def rasterize_rectangles(
    rects: np.ndarray,
    origin_xy: tuple[float, float],
    shape: tuple[int, int],
    resolution_m: float,
) -> np.ndarray:
    """Union mask of oriented rectangles on a grid (cell centre inside = covered).

    Only the cells of each rectangle's bounding box are tested, so the cost is the area of
    the rectangles, not ``M x`` the map.

    Args:
        rects: ``[M, 5]`` (cx m, cy m, yaw rad, length m along yaw, width m).
        origin_xy, shape, resolution_m: the grid (see the module docstring).
    Returns:
        bool ``[H, W]``.
    """
    h, w = shape
    mask = np.zeros((h, w), dtype=bool)
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    ox, oy = origin_xy
    for cx, cy, yaw, length, width in rects:
        c, s = math.cos(yaw), math.sin(yaw)
        # Half extents of the axis-aligned bounding box of the rotated rectangle.
        ex = 0.5 * (abs(c) * length + abs(s) * width)
        ey = 0.5 * (abs(s) * length + abs(c) * width)
        c_lo = max(math.floor((cx - ex - ox) / resolution_m - 0.5), 0)
        c_hi = min(math.ceil((cx + ex - ox) / resolution_m - 0.5), w - 1)
        r_lo = max(math.floor((cy - ey - oy) / resolution_m - 0.5), 0)
        r_hi = min(math.ceil((cy + ey - oy) / resolution_m - 0.5), h - 1)
        if c_lo > c_hi or r_lo > r_hi:
            continue
        xs = ox + (np.arange(c_lo, c_hi + 1) + 0.5) * resolution_m - cx
        ys = oy + (np.arange(r_lo, r_hi + 1) + 0.5) * resolution_m - cy
        along = xs[None, :] * c + ys[:, None] * s
        across = -xs[None, :] * s + ys[:, None] * c
        # A nanometre of slack so that a centre exactly on an edge counts as inside.
        inside = (np.abs(along) <= 0.5 * length + 1e-9) & (np.abs(across) <= 0.5 * width + 1e-9)
        mask[r_lo : r_hi + 1, c_lo : c_hi + 1] |= inside
    return mask


def _distance_to_lethal(lethal: np.ndarray, resolution_m: float) -> np.ndarray:
    """Distance m from each cell centre to the nearest lethal cell centre, float32 ``[H, W]``."""
    free = (~lethal).astype(np.uint8)
    # cv2 treats the image border as infinitely far; pad with a lethal ring so that driving
    # off the map is as forbidden as driving into a wall.
    padded = cv2.copyMakeBorder(free, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return (dist[1:-1, 1:-1] * np.float32(resolution_m)).astype(np.float32)


def build_static_costmap(
    rects: np.ndarray,
    kinds: np.ndarray,
    *,
    origin_xy: tuple[float, float],
    size_m: tuple[float, float],
    resolution_m: float = 0.25,
    config: CostmapConfig | None = None,
) -> Costmap:
    """The static layer of a scene: classes, lethal mask, distance transform, inflation.

    Build it once per layout and add predictions per decision with
    :meth:`Costmap.with_predictions`.

    Args:
        rects: ``[M, 5]`` layout rectangles (cx m, cy m, yaw rad, length m, width m).
        kinds: ``[M]`` int :class:`LayoutKind` of each rectangle.
        origin_xy: ``(x, y)`` m of the map corner with the smallest coordinates.
        size_m: ``(extent along x, extent along y)`` m.
        resolution_m: cell edge in m.
        config: weights; defaults to ``CostmapConfig()``.
    """
    config = config or CostmapConfig()
    origin = (float(origin_xy[0]), float(origin_xy[1]))
    shape = _grid_shape(size_m, resolution_m)
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    kinds = np.asarray(kinds).reshape(-1)
    if kinds.shape[0] != rects.shape[0]:
        raise ValueError(f"{rects.shape[0]} rectangles but {kinds.shape[0]} kinds")

    classes = np.full(shape, CellClass.OUTSIDE, dtype=np.uint8)
    for kind, cell_class in _PAINT_ORDER:
        selected = rects[kinds == kind]
        if len(selected):
            classes[rasterize_rectangles(selected, origin, shape, resolution_m)] = cell_class

    lethal = classes != CellClass.ROAD
    if not config.sidewalk_lethal:
        lethal &= classes != CellClass.SIDEWALK
    distance = _distance_to_lethal(lethal, resolution_m)

    static_cost = np.zeros(shape, dtype=np.float32)
    if config.inflation_radius_m > 0.0 and config.inflation_cost > 0.0:
        ramp = np.clip(1.0 - distance / np.float32(config.inflation_radius_m), 0.0, 1.0)
        static_cost += np.float32(config.inflation_cost) * ramp
    if not config.sidewalk_lethal:
        static_cost[classes == CellClass.SIDEWALK] += np.float32(config.sidewalk_cost)
    static_cost[lethal] = np.float32(config.lethal_cost)

    for array in (classes, lethal, distance, static_cost):
        array.setflags(write=False)
    return Costmap(
        origin_xy=origin,
        resolution_m=float(resolution_m),
        classes=classes,
        lethal=lethal,
        distance_m=distance,
        static_cost=static_cost,
        cost=static_cost,
        config=config,
        static_key=next(_static_keys),
    )


def build_costmap(
    rects: np.ndarray,
    kinds: np.ndarray,
    exo_paths: np.ndarray | None,
    *,
    origin_xy: tuple[float, float],
    size_m: tuple[float, float],
    resolution_m: float = 0.25,
    config: CostmapConfig | None = None,
) -> Costmap:
    """Static layer plus predicted exo paths ``[N, T, 2]`` m in one call (see the two parts)."""
    static = build_static_costmap(
        rects, kinds, origin_xy=origin_xy, size_m=size_m, resolution_m=resolution_m, config=config
    )
    return static.with_predictions(exo_paths)


# cv2 drawing takes integer pixel coordinates; 4 fractional bits give 1/16-cell precision.
_SHIFT = 4
_SCALE = 1 << _SHIFT


@dataclass(frozen=True)
class _Strokes:
    """The cv2 strokes of predicted paths: fixed-point pixels (``_SHIFT`` fractional bits).

    Attributes:
        points: ``int32 [N, T, 2]`` (column, row) with the cell centre at an integer.
        finite: ``bool [N, T]``, the predicted point exists.
        weights: ``[T]`` cost of each time index.
        thickness: line thickness, cells; radius: disc radius, fixed-point cells.
    """

    points: np.ndarray
    finite: np.ndarray
    weights: np.ndarray
    thickness: int
    radius: int


def _strokes(
    paths: np.ndarray,
    shape: tuple[int, int],
    origin_xy: tuple[float, float],
    resolution_m: float,
    config: CostmapConfig,
) -> _Strokes:
    paths = paths.reshape(-1, paths.shape[-2], 2)
    t_count = paths.shape[1]
    weights = config.prediction_cost * config.prediction_decay ** np.arange(t_count)
    # Pixel coordinates with the cell centre at an integer (cv2's convention).
    px = ((paths[..., 0] - origin_xy[0]) / resolution_m - 0.5) * _SCALE
    py = ((paths[..., 1] - origin_xy[1]) / resolution_m - 0.5) * _SCALE
    finite = np.isfinite(px) & np.isfinite(py)
    # Keep far-off points from overflowing cv2's int32 coordinates.
    limit = float(4 * max(shape) * _SCALE)
    pts = np.stack([np.clip(px, -limit, limit), np.clip(py, -limit, limit)], axis=-1)
    pts = np.where(finite[..., None], pts, 0.0).astype(np.int32)
    thickness = max(round(2.0 * config.prediction_radius_m / resolution_m), 1)
    radius = round(config.prediction_radius_m / resolution_m * _SCALE)
    return _Strokes(pts, finite, weights, thickness, radius)


def _draw_agent(layer: np.ndarray, strokes: _Strokes, n: int, min_cost: float) -> None:
    """Draw agent ``n``'s predicted path into the zeroed ``layer``.

    Latest first, so that earlier (dearer) time steps overwrite later ones where the thick
    strokes overlap: the per-agent max of a cost that decays along time. The segment
    t -> t+1 carries the cheaper cost of t+1 and the disc at point t the cost of t, so the
    cell under predicted point t holds exactly cost_t.
    """
    pts, finite, weights = strokes.points, strokes.finite, strokes.weights
    t_count = pts.shape[1]
    for t in range(t_count - 1, -1, -1):
        if not finite[n, t] or weights[t] < min_cost:
            continue
        p = (int(pts[n, t, 0]), int(pts[n, t, 1]))
        nxt = t + 1
        if nxt < t_count and finite[n, nxt] and weights[nxt] >= min_cost:
            q = (int(pts[n, nxt, 0]), int(pts[n, nxt, 1]))
            cv2.line(layer, p, q, float(weights[nxt]), strokes.thickness, cv2.LINE_8, _SHIFT)
        cv2.circle(layer, p, strokes.radius, float(weights[t]), -1, cv2.LINE_8, _SHIFT)


def _draw_predictions(
    paths: np.ndarray,
    shape: tuple[int, int],
    origin_xy: tuple[float, float],
    resolution_m: float,
    config: CostmapConfig,
) -> np.ndarray:
    """Predicted-path cost ``float32 [H, W]``: max over agents of the time-decayed cost."""
    strokes = _strokes(paths, shape, origin_xy, resolution_m, config)
    total = np.zeros(shape, dtype=np.float32)
    layer = np.zeros(shape, dtype=np.float32)
    for n in range(strokes.points.shape[0]):
        if not strokes.finite[n].any():
            continue
        layer.fill(0.0)
        _draw_agent(layer, strokes, n, config.prediction_min_cost)
        np.maximum(total, layer, out=total)
    return total


Box = tuple[slice, slice]
_SCRATCH = threading.local()


def _scratch_layer(shape: tuple[int, int]) -> np.ndarray:
    """A zeroed ``float32 [H, W]`` layer of this thread, to be left zeroed after use."""
    pool = getattr(_SCRATCH, "pool", None)
    if pool is None:
        pool = _SCRATCH.pool = {}
    if shape not in pool:
        pool[shape] = np.zeros(shape, dtype=np.float32)
    return pool[shape]


def _draw_predictions_boxed(
    paths: np.ndarray,
    shape: tuple[int, int],
    origin_xy: tuple[float, float],
    resolution_m: float,
    config: CostmapConfig,
) -> tuple[np.ndarray, Box] | None:
    """:func:`_draw_predictions` on the box of cells it can touch: ``(cost [box], box)``.

    The whole map's cost is the returned one inside ``box`` and 0 outside (None: 0
    everywhere). The map is 50,000 cells and the strokes cover a few hundred, so the
    reference spent its time zeroing and comparing whole maps. The same cv2 calls draw
    into a kept full-size layer (so the pixels are the reference's), and only each agent's
    box, its points plus a margin wider than any stroke, is read and zeroed again. Every
    stroke is convex and contains its points, so a stroke that left the box would cross
    the box's border; when that border is not clear the reference runs instead.
    """
    strokes = _strokes(paths, shape, origin_xy, resolution_m, config)
    h, w = shape
    margin = strokes.thickness + strokes.radius // _SCALE + 2
    layer = _scratch_layer(shape)
    drawn: list[tuple[Box, np.ndarray]] = []
    min_cost = config.prediction_min_cost
    for n in range(strokes.points.shape[0]):
        used = strokes.finite[n] & (strokes.weights >= min_cost)
        if not used.any():
            continue
        cols = strokes.points[n, used, 0] >> _SHIFT  # floor to the pixel
        rows = strokes.points[n, used, 1] >> _SHIFT
        r0, r1 = max(int(rows.min()) - margin, 0), min(int(rows.max()) + margin + 1, h)
        c0, c1 = max(int(cols.min()) - margin, 0), min(int(cols.max()) + margin + 1, w)
        if r0 >= r1 or c0 >= c1:
            continue  # off the map: nothing of it reaches a cell
        box = (slice(r0, r1), slice(c0, c1))
        _draw_agent(layer, strokes, n, min_cost)
        border_clear = (
            (r0 == 0 or not layer[r0, c0:c1].any())
            and (r1 == h or not layer[r1 - 1, c0:c1].any())
            and (c0 == 0 or not layer[r0:r1, c0].any())
            and (c1 == w or not layer[r0:r1, c1 - 1].any())
        )
        if not border_clear:
            layer.fill(0.0)
            return _draw_predictions(paths, shape, origin_xy, resolution_m, config), (
                slice(0, h), slice(0, w),
            )  # fmt: skip
        drawn.append((box, layer[box].copy()))
        layer[box] = 0.0
    if not drawn:
        return None
    r0 = min(b[0].start for b, _ in drawn)
    r1 = max(b[0].stop for b, _ in drawn)
    c0 = min(b[1].start for b, _ in drawn)
    c1 = max(b[1].stop for b, _ in drawn)
    total = np.zeros((r1 - r0, c1 - c0), dtype=np.float32)
    for (rows_, cols_), values in drawn:
        part = total[rows_.start - r0 : rows_.stop - r0, cols_.start - c0 : cols_.stop - c0]
        np.maximum(part, values, out=part)
    return total, (slice(r0, r1), slice(c0, c1))
