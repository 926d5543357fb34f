"""The paper's ``PathPlanner`` module (Alg. 1): hybrid A* with path reuse between decisions.

The driving loop asks for a path every decision (0.25 s); :class:`PathPlanner` keeps the
current path of :class:`planners.path.hybrid_astar.HybridAStarPlanner` while it stays valid and
replans only when it does not, so that the path and the steering do not jitter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from envs.geometry import wrap_angle
from planners.path.costmap import Costmap
from planners.path.hybrid_astar import HybridAStarConfig, HybridAStarPlanner, PlanResult

__all__ = ["PathPlanner", "PathPlannerConfig"]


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
        # (path, static_key, [P] clear): the footprint check of every pose of ``path``
        # against one static layer; it reads only the lethal layer (see _clear_flags).
        self._clear: tuple[np.ndarray, int, np.ndarray] | None = None

    def reset(self) -> None:
        """Forget the current path (new episode)."""
        self.path = None
        self.last_result = None
        self._clear = None

    def _nearest(self, pose: np.ndarray) -> tuple[int, float]:
        assert self.path is not None
        d = np.hypot(self.path[:, 0] - pose[0], self.path[:, 1] - pose[1])
        i = int(np.argmin(d))
        return i, float(d[i])

    def _clear_flags(self, costmap: Costmap) -> np.ndarray:
        """``[P]`` whether each pose of the kept path keeps its footprint off lethal cells.

        The check reads only the static layer (the distance transform of the lethal cells;
        predicted paths are soft costs), and each pose is checked on its own, so the flags
        of one path and one layer (``static_key``) are computed once and the check of the
        remaining part ``path[i:]`` is ``flags[i:]``.
        """
        assert self.path is not None
        key = costmap.static_key
        kept = self._clear
        if kept is not None and kept[0] is self.path and kept[1] == key and key >= 0:
            return kept[2]
        flags = self.search.centers_clear(costmap, self.path)
        self._clear = (self.path, key, flags) if key >= 0 else None
        return flags

    def valid_index(self, ego_pose: np.ndarray, goal: np.ndarray, costmap: Costmap) -> int | None:
        """The index of the kept path's pose nearest the ego when the path is valid, else None.

        The check reads only the costmap's static layer, so any costmap of that layer gives
        the same answer: :class:`planners.pipeline.PerceptionPipeline` asks with the static
        one and adds the predicted paths only when it has to replan.
        """
        ego_pose = np.asarray(ego_pose, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        cfg = self.config
        if self.path is None or self.last_result is None or not self.last_result.success:
            return None
        i, drift = self._nearest(ego_pose)
        if drift > cfg.max_drift_m:
            return None
        if abs(float(wrap_angle(self.path[i, 2] - ego_pose[2]))) > cfg.max_yaw_drift_rad:
            return None
        if math.hypot(self.path[-1, 0] - goal[0], self.path[-1, 1] - goal[1]) > cfg.goal_shift_m:
            return None
        return i if bool(self._clear_flags(costmap)[i:].all()) else None

    def is_valid(self, ego_pose: np.ndarray, goal: np.ndarray, costmap: Costmap) -> bool:
        """Whether the current path can still be followed from ``ego_pose`` to ``goal``."""
        return self.valid_index(ego_pose, goal, costmap) is not None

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
        i = self.valid_index(ego_pose, goal, costmap)
        if i is not None:
            assert self.path is not None
            return self.path[i:], False
        result = self.search.plan(ego_pose, goal, costmap)
        self.last_result = result
        self.path = result.path
        self._clear = None
        return result.path, True
