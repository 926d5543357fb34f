"""LEADER: root weights b/w by hand, sampling from w, the min-max losses by hand, the
gradient through the critic, an episode, a training run, its checkpoint and its resumption."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import Ego, Simulator, parse_scene_id
from hyplan.agents import leader as leader_agent
from hyplan.agents.base import Decision
from hyplan.agents.leader import LeaderAgent, leader_config, load_leader_net, make_leader
from hyplan.agents.loop import run_episode
from hyplan.checkpoint import CheckpointError
from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import scene_order
from hyplan.learning.leader import (
    LeaderSettings,
    attention_kl,
    critic_loss,
    generator_loss,
    planner_config,
    train_leader,
)
from hyplan.learning.loop import RunExistsError
from hyplan.models.leader import (
    LeaderInputs,
    LeaderNet,
    LeaderNetConfig,
    SlotFeature,
    observation_features,
)
from planners.driving.belief import BeliefConfig, IntentionBelief
from planners.driving.model import DrivingModel, DrivingModelConfig, DrivingWorld

GAMMA = 0.98


def _tracked_belief() -> IntentionBelief:
    """Slot 0 seen walking in -y twice, slot 1 never seen (as in the driving model tests)."""
    belief = IntentionBelief(2)
    belief.update(np.array([[60.0, -6.0], [0.0, 0.0]]), np.array([True, False]))
    belief.update(np.array([[60.0, -6.3], [0.0, 0.0]]), np.array([True, False]))
    return belief


def _model(belief: IntentionBelief) -> DrivingModel:
    sim = Simulator()
    st = sim.reset([parse_scene_id("S3/test/0100")])
    st.ego[0, Ego.X] = 50.0
    st.ego[0, Ego.S] = 50.0
    world = DrivingWorld.from_layout("S3", st.ego[0], 0.0)
    return DrivingModel(world, belief, DrivingModelConfig(), sim, GAMMA)


# ---------------------------------------------------------------------- root weights
def test_importance_weights_by_hand() -> None:
    """Four intentions (two headings, stop, trigger), two slots: w_k = prod_j b/q."""
    belief = IntentionBelief(2, BeliefConfig(num_headings=2))
    belief.probs = np.array([[0.1, 0.2, 0.3, 0.4], [0.25, 0.25, 0.25, 0.25]])
    q = np.array([[0.4, 0.3, 0.2, 0.1], [0.5, 0.5, 0.0, 0.0]])
    intent = np.array([[0, 1], [3, 0], [2, 1]])
    w = belief.importance_weights(intent, q)
    np.testing.assert_allclose(w, [0.1 / 0.4 * 0.5, 0.4 / 0.1 * 0.5, 0.3 / 0.2 * 0.5])
    # Only slot 0: slot 1's factor drops out.
    w0 = belief.importance_weights(intent, q, np.array([True, False]))
    np.testing.assert_allclose(w0, [0.25, 4.0, 1.5])
    with pytest.raises(ValueError, match="misses a drawn intention"):
        belief.importance_weights(np.array([[0, 2]]), q)
    with pytest.raises(ValueError, match="shape"):
        belief.importance_weights(intent, q[:1])
    with pytest.raises(ValueError, match="finite"):
        belief.importance_weights(intent, -q)


def test_root_scenarios_weighted_b_over_w_normalised() -> None:
    belief = _tracked_belief()
    m = _model(belief)
    k = 400
    q = np.full_like(belief.probs, 1.0)
    q[0, :90] = 5.0  # half the headings five times as likely
    q /= q.sum(axis=1, keepdims=True)
    m.intention_proposal = q
    batch = m.sample_scenarios(k, np.random.default_rng(1))
    # The model draws the intentions first, with the same generator: redo them by hand.
    intent, _, _ = belief.sample(k, np.random.default_rng(1), q)
    raw = belief.probs[0, intent[:, 0]] / q[0, intent[:, 0]]  # slot 1 is not tracked
    np.testing.assert_allclose(batch.weights, raw * k / raw.sum(), rtol=1e-12)
    assert batch.weights.mean() == pytest.approx(1.0)
    assert batch.weights.std() > 0.1
    # Without a proposal: the belief itself, weights 1, the very scenarios of before.
    m.intention_proposal = None
    plain = m.sample_scenarios(k, np.random.default_rng(1))
    again = _model(_tracked_belief()).sample_scenarios(k, np.random.default_rng(1))
    np.testing.assert_allclose(plain.weights, 1.0)
    np.testing.assert_array_equal(plain.states, again.states)


def test_scenarios_sampled_from_w_follow_w_and_the_weights_restore_b() -> None:
    """Chi-square of the drawn intentions against w; the b/w-weighted frequencies are b."""
    belief = IntentionBelief(2, BeliefConfig(num_headings=4))  # 6 intentions
    belief.probs = np.tile([0.05, 0.05, 0.1, 0.1, 0.3, 0.4], (2, 1))
    q = np.tile([0.3, 0.3, 0.1, 0.1, 0.1, 0.1], (2, 1))
    k = 20000
    intent, _, _ = belief.sample(k, np.random.default_rng(7), q)
    for j in range(2):
        counts = np.bincount(intent[:, j], minlength=6)
        chi2 = float(((counts - k * q[j]) ** 2 / (k * q[j])).sum())
        assert chi2 < 20.5  # chi-square, 5 degrees of freedom, p = 0.001
    w = belief.importance_weights(intent, q, np.array([True, False]))
    freq = np.bincount(intent[:, 0], weights=w, minlength=6) / w.sum()
    # Delta-method standard error of the self-normalised estimate of each b_i:
    # var = (1/k) sum_m q_m (b_m / q_m)^2 (1[m = i] - b_i)^2.
    b0, q0 = belief.probs[0], q[0]
    se = np.sqrt([(b0**2 / q0 * ((np.arange(6) == i) - b0[i]) ** 2).sum() / k for i in range(6)])
    assert (np.abs(freq - b0) < 4.0 * se).all(), (freq, b0, se)
    counts_b = np.bincount(belief.sample(k, np.random.default_rng(7))[0][:, 0], minlength=6)
    assert abs(counts_b[0] / k - 0.05) < 0.01  # without a proposal: the belief


# ---------------------------------------------------------------------- losses
def test_critic_loss_and_kl_by_hand() -> None:
    pred = torch.tensor([1.0, 2.0, 3.0])
    target = torch.tensor([0.0, 2.0, 5.0])
    assert float(critic_loss(pred, target)) == pytest.approx(5.0 / 3.0)
    with pytest.raises(ValueError):
        critic_loss(pred, target[:2])
    w = torch.tensor([[[0.5, 0.5], [0.9, 0.1]]])
    b = torch.tensor([[[0.25, 0.75], [0.5, 0.5]]])
    kl0 = 0.5 * math.log(2.0) + 0.5 * math.log(0.5 / 0.75)
    kl1 = 0.9 * math.log(1.8) + 0.1 * math.log(0.2)
    both = torch.tensor([[True, True]])
    assert float(attention_kl(w, b, both)[0]) == pytest.approx(kl0 + kl1)
    assert float(attention_kl(w, b, torch.tensor([[True, False]]))[0]) == pytest.approx(kl0)
    values = torch.tensor([-1.0])
    lg = generator_loss(values, w, b, both, kl_coef=0.5)
    assert float(lg) == pytest.approx(-1.0 + 0.5 * (kl0 + kl1))


def _inputs(batch: int = 4, seed: int = 0) -> LeaderInputs:
    g = np.random.default_rng(seed)
    belief = g.dirichlet(np.ones(182), size=(batch, 2))
    slots = np.zeros((batch, 2, len(SlotFeature)))
    slots[:, 0, SlotFeature.ACTIVE] = 1.0
    slots[:, 0, SlotFeature.VISIBLE] = 1.0
    slots[:, 0, SlotFeature.X_FWD] = g.uniform(5, 30, batch)
    slots[:, 0, SlotFeature.Y_LEFT] = g.uniform(-6, 6, batch)
    slots[:, 0, SlotFeature.SPEED] = 1.2
    ego = np.stack([g.uniform(0, 10, batch), g.uniform(-1, 1, batch)], axis=1)
    return LeaderInputs.of(belief, slots, ego)


def test_generator_gradient_runs_through_the_critic() -> None:
    torch.manual_seed(0)
    net = LeaderNet()
    inputs = _inputs()
    w = net.generator(inputs)
    generator_loss(net.critic(inputs, w), w, inputs.belief, inputs.active, 0.0).backward()
    grads = [p.grad for p in net.generator.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 1e-6
    # The reference's mistake: a detached attention gives the generator nothing.
    net.zero_grad(set_to_none=True)
    w = net.generator(inputs).detach()
    generator_loss(net.critic(inputs, w), w, inputs.belief, inputs.active, 0.0).backward()
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0.0
               for p in net.generator.parameters())  # fmt: skip


def test_generator_starts_at_the_belief_and_keeps_its_support() -> None:
    net = LeaderNet(LeaderNetConfig(mix=0.2))
    inputs = _inputs()
    w = net.generator(inputs)
    torch.testing.assert_close(w, inputs.belief)  # zero-initialised shift: w = b
    noise = torch.randn(inputs.belief.shape) * 5.0
    w = net.generator(inputs, noise)
    torch.testing.assert_close(w.sum(-1), torch.ones(4, 2))
    assert bool((w[:, 0] >= 0.2 * inputs.belief[:, 0] - 1e-7).all())  # b / w <= 1 / mix
    torch.testing.assert_close(w[:, 1], inputs.belief[:, 1])  # untracked slot: w = b


def test_observation_features_in_the_ego_frame() -> None:
    belief = _tracked_belief()
    ego = np.zeros(len(Ego))
    ego[[Ego.X, Ego.Y, Ego.YAW, Ego.SPEED]] = [50.0, -6.3, math.pi / 2, 4.0]
    hist = np.array([[[60.0, -6.0], [0.0, 0.0]], [[60.0, -6.3], [0.0, 0.0]]])
    vis = np.array([[True, False], [True, False]])
    b, s, e = observation_features(belief, ego, hist, vis, vis[-1])
    assert b.shape == (2, 182) and s.shape == (2, len(SlotFeature))
    # The pedestrian 10 m in +x is, for an ego facing +y, 10 m to its right.
    assert s[0, SlotFeature.X_FWD] == pytest.approx(0.0, abs=1e-5)
    assert s[0, SlotFeature.Y_LEFT] == pytest.approx(-10.0)
    assert s[0, SlotFeature.VEL_FWD] == pytest.approx(-1.2)  # walking in -y at 1.2 m/s
    assert s[1, SlotFeature.ACTIVE] == 0.0 and not s[1, 1:].any()
    np.testing.assert_allclose(e, [4.0, math.pi / 2])


# ---------------------------------------------------------------------- agent and training
def _small_train_config(out: Path, episodes: int) -> TrainConfig:
    return TrainConfig(
        method="leader", episodes=episodes, out_dir=str(out), families=("S1",),
        num_scenarios=30, max_trials=8, time_budget_s=5.0, max_depth=10, checkpoint_every=1,
        lr=1e-3,
    )  # fmt: skip


def test_short_episode_runs_without_fallback_and_times_the_attention() -> None:
    torch.manual_seed(3)
    net = LeaderNet()
    for p in net.generator.score[-1].parameters():  # a generator that moves w off b
        torch.nn.init.normal_(p, std=0.5)
    cfg = planner_config(_small_train_config(Path("unused"), 1))
    agent = LeaderAgent(net, cfg, collect=True)
    sim = Simulator()
    nnet: list[float] = []
    fallbacks: list[str] = []

    def on_step(rec: object, dec: Decision) -> None:
        assert dec.planner is not None
        nnet.append(dec.planner.stats.get("NNET", -1.0))
        fallbacks.append(dec.fallback or "")

    out = run_episode(sim, parse_scene_id("S9/test/0000"), agent, max_steps=12, on_step=on_step)
    assert out.steps == 12
    # No decision fell back for the planner's or the attention's sake (a cold hybrid A* on
    # a loaded machine may hit its time cap; that is the pipeline's own, recorded fallback).
    assert not [f for f in fallbacks if f and "hybrid A*" not in f], fallbacks
    assert sum("hybrid A*" in f for f in fallbacks) <= 1
    assert agent.samples, "a tracked pedestrian gives training samples"
    s = agent.samples[-1]
    assert np.abs(s.w - s.belief).max() > 1e-3
    assert math.isfinite(s.value)
    assert all(t >= 0.0 for t in nnet) and max(nnet) > 0.0


def test_two_episode_training_writes_a_checkpoint_the_factory_loads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = tmp_path / "run"
    cfg = _small_train_config(run, 2)
    settings = LeaderSettings(min_buffer=2, steps_per_episode=2, batch_size=16)
    res = train_leader(cfg, settings)
    assert res.counters["episodes"] == 2 and res.counters["samples"] > 0
    assert res.checkpoint.exists() and (run / "log.jsonl").exists()
    net, counters = load_leader_net(res.checkpoint)
    assert counters["episodes"] == 2
    monkeypatch.setattr(leader_agent, "LEADER_CHECKPOINT", res.checkpoint)
    agent = make_leader(Simulator(), {"search.max_trials": "5"})
    assert agent.name == "leader" and agent.config.search.max_trials == 5
    torch.testing.assert_close(agent.net.state_dict(), net.state_dict())
    monkeypatch.setattr(leader_agent, "LEADER_CHECKPOINT", tmp_path / "nothing.pt")
    with pytest.raises(CheckpointError, match=r"nothing\.pt"):
        make_leader(Simulator())
    with pytest.raises(RunExistsError):
        train_leader(cfg, settings)

    # Resume: one more episode, the next scene of the order; none is repeated.
    more = _small_train_config(run, 3)
    res3 = train_leader(more, settings, resume=True)
    assert [e.episode for e in res3.episodes] == [3]
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    order = scene_order(more)
    assert [r["episode"] for r in rows] == [1, 2, 3]
    assert [r["scene_id"] for r in rows] == [order[i].scene_id for i in range(3)]
    assert len({r["scene_id"] for r in rows}) == 3


@pytest.mark.slow
def test_training_rounds_in_worker_processes_equal_the_same_rounds_in_process(
    tmp_path: Path,
) -> None:
    """Two collectors, four episodes in two rounds: the worker processes' run (weights,
    log, buffer) equals the same rounds driven in this process."""
    settings = LeaderSettings(min_buffer=2, steps_per_episode=2, batch_size=16)

    def cfg(out: str) -> TrainConfig:
        return dataclasses.replace(_small_train_config(tmp_path / out, 4), num_collectors=2,
                                   backend="process")  # fmt: skip

    procs = train_leader(cfg("procs"), settings)
    local = train_leader(cfg("local"), settings, processes=False)
    assert procs.counters["episodes"] == 4 and procs.counters["samples"] > 0
    assert {k: v for k, v in procs.counters.items() if k != "wall_ms"} == {
        k: v for k, v in local.counters.items() if k != "wall_ms"
    }

    def untimed(out: str) -> list[dict]:
        rows = [json.loads(x) for x in (tmp_path / out / "log.jsonl").read_text().splitlines()]
        for r in rows:
            r.pop("wall_s")
            r["planner"] = {k: v for k, v in r["planner"].items() if k not in ("PT", "NNET")}
        return rows

    assert untimed("procs") == untimed("local")
    torch.testing.assert_close(load_leader_net(procs.checkpoint)[0].state_dict(),
                               load_leader_net(local.checkpoint)[0].state_dict(),
                               rtol=0, atol=0)  # fmt: skip


def test_the_shipped_checkpoint_loads() -> None:
    net, counters = load_leader_net()
    assert counters["episodes"] > 0 and counters["samples"] > 0
    assert isinstance(net, LeaderNet) and not net.training


def test_leader_config_is_isdespotp_with_the_exo_proposals() -> None:
    cfg = leader_config()
    assert cfg.model.use_proposals and cfg.pipeline.render_image
    with pytest.raises(ValueError):
        LeaderAgent(LeaderNet(), explore_sigma=-1.0)


def test_cli_set_names_leaders_settings(tmp_path: Path, capsys) -> None:
    """``hyplan train --method leader --set``: an unknown field exits 2 naming
    LeaderSettings and its fields, before any run folder is made."""
    import argparse

    from hyplan.learning.cli import add_train_arguments, cmd_train

    p = argparse.ArgumentParser(prog="hyplan train")
    add_train_arguments(p)
    run = tmp_path / "run"
    args = p.parse_args(["--method", "leader", "--out", str(run), "--set", "bogus=1"])
    assert cmd_train(args) == 2
    assert "LeaderSettings has no field 'bogus'" in capsys.readouterr().err
    assert not run.exists()
