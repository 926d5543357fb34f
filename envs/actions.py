"""The one action enum of the project (DESIGN.md, "Actions").

Every package imports the discrete speed action from here, so the planner, the learners
and the environment can never disagree on what index 0 means (a bug of the reference code,
REFERENCE.md section 8).
"""

from __future__ import annotations

from enum import IntEnum


class Action(IntEnum):
    """Discrete longitudinal action of the ego car, applied for one 0.25 s decision."""

    DECELERATE = 0
    MAINTAIN = 1
    ACCELERATE = 2


NUM_ACTIONS: int = len(Action)
