"""World state as a struct of arrays with named columns (DESIGN.md, "World state as arrays").

Shapes: ``[B]`` per scene for the ego, ``[B, N]`` for exo agents, ``[B, M]`` for static
obstacles. ``B`` is the number of scenes in the env or the number of scenario particles in
the planner; the same kernels serve both. Column indices are ``IntEnum`` members, never bare
numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from enum import IntEnum

import numpy as np


class Ego(IntEnum):
    """Columns of the ego array ``[B, len(Ego)]``; (X, Y) is the footprint centre."""

    X = 0  # m
    Y = 1  # m
    YAW = 2  # rad, counter-clockwise from +x
    SPEED = 3  # m/s, >= 0
    STEER = 4  # rad, last applied steering angle
    S = 5  # m, distance travelled since the start


class Exo(IntEnum):
    """Columns of the exo array ``[B, N, len(Exo)]``.

    An exo agent first moves with its *pre* velocity (zero for a waiting pedestrian, the
    walk towards the ego in S6, the drive of an incoming car) until the route gap between
    it and the ego falls below TRIGGER_GAP, then crosses along (CROSS_DX, CROSS_DY) at
    CROSS_SPEED for CROSS_LEFT metres and stops.
    """

    X = 0  # m
    Y = 1  # m
    YAW = 2  # rad, heading of the box
    SPEED = 3  # m/s, current
    VX = 4  # m/s, current
    VY = 5  # m/s, current
    LENGTH = 6  # m
    WIDTH = 7  # m
    KIND = 8  # AgentKind
    PRESENT = 9  # 1.0 if the slot holds an agent
    PHASE = 10  # Phase
    ALONG = 11  # m, the agent's position along the ego's route (for the trigger)
    TRIGGER_GAP = 12  # m, crossing distance: start crossing when ALONG - ego S < this
    PRE_DX = 13  # unit direction of the pre-trigger motion
    PRE_DY = 14
    PRE_SPEED = 15  # m/s
    CROSS_DX = 16  # unit direction of the crossing
    CROSS_DY = 17
    CROSS_SPEED = 18  # m/s
    CROSS_LEFT = 19  # m still to walk in the crossing


class Box(IntEnum):
    """Columns of an oriented rectangle ``[..., len(Box)]``."""

    X = 0  # m, centre
    Y = 1
    YAW = 2  # rad
    LENGTH = 3  # m, along the heading
    WIDTH = 4  # m


class AgentKind(IntEnum):
    PEDESTRIAN = 0
    CAR = 1


class Phase(IntEnum):
    PRE = 0  # waiting, walking towards the ego (S6) or driving (cars)
    CROSS = 1
    DONE = 2  # reached the far sidewalk; stands still


DYNAMIC_FIELDS: tuple[str, ...] = ("ego", "exo", "time_s", "done")
STATIC_FIELDS: tuple[str, ...] = (
    "obstacles",
    "obstacle_present",
    "roads",
    "road_present",
    "goal",
    "route",
    "layout_id",
)


@dataclass
class WorldState:
    """Everything the simulator needs to step ``B`` scenes.

    Attributes:
        ego: ``[B, len(Ego)]``.
        exo: ``[B, N, len(Exo)]``; absent slots have PRESENT = 0.
        obstacles: ``[B, M, len(Box)]`` static occluding obstacles (parked cars, buildings).
        obstacle_present: ``[B, M]`` bool.
        roads: ``[B, R, len(Box)]`` drivable rectangles; leaving all of them is off-road.
        road_present: ``[B, R]`` bool.
        goal: ``[B, 2]`` m.
        route: ``[B, P, 2]`` m, the ego's reference centre line, padded with its last point.
        time_s: ``[B]``.
        done: ``[B]`` bool; a done scene is frozen by ``step``.
        layout_id: ``[B]`` int, the index of the scene's static layout (scenario family).

    Static fields may have batch dimension 1 and are then shared by all ``B`` scenes (the
    planner's particles of one scene); ``take``/``repeat`` keep such fields as they are.
    """

    ego: np.ndarray
    exo: np.ndarray
    obstacles: np.ndarray
    obstacle_present: np.ndarray
    roads: np.ndarray
    road_present: np.ndarray
    goal: np.ndarray
    route: np.ndarray
    time_s: np.ndarray
    done: np.ndarray
    layout_id: np.ndarray

    @property
    def batch_size(self) -> int:
        return int(self.ego.shape[0])

    def copy(self) -> WorldState:
        return replace(self, **{f.name: getattr(self, f.name).copy() for f in fields(self)})

    def advance(self) -> WorldState:
        """A successor sharing the static fields (``STATIC_FIELDS``) with this state.

        The simulator changes only the dynamic fields in a step, so they alone are copied;
        static arrays are never written in place once a state exists.
        """
        return replace(self, **{n: getattr(self, n).copy() for n in DYNAMIC_FIELDS})

    def particles(self, k: int) -> WorldState:
        """Scene 0 as ``k`` scenario particles: dynamic fields repeated, static ones shared
        with batch dimension 1 (the kernels broadcast them)."""
        one = self.take(0)
        return replace(one, **{n: np.repeat(getattr(one, n), k, axis=0) for n in DYNAMIC_FIELDS})

    def take(self, index: np.ndarray | slice | int) -> WorldState:
        """Scenes ``index`` of the batch (fancy indexing copies; the batch axis is kept)."""
        if isinstance(index, int | np.integer):
            index = np.array([index])
        return replace(
            self,
            **{
                f.name: getattr(self, f.name)
                if self._shared(f.name)
                else getattr(self, f.name)[index]
                for f in fields(self)
            },
        )

    def repeat(self, n: int) -> WorldState:
        """Each scene repeated ``n`` times along the batch axis (``[B*n]``, scene-major)."""
        return replace(
            self,
            **{
                f.name: getattr(self, f.name)
                if self._shared(f.name)
                else np.repeat(getattr(self, f.name), n, axis=0)
                for f in fields(self)
            },
        )

    def _shared(self, name: str) -> bool:
        """Whether static field ``name`` is shared by all scenes (batch dimension 1)."""
        return name in STATIC_FIELDS and self.batch_size > 1 and getattr(self, name).shape[0] == 1

    @staticmethod
    def concatenate(states: list[WorldState]) -> WorldState:
        return WorldState(
            **{
                f.name: np.concatenate([getattr(s, f.name) for s in states], axis=0)
                for f in fields(WorldState)
            }
        )
