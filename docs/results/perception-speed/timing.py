"""Before/after timing of the perception pipeline with one benchmark function.

Loads ``bench_perception`` from this tree's ``hyplan/bench/simulation.py`` (``hyplan/bench.py``
when this was measured) by file path and runs it on
whatever ``envs`` / ``planners`` / ``hyplan`` the interpreter imports, so the old code is
measured by the same function from a worktree of the old commit. It also records the CPU
time of every perceive (``time.thread_time``), which the load of other processes on the
machine does not inflate as it does the benchmark's wall times:

    PYTHONPATH=/tmp/perc-base python timing.py OLD.json   # run from /tmp
    python timing.py NEW.json
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

import planners
from planners.pipeline import PerceptionPipeline

BENCH = Path(__file__).resolve().parents[3] / "hyplan" / "bench.py"


def main() -> int:
    spec = importlib.util.spec_from_file_location("perception_bench", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    # The CPU time of each perceive (this thread's), which other processes' load does not
    # inflate as it does the wall time the benchmark reports.
    cpu_ms: list[float] = []
    perceive = PerceptionPipeline.perceive

    def timed(self: PerceptionPipeline, *args: object, **kwargs: object) -> object:
        t0 = time.thread_time()
        try:
            return perceive(self, *args, **kwargs)
        finally:
            cpu_ms.append(1e3 * (time.thread_time() - t0))

    PerceptionPipeline.perceive = timed  # type: ignore[method-assign]
    out = module.bench_perception()
    steady = cpu_ms[32 * 21 :]  # after the reset and the 20 warm-up steps of 32 slots
    out["perceive_cpu_ms_mean_after_warmup"] = float(np.mean(steady))
    out["perceive_cpu_ms_p50_after_warmup"] = float(np.median(steady))
    out_path = sys.argv[1] if len(sys.argv) > 1 else None
    result = {"planners": str(Path(planners.__file__).parent), **out}
    text = json.dumps(result, indent=2)
    print(text)
    if out_path:
        Path(out_path).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
