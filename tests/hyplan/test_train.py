"""The training recipe (paper Alg. 3): runs, checkpoints, logs, exact resume, HyPlan policy."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from envs.scenarios import scenes
from envs.torchrl_env import CTS2Env
from hyplan.agents import load_network
from hyplan.checkpoint import CheckpointMismatchError, load_checkpoint
from hyplan.hyplan_policy import HyPlanPlanner, HyPlanPolicyConfig, NodeCritic
from hyplan.models.navppo import NavPPOConfig, make_navppo
from hyplan.perception import family_of
from hyplan.train import (
    CHECKPOINT_NAME,
    LOG_NAME,
    PLOT_NAME,
    TrainConfig,
    checkpoint_kind,
    export_checkpoint,
    train,
)
from planners.isdespotp import STATS_KEYS, AgentObservation

torch.set_num_threads(1)
# Short episodes: S1 scenes end at the goal in about 50 decisions.
FAST = {"families": ("S1",), "checkpoint_every": 1}
TINY_PLANNER = {"num_scenarios": 16, "max_trials": 2, "time_budget_s": 30.0, "max_depth": 5}


def _cfg(tmp: Path, method: str, episodes: int, **kw) -> TrainConfig:
    extra = TINY_PLANNER if method == "hyplan" else {}
    return TrainConfig(method=method, episodes=episodes, out_dir=str(tmp), **FAST, **extra, **kw)


@pytest.mark.parametrize("method", ["navppo", "nava2c", "hyplan"])
def test_two_episodes_write_checkpoint_log_and_plot(tmp_path: Path, method: str) -> None:
    res = train(_cfg(tmp_path, method, 2))
    assert res.counters["episodes"] == 2 and res.counters["updates"] == 2
    assert res.counters["frames"] == sum(e.length for e in res.episodes) > 0
    rows = [json.loads(x) for x in (tmp_path / LOG_NAME).read_text().splitlines()]
    assert [r["episode"] for r in rows] == [1, 2]
    assert all(np.isfinite(r["ret"]) and r["losses"] for r in rows)
    ckpt = load_checkpoint(tmp_path / CHECKPOINT_NAME, config=NavPPOConfig(),
                           kind=checkpoint_kind(method))  # fmt: skip
    assert ckpt.counters["episodes"] == 2 and ckpt.optimizer is not None
    assert (tmp_path / PLOT_NAME).stat().st_size > 1000
    shipped = export_checkpoint(tmp_path / CHECKPOINT_NAME, tmp_path / "ship" / f"{method}.pt")
    assert shipped.stat().st_size < 5 * 2**20  # no optimizer state
    net = load_network(method, shipped)
    for k, v in net.state_dict().items():
        assert torch.equal(v, ckpt.model[k])
    if method == "hyplan":
        assert "loss_critic" in rows[0]["losses"] and "kl_planner" in rows[0]["losses"]
        assert {"pt_ms", "ptn", "bnn", "nnet_ms"} <= set(rows[0]["planner"])
        assert rows[0]["planner"]["ptn"] <= TINY_PLANNER["max_trials"]


def test_resume_continues_exactly(tmp_path: Path) -> None:
    straight = train(_cfg(tmp_path / "a", "navppo", 3))
    train(_cfg(tmp_path / "b", "navppo", 2))
    resumed = train(_cfg(tmp_path / "b", "navppo", 3), resume=True)
    a = load_checkpoint(tmp_path / "a" / CHECKPOINT_NAME)
    b = load_checkpoint(tmp_path / "b" / CHECKPOINT_NAME)
    for k in ("episodes", "frames", "updates"):
        assert a.counters[k] == b.counters[k]
    assert [e.scene_id for e in resumed.episodes] == [straight.episodes[2].scene_id]
    assert resumed.episodes[0].ret == straight.episodes[2].ret
    for k, v in a.model.items():
        assert torch.equal(v, b.model[k]), k  # bit-exact weights after the third update
    log = (tmp_path / "b" / LOG_NAME).read_text().splitlines()
    assert len(log) == 3  # the resumed run appends to the log


def test_resume_with_another_config_fails(tmp_path: Path) -> None:
    train(_cfg(tmp_path, "navppo", 1))
    with pytest.raises(CheckpointMismatchError, match="lr"):
        train(_cfg(tmp_path, "navppo", 2, lr=1e-3), resume=True)
    with pytest.raises(CheckpointMismatchError, match="kind"):
        train(_cfg(tmp_path, "nava2c", 2), resume=True)
    bigger = dataclasses.replace(_cfg(tmp_path, "navppo", 2), net=NavPPOConfig(lstm_hidden=64))
    with pytest.raises(CheckpointMismatchError, match="lstm_hidden"):
        train(bigger, resume=True)


def _first_observation() -> tuple[AgentObservation, dict]:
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
    )  # fmt: skip
    return obs, {"prev_reward": float(td["prev_reward"]), "prev_acc": int(td["prev_acc"])}


def test_planner_pi_and_one_critic_call_per_expansion() -> None:
    torch.manual_seed(0)
    net = make_navppo().net
    with torch.no_grad():
        net.critic_head.module.linear.bias.fill_(2.0)  # optimistic: U > L_tr, trials go deep
    cfg = HyPlanPolicyConfig.for_training(num_scenarios=16, max_trials=6, time_budget_s=30.0)
    planner = HyPlanPlanner(net, cfg)
    planner.reset(0)
    calls = {"n": 0, "nodes": 0}
    inner = net.evaluate_nodes_with_state

    def counting(images, x_in, hidden, passes=None):
        calls["n"] += 1
        calls["nodes"] += images.shape[0]
        return inner(images, x_in, hidden, passes)

    net.evaluate_nodes_with_state = counting  # type: ignore[method-assign]
    obs, prev = _first_observation()
    h, c = net.initial_state(1)
    dec = planner.decide(obs, prev["prev_reward"], prev["prev_acc"], (h[0], c[0]))
    st = dec.record["stats"]
    assert st["num_expansions"] >= 2
    assert calls["n"] == st["num_bound_calls"] == st["num_expansions"] + 1  # + the root
    assert calls["nodes"] == st["bnn"]  # every node exactly once
    assert dec.pi.shape == (3,) and (dec.pi > 0).all() and dec.pi.sum() == pytest.approx(1.0)
    assert dec.root_value is not None and dec.state[0].shape == (128,)
    assert set(dec.stats) == set(STATS_KEYS)


def test_upper_bound_is_never_below_ltr() -> None:
    torch.manual_seed(0)
    net = make_navppo().net
    with torch.no_grad():
        net.critic_head.module.linear.bias.fill_(-1e3)  # a pessimistic critic
    cfg = HyPlanPolicyConfig.for_training(num_scenarios=16, max_trials=4, time_budget_s=30.0)
    planner = HyPlanPlanner(net, cfg)
    planner.reset(0)
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    critic: NodeCritic = planner.critic
    upper = critic.upper

    def spy(query):
        u = upper(query)
        seen.append((u, critic._cache_ltr.copy()))
        return u

    critic.upper = spy  # type: ignore[method-assign]
    obs, prev = _first_observation()
    h, c = net.initial_state(1)
    dec = planner.decide(obs, prev["prev_reward"], prev["prev_acc"], (h[0], c[0]))
    assert seen  # (backups may still clip: L_tr of a parent is not a true lower bound)
    for u, ltr in seen:
        np.testing.assert_array_equal(u, ltr)  # V = -1000 < L_tr everywhere: U = L_tr
    assert dec.root_value < -900


def test_confidence_hook_blends_the_lower_bound() -> None:
    torch.manual_seed(0)
    net = make_navppo().net
    cfg = HyPlanPolicyConfig.for_training(num_scenarios=16, max_trials=3, time_budget_s=30.0)
    lowers: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    planner = HyPlanPlanner(net, cfg, confidence=lambda mean, var: np.full(mean.shape, 0.5))
    lower = planner.critic.lower

    def spy(query):
        out = lower(query)
        lowers.append((out, planner.critic._cache_ltr.copy(), planner.critic._cache_upper))
        return out

    planner.critic.lower = spy  # type: ignore[method-assign]
    planner.reset(0)
    obs, prev = _first_observation()
    h, c = net.initial_state(1)
    planner.decide(obs, prev["prev_reward"], prev["prev_acc"], (h[0], c[0]))
    assert lowers
    for out, ltr, up in lowers:
        np.testing.assert_allclose(out, 0.5 * ltr + 0.5 * up)


def test_training_episodes_are_recorded_to_mcap(tmp_path) -> None:
    from hyplan.recording import iter_run
    from hyplan.train import TrainConfig, train

    cfg = TrainConfig(method="navppo", episodes=2, out_dir=str(tmp_path / "run"), seed=3,
                      families=("S9",))  # fmt: skip
    result = train(cfg)
    problems: list = []
    eps = list(iter_run(tmp_path / "run" / "episodes", problems))
    assert not problems and len(eps) == 2
    for ep in eps:
        assert ep.meta["method"] == "navppo-train"
        assert ep.summary["steps"] == len(ep.steps) > 0
        assert len(ep.image_indices) == len(ep.steps)
    assert {e.scene_id for e in eps} == {log.scene_id for log in result.episodes}
    assert sum(e.summary["steps"] for e in eps) == result.counters["frames"]


def test_train_flags_reach_the_baseline_losses() -> None:
    import argparse

    from hyplan.train import _make_loss, add_train_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_train_arguments(p)
    cfg = config_from_args(p.parse_args(["--normalize-advantage", "--entropy-coef", "0.03"]))
    assert cfg.normalize_advantage and cfg.entropy_coef == 0.03
    loss = _make_loss(cfg, make_navppo(cfg.net))
    assert loss.normalize_advantage is True
    assert float(loss.entropy_coeff) == pytest.approx(0.03)
    default = _make_loss(config_from_args(p.parse_args([])), make_navppo(cfg.net))
    assert default.normalize_advantage is False
    assert float(default.entropy_coeff) == pytest.approx(0.01)
