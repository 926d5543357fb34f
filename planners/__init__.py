"""Planning: the generic IS-DESPOT* search, path planning and prediction (paper Sec. II-III).

- :mod:`planners.search` / :mod:`planners.model`: IS-DESPOT* over any model of the
  :class:`~planners.model.DespotModel` protocol, with bounds evaluated per expansion
  (the function is ``planners.search.search``; ``planners.search`` is the package).
- :mod:`planners.costmap`, :mod:`planners.hybrid_astar` (with :mod:`planners.dubins`,
  :mod:`planners.astar_heuristic`, :mod:`planners.motion_primitives`): the costmap and
  weighted hybrid A*; :mod:`planners.path_planner`: the path kept between decisions.
- :mod:`planners.prediction`: the trajectory-predictor interface and constant velocity.
- :mod:`planners.belief`, :mod:`planners.driving_model`: the driving POMDP (particle belief
  over pedestrian intentions, K scenarios stepped by the simulator, L_tr, U, proposals).
- :mod:`planners.pipeline`: the shared perception pipeline of every policy.
"""

from planners.belief import BeliefConfig, IntentionBelief
from planners.costmap import Costmap, CostmapConfig, build_costmap, build_static_costmap
from planners.driving_model import DrivingModel, DrivingModelConfig
from planners.hybrid_astar import HybridAStarConfig, HybridAStarPlanner, PlanResult
from planners.model import BoundFn, BoundQuery, DespotModel, ScenarioBatch, StepBatch
from planners.path_planner import PathPlanner, PathPlannerConfig
from planners.pipeline import Perception, PerceptionPipeline, PipelineConfig
from planners.prediction import ConstantVelocityPredictor, TrajectoryPredictor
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
