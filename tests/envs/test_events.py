"""Crash, near-miss, goal, timeout and off-road events on hand-placed boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import DEFAULT_CONFIG, Action, Ego, Simulator
from tests.envs.helpers import open_road_state, place_pedestrian

HALF_L, HALF_W, PED = 2.25, 0.9, 0.3


def _events(x: float, y: float, yaw: float = 0.0, ego_yaw: float = 0.0) -> dict[str, bool]:
    sim = Simulator()
    st = open_road_state(sim)
    st.ego[:, [Ego.X, Ego.Y, Ego.YAW]] = 20.0, 0.0, ego_yaw
    place_pedestrian(st, 20.0 + x, y, yaw)
    res = sim.step(st, np.array([Action.MAINTAIN]), np.array([0.0]))
    return {k: bool(v[0]) for k, v in res.events.items()}


@pytest.mark.parametrize(
    ("x", "y", "crash"),
    [
        (HALF_L + PED - 0.01, 0.0, True),
        (HALF_L + PED + 0.01, 0.0, False),
        (0.0, HALF_W + PED - 0.01, True),
        (0.0, -(HALF_W + PED + 0.01), False),
        (-(HALF_L + PED - 0.01), 0.5, True),
    ],
)
def test_crash_on_footprint_overlap(x: float, y: float, crash: bool) -> None:
    assert _events(x, y)["crash"] is crash


def test_crash_with_rotated_ego_and_rotated_pedestrian() -> None:
    # Ego turned by 90 deg: its footprint is 1.8 m wide in x and 4.5 m long in y.
    assert _events(HALF_W + PED - 0.01, 0.0, ego_yaw=math.pi / 2)["crash"]
    assert not _events(HALF_W + PED + 0.01, 0.0, ego_yaw=math.pi / 2)["crash"]
    # A pedestrian box turned by 45 deg reaches sqrt(2) * 0.3 towards the bumper.
    d = HALF_L + PED * math.sqrt(2)
    assert _events(d - 0.01, 0.0, yaw=math.pi / 4)["crash"]
    assert not _events(d + 0.01, 0.0, yaw=math.pi / 4)["crash"]


@pytest.mark.parametrize(
    ("x", "y", "near"),
    [
        (HALF_L + 1.5 + PED - 0.01, 0.0, True),  # grown 1.5 m in front
        (HALF_L + 1.5 + PED + 0.01, 0.0, False),
        (0.0, HALF_W + 0.5 + PED - 0.01, True),  # 0.5 m at the sides
        (0.0, HALF_W + 0.5 + PED + 0.01, False),
        (-(HALF_L + 0.5 + PED - 0.01), 0.0, True),  # 0.5 m behind
        (-(HALF_L + 0.5 + PED + 0.01), 0.0, False),
    ],
)
def test_near_miss_rectangle(x: float, y: float, near: bool) -> None:
    ev = _events(x, y)
    assert ev["near_miss"] is near
    assert not ev["crash"]


def test_near_miss_not_counted_with_a_crash() -> None:
    ev = _events(HALF_L, 0.0)
    assert ev["crash"] and not ev["near_miss"]


def test_crash_penalty_grows_with_impact_speed() -> None:
    sim = Simulator()
    pens = []
    for v in (2.0, 8.0, 13.0):
        st = open_road_state(sim, speed=v)
        st.ego[:, Ego.X] = 20.0
        place_pedestrian(st, 20.0 + HALF_L + PED + 0.2, 0.0)
        res = sim.step(st, np.array([Action.MAINTAIN]), np.array([0.0]))
        assert res.events["crash"][0] and res.terminated[0]
        rw = DEFAULT_CONFIG.reward
        # The crash happens at the first substep; its speed is the impact speed.
        expected = -(rw.crash_base + (rw.crash_offset + v / 13.89) ** rw.crash_exponent)
        assert res.components["crash"][0] == pytest.approx(expected)
        pens.append(res.components["crash"][0])
    assert pens[0] > pens[1] > pens[2]


def test_decision_stops_at_the_crash_substep() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    st.ego[:, Ego.X] = 20.0
    # Gap of 1.2 m: 10 m/s covers 0.5 m per substep, contact during the 3rd substep.
    place_pedestrian(st, 20.0 + HALF_L + PED + 1.2, 0.0)
    res = sim.step(st, np.array([Action.MAINTAIN]), np.array([0.0]))
    assert res.events["crash"][0]
    assert res.state.ego[0, Ego.X] == pytest.approx(21.5)
    assert res.state.time_s[0] == pytest.approx(0.15)
    # A done scene is frozen.
    again = sim.step(res.state, np.array([Action.ACCELERATE]), np.array([0.0]))
    np.testing.assert_array_equal(again.state.ego, res.state.ego)
    assert again.reward[0] == 0.0


def test_goal_within_three_metres() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    st.ego[:, Ego.X] = 120.0 - 3.0 - 2.4  # 2.4 m short of the radius: reached in 1 decision
    res = sim.step(st, np.array([Action.MAINTAIN]), np.array([0.0]))
    assert res.events["goal"][0] and res.terminated[0]
    assert res.components["goal"][0] == pytest.approx(DEFAULT_CONFIG.reward.goal)
    assert res.state.ego[0, Ego.X] == pytest.approx(120.0 - 3.0, abs=0.5)


def test_timeout_after_25_seconds() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=0.0)
    for i in range(100):  # noqa: B007 (checked after the loop)
        assert not st.done[0]
        res = sim.step(st, np.array([Action.DECELERATE]), np.array([0.0]))
        st = res.state
    assert res.truncated[0] and not res.terminated[0] and res.events["timeout"][0]
    assert st.time_s[0] == pytest.approx(25.0)
    assert i == 99


def test_off_road_is_an_event() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=13.0)
    for _ in range(40):
        res = sim.step(st, np.array([Action.MAINTAIN]), np.array([0.7]))
        st = res.state
        if st.done[0]:
            break
    assert res.events["off_road"][0] and res.terminated[0]
    assert abs(st.ego[0, Ego.Y]) >= 5.25  # the carriageway's edge
