"""Agents: one protocol, one registry, one episode loop for every method (DESIGN.md "Policies").

- :mod:`~hyplan.agents.base`: the agent protocol, its observation, decision and per-step
  records, the episode outcome (a leaf module);
- :mod:`~hyplan.agents.registry`: name -> factory for the CLI, the evaluation and the demo;
- :mod:`~hyplan.agents.loop`: the one episode loop (safe fallback, MCAP recording);
- :mod:`~hyplan.agents.policy`: any agent as a TorchRL policy (the collector's);
- one module per method: :mod:`~hyplan.agents.reactive`, :mod:`~hyplan.agents.oracle`,
  :mod:`~hyplan.agents.despot` (the IS-DESPOT* driving agent) with
  :mod:`~hyplan.agents.isdespotp` and :mod:`~hyplan.agents.hyplan` (its bound factories
  and settings; :mod:`~hyplan.agents.critic` the critic's bounds),
  :mod:`~hyplan.agents.learners` (NavPPO, NavA2C).

Only the protocol, the registry and the loop are imported here; the methods load on use.
"""

from hyplan.agents.base import (
    Agent,
    AgentObservation,
    Decision,
    EpisodeOutcome,
    ObservationHistory,
    PlannerRecord,
    StepRecord,
)
from hyplan.agents.loop import (
    default_run_dir,
    layout_record,
    run_episode,
    run_scenes,
    safe_action,
    warm_up,
)
from hyplan.agents.registry import (
    AGENTS,
    UnknownAgentError,
    agent_factory,
    agent_names,
    make_agent,
)

__all__ = [
    "AGENTS",
    "Agent",
    "AgentObservation",
    "Decision",
    "EpisodeOutcome",
    "ObservationHistory",
    "PlannerRecord",
    "StepRecord",
    "UnknownAgentError",
    "agent_factory",
    "agent_names",
    "default_run_dir",
    "layout_record",
    "make_agent",
    "run_episode",
    "run_scenes",
    "safe_action",
    "warm_up",
]
