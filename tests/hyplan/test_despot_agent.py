"""The IS-DESPOT* driving agent (IS-DESPOTp's bounds): decisions, fallbacks, the TorchRL
policy, a whole episode through the one loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envs import Action, CTS2Env, Ego, Simulator, parse_scene_id
from hyplan.agents import AgentObservation, run_episode
from hyplan.agents.despot import DespotAgent, DespotAgentConfig
from hyplan.agents.policy import AgentPolicy
from hyplan.keys import PLANNER_STATS
from planners.model import BoundQuery
from planners.path.hybrid_astar import HybridAStarConfig
from planners.path.planner import PathPlannerConfig
from planners.pipeline import PipelineConfig
from planners.search import DespotConfig, StopReason
from tests.envs.helpers import open_road_state, place_pedestrian


def _config(k: int = 64, trials: int | None = 20, budget: float = 100.0) -> DespotAgentConfig:
    # Hybrid A* without its 50 ms wall-clock cap: on a loaded machine the cap makes the path
    # (and a "following the route" fallback) depend on timing.
    path = PathPlannerConfig(search=HybridAStarConfig(max_time_ms=1e5))
    return DespotAgentConfig(
        search=DespotConfig(num_scenarios=k, max_trials=trials, time_budget_s=budget),
        pipeline=PipelineConfig(render_image=False, path=path),
    )


def _obs(speed: float, pedestrian_ahead_m: float | None) -> AgentObservation:
    sim = Simulator()
    st = open_road_state(sim, speed=speed)
    st.ego[0, Ego.X] = st.ego[0, Ego.S] = 30.0
    if pedestrian_ahead_m is not None:
        place_pedestrian(st, 30.0 + pedestrian_ahead_m, 0.0)
    o = sim.observe(st)
    hist = np.repeat(o.exo_pos[0][None], 8, axis=0)
    hvis = np.repeat(o.visible[0][None], 8, axis=0)
    return AgentObservation("S1", st.ego[0], o.exo_pos[0], o.visible[0], hist, hvis, 1.0)


def test_brakes_for_pedestrian_standing_in_lane() -> None:
    agent = DespotAgent(config=_config())
    obs = _obs(10.0, 15.0)
    assert obs.exo_visible[0]
    decisions = [agent.plan(obs) for _ in range(3)]
    acc, steer, rec = decisions[-1]
    assert acc == Action.DECELERATE
    assert rec["fallbacks"] == []
    pi = np.asarray(rec["pi"])
    assert pi.shape == (3,) and (pi > 0).all() and pi.sum() == pytest.approx(1.0)
    stats = rec["stats"]
    assert isinstance(stats, dict) and stats["bnn"] > 10 and stats["stop_reason"] == "max_trials"
    assert abs(steer) < 0.05


def test_accelerates_on_empty_road() -> None:
    # 100 trials: with the reference's step reward and 25 m local goal, 20 trials leave
    # MAINTAIN's lower bound 0.01 above ACCELERATE's (the trials have not yet reached the
    # local goal down the accelerating branch).
    agent = DespotAgent(config=_config(trials=100))
    acc, _, rec = agent.plan(_obs(5.0, None))
    assert acc == Action.ACCELERATE
    assert rec["path_source"] == "hybrid_astar"


def test_deterministic_with_trial_cap() -> None:
    a = DespotAgent(config=_config())
    b = DespotAgent(config=_config())
    ra, rb = a.plan(_obs(8.0, 20.0))[2], b.plan(_obs(8.0, 20.0))[2]
    np.testing.assert_array_equal(ra["q_lower"], rb["q_lower"])


def test_exception_in_planning_gives_safe_action() -> None:
    def broken(model, ctx):
        def bound(query: BoundQuery) -> np.ndarray:
            raise ZeroDivisionError("bound bug")

        return bound, model.upper_heuristic

    agent = DespotAgent(config=_config(), bounds=broken)
    acc, steer, rec = agent.plan(_obs(5.0, None))
    assert acc == Action.DECELERATE and np.isfinite(steer)
    assert any("bound bug" in r for r in rec["fallbacks"])
    assert rec["stats"] is None and (np.asarray(rec["pi"]) > 0).all()


def test_nan_bound_is_replaced_and_recorded() -> None:
    def nan_lower(model, ctx):
        return (lambda query: np.full(query.num_nodes, np.nan)), model.upper_heuristic

    agent = DespotAgent(config=_config(), bounds=nan_lower)
    dec = agent.act(_obs(5.0, None))
    rec = dec.info
    assert rec["stats"]["lower_fallbacks"] > 0
    assert "non-finite bounds" in dec.fallback
    assert any("non-finite bounds" in r for r in rec["fallbacks"])


def test_degenerate_belief_is_reseeded() -> None:
    agent = DespotAgent(config=_config())
    obs = _obs(8.0, 20.0)
    agent.plan(obs)
    agent.belief.probs[:] = np.nan
    _, _, rec = agent.plan(obs)
    assert rec["belief_reseeds"] >= 1
    assert any("degenerate" in r for r in rec["fallbacks"])
    assert np.isfinite(agent.belief.probs).all()


def test_time_budget_stops_search() -> None:
    agent = DespotAgent(config=_config(k=64, trials=None, budget=1e-4))
    _, _, rec = agent.plan(_obs(8.0, 20.0))
    assert rec["stats"]["ptn"] >= 0
    assert rec["stats"]["stop_reason"] == str(StopReason.TIME_BUDGET)


def test_torchrl_policy_runs_in_env() -> None:
    env = CTS2Env(scene_pool=["S1/test/0100"], seed=0)
    policy = AgentPolicy(lambda i: DespotAgent(config=_config(k=32, trials=5)))
    td = env.rollout(4, policy)
    assert td.batch_size == torch.Size([4])
    assert td["acc"].dtype == torch.int64
    assert td["steer"].shape == (4, 1) and td["steer"].dtype == torch.float32
    assert td["planner_pi"].shape == (4, 3)
    torch.testing.assert_close(td["planner_pi"].sum(-1), torch.ones(4))
    for k in PLANNER_STATS.values():
        assert td[f"planner_{k}"].shape == (4, 1)
    assert (td["planner_bnn"] > 1).all()
    assert len(policy.last_decisions) == 1 and len(policy.agents) == 1
    # The policy's agent is the loop's agent: the same decision for the same observation.
    assert policy.agents[0].decisions == 4


def test_torchrl_policy_in_collector() -> None:
    from torchrl.collectors import Collector

    env = CTS2Env(scene_pool=["S1/test/0100"], seed=0)
    policy = AgentPolicy(lambda i: DespotAgent(config=_config(k=16, trials=3)))
    collector = Collector(
        env, policy, frames_per_batch=3, total_frames=3, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.numel() == 3 and "planner_pi" in batch


def test_episode_on_easy_scene_reaches_goal() -> None:
    # Fast pedestrian, crossing triggered far ahead: it is gone before the ego arrives.
    scene = parse_scene_id("S1/test/1287")
    agent = DespotAgent(config=_config(k=32, trials=6))
    steps = []
    out = run_episode(Simulator(), scene, agent, on_step=lambda rec, dec: steps.append((rec, dec)))
    assert out.goal and not out.crash
    assert out.steps == len(steps) and out.method == "isdespotp"
    assert all(dec.fallback is None and dec.info["fallbacks"] == [] for _, dec in steps)
    assert steps[-1][0].events["goal"] and not any(r.events["goal"] for r, _ in steps[:-1])


def test_bench_planner_reports_every_figure() -> None:
    from hyplan.bench.simulation import bench_planner

    r = bench_planner(n_decisions=3, scenes=("S1/test/0400",), num_scenarios=16, max_trials=3)
    assert r["decisions"] == 3
    for k in ("pt_ms_p50", "pt_ms_p95", "bnn_mean", "ptn_mean", "belief_ms_p50"):
        assert np.isfinite(r[k]) and r[k] >= 0
    shares = [r[k] for k in ("share_search", "share_bounds", "share_belief", "share_path")]
    assert 0.0 < sum(shares) <= 1.0 + 1e-9
