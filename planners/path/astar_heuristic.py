"""The "holonomic with obstacles" heuristic of hybrid A* (paper Alg. 1, ``HybridAstar``).

Dolgov et al. (IJRR 2010) take the larger of the Euclidean distance and the shortest
obstacle-avoiding path of a point that ignores the car's kinematics. Here that path is an
8-connected Dijkstra from the goal on a coarse grid of the cells the rear axle can occupy,
scaled so that it never exceeds the Euclidean length of a path in open space (see
:func:`build_heuristic`). :class:`planners.path.hybrid_astar.HybridAStarPlanner` caches one grid
per (static costmap layer, goal cell) in a cache that all its instances share.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from envs.backend import get_backend
from planners.path.costmap import Costmap

__all__ = ["Heuristic", "build_heuristic", "heuristic_goal_cell"]

# Worst ratio of the 8-connected grid (octile) distance to the Euclidean one, reached at
# 22.5 degrees: (sqrt(2) - 1) * sin(22.5 deg) + cos(22.5 deg). Dividing by it keeps the
# grid heuristic below the straight-line length in open space.
OCTILE_RATIO = (math.sqrt(2.0) - 1.0) * math.sin(math.pi / 8) + math.cos(math.pi / 8)


def _holonomic_distance(free: np.ndarray, goal_rc: tuple[int, int], cell_m: float) -> np.ndarray:
    """8-connected Dijkstra distance m from the goal cell over ``free`` cells (inf elsewhere).

    Runs the compiled :func:`_dijkstra_kernel` on flat indices of a grid padded with a
    blocked ring, so no bounds checks are needed. Its result equals the pure-Python
    :func:`_holonomic_distance_reference` bit for bit: with positive steps a node's final
    distance is the minimum over its neighbours of their final distance plus the step, a
    fixed point that the order of equal-distance pops cannot change (the tests hold the two
    equal on the layouts' grids). Under ``envs.use_backend("numpy")`` the reference runs.
    """
    if get_backend() == "numpy":
        return _holonomic_distance_reference(free, goal_rc, cell_m)
    h, w = free.shape
    wp = w + 2
    padded = np.zeros((h + 2, wp), dtype=np.bool_)
    padded[1:-1, 1:-1] = free
    start = (goal_rc[0] + 1) * wp + goal_rc[1] + 1
    dist = _dijkstra_kernel(padded.ravel(), start, wp, cell_m, cell_m * math.sqrt(2.0))
    return np.ascontiguousarray(dist.reshape(h + 2, wp)[1:-1, 1:-1])


@njit(cache=True, error_model="numpy")
def _dijkstra_kernel(
    is_free: np.ndarray, start: int, wp: int, cell_m: float, diag_m: float
) -> np.ndarray:
    """Distances ``[n]`` m from ``start`` over the flat padded grid ``is_free [n]``.

    A binary heap of ``(distance, index)`` entries ordered as Python tuples (distance,
    then index), with lazy deletion of stale entries, as :func:`heapq` in the reference.
    """
    n = is_free.size
    dist = np.full(n, np.inf)
    if not is_free[start]:
        return dist
    offsets = np.array([1, -1, wp, -wp, wp + 1, wp - 1, -wp + 1, -wp - 1])
    costs = np.array([cell_m, cell_m, cell_m, cell_m, diag_m, diag_m, diag_m, diag_m])
    cap = 8 * n + 1  # every push lowers one cell's distance via one of its 8 neighbours
    heap_d = np.empty(cap)
    heap_i = np.empty(cap, np.int64)
    size = 1
    heap_d[0] = 0.0
    heap_i[0] = start
    dist[start] = 0.0
    while size > 0:
        d, i = heap_d[0], heap_i[0]
        size -= 1
        if size > 0:  # move the last entry to the root and sift it down
            ld, li = heap_d[size], heap_i[size]
            pos = 0
            while True:
                child = 2 * pos + 1
                if child >= size:
                    break
                right = child + 1
                if right < size and (
                    heap_d[right] < heap_d[child]
                    or (heap_d[right] == heap_d[child] and heap_i[right] < heap_i[child])
                ):
                    child = right
                if heap_d[child] < ld or (heap_d[child] == ld and heap_i[child] < li):
                    heap_d[pos], heap_i[pos] = heap_d[child], heap_i[child]
                    pos = child
                else:
                    break
            heap_d[pos], heap_i[pos] = ld, li
        if d > dist[i]:
            continue
        for k in range(8):
            j = i + offsets[k]
            nd = d + costs[k]
            if is_free[j] and nd < dist[j]:
                dist[j] = nd
                pos = size  # push: sift up
                size += 1
                while pos > 0:
                    parent = (pos - 1) // 2
                    if heap_d[parent] > nd or (heap_d[parent] == nd and heap_i[parent] > j):
                        heap_d[pos], heap_i[pos] = heap_d[parent], heap_i[parent]
                        pos = parent
                    else:
                        break
                heap_d[pos], heap_i[pos] = nd, j
    return dist


def _holonomic_distance_reference(
    free: np.ndarray, goal_rc: tuple[int, int], cell_m: float
) -> np.ndarray:
    """The readable definition of :func:`_holonomic_distance`: pure Python with :mod:`heapq`."""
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
class Heuristic:
    """Admissible-in-open-space lower bound of the path length to the goal, on a coarse grid."""

    origin_xy: tuple[float, float]
    cell_m: float
    distance_m: np.ndarray  # [Hh, Wh] m, inf where the goal cannot be reached
    slack_m: float

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Heuristic m ``[P]`` of rear-axle positions ``x, y`` ``[P]`` m."""
        h, w = self.distance_m.shape
        col = np.clip(((x - self.origin_xy[0]) / self.cell_m).astype(np.intp), 0, w - 1)
        row = np.clip(((y - self.origin_xy[1]) / self.cell_m).astype(np.intp), 0, h - 1)
        return self.distance_m[row, col] / OCTILE_RATIO - self.slack_m

    def at(self, x: float, y: float) -> float:
        """:meth:`__call__` of one point, the same operations on Python floats."""
        if not (math.isfinite(x) and math.isfinite(y)):
            return float(self(np.asarray([x]), np.asarray([y]))[0])
        h, w = self.distance_m.shape
        col = min(max(int((x - self.origin_xy[0]) / self.cell_m), 0), w - 1)
        row = min(max(int((y - self.origin_xy[1]) / self.cell_m), 0), h - 1)
        return float(self.distance_m[row, col]) / OCTILE_RATIO - self.slack_m


def build_heuristic(
    costmap: Costmap, goal_xy: tuple[float, float], resolution_m: float, vehicle_width_m: float
) -> Heuristic:
    """Holonomic-with-obstacles distance from the goal for the rear-axle point.

    A collision-free pose has its rear axle at least half the car width from every lethal
    cell (the disc of that radius around the rear axle lies inside the footprint). A coarse
    cell is free if any fine cell in it satisfies that with one fine cell of tolerance:
    a permissive free set, so "unreachable" here means unreachable for the car, and the
    grid distance between cell centres (divided by the octile ratio, minus one coarse cell
    diagonal: half a diagonal each for the start's and the goal's offset from their cell
    centres) stays below the length of any car path in open space. Around obstacles the
    same bound holds up to the grid's corner cutting, which the tests check empirically.

    Args:
        costmap: the map; only its lethal-cell distance transform is read.
        goal_xy: the goal's rear-axle position m.
        resolution_m: cell edge of the heuristic grid (rounded to a multiple of the
            costmap's cell).
        vehicle_width_m: the car's width.
    """
    factor = _coarse_factor(costmap, resolution_m)
    cell_m, goal_rc = heuristic_goal_cell(costmap, goal_xy, resolution_m)
    threshold = 0.5 * vehicle_width_m - costmap.resolution_m
    ok = costmap.distance_m >= threshold
    h, w = ok.shape
    hh, wh = -(-h // factor), -(-w // factor)
    padded = np.zeros((hh * factor, wh * factor), dtype=bool)
    padded[:h, :w] = ok
    coarse_free = padded.reshape(hh, factor, wh, factor).any(axis=(1, 3))
    coarse_free[goal_rc] = True
    distance = _holonomic_distance(coarse_free, goal_rc, cell_m)
    distance.setflags(write=False)
    return Heuristic(costmap.origin_xy, cell_m, distance, math.sqrt(2.0) * cell_m)


def _coarse_factor(costmap: Costmap, resolution_m: float) -> int:
    """Costmap cells per heuristic cell edge."""
    return max(round(resolution_m / costmap.resolution_m), 1)


def heuristic_goal_cell(
    costmap: Costmap, goal_xy: tuple[float, float], resolution_m: float
) -> tuple[float, tuple[int, int]]:
    """``(cell edge m, (row, col) of the goal)`` on the grid of :func:`build_heuristic`.

    With the costmap's static layer and the car width, these are all that the heuristic
    grid depends on, so they key its cache (:class:`planners.path.hybrid_astar.HybridAStarPlanner`).
    """
    factor = _coarse_factor(costmap, resolution_m)
    cell_m = factor * costmap.resolution_m
    h, w = costmap.distance_m.shape
    hh, wh = -(-h // factor), -(-w // factor)
    goal_rc = (
        min(max(int((goal_xy[1] - costmap.origin_xy[1]) / cell_m), 0), hh - 1),
        min(max(int((goal_xy[0] - costmap.origin_xy[0]) / cell_m), 0), wh - 1),
    )
    return cell_m, goal_rc
