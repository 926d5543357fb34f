"""IS-DESPOT*, the generic belief-tree search of HyPlan (paper Sec. III-B, III-C; Alg. 2, 4).

- :mod:`.config`: :class:`DespotConfig`, :class:`PiRule` and :class:`StopReason`;
- :mod:`.rules`: WEU, R-DESPOT blocking, IS-DESPOT weights, vertical pruning's lower
  bound and the nodes it closed, and the planner policy pi with its sampling-error
  temperature, as pure functions;
- :mod:`.tree`: the preallocated tree (node = row): :class:`TreeStorage`, allocated once
  per planner and reused by its searches, :class:`TreeArrays` and the sentinels;
- :mod:`.loop`: :func:`search`, a few functions over the tree, and its results;
- :mod:`.policy`: pi of a finished search from the root's scenarios;
- ``_kernels`` / ``_reference``: the tree bookkeeping, compiled and in numpy, one picked
  per search by :func:`envs.backend.get_backend`; both build the same tree bit for bit.

The search plans over any :class:`planners.model.DespotModel`; the bounds are callbacks
that see all new nodes of one expansion at once (:class:`planners.model.BoundQuery`); an
upper bound that brings a confidence (:class:`planners.model.UpperBound`) switches
vertical pruning on, which the search applies and records itself.
"""

from planners.search.config import DespotConfig, PiRule, StopReason
from planners.search.loop import SearchResult, SearchStats, search
from planners.search.rules import (
    closed_by_confidence,
    deficit_standard_errors,
    entropy,
    is_blocked,
    planner_policy,
    propagate_weights,
    sampling_error_temperature,
    vertical_pruning_lower,
    weu,
)
from planners.search.tree import (
    NO_ACTION,
    NO_CHILDREN,
    NO_OBS_KEY,
    NO_PARENT,
    ROOT_INDEX,
    TreeArrays,
    TreeStorage,
)

__all__ = [
    "NO_ACTION",
    "NO_CHILDREN",
    "NO_OBS_KEY",
    "NO_PARENT",
    "ROOT_INDEX",
    "DespotConfig",
    "PiRule",
    "SearchResult",
    "SearchStats",
    "StopReason",
    "TreeArrays",
    "TreeStorage",
    "closed_by_confidence",
    "deficit_standard_errors",
    "entropy",
    "is_blocked",
    "planner_policy",
    "propagate_weights",
    "sampling_error_temperature",
    "search",
    "vertical_pruning_lower",
    "weu",
]
