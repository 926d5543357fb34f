"""Planning: the generic IS-DESPOT* search, path planning and prediction (paper Sec. II-III).

- :mod:`planners.search` / :mod:`planners.model`: IS-DESPOT* over any model of the
  :class:`~planners.model.DespotModel` protocol, with bounds evaluated per expansion
  (the function is ``planners.search.search``; ``planners.search`` is the package).
- :mod:`planners.path.costmap`, :mod:`planners.path.hybrid_astar` (with :mod:`planners.path.dubins`,
  :mod:`planners.path.astar_heuristic`, :mod:`planners.path.motion_primitives`): the costmap and
  weighted hybrid A*; :mod:`planners.path.planner`: the path kept between decisions.
- :mod:`planners.path.prediction`: the trajectory-predictor interface and constant velocity.
- :mod:`planners.driving.belief`, :mod:`planners.driving.model`: the driving POMDP (particle belief
  over pedestrian intentions, K scenarios stepped by the simulator, L_tr, U, proposals).
- :mod:`planners.pipeline`: the shared perception pipeline of every policy.
"""

from planners.driving.belief import BeliefConfig, IntentionBelief
from planners.driving.model import DrivingModel, DrivingModelConfig
from planners.model import BoundFn, BoundQuery, DespotModel, ScenarioBatch, StepBatch
from planners.path.costmap import Costmap, CostmapConfig, build_costmap, build_static_costmap
from planners.path.hybrid_astar import HybridAStarConfig, HybridAStarPlanner, PlanResult
from planners.path.planner import PathPlanner, PathPlannerConfig
from planners.path.prediction import ConstantVelocityPredictor, TrajectoryPredictor
from planners.pipeline import Perception, PerceptionPipeline, PipelineConfig
from planners.search import (
    DespotConfig,
    SearchResult,
    SearchStats,
    StopReason,
    TreeArrays,
    vertical_pruning_lower,
)

__all__ = [
    "BeliefConfig",
    "DrivingModel",
    "DrivingModelConfig",
    "IntentionBelief",
    "Perception",
    "PerceptionPipeline",
    "PipelineConfig",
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
    "StopReason",
    "TrajectoryPredictor",
    "TreeArrays",
    "build_costmap",
    "build_static_costmap",
    "vertical_pruning_lower",
]
