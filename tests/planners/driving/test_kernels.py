"""The driving model's compiled kernels equal their numpy references (planners.driving._kernels
against planners.driving.bounds and the model's numpy step), and the backend switch picks
the reference."""

from __future__ import annotations

import numpy as np
import pytest

from envs import Ego, Exo, Simulator, scene, use_backend
from planners.driving import _kernels as kern
from planners.driving.bounds import (
    BoundParams,
    collision_step_numpy,
    head_on_steps_numpy,
    remaining_m,
    steps_left,
)
from planners.driving.model import DrivingModel, DrivingModelConfig, DrivingWorld
from planners.driving.state import obs_keys, obs_keys_numpy


def test_collision_step_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    sim = Simulator()
    st = sim.reset([scene("S1", "test", int(i)) for i in rng.integers(0, 1288, 400)])
    ego, exo = st.ego.copy(), st.exo.copy()
    ego[:, Ego.X] = rng.uniform(40, 75, len(ego))
    ego[:, Ego.Y] = rng.uniform(-2, 2, len(ego))
    ego[:, Ego.YAW] = rng.uniform(-0.3, 0.3, len(ego))
    ego[:, Ego.SPEED] = rng.uniform(0, 13.89, len(ego))
    exo[:, 0, Exo.VX] = rng.uniform(-1, 1, len(ego))
    exo[:, 0, Exo.VY] = rng.uniform(-2.5, 2.5, len(ego))
    exo[::7, 0, Exo.VX] = exo[::7, 0, Exo.VY] = 0.0  # standing pedestrians
    exo[::11, 0, Exo.PRESENT] = 0.0
    params = BoundParams.of(sim.config, 0.98, DrivingModelConfig().ltr_horizon_s, 100.0, 0.0)
    fast = kern.collision_step_kernel(ego, exo, tuple(params))
    slow = collision_step_numpy(ego, exo, params)
    np.testing.assert_array_equal(fast, slow)
    assert np.isfinite(fast).sum() > 20 and (~np.isfinite(fast)).sum() > 20


def test_obs_keys_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(2)
    speed = rng.uniform(0, 13.89, 500)
    xy = rng.uniform(-80, 80, (500, 2, 2))
    present = rng.random((500, 2)) < 0.7
    fast = obs_keys(speed, xy, present)
    np.testing.assert_array_equal(fast, obs_keys_numpy(speed, xy, present))
    with use_backend("numpy"):
        np.testing.assert_array_equal(fast, obs_keys(speed, xy, present))
    np.testing.assert_array_equal(fast, obs_keys(speed, xy, present, backend="numpy"))
    assert len(np.unique(fast)) > 450


def _s3_model(**cfg: object) -> DrivingModel:
    """A model of family S3 (a parked car to crash into), root ego at the route start."""
    sim = Simulator()
    ego = sim.reset([scene("S3", "test", 100)]).ego[0]
    world = DrivingWorld.from_layout("S3", ego, 0.0)
    return DrivingModel(world, None, DrivingModelConfig(**cfg), sim, 0.98)  # type: ignore[arg-type]


def _varied_rows(model: DrivingModel, rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """Packed S3 rows covering every branch of the transition and the bounds.

    Egos: anywhere on the road, at the goal, next to the parked car, heading off the road,
    standing still, near the timeout; rows share their ego in runs and interleaved among
    more egos than the steering cache holds. Exo slot 0: a pedestrian waiting (PRE),
    walking (CROSS), stopped (DONE) or absent, often right next to the ego; slot 1: an
    oncoming car, a walking pedestrian or nothing.
    """
    from envs.state import AgentKind, Phase

    lay = model.layout
    n_base = 60
    ego = np.zeros((n_base, len(Ego)))
    ego[:, Ego.X] = rng.uniform(0.0, 125.0, n_base)
    ego[:, Ego.Y] = rng.uniform(-4.5, 4.5, n_base)
    ego[:, Ego.YAW] = rng.uniform(-0.4, 0.4, n_base)
    ego[:, Ego.SPEED] = rng.uniform(0.0, 13.89, n_base)
    ego[:6, Ego.X] = rng.uniform(114.0, 118.0, 6)  # at the goal within a step
    ego[:6, Ego.Y] = 0.0
    ego[6:12, [Ego.X, Ego.Y]] = [60.0, 3.0]  # driving into the parked car
    ego[6:12, Ego.YAW] = 0.0
    ego[12:18, Ego.Y] = 5.1 * rng.choice([-1.0, 1.0], 6)  # leaving the road
    ego[12:18, Ego.YAW] = 1.2 * np.sign(ego[12:18, Ego.Y])
    ego[12:18, Ego.SPEED] = 13.0
    ego[18:24, Ego.SPEED] = 0.0  # standing still
    ego[:, Ego.S] = ego[:, Ego.X]
    half = n // 2
    which = np.concatenate([
        np.repeat(np.arange(30), -(-half // 30))[:half],  # runs of one ego
        rng.integers(30, 45, n - half),  # 15 egos interleaved (more than the cache holds)
    ])  # fmt: skip
    states = np.zeros((n, lay.width))
    states[:, lay.ego] = ego[which]
    ex = ego[which]
    exo = np.zeros((n, lay.num_exo, len(Exo)))
    heading = rng.uniform(-np.pi, np.pi, (n, lay.num_exo))
    d = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    d = np.where(rng.random((n, lay.num_exo, 1)) < 0.7, d, -d)  # goal heading or not
    near = rng.random(n) < 0.5
    exo[:, 0, Exo.X] = np.where(near, ex[:, Ego.X] + rng.uniform(-3, 6, n), rng.uniform(0, 130, n))
    exo[:, 0, Exo.Y] = np.where(near, ex[:, Ego.Y] + rng.uniform(-3, 3, n), rng.uniform(-6, 6, n))
    exo[:, 1, Exo.X] = rng.uniform(0, 130, n)
    exo[:, 1, Exo.Y] = rng.uniform(-6, 6, n)
    phase = rng.choice([Phase.PRE, Phase.CROSS, Phase.DONE], (n, lay.num_exo))
    speed = rng.uniform(0.5, 2.0, (n, lay.num_exo))
    exo[..., Exo.LENGTH] = exo[..., Exo.WIDTH] = 0.6
    exo[..., Exo.KIND] = AgentKind.PEDESTRIAN
    exo[..., Exo.PRESENT] = 1.0
    exo[..., Exo.PHASE] = phase
    exo[..., Exo.YAW] = np.arctan2(d[..., 1], d[..., 0])
    exo[..., Exo.ALONG] = exo[..., Exo.X]
    gap = rng.uniform(0.0, 30.0, (n, 2))
    exo[..., Exo.TRIGGER_GAP] = np.where(rng.random((n, 2)) < 0.3, -np.inf, gap)
    exo[..., Exo.CROSS_DX] = d[..., 0]
    exo[..., Exo.CROSS_DY] = d[..., 1]
    exo[..., Exo.CROSS_SPEED] = speed
    left = rng.uniform(0.0, 0.5, (n, 2))  # some finish their crossing in this step
    exo[..., Exo.CROSS_LEFT] = np.where(rng.random((n, 2)) < 0.2, left, 10.0)
    walking = phase == Phase.CROSS
    exo[..., Exo.SPEED] = np.where(walking, speed, 0.0)
    exo[..., Exo.VX] = exo[..., Exo.SPEED] * d[..., 0]
    exo[..., Exo.VY] = exo[..., Exo.SPEED] * d[..., 1]
    car = rng.random(n) < 0.3  # slot 1: an oncoming car
    slot1 = exo[:, 1]
    cols = [Exo.Y, Exo.YAW, Exo.LENGTH, Exo.WIDTH, Exo.KIND, Exo.PHASE, Exo.TRIGGER_GAP]
    slot1[np.ix_(car, cols)] = [-3.5, np.pi, 4.5, 1.8, AgentKind.CAR, Phase.PRE, -np.inf]
    cols = [Exo.PRE_DX, Exo.PRE_SPEED, Exo.SPEED, Exo.VX, Exo.VY]
    slot1[np.ix_(car, cols)] = [-1.0, 5.0, 5.0, -5.0, 0.0]
    exo[:, 0, Exo.PRESENT] = rng.random(n) < 0.85
    exo[:, 1, Exo.PRESENT] = rng.random(n) < 0.6
    states[:, lay.exo] = exo.reshape(n, -1)
    states[:, lay.goal_heading] = heading
    states[:, lay.time] = np.where(rng.random(n) < 0.1, 24.9, rng.uniform(0.0, 24.0, n))
    return states


@pytest.mark.parametrize(
    "cfg",
    [
        {},
        {"use_proposals": False},
        {"heading_noise_rad": 0.0},
        {"speed_fail_prob": 0.2},  # the proposal equals p: no speed ratio
        {"speed_fail_prob": 0.0, "use_proposals": False},
    ],
)
def test_model_step_kernel_matches_numpy(cfg: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    from envs.state import Phase

    model = _s3_model(**cfg)
    rng = np.random.default_rng(3)
    states = _varied_rows(model, rng)
    n = states.shape[0]
    actions = rng.integers(0, 3, n).astype(np.int64)
    uniforms = rng.random((n, model.num_random))
    fast = model.step(states, actions, uniforms, 0)
    captured = {}
    sim_step = model.sim.step

    def spy(*args, **kwargs):  # the simulator step of the reference, for the event counts
        captured["res"] = sim_step(*args, **kwargs)
        return captured["res"]

    monkeypatch.setattr(model.sim, "step", spy)
    # The model's numpy code around the simulator's compiled step: equal to the last bits
    # the simulator's two twins share.
    slow = model._step_numpy(states.copy(), actions, uniforms)
    np.testing.assert_allclose(fast.next_states, slow.next_states, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fast.rewards, slow.rewards, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(fast.importance, slow.importance, rtol=1e-12)
    np.testing.assert_array_equal(fast.terminal, slow.terminal)
    np.testing.assert_array_equal(fast.obs_keys, slow.obs_keys)
    assert fast.obs_keys.dtype == np.int64 and fast.terminal.dtype == bool
    if cfg:
        return
    # The inputs exercised every branch.
    exo = model.layout.exo_view(states)
    present = exo[..., Exo.PRESENT] > 0.5
    walking = present & (exo[..., Exo.PHASE] == Phase.CROSS)
    dist = np.hypot(*(states[:, None, [Ego.X, Ego.Y]] - exo[..., [Exo.X, Exo.Y]]).T).T
    ev = captured["res"].events
    counts = {
        "walking": walking.sum(),
        "stopped": (present & (exo[..., Exo.PHASE] == Phase.DONE)).sum(),
        "waiting": (present & (exo[..., Exo.PHASE] == Phase.PRE)).sum(),
        "absent": (~present).sum(),
        "near proposal": (walking & (dist < 3.5)).sum(),
        "failed change": ((actions != 1) & (uniforms[:, 0] < 0.2)).sum(),
        "kept speed change": ((actions != 1) & (uniforms[:, 0] >= 0.2)).sum(),
        "crash": ev["crash"].sum(),
        "near miss": ev["near_miss"].sum(),
        "goal": ev["goal"].sum(),
        "timeout": ev["timeout"].sum(),
        "off road": ev["off_road"].sum(),
        "not terminal": (~slow.terminal).sum(),
        "forbidden or local goal": (
            slow.terminal & ~(ev["goal"] | ev["crash"] | ev["timeout"] | ev["off_road"])
        ).sum(),
        "forbidden": (
            ((actions == 2) & (states[:, Ego.SPEED] >= 13.89 - 1e-6))
            | ((actions == 0) & (states[:, Ego.SPEED] <= 1e-6))
        ).sum(),
    }
    assert min(counts.values()) > 5, {k: int(v) for k, v in counts.items()}
    assert not np.allclose(slow.importance, 1.0)


def test_numpy_backend_steps_the_reference() -> None:
    """On the numpy backend the model takes its reference and the simulator's numpy step;
    a simulator pinned to a backend overrides the switch."""
    model = _s3_model()
    rng = np.random.default_rng(4)
    states = _varied_rows(model, rng, 200)
    actions = rng.integers(0, 3, 200).astype(np.int64)
    uniforms = rng.random((200, model.num_random))
    with use_backend("numpy"):
        assert model.backend == "numpy" and model.sim.active_backend == "numpy"
        a = model.step(states, actions, uniforms, 0)
        b = model._step_numpy(states, actions, uniforms)
    np.testing.assert_array_equal(a.next_states, b.next_states)
    c = model.step(states, actions, uniforms, 0)
    np.testing.assert_allclose(c.next_states, a.next_states, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(c.terminal, a.terminal)
    pinned = DrivingModel(model.world, None, model.config, Simulator(backend="numba"), 0.98)
    with use_backend("numpy"):
        assert pinned.backend == "numba"
        d = pinned.step(states, actions, uniforms, 0)
    np.testing.assert_array_equal(c.next_states, d.next_states)


def test_bound_kernels_match_numpy() -> None:
    model = _s3_model(lower_bound="crossing")
    states = _varied_rows(model, np.random.default_rng(5))
    with use_backend("numpy"):
        lower_ref = model.lower_tr_states(states)
        upper_ref = model.upper_heuristic_states(states)
    np.testing.assert_allclose(model.lower_tr_states(states), lower_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        model.upper_heuristic_states(states), upper_ref, rtol=1e-12, atol=1e-15
    )
    # Branches: collision first, goal first, neither; standing egos; reachable goal or not,
    # on the acceleration ramp or beyond it.
    lay = model.layout
    ego = states[:, lay.ego]
    v = ego[:, Ego.SPEED]
    params = model.bound_params()
    steps = steps_left(states[:, lay.time], params)
    k_col = collision_step_numpy(ego, lay.exo_view(states), params)
    rem = np.maximum(remaining_m(ego, params) - 3.0, 0.0)
    with np.errstate(divide="ignore"):
        k_goal = np.where(v > 1e-3, np.maximum(np.ceil(rem / (v * 0.25)), 1.0), np.inf)
    crash_first = k_col <= np.minimum(k_goal, steps)
    goal_first = ~crash_first & (k_goal <= steps)
    upper = model.upper_heuristic_states(states)
    vmax, a = 13.89, 5.556
    t1 = (vmax - np.minimum(v, vmax)) / a
    ramp = rem <= v * t1 + 0.5 * a * t1**2
    counts = {
        "crash first": crash_first.sum(),
        "goal first": goal_first.sum(),
        "neither": (~crash_first & ~goal_first).sum(),
        "standing": (v <= 1e-3).sum(),
        "goal reachable": (upper > 0).sum(),
        "goal unreachable": (upper == 0).sum(),
        "on the ramp": ramp.sum(),
        "beyond the ramp": (~ramp).sum(),
    }
    assert min(counts.values()) > 5, {k: int(v) for k, v in counts.items()}


def test_paper_lower_kernel_matches_numpy() -> None:
    model = _s3_model(lower_bound="paper")
    assert model.config.lower_bound == "paper"
    rng = np.random.default_rng(6)
    states = _varied_rows(model, rng)
    lay = model.layout
    # Headings straight across the ego's way (the tolerance's edge) and agents moving before
    # their trigger (S6's walk): every branch of the definition.
    states[::5, lay.goal_heading] = rng.choice([-np.pi / 2, np.pi / 2], (len(states[::5]), 2))
    exo = lay.exo_view(states)
    exo[::3, 0, Exo.PRE_SPEED] = rng.uniform(0.0, 2.0, len(exo[::3]))
    exo[::3, 0, Exo.PRE_DX] = rng.choice([-1.0, 1.0], len(exo[::3]))
    exo[::6, 0, Exo.SPEED] = exo[::6, 0, Exo.PRE_SPEED]
    exo[::13, 0, Exo.SPEED] = 0.0
    states[:, lay.exo] = exo.reshape(len(states), -1)
    with use_backend("numpy"):
        lower_ref = model.lower_tr_states(states)
    np.testing.assert_allclose(model.lower_tr_states(states), lower_ref, rtol=1e-12, atol=1e-15)
    params = model.bound_params()
    steps_ref = head_on_steps_numpy(
        states[:, lay.ego], lay.exo_view(states), states[:, lay.goal_heading], params
    )
    steps = kern.head_on_steps_kernel(states, lay.num_exo, tuple(params))
    np.testing.assert_array_equal(steps, steps_ref)
    counts = {
        "head-on": np.isfinite(steps).sum(),
        "none": (~np.isfinite(steps)).sum(),
        "in contact": (steps == 0).sum(),
    }
    assert min(counts.values()) > 5, {k: int(v) for k, v in counts.items()}
