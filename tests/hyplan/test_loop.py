"""The one episode loop: recorded planner episodes, the safe fallback, the outcome rule."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from envs import Simulator, parse_scene_id
from hyplan.agents import Decision, make_agent, run_episode, run_scenes
from hyplan.recording import load_manifest, read_episode


def test_isdespotp_episode_records_trees_and_stats(tmp_path: Path) -> None:
    sim = Simulator()
    agent = make_agent("isdespotp", sim)
    [res] = run_scenes([parse_scene_id("S9/test/0600")], agent, sim, tmp_path)
    ep = read_episode(res.path)
    assert ep.summary is not None and ep.summary["steps"] == res.steps
    assert ep.steps.has_planner.all()
    assert len(ep.tree_indices) == res.steps and len(ep.image_indices) == res.steps
    i = len(ep.steps) // 2
    tree = ep.tree(i)
    n = len(tree["parent"])
    assert n == int(ep.steps.planner["BNN"][i])
    assert tree["parent"][0] == -1 and tree["on_chosen_path"][0]
    assert (np.asarray(tree["U"]) >= np.asarray(tree["L"]) - 1e-6).all()
    chosen = np.flatnonzero(tree["on_chosen_path"])
    assert all(tree["parent"][c] in chosen for c in chosen[1:])  # a connected path
    pi = ep.steps.pi[i]
    assert (pi > 0).all() and abs(pi.sum() - 1.0) < 1e-6
    assert ep.image(i).shape == (84, 84, 3)
    paths = ep.paths(i)
    assert paths["ego"].shape[1] == 2 and paths["exo"].shape[-1] == 2
    # The outcome's planning effort is the mean of the recorded per-decision statistics over
    # the decisions with a pedestrian visible (as exec ms; the reference plans only then).
    seen = ep.steps.ped_visible
    assert seen.any()
    for name in ("PT", "BNN", "PTN", "PTD", "OBF"):
        col = ep.steps.planner[name]
        ok = np.isfinite(col) & seen
        assert res.effort[name] == pytest.approx(float(col[ok].mean()), rel=1e-12)
    assert res.effort["BNN"] >= 1.0
    # IS-DESPOTp has no network: NNET is N/A (absent), the bound time is kept for benches.
    assert "NNET" not in res.effort
    nnet = ep.steps.planner.get("NNET")
    assert nnet is None or not np.isfinite(nnet).any()


def test_agents_without_planner_have_no_effort() -> None:
    sim = Simulator()
    [res] = run_scenes([parse_scene_id("S1/test/0010")], make_agent("reactive", sim), sim, None)
    assert res.effort == {} and res.method == "reactive"


class _Scripted:
    """Accelerates, except at the decisions named in ``fail`` (raises) or ``bad`` (acc 7)."""

    name = "scripted"

    def __init__(self, fail=(), bad=(), steer=0.0) -> None:
        self.fail, self.bad, self.steer, self.t = set(fail), set(bad), steer, 0

    def reset(self, scene=None, seed=None) -> None:
        self.t = 0

    def act(self, obs) -> Decision:
        self.t += 1
        if self.t in self.fail:
            raise ZeroDivisionError("agent bug")
        return Decision(7 if self.t in self.bad else 2, self.steer)


def test_a_failing_agent_gets_the_safe_action_and_the_reason() -> None:
    sim = Simulator()
    steps = []
    out = run_episode(sim, parse_scene_id("S1/test/0010"), _Scripted(fail={2}, bad={3}),
                      on_step=lambda rec, dec: steps.append(rec), max_steps=5)  # fmt: skip
    assert out.steps == 5 and out.fallbacks == 2
    assert [r.acc for r in steps] == [2, 0, 0, 2, 2]  # DECELERATE where it failed
    assert "ZeroDivisionError: agent bug" in steps[1].fallback
    assert "invalid action acc=7" in steps[2].fallback
    assert steps[0].fallback is None and steps[3].fallback is None


def test_steering_is_clipped_to_the_ego_bound() -> None:
    sim = Simulator()
    steps = []
    run_episode(sim, parse_scene_id("S1/test/0010"), _Scripted(steer=3.0),
                on_step=lambda rec, dec: steps.append(rec), max_steps=2)  # fmt: skip
    assert steps[0].steer == sim.config.ego.max_steer_rad


def test_near_miss_counts_only_without_a_crash() -> None:
    from envs.sim import counted_near_miss

    assert counted_near_miss(False, True) is True
    assert counted_near_miss(True, True) is False
    assert counted_near_miss(False, False) is False
    np.testing.assert_array_equal(
        counted_near_miss(np.array([0, 1, 0, 1], bool), np.array([1, 1, 0, 0], bool)),
        [True, False, False, False],
    )


class _Effort:
    """A 'planner' whose PT is 1000 ms while no pedestrian is visible and 10, 20, ... after."""

    name = "effort"

    def __init__(self, visible_any: bool = True) -> None:
        self.visible_any, self.seen = visible_any, []

    def reset(self, scene=None, seed=None) -> None:
        self.seen = []

    def act(self, obs) -> Decision:
        from hyplan.agents.base import PlannerRecord

        vis = bool(np.asarray(obs.exo_visible).any()) and self.visible_any
        self.seen.append(vis)
        pt = 10.0 * sum(self.seen) if vis else 1000.0
        stats = {"PT": pt, "BNN": 3.0}
        return Decision(2, 0.0, planner=PlannerRecord(stats, np.array([0.2, 0.3, 0.5])))


def test_episode_effort_is_over_the_decisions_with_a_pedestrian_visible() -> None:
    sim = Simulator()
    agent = _Effort()
    out = run_episode(sim, parse_scene_id("S1/test/0010"), agent, max_steps=60)
    k = sum(agent.seen)
    assert 0 < k < len(agent.seen)  # the pedestrian comes into view during the episode
    assert out.effort["PT"] == pytest.approx(10.0 * (k + 1) / 2)  # mean of 10, 20, ..., 10 k
    assert out.effort["BNN"] == 3.0 and "NNET" not in out.effort


def test_an_episode_without_a_pedestrian_seen_has_no_effort_or_exec_value() -> None:
    """Table II and exec ms are over decisions with a pedestrian visible; none: NaN, the
    episode drops out of the means (hyplan.recording.outcome), as in the metrics."""
    sim = Simulator()
    out = run_episode(sim, parse_scene_id("S1/test/0010"), _Effort(False), max_steps=4)
    assert out.steps == 4 and set(out.effort) == {"PT", "BNN"}
    assert math.isnan(out.effort["PT"]) and math.isnan(out.exec_ms)


def test_run_seed_reaches_the_agent_and_set_options_its_config(tmp_path: Path) -> None:
    """``run_scenes(seed=...)`` seeds the agent's episode (the search's scenarios differ),
    the same seed repeats it; ``--set`` options build the agent's config and the manifest
    stores it."""
    sim = Simulator()
    scene = [parse_scene_id("S5/test/0300")]
    opts = {
        "search.max_trials": "3", "search.time_budget_s": "10",
        "pipeline.path.search.max_time_ms": "1e9",
    }  # fmt: skip

    def trees(seed: int, out: Path | None = None) -> list[float]:
        agent = make_agent("isdespotp", sim, opts)
        assert agent.config.search.max_trials == 3  # type: ignore[attr-defined]
        [res] = run_scenes(scene, agent, sim, out, seed=seed)
        return [res.effort["BNN"], res.effort["OBF"], float(res.steps)]

    a = trees(0, tmp_path / "run")
    assert trees(0) == a and trees(5) != a
    manifest = load_manifest(tmp_path / "run")
    assert manifest is not None
    assert manifest["agent_configs"]["isdespotp"]["search"]["max_trials"] == 3
    with pytest.raises(ValueError, match="has no field 'nosuch'"):
        make_agent("isdespotp", sim, {"search.nosuch": "1"})
    with pytest.raises(ValueError, match="takes no --set"):
        make_agent("reactive", sim, {"x": "1"})
