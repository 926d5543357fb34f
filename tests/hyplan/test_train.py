"""The training recipe (paper Alg. 3): runs, checkpoints, logs, resume, the learners'
[B, T] batches (episode bookkeeping, slot minibatches, the update), HyPlan policy."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from envs.scenarios import scenes
from envs.torchrl_env import CTS2Env
from hyplan.checkpoint import CheckpointMismatchError, load_checkpoint
from hyplan.keys import PLANNER_STATS
from hyplan.learning import (
    CHECKPOINT_NAME,
    LOG_NAME,
    PLOT_NAME,
    RunExistsError,
    TrainConfig,
    checkpoint_kind,
    export_checkpoint,
    train,
)
from hyplan.models.navppo import NavPPOConfig, make_navppo
from hyplan.perception import family_of

torch.set_num_threads(1)
# Short episodes: S1 scenes end at the goal in about 50 decisions.
FAST = {"families": ("S1",), "checkpoint_every": 1}
TINY_PLANNER = {"num_scenarios": 16, "max_trials": 2, "time_budget_s": 30.0, "max_depth": 5}
# The learners' batches: 2 scene slots x 16 steps, 2 minibatches of one slot.
TINY_BATCH = {"num_envs": 2, "rollout_len": 16, "minibatches": 2}


def _cfg(tmp: Path, method: str, episodes: int, **kw) -> TrainConfig:
    extra = TINY_PLANNER if method == "hyplan" else TINY_BATCH
    return TrainConfig(
        method=method, episodes=episodes, out_dir=str(tmp), **FAST, **{**extra, **kw}
    )


@pytest.mark.parametrize("method", ["navppo", "nava2c", "hyplan"])
def test_two_episodes_write_checkpoint_log_and_plot(tmp_path: Path, method: str) -> None:
    res = train(_cfg(tmp_path, method, 2, entropy_coef_final=0.0))
    c = res.counters
    rows = [json.loads(x) for x in (tmp_path / LOG_NAME).read_text().splitlines()]
    if method == "hyplan":  # one episode per update
        assert c["episodes"] == 2 and c["updates"] == 2
        assert c["frames"] == sum(e.length for e in res.episodes) > 0
    else:  # one update per [2, 16] batch; the batch that ends the 2nd episode is the last
        assert 2 <= c["episodes"] <= 3 and c["frames"] == 32 * c["updates"]
        assert sum(e.length for e in res.episodes) <= c["frames"]
        assert c["frames"] - sum(e.length for e in res.episodes) < 2 * 100  # in flight
        # Entropy annealed linearly from 0.01 to 0 over the episodes: 0.01 at the start.
        assert rows[0]["losses"]["entropy_coef"] == pytest.approx(0.01)
    assert [r["episode"] for r in rows] == list(range(1, c["episodes"] + 1))
    assert len(res.episodes) == c["episodes"]
    assert all(np.isfinite(r["ret"]) and r["losses"] for r in rows)
    ckpt = load_checkpoint(tmp_path / CHECKPOINT_NAME, config=NavPPOConfig(),
                           kind=checkpoint_kind(method))  # fmt: skip
    assert ckpt.counters == c and ckpt.optimizer is not None
    assert (tmp_path / PLOT_NAME).stat().st_size > 1000
    shipped = export_checkpoint(tmp_path / CHECKPOINT_NAME, tmp_path / "ship" / f"{method}.pt")
    assert shipped.stat().st_size < 5 * 2**20  # no optimizer state
    from hyplan.agents.learners import load_network

    net = load_network(method, shipped)
    for k, v in net.state_dict().items():
        assert torch.equal(v, ckpt.model[k])
    if method == "hyplan":
        assert "loss_critic" in rows[0]["losses"] and "kl_planner" in rows[0]["losses"]
        assert {"pt_ms", "ptn", "bnn", "nnet_ms"} <= set(rows[0]["planner"])
        assert rows[0]["planner"]["ptn"] <= TINY_PLANNER["max_trials"]


@pytest.mark.slow  # four HyPlan episodes, about 25 s
def test_hyplan_resume_continues_exactly(tmp_path: Path) -> None:
    # One scene after the other, a trial cap and a budget that does not bind: bit-exact.
    straight = train(_cfg(tmp_path / "a", "hyplan", 2))
    train(_cfg(tmp_path / "b", "hyplan", 1))
    resumed = train(_cfg(tmp_path / "b", "hyplan", 2), resume=True)
    a = load_checkpoint(tmp_path / "a" / CHECKPOINT_NAME)
    b = load_checkpoint(tmp_path / "b" / CHECKPOINT_NAME)
    for k in ("episodes", "frames", "updates"):
        assert a.counters[k] == b.counters[k]
    assert [e.scene_id for e in resumed.episodes] == [straight.episodes[1].scene_id]
    assert resumed.episodes[0].ret == straight.episodes[1].ret
    for k, v in a.model.items():
        assert torch.equal(v, b.model[k]), k  # bit-exact weights after the second update
    log = (tmp_path / "b" / LOG_NAME).read_text().splitlines()
    assert len(log) == 2  # the resumed run appends to the log


def test_learner_resume_continues_the_scene_order(tmp_path: Path) -> None:
    from hyplan.learning import scene_order
    from hyplan.learning.loop import SCENE_STARTS_KEY

    first = train(_cfg(tmp_path, "navppo", 2, ppo_epochs=1))
    ckpt = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    (started,) = ckpt.extra[SCENE_STARTS_KEY]  # one collector
    order = [s.scene_id for s in scene_order(_cfg(tmp_path, "navppo", 2))]
    done_before = ckpt.counters["episodes"]
    # Two slots: the first batch starts scenes 0 and 1, every episode end starts the next
    # (seen by the learner in the next step, so possibly not yet for the last batch's end).
    assert done_before + 1 <= started <= done_before + 2
    assert {e.scene_id for e in first.episodes} <= set(order[:started])
    resumed = train(_cfg(tmp_path, "navppo", done_before + 2, ppo_epochs=1), resume=True)
    again = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert again.counters["episodes"] == done_before + len(resumed.episodes)
    assert again.counters["frames"] == 32 * again.counters["updates"]
    assert again.counters["updates"] > ckpt.counters["updates"]
    # The resumed slots start at the next scenes of the order: no scene is driven twice,
    # the in-flight episodes of the checkpoint are dropped.
    (now,) = again.extra[SCENE_STARTS_KEY]
    assert started + 1 + len(resumed.episodes) <= now <= started + 2 + len(resumed.episodes)
    new = [e.scene_id for e in resumed.episodes]
    assert new and set(new) <= set(order[started:now])
    rows = [json.loads(x) for x in (tmp_path / LOG_NAME).read_text().splitlines()]
    assert [r["episode"] for r in rows] == list(range(1, again.counters["episodes"] + 1))
    assert len({r["scene_id"] for r in rows}) == len(rows)


def test_resume_with_another_config_fails(tmp_path: Path) -> None:
    train(_cfg(tmp_path, "navppo", 1))
    with pytest.raises(CheckpointMismatchError, match="lr"):
        train(_cfg(tmp_path, "navppo", 2, lr=1e-3), resume=True)
    with pytest.raises(CheckpointMismatchError, match="kind"):
        train(_cfg(tmp_path, "nava2c", 2), resume=True)
    bigger = dataclasses.replace(_cfg(tmp_path, "navppo", 2), net=NavPPOConfig(lstm_hidden=64))
    with pytest.raises(CheckpointMismatchError, match="lstm_hidden"):
        train(bigger, resume=True)


def _first_observation() -> tuple[Any, dict]:
    from hyplan.agents import AgentObservation

    env = CTS2Env(scene_pool=scenes(["S1"], "train")[:1])
    td = env.reset()
    for _ in range(4):  # a few steps so that the ego moves and the tree branches
        td.set("acc", torch.tensor(2))
        td.set("steer", torch.zeros(1))
        td = env.step(td)["next"]
    obs = AgentObservation(
        family_of(int(td["layout_id"])), td["ego"].double().numpy(), td["exo_pos"].double().numpy(),
        td["exo_visible"].numpy(), td["exo_hist"].double().numpy(),
        td["exo_hist_visible"].numpy(), float(td["time_s"]),
        prev_reward=float(td["prev_reward"]), prev_acc=int(td["prev_acc"]),
    )  # fmt: skip
    return obs, {"prev_reward": float(td["prev_reward"]), "prev_acc": int(td["prev_acc"])}


def _decide(agent, obs, net):
    """One decision from the episode's first LSTM state."""
    h, c = net.initial_state(1)
    return agent.act(dataclasses.replace(obs, recurrent=(h[0], c[0])))


def test_planner_pi_and_one_critic_call_per_expansion() -> None:
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig

    torch.manual_seed(0)
    net = make_navppo().net
    with torch.no_grad():
        net.critic_head.module.linear.bias.fill_(2.0)  # optimistic: U > L_tr, trials go deep
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=6, time_budget_s=30.0)
    planner = HyPlanAgent(net, cfg)
    planner.reset(None, 0)
    calls = {"n": 0, "nodes": 0}
    inner = net.evaluate_nodes_with_state

    def counting(images, x_in, hidden, passes=None):
        calls["n"] += 1
        calls["nodes"] += images.shape[0]
        return inner(images, x_in, hidden, passes)

    net.evaluate_nodes_with_state = counting  # type: ignore[method-assign]
    obs, _ = _first_observation()
    dec = _decide(planner, obs, net)
    st = dec.info["stats"]
    assert st["num_expansions"] >= 2
    assert calls["n"] == st["num_bound_calls"] == st["num_expansions"] + 1  # + the root
    assert calls["nodes"] == st["bnn"]  # every node exactly once
    assert dec.pi.shape == (3,) and (dec.pi > 0).all() and dec.pi.sum() == pytest.approx(1.0)
    assert dec.value is not None and planner.hidden[0].shape == (128,)
    assert set(PLANNER_STATS) <= set(dec.planner.stats)  # Table II names, plus pi_entropy


def test_upper_bound_is_never_below_ltr() -> None:
    from hyplan.agents.critic import NodeCritic
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig

    torch.manual_seed(0)
    net = make_navppo().net
    with torch.no_grad():
        net.critic_head.module.linear.bias.fill_(-1e3)  # a pessimistic critic
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=4, time_budget_s=30.0)
    planner = HyPlanAgent(net, cfg)
    planner.reset(None, 0)
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    critic: NodeCritic = planner.critic
    upper = critic.upper

    def spy(query):
        u = upper(query)
        seen.append((u, np.array(query.lower)))  # L_tr: the search's lower bound
        return u

    critic.upper = spy  # type: ignore[method-assign]
    obs, _ = _first_observation()
    dec = _decide(planner, obs, net)
    assert seen  # (backups may still clip: L_tr of a parent is not a true lower bound)
    for u, ltr in seen:
        np.testing.assert_array_equal(u, ltr)  # V = -1000 < L_tr everywhere: U = L_tr
    assert dec.value < -900


def test_a_confidence_blends_the_lower_bound() -> None:
    """With ``prune`` the critic hands phi to the search with U, and the search stores
    ``L = (1 - phi) L_tr + phi U`` for every new node."""
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
    from planners.model import UpperBound

    torch.manual_seed(0)
    net = make_navppo().net
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=3, time_budget_s=30.0)
    uppers: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    planner = HyPlanAgent(net, dataclasses.replace(cfg, prune=True))
    planner.critic.value_stats = lambda mean, var: (mean, var, np.full(mean.shape, 0.5))
    upper = planner.critic.upper

    def spy(query):
        out = upper(query)
        assert isinstance(out, UpperBound)
        np.testing.assert_array_equal(out.confidence, 0.5)
        uppers.append((np.array(query.node_ids), np.array(query.lower), out.values))
        return out

    planner.critic.upper = spy  # type: ignore[method-assign]
    planner.reset(None, 0)
    obs, _ = _first_observation()
    lower = _decide(planner, obs, net).info["tree"]["default_lower"]
    assert uppers
    for ids, ltr, up in uppers:
        np.testing.assert_allclose(lower[ids], 0.5 * ltr + 0.5 * up)


def test_training_episodes_are_recorded_to_mcap(tmp_path) -> None:
    from hyplan.recording import iter_run

    cfg = TrainConfig(method="navppo", episodes=2, out_dir=str(tmp_path / "run"), seed=3,
                      families=("S9",), num_envs=2, rollout_len=32)  # fmt: skip
    result = train(cfg)
    problems: list = []
    eps = list(iter_run(tmp_path / "run" / "episodes", problems))
    assert not problems and len(eps) == len(result.episodes) >= 2
    for ep in eps:
        assert ep.meta["method"] == "navppo-train"
        assert ep.summary["steps"] == len(ep.steps) > 0
        assert len(ep.image_indices) == len(ep.steps)
    # Each recorded episode is the logged one, its steps gathered across batches.
    logged = sorted((log.scene_id, log.length) for log in result.episodes)
    assert sorted((e.scene_id, e.summary["steps"]) for e in eps) == logged
    assert max(length for _, length in logged) > cfg.rollout_len  # spans batches
    assert sum(e.summary["steps"] for e in eps) <= result.counters["frames"]


def test_train_flags_reach_the_baseline_losses() -> None:
    import argparse

    from hyplan.learning.cli import add_train_arguments, config_from_args
    from hyplan.learning.factories import make_loss

    p = argparse.ArgumentParser()
    add_train_arguments(p)
    argv = ["--normalize-advantage", "--entropy-coef", "0.03", "--num-envs", "8",
            "--rollout-len", "4", "--minibatches", "2", "--entropy-coef-final", "0"]  # fmt: skip
    cfg = config_from_args(p.parse_args(argv))
    assert cfg.normalize_advantage and cfg.entropy_coef == 0.03
    assert (cfg.num_envs, cfg.rollout_len, cfg.minibatches) == (8, 4, 2)
    assert cfg.frames_per_batch == 32 and cfg.entropy_coef_final == 0.0
    loss = make_loss(cfg, make_navppo(cfg.net))
    # The update standardises over the whole batch (test below), never per minibatch.
    assert loss.normalize_advantage is False
    assert float(loss.entropy_coeff) == pytest.approx(0.03)
    default = make_loss(config_from_args(p.parse_args([])), make_navppo(cfg.net))
    assert default.normalize_advantage is False
    assert float(default.entropy_coeff) == pytest.approx(0.01)
    d = TrainConfig()
    assert (d.num_envs, d.rollout_len, d.minibatches, d.entropy_coef_final) == (16, 32, 4, None)


def test_entropy_coefficient_anneals_linearly_over_the_episodes() -> None:
    cfg = TrainConfig(episodes=200, entropy_coef=0.02, entropy_coef_final=0.004)
    got = [cfg.entropy_coef_at(e) for e in (0, 50, 100, 200, 260)]
    assert got == pytest.approx([0.02, 0.016, 0.012, 0.004, 0.004])
    assert TrainConfig(entropy_coef=0.02).entropy_coef_at(150) == 0.02  # None: constant
    assert TrainConfig(method="nava2c", minibatches=4).update_minibatches == 1
    assert TrainConfig(num_envs=2, minibatches=4).update_minibatches == 2  # whole slots
    with pytest.raises(ValueError):
        TrainConfig(num_envs=0)


# -------------------------------------------------- the learners' [B, T] batches


def _batch(is_init, done, reward, scene, crash=None, near=None, goal=None) -> Any:
    """A hand-made [B, T] batch with the keys the episode tracker reads."""
    from tensordict import TensorDict

    from hyplan.learning.factories import TRAIN_SCENE_KEY

    def t(x, dtype=torch.bool):
        return torch.tensor(x, dtype=dtype)[..., None]

    zeros = np.zeros(np.shape(done), bool).tolist()
    events = {k: t(v if v is not None else zeros)
              for k, v in (("crash", crash), ("near_miss", near), ("goal", goal))}  # fmt: skip
    return TensorDict(
        {
            "is_init": t(is_init),
            TRAIN_SCENE_KEY: torch.tensor(scene),
            "next": {"done": t(done), "reward": t(reward, torch.float32), "events": events},
        },
        batch_size=list(np.shape(done)),
    )


def test_episode_tracker_counts_episodes_from_done_flags_across_batches() -> None:
    from hyplan.learning.batches import EpisodeTracker

    tr = EpisodeTracker()
    # Slot 0: scene 0 runs 4 steps and ends at t = 3 of batch 1; scene 2 starts at t = 0
    # of batch 2 and ends at t = 1 with a crash; scene 3 starts at t = 2, still running.
    # Slot 1: scene 1 runs all 8 steps with a near miss, ends at the last step of batch 2.
    first = tr.add(_batch(
        is_init=[[1, 0, 0, 0], [1, 0, 0, 0]], done=[[0, 0, 0, 1], [0, 0, 0, 0]],
        reward=[[1, 1, 1, 2], [0.5, 0, 0, 0]], scene=[[0, 0, 0, 0], [1, 1, 1, 1]],
        near=[[0, 0, 0, 0], [0, 1, 0, 0]], goal=[[0, 0, 0, 1], [0, 0, 0, 0]],
    ))  # fmt: skip
    got = [(e.scene, e.ret, e.length, e.goal, e.crash) for e in first]
    assert got == [(0, 5.0, 4, True, False)]
    second = tr.add(_batch(
        is_init=[[1, 0, 1, 0], [0, 0, 0, 0]], done=[[0, 1, 0, 0], [0, 0, 0, 1]],
        reward=[[0, -3, 1, 1], [1, 1, 1, 1]], scene=[[2, 2, 3, 3], [1, 1, 1, 1]],
        crash=[[0, 1, 0, 0], [0, 0, 0, 0]], near=[[1, 0, 0, 0], [0, 0, 0, 0]],
    ))  # fmt: skip
    got = [(e.scene, e.ret, e.length, e.crash, e.near_miss, e.goal) for e in second]
    # Ordered by the last step: slot 0's scene 2 (t = 1), then slot 1's scene 1 (t = 3).
    # Scene 2's near miss does not count: the episode crashed (CTS02 rule).
    assert got == [(2, -3.0, 2, True, False, False), (1, 4.5, 8, False, True, False)]
    assert tr.scene_starts == [4]  # scenes 0, 1, 2, 3 started
    with pytest.raises(ValueError, match="never started"):
        EpisodeTracker().add(_batch([[0, 0]], [[0, 0]], [[0, 0]], [[5, 5]]))


def test_episode_tracker_keeps_the_slots_of_each_collector_apart() -> None:
    from hyplan.learning.batches import EpisodeTracker

    # Two collectors: worker w walks the scenes w, w + 2, ... (train_scene % 2 == w).
    tr = EpisodeTracker(num_collectors=2, keep_steps=True, starts=[10, 20])
    assert tr.add(_batch([[1, 0]], [[0, 0]], [[1, 1]], [[0, 0]])) == []  # worker 0, slot 0
    assert tr.add(_batch([[1, 0]], [[0, 0]], [[5, 5]], [[1, 1]])) == []  # worker 1, slot 0
    (ep,) = tr.add(_batch([[0, 0]], [[0, 1]], [[1, 1]], [[0, 0]]))
    assert (ep.scene, ep.ret, ep.length) == (0, 4.0, 4)  # worker 0's episode only
    assert ep.steps is not None and ep.steps.batch_size == torch.Size([4])
    assert ep.steps["next", "reward"][:, 0].tolist() == [1.0, 1.0, 1.0, 1.0]
    assert tr.scene_starts == [11, 21]


def test_slot_minibatches_partition_the_slots() -> None:
    from hyplan.learning.batches import slot_minibatches

    g = torch.Generator().manual_seed(0)
    for b, m in ((16, 4), (5, 2), (3, 3), (4, 1)):
        parts = slot_minibatches(b, m, g)
        assert len(parts) == m
        assert sorted(torch.cat(parts).tolist()) == list(range(b))  # each slot once
        assert max(len(p) for p in parts) - min(len(p) for p in parts) <= 1
    with pytest.raises(ValueError):
        slot_minibatches(2, 3)


class _SpyLoss(torch.nn.Module):
    """Records the minibatches an update passes; the advantages come from a linear GAE."""

    def __init__(self) -> None:
        from tensordict.nn import TensorDictModule
        from torchrl.objectives.value import GAE

        super().__init__()
        lin = torch.nn.Linear(1, 1)
        self.weight = torch.nn.Parameter(torch.ones(()))
        self.value_estimator = GAE(
            gamma=0.9, lmbda=0.8, average_gae=False, deactivate_vmap=True,
            value_network=TensorDictModule(lin, in_keys=["obs"], out_keys=["state_value"]),
        )  # fmt: skip
        self.register_buffer("entropy_coeff", torch.tensor(0.01))
        self.seen: list[Any] = []

    def forward(self, td):
        from tensordict import TensorDict

        self.seen.append(td.clone())
        return TensorDict({"loss_objective": self.weight * td["advantage"].mean()}, [])


def test_update_keeps_whole_slots_and_normalises_over_the_batch() -> None:
    from tensordict import TensorDict

    from hyplan.learning.batches import update_batch
    from hyplan.loss import compute_advantage

    b, t = 6, 5
    g = torch.Generator().manual_seed(1)
    done = torch.zeros(b, t, 1, dtype=torch.bool)
    done[2, 1] = done[4, 4] = True
    batch = TensorDict(
        {
            "obs": torch.randn(b, t, 1, generator=g),
            "row": torch.arange(b)[:, None].expand(b, t).clone(),
            "step": torch.arange(t)[None].expand(b, t).clone(),
            "next": {"obs": torch.randn(b, t, 1, generator=g), "done": done,
                     "terminated": done.clone(), "reward": torch.randn(b, t, 1, generator=g)},
        },
        [b, t],
    )  # fmt: skip
    spy = _SpyLoss()
    raw = compute_advantage(batch.clone(), spy.value_estimator)["advantage"]
    cfg = TrainConfig(ppo_epochs=2, minibatches=3, num_envs=b, normalize_advantage=True)
    opt = torch.optim.SGD(spy.parameters(), lr=0.0)
    out = update_batch(cfg, spy, opt, list(spy.parameters()), batch, entropy_coef=0.004)
    assert len(spy.seen) == 2 * 3 and out["entropy_coef"] == 0.004
    assert float(spy.entropy_coeff) == pytest.approx(0.004)
    expected = (raw - raw.mean()) / raw.std()
    for epoch in (spy.seen[:3], spy.seen[3:]):
        rows = torch.cat([mb["row"][:, 0] for mb in epoch])
        assert sorted(rows.tolist()) == list(range(b))  # every slot once per epoch
        for mb in epoch:
            assert mb.batch_size == torch.Size([2, t])  # whole slots, time contiguous
            assert (mb["step"] == torch.arange(t)).all()
            assert (mb["row"] == mb["row"][:, :1]).all()
            torch.testing.assert_close(mb["advantage"], expected[mb["row"][:, 0]])
    adv = batch["advantage"]
    assert abs(adv.mean().item()) < 1e-6 and adv.std().item() == pytest.approx(1.0, abs=1e-5)


# --------------------------------------------------------------------------- the CLI


def _parser():
    import argparse

    from hyplan.learning.cli import add_train_arguments

    p = argparse.ArgumentParser(prog="hyplan train")
    add_train_arguments(p)
    return p


def _leaf_fields(cls: type, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    import typing

    hints = typing.get_type_hints(cls)
    out: list[tuple[str, ...]] = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            out += _leaf_fields(hint, (*prefix, f.name))
        else:
            out.append((*prefix, f.name))
    return out


def test_every_config_field_has_a_documented_cli_option() -> None:
    from hyplan.learning.cli import config_options

    options = {opt.path: opt for opt in config_options(TrainConfig)}
    fields = _leaf_fields(TrainConfig)
    assert set(options) == set(fields) and ("net", "lstm_hidden") in options
    p = _parser()
    known = {s for a in p._actions for s in a.option_strings}
    for path in fields:
        opt = options[path]
        assert "--" + "-".join(path).replace("_", "-") in known, path
        assert not opt.kwargs["help"].startswith(" (default"), f"{path} has no help text"
    cfg = _cli_config(["--max-depth", "7", "--max-grad-norm", "0.3"])
    assert cfg.max_depth == 7 and cfg.max_grad_norm == 0.3
    assert cfg == dataclasses.replace(TrainConfig(), max_depth=7, max_grad_norm=0.3)
    assert _cli_config([]) == TrainConfig()


def _cli_config(argv: list[str]) -> TrainConfig:
    from hyplan.learning.cli import config_from_args

    return config_from_args(_parser().parse_args(argv))


def test_cli_types_and_the_documented_flags() -> None:
    cfg = _cli_config([
        "--method", "hyplan", "--episodes", "3", "--out", "runs/x", "--entropy-coef", "0.02",
        "--normalize-advantage", "--backend", "process", "--num-collectors", "2",
        "--time-budget", "0.1", "--max-trials", "4", "--max-wall-s", "9.5", "--families",
        "S1", "S3", "--no-record", "--net-lstm-hidden", "64", "--net-conv-channels", "8", "8",
        "8", "--threads", "2",
    ])  # fmt: skip
    assert (cfg.method, cfg.episodes, cfg.out_dir) == ("hyplan", 3, "runs/x")
    assert cfg.backend == "process"
    assert cfg.entropy_coef == 0.02 and cfg.normalize_advantage and not cfg.record
    assert (cfg.time_budget_s, cfg.max_trials, cfg.max_wall_s) == (0.1, 4, 9.5)
    assert cfg.families == ("S1", "S3") and cfg.threads == 2
    assert cfg.net == NavPPOConfig(lstm_hidden=64, conv_channels=(8, 8, 8))
    assert _cli_config(["--num-collectors", "2"]).backend == "process"  # workers: processes
    assert _cli_config(["--max-trials", "none", "--families"]) == TrainConfig()
    with pytest.raises(SystemExit):
        _parser().parse_args(["--method", "ppo"])  # choices from the Literal
    with pytest.raises(SystemExit):
        _parser().parse_args(["--resume", "--overwrite"])


def test_field_docs_reads_the_attributes_section() -> None:
    from hyplan.learning.cli import field_docs

    @dataclasses.dataclass(frozen=True)
    class Demo:
        """Title.

        Attributes:
            a: the first,
                continued.
            b, c: two at once.

        Notes:
            d: not a field entry.
        """

        a: int = 1
        b: int = 2
        c: int = 3

    assert field_docs(Demo) == {"a": "the first, continued.", "b": "two at once.",
                                "c": "two at once."}  # fmt: skip


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


def test_cli_refuses_to_overwrite_a_run_and_overwrites_when_asked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hyplan.learning.cli import cmd_train

    run = tmp_path / "run"
    (run / "episodes").mkdir(parents=True)
    (run / CHECKPOINT_NAME).write_bytes(b"an earlier run's weights")
    (run / LOG_NAME).write_text('{"episode": 1}\n')
    (run / "episodes" / "old.mcap").write_bytes(b"x")
    before = _snapshot(run)
    argv = ["--method", "navppo", "--episodes", "1", "--families", "S1", "--out", str(run),
            "--num-envs", "1", "--rollout-len", "16"]  # fmt: skip
    assert cmd_train(_parser().parse_args(argv)) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--resume" in err and "--overwrite" in err
    assert str(run) in err and _snapshot(run) == before  # nothing in the folder changed
    with pytest.raises(RunExistsError):
        train(_cfg(run, "navppo", 1))
    assert _snapshot(run) == before

    assert cmd_train(_parser().parse_args([*argv, "--overwrite", "--no-record"])) == 0
    rows = (run / LOG_NAME).read_text().splitlines()
    assert len(rows) == 1 and json.loads(rows[0])["episode"] == 1
    assert load_checkpoint(run / CHECKPOINT_NAME).counters["episodes"] == 1
    assert not (run / "episodes").exists()  # the earlier run's episodes went with it


def test_cli_resume_without_a_checkpoint_fails_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hyplan.learning.cli import cmd_train

    assert cmd_train(_parser().parse_args(["--out", str(tmp_path / "none"), "--resume"])) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no checkpoint" in err
    assert not (tmp_path / "none").exists()


def test_collecting_processes_run_the_configured_torch_threads(tmp_path: Path) -> None:
    from hyplan.learning.factories import _EnvMaker, torch_threads

    before = torch.get_num_threads()
    with torch_threads(2):
        assert torch.get_num_threads() == 2
        _EnvMaker(NavPPOConfig(), scenes(["S1"], "train")[:1], 0, threads=1)()
        assert torch.get_num_threads() == 1  # what a worker process runs with
    assert torch.get_num_threads() == before
    seen: list[int] = []
    with torch_threads(2):  # direct: collects in this process, with cfg.threads
        train(
            _cfg(tmp_path, "navppo", 1, record=False),
            lambda _: seen.append(torch.get_num_threads()),
        )
        assert torch.get_num_threads() == 2  # and gives the caller its count back
    assert seen and set(seen) == {1}
    assert TrainConfig().threads == 1


def test_mc_dropout_in_training_is_on_for_the_gradient_steps_only() -> None:
    from tensordict import TensorDict

    from hyplan.learning.batches import update_batch
    from hyplan.models.navppo import NavPPO

    net = NavPPO()
    spy = _SpyLoss()
    during: list[bool] = []
    at_advantage: list[bool] = []
    forward = spy.forward
    spy.forward = lambda td: (during.append(net.mc_dropout_active), forward(td))[1]
    value_net = spy.value_estimator.value_network
    value_forward = value_net.forward
    value_net.forward = lambda td, *a, **k: (
        at_advantage.append(net.mc_dropout_active), value_forward(td, *a, **k))[1]
    b, t = 2, 3
    done = torch.zeros(b, t, 1, dtype=torch.bool)
    batch = TensorDict(
        {"obs": torch.ones(b, t, 1), "next": {"obs": torch.ones(b, t, 1), "done": done,
         "terminated": done.clone(), "reward": torch.ones(b, t, 1)}}, [b, t],
    )  # fmt: skip
    cfg = TrainConfig(ppo_epochs=1, minibatches=2, num_envs=b)
    opt = torch.optim.SGD(spy.parameters(), lr=0.0)
    update_batch(cfg, spy, opt, list(spy.parameters()), batch.clone(), dropout_net=net)
    assert during == [True, True] and at_advantage and not any(at_advantage)
    assert not net.mc_dropout_active  # restored
    during.clear()
    update_batch(cfg, spy, opt, list(spy.parameters()), batch.clone())
    assert during == [False, False]  # the paper's way: off in training


def test_training_reward_presets() -> None:
    from envs.actions import Action
    from envs.config import DEFAULT_CONFIG, RewardConfig
    from planners.driving.model import planner_reward

    ref = RewardConfig.reference()
    assert ref.speed == 0.005 and ref.near_miss == 0.0
    assert ref.action_cost(Action.DECELERATE) == ref.action_cost(Action.ACCELERATE) == 0.01
    # standing still: 0.005 x (0 - v_max) / v_max per decision
    assert ref.speed_term(0.0, 13.89) == pytest.approx(-0.005)
    assert planner_reward(DEFAULT_CONFIG.reward) == ref
    assert RewardConfig.named("hybrid") == RewardConfig()
    with pytest.raises(ValueError, match="unknown reward 'fast'"):
        RewardConfig.named("fast")
    assert TrainConfig().sim_config() is DEFAULT_CONFIG
    assert TrainConfig(reward="reference").sim_config().reward == ref
    assert TrainConfig(reward="legacy").sim_config().reward == RewardConfig.legacy()


def test_init_from_starts_from_the_given_weights(tmp_path: Path) -> None:
    from hyplan.checkpoint import CheckpointMismatchError, save_checkpoint
    from hyplan.models.navppo import NavPPO

    torch.manual_seed(5)
    src_net = NavPPO()
    src = tmp_path / "src.pt"
    save_checkpoint(src, src_net, NavPPOConfig(), kind="navppo/nava2c")
    # lr 1e-12: Adam moves each weight by about 1e-12 per step, so the run's weights stay
    # the source's (a fresh initialisation under the run's seed 0 is far from them).
    train(_cfg(tmp_path / "b", "navppo", 1, init_from=str(src), lr=1e-12))
    got = load_checkpoint(tmp_path / "b" / CHECKPOINT_NAME).model
    for k, v in src_net.state_dict().items():
        torch.testing.assert_close(got[k], v, atol=1e-9, rtol=0)
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, src_net, NavPPOConfig(), kind="autobots/x")
    with pytest.raises(CheckpointMismatchError, match="kind"):
        train(_cfg(tmp_path / "c", "navppo", 1, init_from=str(bad)))


def test_export_adds_the_earlier_phases_counters(tmp_path: Path) -> None:
    from hyplan.checkpoint import CheckpointMismatchError, save_checkpoint
    from hyplan.models.navppo import NavPPO

    net = NavPPO()
    one, two, other = tmp_path / "1.pt", tmp_path / "2.pt", tmp_path / "o.pt"
    c1 = {"episodes": 10, "frames": 500, "updates": 3, "wall_ms": 1000}
    c2 = {"episodes": 4, "frames": 200, "updates": 1, "wall_ms": 250}
    save_checkpoint(one, net, NavPPOConfig(), kind="navppo/navppo", counters=c1,
                    extra={"train_config": {"reward": "reference", "seed": 0}})  # fmt: skip
    save_checkpoint(two, net, NavPPOConfig(), kind="navppo/navppo", counters=c2,
                    extra={"train_config": {"reward": "reference", "seed": 1}})  # fmt: skip
    out = load_checkpoint(export_checkpoint(two, tmp_path / "ship.pt", [one]))
    assert out.counters == {"episodes": 14, "frames": 700, "updates": 4, "wall_ms": 1250}
    assert [p["counters"] for p in out.extra["phases"]] == [c1, c2]
    assert [p["train_config"]["seed"] for p in out.extra["phases"]] == [0, 1]
    # a third phase on top of the export: every phase listed once, the counters summed
    three = tmp_path / "3.pt"
    c3 = {"episodes": 2, "frames": 90, "updates": 2, "wall_ms": 40}
    save_checkpoint(three, net, NavPPOConfig(), kind="navppo/hyplan", counters=c3,
                    extra={"train_config": {"reward": "reference", "seed": 2}})  # fmt: skip
    out3 = load_checkpoint(export_checkpoint(three, tmp_path / "ship3.pt", [tmp_path / "ship.pt"]))
    assert out3.counters == {"episodes": 16, "frames": 790, "updates": 6, "wall_ms": 1290}
    assert [p["counters"] for p in out3.extra["phases"]] == [c1, c2, c3]
    assert [p["kind"] for p in out3.extra["phases"]] == ["navppo/navppo"] * 2 + ["navppo/hyplan"]
    save_checkpoint(other, net, NavPPOConfig(), kind="autobots/x", counters=c1)
    with pytest.raises(CheckpointMismatchError, match="kind"):
        export_checkpoint(two, tmp_path / "bad.pt", [other])
