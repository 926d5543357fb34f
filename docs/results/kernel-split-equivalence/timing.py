"""Wall time of the compiled step before and after the split (a measurement, not a test).

    PYTHONPATH=/tmp/kbase .venv/bin/python docs/results/kernel-split-equivalence/timing.py
    .venv/bin/python docs/results/kernel-split-equivalence/timing.py

Best of 7 repeats of: ``Simulator.step`` on 64 scenes (numba backend, substeps kept) x 50
calls, and ``DrivingModel.step`` on 3000 varied S3 rows x 20 calls and on 32 of them x 500
calls (the best of the repeats' mean per call). Compiles first (the numba cache), so only
steady-state calls are timed.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from envs import Simulator, scene, use_backend


def _median_us(fn, calls: int, repeats: int = 7) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls * 1e6)
    return float(np.min(times))


def main() -> None:
    sim = Simulator()
    rng = np.random.default_rng(0)
    scenes = [scene(f, "test", int(i)) for f in ("S1", "S3", "S7", "S9") for i in range(16)]
    st = sim.reset(scenes)
    acc = rng.integers(0, 3, 64).astype(np.int64)
    steer = rng.normal(0.0, 0.05, 64)
    sys.path.append(str(Path(__file__).resolve().parents[3]))
    from tests.planners.test_kernels import _s3_model, _varied_rows

    model = _s3_model()
    states = _varied_rows(model, np.random.default_rng(3))
    actions = rng.integers(0, 3, len(states)).astype(np.int64)
    uniforms = rng.random((len(states), model.num_random))
    with use_backend("numba"):
        sim_us = _median_us(lambda: sim.step(st, acc, steer), 50)
        model_us = _median_us(lambda: model.step(states, actions, uniforms, 0), 20)
        s, a, u = states[:32].copy(), actions[:32].copy(), uniforms[:32].copy()
        node_us = _median_us(lambda: model.step(s, a, u, 0), 500)
    print(f"Simulator.step, 64 scenes: {sim_us:.0f} us per call")
    print(f"DrivingModel.step, 3000 rows: {model_us:.0f} us per call")
    print(f"DrivingModel.step, 32 rows (one node's scenarios): {node_us:.1f} us per call")


if __name__ == "__main__":
    main()
