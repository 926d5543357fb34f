"""HyLEAR: the guidance rule, the SAC loss against a hand computation, the greedy actor,
training / checkpoint / resume, and an evaluation episode (REFERENCE.md 7)."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torchrl.data import Categorical
from torchrl.modules import ProbabilisticActor

from envs.actions import Action
from envs.scenarios import scene
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, ObservationHistory
from hyplan.agents.hylear import HyLEARAgent, load_hylear_actor, make_hylear
from hyplan.agents.learners import checkpoint_path
from hyplan.agents.loop import run_episode
from hyplan.checkpoint import CheckpointError, CheckpointMismatchError, load_checkpoint
from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import scene_order
from hyplan.learning.hylear import (
    SOURCE_KEY,
    HyLEARSettings,
    Source,
    collect_episode,
    export_checkpoint,
    guided_action,
    make_loss,
    make_planner,
    train_hylear,
)
from hyplan.learning.loop import RunExistsError
from hyplan.models.hylear import ACTOR_KIND, RUN_KIND, HyLEARActor, make_actor
from hyplan.models.navppo import build_x_in

SMALL = HyLEARSettings(warmup_steps=20, batch_size=8, buffer_size=400, update_every=4)


def _config(tmp_path: Path, episodes: int = 2, **kw) -> TrainConfig:
    return TrainConfig(method="hylear", episodes=episodes, out_dir=str(tmp_path / "run"),
                       reward="reference", num_scenarios=30, max_trials=2, families=("S4",),
                       checkpoint_every=1, record=False, **kw)  # fmt: skip


# -- the guidance rule ------------------------------------------------------------------


def test_warm_up_actions_are_uniform_and_then_the_planner_gets_80_percent() -> None:
    rng = np.random.default_rng(0)
    s = HyLEARSettings(warmup_steps=100)
    warm = [guided_action(rng, t % 100, 2, 0, s) for t in range(9000)]
    assert {src for _, src in warm} == {Source.WARMUP}
    freq = np.bincount([a for a, _ in warm], minlength=3) / len(warm)
    assert np.all(np.abs(freq - 1 / 3) < 0.02)  # 4 standard deviations
    n = 20000
    planner = rng.integers(3, size=n)
    drawn = [guided_action(rng, 100 + t, int(planner[t]), 0, s) for t in range(n)]
    acc = np.array([a for a, _ in drawn])
    src = np.array([int(x) for _, x in drawn])
    hit = acc == planner
    assert abs(hit.mean() - 0.8) < 0.0115  # sd 0.0028
    assert np.array_equal(hit, src == Source.PLANNER)
    assert set(np.unique(src)) == {Source.PLANNER, Source.OTHER}
    # the 20 %: each of the two other actions half of the time (reference: 0.1 / 0.1)
    others = (acc[~hit] - planner[~hit]) % 3
    assert abs((others == 1).mean() - 0.5) < 0.03


def test_otherwise_learner_executes_the_learners_action() -> None:
    rng = np.random.default_rng(1)
    s = HyLEARSettings(warmup_steps=0, otherwise="learner", guide_prob=0.8)
    drawn = [guided_action(rng, t, 0, 2, s) for t in range(5000)]
    acc = np.array([a for a, _ in drawn])
    src = np.array([int(x) for _, x in drawn])
    assert set(acc[src == Source.LEARNER]) == {2}
    assert abs((src == Source.LEARNER).mean() - 0.2) < 0.025
    never = HyLEARSettings(warmup_steps=0, guide_prob=0.0)
    assert all(guided_action(rng, t, 1, 1, never)[0] != 1 for t in range(200))


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="guide_prob"):
        HyLEARSettings(guide_prob=1.5)
    with pytest.raises(ValueError, match="otherwise"):
        HyLEARSettings(otherwise="planner")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="batch_size"):
        HyLEARSettings(batch_size=100, buffer_size=10)
    with pytest.raises(ValueError, match="n_step"):
        HyLEARSettings(n_step=0)
    with pytest.raises(ValueError, match="unobserved must be 'planner' or 'accelerate'"):
        HyLEARSettings(unobserved="brake")  # type: ignore[arg-type]


# -- the SAC loss, by hand --------------------------------------------------------------


def _constant_nets(logits: list[float]) -> tuple[ProbabilisticActor, TensorDictModule]:
    lin = nn.Linear(2, 3)
    actor = ProbabilisticActor(
        TensorDictModule(lin, in_keys=["obs"], out_keys=["logits"]), in_keys=["logits"],
        out_keys=["acc"], spec=Categorical(3), distribution_class=CategoricalDist,
    )  # fmt: skip
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.copy_(torch.tensor(logits))
    return actor, TensorDictModule(nn.Linear(2, 3), in_keys=["obs"], out_keys=["action_value"])


# The training loop attaches TorchRL's SoftUpdate to the loss (train_hylear); this test
# checks the loss alone against the hand computation, so TorchRL's notice that no target
# updater is attached does not apply.
@pytest.mark.filterwarnings("ignore:No target network updater:UserWarning")
def test_sac_loss_equals_the_hand_computation() -> None:
    pi = [0.5, 0.25, 0.25]
    actor, qvalue = _constant_nets([math.log(p) for p in pi])
    gamma = 0.9
    loss = make_loss(HyLEARSettings(), gamma, actor, qvalue)
    q = {"qvalue_network_params": [[1.0, 2.0, 3.0], [2.0, 1.0, 4.0]],
         "target_qvalue_network_params": [[0.5, 1.0, 2.0], [1.0, 0.0, 3.0]]}  # fmt: skip
    with torch.no_grad():
        for name, rows in q.items():
            params = getattr(loss, name)
            params["module", "weight"].data.zero_()
            params["module", "bias"].data.copy_(torch.tensor(rows))
    obs = torch.randn(2, 2)
    batch = TensorDict({
        "obs": obs, "acc": torch.tensor([1, 2]),
        "next": {"obs": torch.randn(2, 2), "reward": torch.tensor([[0.5], [-1.0]]),
                 "done": torch.tensor([[False], [True]]),
                 "terminated": torch.tensor([[False], [True]])},
    }, [2])  # fmt: skip
    out = loss(batch)

    alpha = 1.0  # alpha_init
    tgt = q["target_qvalue_network_params"]
    v_next = sum(p * (min(tgt[0][a], tgt[1][a]) - alpha * math.log(p)) for a, p in enumerate(pi))
    y = [0.5 + gamma * v_next, -1.0]  # the second transition is terminal
    qs = q["qvalue_network_params"]
    loss_q = np.mean([sum((qs[j][a] - y[i]) ** 2 for j in range(2))
                      for i, a in enumerate([1, 2])])  # fmt: skip
    loss_actor = sum(p * (alpha * math.log(p) - min(qs[0][a], qs[1][a])) for a, p in enumerate(pi))
    neg_entropy = sum(p * math.log(p) for p in pi)
    target_entropy = 0.98 * math.log(3)
    loss_alpha = -math.log(alpha) * (neg_entropy + target_entropy)  # 0 at alpha = 1
    assert float(out["loss_qvalue"].detach()) == pytest.approx(loss_q, rel=1e-5)
    assert float(out["loss_actor"].detach()) == pytest.approx(loss_actor, rel=1e-5)
    assert float(out["loss_alpha"].detach()) == pytest.approx(loss_alpha, abs=1e-7)
    assert float(out["entropy"]) == pytest.approx(-neg_entropy, rel=1e-5)
    # the temperature's gradient has the sign that moves entropy towards the target
    (out["loss_alpha"]).backward()
    assert float(loss.log_alpha.grad) == pytest.approx(-(neg_entropy + target_entropy), rel=1e-5)

    # an n-step transition's bootstrap is discounted by gamma ** steps_to_next_obs
    batch["steps_to_next_obs"] = torch.tensor([[3], [1]])
    y3 = [0.5 + gamma**3 * v_next, -1.0]
    loss_q3 = np.mean([sum((qs[j][a] - y3[i]) ** 2 for j in range(2))
                       for i, a in enumerate([1, 2])])  # fmt: skip
    assert float(loss(batch)["loss_qvalue"].detach()) == pytest.approx(loss_q3, rel=1e-5)


def test_a_fixed_temperature_does_not_learn() -> None:
    actor, qvalue = _constant_nets([0.0, 0.0, 0.0])
    loss = make_loss(HyLEARSettings(fixed_alpha=True, alpha_init=0.002), 0.9, actor, qvalue)
    assert float(loss.log_alpha) == pytest.approx(math.log(0.002))
    assert all(p is not loss.log_alpha for p in loss.parameters())


# -- the greedy actor at test -----------------------------------------------------------


def _first_observation(sim: Simulator, scene_id: tuple[str, str, int]) -> AgentObservation:
    sc = scene(*scene_id)
    state = sim.reset([sc])
    obs = sim.observe(state)
    hist = ObservationHistory(sim.config.perception.history_len, sim.config.max_exo)
    hist.push(obs)
    return AgentObservation.from_history(sc.family, state, obs, hist)


def test_greedy_action_is_the_argmax_of_the_actor() -> None:
    torch.manual_seed(0)
    sim = Simulator()
    view = _first_observation(sim, ("S4", "test", 0))
    actor = HyLEARActor()
    agent = HyLEARAgent(actor, sim.config)
    agent.reset()
    dec = agent.act(view)
    x_in = build_x_in(torch.tensor([0.0]), torch.tensor([int(Action.MAINTAIN)]),
                      torch.tensor([view.speed_mps]))  # fmt: skip
    with torch.no_grad():
        logits = actor(torch.from_numpy(dec.image)[None], x_in)[0]
    assert dec.acc == int(torch.argmax(logits))
    np.testing.assert_allclose(dec.pi, torch.softmax(logits, -1).numpy(), rtol=1e-5)
    for forced in (Action.DECELERATE, Action.ACCELERATE):
        with torch.no_grad():
            bias = torch.zeros(3)
            bias[int(forced)] = 50.0
            actor.head[-1].bias.copy_(bias)
        agent.reset()
        assert agent.act(view).acc == int(forced)
    assert agent.name == "hylear"


# -- collection, training, checkpoints, resume ------------------------------------------


def test_collection_records_who_chose_each_action(tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    s = HyLEARSettings(warmup_steps=5, guide_prob=1.0, batch_size=8, buffer_size=400)
    stored: list[TensorDict] = []
    ep = collect_episode(Simulator(cfg.sim_config()), scene("S4", "train", 0),
                         make_planner(cfg, s), make_actor(), s, np.random.default_rng(0), 0,
                         stored.append, seed=0)  # fmt: skip
    src = [int(t[SOURCE_KEY]) for t in stored]
    assert src[:5] == [Source.WARMUP] * 5
    assert set(src[5:]) == {Source.PLANNER}
    term = [bool(t["next", "terminated"]) for t in stored]
    assert not any(term[:-1])
    assert len(stored) == ep.length - (0 if ep.goal or ep.crash else 1)
    # the next input of a transition is the input of the one that follows it
    assert torch.equal(stored[0]["next", "intention_image"], stored[1]["intention_image"])
    assert torch.equal(stored[0]["next", "x_in"], stored[1]["x_in"])
    assert stored[1]["x_in"][1:4].argmax() == int(stored[0]["acc"])  # one-hot acc_{t-1}

    # the same episode with 3-step transitions: rewards summed with discount, the input
    # 3 decisions later as the next one, shorter windows at the episode's end
    s3 = dataclasses.replace(s, n_step=3)
    gamma = 0.9
    nstep: list[TensorDict] = []
    ep3 = collect_episode(Simulator(cfg.sim_config()), scene("S4", "train", 0),
                          make_planner(cfg, s3), make_actor(), s3, np.random.default_rng(0),
                          0, nstep.append, seed=0, gamma=gamma)  # fmt: skip
    assert ep3.length == ep.length and len(nstep) == len(stored)
    r1 = [float(t["next", "reward"]) for t in stored]
    n = len(stored)
    for t in range(n):
        k = min(3, n - t)
        assert int(nstep[t]["acc"]) == int(stored[t]["acc"])
        assert int(nstep[t]["steps_to_next_obs"]) == k
        assert float(nstep[t]["next", "reward"]) == pytest.approx(
            sum(gamma**i * r1[t + i] for i in range(k)), abs=1e-6
        )
        assert torch.equal(nstep[t]["next", "x_in"], stored[t + k - 1]["next", "x_in"])
        assert bool(nstep[t]["next", "terminated"]) == bool(stored[t + k - 1]["next", "terminated"])


def test_unobserved_accelerate_guides_with_accelerate_while_no_exo_agent_is_visible(
    tmp_path: Path,
) -> None:
    """The reference's training rule: the guide is IS-DESPOT's action while an exo agent is
    visible and ACCELERATE otherwise (guide_prob 1: every executed action is the guide's)."""
    cfg = _config(tmp_path)
    s = HyLEARSettings(warmup_steps=0, guide_prob=1.0, unobserved="accelerate")
    planner = make_planner(cfg, s)
    seen: list[tuple[bool, int]] = []
    plan = planner.plan

    def spy(view):
        acc, steer, rec = plan(view)
        seen.append((bool(np.any(view.exo_visible)), int(acc)))
        return acc, steer, rec

    planner.plan = spy  # type: ignore[method-assign]
    stored: list[TensorDict] = []
    ep = collect_episode(Simulator(cfg.sim_config()), scene("S4", "train", 0), planner,
                         make_actor(), s, np.random.default_rng(0), 0, stored.append,
                         seed=0)  # fmt: skip
    executed = [int(t["acc"]) for t in stored]
    expected = [acc if visible else int(Action.ACCELERATE) for visible, acc in seen]
    assert executed == expected[: len(executed)] and len(seen) == ep.length
    visible = [v for v, _ in seen]
    assert any(visible) and not all(visible)  # both cases occur in this scene
    assert any(not v and a != int(Action.ACCELERATE) for v, a in seen)  # the rule mattered


@pytest.mark.slow
def test_training_rounds_in_worker_processes_equal_the_same_rounds_in_process(
    tmp_path: Path,
) -> None:
    """Two collectors, four episodes in two rounds (the learner's sampled actions, so the
    episodes' own torch streams matter): the worker processes' run (the loss module's
    state, counters, log) equals the same rounds in this process; every episode's
    decisions get their updates."""
    settings = dataclasses.replace(SMALL, otherwise="learner")

    def run(out: str, processes: bool):
        cfg = TrainConfig(method="hylear", episodes=4, out_dir=str(tmp_path / out),
                          reward="reference", num_scenarios=30, max_trials=2,
                          families=("S4",), checkpoint_every=1, record=False,
                          num_collectors=2, backend="process")  # fmt: skip
        return train_hylear(cfg, settings, processes=processes)

    procs, local = run("procs", True), run("local", False)
    strip = {"wall_ms"}
    assert {k: v for k, v in procs.counters.items() if k not in strip} == {
        k: v for k, v in local.counters.items() if k not in strip
    }
    frames = procs.counters["frames"]
    # one update per update_every decisions after the warm-up, as in one process
    expected = sum(1 for t in range(1, frames + 1)
                   if t > settings.warmup_steps and t % settings.update_every == 0)  # fmt: skip
    assert procs.counters["updates"] == expected > 0

    def untimed(res) -> list[dict]:
        rows = [json.loads(x) for x in res.log.read_text().splitlines()]
        for r in rows:
            r.pop("wall_s")
            r["planner"] = {k: v for k, v in r["planner"].items() if k not in ("PT", "NNET")}
        return rows

    assert untimed(procs) == untimed(local)
    a = load_checkpoint(procs.checkpoint, allow_version_mismatch=True).model
    b = load_checkpoint(local.checkpoint, allow_version_mismatch=True).model
    for k, v in a.items():
        torch.testing.assert_close(b[k], v, rtol=0, atol=0)


def test_training_resume_export_and_the_factory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _config(tmp_path, episodes=2)
    res = train_hylear(cfg, SMALL)
    assert res.counters["episodes"] == 2 and res.counters["updates"] > 0
    ckpt = load_checkpoint(res.checkpoint, allow_version_mismatch=True)
    assert ckpt.kind == RUN_KIND and ckpt.optimizer is not None
    with pytest.raises(RunExistsError):
        train_hylear(cfg, SMALL)
    with pytest.raises(CheckpointMismatchError, match="guide_prob"):
        train_hylear(cfg, dataclasses.replace(SMALL, guide_prob=0.5), resume=True)

    more = _config(tmp_path, episodes=3)
    res2 = train_hylear(more, SMALL, resume=True)
    assert res2.counters["episodes"] == 3 and len(res2.episodes) == 1
    rows = [json.loads(line) for line in res.log.read_text().splitlines()]
    order = scene_order(more)
    assert [r["scene_id"] for r in rows] == [sc.scene_id for sc in order[:3]]
    assert [r["episode"] for r in rows] == [1, 2, 3]
    assert all(0.0 <= r["planner"]["planner_share"] <= 1.0 for r in rows)

    shipped = export_checkpoint(res2.checkpoint, tmp_path / "hylear.pt")
    exported = load_checkpoint(shipped, allow_version_mismatch=True)
    assert exported.kind == ACTOR_KIND and exported.optimizer is None
    monkeypatch.setattr("hyplan.agents.hylear.checkpoint_path", lambda method: shipped)
    agent = make_hylear(Simulator())
    assert agent.training_days == pytest.approx(res2.counters["wall_ms"] / 86_400_000.0)
    assert agent.prev_reward_config.reward == cfg.sim_config().reward
    trained = load_checkpoint(res2.checkpoint, allow_version_mismatch=True).model
    for k, v in agent.net.state_dict().items():
        assert torch.equal(v, trained[f"actor_network_params.module.0.module.{k}"])

    # a second phase from the first one's networks (no update: the buffer never fills)
    phase2 = dataclasses.replace(_config(tmp_path, episodes=1), out_dir=str(tmp_path / "p2"),
                                 init_from=str(res2.checkpoint))  # fmt: skip
    s2 = dataclasses.replace(SMALL, fixed_alpha=True, alpha_init=0.002, otherwise="learner",
                             batch_size=400, n_step=2)  # fmt: skip
    res3 = train_hylear(phase2, s2)
    assert res3.counters["episodes"] == 1 and res3.counters["updates"] == 0
    second = load_checkpoint(res3.checkpoint, allow_version_mismatch=True).model
    for k, v in trained.items():
        if k.startswith("target_qvalue"):  # the new phase's targets: copies of the online nets
            assert torch.equal(second[k], trained[k.removeprefix("target_")]), k
        elif k != "log_alpha":
            assert torch.equal(second[k], v), k
    assert float(second["log_alpha"]) == pytest.approx(math.log(0.002))
    # reinit_actor: the earlier phase's Q networks, the actor as freshly initialised
    phase3 = dataclasses.replace(phase2, out_dir=str(tmp_path / "p3"))
    s3 = dataclasses.replace(s2, reinit_actor=True)
    third = load_checkpoint(train_hylear(phase3, s3).checkpoint,
                            allow_version_mismatch=True).model  # fmt: skip
    torch.manual_seed(phase3.seed)
    fresh = make_loss(s3, phase3.gamma).state_dict()
    actor_keys = [k for k in trained if k.startswith("actor_network_params")]
    assert actor_keys and all(torch.equal(third[k], fresh[k]) for k in actor_keys)
    assert not all(torch.equal(third[k], trained[k]) for k in actor_keys)
    for k in trained:
        if k.startswith("qvalue_network_params"):
            assert torch.equal(third[k], trained[k]), k
    both = export_checkpoint(res3.checkpoint, tmp_path / "both.pt", earlier=[shipped])
    exported2 = load_checkpoint(both, allow_version_mismatch=True)
    for key in ("episodes", "frames", "wall_ms"):
        assert exported2.counters[key] == res2.counters[key] + res3.counters[key]
    assert [ph["counters"]["episodes"] for ph in exported2.extra["phases"]] == [3, 1]
    with pytest.raises(CheckpointMismatchError, match="kind"):
        export_checkpoint(res3.checkpoint, tmp_path / "x.pt",
                          earlier=[checkpoint_path("navppo")])  # fmt: skip


def test_missing_or_foreign_checkpoints_are_refused(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match=re.escape(str(missing))):
        load_hylear_actor(missing)
    with pytest.raises(CheckpointMismatchError, match="kind"):
        load_hylear_actor(checkpoint_path("navppo"))


def test_a_shipped_evaluation_episode_runs_without_fallback() -> None:
    sim = Simulator()
    agent = make_hylear(sim)
    out = run_episode(sim, scene("S1", "test", 0), agent, max_steps=12)
    assert out.steps == 12 and out.fallbacks == 0
    assert agent.training_days is not None and agent.training_days > 0


def test_alpha_lr_gives_the_temperature_its_own_learning_rate(tmp_path: Path) -> None:
    """With ``alpha_lr`` the temperature's log is a second Adam group at that rate; it moved
    by about that rate per update (Adam's step is about lr while the gradient keeps its sign)."""
    s = dataclasses.replace(SMALL, alpha_lr=0.05, alpha_init=0.1, target_entropy_ratio=0.01)
    res = train_hylear(_config(tmp_path, episodes=1), s)
    ckpt = load_checkpoint(res.checkpoint, allow_version_mismatch=True)
    assert ckpt.optimizer is not None
    groups = ckpt.optimizer["param_groups"]
    assert [g["lr"] for g in groups] == [pytest.approx(3e-4), pytest.approx(0.05)]
    assert len(groups[1]["params"]) == 1
    updates = res.counters["updates"]
    moved = abs(float(ckpt.model["log_alpha"]) - math.log(0.1))
    assert updates > 0 and 0.5 * 0.05 * updates < moved <= 1.01 * 0.05 * updates
    with pytest.raises(ValueError, match="alpha_lr must be > 0"):
        HyLEARSettings(alpha_lr=0.0)


def _train_args(*argv: str):
    import argparse

    from hyplan.learning.cli import add_train_arguments

    p = argparse.ArgumentParser(prog="hyplan train")
    add_train_arguments(p)
    return p.parse_args(list(argv))


def test_cli_set_gives_hylear_its_settings_and_refuses_bad_ones(tmp_path: Path, capsys) -> None:
    """``hyplan train --method hylear --set FIELD=VALUE``: the run's settings (stored with
    its checkpoint) are the defaults with those fields replaced; an unknown field, a bad
    value, or ``--set`` for a method without settings exits 2 naming it, creating nothing."""
    from hyplan.learning.cli import cmd_train

    run = tmp_path / "run"
    base = ["--method", "hylear", "--episodes", "1", "--families", "S4", "--out", str(run),
            "--num-scenarios", "30", "--max-trials", "2", "--reward", "reference",
            "--no-record"]  # fmt: skip
    assert cmd_train(_train_args(*base, "--set", "bogus=1")) == 2
    assert "HyLEARSettings has no field 'bogus'" in capsys.readouterr().err
    assert cmd_train(_train_args(*base, "--set", "unobserved=brake")) == 2
    assert "--set unobserved=brake: not one of planner, accelerate" in capsys.readouterr().err
    nav = ["--method", "navppo", "--out", str(run), "--set", "n_step=2"]
    assert cmd_train(_train_args(*nav)) == 2
    assert "method 'navppo' has no settings" in capsys.readouterr().err
    assert not run.exists()
    sets = ["warmup_steps=5", "batch_size=8", "buffer_size=400", "n_step=2", "alpha_lr=0.01",
            "unobserved=accelerate"]  # fmt: skip
    assert cmd_train(_train_args(*base, *[a for s in sets for a in ("--set", s)])) == 0
    saved = load_checkpoint(run / "checkpoint.pt", allow_version_mismatch=True).extra["hylear"]
    assert (saved["n_step"], saved["alpha_lr"], saved["unobserved"]) == (2, 0.01, "accelerate")
    assert saved["guide_prob"] == HyLEARSettings().guide_prob  # the rest: the defaults
