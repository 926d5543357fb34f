"""``hyplan bench hyplan``: HyPlan's decision time against IS-DESPOTp's, by component.

Both agents drive the same test scenes in one run (one torch thread); every decision with
an observed pedestrian counts. Per agent: the median and mean decision time, and the mean
time of each component: exo prediction, costmap + hybrid A* (path), the root intention
image, the belief update, the node images (render; HyPlan only), the other node inputs,
the network (NNET), the search itself (PT minus the bound callbacks), and the rest.
The ratio of the medians is the paper's speed claim (HyPlan 0.64 x IS-DESPOTp's PT);
``hyplan_settled`` is the full planner with the settled-root stopping rule (ours),
``hyplan_minmax`` the full planner with the reference code's min-max confidence mapping.
``hyplan bench hyplan --agents a,b,...`` times any registered agents the same way (the
first is the ratios' reference), e.g. every planner of the benchmark side by side.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["DEFAULT_HYPLAN_BENCH_SCENES", "bench_hyplan"]

DEFAULT_HYPLAN_BENCH_SCENES: tuple[str, ...] = (
    "S6/test/0100", "S6/test/0500", "S6/test/0848", "S6/test/1100",
)  # fmt: skip


def _components(rec: dict[str, Any]) -> dict[str, float]:
    p = rec.get("perception_ms") or {}
    stats = rec.get("stats") or {}
    crit = rec.get("critic_ms") or {}
    pt = float(stats.get("pt_ms", 0.0))
    bounds = float(stats.get("bounds_ms", 0.0))
    out = {
        "predict": float(p.get("predict", 0.0)),
        "path": float(p.get("path", 0.0)) + float(p.get("costmap", 0.0)),
        "image": float(p.get("image", 0.0)),
        "belief": float(rec.get("belief_ms", 0.0)),
        "render": float(crit.get("render", 0.0)),
        "inputs": float(crit.get("inputs", 0.0)),
        "network": float(crit.get("network", 0.0)),
        "search": pt - bounds,
        "bounds_other": bounds - sum(float(crit.get(k, 0.0)) for k in ("render", "inputs",
                                                                       "network")),
    }  # fmt: skip
    out["other"] = float(rec["decision_ms"]) - sum(out.values())
    return out


def bench_hyplan(
    scenes: tuple[str, ...] = DEFAULT_HYPLAN_BENCH_SCENES,
    agents: tuple[str, ...] = ("isdespotp", "hyplan", "hyplan_settled", "hyplan_minmax"),
    max_decisions: int = 400,
) -> dict[str, float]:
    """Drive each agent over ``scenes`` (through the one episode loop) and time it.

    Returns a flat dict: ``<agent>_decision_ms_p50`` / ``_mean``, ``<agent>_<component>_ms``
    (means), ``<agent>_bnn_mean``, ``<agent>_render_ms_per_node``, ``<agent>_decisions``
    ``<agent>_ratio_p50`` for every agent after the first (its median over the first's)
    and, where ``hyplan`` is timed after the first, ``ratio_p50``: its ratio (the paper's
    claim).
    """
    import torch

    from envs import Simulator, parse_scene_id
    from hyplan.agents import make_agent
    from hyplan.agents.loop import run_episode

    torch.set_num_threads(1)
    sim = Simulator()
    out: dict[str, float] = {}
    medians = []
    for name in agents:
        agent = make_agent(name, sim)
        rows: list[dict[str, Any]] = []
        for sid in scenes:
            recs: list[dict[str, Any]] = []
            run_episode(sim, parse_scene_id(sid), agent,
                        on_step=lambda rec, dec, r=recs: r.append(dec.info), seed=0)  # fmt: skip
            for rec in recs:
                paths = rec.get("exo_paths")
                if rec.get("stats") and paths is not None and np.isfinite(paths).any():
                    rows.append(rec)
            if len(rows) >= max_decisions:
                break
        dec = np.array([float(r["decision_ms"]) for r in rows])
        comps = [_components(r) for r in rows]
        out[f"{name}_decisions"] = float(len(rows))
        out[f"{name}_decision_ms_p50"] = float(np.median(dec)) if dec.size else float("nan")
        out[f"{name}_decision_ms_mean"] = float(dec.mean()) if dec.size else float("nan")
        for k in comps[0] if comps else ():
            out[f"{name}_{k}_ms"] = float(np.mean([c[k] for c in comps]))
        out[f"{name}_bnn_mean"] = float(np.mean([r["stats"]["bnn"] for r in rows]))
        rendered = sum(float((r.get("critic_ms") or {}).get("rendered", 0.0)) for r in rows)
        if rendered:
            out[f"{name}_render_ms_per_node"] = sum(c["render"] for c in comps) / rendered
        medians.append(out[f"{name}_decision_ms_p50"])
    for name, m in zip(agents[1:], medians[1:], strict=True):
        out[f"{name}_ratio_p50"] = m / medians[0]
    if "hyplan" in agents[1:]:  # the paper's claim: HyPlan's median over the reference's
        out["ratio_p50"] = out["hyplan_ratio_p50"]
    return out
