"""Diagnose one IS-DESPOTp decision: run the episode up to time T, take the driving model
of the last decision, sample 500 scenarios and roll each first action, then MAINTAIN, for
10 decisions in the model (mean discounted return, share of scenarios that end with a
crash-sized penalty).

    python docs/results/simulator-fidelity/diagnose_crash.py S1/test/0764 5.0
"""

from __future__ import annotations

import contextlib
import sys

import numpy as np

import planners.driving.model as dm
from envs import Action, Ego, Exo, Simulator, parse_scene_id
from hyplan.agents import make_agent, run_episode


class _Stop(Exception):
    pass


def main(scene_id: str, t_stop: float) -> None:
    sim = Simulator()
    agent = make_agent("isdespotp", sim)
    captured: dict[str, dm.DrivingModel] = {}
    original = dm.DrivingModel.__init__

    def init(self: dm.DrivingModel, *args: object, **kwargs: object) -> None:
        original(self, *args, **kwargs)  # type: ignore[arg-type]
        captured["model"] = self

    def look(rec: object, dec: object) -> None:
        if rec.t_s >= t_stop - 1e-6:  # type: ignore[attr-defined]
            raise _Stop

    dm.DrivingModel.__init__ = init  # type: ignore[method-assign]
    with contextlib.suppress(_Stop):
        run_episode(sim, parse_scene_id(scene_id), agent, on_step=look)
    dm.DrivingModel.__init__ = original  # type: ignore[method-assign]
    model = captured["model"]
    rng = np.random.default_rng(0)
    states = model.sample_scenarios(500, rng).states
    exo = model.layout.exo_view(states)
    print("root ego x, y, v:", model.world.ego[[Ego.X, Ego.Y, Ego.SPEED]])
    print("phases (PRE, CROSS, DONE):", np.unique(exo[:, 0, Exo.PHASE], return_counts=True))
    print("pedestrian speed, mean over scenarios:", exo[:, 0, Exo.SPEED].mean())
    heading = np.degrees(states[:, model.layout.goal_heading][:, 0])
    print("goal heading [deg], 5/25/50/75/95 %:", np.percentile(heading, [5, 25, 50, 75, 95]))
    for first in (Action.MAINTAIN, Action.DECELERATE, Action.ACCELERATE):
        s = states.copy()
        alive = np.ones(len(s), bool)
        ret = np.zeros(len(s))
        crash = np.zeros(len(s), bool)
        for d in range(10):
            acts = np.full(len(s), int(first if d == 0 else Action.MAINTAIN))
            out = model.step(s, acts, rng.random((len(s), model.num_random)), d)
            ret += np.where(alive, 0.98**d * out.rewards, 0.0)
            crash |= alive & out.terminal & (out.rewards < -0.5)
            alive &= ~out.terminal
            s = out.next_states
        print(f"{first.name} then MAINTAIN: mean return {ret.mean():.3f}, crash {crash.mean():.2f}")


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]))
