"""Tests of the generic IS-DESPOT* search (planners.search) against numbers.

The planner is checked against the exactly solvable Tiger POMDP (finite-horizon value
iteration over beliefs), its selection rules (WEU, blocking, importance weights) against
hand computations on tiny hand-made models, and its bookkeeping against the tree it
returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from planners.model import BoundQuery, DespotModel, ScenarioBatch, StepBatch, UpperBound
from planners.search import (
    DespotConfig,
    PiRule,
    SearchResult,
    StopReason,
    TreeStorage,
    closed_by_confidence,
    is_blocked,
    planner_policy,
    propagate_weights,
    search,
    vertical_pruning_lower,
    weu,
)
from tests.planners.tiger import (
    LISTEN,
    OBS_LEFT,
    OBS_RIGHT,
    TigerModel,
    TigerParams,
    sampled_tree_value,
    tiger_optimal,
)


def _tiger_search(
    params: TigerParams, num_scenarios: int, seed: int, **overrides: object
) -> SearchResult:
    """Search Tiger to convergence: trial cap instead of a time budget, tiny target gap."""
    model = TigerModel(params)
    kwargs: dict[str, object] = {
        "num_scenarios": num_scenarios,
        "max_depth": params.horizon,
        "discount": params.discount,
        "time_budget_s": 60.0,
        "max_trials": 5000,
        "target_gap": 1e-9,
    }
    kwargs.update(overrides)
    config = DespotConfig(**kwargs)  # type: ignore[arg-type]
    return search(model, model.lower_bound, model.upper_bound, config, np.random.default_rng(seed))


# --------------------------------------------------------------------------- Tiger, exact


def test_tiger_value_iteration_hand_values() -> None:
    # Horizon 1: listening (-1) beats opening at p = 0.5 (0.5 * 10 + 0.5 * -100 = -45).
    v1, q1 = tiger_optimal(TigerParams(horizon=1))
    np.testing.assert_allclose(q1, [-1.0, -45.0, -45.0])
    assert v1 == -1.0
    # Horizon 2, opening ends the game: after one listen the belief is 0.85, opening then
    # gives 0.85 * 10 - 0.15 * 100 = -6.5 < -1, so the value is -1 - 0.95 = -1.95.
    v2, _ = tiger_optimal(TigerParams(horizon=2))
    assert v2 == pytest.approx(-1.95)


@pytest.mark.parametrize("reset_on_open", [False, True])
def test_tiger_root_value_matches_exact_value(reset_on_open: bool) -> None:
    """With K = 2000 scenarios the converged root value is within 1.0 of V*.

    DESPOT's root value is the optimal value on the sampled scenarios, an estimate of V*
    with sampling error: over 30 seeds its error at K = 2000, horizon 4, had standard
    deviation 0.28 (opening ends) and 0.17 (tiger reset), so 1.0 is a > 3.5 sigma bound
    per seed, and the mean over four seeds is held to 0.5.
    """
    params = TigerParams(horizon=4, discount=0.95, reset_on_open=reset_on_open)
    v_star, q_star = tiger_optimal(params)
    assert int(np.argmax(q_star)) == LISTEN
    errors = []
    for seed in range(4):
        result = _tiger_search(params, 2000, seed)
        assert result.stats.stop_reason == StopReason.TARGET_GAP
        assert result.root_upper - result.root_lower <= 1e-9
        assert result.action == LISTEN
        errors.append(result.root_lower - v_star)
    assert np.max(np.abs(errors)) < 1.0, errors
    assert abs(np.mean(errors)) < 0.5, errors


@pytest.mark.parametrize(
    "params",
    [
        TigerParams(horizon=4),
        TigerParams(horizon=4, reset_on_open=True),
        TigerParams(horizon=3, reset_on_open=True, proposal_accuracy=0.7),
    ],
)
def test_converged_search_equals_full_tree_reference(params: TigerParams) -> None:
    """Fast kernel vs slow reference: with valid bounds the search proves the optimum of
    the sampled tree exactly, though it expands only part of the tree."""
    result = _tiger_search(params, 200, 3)
    config = DespotConfig(num_scenarios=200, max_depth=params.horizon, discount=params.discount)
    reference = sampled_tree_value(TigerModel(params), config, 3)
    assert result.root_lower == pytest.approx(reference, abs=1e-9)
    assert result.root_upper == pytest.approx(reference, abs=1e-9)


def test_tiger_error_shrinks_with_more_scenarios() -> None:
    """Mean |V_root - V*| over four seeds: about 2.9 at K = 50, 0.2 at K = 2000."""
    params = TigerParams(horizon=4, discount=0.95)
    v_star, _ = tiger_optimal(params)

    def mean_error(k: int) -> float:
        return float(
            np.mean([abs(_tiger_search(params, k, s).root_lower - v_star) for s in range(4)])
        )

    small, large = mean_error(50), mean_error(2000)
    assert large < 0.5
    assert large < 0.5 * small, (small, large)


def test_tiger_importance_sampled_listening_is_unbiased() -> None:
    """IS-DESPOT: listening outcomes sampled with accuracy 0.7 instead of 0.85, weighted
    by p/q, still give V* (the rare wrong report is sampled more often)."""
    params = TigerParams(horizon=4, discount=0.95, reset_on_open=True, proposal_accuracy=0.7)
    v_star, _ = tiger_optimal(params)
    errors = [_tiger_search(params, 2000, seed).root_lower - v_star for seed in range(4)]
    assert np.max(np.abs(errors)) < 1.0, errors
    assert _tiger_search(params, 500, 0).action == LISTEN


# --------------------------------------------------------------------------- pure functions


def test_weu_hand_numbers() -> None:
    # Root gap 10, xi 0.95, gamma 0.9, two children at depth 1:
    # 0.3 * (0.9 * 5 - 9.5) = -1.5 and 0.7 * (0.9 * 12 - 9.5) = 0.91.
    values = weu(
        np.array([5.0, 12.0]),
        np.array([0.3, 0.7]),
        np.array([1, 1]),
        root_gap=10.0,
        root_weight=1.0,
        xi=0.95,
        discount=0.9,
    )
    np.testing.assert_allclose(values, [-1.5, 0.91])


def test_is_blocked_hand_numbers() -> None:
    util = np.array([5.0, 5.0])
    default = np.array([3.0, 3.0])
    penalty = np.array([1.0, 2.5])
    np.testing.assert_array_equal(is_blocked(util, default, penalty), [False, True])
    # Two policy nodes at a penalty of 1 cost 2: 5 - 2 = 3 no longer beats 3.
    np.testing.assert_array_equal(is_blocked(util, default, penalty, count=2), [True, True])


def test_propagate_weights_renormalises_to_parent() -> None:
    w = np.full(4, 0.25)
    ratio = np.array([[2.0, 2.0, 1.0, 1.0], [3.0, 3.0, 3.0, 3.0]])
    out = propagate_weights(w, ratio, normalize=True)
    np.testing.assert_allclose(out, [[1 / 3, 1 / 3, 1 / 6, 1 / 6], [0.25] * 4])
    raw = propagate_weights(w, ratio, normalize=False)
    np.testing.assert_allclose(raw, [[0.5, 0.5, 0.25, 0.25], [0.75] * 4])
    # All factors zero: the action keeps weight zero instead of dividing by zero.
    np.testing.assert_array_equal(propagate_weights(w, np.zeros((1, 4))), np.zeros((1, 4)))


def test_planner_policy_positive_and_tempered() -> None:
    q = np.array([1.0, 0.5, -1000.0])
    warm = planner_policy(q, temperature=1.0)
    cold = planner_policy(q, temperature=0.1)
    for pi in (warm, cold):
        assert pi.sum() == pytest.approx(1.0)
        assert np.all(pi > 0.0)
        assert int(np.argmax(pi)) == 0
    # Lower temperature, more peaked: exp(0.5 / 0.1) vs exp(0.5 / 1) odds.
    assert cold[0] > warm[0]
    assert cold[0] / cold[1] == pytest.approx(np.exp(5.0), rel=1e-3)  # floor 1e-6 shifts it
    assert warm[0] / warm[1] == pytest.approx(np.exp(0.5), rel=1e-3)
    # Huge logit differences do not overflow, and the floor keeps the loser above zero.
    extreme = planner_policy(np.array([0.0, -1e9, 1e9]), temperature=1e-3)
    assert np.all(np.isfinite(extreme)) and np.all(extreme > 0.0)


def test_vertical_pruning_lower_hand_numbers() -> None:
    out = vertical_pruning_lower(
        np.array([0.0, -10.0]), np.array([10.0, 10.0]), np.array([0.5, 2.0])
    )
    np.testing.assert_allclose(out, [5.0, 10.0])  # phi clipped to 1


# --------------------------------------------------------------------------- tiny models


@dataclass
class TableModel:
    """Scenario i's state is i; obs key, reward and p/q factor come from [A, K] tables.

    All scenarios terminate after one step unless ``chain`` is set (then they go on with
    the same tables at every depth).
    """

    weights: np.ndarray
    obs: np.ndarray
    rewards: np.ndarray
    importance: np.ndarray | None = None
    chain: bool = False
    fallback: float = -100.0

    @property
    def num_actions(self) -> int:
        return int(self.obs.shape[0])

    num_random: int = 0

    @property
    def fallback_lower(self) -> float:
        return self.fallback

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        k = self.weights.shape[0]
        return ScenarioBatch(states=np.arange(k, dtype=np.int64), weights=self.weights.copy())

    def step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        assert uniforms.shape == (states.shape[0], 0)
        return StepBatch(
            next_states=states.copy(),
            rewards=self.rewards[actions, states],
            terminal=np.full(states.shape[0], not self.chain),
            obs_keys=self.obs[actions, states].astype(np.int64),
            importance=None if self.importance is None else self.importance[actions, states],
        )


def _config(**overrides: object) -> DespotConfig:
    kwargs: dict[str, object] = {"time_budget_s": 60.0, "discount": 1.0}
    kwargs.update(overrides)
    return DespotConfig(**kwargs)  # type: ignore[arg-type]


def test_models_satisfy_protocol() -> None:
    assert isinstance(TigerModel(), DespotModel)
    table = TableModel(np.ones(2), np.zeros((1, 2)), np.zeros((1, 2)))
    assert isinstance(table, DespotModel)


def test_trial_follows_weu_not_weight() -> None:
    """Root gap 10 -> 7 after expansion; WEU picks the light child with the large gap.

    Children (gamma 1, xi 0.95, root gap 7): key 0 weighs 0.4 with gap 10,
    WEU 0.4 * (10 - 6.65) = 1.34 > 0; key 1 weighs 0.6 with gap 5, WEU 0.6 * (5 - 6.65) < 0.
    Key 0's expansion puts its child at the depth cap 2, where U := L = 0, so the trial
    ends there and the root's U falls to 0.4 * 0 + 0.6 * 5 = 3.
    """
    model = TableModel(
        weights=np.array([0.1, 0.2, 0.3, 0.4]),
        obs=np.array([[0, 1, 0, 1]]),
        rewards=np.zeros((1, 4)),
        chain=True,
    )

    def upper(q: BoundQuery) -> np.ndarray:
        return np.where(q.depth == 0, 10.0, np.where(q.obs_keys == 0, 10.0, 5.0))

    def lower(q: BoundQuery) -> np.ndarray:
        return np.zeros(q.num_nodes)

    result = search(
        model, lower, upper, _config(max_depth=2, max_trials=1), np.random.default_rng(0)
    )
    tree = result.tree
    assert result.root_upper == pytest.approx(3.0)
    np.testing.assert_array_equal(tree.upper[tree.depth == 2], tree.lower[tree.depth == 2])
    key0 = int(np.flatnonzero((tree.depth == 1) & (tree.obs_key == 0))[0])
    key1 = int(np.flatnonzero((tree.depth == 1) & (tree.obs_key == 1))[0])
    np.testing.assert_allclose(tree.weight[[key0, key1]], [0.4, 0.6])
    assert tree.visits[key0] == 1 and tree.visits[key1] == 0
    assert tree.expanded[key0] and not tree.expanded[key1]


def test_children_weights_renormalise_after_importance() -> None:
    """Four scenarios of weight 0.25; action 0 has p/q = [2, 2, 1, 1], action 1 = 3 each."""
    model = TableModel(
        weights=np.ones(4),
        obs=np.array([[0, 0, 1, 1], [0, 1, 0, 1]]),
        rewards=np.array([[0.0, 1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 0.0]]),
        importance=np.array([[2.0, 2.0, 1.0, 1.0], [3.0, 3.0, 3.0, 3.0]]),
        chain=True,
    )

    def zero(q: BoundQuery) -> np.ndarray:
        return np.zeros(q.num_nodes)

    def children(normalize: bool) -> tuple[np.ndarray, np.ndarray]:
        cfg = _config(max_depth=1, max_trials=1, normalize_importance=normalize)
        tree = search(model, zero, zero, cfg, np.random.default_rng(0)).tree
        return tree.weight[1:], tree.q_reward[0]

    weights, q_reward = children(normalize=True)
    # Action 0: raw [0.5, 0.5, 0.25, 0.25] -> [1/3, 1/3, 1/6, 1/6]; keys {0, 1}, {2, 3}.
    # Action 1: the constant factor normalises away: keys {0, 2}, {1, 3} at 0.5 each.
    np.testing.assert_allclose(weights, [2 / 3, 1 / 3, 0.5, 0.5])
    # Weighted mean reward of action 0: 1/3 * 1 + 1/6 * 2 + 1/6 * 3 = 7/6.
    np.testing.assert_allclose(q_reward, [7 / 6, 0.0])
    weights, _ = children(normalize=False)
    np.testing.assert_allclose(weights, [1.0, 0.5, 1.5, 1.5])


def test_regularisation_blocks_node_that_cannot_pay() -> None:
    """lambda 0.1, child weight 0.5 at depth 1 (gamma 1): local penalty 0.2.

    The child with U = 0.5 keeps 0.3 > 0 = L0 and stays open; the one with U = 0.15 is
    blocked at birth, its bounds set to its default value 0.
    """
    model = TableModel(
        weights=np.ones(4), obs=np.array([[0, 0, 1, 1]]), rewards=np.zeros((1, 4)), chain=True
    )

    def upper(q: BoundQuery) -> np.ndarray:
        return np.where(q.depth == 0, 1.0, np.where(q.obs_keys == 0, 0.5, 0.15))

    def lower(q: BoundQuery) -> np.ndarray:
        return np.zeros(q.num_nodes)

    cfg = _config(max_depth=3, max_trials=1, regularization=0.1)
    result = search(model, lower, upper, cfg, np.random.default_rng(0))
    tree = result.tree
    np.testing.assert_array_equal(tree.blocked[1:3], [False, True])
    assert tree.upper[2] == tree.lower[2] == 0.0
    assert result.stats.blocked_nodes == int(tree.blocked.sum()) >= 1
    assert np.all(tree.upper >= tree.lower)


def test_regularisation_on_tiger_keeps_listening() -> None:
    params = TigerParams(horizon=5, reset_on_open=True)
    result = _tiger_search(params, 500, 0, regularization=0.05)
    tree = result.tree
    assert result.action == LISTEN
    assert result.stats.blocked_nodes == int(tree.blocked.sum()) > 0
    assert np.all(tree.upper >= tree.lower)
    np.testing.assert_array_equal(tree.lower[tree.blocked], tree.default_lower[tree.blocked])


# --------------------------------------------------------------------------- degenerate cases


def test_non_finite_bounds_fall_back_and_are_counted() -> None:
    params = TigerParams(horizon=4)
    model = TigerModel(params)

    def lower(q: BoundQuery) -> np.ndarray:
        out = model.lower_bound(q)
        return np.where(q.obs_keys == OBS_LEFT, np.nan, out)

    def upper(q: BoundQuery) -> np.ndarray:
        out = model.upper_bound(q)
        return np.where(q.obs_keys == OBS_RIGHT, np.inf, out)

    cfg = _config(num_scenarios=200, max_depth=4, discount=0.95, max_trials=200)
    result = search(model, lower, upper, cfg, np.random.default_rng(0))
    tree, stats = result.tree, result.stats
    left, right = tree.obs_key == OBS_LEFT, tree.obs_key == OBS_RIGHT
    assert stats.lower_fallbacks == int(left.sum()) > 0
    assert stats.upper_fallbacks == int(right.sum()) > 0
    np.testing.assert_array_equal(tree.default_lower[left], model.fallback_lower)
    np.testing.assert_array_equal(tree.initial_upper[right], tree.default_lower[right])
    for arr in (tree.lower, tree.upper, tree.q_lower, tree.q_upper, result.pi):
        assert np.all(np.isfinite(arr))
    assert np.all(tree.upper >= tree.lower)


def test_upper_below_lower_is_clipped_and_recorded() -> None:
    model = TigerModel(TigerParams(horizon=3))

    def upper(q: BoundQuery) -> np.ndarray:
        return model.lower_bound(q) - 5.0

    cfg = _config(num_scenarios=100, max_depth=3, discount=0.95, max_trials=20)
    result = search(model, model.lower_bound, upper, cfg, np.random.default_rng(0))
    assert result.stats.bound_clips >= result.stats.bnn  # every node was born with U < L
    assert np.all(result.tree.upper >= result.tree.lower)


def test_vertical_pruning_with_full_confidence_ends_at_first_layer() -> None:
    """phi = 1 makes L = U at every new node: one expansion closes the root gap."""
    params = TigerParams(horizon=10, reset_on_open=True)
    model = TigerModel(params)

    def upper(q: BoundQuery) -> UpperBound:
        return UpperBound(model.upper_bound(q), np.ones(q.num_nodes))

    cfg = _config(num_scenarios=200, max_depth=10, discount=0.95)
    result = search(model, model.lower_bound, upper, cfg, np.random.default_rng(0))
    assert result.stats.ptn == 1
    assert result.stats.num_expansions == 1
    assert result.stats.stop_reason == StopReason.TARGET_GAP
    assert result.root_upper - result.root_lower <= 1e-9


def test_the_search_blends_the_lower_bound_by_the_upper_bounds_confidence() -> None:
    """An upper bound that brings phi: the upper callback sees the lower one's values, each
    new node's lower bound is (1 - phi) L + phi U (phi clipped, a NaN phi = 0), and the tree
    keeps phi and the unblended L; a plain upper bound leaves L and phi = 0."""
    model = TigerModel(TigerParams(horizon=4, reset_on_open=True))
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    raw_phi = np.array([0.5, 2.0, -1.0, np.nan, 0.25])

    def upper(q: BoundQuery) -> UpperBound:
        assert q.lower is not None and not q.lower.flags.writeable
        np.testing.assert_array_equal(q.lower, model.lower_bound(q))
        u = model.upper_bound(q)
        phi = raw_phi[q.node_ids % raw_phi.size]
        seen.append((q.node_ids.copy(), q.lower.copy(), u, phi))
        return UpperBound(u, phi)

    cfg = _config(num_scenarios=50, max_depth=4, discount=0.95, max_trials=3, target_gap=0.0)
    tree = search(model, model.lower_bound, upper, cfg, np.random.default_rng(0)).tree
    assert sum(len(s[0]) for s in seen) == tree.num_nodes
    for ids, lo, u, phi in seen:
        used = np.clip(np.nan_to_num(phi, nan=0.0), 0.0, 1.0)  # 0.5, 1, 0, 0, 0.25
        np.testing.assert_array_equal(tree.confidence[ids], used)
        np.testing.assert_array_equal(tree.unblended_lower[ids], lo)
        np.testing.assert_allclose(tree.default_lower[ids], (1.0 - used) * lo + used * u)
    plain = search(model, model.lower_bound, model.upper_bound, cfg, np.random.default_rng(0))
    assert not plain.tree.confidence.any() and not plain.tree.closed_by_confidence.any()
    np.testing.assert_array_equal(plain.tree.unblended_lower, plain.tree.default_lower)


def test_closed_by_confidence_hand_numbers() -> None:
    """Root gap 1, xi 0.5, gamma 0.5: a node at depth 1 stops a trial when 0.5 gap <= 0.5."""
    out = closed_by_confidence(
        gap=np.array([0.5, 1.5, 0.5, 0.5, 0.5]),
        unblended_gap=np.array([3.0, 3.0, 1.0, 3.0, np.nan]),
        confidence=np.array([0.5, 0.5, 0.5, 0.0, 0.5]),
        weight=np.full(5, 0.2),
        depth=np.ones(5, dtype=np.int64),
        root_gap=1.0,
        root_weight=1.0,
        xi=0.5,
        discount=0.5,
    )
    # closed; blended gap too wide; open without the blend anyway; no phi; no L_tr
    np.testing.assert_array_equal(out, [True, False, False, False, False])


def test_pruned_nodes_follow_the_configs_prune_gap() -> None:
    """``TreeArrays.pruned``: unexpanded nodes below the root and above the cap whose gap
    is at most ``DespotConfig.prune_gap`` (at the default, closed gaps only)."""
    model = TigerModel(TigerParams(horizon=6, reset_on_open=True))
    for prune_gap in (1e-9, 45.0):  # Tiger's leaf gaps here: 31.4, 40.8, 49.8
        cfg = _config(num_scenarios=50, max_depth=6, discount=0.95, max_trials=4,
                      prune_gap=prune_gap)  # fmt: skip
        t = search(model, model.lower_bound, model.upper_bound, cfg, np.random.default_rng(0)).tree
        leaf = ~t.expanded & (t.depth > 0) & (t.depth < 6)
        np.testing.assert_array_equal(t.pruned, leaf & (t.upper - t.lower <= prune_gap))
        if prune_gap > 1:
            assert t.pruned.sum() > 0


def test_time_budget_kept_with_slow_callback() -> None:
    """A network that takes 5 ms a call on the search's clock (the only thing that moves
    it): its time counts in NNET and in the 50 ms budget, which it overruns by at most
    one call (an expansion's cost is predicted from the slowest seen, per scenario)."""
    params = TigerParams(horizon=20, reset_on_open=True)
    model = TigerModel(params)
    now = [0.0]

    def slow_upper(q: BoundQuery) -> np.ndarray:
        now[0] += 0.005  # a slow network
        return model.upper_bound(q)

    cfg = DespotConfig(num_scenarios=500, max_depth=20, discount=0.95, time_budget_s=0.05)
    result = search(model, model.lower_bound, slow_upper, cfg, np.random.default_rng(0),
                    clock=lambda: now[0])  # fmt: skip
    s = result.stats
    assert s.ptn >= 1
    assert s.stop_reason == StopReason.TIME_BUDGET
    assert s.nnet_ms == pytest.approx(5.0 * s.num_bound_calls)
    assert s.pt_ms == pytest.approx(s.nnet_ms) and s.pt_ms == pytest.approx(now[0] * 1e3)
    assert s.pt_ms <= 55.0 + 1e-9


@pytest.mark.parametrize("limit", [1, 40, 300])
def test_node_limit_stops_the_search(limit: int) -> None:
    params = TigerParams(horizon=20, reset_on_open=True)
    model = TigerModel(params)
    cfg = DespotConfig(num_scenarios=200, max_depth=20, discount=0.95, time_budget_s=60.0,
                       target_gap=0.0, max_belief_nodes=limit)  # fmt: skip
    result = search(model, model.lower_bound, model.upper_bound, cfg, np.random.default_rng(0))
    assert result.stats.stop_reason == StopReason.NODE_LIMIT
    # Tiger: an expansion adds at most 3 actions x 2 observations = 6 children.
    assert limit <= result.stats.bnn < max(limit, 1 + 6) + 6
    unlimited = search(
        model, model.lower_bound, model.upper_bound,
        DespotConfig(num_scenarios=200, max_depth=20, discount=0.95, time_budget_s=60.0,
                     target_gap=0.0, max_trials=200),
        np.random.default_rng(0),
    )  # fmt: skip
    assert unlimited.stats.bnn > 300  # the limit, not convergence, stopped the searches


def test_zero_budget_still_expands_root() -> None:
    model = TigerModel(TigerParams(horizon=5))
    cfg = DespotConfig(num_scenarios=50, max_depth=5, discount=0.95, time_budget_s=0.0)
    result = search(model, model.lower_bound, model.upper_bound, cfg, np.random.default_rng(0))
    assert result.stats.ptn == 1
    assert result.tree.expanded[0]
    assert np.all(result.pi > 0)


class _EmptyTiger(TigerModel):
    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        return ScenarioBatch(states=np.zeros(0, dtype=np.int64), weights=np.zeros(0))


class _ZeroWeightTiger(TigerModel):
    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        return ScenarioBatch(
            states=np.zeros(num_scenarios, dtype=np.int64), weights=np.zeros(num_scenarios)
        )


@pytest.mark.parametrize(
    ("model_cls", "message"), [(_EmptyTiger, "0 scenarios"), (_ZeroWeightTiger, "zero")]
)
def test_degenerate_belief_raises(model_cls: type[TigerModel], message: str) -> None:
    model = model_cls()
    with pytest.raises(ValueError, match=message):
        search(model, model.lower_bound, model.upper_bound, _config(), np.random.default_rng(0))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("pi_temperature", 0.0),
        ("pi_error_scale", 0.0),
        ("pi_min_temperature", -1.0),
        ("pi_rule", "softmax"),
        ("max_scenario_rows", 0),
    ],
)
def test_invalid_config_raises(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        DespotConfig(**{field: value})  # type: ignore[arg-type]


# --------------------------------------------------------------------------- bookkeeping


def test_pi_of_search_is_a_positive_distribution() -> None:
    result = _tiger_search(TigerParams(horizon=4), 500, 0)
    assert result.pi.shape == (3,)
    assert result.pi.sum() == pytest.approx(1.0)
    assert np.all(result.pi > 0.0)
    assert int(np.argmax(result.pi)) == result.action == int(np.argmax(result.q_lower))
    warm = _tiger_search(TigerParams(horizon=4), 500, 0, pi_rule=PiRule.FIXED, pi_temperature=100.0)
    assert warm.pi.max() < result.pi.max()
    assert result.stats.pi_entropy == pytest.approx(-np.sum(result.pi * np.log(result.pi)))


def test_stats_consistent_with_tree() -> None:
    params = TigerParams(horizon=20, reset_on_open=True)
    result = _tiger_search(params, 300, 1, max_trials=40)
    tree, stats = result.tree, result.stats
    n = tree.num_nodes
    assert stats.bnn == n
    assert stats.ptn == 40 == tree.visits[0]
    assert stats.stop_reason == StopReason.MAX_TRIALS
    assert stats.num_expansions == int(tree.expanded.sum())
    assert stats.obf == pytest.approx((n - 1) / (stats.num_expansions * 3))
    assert int(tree.q_num_children.sum()) == n - 1
    assert stats.num_bound_calls == 1 + int(
        (tree.expanded & (tree.child_end > tree.child_start)).sum()
    )
    assert 1.0 <= stats.ptd <= 20.0
    assert stats.capacity_growths == 0
    assert 0.0 <= stats.nnet_ms <= stats.pt_ms
    # Tree structure: parents, depths, weights, bounds.
    child = np.arange(1, n)
    assert np.all(tree.parent[child] < child)
    np.testing.assert_array_equal(tree.depth[child], tree.depth[tree.parent[child]] + 1)
    sums = np.bincount(tree.parent[child], weights=tree.weight[child], minlength=n)
    expanded = np.flatnonzero(tree.expanded)
    # Tiger with resets never terminates, so children of all A actions sum to A * parent.
    np.testing.assert_allclose(sums[expanded], 3 * tree.weight[expanded])
    assert np.all(tree.upper >= tree.lower)
    assert tree.weight[0] == 1.0 and tree.num_scenarios[0] == 300
    # The greedy path starts with the chosen action and follows parent links.
    assert result.path_actions[0] == result.action
    np.testing.assert_array_equal(tree.parent[result.path_nodes[1:]], result.path_nodes[:-1])
    np.testing.assert_array_equal(
        tree.action[result.path_nodes[1:]], result.path_actions[: len(result.path_nodes) - 1]
    )


def test_same_seed_same_tree() -> None:
    params = TigerParams(horizon=10, reset_on_open=True, proposal_accuracy=0.75)
    a = _tiger_search(params, 300, 7, max_trials=30)
    b = _tiger_search(params, 300, 7, max_trials=30)
    for field in a.tree.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a.tree, field), getattr(b.tree, field))
    np.testing.assert_array_equal(a.pi, b.pi)
    c = _tiger_search(params, 300, 8, max_trials=30)
    assert c.tree.num_nodes != a.tree.num_nodes or not np.array_equal(c.tree.weight, a.tree.weight)


# --------------------------------------------------------------------------- settled stop
def test_root_settled_hand_cases() -> None:
    from planners.search.loop import root_settled

    t = TreeStorage.for_config(DespotConfig(max_nodes=8, max_scenario_rows=64), 3)
    t.expanded[0] = False
    assert not root_settled(t)  # not expanded yet
    t.expanded[0] = True
    t.q_lower[0] = [1.0, 3.0, 0.0]
    t.q_upper[0] = [2.9, 5.0, 3.0]
    assert root_settled(t)  # best L 3.0 >= the others' U 2.9 and 3.0
    t.q_upper[0, 2] = 3.01
    assert not root_settled(t)


def test_settled_stop_keeps_the_action_and_searches_less() -> None:
    """Tiger: stopping once the best root action's Q lower bound reaches every other
    action's Q upper bound keeps the converged search's action, with fewer trials."""
    params = TigerParams(horizon=4, discount=0.95)
    for seed in range(3):
        full = _tiger_search(params, 500, seed)
        settled = _tiger_search(params, 500, seed, stop_when_settled=True)
        assert settled.stats.stop_reason == StopReason.SETTLED
        assert settled.action == full.action == LISTEN
        assert settled.stats.ptn < full.stats.ptn
        ql, qu = settled.tree.q_lower[0], settled.tree.q_upper[0]
        assert ql[LISTEN] >= np.delete(qu, LISTEN).max()
