"""Bit-identity check of the perception pipeline (see README.md next to this file).

Drives a fixed set of episodes (3 train and 2 test scenes of each of the nine families,
seeded stratified samples) through :class:`planners.pipeline.PerceptionPipeline` directly,
closed loop: the ego steers with the pipeline's steering and follows a fixed speed schedule
(mostly ACCELERATE, with DECELERATE and MAINTAIN decisions so that the ego also slows).
Every output of every decision is written as a digest: the intention image, the planned
path, the predicted paths and velocities, the goal, the steering (as a hex float), the
path source, the replan flag, the search status, cost and expansion count, the fallbacks,
and a digest of the inputs. The hybrid A* wall-clock cap is off (``max_time_ms`` = 1e9),
so that the searches do not depend on the machine's load.

    python compare.py record OUT.json[.gz]     # this tree (or PYTHONPATH=<worktree>)
    python compare.py diff BASE.json NEW.json  # IDENTICAL, or the differing decisions
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import sys
import time
from dataclasses import replace

import numpy as np

from envs import Simulator, scenes
from envs.actions import Action
from envs.state import Ego
from hyplan.agents.base import ObservationHistory
from planners.pipeline import PerceptionPipeline, PipelineConfig

MAX_DECISIONS = 100  # 25 s, the benchmark's timeout


def _digest(a: object) -> str:
    if a is None:
        return "none"
    arr = np.ascontiguousarray(np.asarray(a))
    h = hashlib.sha1(f"{arr.dtype}{arr.shape}".encode())
    h.update(arr.tobytes())
    return h.hexdigest()[:12]


def _acc(step: int, speed: float, max_speed: float) -> int:
    """The speed schedule: accelerate, except two decelerations and one maintain in nine."""
    phase = step % 9
    if phase in (4, 5) and speed > 1.0:
        return int(Action.DECELERATE)
    if phase == 7 or speed > max_speed - 0.5:
        return int(Action.MAINTAIN)
    return int(Action.ACCELERATE)


def record(out_path: str) -> None:
    sim = Simulator()
    cfg = sim.config
    base = PipelineConfig()
    search = replace(base.path.search, max_time_ms=1e9)  # no wall-clock cap: deterministic
    pcfg = replace(base, path=replace(base.path, search=search))
    pipeline = PerceptionPipeline(pcfg, cfg)
    chosen = scenes(None, "train", limit=3) + scenes(None, "test", limit=2)
    rows: list[dict[str, object]] = []
    t_perceive = 0.0
    for scene in chosen:
        pipeline.reset()
        state = sim.reset([scene])
        obs = sim.observe(state)
        hist = ObservationHistory(cfg.perception.history_len, cfg.max_exo)
        hist.push(obs)
        step = 0
        while not state.done[0] and step < MAX_DECISIONS:
            ego = state.ego[0].copy()
            inputs = (ego, obs.exo_pos[0], obs.visible[0], hist.pos, hist.visible)
            t0 = time.perf_counter()
            p = pipeline.perceive(scene.family, *inputs)
            t_perceive += time.perf_counter() - t0
            res = pipeline.planner.last_result
            rows.append({
                "scene": scene.scene_id,
                "step": step,
                "inputs": _digest(np.concatenate([np.ravel(x).astype(np.float64)
                                                  for x in inputs])),
                "image": _digest(p.image),
                "steer": float(p.steer).hex(),
                "planned_path": _digest(p.planned_path),
                "exo_paths": _digest(p.exo_paths),
                "exo_velocities": _digest(p.exo_velocities),
                "goal": _digest(p.goal),
                "path_source": p.path_source,
                "replanned": p.replanned,
                "plan_status": p.plan_status,
                "search_cost": None if res is None else float(res.cost).hex(),
                "search_expansions": None if res is None else res.expansions,
                "fallbacks": list(p.fallbacks),
            })  # fmt: skip
            acc = _acc(step, float(ego[Ego.SPEED]), cfg.ego.max_speed_mps)
            state = sim.step(state, np.array([acc], np.int64), np.array([p.steer])).state
            obs = sim.observe(state)
            hist.push(obs)
            step += 1
    replans = sum(bool(r["replanned"]) for r in rows)
    summary = {
        "episodes": len(chosen),
        "decisions": len(rows),
        "replans": replans,
        "route_fallbacks": sum(r["path_source"] == "route" for r in rows),
        "perceive_ms_mean": 1e3 * t_perceive / max(len(rows), 1),
    }
    with _open(out_path, "wt") as f:
        json.dump({"summary": summary, "decisions": rows}, f, separators=(",", ":"))
    print(json.dumps(summary))


def _open(path: str, mode: str):
    return gzip.open(path, mode) if path.endswith(".gz") else open(path, mode)


def diff(a_path: str, b_path: str) -> int:
    with _open(a_path, "rt") as f:
        a = json.load(f)
    with _open(b_path, "rt") as f:
        b = json.load(f)
    ra, rb = a["decisions"], b["decisions"]
    problems: list[str] = []
    if len(ra) != len(rb):
        problems.append(f"decision count {len(ra)} != {len(rb)}")
    for x, y in zip(ra, rb):
        fields = [k for k in x if x[k] != y.get(k)]
        if fields:
            problems.append(f"{x['scene']} step {x['step']}: {', '.join(fields)}")
    print(f"{len(ra)} vs {len(rb)} decisions; replans {a['summary']['replans']} vs "
          f"{b['summary']['replans']}")  # fmt: skip
    if not problems:
        print("IDENTICAL")
        return 0
    print(f"{len(problems)} differences:")
    for line in problems[:50]:
        print("  " + line)
    return 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out")
    d = sub.add_parser("diff")
    d.add_argument("a")
    d.add_argument("b")
    args = ap.parse_args()
    if args.cmd == "record":
        record(args.out)
        return 0
    return diff(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
