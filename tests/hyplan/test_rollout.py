"""Recorded IS-DESPOTp episodes: the belief tree and planner stats reach the MCAP file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from envs import Simulator, parse_scene_id
from hyplan.recording import read_episode
from hyplan.rollout import IsDespotPDriver, run_scenes


def test_isdespotp_episode_records_trees_and_stats(tmp_path: Path) -> None:
    sim = Simulator()
    [res] = run_scenes([parse_scene_id("S9/test/0600")], IsDespotPDriver(sim), sim, tmp_path)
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
    # The outcome's planning effort is the mean of the recorded per-decision statistics.
    for name in ("PT", "BNN", "PTN", "PTD", "OBF", "NNET"):
        col = ep.steps.planner[name]
        assert res.effort[name] == np.float64(col[np.isfinite(col)].mean()).item()
    assert res.effort["BNN"] >= 1.0


def test_agents_without_planner_have_no_effort() -> None:
    from hyplan.rollout import ReactiveDriver

    sim = Simulator()
    [res] = run_scenes([parse_scene_id("S1/test/0010")], ReactiveDriver(sim), sim, None)
    assert res.effort == {}
