"""Learned agents (NavPPO, NavA2C, HyPlan) through the one episode loop; shipped weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents import Decision, EpisodeOutcome, StepRecord, agent_names, make_agent, run_episode
from hyplan.agents import learners as learners_module
from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
from hyplan.agents.learners import (
    LearnerAgent,
    checkpoint_path,
    load_network,
    observed_prev_reward,
)
from hyplan.checkpoint import CheckpointMismatchError, save_checkpoint
from hyplan.keys import PI_ENTROPY_KEY
from hyplan.models.navppo import NavPPO, NavPPOConfig

torch.set_num_threads(1)
SCENE = scenes(["S1"], "test")[0]


Steps = list[tuple[StepRecord, Decision]]


def _run_recorded(sim: Simulator, agent) -> tuple[EpisodeOutcome, Steps]:
    """Drive SCENE with ``agent`` and keep the record and decision of every step."""
    steps: Steps = []
    out = run_episode(sim, SCENE, agent, on_step=lambda rec, dec: steps.append((rec, dec)))
    return out, steps


def test_learner_runs_an_episode_with_records() -> None:
    sim = Simulator()
    torch.manual_seed(0)
    agent = LearnerAgent(NavPPO().eval(), "navppo", sim.config, sample=False)
    out, steps = _run_recorded(sim, agent)
    assert out.steps == len(steps) > 0 and out.fallbacks == 0
    assert out.method == "navppo" and out.effort == {}
    rec, dec = steps[0]
    assert rec.image.dtype == np.uint8 and rec.image.shape == (84, 84, 3)
    assert rec.paths["ego"].shape[1] == 2 and rec.paths["exo"].ndim == 3
    probs = torch.softmax(torch.as_tensor(dec.pi), -1)
    assert np.isclose(dec.pi.sum(), 1.0) and probs.shape == (3,)
    assert dec.acc == int(np.argmax(dec.pi))  # greedy: the argmax of the actor's policy
    assert np.isfinite(dec.value)


def test_hyplan_agent_runs_an_episode_with_planner_records() -> None:
    sim = Simulator()
    torch.manual_seed(0)
    cfg = HyPlanConfig.for_training(
        num_scenarios=16, max_trials=2, time_budget_s=30.0, max_depth=5, sample_action=False
    )
    agent = HyPlanAgent(NavPPO().eval(), cfg, sim.config)
    out, steps = _run_recorded(sim, agent)
    assert out.steps == len(steps) > 0 and out.fallbacks == 0
    planner = steps[0][0].planner
    assert set(planner.stats) == {"PT", "PTN", "PTD", "BNN", "OBF", "NNET", PI_ENTROPY_KEY}
    # NNET: the critic's forward calls only, inside the search's bound-callback time.
    for rec, dec in steps:
        raw = dec.info["stats"]
        assert 0.0 < rec.planner.stats["NNET"] <= raw["bounds_ms"] + 1e-9
        assert raw["bounds_ms"] <= rec.planner.stats["PT"] + 1e-9
    assert planner.stats["PTN"] <= 2 and (planner.pi > 0).all()
    assert len(planner.tree["parent"]) == planner.stats["BNN"]
    assert steps[0][0].image.shape == (84, 84, 3)
    # argmax of the root Q lower bounds, the critic's root value recorded
    for _, dec in steps:
        assert dec.acc == dec.info["greedy_acc"] == int(np.argmax(dec.info["q_lower"]))
        assert dec.value is not None and np.isfinite(dec.value)
    # The outcome's effort is the mean of the per-decision statistics over the decisions
    # with a pedestrian visible (Table II, as exec ms).
    bnn = [float(d.planner.stats["BNN"]) for r, d in steps if r.ped_visible]
    assert len(bnn) > 0 and out.effort["BNN"] == pytest.approx(np.mean(bnn))


@pytest.mark.parametrize("method", ["navppo", "nava2c", "hyplan"])
def test_shipped_checkpoints_load(method: str) -> None:
    # The weights ship with the package: a missing file is a failure, not a skip.
    assert checkpoint_path(method).exists(), f"shipped checkpoint {method}.pt is missing"
    net = load_network(method)
    assert not net.training and not net.mc_dropout_active
    assert checkpoint_path(method).stat().st_size < 5 * 2**20
    assert method in agent_names()


@pytest.mark.parametrize("method", ["navppo", "nava2c"])
def test_shipped_learners_drive_through_the_loop(method: str) -> None:
    sim = Simulator()
    out = run_episode(sim, SCENE, make_agent(method, sim))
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
    running = learners_module.code_version()
    major, minor = running.split(".")[:2]
    monkeypatch.setattr(learners_module, "code_version", lambda: f"{major}.{minor}.999")
    assert isinstance(load_network("navppo", good), NavPPO)  # a patch release still loads
    monkeypatch.setattr(learners_module, "code_version", lambda: f"{int(major) + 1}.0.0")
    with pytest.raises(CheckpointMismatchError, match=r"major\.minor"):
        load_network("navppo", good)
    with pytest.raises(FileNotFoundError, match="hyplan train"):
        load_network("navppo", tmp_path / "missing.pt")


def test_observed_prev_reward_matches_the_env_terms() -> None:
    from envs import SimConfig, parse_scene_id
    from envs.config import RewardConfig

    cfg = Simulator().config
    v = cfg.ego.max_speed_mps
    # The hybrid reward by hand: -0.5 |v - v_max| / 10000, and -0.01 for ACCELERATE only.
    assert observed_prev_reward(cfg, v, 1) == pytest.approx(0.0)
    assert observed_prev_reward(cfg, 0.0, 2) == pytest.approx(-0.5 * v / 10_000 - 0.01)
    assert observed_prev_reward(cfg, 0.5 * v, 0) == pytest.approx(-0.25 * v / 10_000)
    legacy = SimConfig(reward=RewardConfig.legacy())
    assert observed_prev_reward(legacy, 0.5 * v, 0) == pytest.approx(-0.5 * 0.005 - 0.01)
    # Equal to the env's reward on a step without events, for every action.
    for config in (cfg, legacy):
        sim = Simulator(config)
        st = sim.reset([parse_scene_id("S1/test/0000")])
        st.ego[:, 3] = 6.0
        for acc in range(3):
            res = sim.step(st, np.array([acc]), np.array([0.0]))
            got = observed_prev_reward(config, float(res.state.ego[0, 3]), acc)
            assert got == pytest.approx(float(res.reward[0]), abs=1e-12)


def test_evaluation_manifest_records_training_days(tmp_path) -> None:
    from envs import Simulator, parse_scene_id
    from hyplan.agents import run_scenes
    from hyplan.metrics import metrics_from_run

    sim = Simulator()
    agent = make_agent("navppo", sim)
    run_scenes([parse_scene_id("S9/test/0000")], agent, sim, tmp_path / "r")
    report = metrics_from_run(tmp_path / "r")
    days = report.method("navppo").training_days
    assert days is not None and 0.0 < days < 1.0  # the shipped run trained for ~40 minutes


def test_agents_rebuild_prev_reward_in_the_training_reward(tmp_path: Path) -> None:
    from envs.actions import Action
    from envs.config import RewardConfig

    ref = tmp_path / "ref.pt"
    save_checkpoint(ref, NavPPO(), NavPPOConfig(), kind="navppo/navppo",
                    extra={"train_config": {"reward": "reference"}})  # fmt: skip
    old = tmp_path / "old.pt"  # a checkpoint from before TrainConfig.reward: hybrid
    save_checkpoint(old, NavPPO(), NavPPOConfig(), kind="navppo/navppo")
    sim = Simulator()
    net = load_network("navppo", ref)
    assert net.train_reward == "reference" and load_network("navppo", old).train_reward == "hybrid"
    agent = learners_module.LearnerAgent(net, "navppo", sim.config)
    assert agent.prev_reward_config.reward == RewardConfig.reference()
    # standing still after a DECELERATE: the reference charges 0.01 and 0.005 of speed
    assert learners_module.observed_prev_reward(
        agent.prev_reward_config, 0.0, int(Action.DECELERATE)) == pytest.approx(-0.015)
    assert learners_module.observed_prev_reward(
        sim.config, 0.0, int(Action.DECELERATE)) == pytest.approx(-0.5 / 10_000 * 13.89)
    hyp = HyPlanAgent(net, HyPlanConfig.for_training(), sim.config)
    assert hyp.critic.sim_config.reward == RewardConfig.reference()


def test_learners_sample_by_default_seeded_per_episode() -> None:
    sim = Simulator()
    torch.manual_seed(0)
    net = NavPPO().eval()
    runs = []
    for _ in range(2):
        agent = LearnerAgent(net, "navppo", sim.config)  # the default: sampled, seed 0
        assert agent.sample
        _, steps = _run_recorded(sim, agent)
        runs.append([dec.acc for _, dec in steps])
        argmax = [int(np.argmax(dec.pi)) for _, dec in steps]
    assert runs[0] == runs[1]  # the same seed, the same actions
    assert runs[1] != argmax  # a near-uniform actor: sampled actions leave the argmax
    assert make_agent("navppo", sim).sample
