"""The CARLA-CTS2 scenario families as data, and the deterministic scene generator.

REFERENCE.md section 1 gives the nine families S1-S9 (route, pedestrian start, crossing
direction, parked cars, the S9 intersection). Positions are given in the ego's route frame:
``along`` from the start of the route, ``lateral`` from the ego lane centre with negative
values to the LEFT of the ego (the reference's convention). The world frame has x along the
first road and y to the left, so on a straight road ``y = -lateral``.

Scenes: each family is crossed with a grid of pedestrian speed x crossing distance per split.
The reference grids (train 0.6-2.0 m/s x 0-40 m, calibration 0.2-0.5 and 2.1-2.8 m/s x
4.25-49.25 m, test 0.25-2.85 m/s x 4.75-49.75 m) are extended a little so that the whole
benchmark has 9 x 2572 = 23,148 scenes split 640 : 644 : 1288 per family (24.9 : 25.0 :
50.1 %). The splits never share a (speed, distance) pair: train distances are whole metres,
calibration ones end in .25 and test ones in .75. A scene is addressed as ``S3/test/0412``.
"""

from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cache

import numpy as np

from envs.state import Box

SPLITS: tuple[str, ...] = ("train", "calibration", "test")
FAR_SIDEWALK_LATERAL_M = 6.5  # a crossing pedestrian stops this far from the lane centre
LANE_WIDTH_M = 3.5
SIDEWALK_WIDTH_M = 3.0
PEDESTRIAN_SIZE_M = 0.6
CAR_LENGTH_M = 4.5
CAR_WIDTH_M = 1.8
ROUTE_SPACING_M = 0.5


class SurfaceKind(IntEnum):
    """Kinds of the static layout's rectangles (also the renderer's colour classes)."""

    ROAD = 0
    SIDEWALK = 1
    OBSTACLE = 2  # parked car or building: solid, occludes, a crash if touched


@dataclass(frozen=True)
class SplitGrid:
    """Pedestrian speeds x crossing distances of one split (the product is the scene list)."""

    speeds_mps: tuple[float, ...]
    distances_m: tuple[float, ...]

    @property
    def size(self) -> int:
        return len(self.speeds_mps) * len(self.distances_m)


def _arange(start: float, stop: float, step: float) -> tuple[float, ...]:
    n = round((stop - start) / step) + 1
    return tuple(round(start + i * step, 4) for i in range(n))


GRIDS: dict[str, SplitGrid] = {
    "train": SplitGrid(_arange(0.6, 2.1, 0.1), _arange(0.0, 39.0, 1.0)),
    "calibration": SplitGrid(
        _arange(0.2, 0.5, 0.1) + _arange(2.1, 3.0, 0.1), _arange(4.25, 49.25, 1.0)
    ),
    "test": SplitGrid(_arange(0.25, 2.95, 0.1), _arange(4.75, 49.75, 1.0)),
}


@dataclass(frozen=True)
class ScenarioFamily:
    """One scenario family: static layout, ego route and the pedestrian's script.

    Attributes:
        name: ``S1`` ... ``S9`` or a variant name.
        straight_m: length of the first straight of the route.
        turn_radius_m: radius of a right-angle right turn after the first straight, or None.
        after_turn_m: length of the straight after the turn.
        road_left_m / road_right_m: carriageway edges, lateral offsets from the ego lane
            centre (left positive here, as in the world frame; both as distances >= 0).
        ped_along_m, ped_lateral_m: pedestrian start in the route frame (lateral < 0: left).
        ped_walks_towards_ego: S6: walk towards the ego along the sidewalk until triggered.
        parked: parked cars as (along, lateral) route-frame centres, aligned with the route.
        building_at_corner: S9: a building on the inside of the corner that hides the new road.
        oncoming_speed_mps: speed of an incoming car in the opposite lane, or None.
        in_benchmark: whether the family is one of the nine benchmark families.
    """

    name: str
    description: str
    straight_m: float
    ped_along_m: float
    ped_lateral_m: float
    turn_radius_m: float | None = None
    after_turn_m: float = 0.0
    road_left_m: float = 5.25
    road_right_m: float = 5.25
    ped_walks_towards_ego: bool = False
    parked: tuple[tuple[float, float], ...] = ()
    building_at_corner: bool = False
    oncoming_speed_mps: float | None = None
    in_benchmark: bool = True
    grids: dict[str, SplitGrid] = field(default_factory=lambda: GRIDS)

    @property
    def route_length_m(self) -> float:
        if self.turn_radius_m is None:
            return self.straight_m
        return self.straight_m + 0.5 * math.pi * self.turn_radius_m + self.after_turn_m

    def split_size(self, split: str) -> int:
        return self.grids[_check_split(split)].size


FAMILIES: dict[str, ScenarioFamily] = {
    f.name: f
    for f in (
        ScenarioFamily("S1", "pedestrian crosses the ego lane from the left", 120.0, 70.0, -6.0),
        ScenarioFamily(
            "S2",
            "as S1 on a longer, narrower street",
            158.0,
            70.0,
            -5.5,
            road_left_m=5.0,
            road_right_m=5.0,
        ),
        ScenarioFamily(
            "S3",
            "as S1, hidden by a parked car on the left until the line of sight clears",
            120.0,
            67.0,
            -6.0,
            parked=((64.0, -4.0),),
        ),
        ScenarioFamily("S4", "pedestrian crosses from the right", 120.0, 70.0, 6.0),
        ScenarioFamily(
            "S5",
            "as S4 on another, narrower street",
            120.0,
            70.0,
            6.0,
            road_left_m=4.75,
            road_right_m=4.75,
        ),
        ScenarioFamily(
            "S6",
            "pedestrian walks towards the ego on the sidewalk, then crosses from the right",
            118.0,
            70.0,
            4.0,
            road_right_m=3.5,
            ped_walks_towards_ego=True,
        ),
        ScenarioFamily(
            "S7",
            "as S4, hidden by a parked car on the right",
            120.0,
            70.0,
            6.0,
            parked=((64.0, 4.0),),
        ),
        ScenarioFamily(
            "S8",
            "as S4 from the curb, behind a car parked on the curb",
            120.0,
            70.0,
            7.2,
            parked=((64.0, 6.8),),
        ),
        ScenarioFamily(
            "S9",
            "right turn at an intersection; the pedestrian crosses the new road",
            12.0,
            12.0 + 0.5 * math.pi * 6.0 + 17.0,
            4.25,
            turn_radius_m=6.0,
            after_turn_m=30.0,
            road_right_m=3.5,
            building_at_corner=True,
        ),
        ScenarioFamily(
            "S1C",
            "S1 with an incoming car at 9 m/s in the opposite lane",
            120.0,
            70.0,
            -6.0,
            oncoming_speed_mps=9.0,
            in_benchmark=False,
        ),
    )
}
BENCHMARK_FAMILIES: tuple[str, ...] = tuple(n for n, f in FAMILIES.items() if f.in_benchmark)
LAYOUT_IDS: dict[str, int] = {name: i for i, name in enumerate(FAMILIES)}


class UnknownSceneError(ValueError):
    """An unknown scenario family, split or scene index."""


def _check_split(split: str) -> str:
    if split not in SPLITS:
        raise UnknownSceneError(f"unknown split {split!r}; allowed: {', '.join(SPLITS)}")
    return split


def get_family(name: str) -> ScenarioFamily:
    try:
        return FAMILIES[name]
    except KeyError:
        raise UnknownSceneError(
            f"unknown scenario {name!r}; allowed: {', '.join(FAMILIES)}"
        ) from None


MAX_PED_SPEED_MPS = 10.0
"""Upper bound of a scene's pedestrian speed [m/s]: a sprint; the grids use 0.2-2.9 m/s."""


@dataclass(frozen=True)
class Scene:
    """One benchmark scene: a family plus the pedestrian's speed and crossing distance.

    Validated on construction (a custom scene included): a known family and split, an
    index >= 0, a finite speed in (0, ``MAX_PED_SPEED_MPS``] m/s and a finite crossing
    distance >= 0 m (the train grid starts at 0 m: the pedestrian starts crossing when the
    ego reaches its position along the route). Raises ``ValueError`` naming the field.
    """

    family: str
    split: str
    index: int
    ped_speed_mps: float
    crossing_distance_m: float

    def __post_init__(self) -> None:
        get_family(self.family)  # UnknownSceneError (a ValueError) names the allowed ones
        _check_split(self.split)
        if isinstance(self.index, bool) or not isinstance(self.index, int | np.integer) \
                or self.index < 0:
            raise ValueError(f"Scene index={self.index!r}: must be an integer >= 0")
        speed = _as_float("ped_speed_mps", self.ped_speed_mps)
        if not 0.0 < speed <= MAX_PED_SPEED_MPS:
            raise ValueError(f"Scene ped_speed_mps={self.ped_speed_mps!r}: must be finite and "
                             f"in (0, {MAX_PED_SPEED_MPS:g}] m/s")
        dist = _as_float("crossing_distance_m", self.crossing_distance_m)
        if dist < 0.0:
            raise ValueError(f"Scene crossing_distance_m={self.crossing_distance_m!r}: must be "
                             "finite and >= 0 m")

    @property
    def scene_id(self) -> str:
        return f"{self.family}/{self.split}/{self.index:04d}"


def _as_float(name: str, value: object) -> float:
    """``value`` as a finite float, or a ValueError that names the field."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"Scene {name}={value!r}: must be a number") from None
    if not math.isfinite(v):
        raise ValueError(f"Scene {name}={value!r}: must be finite")
    return v


_SCENE_ID = re.compile(r"^(?P<family>[A-Za-z0-9]+)/(?P<split>[a-z]+)/(?P<index>\d+)$")


def scene(family: str, split: str, index: int) -> Scene:
    """The scene ``index`` of ``family``'s ``split`` (speed-major order over the grid)."""
    fam = get_family(family)
    grid = fam.grids[_check_split(split)]
    if not 0 <= index < grid.size:
        raise UnknownSceneError(
            f"scene index {index} out of range for {family}/{split}: allowed 0..{grid.size - 1}"
        )
    si, di = divmod(index, len(grid.distances_m))
    return Scene(family, split, index, grid.speeds_mps[si], grid.distances_m[di])


def parse_scene_id(scene_id: str) -> Scene:
    """``"S3/test/0412"`` -> the :class:`Scene`; raises :class:`UnknownSceneError`."""
    m = _SCENE_ID.match(scene_id.strip())
    if m is None:
        raise UnknownSceneError(
            f"malformed scene id {scene_id!r}; expected FAMILY/SPLIT/INDEX such as 'S3/test/0412'"
        )
    return scene(m["family"], m["split"], int(m["index"]))


SCENE_SAMPLE_SEED = 0
"""Default seed of :func:`scenes`'s ``limit`` sample: every method gets the same scenes."""


def scenes(
    families: str | list[str] | None = None,
    split: str = "test",
    limit: int | None = None,
    seed: int = SCENE_SAMPLE_SEED,
) -> list[Scene]:
    """All scenes of ``split`` for ``families`` (default: the nine benchmark families).

    With ``limit``, at most ``limit`` scenes per family: a seeded, stratified sample of the
    family's speed x distance grid (:func:`sample_grid_cells`, Latin-hypercube-like: both
    axes are split into ``limit`` strata and every speed stratum and every distance stratum
    gets exactly one scene), listed in index order. The same ``seed`` gives the same scenes;
    ``limit`` >= the split's size gives the whole split.
    """
    if families is None:
        names = list(BENCHMARK_FAMILIES)
    elif isinstance(families, str):
        names = [families]
    else:
        names = list(families)
    out: list[Scene] = []
    for name in names:
        grid = get_family(name).grids[_check_split(split)]
        if limit is None or limit >= grid.size:
            idx = list(range(grid.size))
        else:
            rng = np.random.default_rng([seed, zlib.crc32(f"{name}/{split}".encode())])
            idx = sample_grid_cells(len(grid.speeds_mps), len(grid.distances_m), limit, rng)
        out.extend(scene(name, split, i) for i in idx)
    return out


def sample_grid_cells(
    n_speeds: int, n_dists: int, n: int, rng: np.random.Generator
) -> list[int]:
    """``n`` distinct speed-major cell indices of an ``n_speeds x n_dists`` grid, sorted.

    Latin-hypercube-like: stratum ``k`` of each axis covers the index range
    ``[k * size / n, (k + 1) * size / n)``; speed stratum ``k`` is paired with distance
    stratum ``perm[k]`` (a seeded permutation) and a uniformly drawn index within each
    stratum. So the lowest and highest strata of both axes are always sampled (never only
    the corners: the pairing is random). Where ``n`` exceeds an axis's size, strata share
    indices; a cell drawn twice moves to the nearest free cell (the extreme strata are
    placed first, so they never move).
    """
    size = n_speeds * n_dists
    if n >= size:
        return list(range(size))
    perm = rng.permutation(n)
    u_s, u_d = rng.random(n), rng.random(n)
    order = [0, n - 1, int(np.argmin(perm)), int(np.argmax(perm))]
    order = list(dict.fromkeys([*order, *range(n)]))
    taken: set[int] = set()
    for k in order:
        si = min(int((k + u_s[k]) * n_speeds / n), n_speeds - 1)
        di = min(int((perm[k] + u_d[k]) * n_dists / n), n_dists - 1)
        cell = si * n_dists + di
        if cell in taken:  # nearest free cell in normalised (speed, distance) index space
            free = np.setdiff1d(np.arange(size), np.fromiter(taken, int))
            fs, fd = np.divmod(free, n_dists)
            d2 = ((fs - si) / n_speeds) ** 2 + ((fd - di) / n_dists) ** 2
            cell = int(free[np.argmin(d2)])
        taken.add(cell)
    return sorted(taken)


# ---------------------------------------------------------------------------------------
# Static layout: roads, sidewalks, obstacles and the route, built once per family.


@dataclass(frozen=True)
class Layout:
    """Static geometry of a family, in the world frame.

    Attributes:
        rects: ``[K, len(Box)]`` rectangles; ``kinds [K]`` their :class:`SurfaceKind`.
        route: ``[P, 2]`` ego centre line sampled every 0.5 m; ``route_yaw [P]``.
        goal: ``[2]`` end of the route.
        occluder_planes: ``[Z, 3]`` ``(n_x, n_y, c)``, one row per parked car on the
            pedestrian's side of the road: the benchmark's visibility rule ("cts2",
            REFERENCE.md 1) hides a pedestrian at ``p`` while ``n . p >= c``, i.e. while it
            is laterally beyond the car's centre (``n`` points away from the lane centre
            towards the pedestrian's side); no rows where nothing is occluded.
        occluder_lateral_m: ``[Z]`` the same threshold in the route frame: the car's
            lateral position (negative = left); a pedestrian is hidden while
            ``side * lateral >= side * threshold``, ``side`` the sign of the threshold.
        occluder_along_m: ``[Z]`` the car's position along the route.
    """

    family: str
    rects: np.ndarray
    kinds: np.ndarray
    route: np.ndarray
    route_yaw: np.ndarray
    goal: np.ndarray
    names: tuple[str, ...] = ()  # what each rect is: road, sidewalk, parked_car, building
    occluder_planes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    occluder_lateral_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    occluder_along_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def roads(self) -> np.ndarray:
        return self.rects[self.kinds == SurfaceKind.ROAD]

    @property
    def obstacles(self) -> np.ndarray:
        return self.rects[self.kinds == SurfaceKind.OBSTACLE]

    def frame(self, along_m: float) -> tuple[np.ndarray, float]:
        """Route point and heading at ``along_m`` (clamped to the route)."""
        i = int(np.clip(round(along_m / ROUTE_SPACING_M), 0, len(self.route) - 1))
        return self.route[i], float(self.route_yaw[i])

    def to_world(self, along_m: float, lateral_m: float) -> tuple[np.ndarray, float]:
        """Route-frame (along, lateral; lateral < 0 is left) to a world point and heading."""
        p, yaw = self.frame(along_m)
        left = np.array([-math.sin(yaw), math.cos(yaw)])
        return p - lateral_m * left, yaw


def _rect(x0: float, x1: float, y0: float, y1: float) -> list[float]:
    """Axis-aligned rectangle from its x and y extents."""
    return [0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0, abs(x1 - x0), abs(y1 - y0)]


def _route(fam: ScenarioFamily) -> tuple[np.ndarray, np.ndarray]:
    n = round(fam.route_length_m / ROUTE_SPACING_M) + 1
    s = np.linspace(0.0, fam.route_length_m, n)
    if fam.turn_radius_m is None:
        return np.stack([s, np.zeros_like(s)], axis=1), np.zeros_like(s)
    r = fam.turn_radius_m
    arc = 0.5 * math.pi * r
    xy = np.empty((n, 2))
    yaw = np.empty(n)
    first = s <= fam.straight_m
    turn = (s > fam.straight_m) & (s <= fam.straight_m + arc)
    last = s > fam.straight_m + arc
    xy[first] = np.stack([s[first], np.zeros(first.sum())], axis=1)
    yaw[first] = 0.0
    th = (s[turn] - fam.straight_m) / r  # right turn: the centre is at (straight, -r)
    xy[turn] = np.stack([fam.straight_m + r * np.sin(th), -r + r * np.cos(th)], axis=1)
    yaw[turn] = -th
    d = s[last] - fam.straight_m - arc
    xy[last] = np.stack([np.full(last.sum(), fam.straight_m + r), -r - d], axis=1)
    yaw[last] = -0.5 * math.pi
    return xy, yaw


@cache
def layout(name: str) -> Layout:
    """The static layout of family ``name`` (built once and cached)."""
    fam = get_family(name)
    route, route_yaw = _route(fam)
    rects: list[list[float]] = []
    kinds: list[int] = []
    left, right, sw = fam.road_left_m, fam.road_right_m, SIDEWALK_WIDTH_M
    margin = 15.0
    if fam.turn_radius_m is None:
        x0, x1 = -margin, fam.route_length_m + margin
        rects += [_rect(x0, x1, -right, left)]
        kinds += [SurfaceKind.ROAD]
        rects += [_rect(x0, x1, left, left + sw), _rect(x0, x1, -right - sw, -right)]
        kinds += [SurfaceKind.SIDEWALK] * 2
        names = ["road", "sidewalk", "sidewalk"]
    else:
        xc = fam.straight_m + fam.turn_radius_m  # centre line of the new road
        y_end = -fam.turn_radius_m - fam.after_turn_m - margin
        # First road (along +x) up to the far edge of the new road, and the new road
        # (along -y): their union holds the turn. The ego's right is -y on the first road
        # and -x on the new one, so the corner's inside is at (xc - right, -right).
        rects += [
            _rect(-margin, xc + left, -right, left),
            _rect(xc - right, xc + left, y_end, left),
        ]
        kinds += [SurfaceKind.ROAD] * 2
        rects += [
            _rect(-margin, xc + left + sw, left, left + sw),  # far side of the first road
            _rect(xc + left, xc + left + sw, y_end, left),  # left side of the new road
            _rect(-margin, xc - right, -right - sw, -right),  # inside corner, first road
            _rect(xc - right - sw, xc - right, y_end, -right),  # inside corner, new road
        ]
        kinds += [SurfaceKind.SIDEWALK] * 4
        names = ["road", "road"] + ["sidewalk"] * 4
        if fam.building_at_corner:
            rects.append(_rect(-margin, xc - right - sw, y_end, -right - sw))
            kinds.append(SurfaceKind.OBSTACLE)
            names.append("building")
    lay = Layout(name, np.zeros((0, 5)), np.zeros(0, int), route, route_yaw, route[-1].copy())
    planes: list[list[float]] = []
    occ_lat: list[float] = []
    occ_along: list[float] = []
    for along, lateral in fam.parked:
        p, yaw = lay.to_world(along, lateral)
        rects.append([p[0], p[1], yaw, CAR_LENGTH_M, CAR_WIDTH_M])
        kinds.append(SurfaceKind.OBSTACLE)
        names.append("parked_car")
        if lateral * fam.ped_lateral_m > 0.0:  # on the pedestrian's side: it occludes
            # Unit vector from the lane centre towards the car's side (lateral > 0: right).
            side = math.copysign(1.0, lateral)
            n = side * np.array([math.sin(yaw), -math.cos(yaw)])
            planes.append([n[0], n[1], float(n @ p)])
            occ_lat.append(lateral)
            occ_along.append(along)
    arr = np.asarray(rects, dtype=np.float64).reshape(-1, len(Box))
    arr.setflags(write=False)
    k = np.asarray(kinds, dtype=np.int64)
    k.setflags(write=False)
    route.setflags(write=False)
    occ = (
        np.asarray(planes, dtype=np.float64).reshape(-1, 3),
        np.asarray(occ_lat, dtype=np.float64),
        np.asarray(occ_along, dtype=np.float64),
    )
    for a in occ:
        a.setflags(write=False)
    return Layout(name, arr, k, route, route_yaw, route[-1].copy(), tuple(names), *occ)
