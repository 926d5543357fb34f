"""IS-DESPOTp with a fixed trial cap (and a budget that does not bind) on S5 and S6.

    .venv/bin/python docs/results/isdespotp-paper-size-trees-30/trials.py 1 5 20 50

prints, per trial cap, the crashes in the 60 test scenes (30 per family, evenly spread).
With a trial cap the runs are deterministic (the same action sequences on every machine).
"""

import sys
from dataclasses import replace

from envs import scenes
from planners.despot import DespotConfig
from planners.isdespotp import IsDespotPAgent, IsDespotPConfig, run_episode


def crashes(max_trials: int) -> tuple[int, float]:
    search = DespotConfig(num_scenarios=500, max_trials=max_trials, time_budget_s=30.0)
    agent = IsDespotPAgent(replace(IsDespotPConfig(), search=search))
    n, bnn = 0, []
    for sc in scenes(["S5", "S6"], "test", 30):
        run = run_episode(sc, agent)
        n += int(run.outcome.crash)
        bnn += [float(r["stats"]["bnn"]) for r in run.records if isinstance(r.get("stats"), dict)]
    return n, sum(bnn) / max(len(bnn), 1)


if __name__ == "__main__":
    for t in map(int, sys.argv[1:]):
        n, bnn = crashes(t)
        print(f"max_trials {t:3d}: {n} crashes in 60 episodes, mean BNN {bnn:.0f}", flush=True)
