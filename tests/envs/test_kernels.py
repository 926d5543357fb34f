"""The compiled step kernel equals the numpy reference, and shared static arrays broadcast.

Also: the kernel's shortcuts change no result. ``step_kernel`` computes box radii and axes
once instead of per pair (its overlap test is checked against the numpy reference
``envs.geometry.boxes_overlap_pruned``) and keeps the ego's motion and static events of the
last few distinct rows (a batch whose rows share ego states must step bit for bit as the
same rows stepped one call each); and the backend switch picks the twin.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import FAMILIES, Simulator, scene, use_backend
from envs._kernels import _overlap, step_kernel
from envs.geometry import boxes_overlap_pruned
from envs.sim import EVENT_NAMES, REWARD_NAMES
from envs.state import Exo


def _compare(a, b) -> None:
    np.testing.assert_allclose(a.state.ego, b.state.ego, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.state.exo, b.state.exo, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.state.time_s, b.state.time_s, atol=1e-12)
    np.testing.assert_array_equal(a.state.done, b.state.done)
    np.testing.assert_allclose(a.reward, b.reward, atol=1e-12)
    for k in REWARD_NAMES:
        np.testing.assert_allclose(a.components[k], b.components[k], atol=1e-12)
    for k in EVENT_NAMES:
        np.testing.assert_array_equal(a.events[k], b.events[k])
    np.testing.assert_array_equal(a.terminated, b.terminated)
    np.testing.assert_array_equal(a.truncated, b.truncated)


def _legacy_without_grip():
    from dataclasses import replace

    from envs import DEFAULT_CONFIG, SimConfig
    from envs.config import RewardConfig

    return SimConfig(
        ego=replace(DEFAULT_CONFIG.ego, max_lateral_accel_mps2=math.inf),
        reward=RewardConfig.legacy(),
    )


@pytest.mark.parametrize("config", ["default", "legacy_without_grip"])
@pytest.mark.parametrize("seed", range(3))
def test_numba_kernel_matches_numpy_reference(seed: int, config: str) -> None:
    rng = np.random.default_rng(seed)
    sim = Simulator() if config == "default" else Simulator(_legacy_without_grip())
    fams = list(FAMILIES)
    scenes = [scene(fams[i % len(fams)], "test", int(rng.integers(0, 1288))) for i in range(40)]
    state = sim.reset(scenes)
    # Start some scenes fast and close to the pedestrian so crashes and near misses happen.
    state.ego[::2, 3] = rng.uniform(0, 13.89, 20)
    state.ego[::3, 0] += rng.uniform(30, 60, len(state.ego[::3]))
    events_seen = dict.fromkeys(EVENT_NAMES, False)
    paid = dict.fromkeys(REWARD_NAMES, False)
    a_lat = 0.0  # the largest lateral acceleration v^2 kappa seen in a substep
    for _ in range(100):
        acc = rng.integers(0, 3, len(scenes))
        steer = rng.uniform(-0.3, 0.3, len(scenes)) * (rng.random(len(scenes)) < 0.3)
        a = sim.step(state, acc, steer, backend="numba")
        b = sim.step(state, acc, steer, backend="numpy")
        _compare(a, b)
        for k in EVENT_NAMES:
            events_seen[k] |= bool(a.events[k].any())
        for k in REWARD_NAMES:
            paid[k] |= bool((a.components[k] != 0.0).any())
        live = a.ego_substeps[~state.done]  # (a done scene's substeps are not written)
        if len(live):
            kappa = np.abs(np.diff(live[..., 2], axis=1)) / np.maximum(
                np.diff(live[..., 5], axis=1), 1e-9
            )
            a_lat = max(a_lat, float((live[:, 1:, 3] ** 2 * kappa).max()))
        state = a.state
        if state.done.all():
            break
    assert events_seen["crash"] and events_seen["goal"] and events_seen["near_miss"]
    assert paid["near_miss"] and paid["action_change"] and paid["crash"]
    if config == "default":  # the grip limit binds, and holds
        assert 7.99 < a_lat < 8.0 + 1e-6
    else:
        assert a_lat > 8.5


def test_particles_share_static_arrays_and_step_like_repeats() -> None:
    sim = Simulator()
    one = sim.reset([scene("S3", "test", 100)])
    parts, reps = one.particles(50), one.repeat(50)
    assert parts.route.shape[0] == 1 and reps.route.shape[0] == 50
    rng = np.random.default_rng(0)
    acc = rng.integers(0, 3, 50)
    for backend in ("numba", "numpy"):
        a = sim.step(parts, acc, np.zeros(50), backend=backend)
        b = sim.step(reps, acc, np.zeros(50), backend=backend)
        _compare(a, b)
        assert a.state.route is parts.route  # successors share the static arrays


def test_dropping_substeps_changes_nothing_else() -> None:
    sim = Simulator()
    st = sim.reset([scene("S3", "test", i) for i in range(0, 1288, 100)])
    st.ego[:, 3] = 12.0
    st.ego[:, 0] = 58.0
    acc = np.arange(len(st.ego)) % 3
    for _ in range(6):
        a = sim.step(st, acc, np.zeros(len(acc)))
        b = sim.step(st, acc, np.zeros(len(acc)), keep_substeps=False)
        _compare(a, b)
        assert b.ego_substeps is None and a.ego_substeps.shape[0] == len(acc)
        st = a.state


def test_pure_pursuit_kernel_matches_numpy() -> None:
    from envs import DEFAULT_CONFIG, Ego, layout
    from envs.control import pure_pursuit, pure_pursuit_numpy

    rng = np.random.default_rng(1)
    ego = np.zeros((300, len(Ego)))
    ego[:, Ego.X] = rng.uniform(-5, 30, 300)
    ego[:, Ego.Y] = rng.uniform(-40, 5, 300)
    ego[:, Ego.YAW] = rng.uniform(-np.pi, np.pi, 300)
    ego[:, Ego.SPEED] = rng.uniform(0, 13.89, 300)
    route = layout("S9").route
    np.testing.assert_allclose(
        pure_pursuit(ego, route, DEFAULT_CONFIG.ego),
        pure_pursuit_numpy(ego, route, DEFAULT_CONFIG.ego),
        atol=1e-12,
    )
    per_scene = np.repeat(route[None], 300, axis=0) + rng.normal(0, 0.5, (300, 1, 2))
    np.testing.assert_allclose(
        pure_pursuit(ego, per_scene, DEFAULT_CONFIG.ego),
        pure_pursuit_numpy(ego, per_scene, DEFAULT_CONFIG.ego),
        atol=1e-12,
    )
    from envs.backend import use_backend

    with use_backend("numpy"):  # the one switch selects the reference, exactly
        np.testing.assert_array_equal(
            pure_pursuit(ego, route, DEFAULT_CONFIG.ego),
            pure_pursuit_numpy(ego, route, DEFAULT_CONFIG.ego),
        )


def test_backend_switch_picks_the_step() -> None:
    sim = Simulator()
    st = sim.reset([scene("S3", "test", i) for i in range(0, 1288, 200)])
    st.ego[:, 3] = 12.0
    acc = np.arange(len(st.ego)) % 3
    steer = np.zeros(len(acc))
    fast = sim.step(st, acc, steer)
    # Only the compiled step drops the substeps (keep_substeps=False): it tells the twins apart.
    assert sim.step(st, acc, steer, keep_substeps=False).ego_substeps is None
    with use_backend("numpy"):
        assert sim.active_backend == "numpy"
        assert sim.step(st, acc, steer, keep_substeps=False).ego_substeps is not None
        ref = sim.step(st, acc, steer)
        np.testing.assert_array_equal(
            ref.state.ego, sim.step(st, acc, steer, backend="numpy").state.ego
        )
        pinned = Simulator(backend="numba")
        assert pinned.active_backend == "numba"
        np.testing.assert_array_equal(pinned.step(st, acc, steer).state.ego, fast.state.ego)
    _compare(fast, ref)
    assert sim.active_backend == "numba"
    with pytest.raises(ValueError, match="unknown backend"):
        Simulator(backend="cuda")


def test_overlap_kernel_equals_numpy_reference_on_random_and_touching_boxes() -> None:
    rng = np.random.default_rng(0)
    cases = []
    for _ in range(4000):
        al, aw, bl, bw = rng.uniform(0.3, 5.0, 4)
        yaw_a, yaw_b = rng.uniform(-math.pi, math.pi, 2)
        bx, by = rng.uniform(-6.0, 6.0, 2)
        cases.append((0.0, 0.0, yaw_a, al, aw, bx, by, yaw_b, bl, bw))
    # Touching edges and corners, exact in binary, axis-aligned and rotated by pi / 2.
    for gap in (-0.5, 0.0, 0.5):
        cases.append((0.0, 0.0, 0.0, 4.0, 2.0, 3.0 + gap, 0.0, 0.0, 2.0, 2.0))
        cases.append((0.0, 0.0, 0.0, 4.0, 2.0, 0.0, 2.0 + gap, 0.0, 2.0, 2.0))
        cases.append((0.0, 0.0, 0.0, 4.0, 2.0, 3.0 + gap, 2.0 + gap, 0.0, 2.0, 2.0))
        cases.append((1.0, -1.0, math.pi / 2, 4.0, 2.0, 1.0, 2.0 + gap, 0.0, 2.0, 2.0))
    boxes = np.array(cases)  # [C, 10]: box a (x, y, yaw, length, width), then box b
    reference = boxes_overlap_pruned(boxes[:, :5], boxes[:, 5:])
    got = np.array([bool(_overlap(*c)) for c in cases])
    np.testing.assert_array_equal(got, reference)
    assert 0 < got.sum() < len(cases)


def _kernel_step(ego, exo, st, done, accel, steer, time_s, acc, sim):
    """``step_kernel`` called directly; every output array, in the kernel's order."""
    b, n, x = exo.shape
    ns = sim.config.timing.substeps
    outs = [np.zeros((b, ns, ego.shape[1])), np.zeros((b, n, ns, x)), np.zeros(b, np.int64)]
    outs += [np.zeros(b, bool) for _ in range(4)] + [np.zeros(b)]
    rest = [np.zeros_like(ego), np.zeros_like(exo), np.zeros(b)]
    rest += [np.zeros(b, bool) for _ in range(3)] + [np.zeros((b, len(REWARD_NAMES)))]
    step_kernel(
        ego, exo, st.obstacles, st.obstacle_present, st.roads, st.road_present, st.goal, done,
        accel, steer, sim.step_params, *outs, time_s, acc, sim.reward_params, *rest,
    )  # fmt: skip
    return outs + rest


def test_kernel_rows_sharing_an_ego_step_as_if_alone() -> None:
    sim = Simulator()
    rng = np.random.default_rng(1)
    for fam in ("S1", "S3", "S7", "S9"):
        one = sim.reset([scene(fam, "test", 200)])
        # A few distinct ego rows (two differ only in the sign of a zero yaw) and commands
        # (signed zero steering among them), repeated nearby in the batch as in a tree node.
        base = np.repeat(one.ego, 5, axis=0)
        base[:, 0] += np.array([0.0, 0.0, 20.0, 35.0, 50.0]) + rng.uniform(-2.0, 0.0)
        base[:, 2] = [0.0, -0.0, 0.0, 0.2, -0.1]
        base[:, 3] = [5.0, 5.0, 0.0, 13.89, 8.0]
        combos = np.stack(
            [rng.integers(0, 5, 30), rng.integers(0, 4, 30), rng.integers(0, 3, 30)], axis=1
        )
        rows = np.repeat(combos, 3, axis=0)
        for w in range(0, len(rows), 6):
            rows[w : w + 6] = rng.permutation(rows[w : w + 6])
        k = len(rows)
        st = one.particles(k)
        ego = base[rows[:, 0]]
        steer = np.array([0.0, -0.0, 0.05, -0.3])[rows[:, 1]]
        acc = rows[:, 2]
        accel = sim.accel_table[acc]
        exo = st.exo.copy()
        exo[:, 0, Exo.X] = ego[:, 0] + rng.uniform(-6.0, 8.0, k)
        exo[:, 0, Exo.Y] = ego[:, 1] + rng.uniform(-3.0, 3.0, k)
        exo[:, 0, Exo.YAW] = rng.uniform(-math.pi, math.pi, k)
        exo[:, 0, Exo.PRESENT] = 1.0
        done = rng.random(k) < 0.1
        time_s = rng.uniform(0.0, 25.0, k)
        batch = _kernel_step(ego, exo, st, done, accel, steer, time_s, acc, sim)
        assert batch[3].any()  # some crashes
        for i in range(k):
            s = slice(i, i + 1)
            alone = _kernel_step(
                ego[s], exo[s], st, done[s], accel[s], steer[s], time_s[s], acc[s], sim
            )
            for got, want in zip(batch, alone, strict=True):
                assert got[s].tobytes() == want.tobytes()
