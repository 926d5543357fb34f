"""Greedy HyLEAR against NavPPO's shipped checkpoint and always-accelerate on stratified
calibration scenes (docs/baselines/hylear.md), from the repository root:

    .venv/bin/python docs/results/learned-baselines/hylear/accept.py [CHECKPOINT] [LIMIT] [OUT]

``LIMIT`` scenes per benchmark family (default 3: 27 scenes), one torch thread, the
evaluation (hybrid) reward; ``ret_ref`` is the return under the training reward
(reference). The sampled HyLEAR row is a diagnostic (HyLEAR drives greedily at test).
Writes ``accept.jsonl`` (one row per method and episode) and prints a table. With ``OUT``
(a file name in this folder), only the two HyLEAR rows run and their rows go to ``OUT``
(a later checkpoint against the same scenes; the other rows do not change).
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

from envs.config import RewardConfig
from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents.hylear import HyLEARAgent, load_hylear_actor
from hyplan.agents.learners import LearnerAgent, load_network
from hyplan.analysis.acceptance import ConstantActionAgent, measure_episodes

HERE = Path(__file__).resolve().parent


def main() -> None:
    torch.set_num_threads(1)
    ckpt = sys.argv[1] if len(sys.argv) > 1 and sys.argv[1] else None
    limit = int(sys.argv[2]) if len(sys.argv) > 2 and sys.argv[2] else 3
    out = sys.argv[3] if len(sys.argv) > 3 else None
    sim = Simulator()
    pool = scenes(None, "calibration", limit)
    agents = {
        "hylear (greedy)": HyLEARAgent(load_hylear_actor(ckpt), sim.config),
        # a diagnostic only: HyLEAR is evaluated greedily (REFERENCE.md 7)
        "hylear (sampled, diagnostic)": LearnerAgent(load_hylear_actor(ckpt), "hylear",
                                                     sim.config),
        "navppo (sampled, as evaluated)": LearnerAgent(load_network("navppo"), "navppo",
                                                       sim.config),
        "navppo (greedy)": LearnerAgent(load_network("navppo"), "navppo", sim.config,
                                        sample=False),
        "always accelerate": ConstantActionAgent(sim),
    }  # fmt: skip
    if out is not None:
        agents = {k: v for k, v in agents.items() if k.startswith("hylear")}
    rows = []
    print(f"{len(pool)} calibration scenes ({limit} per family), checkpoint {ckpt or 'shipped'}")
    print("| method | crash % | near miss % | goal % | return (hybrid) | return (reference) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, agent in agents.items():
        ms = measure_episodes(agent, pool, sim, g_reward=RewardConfig.reference())
        for m in ms:
            rows.append({"method": name, "scene_id": m.scene_id, "crash": m.crash,
                         "near_miss": m.near_miss, "goal": m.goal, "ret": m.ret,
                         "ret_ref": m.ret_g, "steps": len(m.returns)})  # fmt: skip

        def pct(key: str, ms=ms) -> float:
            return 100.0 * float(np.mean([getattr(m, key) for m in ms]))

        print(f"| {name} | {pct('crash'):.1f} | {pct('near_miss'):.1f} | {pct('goal'):.1f} | "
              f"{np.mean([m.ret for m in ms]):.3f} | {np.mean([m.ret_g for m in ms]):.3f} |",
              flush=True)  # fmt: skip
    with (HERE / (out or "accept.jsonl")).open("w") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
