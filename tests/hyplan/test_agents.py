"""Learned evaluation agents through the rollout runner; shipped-checkpoint loading."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from envs.runner import EpisodeOutcome
from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan import agents
from hyplan.agents import (
    LEARNED_AGENTS,
    HyPlanDriver,
    NavLearnerDriver,
    checkpoint_path,
    load_network,
    observed_prev_reward,
)
from hyplan.checkpoint import CheckpointMismatchError, save_checkpoint
from hyplan.hyplan_policy import HyPlanPolicyConfig
from hyplan.models.navppo import NavPPO, NavPPOConfig
from hyplan.rollout import run_episode

torch.set_num_threads(1)
SCENE = scenes(["S1"], "test")[0]


def _run_recorded(sim: Simulator, agent) -> tuple[EpisodeOutcome, list[dict]]:
    """Drive SCENE with ``agent`` and keep the record of every decision."""
    records: list[dict] = []
    act = agent.act

    def spy(state, obs, hist):
        dec = act(state, obs, hist)
        records.append(dec.record)
        return dec

    agent.act = spy
    return run_episode(sim, SCENE, agent), records


def test_learner_driver_runs_an_episode_with_records() -> None:
    sim = Simulator()
    torch.manual_seed(0)
    agent = NavLearnerDriver(sim, NavPPO().eval(), "navppo")
    out, records = _run_recorded(sim, agent)
    assert out.steps == len(records) > 0 and out.fallbacks == 0
    assert out.crash or out.goal or out.timeout
    r = records[0]
    assert r["image"].dtype == np.uint8 and r["image"].shape == (84, 84, 3)
    assert r["paths"]["ego"].shape[1] == 2 and r["paths"]["exo"].ndim == 3
    assert np.isclose(r["pi"].sum(), 1.0)


def test_hyplan_driver_runs_an_episode_with_planner_records() -> None:
    sim = Simulator()
    torch.manual_seed(0)
    cfg = HyPlanPolicyConfig.for_training(
        num_scenarios=16, max_trials=2, time_budget_s=30.0, max_depth=5, sample_action=False
    )
    agent = HyPlanDriver(sim, NavPPO().eval(), cfg)
    out, records = _run_recorded(sim, agent)
    assert out.steps == len(records) > 0 and out.fallbacks == 0
    planner = records[0]["planner"]
    assert set(planner["stats"]) == {"PT", "PTN", "PTD", "BNN", "OBF", "NNET"}
    assert planner["stats"]["PTN"] <= 2 and (planner["pi"] > 0).all()
    assert len(planner["tree"]["parent"]) == planner["stats"]["BNN"]
    assert records[0]["image"].shape == (84, 84, 3)


@pytest.mark.parametrize("method", ["navppo", "nava2c", "hyplan"])
def test_shipped_checkpoints_load(method: str) -> None:
    if not checkpoint_path(method).exists():
        pytest.skip(f"{method}.pt not shipped yet")
    net = load_network(method)
    assert not net.training and not net.mc_dropout_active
    assert checkpoint_path(method).stat().st_size < 5 * 2**20
    assert method in LEARNED_AGENTS


@pytest.mark.parametrize("method", ["navppo", "nava2c"])
def test_shipped_learners_drive_through_the_runner(method: str) -> None:
    if not checkpoint_path(method).exists():
        pytest.skip(f"{method}.pt not shipped yet")
    sim = Simulator()
    out = run_episode(sim, SCENE, LEARNED_AGENTS[method](sim))
    assert out.method == method and out.steps > 0 and out.fallbacks == 0


def test_checkpoint_of_another_config_or_version_fails(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "navppo.pt"
    save_checkpoint(path, NavPPO(NavPPOConfig(lstm_hidden=64)), NavPPOConfig(lstm_hidden=64),
                    kind="navppo/navppo")  # fmt: skip
    with pytest.raises(CheckpointMismatchError, match="lstm_hidden"):
        load_network("navppo", path)
    with pytest.raises(CheckpointMismatchError, match="kind"):
        load_network("hyplan", path, NavPPOConfig(lstm_hidden=64))
    good = tmp_path / "good.pt"
    save_checkpoint(good, NavPPO(), NavPPOConfig(), kind="navppo/navppo")
    running = agents.code_version()
    major, minor = running.split(".")[:2]
    monkeypatch.setattr(agents, "code_version", lambda: f"{major}.{minor}.999")
    assert isinstance(load_network("navppo", good), NavPPO)  # a patch release still loads
    monkeypatch.setattr(agents, "code_version", lambda: f"{int(major) + 1}.0.0")
    with pytest.raises(CheckpointMismatchError, match=r"major\.minor"):
        load_network("navppo", good)
    with pytest.raises(FileNotFoundError, match="hyplan train"):
        load_network("navppo", tmp_path / "missing.pt")


def test_observed_prev_reward_matches_the_env_terms() -> None:
    sim = Simulator()
    rw, v = sim.config.reward, sim.config.ego.max_speed_mps
    assert observed_prev_reward(sim, v, 1) == pytest.approx(0.0)
    assert observed_prev_reward(sim, 0.0, 2) == pytest.approx(-rw.speed - rw.action_change)


def test_evaluation_manifest_records_training_days(tmp_path) -> None:
    from envs import Simulator, parse_scene_id
    from hyplan.metrics import metrics_from_run
    from hyplan.rollout import make_agent, run_scenes

    sim = Simulator()
    agent = make_agent("navppo", sim)
    run_scenes([parse_scene_id("S9/test/0000")], agent, sim, tmp_path / "r")
    report = metrics_from_run(tmp_path / "r")
    days = report.method("navppo").training_days
    assert days is not None and 0.0 < days < 1.0  # the shipped run trained for ~40 minutes
