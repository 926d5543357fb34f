"""What recording costs: one MCAP step, and whole episodes with and without recording.

:func:`bench_recording` times the writer on synthetic steps shaped like the real ones;
:func:`bench_recording_overhead` runs the same episodes with and without a run folder.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hyplan.recording import EpisodeWriter
from hyplan.recording import schemas as sc

__all__ = ["bench_recording", "bench_recording_overhead"]


def bench_recording(n_steps: int = 200, *, image: bool = True, planner: bool = True,
                    n_exo: int = 2, n_nodes: int = 200, directory: str | None = None) -> float:
    """Mean wall time of recording one step [µs], open and close amortised over the steps.

    Synthetic steps shaped like the real ones (``n_exo`` agents, an 84x84 image, a planner
    tree of ``n_nodes`` rows, predicted paths) go to a temporary file that is then removed.
    """
    rng = np.random.default_rng(0)
    # Intention images are flat regions and thin lines; noise would make PNG look slow.
    img = np.zeros((84, 84, 3), dtype=np.uint8)
    img[:, :30] = 90
    cv2.line(img, (0, 80), (83, 10), (0, 255, 0), 2)
    cv2.circle(img, (50, 40), 4, (255, 0, 0), -1)
    tree = {f: rng.random(n_nodes).astype(np.float32) for f in sc.TREE_FIELDS}
    meta = {"method": "bench", "scene_id": "S1/test/0000", "scenario": "S1", "split": "test",
            "seed": 0, "config": {}, "code_version": "bench"}
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        t0 = time.perf_counter()
        with EpisodeWriter(Path(tmp) / "bench.mcap", meta) as w:
            w.write_scene({"rects": rng.random((12, 5)), "kinds": np.arange(12) % 3,
                           "route": rng.random((50, 2)), "goal": (100.0, 0.0)})
            for i in range(n_steps):
                step: dict[str, Any] = {
                    "ego": {"x": i * 1.0, "y": 0.0, "yaw": 0.0, "speed": 5.0, "steer": 0.01},
                    "exo": {"x": rng.random(n_exo), "y": rng.random(n_exo),
                            "yaw": rng.random(n_exo), "speed": rng.random(n_exo),
                            "kind": np.zeros(n_exo, int), "present": np.ones(n_exo, bool),
                            "visible": np.ones(n_exo, bool)},
                    "action": {"acc": i % 3, "steer": 0.01},
                    "reward": {"goal": 0.0, "crash": 0.0, "speed": -0.01, "total": -0.01},
                    "events": {"crash": False, "near_miss": False, "goal": False},
                    "exec_ms": 10.0,
                    "paths": {"exo": rng.random((n_exo, 20, 2)), "ego": rng.random((30, 2))},
                }
                if image:
                    step["image"] = img
                if planner:
                    step["planner"] = {"stats": dict.fromkeys(sc.PLANNER_STAT_NAMES, 1.0),
                                       "pi": [0.2, 0.3, 0.5], "tree": tree}
                w.write_step(i * sc.DEFAULT_DT_S, step)
        elapsed = time.perf_counter() - t0
    return elapsed / max(n_steps, 1) * 1e6


def bench_recording_overhead(agent: str, scene_ids: list[str]) -> dict[str, float]:
    """Wall time of the same episodes with and without MCAP recording, in one run."""
    import tempfile

    from envs import Simulator, parse_scene_id
    from hyplan.agents import make_agent, run_scenes

    sim = Simulator()
    chosen = [parse_scene_id(s) for s in scene_ids]
    run_scenes(chosen[:1], make_agent(agent, sim), sim)  # warm up (compilation, caches)
    t0 = time.perf_counter()
    run_scenes(chosen, make_agent(agent, sim), sim)
    plain = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_scenes(chosen, make_agent(agent, sim), sim, Path(tmp) / "run")
        recorded = time.perf_counter() - t0
    return {
        f"{agent}_eval_s_without_recording": plain,
        f"{agent}_eval_s_with_recording": recorded,
        f"{agent}_recording_overhead_pct": 100.0 * (recorded - plain) / plain,
    }
