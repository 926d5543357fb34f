"""Planning: the generic IS-DESPOT* search, path planning and prediction (paper Sec. II-III).

- :mod:`planners.despot` / :mod:`planners.model`: IS-DESPOT* over any model of the
  :class:`~planners.model.DespotModel` protocol, with bounds evaluated per expansion.
- :mod:`planners.costmap`, :mod:`planners.hybrid_astar`: the costmap and weighted hybrid A*.
- :mod:`planners.prediction`: the trajectory-predictor interface and constant velocity.
"""

from planners.costmap import Costmap, CostmapConfig, build_costmap, build_static_costmap
from planners.despot import DespotConfig, SearchResult, SearchStats, TreeArrays, search
from planners.hybrid_astar import (
    HybridAStarConfig,
    HybridAStarPlanner,
    PathPlanner,
    PathPlannerConfig,
    PlanResult,
)
from planners.model import BoundFn, BoundQuery, DespotModel, ScenarioBatch, StepBatch
from planners.prediction import ConstantVelocityPredictor, TrajectoryPredictor

__all__ = [
    "BoundFn",
    "BoundQuery",
    "ConstantVelocityPredictor",
    "Costmap",
    "CostmapConfig",
    "DespotConfig",
    "DespotModel",
    "HybridAStarConfig",
    "HybridAStarPlanner",
    "PathPlanner",
    "PathPlannerConfig",
    "PlanResult",
    "ScenarioBatch",
    "SearchResult",
    "SearchStats",
    "StepBatch",
    "TrajectoryPredictor",
    "TreeArrays",
    "build_costmap",
    "build_static_costmap",
    "search",
]
