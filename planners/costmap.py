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
from dataclasses import dataclass, field, replace
from enum import IntEnum

import cv2
import numpy as np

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
        """Cost ``float32 [...]`` of the cell under each point ``[..., 2]`` (off map: lethal)."""
        row, col, inside = self.world_to_cell(points)
        return np.where(inside, self.cost[row, col], np.float32(self.config.lethal_cost))

    def class_at(self, points: np.ndarray) -> np.ndarray:
        """:class:`CellClass` ``uint8 [...]`` of the cell under each point ``[..., 2]``."""
        row, col, inside = self.world_to_cell(points)
        return np.where(inside, self.classes[row, col], np.uint8(CellClass.OUTSIDE))

    def is_lethal_at(self, points: np.ndarray) -> np.ndarray:
        """Whether each point ``[..., 2]`` lies in a lethal cell or off the map."""
        row, col, inside = self.world_to_cell(points)
        return ~inside | self.lethal[row, col]

    def distance_at(self, points: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of ``distance_m`` at points ``[..., 2]``; 0 off the map."""
        p = np.asarray(points, dtype=np.float64)
        h, w = self.shape
        # Continuous cell coordinates with cell centres at integers.
        u = (p[..., 0] - self.origin_xy[0]) / self.resolution_m - 0.5
        v = (p[..., 1] - self.origin_xy[1]) / self.resolution_m - 0.5
        inside = (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
        u = np.clip(u, 0.0, w - 1.0)
        v = np.clip(v, 0.0, h - 1.0)
        c0 = np.minimum(np.floor(u).astype(np.intp), max(w - 2, 0))
        r0 = np.minimum(np.floor(v).astype(np.intp), max(h - 2, 0))
        c1 = np.minimum(c0 + 1, w - 1)
        r1 = np.minimum(r0 + 1, h - 1)
        fu = u - c0
        fv = v - r0
        d = self.distance_m
        top = d[r0, c0] * (1.0 - fu) + d[r0, c1] * fu
        bottom = d[r1, c0] * (1.0 - fu) + d[r1, c1] * fu
        return np.where(inside, top * (1.0 - fv) + bottom * fv, 0.0)

    def clearance_at(self, points: np.ndarray) -> np.ndarray:
        """Approximate distance m ``[...]`` from points ``[..., 2]`` to the nearest lethal *area*.

        ``distance_m`` is measured between cell centres; the lethal cell's own area starts
        half a cell earlier, hence the shift. Negative inside lethal cells and off the map.
        """
        d = self.distance_at(points) - 0.5 * self.resolution_m
        _, _, inside = self.world_to_cell(points)
        return np.where(inside, d, -self.resolution_m)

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
        dynamic = _draw_predictions(
            exo_paths,
            self.shape,
            self.origin_xy,
            self.resolution_m,
            self.config,
        )
        cost = np.minimum(self.static_cost + dynamic, np.float32(self.config.lethal_cost))
        cost.setflags(write=False)
        return replace(self, cost=cost)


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


def _draw_predictions(
    paths: np.ndarray,
    shape: tuple[int, int],
    origin_xy: tuple[float, float],
    resolution_m: float,
    config: CostmapConfig,
) -> np.ndarray:
    """Predicted-path cost ``float32 [H, W]``: max over agents of the time-decayed cost."""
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

    total = np.zeros(shape, dtype=np.float32)
    layer = np.zeros(shape, dtype=np.float32)
    for n in range(paths.shape[0]):
        if not finite[n].any():
            continue
        layer.fill(0.0)
        # Latest first, so that earlier (dearer) time steps overwrite later ones where the
        # thick strokes overlap: the per-agent max of a cost that decays along time. The
        # segment t -> t+1 carries the cheaper cost of t+1 and the disc at point t the cost
        # of t, so the cell under predicted point t holds exactly cost_t.
        for t in range(t_count - 1, -1, -1):
            if not finite[n, t] or weights[t] < config.prediction_min_cost:
                continue
            p = (int(pts[n, t, 0]), int(pts[n, t, 1]))
            nxt = t + 1
            if nxt < t_count and finite[n, nxt] and weights[nxt] >= config.prediction_min_cost:
                q = (int(pts[n, nxt, 0]), int(pts[n, nxt, 1]))
                cv2.line(layer, p, q, float(weights[nxt]), thickness, cv2.LINE_8, _SHIFT)
            cv2.circle(layer, p, radius, float(weights[t]), -1, cv2.LINE_8, _SHIFT)
        np.maximum(total, layer, out=total)
    return total
