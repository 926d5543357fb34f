"""The privileged oracle: exact look-ahead on the true world, the benchmark's floor.

It sees every pedestrian's future exactly (it rolls the deterministic simulator forward
from ``obs.world``, which only the episode loop provides) and brakes only as much as
needed; its crashes are the ones no method could avoid. It takes corners within the grip
limit (:func:`hyplan.agents.reactive.curve_action`), as the reference's planners do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.actions import Action
from envs.control import pure_pursuit
from envs.scenarios import Scene
from envs.sim import Simulator
from envs.state import WorldState
from hyplan.agents.base import AgentObservation, Decision
from hyplan.agents.reactive import curve_action

__all__ = ["OracleAgent", "OracleConfig"]


@dataclass(frozen=True)
class OracleConfig:
    horizon_decisions: int = 40
    brake_mps2: float = 5.556  # planning deceleration for corners
    grip_fraction: float = 0.8  # share of the grip limit to take corners with


class OracleAgent:
    """Exact look-ahead: the most aggressive action that still has a safe future.

    For each first action (accelerate, maintain, decelerate) it rolls the true world
    forward under three continuations (always decelerate, maintain, accelerate; steering by
    pure pursuit) and picks the fastest first action for which some continuation has
    neither crash nor near miss; failing that, one without a crash; failing that, it
    brakes. The nine rollouts run as one batch of the simulator. First actions faster than
    the route's curvature ahead allows (:func:`~hyplan.agents.reactive.curve_action`) are
    taken only when no slower one is safe.
    """

    name = "oracle"
    action_rule = "rule on the true future (no search)"

    def __init__(self, sim: Simulator, config: OracleConfig | None = None) -> None:
        self.sim = sim
        self.config = config or OracleConfig()
        self._first = np.repeat([Action.ACCELERATE, Action.MAINTAIN, Action.DECELERATE], 3)
        self._cont = np.tile([Action.DECELERATE, Action.MAINTAIN, Action.ACCELERATE], 3)

    def reset(self, scene: Scene | None = None, seed: int | None = None) -> None:
        pass  # no state between decisions

    def act(self, obs: AgentObservation) -> Decision:
        if obs.world is None:
            raise ValueError("the oracle is privileged: it needs obs.world (the episode loop's)")
        state = obs.world
        steer = pure_pursuit(state.ego, state.route, self.sim.config.ego)
        return Decision(self.choose(state.take(0)), float(steer[0]))

    def choose(self, one: WorldState) -> int:
        """The first action for a single-scene state (see the class docstring)."""
        sim = self.sim
        roll = one.repeat(len(self._first))
        crash = np.zeros(len(self._first), bool)
        near = np.zeros(len(self._first), bool)
        for t in range(self.config.horizon_decisions):
            if roll.done.all():
                break
            a = self._first if t == 0 else self._cont
            res = sim.step(
                roll, a, pure_pursuit(roll.ego, roll.route, sim.config.ego), validate=False
            )
            crash |= res.events["crash"] | res.events["off_road"]
            near |= res.events["near_miss"]
            roll = res.state
        safe = (~crash & ~near).reshape(3, 3).any(axis=1)
        no_crash = (~crash).reshape(3, 3).any(axis=1)
        cfg = self.config
        curve = curve_action(sim, one.ego, one.route, cfg.brake_mps2, cfg.grip_fraction)[0]
        within = self._first[::3] <= curve  # first actions the curvature ahead allows
        for ok in (safe & within, safe, no_crash & within, no_crash):
            if ok.any():
                return int(self._first[3 * int(np.argmax(ok))])
        return int(Action.DECELERATE)
