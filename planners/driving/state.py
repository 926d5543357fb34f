"""The packed scenario state of the driving POMDP (paper Sec. II; REFERENCE.md section 2).

A scenario is one full world hypothesis packed into a float row ``[C]``
(:class:`StateLayout`): the ego state, every exo slot's ``envs.state.Exo`` columns, each
pedestrian's goal heading, and the clock. What all scenarios of one decision share (parked
cars, roads, goal, the planned path) is a :class:`DrivingWorld`. Observation keys hash the
ego speed in 1.389 m/s bins and the exo positions in 1 m cells (:func:`obs_keys`).

A pedestrian hypothesis becomes exo columns the simulator's kernel runs as it runs the
benchmark's own agents (``envs.sim.Simulator.reset``): :func:`walking_rows` (walking along a
heading, phase CROSS, or "stop", phase DONE) and :func:`waiting_rows` (waiting in phase PRE
until the ego's route gap ``ALONG - S`` falls below TRIGGER_GAP, then crossing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from envs.backend import resolve_backend
from envs.scenarios import FAR_SIDEWALK_LATERAL_M, LAYOUT_IDS, PEDESTRIAN_SIZE_M, layout
from envs.state import AgentKind, Ego, Exo, Phase
from planners.driving import _kernels as _k

__all__ = [
    "DrivingWorld",
    "StateLayout",
    "crossing_of",
    "obs_keys",
    "obs_keys_numpy",
    "route_frame",
    "route_progress",
    "waiting_rows",
    "walking_rows",
]

_U64_MIX = np.uint64(0x9E3779B97F4A7C15)


@dataclass(frozen=True)
class StateLayout:
    """Column offsets of a packed scenario row ``[C]`` for ``num_exo`` exo slots.

    ``[ego (len(Ego)) | exo (num_exo * len(Exo)) | goal heading (num_exo) | time_s (1)]``
    """

    num_exo: int

    @property
    def ego(self) -> slice:
        return slice(0, len(Ego))

    @property
    def exo(self) -> slice:
        return slice(len(Ego), len(Ego) + self.num_exo * len(Exo))

    @property
    def goal_heading(self) -> slice:
        s = self.exo.stop
        return slice(s, s + self.num_exo)

    @property
    def time(self) -> int:
        return self.goal_heading.stop

    @property
    def width(self) -> int:
        return self.time + 1

    def exo_view(self, states: np.ndarray) -> np.ndarray:
        """``[n, N, len(Exo)]`` view of the exo columns."""
        return states[:, self.exo].reshape(states.shape[0], self.num_exo, len(Exo))


@dataclass(frozen=True)
class DrivingWorld:
    """What every scenario of one decision shares (static scene, path, clock at the root).

    Attributes:
        ego: ``[len(Ego)]`` ego state at the root.
        time_s: episode time at the root.
        obstacles: ``[M, 5]`` static occluding obstacles; obstacle_present ``[M]``.
        roads: ``[R, 5]`` drivable rectangles; road_present ``[R]``.
        goal: ``[2]`` m.
        path_xy: ``[P, 2]`` m path the ego steers along (hybrid A* or the route).
        remaining_m: route distance from the ego to the goal at the root.
        layout_id: index of the family in ``envs.FAMILIES``.
        route: ``[Q, 2]`` route, route_yaw ``[Q]`` (for the hidden-pedestrian spots).
    """

    ego: np.ndarray
    time_s: float
    obstacles: np.ndarray
    obstacle_present: np.ndarray
    roads: np.ndarray
    road_present: np.ndarray
    goal: np.ndarray
    path_xy: np.ndarray
    remaining_m: float
    layout_id: int
    route: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))
    route_yaw: np.ndarray = field(default_factory=lambda: np.zeros(1))

    @staticmethod
    def from_layout(
        family: str, ego: np.ndarray, time_s: float, path_xy: np.ndarray | None = None
    ) -> DrivingWorld:
        """The shared world of family ``family`` with the ego at ``ego`` (path: the route)."""
        lay = layout(family)
        obs = lay.obstacles
        roads = lay.roads
        ego = np.asarray(ego, dtype=np.float64).reshape(len(Ego))
        return DrivingWorld(
            ego=ego.copy(),
            time_s=float(time_s),
            obstacles=obs.copy(),
            obstacle_present=np.ones(len(obs), bool),
            roads=roads.copy(),
            road_present=np.ones(len(roads), bool),
            goal=lay.goal.copy(),
            path_xy=np.asarray(lay.route if path_xy is None else path_xy, dtype=np.float64),
            remaining_m=route_progress(lay.route, ego[[Ego.X, Ego.Y]])[1],
            layout_id=LAYOUT_IDS[family],
            route=lay.route,
            route_yaw=lay.route_yaw,
        )


def route_progress(route: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """``(along, remaining)`` m: arc length of the route point nearest ``xy`` and what is left."""
    seg = np.hypot(*np.diff(route, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    i = int(np.argmin(np.hypot(route[:, 0] - xy[0], route[:, 1] - xy[1])))
    return float(arc[i]), float(arc[-1] - arc[i])


def route_frame(
    route: np.ndarray, route_yaw: np.ndarray, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Route-frame coordinates of points ``xy [k, 2]`` m at their nearest route point.

    Returns:
        ``(along [k] m, left_m [k] m, left [k, 2])``: the arc length of the nearest route
        point, the signed offset from it along the route's left normal (positive = left of
        the ego lane centre, as the world's y on a straight road), and that unit normal.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    seg = np.hypot(*np.diff(route, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    d = np.hypot(route[None, :, 0] - xy[:, None, 0], route[None, :, 1] - xy[:, None, 1])
    i = d.argmin(axis=1)
    left = np.stack([-np.sin(route_yaw[i]), np.cos(route_yaw[i])], axis=1)
    return arc[i], ((xy - route[i]) * left).sum(axis=1), left


def crossing_of(left_m: np.ndarray, left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The benchmark's crossing of a pedestrian at lateral offset ``left_m [k]`` (left
    normals ``left [k, 2]``): the unit direction across the lane to the far side ``[k, 2]``
    and the distance walked before it stops ``[k]`` m (at the far sidewalk, as
    ``envs.sim.Simulator.reset`` scripts it)."""
    side = np.where(left_m >= 0.0, 1.0, -1.0)
    direction = -side[:, None] * left
    walk = np.minimum(np.abs(left_m) + FAR_SIDEWALK_LATERAL_M, 2.0 * FAR_SIDEWALK_LATERAL_M)
    return direction, walk


def _pedestrian_base(pos: np.ndarray, direction: np.ndarray) -> np.ndarray:
    k = pos.shape[0]
    rows = np.zeros((k, len(Exo)))
    rows[:, [Exo.X, Exo.Y]] = pos
    rows[:, Exo.YAW] = np.arctan2(direction[:, 1], direction[:, 0])
    rows[:, Exo.LENGTH] = rows[:, Exo.WIDTH] = PEDESTRIAN_SIZE_M
    rows[:, Exo.KIND] = AgentKind.PEDESTRIAN
    rows[:, Exo.PRESENT] = 1.0
    rows[:, [Exo.CROSS_DX, Exo.CROSS_DY]] = direction
    return rows


def walking_rows(
    pos: np.ndarray,
    direction: np.ndarray,
    speed: np.ndarray,
    walking: np.ndarray,
    walk_distance_m: float,
) -> np.ndarray:
    """Exo rows ``[k, len(Exo)]`` of a pedestrian at ``pos [k, 2]`` under k hypotheses:
    walking along ``direction [k, 2]`` at ``speed [k]`` for ``walk_distance_m`` (phase
    CROSS) where ``walking [k]``, else "stop" (phase DONE)."""
    rows = _pedestrian_base(pos, direction)
    rows[:, Exo.PHASE] = np.where(walking, Phase.CROSS, Phase.DONE)
    rows[:, Exo.TRIGGER_GAP] = -np.inf
    rows[:, Exo.CROSS_SPEED] = np.where(walking, speed, 0.0)
    rows[:, Exo.CROSS_LEFT] = np.where(walking, walk_distance_m, 0.0)
    rows[:, Exo.SPEED] = rows[:, Exo.CROSS_SPEED]
    rows[:, Exo.VX] = rows[:, Exo.SPEED] * direction[:, 0]
    rows[:, Exo.VY] = rows[:, Exo.SPEED] * direction[:, 1]
    return rows


def waiting_rows(
    pos: np.ndarray,
    along_m: np.ndarray,
    direction: np.ndarray,
    walk_m: np.ndarray,
    speed: np.ndarray,
    trigger_m: np.ndarray,
) -> np.ndarray:
    """Exo rows ``[k, len(Exo)]`` of a pedestrian waiting at ``pos [k, 2]`` until the ego's
    route gap falls below ``trigger_m [k]``, then crossing along ``direction [k, 2]`` at
    ``speed [k]`` for ``walk_m [k]`` m: the columns of the benchmark's pedestrian
    (``envs.sim.Simulator.reset``: phase PRE, no pre-motion, TRIGGER_GAP the crossing
    distance). ``along_m [k]``: its ALONG, in the ego's S (distance driven) frame."""
    rows = _pedestrian_base(pos, direction)
    rows[:, Exo.PHASE] = Phase.PRE
    rows[:, Exo.ALONG] = along_m
    rows[:, Exo.TRIGGER_GAP] = trigger_m
    rows[:, Exo.CROSS_SPEED] = speed
    rows[:, Exo.CROSS_LEFT] = walk_m
    return rows


def obs_keys(
    ego_speed: np.ndarray,
    exo_xy: np.ndarray,
    exo_present: np.ndarray,
    speed_bin_mps: float = 1.389,
    position_bin_m: float = 1.0,
    backend: str | None = None,
) -> np.ndarray:
    """Observation keys ``[n]`` int64: hash of the binned ego speed and exo positions.

    Args:
        ego_speed: ``[n]`` m/s.
        exo_xy: ``[n, N, 2]`` m.
        exo_present: ``[n, N]`` bool; absent slots hash to a fixed value.
        backend: "numba" (``planners.driving._kernels.obs_keys_kernel``) or "numpy"
            (:func:`obs_keys_numpy`, the reference); default: the switch.
    """
    if resolve_backend(backend) == "numpy":
        return obs_keys_numpy(ego_speed, exo_xy, exo_present, speed_bin_mps, position_bin_m)
    return _k.obs_keys_kernel(
        np.ascontiguousarray(ego_speed, dtype=np.float64),
        np.ascontiguousarray(exo_xy, dtype=np.float64),
        np.ascontiguousarray(exo_present, dtype=np.bool_),
        speed_bin_mps,
        position_bin_m,
    )


def obs_keys_numpy(
    ego_speed: np.ndarray,
    exo_xy: np.ndarray,
    exo_present: np.ndarray,
    speed_bin_mps: float = 1.389,
    position_bin_m: float = 1.0,
) -> np.ndarray:
    """The vectorised reference of :func:`obs_keys` (the same hash)."""
    bins = [np.floor(ego_speed / speed_bin_mps).astype(np.int64)]
    cells = np.floor(exo_xy / position_bin_m).astype(np.int64)
    absent = np.iinfo(np.int64).min // 2
    cells = np.where(exo_present[..., None], cells, absent)
    bins.extend(cells.reshape(cells.shape[0], -1).T)
    h = np.zeros(ego_speed.shape[0], dtype=np.uint64)
    with np.errstate(over="ignore"):
        for b in bins:  # a loop over the few key fields, vectorised over scenarios
            h = (h ^ b.astype(np.uint64)) * _U64_MIX
            h ^= h >> np.uint64(29)
    return h.view(np.int64)
