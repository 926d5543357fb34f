"""The search as DESPOT runs it (issue 9): the gap closed at the depth cap, a tree storage
allocated once per planner and never grown, the time budget kept, and the planner policy
pi tempered by the scenario-sampling error of the root's Q values.

The depth cap is checked on Tiger against the full enumeration of the sampled tree, the
storage by the identity of its buffers across searches (and by the same trees from a
reused, dirty storage as from a fresh one, on both backends), the budget rule on a
controlled clock (trial and expansion counts by hand; the overrun measured in real time
is a figure of ``hyplan bench planner``), and pi against hand computations.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import pytest

from envs import Ego, Simulator, use_backend
from hyplan.agents import AgentObservation
from hyplan.agents.despot import PI_ENTROPY_KEY, DespotAgent, DespotAgentConfig
from planners.model import BoundQuery, ScenarioBatch, StepBatch
from planners.search import (
    DespotConfig,
    PiRule,
    SearchResult,
    StopReason,
    TreeStorage,
    deficit_standard_errors,
    entropy,
    loop,
    planner_policy,
    sampling_error_temperature,
    search,
)
from planners.search.policy import root_returns
from tests.envs.helpers import open_road_state, place_pedestrian
from tests.planners.test_despot_kernels import ChainModel, assert_same_search
from tests.planners.tiger import TigerModel, TigerParams, sampled_tree_value

# --------------------------------------------------------------------------- depth cap


def _capped_tiger(seed: int = 0, **overrides: object) -> tuple[TigerModel, DespotConfig]:
    """Tiger with 20 decisions left but a depth cap of 5: the bounds are loose at the cap."""
    model = TigerModel(TigerParams(horizon=20, reset_on_open=True))
    kwargs: dict[str, object] = {
        "num_scenarios": 500,
        "max_depth": 5,
        "discount": model.params.discount,
        "time_budget_s": 60.0,
        "max_trials": 5000,
    }
    kwargs.update(overrides)
    return model, DespotConfig(**kwargs)  # type: ignore[arg-type]


def _run(model: TigerModel, cfg: DespotConfig, seed: int = 0) -> SearchResult:
    return search(model, model.lower_bound, model.upper_bound, cfg, np.random.default_rng(seed))


@pytest.mark.parametrize("seed", [0, 1])
def test_gap_closed_at_depth_cap_solves_the_capped_tree(seed: int) -> None:
    """With U := L at depth 5 the search proves the optimum of the sampled depth-5 tree
    whose leaves are worth their lower bound ("listen for the 15 decisions left"); with
    the gap left open it stalls after a few trials, the root gap wide open (measured:
    22 trials and a gap of 93 against 130 trials and a closed gap)."""
    model, cfg = _capped_tiger()
    closed = _run(model, cfg, seed)
    tree = closed.tree
    assert closed.stats.stop_reason == StopReason.TARGET_GAP
    assert closed.root_upper - closed.root_lower <= cfg.target_gap
    at_cap = tree.depth == cfg.max_depth
    assert at_cap.any() and not tree.expanded[at_cap].any()
    np.testing.assert_array_equal(tree.upper[at_cap], tree.lower[at_cap])
    # The callback's bound stays on record; only the search's U is closed.
    assert np.all(tree.initial_upper[at_cap] > tree.lower[at_cap])
    g = model.params.discount
    leaf = model.params.listen_reward * (1.0 - g**15) / (1.0 - g)
    assert closed.root_lower == pytest.approx(sampled_tree_value(model, cfg, seed, leaf), abs=1e-9)

    _, open_cfg = _capped_tiger(close_gap_at_depth_cap=False)
    stalled = _run(model, open_cfg, seed)
    assert stalled.stats.stop_reason == StopReason.STALLED
    assert stalled.root_upper - stalled.root_lower > 10.0
    assert closed.stats.ptn > 3 * stalled.stats.ptn


def test_no_stall_at_the_cap_within_a_budget() -> None:
    """A 1 s budget: the search runs until the capped tree is solved, never STALLED."""
    model, cfg = _capped_tiger(max_trials=None, time_budget_s=1.0)
    for seed in range(3):
        result = _run(model, cfg, seed)
        assert result.stats.stop_reason in (StopReason.TARGET_GAP, StopReason.TIME_BUDGET)


# --------------------------------------------------------------------------- storage


def _buffers(storage: TreeStorage) -> list[int]:
    arrays = [*storage.blocks.values(), storage.state_buf, storage.weight_buf, storage.sid_buf]
    return [id(a) for a in arrays]


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_storage_allocated_once_and_reused(backend: str) -> None:
    """Three searches share one storage: the same buffers, no growth, and the same trees
    as from a fresh storage although the storage is never cleared."""
    model = TigerModel(TigerParams(horizon=8, reset_on_open=True, proposal_accuracy=0.7))
    cfg = DespotConfig(
        num_scenarios=300, max_depth=8, discount=0.95, time_budget_s=60.0, max_trials=60
    )
    storage = TreeStorage.for_config(cfg, model.num_actions)
    ids = None
    with use_backend(backend):
        for seed, trials in ((0, 120), (1, 30), (2, 60)):  # a big tree first: dirty rows
            run_cfg = dataclasses.replace(cfg, max_trials=trials)
            rng = np.random.default_rng(seed)
            reused = search(model, model.lower_bound, model.upper_bound, run_cfg, rng, storage)
            fresh = _run(model, run_cfg, seed)
            assert_same_search(reused, fresh)
            assert reused.stats.capacity_growths == 0
            ids = ids or _buffers(storage)
            assert _buffers(storage) == ids
            assert storage.allocations == 1
            assert storage.capacity == cfg.max_nodes


def test_full_storage_stops_with_node_capacity() -> None:
    model = TigerModel(TigerParams(horizon=20, reset_on_open=True))
    cfg = DespotConfig(
        num_scenarios=100, max_depth=20, discount=0.95, time_budget_s=60.0, target_gap=0.0,
        max_nodes=400,
    )  # fmt: skip
    storage = TreeStorage.for_config(cfg, model.num_actions)
    assert storage.capacity == 400
    rng = np.random.default_rng(0)
    result = search(model, model.lower_bound, model.upper_bound, cfg, rng, storage)
    assert result.stats.stop_reason == StopReason.NODE_CAPACITY
    assert 400 - 3 * 100 < result.stats.bnn <= 400  # stops when a worst-case expansion
    assert storage.capacity == 400  # might not fit
    assert np.all(result.tree.upper >= result.tree.lower)


def test_storage_sized_for_the_root_and_checked() -> None:
    cfg = DespotConfig(num_scenarios=50, max_nodes=8, max_scenario_rows=8)
    storage = TreeStorage.for_config(cfg, 3)
    assert storage.capacity == 1 + 3 * 50 and storage.entry_capacity == 50 * 4
    model = TigerModel()
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="actions"):
        search(model, model.lower_bound, model.upper_bound, cfg, rng, TreeStorage(200, 2, 200))
    with pytest.raises(ValueError, match="too small"):
        search(model, model.lower_bound, model.upper_bound, cfg, rng, TreeStorage(20, 3, 500))


def _ped_observation(ahead_m: float) -> AgentObservation:
    sim = Simulator()
    st = open_road_state(sim, speed=8.0)
    st.ego[0, Ego.X] = st.ego[0, Ego.S] = 30.0
    place_pedestrian(st, 30.0 + ahead_m, 0.0)
    o = sim.observe(st)
    hist = np.repeat(o.exo_pos[0][None], 8, axis=0)
    hvis = np.repeat(o.visible[0][None], 8, axis=0)
    return AgentObservation("S1", st.ego[0], o.exo_pos[0], o.visible[0], hist, hvis, 1.0)


def test_agent_holds_one_storage_and_records_pi_entropy() -> None:
    cfg = DespotAgentConfig(search=DespotConfig(num_scenarios=64, max_trials=20))
    agent = DespotAgent(config=cfg)
    obs = _ped_observation(20.0)
    storages, ids = [], []
    for _ in range(2):
        acc, steer, rec = agent.plan(obs)
        storages.append(agent.tree_storage(3))
        ids.append(_buffers(storages[-1]))
        assert rec["fallbacks"] == [] and rec["stats"]["capacity_growths"] == 0
        dec = agent.decision(acc, steer, rec)
        assert dec.planner is not None
        pi = np.asarray(dec.planner.pi)
        assert dec.planner.stats[PI_ENTROPY_KEY] == pytest.approx(-np.sum(pi * np.log(pi)))
    assert storages[0] is storages[1] and ids[0] == ids[1]


# --------------------------------------------------------------------------- time budget


class FakeClock:
    """A clock [s] that moves only when a test moves it: the budget rule is then exact."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@dataclass
class TimedCorridor:
    """K scenarios, one observation, reward 0, no end: every node holds all K scenarios,
    so the tree's shape is known by hand. Expansion ``i`` (its ``step`` call) moves
    ``clock`` by ``costs_s[i]`` (the last entry repeats); nothing else takes time."""

    clock: FakeClock
    costs_s: tuple[float, ...]
    num_actions: int = 3
    num_random: int = 0
    fallback_lower: float = 0.0
    steps: int = 0

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        return ScenarioBatch(states=np.zeros(num_scenarios, np.int64),
                             weights=np.ones(num_scenarios))  # fmt: skip

    def step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        self.clock.now += self.costs_s[min(self.steps, len(self.costs_s) - 1)]
        self.steps += 1
        n = states.shape[0]
        return StepBatch(states.copy(), np.zeros(n), np.zeros(n, bool), np.zeros(n, np.int64))


def _one(q: BoundQuery) -> np.ndarray:
    return np.ones(q.num_nodes)


def _timed_search(costs_s: tuple[float, ...], budget_s: float) -> tuple[SearchResult, float]:
    """The corridor with depth cap 2, L = 0 and U = 1 for every new node; returns the
    result and the clock at its end.

    By hand: trial 1 expands the root and then its action-0 child (its children sit at
    the cap, U := L = 0, so that child closes); trials 2 and 3 expand the action-1 and
    action-2 children (the highest Q upper bound first, WEU (1 - xi) gamma > 0); then the
    root's gap is 0. Four expansions in three trials, when the budget lets them run.
    """
    clock = FakeClock()
    model = TimedCorridor(clock, costs_s)
    cfg = DespotConfig(num_scenarios=4, max_depth=2, time_budget_s=budget_s)
    result = search(model, _zero, _one, cfg, np.random.default_rng(0), clock=clock)
    assert result.stats.num_expansions == model.steps
    return result, clock.now


@pytest.mark.parametrize(
    ("budget_s", "expansions", "trials", "stop"),
    [
        (10.0, 4, 3, StopReason.TARGET_GAP),  # the budget does not bind: 1.0 s in all
        (0.8, 3, 3, StopReason.TIME_BUDGET),  # at 0.75 s a 4th would end at 1.0: skipped
        (0.75, 2, 2, StopReason.TIME_BUDGET),  # at 0.5 s a 3rd would end at 0.75: not < 0.75
        (0.3, 1, 1, StopReason.TIME_BUDGET),  # at 0.25 s a 2nd would end at 0.5
        (0.0, 1, 1, StopReason.TIME_BUDGET),  # the root is always expanded
    ],
)
def test_no_expansion_started_that_would_end_past_the_budget(
    budget_s: float, expansions: int, trials: int, stop: StopReason
) -> None:
    """Every expansion takes 0.25 s on the search's clock: the search expands while the
    clock plus 0.25 s stays below the budget, and its PT is that clock, exactly."""
    result, end_s = _timed_search((0.25,), budget_s)
    s = result.stats
    assert (s.num_expansions, s.ptn, s.stop_reason) == (expansions, trials, stop)
    assert end_s == 0.25 * expansions
    assert s.pt_ms == 250.0 * expansions
    assert s.nnet_ms == 0.0  # the bounds took no time on this clock
    assert s.timed_out_in_trial == (stop == StopReason.TIME_BUDGET)
    assert end_s <= budget_s or expansions == 1  # the root's expansion is never skipped


def test_the_slowest_expansion_so_far_predicts_the_next() -> None:
    """Costs 0.125, 0.25, 0.125, ... s and a 0.7 s budget: after the third expansion (at
    0.5 s) the prediction is the slowest so far, 0.25 s, and 0.75 > 0.7 stops the search;
    the last cost (0.125 s, ending at 0.625) would have let a fourth one start."""
    result, end_s = _timed_search((0.125, 0.25, 0.125), 0.7)
    s = result.stats
    assert (s.num_expansions, s.ptn, s.stop_reason) == (3, 3, StopReason.TIME_BUDGET)
    assert end_s == 0.5 and s.pt_ms == 500.0
    # Without the budget the fourth expansion runs and the root's gap closes.
    result, end_s = _timed_search((0.125, 0.25, 0.125), 10.0)
    assert (result.stats.num_expansions, result.stats.stop_reason) == (4, StopReason.TARGET_GAP)
    assert end_s == 0.625 and result.root_upper == result.root_lower == 0.0


def test_the_search_reads_perf_counter_by_default() -> None:
    import inspect

    assert inspect.signature(search).parameters["clock"].default is time.perf_counter


# --------------------------------------------------------------------------- pi


def test_pi_rule_hand_numbers() -> None:
    q = np.array([0.0, 0.05, 0.5])
    # Clear differences: > 0.9 on the argmax under both rules and any error up to 0.1.
    for se in (np.zeros(3), np.array([0.1, 0.1, 0.0])):
        pi = planner_policy(q, sampling_error_temperature(se, 0.5, 1e-3))
        assert pi[2] > 0.9
    assert planner_policy(q, 0.1)[2] > 0.9  # the fixed rule of before
    # Within the sampling error: spread (0.6 and 0.1 standard errors below the best).
    near = np.array([0.0, 0.05, 0.06])
    pi = planner_policy(near, sampling_error_temperature(np.array([0.1, 0.1, 0.0]), 0.5, 1e-3))
    assert pi[2] < 0.5 and pi.min() > 0.1
    # Odds of e^(-z / c), c = 0.5: z = 0.6 gives e^-1.2, z = 0.1 gives e^-0.2.
    np.testing.assert_allclose(pi[:2] / pi[2], np.exp([-1.2, -0.2]), rtol=1e-4)
    # Equal Q values: exactly uniform, whatever the temperatures.
    for t in (1e-3, np.array([1e-3, 5.0, 0.2])):
        np.testing.assert_allclose(planner_policy(np.full(3, 0.7), t), np.full(3, 1 / 3))
    # Every entry > 0, sums to 1, even for huge deficits.
    extreme = planner_policy(np.array([0.0, -1e9, 1e9]), 1e-3)
    assert np.all(extreme > 0) and extreme.sum() == pytest.approx(1.0)
    p = np.array([0.5, 0.25, 0.25])
    assert entropy(p) == pytest.approx(1.5 * np.log(2.0))
    assert entropy(np.array([1.0, 0.0, 0.0])) == 0.0


def test_deficit_standard_errors_hand_numbers() -> None:
    """Equal weights: the SE of the paired differences v1 - v0 = [1, 0, -1, -2], whose
    population variance 5/4 over K = 4 gives 0.3125."""
    values = np.array([[1.0, 2.0, 3.0, 4.0], [2.0, 2.0, 2.0, 2.0]])
    se = deficit_standard_errors(values, np.ones((2, 4)), best=0)
    np.testing.assert_allclose(se, [0.0, np.sqrt(0.3125)])
    # Common random numbers: an action that differs by a constant has no error.
    se = deficit_standard_errors(np.stack([values[0], values[0] - 0.3]), np.ones((2, 4)), 0)
    np.testing.assert_allclose(se, [0.0, 0.0], atol=1e-15)
    # Weights: scenario 3 of weight 0 drops out; the others are normalised.
    w = np.array([[1.0, 1.0, 2.0, 0.0], [1.0, 1.0, 2.0, 0.0]])
    se = deficit_standard_errors(values, w, best=0)
    wn = w[0] / 4.0
    d = values[1] - values[0]
    d_mean = float(np.sum(wn * d))
    np.testing.assert_allclose(se[1], np.sqrt(np.sum((wn * (d - d_mean)) ** 2)))


@dataclass
class OneStep:
    """K scenarios, one decision: scenario s under action a earns ``rewards[a, s]`` and
    ends, with p/q factor ``importance[a, s]``."""

    rewards: np.ndarray
    importance: np.ndarray | None = None
    num_random: int = 0
    fallback_lower: float = -10.0

    @property
    def num_actions(self) -> int:
        return int(self.rewards.shape[0])

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        k = self.rewards.shape[1]
        return ScenarioBatch(states=np.arange(k, dtype=np.int64), weights=np.ones(k))

    def step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        n = states.shape[0]
        imp = None if self.importance is None else self.importance[actions, states]
        return StepBatch(
            states.copy(), self.rewards[actions, states], np.ones(n, bool), np.zeros(n, np.int64),
            imp,
        )  # fmt: skip


def _zero(q: BoundQuery) -> np.ndarray:
    return np.zeros(q.num_nodes)


@pytest.mark.parametrize("with_importance", [False, True])
def test_search_pi_follows_the_sampling_error(with_importance: bool) -> None:
    """Q and its standard errors by hand on a one-step model; pi as the rule says; the
    entropy logged; both backends the same."""
    rewards = np.array([[1.0, 0.0, 1.0, 0.0], [0.4, 0.6, 0.5, 0.5], [0.2, 0.2, 0.2, 0.2]])
    importance = np.array([[2.0, 1.0, 1.0, 1.0], [1.0] * 4, [1.0] * 4])
    model = OneStep(rewards, importance if with_importance else None)
    cfg = DespotConfig(num_scenarios=4, max_depth=3, time_budget_s=60.0, max_trials=5)
    results = []
    for backend in ("numba", "numpy"):
        with use_backend(backend):
            results.append(search(model, _zero, _zero, cfg, np.random.default_rng(0)))
    assert_same_search(*results)
    result = results[0]
    w = importance if with_importance else np.ones((3, 4))
    w = w / w.sum(axis=1, keepdims=True)
    q = (w * rewards).sum(axis=1)
    np.testing.assert_allclose(result.q_lower, q)
    best = int(np.argmax(q))
    se = deficit_standard_errors(rewards, w, best)
    np.testing.assert_allclose(result.q_std_error, se, atol=1e-15)
    temp = np.maximum(cfg.pi_min_temperature, cfg.pi_error_scale * se)
    np.testing.assert_allclose(result.pi, planner_policy(q, temp, cfg.pi_floor))
    assert result.stats.pi_entropy == pytest.approx(-np.sum(result.pi * np.log(result.pi)))
    fixed_cfg = dataclasses.replace(cfg, pi_rule=PiRule.FIXED)
    fixed = search(model, _zero, _zero, fixed_cfg, np.random.default_rng(0))
    np.testing.assert_allclose(fixed.pi, planner_policy(q, cfg.pi_temperature, cfg.pi_floor))


def test_root_returns_average_to_the_root_q_lower() -> None:
    """Each root scenario's return is its reward plus gamma times the lower bound of the
    child it reached, so their weighted mean is Q_L(root, a) (a chain model with many
    observation keys, terminals and p/q factors, after a few trials)."""
    model = ChainModel()
    cfg = DespotConfig(num_scenarios=300, max_depth=model.horizon, discount=0.97)
    rng = np.random.default_rng(4)
    run = loop._start(model, model.lower, model.upper, cfg, rng, time.perf_counter())
    t = run.tree
    for _ in range(40):
        loop._trial(run)
    step = run.root_step
    assert step is not None and t.expanded[t.child_start[0] : t.child_end[0]].sum() >= 3
    values = root_returns(t, step, cfg.discount)
    np.testing.assert_allclose(step.weights.sum(axis=1), 1.0)
    np.testing.assert_allclose((step.weights * values).sum(axis=1), t.q_lower[0], atol=1e-12)
    # Terminal scenarios return their reward only.
    k = int(t.scen_len[0])
    ends = np.ones((3, k), bool)
    cs, ce = int(t.child_start[0]), int(t.child_end[0])
    for c in range(cs, ce):
        s0 = int(t.scen_start[c])
        ends[int(t.action[c]), t.sid_buf[s0 : s0 + int(t.scen_len[c])]] = False
    assert ends.any()
    np.testing.assert_array_equal(values[ends], step.rewards[ends])
