"""Planning: the generic IS-DESPOT* search, path planning and prediction (paper Sec. II-III).

- :mod:`planners.despot` / :mod:`planners.model`: IS-DESPOT* over any model of the
  :class:`~planners.model.DespotModel` protocol, with bounds evaluated per expansion.
- :mod:`planners.costmap`, :mod:`planners.hybrid_astar`: the costmap and weighted hybrid A*.
- :mod:`planners.prediction`: the trajectory-predictor interface and constant velocity.
- :mod:`planners.belief`, :mod:`planners.driving_model`: the driving POMDP (particle belief
  over pedestrian intentions, K scenarios stepped by the simulator, L_tr, U, proposals).
- :mod:`planners.pipeline`: the shared perception pipeline of every policy.
- :mod:`planners.isdespotp`: the IS-DESPOTp baseline (hand-made bounds).
"""

from planners.belief import BeliefConfig, IntentionBelief
from planners.costmap import Costmap, CostmapConfig, build_costmap, build_static_costmap
from planners.despot import DespotConfig, SearchResult, SearchStats, TreeArrays, search
from planners.driving_model import DrivingModel, DrivingModelConfig
from planners.hybrid_astar import (
    HybridAStarConfig,
    HybridAStarPlanner,
    PathPlanner,
    PathPlannerConfig,
    PlanResult,
)
from planners.isdespotp import AgentObservation, IsDespotPAgent, IsDespotPConfig, IsDespotPPolicy
from planners.model import BoundFn, BoundQuery, DespotModel, ScenarioBatch, StepBatch
from planners.pipeline import Perception, PerceptionPipeline, PipelineConfig
from planners.prediction import ConstantVelocityPredictor, TrajectoryPredictor

__all__ = [
    "AgentObservation",
    "BeliefConfig",
    "DrivingModel",
    "DrivingModelConfig",
    "IntentionBelief",
    "IsDespotPAgent",
    "IsDespotPConfig",
    "IsDespotPPolicy",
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
    "TrajectoryPredictor",
    "TreeArrays",
    "build_costmap",
    "build_static_costmap",
    "search",
]
