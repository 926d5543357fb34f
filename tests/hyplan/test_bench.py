"""`hyplan bench env`: every figure measured, ratios from the same run."""

from __future__ import annotations

import math

from hyplan.bench import bench_env


def test_bench_env_reports_every_figure_and_its_ratio() -> None:
    r = bench_env(min_s=0.01)
    for key in ("sim_1_scene_numba_steps_per_s", "sim_1_scene_numpy_steps_per_s",
                "sim_64_scenes_numba_scene_steps_per_s", "sim_1500_particles_ms",
                "torchrl_env_1_scene_steps_per_s", "intention_image_ms"):  # fmt: skip
        assert math.isfinite(r[key]) and r[key] > 0, key
    ratio = r["sim_1_scene_numba_steps_per_s"] / r["sim_1_scene_numpy_steps_per_s"]
    assert r["numba_speedup_1_scene"] == ratio
