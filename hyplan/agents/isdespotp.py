"""IS-DESPOTp: the IS-DESPOT baseline with hand-made bounds (paper Sec. IV; REFERENCE.md 1, 3, 7).

The IS-DESPOT* driving agent (:class:`hyplan.agents.despot.DespotAgent`) with
``L = L_tr`` and the goal heuristic as ``U`` (no network), K = 500 scenarios and a 0.1 s
budget per decision. The method does not need the intention image; it is drawn (~0.2 ms)
for the replay.
"""

from __future__ import annotations

from collections.abc import Mapping

from envs.sim import Simulator
from hyplan.agents.despot import DespotAgent, DespotAgentConfig, hand_made_bounds
from hyplan.agents.overrides import apply_overrides
from planners.pipeline import PipelineConfig

__all__ = ["isdespotp_config", "make_isdespotp"]


def isdespotp_config() -> DespotAgentConfig:
    """IS-DESPOTp's settings (the agent's defaults, with the image drawn for the replay)."""
    return DespotAgentConfig(pipeline=PipelineConfig(render_image=True))


def make_isdespotp(sim: Simulator, overrides: Mapping[str, str] | None = None) -> DespotAgent:
    """The registry's factory; ``overrides`` set fields of :func:`isdespotp_config`
    (``{"model.lower_bound": "crossing"}``, :func:`hyplan.agents.overrides.apply_overrides`)."""
    cfg = apply_overrides(isdespotp_config(), overrides)
    return DespotAgent("isdespotp", cfg, sim.config, bounds=hand_made_bounds)
