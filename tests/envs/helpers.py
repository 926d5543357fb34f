"""Hand-built world states for the env tests."""

from __future__ import annotations

import numpy as np

from envs import Ego, Exo, Phase, Simulator, WorldState, parse_scene_id
from envs.state import AgentKind


def open_road_state(sim: Simulator, speed: float = 0.0, family: str = "S1") -> WorldState:
    """A scene of ``family`` with the pedestrian removed and the ego at the route start."""
    st = sim.reset([parse_scene_id(f"{family}/test/0000")])
    st.exo[:, :, Exo.PRESENT] = 0.0
    st.ego[:, Ego.SPEED] = speed
    return st


def place_pedestrian(
    st: WorldState, x: float, y: float, yaw: float = 0.0, size: float = 0.6, slot: int = 0
) -> WorldState:
    """Put a standing pedestrian box at (x, y)."""
    row = np.zeros(len(Exo))
    row[[Exo.X, Exo.Y, Exo.YAW]] = x, y, yaw
    row[Exo.LENGTH] = row[Exo.WIDTH] = size
    row[Exo.KIND] = AgentKind.PEDESTRIAN
    row[Exo.PRESENT] = 1.0
    row[Exo.PHASE] = Phase.DONE
    st.exo[:, slot] = row
    return st
