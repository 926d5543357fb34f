"""IS-DESPOTp: the IS-DESPOT baseline with hand-made bounds (paper Sec. IV; REFERENCE.md 1, 3, 7).

The IS-DESPOT* driving agent (:class:`hyplan.agents.despot.DespotAgent`) with
``L = L_tr`` and the goal heuristic as ``U`` (no network), K = 500 scenarios and a 0.1 s
budget per decision. The method does not need the intention image; it is drawn (~0.2 ms)
for the replay.
"""

from __future__ import annotations

from envs.sim import Simulator
from hyplan.agents.despot import DespotAgent, DespotAgentConfig, hand_made_bounds
from planners.pipeline import PipelineConfig

__all__ = ["isdespotp_config", "make_isdespotp"]


def isdespotp_config() -> DespotAgentConfig:
    """IS-DESPOTp's settings (the agent's defaults, with the image drawn for the replay)."""
    return DespotAgentConfig(pipeline=PipelineConfig(render_image=True))


def make_isdespotp(sim: Simulator) -> DespotAgent:
    """The registry's factory."""
    return DespotAgent("isdespotp", isdespotp_config(), sim.config, bounds=hand_made_bounds)
