"""Ego kinematics against closed forms (constant speed, turning radius, braking distance)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import DEFAULT_CONFIG, Action, Ego, Simulator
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
    ego = np.zeros((1, len(Ego)))
    ego[0, Ego.SPEED] = 5.0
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
    assert states[-1, Ego.YAW] == pytest.approx(5.0 * math.cos(beta) * 10.0 / r, rel=1e-9)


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
