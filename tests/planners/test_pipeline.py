"""Perception pipeline: prediction, cached costmap, hybrid A*, steering, image, fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from envs import Simulator, layout, parse_scene_id
from planners.path.hybrid_astar import PlanResult, PlanStatus
from planners.pipeline import PerceptionPipeline, PipelineConfig, route_goal_index


def _obs(scene_id: str = "S1/test/0100") -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    sim = Simulator()
    st = sim.reset([parse_scene_id(scene_id)])
    st.ego[0, 0] = st.ego[0, 5] = 30.0  # x and distance travelled: the pedestrian in range
    o = sim.observe(st)
    return scene_id.split("/")[0], st.ego[0], o.exo_pos[0], o.visible[0]


def _hist(pos: np.ndarray, vis: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = np.stack([pos + (t - 7) * 0.25 * vel for t in range(8)])
    return h, np.repeat(vis[None], 8, axis=0)


def test_perceive_plans_steers_and_draws() -> None:
    fam, ego, pos, vis = _obs()
    assert vis[0]
    vel = np.array([[0.0, -1.0], [0.0, 0.0]])
    hist, hvis = _hist(pos, vis, vel)
    pp = PerceptionPipeline(PipelineConfig())
    p = pp.perceive(fam, ego, pos, vis, hist, hvis)
    assert p.path_source == "hybrid_astar" and p.replanned and p.fallbacks == ()
    assert p.planned_path.shape[1] == 3 and len(p.planned_path) > 10
    np.testing.assert_allclose(p.exo_velocities[0], [0.0, -1.0], atol=1e-9)
    assert p.exo_paths.shape == (2, 12, 2)
    np.testing.assert_allclose(p.exo_paths[0, -1], pos[0] + [0.0, -3.0], atol=1e-9)
    assert np.isnan(p.exo_paths[1]).all()
    assert abs(p.steer) < 0.05  # straight road
    assert p.image is not None and p.image.shape == (84, 84, 3) and p.image.dtype == np.uint8
    assert set(p.timings_ms) == {"predict", "costmap", "path", "steer", "image", "total"}
    # The goal is on the route 40-60 m ahead; the static layer is built once.
    assert 40.0 <= p.goal[0] - ego[0] <= 60.0
    static = pp.static_costmap(fam)
    p2 = pp.perceive(fam, ego, pos, vis, hist, hvis)
    assert pp.static_costmap(fam) is static
    assert not p2.replanned  # the kept path is still valid


def test_route_fallback_when_hybrid_astar_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    fam, ego, pos, vis = _obs()
    hist, hvis = _hist(pos, vis, np.zeros((2, 2)))
    pp = PerceptionPipeline(PipelineConfig(render_image=False))

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("search exploded")

    monkeypatch.setattr(pp.planner, "update", boom)
    p = pp.perceive(fam, ego, pos, vis, hist, hvis)
    assert p.path_source == "route" and p.image is None
    assert "search exploded" in p.fallbacks[0]
    np.testing.assert_allclose(p.planned_path[-1, :2], layout(fam).goal)
    assert np.isfinite(p.steer)


def test_route_fallback_when_hybrid_astar_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    fam, ego, pos, vis = _obs()
    hist, hvis = _hist(pos, vis, np.zeros((2, 2)))
    pp = PerceptionPipeline(PipelineConfig(render_image=False))
    start = ego[:3][None]
    failed = PlanResult(start, False, PlanStatus.NO_PATH, float("inf"), 3, 1.0)

    def fail(pose: np.ndarray, goal: np.ndarray, costmap: object) -> tuple[np.ndarray, bool]:
        pp.planner.last_result = failed
        return start, True

    monkeypatch.setattr(pp.planner, "update", fail)
    p = pp.perceive(fam, ego, pos, vis, hist, hvis)
    assert p.path_source == "route" and p.plan_status == "no_path"
    assert "no_path" in p.fallbacks[0]


def test_reset_forgets_path_and_past() -> None:
    fam, ego, pos, vis = _obs()
    hist, hvis = _hist(pos, vis, np.zeros((2, 2)))
    pp = PerceptionPipeline(PipelineConfig(render_image=False))
    pp.perceive(fam, ego, pos, vis, hist, hvis)
    assert pp.planner.path is not None
    pp.reset()
    assert pp.planner.path is None
    assert pp.perceive(fam, ego, pos, vis, hist, hvis).replanned


def test_route_goal_index_moves_in_strides() -> None:
    route = layout("S1").route  # 0.5 m spacing, 120 m
    assert route_goal_index(route, np.array([0.0, 0.0]), 40.0, 20.0) == 80
    assert route_goal_index(route, np.array([0.4, 0.0]), 40.0, 20.0) == 120  # 60 m point
    assert route_goal_index(route, np.array([19.9, 0.0]), 40.0, 20.0) == 120
    assert route_goal_index(route, np.array([100.0, 0.0]), 40.0, 20.0) == len(route) - 1


def test_static_layers_are_shared_and_keyed_by_family() -> None:
    a, b = PerceptionPipeline(), PerceptionPipeline()
    assert a.static_costmap("S1") is b.static_costmap("S1")
    assert a.static_costmap("S9").static_key != a.static_costmap("S1").static_key
    coarse = PerceptionPipeline(PipelineConfig(costmap_resolution_m=0.5))
    assert coarse.static_costmap("S1").resolution_m == 0.5


def test_pipeline_equals_the_numpy_reference_over_an_episode(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Closed loop on a scene with a crossing pedestrian: the compiled kernels, the shared
    # caches and the lazily drawn costmap give the reference's outputs bit for bit.
    from dataclasses import replace

    from envs.backend import use_backend
    from envs.control import pure_pursuit
    from hyplan.agents.base import ObservationHistory
    from planners import pipeline as pipeline_module
    from planners.path import hybrid_astar

    base = PipelineConfig()
    config = replace(base, path=replace(base.path, search=replace(
        base.path.search, max_time_ms=1e9)))  # fmt: skip
    sim = Simulator()
    scene = parse_scene_id("S1/test/0853")

    def episode(backend: str) -> list:
        out = []
        pipeline = PerceptionPipeline(config, sim.config)
        state = sim.reset([scene])
        obs = sim.observe(state)
        hist = ObservationHistory(sim.config.perception.history_len, sim.config.max_exo)
        hist.push(obs)
        for _ in range(40):
            with use_backend(backend):
                p = pipeline.perceive("S1", state.ego[0], obs.exo_pos[0], obs.visible[0],
                                      hist.pos, hist.visible)  # fmt: skip
            out.append(p)
            state = sim.step(state, np.array([2]), np.array([p.steer])).state
            obs = sim.observe(state)
            hist.push(obs)
        return out

    def compiled_pure_pursuit(*args: object) -> np.ndarray:
        with use_backend("numba"):  # the simulator's steering twin is not under test here
            return pure_pursuit(*args)

    fast = episode("numba")
    monkeypatch.setattr(hybrid_astar, "_HEURISTICS", type(hybrid_astar._HEURISTICS)())
    monkeypatch.setattr(pipeline_module, "pure_pursuit", compiled_pure_pursuit)
    reference = episode("numpy")
    assert sum(p.replanned for p in fast) >= 2
    assert any(np.isfinite(p.exo_paths).any() for p in fast)  # a pedestrian was seen
    for f, r in zip(fast, reference, strict=True):
        assert f.steer == r.steer and f.replanned == r.replanned
        assert f.path_source == r.path_source and f.plan_status == r.plan_status
        np.testing.assert_array_equal(f.planned_path, r.planned_path)
        np.testing.assert_array_equal(f.image, r.image)
        np.testing.assert_array_equal(f.exo_paths, r.exo_paths)


def test_ego_past_keeps_the_last_positions_oldest_first() -> None:
    fam, ego, pos, vis = _obs()
    hist, hvis = _hist(pos, vis, np.zeros((2, 2)))
    pp = PerceptionPipeline(PipelineConfig(render_image=False, past_len=3))
    for k in range(5):
        moved = ego.copy()
        moved[0] += 0.5 * k
        pp.perceive(fam, moved, pos, vis, hist, hvis)
        assert len(pp.ego_past) == min(k + 1, 3)
    np.testing.assert_array_equal(pp.ego_past[:, 0], ego[0] + 0.5 * np.arange(2, 5))
    np.testing.assert_array_equal(pp.ego_past[:, 1], np.full(3, ego[1]))
    pp.reset()
    assert pp.ego_past.shape == (0, 2)
