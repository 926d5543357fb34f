"""Does the planner's pi concentrate on the argmax where the root Q values differ by more
than their scenario-sampling error (issue 9, "pi")? IS-DESPOTp on 2 stratified test scenes
per scenario; per decision the best action's lead over the runner-up in standard errors,
z = (Q_L(best) - Q_L(second)) / SE(second), and pi's mass on the best action.

    python docs/results/simulator-fidelity/pi_concentration.py  # writes pi_concentration.json
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from envs import Simulator, scenes
from hyplan.agents import make_agent, run_episode


def main() -> None:
    sim = Simulator()
    agent = make_agent("isdespotp", sim)
    rows: list[tuple[float, float, float]] = []
    plan = agent.plan  # type: ignore[attr-defined]

    def spy(obs, bounds=None):
        acc, steer, rec = plan(obs, bounds)
        q, se, pi = rec.get("q_lower"), rec.get("q_std_error"), rec.get("pi")
        if q is not None and se is not None:
            q, se, pi = np.asarray(q), np.asarray(se), np.asarray(pi)
            order = np.argsort(-q)
            best, second = order[0], order[1]
            lead = q[best] - q[second]
            z = lead / se[second] if se[second] > 0 else np.inf
            rows.append((float(z), float(pi[best]), float(lead)))
        return acc, steer, rec

    agent.plan = spy  # type: ignore[attr-defined]
    for sc in scenes(None, "test", 2, seed=0):
        run_episode(sim, sc, agent)
    z = np.array([r[0] for r in rows])
    mass = np.array([r[1] for r in rows])
    out: dict[str, object] = {"decisions": len(rows)}
    for name, sel in (
        ("z > 2", z > 2), ("1 < z <= 2", (z > 1) & (z <= 2)), ("z <= 1", z <= 1),
    ):  # fmt: skip
        m = mass[sel]
        out[name] = {
            "decisions": int(sel.sum()),
            "median pi(best)": float(np.median(m)) if m.size else None,
            "share pi(best) > 0.9": float((m > 0.9).mean()) if m.size else None,
            "mean pi(best)": float(m.mean()) if m.size else None,
        }
    text = json.dumps(out, indent=1)
    print(text)
    (Path(__file__).parent / "pi_concentration.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
