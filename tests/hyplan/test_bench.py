"""`hyplan bench env`: every figure measured, ratios from the same run."""

from __future__ import annotations

import math

from hyplan.bench.simulation import bench_env


def test_bench_env_reports_every_figure_and_its_ratio() -> None:
    r = bench_env(min_s=0.01)
    for key in ("sim_1_scene_numba_steps_per_s", "sim_1_scene_numpy_steps_per_s",
                "sim_64_scenes_numba_scene_steps_per_s", "sim_1500_particles_ms",
                "torchrl_env_1_scene_steps_per_s", "intention_image_ms"):  # fmt: skip
        assert math.isfinite(r[key]) and r[key] > 0, key
    ratio = r["sim_1_scene_numba_steps_per_s"] / r["sim_1_scene_numpy_steps_per_s"]
    assert r["numba_speedup_1_scene"] == ratio


def test_bench_perception_reports_every_stage() -> None:
    from hyplan.bench.simulation import PERCEPTION_STAGES, bench_perception

    r = bench_perception(num_scenes=2, steps=3, warmup_steps=1, pool_size=20)
    assert r["perceive_decisions"] == 6.0  # 2 slots x 3 timed steps
    for stage in PERCEPTION_STAGES:
        for stat in ("mean", "p50", "p90"):
            assert math.isfinite(r[f"perceive_{stage}_ms_{stat}"]), (stage, stat)
        assert r[f"perceive_{stage}_ms_p50"] <= r[f"perceive_{stage}_ms_p90"]
    # The total covers the stages it times.
    parts = sum(r[f"perceive_{s}_ms_mean"] for s in PERCEPTION_STAGES if s != "total")
    assert parts <= r["perceive_total_ms_mean"]
    assert 0.0 <= r["perceive_replan_share"] <= 1.0
    assert r["perceive_decisions_per_s_per_core"] == 1e3 / r["perceive_total_ms_mean"]
