"""An episode's outcome from its events, and Table II's per-episode averaging rule.

The one place that says what an episode counts as; the episode loop, the MCAP writer's
summary, the metrics and every training recipe's log call it, so that they cannot disagree.

**The roll-up** (the benchmark's log processing, REFERENCE.md section 1): an episode's
flags are the events seen at any of its steps, then

* a crash is a crash;
* a near miss counts only without a crash (the simulator applies the same rule to each
  step: :func:`envs.sim.counted_near_miss`);
* a goal counts only without a crash (a crash is never a success, even when the goal was
  touched in the same step);
* a timeout counts only without a crash and without a goal;
* off-road is kept as seen.

:attr:`Outcome.label` names the outcome with that precedence: crash, goal, timeout,
off-road, else "other" (an episode cut short by a step limit).

**Per-episode means** of the execution time and of Table II's planning-effort figures
(PT, NNET, BNN, PTN, PTD, OBF) are taken over the decisions with a pedestrian visible (the
reference plans only then: the figures describe planning among pedestrians). An episode in
which no pedestrian was ever visible has no such decision, and so no value (NaN): it is
left out of the method's mean rather than counted with a mean over decisions of another
kind (the cheap, pedestrian-free ones), which would mix two quantities in one column.

Pure Python and numpy: the viewer imports :mod:`hyplan.recording`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["FLAG_NAMES", "Outcome", "roll_up", "roll_up_events", "visible_mean"]

FLAG_NAMES: tuple[str, ...] = ("crash", "near_miss", "goal", "timeout", "off_road")
"""The outcome flags, in the simulator's event order."""


@dataclass(frozen=True)
class Outcome:
    """An episode's counted flags (see the module docstring for the rule)."""

    crash: bool
    near_miss: bool
    goal: bool
    timeout: bool
    off_road: bool

    @property
    def label(self) -> str:
        """``crash``, ``goal``, ``timeout``, ``off_road`` or ``other``."""
        for name in ("crash", "goal", "timeout", "off_road"):
            if getattr(self, name):
                return name
        return "other"

    @property
    def fail(self) -> bool:
        """A crash or a near miss (the paper's unsafe episodes)."""
        return self.crash or self.near_miss

    def as_dict(self) -> dict[str, bool]:
        return asdict(self)


def roll_up(crash: Any = False, near_miss: Any = False, goal: Any = False,
            timeout: Any = False, off_road: Any = False) -> Outcome:
    """The counted outcome of an episode whose steps saw these events (any step)."""
    crash = bool(crash)
    goal = bool(goal) and not crash
    return Outcome(
        crash=crash,
        near_miss=bool(near_miss) and not crash,
        goal=goal,
        timeout=bool(timeout) and not crash and not goal,
        off_road=bool(off_road),
    )


def roll_up_events(events: Mapping[str, Any]) -> Outcome:
    """:func:`roll_up` of ``{flag: bool or per-step array}`` (a missing flag is False)."""
    return roll_up(**{k: bool(np.any(events[k])) for k in FLAG_NAMES if k in events})


def visible_mean(values: Any, visible: Any) -> float:
    """The per-episode mean of ``values`` over the decisions with a pedestrian visible
    (``visible``, one bool per decision; non-finite values skipped); NaN when there is none
    (see the module docstring)."""
    v = np.asarray(values, dtype=np.float64)
    seen = np.asarray(visible, dtype=bool)
    if v.shape != seen.shape:
        raise ValueError(f"{v.shape[0] if v.ndim else 0} values for "
                         f"{seen.shape[0] if seen.ndim else 0} decisions")
    keep = v[seen & np.isfinite(v)]
    return float(keep.mean()) if keep.size else math.nan
