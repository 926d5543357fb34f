"""Why a planner's search stops, on the decisions ``hyplan bench hyplan`` times.

IS-DESPOTp, the full HyPlan and HyPlan with the reference's min-max confidence drive the
four S6 bench scenes (one torch thread, wall-clock budgets: run it on an idle machine);
over the decisions with an observed pedestrian each prints the count, the median
decision time and the share of each ``stats["stop_reason"]``. From the repo root:

    .venv/bin/python docs/results/hyplan-deployment/stop_reasons.py

Output of the session-10 run: ``stop_reasons.txt`` beside this file.
"""

from __future__ import annotations

import collections

import numpy as np
import torch

from envs import Simulator, parse_scene_id
from hyplan.agents import make_agent
from hyplan.agents.loop import run_episode
from hyplan.bench.decisions import DEFAULT_HYPLAN_BENCH_SCENES


def main() -> None:
    torch.set_num_threads(1)
    sim = Simulator()
    for name in ("isdespotp", "hyplan", "hyplan_minmax"):
        agent = make_agent(name, sim)
        reasons: collections.Counter[str] = collections.Counter()
        ms: list[float] = []
        for sid in DEFAULT_HYPLAN_BENCH_SCENES:
            recs: list[dict] = []
            run_episode(sim, parse_scene_id(sid), agent,
                        on_step=lambda rec, dec, r=recs: r.append(dec.info), seed=0)  # fmt: skip
            for rec in recs:
                paths, stats = rec.get("exo_paths"), rec.get("stats")
                if stats and paths is not None and np.isfinite(paths).any():
                    reasons[stats["stop_reason"]] += 1
                    ms.append(float(rec["decision_ms"]))
        n = sum(reasons.values())
        shares = {k: f"{100 * v / n:.0f}%" for k, v in reasons.most_common()}
        print(name, n, "median ms", round(float(np.median(ms)), 1), shares, flush=True)


if __name__ == "__main__":
    main()
