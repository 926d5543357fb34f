"""Crash / goal rate of the trained HyLEAP against untrained ones on calibration scenes.

Usage: ``.venv/bin/python docs/results/learned-baselines/hyleap/eval_hyleap.py LIMIT OUT.json``

``envs.scenes(None, "calibration", LIMIT)`` (a stratified sample: LIMIT scenes per family,
nine families); each scene is driven by every variant in turn (so that the machine's load
falls on all of them alike), with HyLEAP's deployment settings (K = 100, 0.1 s budget or
5 root trials, argmax of the root Q lower bounds), episode seed 0, one torch thread:

* ``trained``: ``hyplan/checkpoints/hyleap.pt`` (:func:`hyplan.agents.hyleap.make_hyleap`);
* ``untrained``: a freshly initialised network (``torch.manual_seed(0)``);
* ``navppo-init``: the NavPPO weights the training started from (``navppo.pt``).
"""

from __future__ import annotations

import json
import sys
import time

import torch

from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents import run_episode, warm_up
from hyplan.agents.hyleap import HyLEAPAgent, hyleap_config, make_hyleap
from hyplan.agents.learners import load_network
from hyplan.models.navppo import NavPPO


def main() -> None:
    limit, out_path = int(sys.argv[1]), sys.argv[2]
    torch.set_num_threads(1)
    sim = Simulator()
    torch.manual_seed(0)
    fresh = NavPPO()
    fresh.eval()
    agents = {
        "trained": make_hyleap(sim),
        "untrained": HyLEAPAgent(fresh, hyleap_config(), sim.config),
        "navppo-init": HyLEAPAgent(load_network("navppo"), hyleap_config(), sim.config),
    }
    pool = scenes(None, "calibration", limit)
    rows = []
    for agent in agents.values():
        warm_up(agent, pool[0], sim)
    for sc in pool:
        for name, agent in agents.items():
            t0 = time.perf_counter()
            o = run_episode(sim, sc, agent, seed=0)
            rows.append({"variant": name, "scene": sc.scene_id, "crash": o.crash, "goal": o.goal,
                         "near_miss": o.near_miss, "steps": o.steps, "ret": o.ret,
                         "fallbacks": o.fallbacks, "PTN": o.effort.get("PTN"),
                         "PT": o.effort.get("PT"), "wall_s": time.perf_counter() - t0})  # fmt: skip
            print(json.dumps(rows[-1]), flush=True)
    summary = {}
    for name in agents:
        mine = [r for r in rows if r["variant"] == name]
        n = len(mine)
        summary[name] = {
            "episodes": n,
            "crash_pct": 100.0 * sum(r["crash"] for r in mine) / n,
            "goal_pct": 100.0 * sum(r["goal"] for r in mine) / n,
            "near_miss_pct": 100.0 * sum(r["near_miss"] for r in mine) / n,
            "mean_return": sum(r["ret"] for r in mine) / n,
            "mean_ptn": sum(r["PTN"] or 0.0 for r in mine) / n,
        }
    with open(out_path, "w") as fh:
        json.dump({"limit": limit, "scenes": [s.scene_id for s in pool], "summary": summary,
                   "episodes": rows}, fh, indent=1)  # fmt: skip
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
