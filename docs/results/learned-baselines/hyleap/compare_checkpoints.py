"""Two HyLEAP checkpoints on the same stratified calibration scenes, trial-capped as in the
benchmark run (3 trials per decision, the budget not binding), so the load does not matter:

    .venv/bin/python docs/results/learned-baselines/hyleap/compare_checkpoints.py \
        OLD.pt NEW.pt [LIMIT] [OUT.json]

``LIMIT`` scenes per family (default 3: 27 scenes), episode seed 0, one torch thread.
Prints the crash, goal, timeout and near-miss rates and the mean return of each.
"""

from __future__ import annotations

import json
import sys

import torch

from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents import run_episode, warm_up
from hyplan.agents.hyleap import make_hyleap

CAPPED = {"search.max_trials": "3", "search.time_budget_s": "10.0"}


def main() -> None:
    old, new = sys.argv[1], sys.argv[2]
    limit = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    torch.set_num_threads(1)
    sim = Simulator()
    agents = {name: make_hyleap(sim, CAPPED, path=p) for name, p in (("old", old), ("new", new))}
    pool = scenes(None, "calibration", limit)
    for agent in agents.values():
        warm_up(agent, pool[0], sim)
    rows = []
    for sc in pool:
        for name, agent in agents.items():
            o = run_episode(sim, sc, agent, seed=0)
            rows.append({"checkpoint": name, "scene": sc.scene_id, "crash": o.crash,
                         "goal": o.goal, "near_miss": o.near_miss, "ret": o.ret,
                         "steps": o.steps})  # fmt: skip
    summary = {}
    for name, path in (("old", old), ("new", new)):
        mine = [r for r in rows if r["checkpoint"] == name]
        n = len(mine)
        summary[name] = {
            "path": path, "episodes": n,
            "crash_pct": 100.0 * sum(r["crash"] for r in mine) / n,
            "goal_pct": 100.0 * sum(r["goal"] for r in mine) / n,
            "timeout_pct": 100.0 * sum(not r["crash"] and not r["goal"] for r in mine) / n,
            "near_miss_pct": 100.0 * sum(r["near_miss"] for r in mine) / n,
            "mean_return": sum(r["ret"] for r in mine) / n,
        }  # fmt: skip
    print(json.dumps(summary, indent=1))
    if len(sys.argv) > 4:
        with open(sys.argv[4], "w") as fh:
            json.dump({"limit": limit, "summary": summary, "episodes": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
