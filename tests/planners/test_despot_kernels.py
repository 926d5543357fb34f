"""The compiled bookkeeping of IS-DESPOT* (planners.search._kernels) against its reference.

Each kernel is checked against the numpy function it reproduces, each bookkeeping function
of ``_kernels`` against its twin in ``_reference`` on the same tree, and whole searches on
the ``"numba"`` backend are checked to build the identical tree (every field of
``TreeArrays``, the result and the statistics except wall times) as on the ``"numpy"``
backend (``envs.backend.use_backend``), on Tiger, on a random chain model with many
observation keys and importance weights, and on the driving model (its simulator pinned
to one backend, so that only the search's bookkeeping differs).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable

import numpy as np
import pytest

from envs import Simulator, parse_scene_id, use_backend
from envs.control import pure_pursuit
from envs.scenarios import layout
from planners.driving.belief import IntentionBelief
from planners.driving.model import DrivingModel, DrivingModelConfig, DrivingWorld
from planners.model import BoundQuery, ScenarioBatch, StepBatch, UpperBound
from planners.search import (
    DespotConfig,
    SearchResult,
    StopReason,
    _numpy_order,
    _reference,
    is_blocked,
    loop,
    propagate_weights,
    search,
    weu,
)
from planners.search import _kernels as kern
from planners.search.config import SearchConstants
from planners.search.tree import ROOT_INDEX, Counter, NodeFloat, NodeInt, TreeStorage
from tests.planners.tiger import TigerModel, TigerParams

# --------------------------------------------------------------------------- helpers


def _run(backend: str, fn: Callable[[], SearchResult]) -> SearchResult:
    with use_backend(backend):
        return fn()


def assert_same_search(a: SearchResult, b: SearchResult) -> None:
    """Identical trees, results and statistics (wall times aside)."""
    for field in dataclasses.fields(a.tree):
        x, y = getattr(a.tree, field.name), getattr(b.tree, field.name)
        assert x.dtype == y.dtype, field.name
        np.testing.assert_array_equal(x, y, err_msg=field.name)
    for name in ("pi", "q_lower", "q_upper", "path_nodes", "path_actions"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.action, a.root_lower, a.root_upper) == (b.action, b.root_lower, b.root_upper)
    sa, sb = dataclasses.asdict(a.stats), dataclasses.asdict(b.stats)
    for name in ("pt_ms", "nnet_ms"):
        sa.pop(name), sb.pop(name)
    assert sa == sb


def _compare(fn: Callable[[], SearchResult]) -> SearchResult:
    compiled = _run("numba", fn)
    assert_same_search(compiled, _run("numpy", fn))
    return compiled


def assert_same_tree(a: TreeStorage, b: TreeStorage) -> None:
    """The used rows are equal (the rest of a reused storage is left as it was)."""
    assert (a.size, a.entries) == (b.size, b.entries)
    for name, arr in a.blocks.items():
        np.testing.assert_array_equal(arr[:, : a.size], b.blocks[name][:, : b.size], err_msg=name)
    for name in ("weight_buf", "sid_buf"):
        np.testing.assert_array_equal(
            getattr(a, name)[: a.entries], getattr(b, name)[: b.entries], err_msg=name
        )


def test_the_switch_picks_the_bookkeeping() -> None:
    assert loop.bookkeeping() is kern
    with use_backend("numpy"):
        assert loop.bookkeeping() is _reference
        with use_backend("numba"):
            assert loop.bookkeeping() is kern
        assert loop.bookkeeping() is _reference
    assert loop.bookkeeping() is kern
    with pytest.raises(ValueError, match="unknown backend"), use_backend("cuda"):
        pass


# --------------------------------------------------------------------------- summation


LENGTHS = [*range(0, 300), 383, 511, 1000, 1500, 2001, 4097, 9000, 20011]


def test_numpy_sum_follows_numpy_order() -> None:
    rng = np.random.default_rng(0)
    for n in LENGTHS:
        x = rng.random(n + 5) * 10.0 ** rng.integers(-6, 6, n + 5)
        assert _numpy_order.numpy_sum(x, 3, n) == x[3 : 3 + n].sum(), n
        if n >= 1:
            got = _numpy_order.numpy_reduceat_sum(x, 3, n)
            assert got == np.add.reduceat(x[3 : 3 + n], [0])[0], n
    for n in (5, 9, 130, 500, 2000, 9001):  # row sums of an [A, n] array
        x = rng.random((3, n)) * 10.0 ** rng.integers(-6, 6, (3, n))
        sums = x.sum(axis=1)
        for row in range(3):
            assert _numpy_order.numpy_sum(x.ravel(), row * n, n) == sums[row]


def test_segment_sort_equals_lexsort() -> None:
    rng = np.random.default_rng(1)
    for distinct in (1, 2, 5, 16, 17, 60):
        for n in (0, 1, 2, 7, 40, 500):
            keys = rng.integers(-(10**12), 10**12, distinct)[rng.integers(0, distinct, n + 4)]
            order = np.arange(n + 4, dtype=np.int64)
            _numpy_order.sort_segment_by_key(order, 2, n + 2, keys)
            ref = 2 + np.lexsort((keys[2 : n + 2],))
            np.testing.assert_array_equal(order[2 : n + 2], ref)
            np.testing.assert_array_equal(order[[0, 1, n + 2, n + 3]], [0, 1, n + 2, n + 3])


# --------------------------------------------------------------------------- rules


def _node_block(m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Float and int node blocks of a root (row 0) and m random nodes."""
    fl = np.zeros((len(NodeFloat), m + 1))
    it = np.zeros((len(NodeInt), m + 1), dtype=np.int64)
    fl[NodeFloat.LOWER] = rng.normal(size=m + 1)
    fl[NodeFloat.UPPER] = fl[NodeFloat.LOWER] + rng.exponential(size=m + 1) * (
        rng.random(m + 1) < 0.9
    )
    fl[NodeFloat.WEIGHT] = rng.random(m + 1)
    fl[NodeFloat.WEIGHT, ROOT_INDEX] = 1.0
    it[NodeInt.DEPTH] = rng.integers(0, 21, m + 1)
    it[NodeInt.DEPTH, ROOT_INDEX] = 0
    return fl, it


@pytest.mark.parametrize("discount", [1.0, 0.98, 0.95, 0.9])
def test_weu_child_equals_weu(discount: float) -> None:
    rng = np.random.default_rng(2)
    table = SearchConstants.of(DespotConfig(max_depth=20, discount=discount), 3, -1.0).weu_pow
    for m in (1, 2, 3, 8, 17, 40):
        for _ in range(20):
            fl, it = _node_block(m, rng)
            xi = float(rng.uniform(0.05, 1.0))
            values = weu(
                fl[NodeFloat.UPPER, 1:] - fl[NodeFloat.LOWER, 1:],
                fl[NodeFloat.WEIGHT, 1:],
                it[NodeInt.DEPTH, 1:],
                float(fl[NodeFloat.UPPER, 0] - fl[NodeFloat.LOWER, 0]),
                1.0,
                xi,
                discount,
            )
            row, value = kern._weu_child(1, m + 1, fl, it, xi, table)
            assert row == 1 + int(values.argmax())
            assert value == values.max()


def test_store_bounds_repairs_and_blocks_as_reference() -> None:
    """Fallbacks, clipping and blocking at birth on hand-made raw bounds, both twins."""
    lower_raw = np.array([0.0, np.nan, 1.0, 2.0, -np.inf, 0.5])
    upper_raw = np.array([1.0, 3.0, np.inf, 2.0 - 1e-12, 5.0, 0.5 + 0.05])
    penalty = np.array([0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    consts = SearchConstants.of(DespotConfig(regularization=0.1), 3, -50.0)
    trees, counts = [], []
    for ops in (kern, _reference):
        t = TreeStorage(7, 3, 16)
        t.reset(np.zeros((4, 2)))
        t.init_rows(0, 7)
        t.size = 7
        t.penalty[1:] = penalty
        c = np.zeros(len(Counter), dtype=np.int64)
        ops.store_bounds(t, 1, 6, lower_raw, upper_raw, consts, c)
        trees.append(t)
        counts.append(c)
    assert_same_tree(*trees)
    np.testing.assert_array_equal(*counts)
    t = trees[0]
    lower = np.where(np.isfinite(lower_raw), lower_raw, -50.0)
    upper = np.where(np.isfinite(upper_raw), upper_raw, lower)
    upper = np.maximum(upper, lower)
    block = is_blocked(upper, lower, penalty)
    np.testing.assert_array_equal(t.default_lower[1:], lower)
    np.testing.assert_array_equal(t.initial_upper[1:], upper)
    np.testing.assert_array_equal(t.upper[1:], np.where(block, lower, upper))
    np.testing.assert_array_equal(t.blocked[1:], block)
    # 2 fallbacks each; no real clip (2 - 1e-12 < 2 is noise); blocked: the U = L node,
    # the 0.05 gap below the 0.1 penalty, the upper fallback (U = L).
    np.testing.assert_array_equal(counts[0], [2, 1, 0, 3])
    assert t.blocked[1:].tolist() == [False, False, True, True, False, True]


def _expanded_tiger_root(cfg: DespotConfig, seed: int = 0) -> loop._Run:
    """A search run on Tiger whose root is expanded (numpy bookkeeping)."""
    model = TigerModel(TigerParams(horizon=5, reset_on_open=True))
    with use_backend("numpy"):
        run = loop._start(
            model, model.lower_bound, model.upper_bound, cfg, np.random.default_rng(seed), 0.0
        )
        loop._expand(run, ROOT_INDEX)
    return run


@pytest.mark.parametrize("regularization", [0.0, 0.02])
def test_update_node_and_backup_equal_reference(regularization: float) -> None:
    """Random child bounds under an expanded Tiger root: kernel == reference."""
    rng = np.random.default_rng(3)
    cfg = DespotConfig(num_scenarios=300, max_depth=5, discount=0.95, regularization=regularization)
    for _ in range(30):
        run = _expanded_tiger_root(cfg)
        t = run.tree
        n = t.size
        t.lower[1:n] = rng.normal(size=n - 1) * 5
        t.upper[1:n] = t.lower[1:n] + rng.exponential(size=n - 1) * (rng.random(n - 1) < 0.8)
        t.util_upper[1:n] = t.upper[1:n] + rng.exponential(size=n - 1)
        t.lower[0] = rng.normal() * 5
        t.upper[0] = t.lower[0] + rng.exponential() * 10
        other = t.copy()
        counts = run.counts.copy()
        path = np.array([ROOT_INDEX, 1 + int(rng.integers(0, n - 1)), 0])
        blocked = _reference.backup_path(t, path, 2, run.consts, run.counts)
        got = kern.backup_path(other, path, 2, run.consts, counts)
        assert got == blocked
        assert_same_tree(other, t)
        np.testing.assert_array_equal(counts, run.counts)


@pytest.mark.parametrize("normalize", [True, False])
def test_expansion_weights_equal_propagate_weights(normalize: bool) -> None:
    params = TigerParams(horizon=3, reset_on_open=True, proposal_accuracy=0.6)
    model = TigerModel(params)
    cfg = DespotConfig(
        num_scenarios=257, max_depth=3, discount=0.95, normalize_importance=normalize
    )
    run = loop._start(
        model, model.lower_bound, model.upper_bound, cfg, np.random.default_rng(5), 0.0
    )
    t = run.tree
    n = int(t.scen_len[0])
    states = np.concatenate([t.state_buf[:n]] * 3)
    acts = np.repeat(np.arange(3), n)
    unif = np.concatenate([run.uniforms[t.sid_buf[:n], 0]] * 3)
    ratio = model.step(states, acts, unif, 0).importance
    expected = propagate_weights(t.weight_buf[:n].copy(), ratio.reshape(3, n), normalize)
    loop._expand(run, ROOT_INDEX)
    for c in range(1, t.size):
        a = int(t.action[c])
        s0, s1 = int(t.scen_start[c]), int(t.scen_start[c]) + int(t.scen_len[c])
        rows = t.sid_buf[s0:s1]  # root scenario ids: row index within the action
        np.testing.assert_array_equal(t.weight_buf[s0:s1], expected[a, rows])
        assert t.weight[c] == np.add.reduceat(expected[a, rows], [0])[0]


def test_expansion_bookkeeping_equal_reference() -> None:
    """One expansion of a chain node with keys, terminals and zero factors: both twins
    write the same rows, entries and query arrays."""
    model = ChainModel()
    cfg = DespotConfig(num_scenarios=300, max_depth=model.horizon, discount=0.97)
    with use_backend("numpy"):
        run = loop._start(model, model.lower, model.upper, cfg, np.random.default_rng(4), 0.0)
    results = []
    for ops in (kern, _reference):
        t = run.tree.copy()
        states, actions, unif = ops.step_inputs(t, ROOT_INDEX, run.uniforms, run.consts)
        out = model.step(states, actions, unif, 0)
        new = ops.expand_children(
            t, ROOT_INDEX, out.rewards, out.terminal, out.obs_keys, out.importance, run.consts
        )
        results.append((t, new, states, actions, unif))
    (ta, a, *inputs_a), (tb, b, *inputs_b) = results
    for x, y in zip(inputs_a, inputs_b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert_same_tree(ta, tb)
    assert a is not None and b is not None and a.num_nodes > 20
    for name, x, y in zip(a._fields, a, b, strict=True):
        np.testing.assert_array_equal(x, y, err_msg=name)
        assert np.asarray(x).dtype == np.asarray(y).dtype, name


# --------------------------------------------------------------------------- whole searches


def _tiger(params: TigerParams, seed: int = 0, bounds: str = "plain", **overrides: object):
    model = TigerModel(params)
    kwargs: dict[str, object] = {
        "num_scenarios": 500,
        "max_depth": params.horizon,
        "discount": params.discount,
        "time_budget_s": 60.0,
        "max_trials": 400,
        "target_gap": 1e-9,
    }
    kwargs.update(overrides)
    cfg = DespotConfig(**kwargs)  # type: ignore[arg-type]
    lower, upper = model.lower_bound, model.upper_bound
    if bounds == "broken":  # non-finite values and U < L, to exercise the repairs

        def lower(q: BoundQuery) -> np.ndarray:
            return np.where(q.node_ids % 7 == 3, np.nan, model.lower_bound(q))

        def upper(q: BoundQuery) -> np.ndarray:
            out = np.where(q.node_ids % 5 == 2, np.inf, model.upper_bound(q))
            return np.where(q.node_ids % 11 == 4, model.lower_bound(q) - 1.0, out)

    elif bounds == "pruning":

        def upper(q: BoundQuery) -> UpperBound:
            return UpperBound(model.upper_bound(q), np.where(q.obs_keys == 0, 0.7, 0.2))

    return lambda: search(model, lower, upper, cfg, np.random.default_rng(seed))


TIGER_CASES = {
    "ends": (TigerParams(horizon=4), {}),
    "reset": (TigerParams(horizon=6, reset_on_open=True), {}),
    "importance": (TigerParams(horizon=5, reset_on_open=True, proposal_accuracy=0.6), {}),
    "importance_raw": (
        TigerParams(horizon=5, reset_on_open=True, proposal_accuracy=0.7),
        {"normalize_importance": False},
    ),
    "regularised": (TigerParams(horizon=6, reset_on_open=True), {"regularization": 0.05}),
    "regularised_big": (
        TigerParams(horizon=6, reset_on_open=True, proposal_accuracy=0.8),
        {"regularization": 0.005, "num_scenarios": 2000},
    ),
    "node_capacity": (
        TigerParams(horizon=20, reset_on_open=True),
        {"num_scenarios": 100, "max_nodes": 400, "target_gap": 0.0},
    ),
    "open_cap": (
        TigerParams(horizon=12, reset_on_open=True),
        {"max_depth": 5, "close_gap_at_depth_cap": False},
    ),
    "closed_cap": (TigerParams(horizon=12, reset_on_open=True), {"max_depth": 5}),
    "node_limit": (TigerParams(horizon=20, reset_on_open=True), {"max_belief_nodes": 60}),
    "xi_small": (TigerParams(horizon=8, reset_on_open=True), {"xi": 0.1, "max_trials": 60}),
}


@pytest.mark.parametrize("case", sorted(TIGER_CASES))
def test_tiger_search_identical_to_reference(case: str) -> None:
    params, overrides = TIGER_CASES[case]
    for seed in (0, 1):
        result = _compare(_tiger(params, seed, **overrides))
        assert result.stats.bnn > 10
    if "regularization" in overrides:
        assert result.stats.blocked_nodes > 0
    if "max_nodes" in overrides:
        assert result.stats.stop_reason == StopReason.NODE_CAPACITY


@pytest.mark.parametrize("bounds", ["broken", "pruning"])
def test_tiger_search_with_odd_bounds_identical(bounds: str) -> None:
    params = TigerParams(horizon=5, reset_on_open=True)
    result = _compare(_tiger(params, 2, bounds=bounds, max_trials=150))
    if bounds == "broken":
        s = result.stats
        assert s.lower_fallbacks > 0 and s.upper_fallbacks > 0 and s.bound_clips > 0


@dataclasses.dataclass
class ChainModel:
    """Random transitions with many observation keys, terminals and p/q factors (some 0).

    States are ``[K, 2]`` floats; every number comes from the scenario's uniforms.
    """

    num_keys: int = 40
    horizon: int = 6
    num_actions: int = 3
    num_random: int = 3
    fallback_lower: float = -20.0

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        states = rng.normal(size=(num_scenarios, 2))
        return ScenarioBatch(states=states, weights=rng.uniform(0.5, 2.0, num_scenarios))

    def step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        u0, u1, u2 = uniforms[:, 0], uniforms[:, 1], uniforms[:, 2]
        nxt = states.copy()
        nxt[:, 0] += actions - 1.0
        nxt[:, 1] += u0
        keys = np.floor(u0 * self.num_keys).astype(np.int64) * (1 + actions) - 7 * actions
        return StepBatch(
            next_states=nxt,
            rewards=u1 - 0.3 * actions + 0.1 * states[:, 0],
            terminal=u2 < 0.08,
            obs_keys=keys,
            importance=np.where(u1 < 0.05, 0.0, 0.5 + u2),
        )

    def lower(self, q: BoundQuery) -> np.ndarray:
        left = self.horizon - q.depth
        return -left * 1.5 + 0.05 * q.node_weights

    def upper(self, q: BoundQuery) -> np.ndarray:
        left = self.horizon - q.depth
        sums = np.add.reduceat(q.weights * q.states[:, 1], q.scenario_offsets[:-1])
        return left * 1.0 + 0.1 * sums / q.node_weights


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"normalize_importance": False},
        {"regularization": 0.01},
        {"num_keys": 5, "max_nodes": 8},
    ],
    ids=["plain", "raw_importance", "regularised", "few_keys_smallest_storage"],
)
def test_chain_search_identical_to_reference(overrides: dict[str, object]) -> None:
    overrides = dict(overrides)
    model = ChainModel(num_keys=int(overrides.pop("num_keys", 40)))  # type: ignore[arg-type]
    cfg = DespotConfig(
        num_scenarios=300,
        max_depth=model.horizon,
        discount=0.97,
        time_budget_s=60.0,
        max_trials=80,
        **overrides,  # type: ignore[arg-type]
    )
    for seed in (0, 1):
        result = _compare(
            lambda seed=seed: search(
                model, model.lower, model.upper, cfg, np.random.default_rng(seed)
            )
        )
        assert result.stats.bnn > 50


def _driving_decisions(
    scene_id: str, steps: int, config: DespotConfig, compare: Callable[..., SearchResult]
) -> list[SearchResult]:
    """A few decisions of the driving model on one scene: observe, update the belief,
    search (through ``compare``), act with pure pursuit along the route."""
    sim = Simulator(backend="numba")  # the model's twin pinned: only the bookkeeping varies
    family = scene_id.split("/")[0]
    route = layout(family).route
    state = sim.reset([parse_scene_id(scene_id)])
    belief = IntentionBelief(sim.config.max_exo)
    rng = np.random.default_rng(0)
    results = []
    for _ in range(steps):
        obs = sim.observe(state)
        belief.update(obs.exo_pos[0], obs.visible[0])
        world = DrivingWorld.from_layout(family, state.ego[0], float(state.time_s[0]))
        model = DrivingModel(world, belief, DrivingModelConfig(), sim, config.discount)
        result = compare(model, model.lower_tr, model.upper_heuristic, config, rng)
        results.append(result)
        steer = pure_pursuit(state.ego, route, sim.config.ego)
        state = sim.step(state, np.array([result.action]), steer).state
        if state.done[0]:
            break
    return results


def test_driving_search_identical_to_reference() -> None:
    """A few driving decisions of S3/test/0400: every search run on both backends."""

    def both(model, lower, upper, config, rng):  # type: ignore[no-untyped-def]
        ref_rng = copy.deepcopy(rng)
        reference = _run("numpy", lambda: search(model, lower, upper, config, ref_rng))
        result = _run("numba", lambda: search(model, lower, upper, config, rng))
        assert_same_search(result, reference)
        assert rng.bit_generator.state == ref_rng.bit_generator.state
        return result

    config = DespotConfig(num_scenarios=200, time_budget_s=60.0, max_trials=25)
    compared = _driving_decisions("S3/test/0400", 6, config, both)
    assert len(compared) == 6
    assert max(r.stats.bnn for r in compared) > 50
