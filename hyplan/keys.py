"""Names shared across hyplan: tensordict keys and the planner statistics (one place each).

A leaf module (no project imports), so that agents, the training recipe, the recorder and
the metrics all import the same strings. The MCAP topic names live with the schemas in
:mod:`hyplan.recording.schemas`.
"""

from __future__ import annotations

PLANNER_STATS: dict[str, str] = {
    "PT": "pt_ms",
    "PTN": "ptn",
    "PTD": "ptd",
    "BNN": "bnn",
    "OBF": "obf",
    "NNET": "nnet_ms",
}
"""Table II name -> field of ``planners`` ``SearchStats``: planning time [ms], policy-tree
nodes, policy-tree depth, belief nodes, observation branching factor, network time [ms]."""

PI_ENTROPY_KEY = "pi_entropy"
"""Recorded planner statistic beside Table II: the entropy of pi [nats] per decision."""

PLANNER_PI_KEY = "planner_pi"  # float32 [*B, 3]: pi^{IS-DESPOT*}, every entry > 0
PLANNER_VALUE_KEY = "planner_value"  # float32 [*B, 1]: the critic's value of the root


def planner_stat_key(field: str) -> str:
    """The tensordict key of one planner statistic: ``"planner_<field>"``, float32 [*B, 1]."""
    return f"planner_{field}"


PLANNER_STAT_KEYS: tuple[str, ...] = tuple(planner_stat_key(f) for f in PLANNER_STATS.values())
