"""Ego kinematics against closed forms (constant speed, turning radius, braking distance,
the grip limit's lateral acceleration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import DEFAULT_CONFIG, Action, Ego, Exo, Simulator
from envs.kinematics import bicycle_substeps
from tests.envs.helpers import open_road_state

CFG = DEFAULT_CONFIG.ego


def test_constant_speed_straight_covers_v_times_t() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    for _ in range(8):  # 8 decisions = 2 s
        st = sim.step(st, np.array([Action.MAINTAIN]), np.array([0.0])).state
    assert st.ego[0, Ego.X] == pytest.approx(20.0, abs=1e-9)
    assert st.ego[0, Ego.Y] == pytest.approx(0.0, abs=1e-12)
    assert st.ego[0, Ego.S] == pytest.approx(20.0, abs=1e-9)
    assert st.time_s[0] == pytest.approx(2.0)


@pytest.mark.parametrize("delta", [0.1, 0.3, -0.3, math.radians(50)])
def test_turning_radius_is_wheelbase_over_tan_delta(delta: float) -> None:
    # The rear axle of a kinematic bicycle moves on a circle of radius L / tan(delta)
    # about a centre on the rear axle's line; the centre of gravity on sqrt(l_r^2 + R^2).
    # At 4 m/s even full lock (kappa = 0.379 /m, 6.1 m/s^2) stays within the grip limit.
    v = 4.0
    ego = np.zeros((1, len(Ego)))
    ego[0, Ego.SPEED] = v
    states = bicycle_substeps(ego, np.zeros(1), np.array([delta]), 0.05, 200, CFG)[0]
    r = CFG.wheelbase_m / math.tan(delta)
    rear = states[:, [Ego.X, Ego.Y]] - CFG.rear_to_cg_m * np.stack(
        [np.cos(states[:, Ego.YAW]), np.sin(states[:, Ego.YAW])], axis=1
    )
    centre = np.array([-CFG.rear_to_cg_m, r])  # left of the start for delta > 0
    dist = np.hypot(*(rear - centre).T)
    np.testing.assert_allclose(dist, abs(r), rtol=1e-9)
    # The yaw rate is the rear axle's speed v cos(beta) over R (v is the CG speed).
    beta = math.atan(CFG.rear_to_cg_m / CFG.wheelbase_m * math.tan(delta))
    assert states[-1, Ego.YAW] == pytest.approx(v * math.cos(beta) * 10.0 / r, rel=1e-9)


def _commanded_curvature(delta: float) -> float:
    """Path curvature of the centre of gravity at steering ``delta``: sin(beta) / l_r."""
    beta = math.atan(CFG.rear_to_cg_m / CFG.wheelbase_m * math.tan(delta))
    return math.sin(beta) / CFG.rear_to_cg_m


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize(
    ("v", "delta"), [(3.0, 0.3), (6.0, 0.3), (8.0, 0.1), (11.0, 0.1), (13.0, -0.3), (12.0, 0.87)]
)
def test_lateral_acceleration_is_capped_by_grip(backend: str, v: float, delta: float) -> None:
    # Constant steer at constant speed v: the centre of gravity runs on a circle of
    # curvature kappa with v^2 |kappa| = min(v^2 kappa_cmd, a_lat_max).
    sim = Simulator()
    a_max = CFG.max_lateral_accel_mps2
    kappa_cmd = _commanded_curvature(delta)
    a_lat = min(v * v * abs(kappa_cmd), a_max)
    kappa = math.copysign(a_lat / (v * v), kappa_cmd)
    st = open_road_state(sim, speed=v)
    st.ego[:, Ego.X] = 20.0
    xy, yaw = [st.ego[0, [Ego.X, Ego.Y]].copy()], [0.0]
    for _ in range(4):  # 1 s
        res = sim.step(st, np.array([Action.MAINTAIN]), np.array([delta]), backend=backend)
        st = res.state
        xy += list(res.ego_substeps[0, :, [Ego.X, Ego.Y]].T)
        yaw += list(res.ego_substeps[0, :, Ego.YAW])
    # Yaw rate v kappa, so lateral acceleration v^2 |kappa|.
    assert v * (yaw[-1] - yaw[0]) / 1.0 == pytest.approx(math.copysign(a_lat, kappa), rel=1e-9)
    # The path is the circle of radius 1 / |kappa| whose centre lies on the start's normal,
    # offset by the side slip angle beta (sin(beta) = l_r kappa).
    beta = math.asin(CFG.rear_to_cg_m * kappa)
    centre = np.array([20.0, 0.0]) + np.array([-math.sin(beta), math.cos(beta)]) / kappa
    np.testing.assert_allclose(np.hypot(*(np.array(xy) - centre).T), 1.0 / abs(kappa), rtol=1e-9)
    assert st.ego[0, Ego.STEER] == delta  # the command is kept; the tyres slide


def test_grip_limit_uses_the_fastest_speed_of_each_substep() -> None:
    # Accelerating from 9 m/s at full lock: each substep turns by min(kappa_cmd,
    # a_max / v_end^2) x ds, v_end the speed at the substep's end (the faster one).
    a, v0, dt = CFG.accel_of(Action.ACCELERATE), 9.0, 0.05
    ego = np.zeros((1, len(Ego)))
    ego[0, Ego.SPEED] = v0
    kappa_cmd = _commanded_curvature(CFG.max_steer_rad)
    states = bicycle_substeps(ego, np.array([a]), np.array([CFG.max_steer_rad]), dt, 5, CFG)[0]
    k = np.arange(1, 6)
    v_end = v0 + a * dt * k
    ds = (v0 + a * dt * (k - 0.5)) * dt
    expected = np.cumsum(np.minimum(kappa_cmd, CFG.max_lateral_accel_mps2 / v_end**2) * ds)
    np.testing.assert_allclose(states[:, Ego.YAW], expected, rtol=1e-12)
    # Braking: the substep's start is the faster end.
    states = bicycle_substeps(ego, np.array([-a]), np.array([CFG.max_steer_rad]), dt, 5, CFG)[0]
    v_start = v0 - a * dt * (k - 1)
    ds = (v0 - a * dt * (k - 0.5)) * dt
    expected = np.cumsum(np.minimum(kappa_cmd, CFG.max_lateral_accel_mps2 / v_start**2) * ds)
    np.testing.assert_allclose(states[:, Ego.YAW], expected, rtol=1e-12)


def test_no_grip_limit_gives_the_plain_kinematic_bicycle() -> None:
    from dataclasses import replace

    free = replace(CFG, max_lateral_accel_mps2=math.inf)
    ego = np.zeros((1, len(Ego)))
    ego[0, Ego.SPEED] = 12.0
    states = bicycle_substeps(ego, np.zeros(1), np.array([0.3]), 0.05, 20, free)[0]
    assert states[-1, Ego.YAW] == pytest.approx(12.0 * 1.0 * _commanded_curvature(0.3), rel=1e-12)
    with pytest.raises(ValueError, match="max_lateral_accel_mps2"):
        replace(CFG, max_lateral_accel_mps2=0.0)


def test_too_fast_for_the_s9_corner_runs_wide() -> None:
    # Pure pursuit on S9's 6 m corner: at 6 m/s (4.7 m/s^2 needed after the corner cut)
    # the car follows the route; at 12 m/s (24 m/s^2 needed, 8 allowed) it leaves the road.
    from envs import layout, parse_scene_id, pure_pursuit

    sim = Simulator()
    route = layout("S9").route
    ends = {}
    for v in (6.0, 12.0):
        st = sim.reset([parse_scene_id("S9/test/0000")])
        st.exo[:, :, Exo.PRESENT] = 0.0  # no pedestrian
        st.ego[:, Ego.SPEED] = v
        err = 0.0
        for _ in range(40):
            res = sim.step(st, np.array([Action.MAINTAIN]), pure_pursuit(st.ego, route, CFG))
            st = res.state
            err = max(err, float(np.hypot(*(route - st.ego[0, [Ego.X, Ego.Y]]).T).min()))
            if st.done[0]:
                break
        ends[v] = (res.events["goal"][0], res.events["off_road"][0], err)
    assert ends[6.0][0] and ends[6.0][2] < 1.0
    assert ends[12.0][1] and ends[12.0][2] > 2.0


@pytest.mark.parametrize("v0", [13.89, 8.0, 2.5])
def test_braking_distance_is_v2_over_2a(v0: float) -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=v0)
    a = -CFG.accel_of(Action.DECELERATE)
    for _ in range(20):
        st = sim.step(st, np.array([Action.DECELERATE]), np.array([0.0])).state
    assert st.ego[0, Ego.SPEED] == 0.0
    sub = DEFAULT_CONFIG.timing.substep_dt_s
    # The ramp is integrated exactly; allow one substep of travel at the last speed.
    assert st.ego[0, Ego.X] == pytest.approx(v0**2 / (2 * a), abs=a * sub * sub)


def test_speed_stays_within_bounds() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=13.0)
    for _ in range(4):
        st = sim.step(st, np.array([Action.ACCELERATE]), np.array([0.0])).state
        assert 0.0 <= st.ego[0, Ego.SPEED] <= CFG.max_speed_mps
    assert st.ego[0, Ego.SPEED] == pytest.approx(CFG.max_speed_mps)
    # 13 -> 13.89 at 5.556 m/s^2 takes 0.16 s; the rest at top speed.
    t_sat = (CFG.max_speed_mps - 13.0) / CFG.accel_of(Action.ACCELERATE)
    expected = (
        13.0 * t_sat
        + 0.5 * CFG.accel_of(Action.ACCELERATE) * t_sat**2
        + CFG.max_speed_mps * (1.0 - t_sat)
    )
    assert st.ego[0, Ego.X] == pytest.approx(expected, abs=1e-9)


def test_one_decision_is_five_substeps_of_speed_change() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=5.0)
    res = sim.step(st, np.array([Action.ACCELERATE]), np.array([0.0]))
    assert res.ego_substeps.shape == (1, 5, len(Ego))
    np.testing.assert_allclose(
        res.ego_substeps[0, :, Ego.SPEED], 5.0 + 5.556 * 0.05 * np.arange(1, 6)
    )


def test_safe_steer_is_pure_pursuit_or_straight() -> None:
    """The fallback steering: pure pursuit along the route where it is finite, else 0."""
    from envs import Simulator, layout, parse_scene_id
    from envs.control import pure_pursuit, safe_steer

    sim = Simulator()
    st = sim.reset([parse_scene_id("S9/test/0100")])
    st.ego[0, 1] = 1.5  # off the centre line: a non-zero steering
    route = layout("S9").route
    ref = float(pure_pursuit(st.ego, route, sim.config.ego)[0])
    assert ref != 0.0 and safe_steer(st.ego[0], route, sim.config.ego) == ref
    assert safe_steer(st.ego[0], np.full_like(route, np.nan), sim.config.ego) == 0.0
    assert safe_steer(st.ego[0], np.zeros((0, 2)), sim.config.ego) == 0.0
