"""LEADER vs IS-DESPOTp on stratified calibration scenes, the same trial-capped search.

Run from the repository root: ``.venv/bin/python docs/results/learned-baselines/leader/
compare_isdespotp.py [LIMIT_PER_FAMILY] > compare.json``. Both agents: K = 100, D = 20,
50 trials per decision (the budget of 5 s never binds), seed 0; LEADER with the shipped
weights (no exploration noise).
"""

from __future__ import annotations

import json
import sys
import time

import torch

from envs import scenes
from envs.sim import Simulator
from hyplan.agents.isdespotp import make_isdespotp
from hyplan.agents.leader import make_leader
from hyplan.agents.loop import run_episode

SETTINGS = {
    "search.num_scenarios": "100", "search.max_depth": "20", "search.max_trials": "50",
    "search.time_budget_s": "5",
}  # fmt: skip


def main() -> None:
    torch.set_num_threads(1)
    limit = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    pool = scenes(None, "calibration", limit)
    sim = Simulator()
    rows = []
    for name, make in (("isdespotp", make_isdespotp), ("leader", make_leader)):
        agent = make(sim, SETTINGS)
        for sc in pool:
            t0 = time.perf_counter()
            reasons: list[str] = []
            out = run_episode(sim, sc, agent, on_step=lambda rec, dec, r=reasons: r.append(
                dec.fallback or ""
            ))  # fmt: skip
            rows.append({
                "method": name, "scene": sc.scene_id, "crash": out.crash, "goal": out.goal,
                "near_miss": out.near_miss, "ttg_s": out.ttg_s, "steps": out.steps,
                "ret": out.ret, "fallbacks": out.fallbacks,
                "fallback_reasons": sorted({r.split(";")[0] for r in reasons if r}),
                "wall_s": time.perf_counter() - t0,
                "effort": out.effort,
            })  # fmt: skip
            print(json.dumps(rows[-1]), file=sys.stderr)
    summary = {}
    for name in ("isdespotp", "leader"):
        r = [x for x in rows if x["method"] == name]
        summary[name] = {
            "episodes": len(r),
            "crash_pct": 100.0 * sum(x["crash"] for x in r) / len(r),
            "goal_pct": 100.0 * sum(x["goal"] for x in r) / len(r),
            "near_miss_pct": 100.0 * sum(x["near_miss"] for x in r) / len(r),
            "mean_return": sum(x["ret"] for x in r) / len(r),
            "fallbacks": sum(x["fallbacks"] for x in r),
        }
    print(json.dumps({"settings": SETTINGS, "limit_per_family": limit, "summary": summary,
                      "episodes": rows}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
