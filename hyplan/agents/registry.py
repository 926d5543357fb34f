"""The one registry of agents: name -> factory, read by the CLI, the evaluation and the demo.

A factory takes the evaluation's :class:`envs.Simulator` and returns an
:class:`~hyplan.agents.base.Agent`. Factories are named by ``"module:function"`` (or
``"module:function:argument"``, the factory's first argument bound: HyPlan's variants
share one factory) and imported on first use, so listing the names imports no method (and
no torch), and the registry imports nothing that imports it. Adding a method is one module under
``hyplan/agents/`` and one line here (``docs/adding-an-agent.md``).
"""

from __future__ import annotations

import functools
import importlib
import inspect
from collections.abc import Callable, Mapping

from envs.sim import Simulator
from hyplan.agents.base import Agent

__all__ = [
    "AGENTS",
    "ENTRY_POINT_GROUP",
    "HYPLAN_VARIANT_AGENTS",
    "UnknownAgentError",
    "agent_factory",
    "agent_names",
    "make_agent",
    "plugin_agents",
    "takes_settings",
]

AGENTS: dict[str, str] = {
    "hyplan": "hyplan.agents.hyplan:make_variant:full",
    "hyplan_no_pruning": "hyplan.agents.hyplan:make_variant:no-pruning",
    "hyplan_no_calibration": "hyplan.agents.hyplan:make_variant:no-calibration",
    "hyplan_no_prediction": "hyplan.agents.hyplan:make_variant:no-prediction",
    "hyplan_training_planner": "hyplan.agents.hyplan:make_variant:training-planner",
    "hyplan_settled": "hyplan.agents.hyplan:make_variant:settled",
    "hyplan_minmax": "hyplan.agents.hyplan:make_variant:minmax-confidence",
    "isdespotp": "hyplan.agents.isdespotp:make_isdespotp",
    "navppo": "hyplan.agents.learners:make_navppo",
    "nava2c": "hyplan.agents.learners:make_nava2c",
    "hylear": "hyplan.agents.hylear:make_hylear",
    "hyleap": "hyplan.agents.hyleap:make_hyleap",
    "leader": "hyplan.agents.leader:make_leader",
    "reactive": "hyplan.agents.reactive:ReactiveAgent",
    "oracle": "hyplan.agents.oracle:OracleAgent",
}
"""Every method's factory, in the order the tables list them."""

HYPLAN_VARIANT_AGENTS: dict[str, str] = {
    "full": "hyplan",
    "no-pruning": "hyplan_no_pruning",
    "no-calibration": "hyplan_no_calibration",
    "no-prediction": "hyplan_no_prediction",
    "training-planner": "hyplan_training_planner",
    "settled": "hyplan_settled",
    "minmax-confidence": "hyplan_minmax",
}
"""HyPlan's ablation variants (``--variant``; :data:`hyplan.agents.hyplan.VARIANTS`) and the
registered agent of each."""


class UnknownAgentError(ValueError):
    """An agent name that is not in the registry; the message lists the allowed names."""


ENTRY_POINT_GROUP = "hyplan.agents"
"""Installed packages add agents under this entry-point group, name -> ``module:function``
(``[project.entry-points."hyplan.agents"] my_ppo = "mypkg.agent:make_agent"`` in their
``pyproject.toml``): every ``hyplan`` command then knows ``--agent my_ppo``, in any process
(the evaluation's workers too). A name already in :data:`AGENTS` keeps the built-in one."""


def plugin_agents() -> dict[str, str]:
    """The agents of installed packages (:data:`ENTRY_POINT_GROUP`), name -> target."""
    from importlib.metadata import entry_points

    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)
            if ep.name not in AGENTS}


def agent_names() -> list[str]:
    """The registered names, in table order (then the installed packages' agents)."""
    return [*AGENTS, *plugin_agents()]


def agent_factory(name: str) -> Callable[[Simulator], Agent]:
    """The factory of ``name``; raises :class:`UnknownAgentError` naming the allowed ones."""
    target = AGENTS.get(name) or plugin_agents().get(name)
    if target is None:
        raise UnknownAgentError(
            f"unknown agent {name!r}; allowed: {', '.join(agent_names())}"
        ) from None
    module, attr, *bound = target.split(":", 2)
    factory = getattr(importlib.import_module(module), attr)
    return functools.partial(factory, *bound) if bound else factory


def takes_settings(name: str) -> bool:
    """Whether agent ``name`` takes ``--set`` options: the IS-DESPOT* planners' factories
    (the ones with a search config, and so a trial cap), told by the factory's signature
    without building the agent."""
    return "overrides" in inspect.signature(agent_factory(name)).parameters


def make_agent(name: str, sim: Simulator, overrides: Mapping[str, str] | None = None) -> Agent:
    """A fresh agent ``name`` for ``sim`` (learned ones load their shipped weights).

    ``overrides``: dotted config fields and values (``{"model.lower_bound": "crossing"}``,
    :mod:`hyplan.agents.overrides`) for a factory that takes them (the IS-DESPOT* agents);
    any other factory refuses them by name.
    """
    factory = agent_factory(name)
    if not overrides:
        return factory(sim)
    if not takes_settings(name):
        from hyplan.agents.overrides import OverrideError

        raise OverrideError(f"agent {name!r} takes no --set options")
    return factory(sim, overrides=overrides)  # type: ignore[call-arg]
