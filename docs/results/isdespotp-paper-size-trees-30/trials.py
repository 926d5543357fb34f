"""IS-DESPOTp with a fixed trial cap (and a budget that does not bind) on S5 and S6.

    .venv/bin/python docs/results/isdespotp-paper-size-trees-30/trials.py 1 5 20 50

prints, per trial cap, the crashes in the 60 test scenes (30 per family, evenly spread).
With a trial cap the runs are deterministic (the same action sequences on every machine).
"""

import sys
from dataclasses import replace

from envs import Simulator, scenes
from hyplan.agents import run_episode
from hyplan.agents.despot import DespotAgent, DespotAgentConfig
from planners.search import DespotConfig


def crashes(max_trials: int) -> tuple[int, float]:
    search = DespotConfig(num_scenarios=500, max_trials=max_trials, time_budget_s=30.0)
    agent = DespotAgent("isdespotp", replace(DespotAgentConfig(), search=search))
    sim = Simulator()
    n, bnn = 0, []
    for sc in scenes(["S5", "S6"], "test", 30):
        steps = []
        out = run_episode(sim, sc, agent, on_step=lambda rec, dec, s=steps: s.append(dec))
        n += int(out.crash)
        bnn += [float(d.planner.stats["BNN"]) for d in steps if d.planner is not None]
    return n, sum(bnn) / max(len(bnn), 1)


if __name__ == "__main__":
    for t in map(int, sys.argv[1:]):
        n, bnn = crashes(t)
        print(f"max_trials {t:3d}: {n} crashes in 60 episodes, mean BNN {bnn:.0f}", flush=True)
