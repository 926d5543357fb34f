"""HyLEAP (Pusse and Klusch 2019): the loss, the root-trial stopping rule, the bounds, the
agent and its training run, each against something independent.

The loss against a hand computation (cross-entropy to softmax(Q / 0.1), squared error to
returns computed by hand); the stopping rule on a two-action model whose trials provably
end at the root's children (WEU exactly 0), on both search backends; the upper bound
against the network evaluated directly on the same node inputs and ``L_tr``; the agent's
action against the argmax of its recorded root Q lower bounds; the training run's replay
of the roots against the values the search saw; resume against an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import Simulator, use_backend
from envs.scenarios import scenes
from hyplan.agents import run_episode
from hyplan.agents.hyleap import (
    ROOT_TRIALS,
    ROOT_X_IN_KEY,
    HyLEAPAgent,
    hyleap_config,
    make_hyleap,
)
from hyplan.checkpoint import CheckpointError, load_checkpoint
from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import scene_order, torch_threads
from hyplan.learning.hyleap import (
    collect_episode,
    discounted_returns,
    hyleap_loss,
    run_from_cli,
    train_hyleap,
    unroll,
)
from hyplan.learning.plots import read_log
from hyplan.models.navppo import NavPPO
from planners.model import BoundQuery, ScenarioBatch, StepBatch
from planners.search import DespotConfig, StopReason, search


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """One torch thread, as training and evaluation run (many small forward calls)."""
    with torch_threads(1):
        yield


# --------------------------------------------------------------------------- the loss


def test_loss_matches_a_hand_computation() -> None:
    logits = torch.tensor([[1.0, 0.0, -1.0], [0.5, 0.5, 2.0]], requires_grad=True)
    values = torch.tensor([0.3, -0.2], requires_grad=True)
    q = torch.tensor([[0.0, -0.1, -0.2], [0.05, 0.0, 0.0]])
    returns = torch.tensor([0.5, 0.1])
    out = hyleap_loss(logits, values, q, returns)

    def softmax(x: list[float]) -> list[float]:
        e = [math.exp(v) for v in x]
        return [v / sum(e) for v in e]

    ce = 0.0
    for lrow, qrow in zip(logits.tolist(), q.tolist()):
        target = softmax([v / 0.1 for v in qrow])
        logp = [math.log(p) for p in softmax(lrow)]
        ce -= sum(t * lp for t, lp in zip(target, logp)) / 2
    # the first row's target is (0.665, 0.245, 0.090): softmax(0, -1, -2)
    assert softmax([0.0, -1.0, -2.0])[0] == pytest.approx(0.6652, abs=1e-4)
    mse = ((0.3 - 0.5) ** 2 + (-0.2 - 0.1) ** 2) / 2
    assert float(out["loss_actor"].detach()) == pytest.approx(ce, rel=1e-6)
    assert float(out["loss_critic"].detach()) == pytest.approx(mse, rel=1e-6)
    assert float(out["loss"].detach()) == pytest.approx(ce + mse, rel=1e-6)
    out["loss"].backward()
    assert values.grad is not None  # d mse / d v = (v - G) for a mean over 2
    np.testing.assert_allclose(values.grad.numpy(), [0.3 - 0.5, -0.2 - 0.1], rtol=1e-6)


def test_loss_leaves_rows_without_a_search_out_of_the_actor_term() -> None:
    logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    q = torch.tensor([[np.nan, np.nan, np.nan], [0.0, 0.0, 0.0]])
    out = hyleap_loss(logits, torch.zeros(2), q, torch.zeros(2))
    assert float(out["loss_actor"]) == pytest.approx(math.log(3.0), rel=1e-6)  # row 2 only
    with pytest.raises(ValueError, match="must both be"):
        hyleap_loss(logits, torch.zeros(2), q[:, :2], torch.zeros(2))


def test_discounted_returns_by_hand() -> None:
    g = discounted_returns(np.array([1.0, 0.0, 2.0]), 0.5)
    np.testing.assert_allclose(g, [1.0 + 0.25 * 2.0, 0.5 * 2.0, 2.0])
    with pytest.raises(ValueError, match="gamma"):
        discounted_returns(np.ones(2), 0.0)


# --------------------------------------------------------------------------- stopping rule


@dataclasses.dataclass
class FlatModel:
    """Two actions, reward 0, one observation: every node has one child per action.

    With bounds L = 0 and U = 2 below the root, gamma = 0.5 and xi = 1, the root's gap after
    its expansion is 0.5 * 2 = 1 and its children's WEU is exactly 1 * (0.5 * 2 - 1 * 1) = 0:
    every trial ends at a child of the root without expanding it (a root trial). With
    ``open_children`` (xi = 0.5) the WEU is positive and trials go down to the depth cap.
    """

    num_actions: int = 2
    num_random: int = 0
    fallback_lower: float = -10.0

    def sample_scenarios(self, n: int, rng: np.random.Generator) -> ScenarioBatch:
        return ScenarioBatch(np.zeros(n), np.ones(n))

    def step(self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray,
             depth: int) -> StepBatch:  # fmt: skip
        n = states.shape[0]
        return StepBatch(states.copy(), np.zeros(n), np.zeros(n, bool), np.zeros(n, np.int64))


def _lower(q: BoundQuery) -> np.ndarray:
    return np.zeros(q.num_nodes)


def _upper(q: BoundQuery) -> np.ndarray:
    return np.where(np.asarray(q.depth) == 0, 1.0, 2.0)


def _flat(backend: str, xi: float = 1.0, **kw: object):
    cfg = DespotConfig(num_scenarios=4, max_depth=4, discount=0.5, xi=xi, time_budget_s=60.0,
                       max_trials=50, **kw)  # type: ignore[arg-type]  # fmt: skip
    with use_backend(backend):
        return search(FlatModel(), _lower, _upper, cfg, np.random.default_rng(0))


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_root_trial_rule_fires_after_n_root_trials(backend: str) -> None:
    off = _flat(backend)
    assert off.stats.stop_reason == StopReason.STALLED and off.stats.ptn == 2
    on = _flat(backend, stop_after_root_trials=5)
    assert on.stats.stop_reason == StopReason.ROOT_TRIALS
    assert on.stats.ptn == 5
    assert on.stats.num_expansions == 1  # the root only
    np.testing.assert_array_equal(on.tree.upper, off.tree.upper)  # the same tree and action
    assert on.action == off.action
    one = _flat(backend, stop_after_root_trials=1)
    assert one.stats.stop_reason == StopReason.ROOT_TRIALS and one.stats.ptn == 1
    # trials that expand below the root never count: the rule does not fire
    deep = _flat(backend, xi=0.5, stop_after_root_trials=2)
    assert deep.stats.stop_reason != StopReason.ROOT_TRIALS
    assert deep.stats.num_expansions > 1
    with pytest.raises(ValueError, match="stop_after_root_trials"):
        DespotConfig(stop_after_root_trials=0)


# --------------------------------------------------------------------------- the agent


def _agent(net: NavPPO | None = None, **kw: object) -> HyLEAPAgent:
    if net is None:
        torch.manual_seed(0)
        net = NavPPO()
        net.eval()
    args: dict[str, object] = {"num_scenarios": 20, "max_trials": 4, "time_budget_s": 30.0,
                               "frozen_critic": False, **kw}  # fmt: skip
    return HyLEAPAgent(net, hyleap_config(**args), Simulator().config)  # type: ignore[arg-type]


def test_config_is_hyleaps() -> None:
    cfg = hyleap_config()
    s = cfg.agent.search
    assert s.stop_after_root_trials == ROOT_TRIALS == 5 and s.time_budget_s == 0.1
    assert not cfg.sample_action and cfg.calibration == "none" and not cfg.prune
    assert cfg.agent.pipeline.predictor == "cv" and cfg.critic == "hyleap"
    with pytest.raises(ValueError, match="argmax"):
        HyLEAPAgent(NavPPO(), dataclasses.replace(cfg, sample_action=True))


def test_upper_bound_is_the_network_value_where_larger_than_l_tr() -> None:
    """U(b) = max(V(b), L_tr(b)) for every new node, V from the network evaluated directly
    on the node's inputs (its image, x_in and its parent's LSTM state)."""
    sim = Simulator()
    scene = scenes("S1", "train", 3)[1]
    torch.manual_seed(0)
    net = NavPPO()
    net.eval()
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def run(agent: HyLEAPAgent) -> None:
        critic, original = agent.critic, agent.critic.upper

        def upper(q: BoundQuery) -> np.ndarray:
            assert critic._model is not None
            images, x_in, hidden = critic.node_inputs(q, critic._model)
            ev, _ = net.evaluate_nodes_with_state(images, x_in, hidden, 1)
            u = np.asarray(original(q))
            seen.append((ev.value_mean.double().numpy(), critic._model.lower_tr(q), u))
            return u

        critic.upper = upper  # type: ignore[method-assign]
        run_episode(sim, scene, agent, max_steps=3)

    run(_agent(net))
    v0 = np.concatenate([s[0] for s in seen])
    l0 = np.concatenate([s[1] for s in seen])
    # shift the critic so that V falls on both sides of L_tr
    with torch.no_grad():
        net.critic_head.module.linear.bias -= float(np.median(v0) - np.median(l0))
    seen.clear()
    run(_agent(net))
    v = np.concatenate([s[0] for s in seen])
    lo = np.concatenate([s[1] for s in seen])
    u = np.concatenate([s[2] for s in seen])
    assert (v > lo).sum() > 5 and (v < lo).sum() > 5
    assert np.all(u >= lo)
    np.testing.assert_allclose(u[v > lo], v[v > lo], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(u[v <= lo], lo[v <= lo])


def test_agent_runs_an_episode_with_argmax_of_root_q_lower() -> None:
    sim = Simulator()
    agent = _agent()
    decisions = []
    out = run_episode(sim, scenes("S4", "train", 2)[0], agent, max_steps=5,
                      on_step=lambda rec, dec: decisions.append(dec))  # fmt: skip
    assert out.steps == 5 and out.fallbacks == 0
    for dec in decisions:
        assert dec.fallback is None
        q = np.asarray(dec.info["q_lower"])
        assert dec.acc == int(np.argmax(q))
        assert dec.planner is not None and dec.planner.tree is not None
        assert {"PT", "PTN", "PTD", "BNN", "OBF", "NNET"} <= set(dec.planner.stats)
        assert dec.info["stats"]["ptn"] <= 4
        assert dec.info[ROOT_X_IN_KEY].shape == (5,)
        assert dec.value is not None and np.isfinite(dec.value)
    assert agent.name == "hyleap"


def test_training_replays_the_roots_the_search_evaluated() -> None:
    """The unrolled network (zero state, the episode's root inputs) gives the root values
    the planner's critic computed step by step during the episode."""
    torch.manual_seed(1)
    net = NavPPO()
    net.eval()
    agent = _agent(net)
    sim = Simulator()
    with torch.no_grad():
        data = collect_episode(agent, sim, scenes("S1", "train", 2)[0], 3, 0.99, max_steps=6)
        _, values = unroll(net, torch.from_numpy(data.images), torch.from_numpy(data.x_in))
    assert data.images.shape == (6, 84, 84, 3) and data.q_lower.shape == (6, 3)
    np.testing.assert_allclose(values.numpy(), data.values, atol=1e-5)


# --------------------------------------------------------------------------- training


def _train_config(out: Path, episodes: int) -> TrainConfig:
    return TrainConfig(method="hyleap", episodes=episodes, lr=1e-4, families=("S1",),
                       num_scenarios=8, max_trials=2, out_dir=str(out), record=False,
                       checkpoint_every=1, seed=3)  # fmt: skip


def _untimed(row: dict) -> dict:
    """A log line without its wall times (PT, NNET, the episode's seconds)."""
    planner = {k: v for k, v in row["planner"].items() if k not in ("PT", "NNET")}
    return {**{k: v for k, v in row.items() if k != "wall_s"}, "planner": planner}


def test_training_writes_a_loadable_checkpoint_and_resumes(tmp_path: Path) -> None:
    straight = train_hyleap(_train_config(tmp_path / "a", 2), max_steps=4)
    assert straight.counters["episodes"] == 2 and straight.counters["updates"] == 2
    ckpt = load_checkpoint(straight.checkpoint, allow_version_mismatch=True)
    assert ckpt.kind == "navppo/hyleap"
    agent = make_hyleap(Simulator(), {"search.max_trials": "3"}, path=straight.checkpoint)
    assert agent.config.search.max_trials == 3 and agent.name == "hyleap"
    for k, v in agent.net.state_dict().items():
        torch.testing.assert_close(v, ckpt.model[k], rtol=0, atol=0)

    # one episode, then resumed to two: the second scene of the order, the same weights
    train_hyleap(_train_config(tmp_path / "b", 1), max_steps=4)
    resumed = train_hyleap(_train_config(tmp_path / "b", 2), resume=True, max_steps=4)
    assert [lg.episode for lg in resumed.episodes] == [2]
    order = scene_order(_train_config(tmp_path / "b", 2))
    rows = read_log(tmp_path / "b" / "log.jsonl")
    assert [r["scene_id"] for r in rows] == [order[0].scene_id, order[1].scene_id]
    assert [r["episode"] for r in rows] == [1, 2]
    assert [_untimed(r) for r in rows] == [
        _untimed(r) for r in read_log(tmp_path / "a" / "log.jsonl")
    ]
    b = load_checkpoint(resumed.checkpoint, allow_version_mismatch=True)
    for k, v in ckpt.model.items():
        torch.testing.assert_close(b.model[k], v, rtol=0, atol=0)

    # a folder with a run is refused without --resume / --overwrite
    assert run_from_cli(_train_config(tmp_path / "a", 2)) == 2


@pytest.mark.slow
def test_training_rounds_in_worker_processes_equal_the_same_rounds_in_process(
    tmp_path: Path,
) -> None:
    """Two collectors: each round drives two episodes with the round's weights, in two
    spawned processes; the run (weights and log) equals the same rounds driven one after
    the other in this process, and differs from the sequential run (whose second episode
    sees the first update)."""

    def cfg(out: str, n: int) -> TrainConfig:
        return dataclasses.replace(_train_config(tmp_path / out, 4), num_collectors=n,
                                   backend="process" if n > 1 else "direct")  # fmt: skip

    procs = train_hyleap(cfg("procs", 2), max_steps=4)
    local = train_hyleap(cfg("local", 2), max_steps=4, processes=False)
    seq = train_hyleap(cfg("seq", 1), max_steps=4)
    assert procs.counters == {**local.counters, "wall_ms": procs.counters["wall_ms"]}
    assert procs.counters["episodes"] == procs.counters["updates"] == 4
    rows = read_log(tmp_path / "procs" / "log.jsonl")
    assert [_untimed(r) for r in rows] == [
        _untimed(r) for r in read_log(tmp_path / "local" / "log.jsonl")
    ]
    order = scene_order(cfg("procs", 2))
    assert [r["scene_id"] for r in rows] == [sc.scene_id for sc in order[:4]]
    a = load_checkpoint(procs.checkpoint, allow_version_mismatch=True).model
    b = load_checkpoint(local.checkpoint, allow_version_mismatch=True).model
    c = load_checkpoint(seq.checkpoint, allow_version_mismatch=True).model
    for k, v in a.items():
        torch.testing.assert_close(b[k], v, rtol=0, atol=0)
    assert any(not torch.equal(c[k], v) for k, v in a.items())


def test_training_workers_are_checked_by_name(tmp_path: Path) -> None:
    base = _train_config(tmp_path / "x", 2)
    with pytest.raises(ValueError, match="ray"):
        train_hyleap(dataclasses.replace(base, num_collectors=2, backend="ray"))
    with pytest.raises(ValueError, match="--no-record"):
        train_hyleap(dataclasses.replace(base, num_collectors=2, backend="process",
                                         record=True))  # fmt: skip
    assert not (tmp_path / "x").exists()


def test_factory_names_the_missing_checkpoint(tmp_path: Path) -> None:
    missing = tmp_path / "hyleap.pt"
    with pytest.raises(CheckpointError, match=str(missing)):
        make_hyleap(Simulator(), path=missing)


def test_shipped_checkpoint_loads() -> None:
    agent = make_hyleap(Simulator())
    assert agent.name == "hyleap" and agent.config.search.stop_after_root_trials == 5
    assert agent.training_days is not None and agent.training_days > 0
