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


# -- reward components (the reference's hybrid reward, REFERENCE.md 2) -----------------
V_MAX = DEFAULT_CONFIG.ego.max_speed_mps


def _penalty(v: float) -> float:
    """The reference's crash penalty by hand: 0.2 + (0.5 + v / v_max) ** 1.4."""
    return 0.2 + (0.5 + v / V_MAX) ** 1.4


def _step(
    x: float | None, y: float, speed: float, acc: Action = Action.MAINTAIN,
    backend: str = "numba", config=DEFAULT_CONFIG,
) -> tuple[dict[str, float], dict[str, bool]]:  # fmt: skip
    """Reward components and events of one decision from (20, 0) with the pedestrian at
    (20 + x, y) (None: no pedestrian)."""
    sim = Simulator(config)
    st = open_road_state(sim, speed=speed)
    st.ego[:, Ego.X] = 20.0
    if x is not None:
        place_pedestrian(st, 20.0 + x, y)
    res = sim.step(st, np.array([acc]), np.array([0.0]), backend=backend)
    comps = {k: float(v[0]) for k, v in res.components.items()}
    assert float(res.reward[0]) == pytest.approx(sum(comps.values()), abs=1e-15)
    return comps, {k: bool(v[0]) for k, v in res.events.items()}


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_hybrid_near_miss_costs_the_crash_penalty_inside_the_grown_box(backend: str) -> None:
    # The reward's box: 2 m in front, 1.2 m at the sides, 0.5 m behind; the pedestrian box
    # (0.3 m half size) overlaps it. Inside the reward's box but outside the event's (0.5 m
    # at the sides): the reward pays the crash penalty at the ego speed, the event is off.
    side_in, side_out = HALF_W + 1.2 + PED - 0.01, HALF_W + 1.2 + PED + 0.01
    comps, ev = _step(0.0, side_in, 6.0, backend=backend)
    assert comps["near_miss"] == pytest.approx(-_penalty(6.0), rel=1e-12)
    assert not ev["near_miss"] and not ev["crash"] and comps["crash"] == 0.0
    assert _step(0.0, -side_out, 6.0, backend=backend)[0]["near_miss"] == 0.0
    # The speed is the one at the first substep inside the box (braking: 5 - 5.556 x 0.05).
    comps, _ = _step(0.0, side_in, 5.0, Action.DECELERATE, backend=backend)
    assert comps["near_miss"] == pytest.approx(-_penalty(5.0 - 5.556 * 0.05), rel=1e-12)
    # Only strictly above 0.3 m/s (MAINTAIN keeps the speed).
    assert _step(0.0, side_in, 0.3, backend=backend)[0]["near_miss"] == 0.0
    assert _step(0.0, side_in, 0.31, backend=backend)[0]["near_miss"] == pytest.approx(
        -_penalty(0.31), rel=1e-12
    )
    # In front (2 m) and behind (0.5 m); at 0.31 m/s the ego moves 0.08 m in the decision.
    front = HALF_L + 2.0 + PED
    assert _step(front - 0.01, 0.0, 0.31, backend=backend)[0]["near_miss"] < 0.0
    assert _step(front + 0.1, 0.0, 0.31, backend=backend)[0]["near_miss"] == 0.0
    back = HALF_L + 0.5 + PED
    assert _step(-(back - 0.01 - 0.08), 0.0, 0.31, backend=backend)[0]["near_miss"] < 0.0
    assert _step(-(back + 0.01), 0.0, 0.31, backend=backend)[0]["near_miss"] == 0.0


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_hybrid_crash_pays_the_crash_penalty_once(backend: str) -> None:
    comps, ev = _step(HALF_L + PED - 0.01, 0.0, 8.0, backend=backend)
    assert ev["crash"] and not ev["near_miss"]
    assert comps["crash"] == pytest.approx(-_penalty(8.0), rel=1e-12)
    assert comps["near_miss"] == 0.0


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_hybrid_action_cost_speed_term_and_goal(backend: str) -> None:
    # Action cost: -0.01 for ACCELERATE only; speed: -0.5 |v - v_max| / 10000 at the end.
    for acc, cost, v_end in [
        (Action.ACCELERATE, -0.01, 5.0 + 5.556 * 0.25),
        (Action.MAINTAIN, 0.0, 5.0),
        (Action.DECELERATE, 0.0, 5.0 - 5.556 * 0.25),
    ]:
        comps, _ = _step(None, 0.0, 5.0, acc, backend=backend)
        assert comps["action_change"] == cost
        assert comps["speed"] == pytest.approx(-0.5 * abs(v_end - V_MAX) / 10_000, rel=1e-9)
        assert comps["goal"] == comps["crash"] == comps["near_miss"] == comps["off_road"] == 0.0
    assert _step(None, 0.0, V_MAX, backend=backend)[0]["speed"] == 0.0
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    st.ego[:, Ego.X] = 120.0 - 3.0 - 2.4
    res = sim.step(st, np.array([Action.MAINTAIN]), np.array([0.0]), backend=backend)
    assert res.components["goal"][0] == 1.0


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_legacy_reward_keeps_the_old_weights(backend: str) -> None:
    from envs import SimConfig
    from envs.config import RewardConfig

    legacy = SimConfig(reward=RewardConfig.legacy())
    # Flat 0.05 in the event's box only (0.5 m at the sides), at any speed.
    comps, ev = _step(0.0, HALF_W + 0.5 + PED - 0.01, 0.0, backend=backend, config=legacy)
    assert ev["near_miss"] and comps["near_miss"] == -0.05
    assert _step(0.0, HALF_W + 1.0, 6.0, backend=backend, config=legacy)[0]["near_miss"] == 0.0
    for acc in (Action.ACCELERATE, Action.DECELERATE):
        comps, _ = _step(None, 0.0, 5.0, acc, backend=backend, config=legacy)
        assert comps["action_change"] == -0.01
    comps, _ = _step(None, 0.0, 5.0, backend=backend, config=legacy)
    assert comps["action_change"] == 0.0
    assert comps["speed"] == pytest.approx(0.005 * (5.0 - V_MAX) / V_MAX, rel=1e-12)
    assert RewardConfig.hybrid() == RewardConfig()
