"""The compiled step kernel equals the numpy reference, and shared static arrays broadcast."""

from __future__ import annotations

import numpy as np
import pytest

from envs import FAMILIES, Simulator, scene
from envs.sim import EVENT_NAMES, REWARD_NAMES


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


@pytest.mark.parametrize("seed", range(3))
def test_numba_kernel_matches_numpy_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sim = Simulator()
    fams = list(FAMILIES)
    scenes = [scene(fams[i % len(fams)], "test", int(rng.integers(0, 1288))) for i in range(40)]
    state = sim.reset(scenes)
    # Start some scenes fast and close to the pedestrian so crashes and near misses happen.
    state.ego[::2, 3] = rng.uniform(0, 13.89, 20)
    state.ego[::3, 0] += rng.uniform(30, 60, len(state.ego[::3]))
    events_seen = dict.fromkeys(EVENT_NAMES, False)
    for _ in range(100):
        acc = rng.integers(0, 3, len(scenes))
        steer = rng.uniform(-0.3, 0.3, len(scenes)) * (rng.random(len(scenes)) < 0.3)
        a = sim.step(state, acc, steer, backend="numba")
        b = sim.step(state, acc, steer, backend="numpy")
        _compare(a, b)
        for k in EVENT_NAMES:
            events_seen[k] |= bool(a.events[k].any())
        state = a.state
        if state.done.all():
            break
    assert events_seen["crash"] and events_seen["goal"] and events_seen["near_miss"]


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
