"""IS-DESPOT*, the generic belief-tree search of HyPlan (paper Sec. III-B, III-C; Alg. 2, 4).

- :mod:`.config`: :class:`DespotConfig` and :class:`StopReason`;
- :mod:`.rules`: WEU, R-DESPOT blocking, IS-DESPOT weights, vertical pruning's lower
  bound and the planner policy pi, as pure functions;
- :mod:`.tree`: the preallocated tree (node = row), :class:`TreeArrays` and the sentinels;
- :mod:`.loop`: :func:`search`, a few functions over the tree, and its results;
- ``_kernels`` / ``_reference``: the tree bookkeeping, compiled and in numpy, one picked
  per search by :func:`envs.backend.get_backend`; both build the same tree bit for bit.

The search plans over any :class:`planners.model.DespotModel`; the bounds are callbacks
that see all new nodes of one expansion at once (:class:`planners.model.BoundQuery`).
"""

from planners.search.config import DespotConfig, StopReason
from planners.search.loop import SearchResult, SearchStats, search
from planners.search.rules import (
    is_blocked,
    planner_policy,
    propagate_weights,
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
)

__all__ = [
    "NO_ACTION",
    "NO_CHILDREN",
    "NO_OBS_KEY",
    "NO_PARENT",
    "ROOT_INDEX",
    "DespotConfig",
    "SearchResult",
    "SearchStats",
    "StopReason",
    "TreeArrays",
    "is_blocked",
    "planner_policy",
    "propagate_weights",
    "search",
    "vertical_pruning_lower",
    "weu",
]
