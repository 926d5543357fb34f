"""The shared perception pipeline of every policy (DESIGN.md "Policies"; paper Alg. 1, Fig. 1).

Each decision, from an observation (ego state, visible exo positions and their history,
the scene's layout):

1. **predict** the exo agents' paths (:class:`planners.path.prediction.TrajectoryPredictor`;
   constant velocity now, AutoBots later);
2. **costmap**: the layout's static layer (built once per layout, shared by all pipelines)
   plus the predicted paths (:meth:`planners.path.costmap.Costmap.with_predictions`), drawn only
   when hybrid A* replans: whether the kept path is still valid reads the static layer only;
3. **path**: weighted hybrid A* (:class:`planners.path.planner.PathPlanner`, which keeps its
   path while valid) to a goal on the route 40-60 m ahead (or the route's end); when the
   search fails or raises, the route itself is followed and the reason recorded;
4. **steer**: pure pursuit on the path (``envs.control.pure_pursuit``);
5. **intention image**: ``envs.render.IntentionRenderer`` with the ego's past path, which
   the pipeline keeps between decisions.

The pipeline is stateful per episode (the kept path and the ego's past): call
:meth:`PerceptionPipeline.reset` at the start of each episode. It never raises on a
planning failure; the :class:`Perception` result says what happened and how long each
phase took.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from envs.config import DEFAULT_CONFIG, SimConfig
from envs.control import pure_pursuit
from envs.geometry import box_corners
from envs.render import IntentionRenderer
from envs.scenarios import PEDESTRIAN_SIZE_M, layout
from envs.state import Ego
from planners.path.costmap import Costmap, PredictionTimeWindow, build_static_costmap
from planners.path.planner import PathPlanner, PathPlannerConfig
from planners.path.prediction import (
    PredictionContext,
    TrajectoryPredictor,
    named_predictor,
    velocity_from_history,
)

__all__ = ["Perception", "PerceptionPipeline", "PipelineConfig", "route_goal_index"]

# Static costmap layers by (family, resolution m, margin m), shared by all pipelines (their
# arrays are read-only); see PerceptionPipeline.static_costmap.
_STATIC_COSTMAPS: dict[tuple[str, float, float], Costmap] = {}


@dataclass(frozen=True)
class PipelineConfig:
    """Parameters of the perception pipeline.

    Attributes:
        horizon_steps: predicted steps of each exo path.
        prediction_dt_s: time between predicted steps.
        goal_ahead_m: the path's goal is the route point at the next multiple of
            ``goal_stride_m`` at least this far ahead of the ego (so it moves in strides and
            the kept path stays valid between them), or the route's end.
        goal_stride_m: stride of the goal along the route.
        costmap_resolution_m: cell edge of the costmap.
        costmap_margin_m: margin around the layout's bounding box.
        past_len: ego positions kept for the intention image.
        render_image: draw the intention image (policies without a network may skip it).
        prediction_time_window_s: draw into the costmap only the predicted points the ego
            reaches within this many seconds of the agent's time there
            (:class:`planners.path.costmap.PredictionTimeWindow`); None (default) draws all,
            as every recorded result so far did.
        predictor: the exo-path predictor when none is passed to the pipeline: ``"cv"``
            (constant velocity, the default: the shipped networks were trained with it) or
            ``"autobots"`` (:mod:`planners.path.autobots`, the shipped checkpoint, loaded once
            per process when the first such pipeline is made).
        path: hybrid A* and path-reuse parameters.
    """

    horizon_steps: int = 12
    prediction_dt_s: float = 0.25
    goal_ahead_m: float = 40.0
    goal_stride_m: float = 20.0
    costmap_resolution_m: float = 0.25
    costmap_margin_m: float = 2.0
    past_len: int = 40
    render_image: bool = True
    prediction_time_window_s: float | None = None
    predictor: str = "cv"
    path: PathPlannerConfig = field(default_factory=PathPlannerConfig)


@dataclass(frozen=True)
class Perception:
    """Everything one decision's perception produced (what a recorder needs).

    Attributes:
        exo_velocities: ``[N, 2]`` m/s estimated from the history (0 where unknown).
        exo_paths: ``[N, T, 2]`` m predicted paths (NaN for agents not visible).
        planned_path: ``[P, 3]`` (x m, y m, yaw rad) the ego follows (hybrid A* or route).
        path_source: ``"hybrid_astar"`` or ``"route"`` (fallback).
        replanned: whether hybrid A* ran this decision.
        plan_status: status of the latest hybrid A* search (``PlanStatus.value``) or "".
        goal: ``[3]`` goal pose of the path planner.
        steer: rad, pure pursuit on ``planned_path``.
        image: ``uint8 [84, 84, 3]`` intention image, or None when rendering is off.
        timings_ms: wall time per phase (predict, costmap, path, steer, image, total);
            the costmap's predicted layer is drawn, and timed, only when the path is replanned.
        fallbacks: reasons why a fallback was taken (empty when none).
    """

    exo_velocities: np.ndarray
    exo_paths: np.ndarray
    planned_path: np.ndarray
    path_source: str
    replanned: bool
    plan_status: str
    goal: np.ndarray
    steer: float
    image: np.ndarray | None
    timings_ms: dict[str, float]
    fallbacks: tuple[str, ...]


def route_goal_index(route: np.ndarray, ego_xy: np.ndarray, ahead_m: float, stride_m: float) -> int:
    """Index of the route point at the first multiple of ``stride_m`` (arc length) that is at
    least ``ahead_m`` past the route point nearest ``ego_xy`` (clamped to the route's end)."""
    return _route_goal_index(route, _arc_length(route), ego_xy, ahead_m, stride_m)


def _arc_length(route: np.ndarray) -> np.ndarray:
    """``[P]`` m, the arc length of each point of ``route [P, 2]``."""
    seg = np.hypot(*np.diff(route, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


_ROUTE_ARCS: dict[str, np.ndarray] = {}


def _route_arc(family: str) -> np.ndarray:
    """:func:`_arc_length` of ``family``'s route (computed once)."""
    if family not in _ROUTE_ARCS:
        _ROUTE_ARCS[family] = _arc_length(layout(family).route)
    return _ROUTE_ARCS[family]


def _route_goal_index(
    route: np.ndarray, arc: np.ndarray, ego_xy: np.ndarray, ahead_m: float, stride_m: float
) -> int:
    i = int(np.argmin(np.hypot(route[:, 0] - ego_xy[0], route[:, 1] - ego_xy[1])))
    target = math.ceil((arc[i] + ahead_m) / stride_m - 1e-9) * stride_m
    return int(min(np.searchsorted(arc, target), len(route) - 1))


class PerceptionPipeline:
    """Prediction, costmap, hybrid A*, steering and intention image for one episode at a time.

    Args:
        config: pipeline parameters.
        sim_config: the simulator's configuration (ego geometry, decision time).
        predictor: any :class:`TrajectoryPredictor` (default: ``config.predictor``'s).
        renderer: shared intention-image renderer (its static rasters are cached).
    """

    def __init__(
        self,
        config: PipelineConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        predictor: TrajectoryPredictor | None = None,
        renderer: IntentionRenderer | None = None,
    ) -> None:
        self.config = config or PipelineConfig()
        self.sim_config = sim_config
        self.predictor: TrajectoryPredictor = predictor or _named_predictor(self.config.predictor)
        self.renderer = renderer or IntentionRenderer()
        self.planner = PathPlanner(self.config.path)
        # The ego's last ``past_len`` positions, oldest first, in the first ``_past_count``
        # rows (a fixed array: converting a deque of 40 small arrays took 50 us a decision).
        self._past = np.zeros((self.config.past_len, 2))
        self._past_count = 0
        self.family: str | None = None

    def reset(self) -> None:
        """Start a new episode: forget the kept path and the ego's past."""
        self.planner.reset()
        self._past_count = 0
        self.family = None

    @property
    def ego_past(self) -> np.ndarray:
        """``[P, 2]`` m, the ego positions kept for the intention image (last = now)."""
        return self._past[: self._past_count].copy()

    def _remember(self, xy: np.ndarray) -> None:
        """Append the ego position ``xy`` to the past (dropping the oldest beyond past_len)."""
        n = self._past.shape[0]
        if n == 0:
            return
        if self._past_count < n:
            self._past[self._past_count] = xy
            self._past_count += 1
        else:
            self._past[:-1] = self._past[1:]
            self._past[-1] = xy

    def static_costmap(self, family: str) -> Costmap:
        """The static costmap layer of ``family``'s layout (built once, then cached).

        The cache is shared by all pipelines of the process (keyed by the layout and the
        costmap's resolution and margin), so that the planners' heuristic cache, keyed by
        the layer's ``static_key``, serves every env slot.
        """
        cfg = self.config
        key = (family, cfg.costmap_resolution_m, cfg.costmap_margin_m)
        found = _STATIC_COSTMAPS.get(key)
        if found is None:
            lay = layout(family)
            corners = box_corners(lay.rects).reshape(-1, 2)
            m = cfg.costmap_margin_m
            lo = corners.min(axis=0) - m
            hi = corners.max(axis=0) + m
            found = build_static_costmap(
                lay.rects,
                lay.kinds,
                origin_xy=(float(lo[0]), float(lo[1])),
                size_m=(float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                resolution_m=cfg.costmap_resolution_m,
            )
            _STATIC_COSTMAPS[key] = found
        return found

    def route_path(self, family: str, ego_xy: np.ndarray) -> np.ndarray:
        """``[P, 3]`` the route from the point nearest the ego on (the fallback path)."""
        lay = layout(family)
        i = int(np.argmin(np.hypot(lay.route[:, 0] - ego_xy[0], lay.route[:, 1] - ego_xy[1])))
        return np.concatenate([lay.route[i:], lay.route_yaw[i:, None]], axis=1)

    def perceive(
        self,
        family: str,
        ego: np.ndarray,
        exo_pos: np.ndarray,
        exo_visible: np.ndarray,
        exo_hist: np.ndarray,
        exo_hist_visible: np.ndarray,
    ) -> Perception:
        """Run the pipeline for one decision.

        Args:
            family: the scene's layout (scenario family name).
            ego: ``[len(Ego)]`` ego state.
            exo_pos: ``[N, 2]`` m current exo positions (ignored where not visible).
            exo_visible: ``[N]`` bool.
            exo_hist: ``[H, N, 2]`` m positions, oldest first, the last row = now.
            exo_hist_visible: ``[H, N]`` bool.
        """
        cfg = self.config
        if self.family is not None and family != self.family:
            self.reset()
        self.family = family
        fallbacks: list[str] = []
        times: dict[str, float] = {}
        t_all = time.perf_counter()
        ego = np.asarray(ego, dtype=np.float64).reshape(len(Ego))
        pose = ego[[Ego.X, Ego.Y, Ego.YAW]]
        visible = np.asarray(exo_visible, dtype=bool)
        pos = np.asarray(exo_pos, dtype=np.float64)
        self._remember(pose[:2])

        t0 = time.perf_counter()
        dt = self.sim_config.timing.decision_dt_s
        vel, _known = velocity_from_history(exo_hist, exo_hist_visible, dt)
        context = PredictionContext(
            exo_hist, exo_hist_visible, self._past[: self._past_count].copy(),
            float(pose[2]), float(ego[Ego.SPEED]), dt,
        )  # fmt: skip
        paths = self.predictor.predict(
            pos, vel, visible, cfg.horizon_steps, cfg.prediction_dt_s, context=context
        )
        times["predict"] = _ms(t0)

        t0 = time.perf_counter()
        window = None
        if cfg.prediction_time_window_s is not None:
            window = PredictionTimeWindow(
                (float(pose[0]), float(pose[1])), float(ego[Ego.SPEED]),
                cfg.prediction_dt_s, cfg.prediction_time_window_s,
            )  # fmt: skip
        static = self.static_costmap(family)
        times["costmap"] = _ms(t0)  # plus the predicted layer's time, when it is drawn

        t0 = time.perf_counter()
        lay = layout(family)
        gi = _route_goal_index(
            lay.route, _route_arc(family), pose[:2], cfg.goal_ahead_m, cfg.goal_stride_m
        )
        goal = np.array([lay.route[gi, 0], lay.route[gi, 1], lay.route_yaw[gi]])
        path, source, replanned, status, costmap_ms = self._plan(
            family, pose, goal, static, lambda: static.with_predictions(paths, window), fallbacks
        )
        times["path"] = _ms(t0) - costmap_ms
        times["costmap"] += costmap_ms

        t0 = time.perf_counter()
        steer = float(pure_pursuit(ego[None], path[:, :2], self.sim_config.ego)[0])
        if not math.isfinite(steer):
            fallbacks.append("non-finite steering on the planned path; route steering")
            path, source = self.route_path(family, pose[:2]), "route"
            steer = float(pure_pursuit(ego[None], path[:, :2], self.sim_config.ego)[0])
        times["steer"] = _ms(t0)

        image = None
        t0 = time.perf_counter()
        if cfg.render_image:
            image = self._image(family, pose, pos, vel, visible, paths, path)
        times["image"] = _ms(t0)
        times["total"] = _ms(t_all)
        return Perception(
            exo_velocities=vel,
            exo_paths=paths,
            planned_path=path,
            path_source=source,
            replanned=replanned,
            plan_status=status,
            goal=goal,
            steer=steer,
            image=image,
            timings_ms=times,
            fallbacks=tuple(fallbacks),
        )

    def _plan(
        self,
        family: str,
        pose: np.ndarray,
        goal: np.ndarray,
        static: Costmap,
        with_predictions: Callable[[], Costmap],
        fallbacks: list[str],
    ) -> tuple[np.ndarray, str, bool, str, float]:
        """(path, source, replanned, status, costmap ms); the route when hybrid A* fails or raises.

        Whether the kept path is still valid depends on the static layer only
        (:meth:`PathPlanner.valid_index`), so the costmap with the predicted paths, which
        only the search reads, is drawn (``with_predictions``) only when it replans.
        """
        try:
            kept = self.planner.valid_index(pose, goal, static)
        except Exception as exc:  # a planner bug must not end the run
            return (*self._raised(family, pose, exc, fallbacks), 0.0)
        if kept is not None:
            assert self.planner.path is not None
            path, replanned, costmap_ms = self.planner.path[kept:], False, 0.0
        else:
            t0 = time.perf_counter()
            costmap = with_predictions()
            costmap_ms = _ms(t0)
            try:
                path, replanned = self.planner.update(pose, goal, costmap)
            except Exception as exc:  # a planner bug must not end the run
                return (*self._raised(family, pose, exc, fallbacks), costmap_ms)
        result = self.planner.last_result
        status = result.status.value if result is not None else ""
        if result is None or not result.success or len(path) < 2 or not np.isfinite(path).all():
            fallbacks.append(f"hybrid A* failed ({status or 'no result'}); following the route")
            return self.route_path(family, pose[:2]), "route", replanned, status, costmap_ms
        return path, "hybrid_astar", replanned, status, costmap_ms

    def _raised(
        self, family: str, pose: np.ndarray, exc: Exception, fallbacks: list[str]
    ) -> tuple[np.ndarray, str, bool, str]:
        self.planner.reset()
        fallbacks.append(f"hybrid A* raised {type(exc).__name__}: {exc}; following the route")
        return self.route_path(family, pose[:2]), "route", True, "exception"

    def _image(
        self,
        family: str,
        pose: np.ndarray,
        pos: np.ndarray,
        vel: np.ndarray,
        visible: np.ndarray,
        paths: np.ndarray,
        plan: np.ndarray,
    ) -> np.ndarray:
        ec = self.sim_config.ego
        vis = np.flatnonzero(visible)
        if vis.size:
            boxes = np.zeros((vis.size, 5))
            boxes[:, 0:2] = pos[vis]
            boxes[:, 2] = np.arctan2(vel[vis, 1], vel[vis, 0])
            boxes[:, 3] = boxes[:, 4] = PEDESTRIAN_SIZE_M
            exo_paths = paths[vis]
            exo_paths = exo_paths[np.isfinite(exo_paths).all(axis=(1, 2))]
        else:  # nobody seen: nothing to draw (the renderer skips empty arrays)
            boxes, exo_paths = np.zeros((0, 5)), paths[:0]
        return self.renderer.render(
            family,
            pose,
            (ec.length_m, ec.width_m),
            exo_boxes=boxes,
            exo_paths=exo_paths,
            ego_past=self._past[: self._past_count],
            ego_plan=plan[:, :2],
        )


def _named_predictor(name: str) -> TrajectoryPredictor:
    """The predictor of :attr:`PipelineConfig.predictor` (:func:`named_predictor`)."""
    return named_predictor(name)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
