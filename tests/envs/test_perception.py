"""Visibility: ahead, within range, and a geometric line-of-sight test against occluders."""

from __future__ import annotations

import numpy as np
import pytest

from envs import Ego, Simulator, parse_scene_id
from tests.envs.helpers import open_road_state, place_pedestrian


def _visible(ego_xy: tuple[float, float], ped_xy: tuple[float, float], car=None) -> bool:
    sim = Simulator()
    st = open_road_state(sim)
    st.ego[:, [Ego.X, Ego.Y]] = ego_xy
    place_pedestrian(st, *ped_xy)
    st.obstacle_present[:] = False
    if car is not None:
        st.obstacles[:, 0] = car
        st.obstacle_present[:, 0] = True
    return bool(sim.observe(st).visible[0, 0])


def test_occlusion_flips_exactly_when_the_line_of_sight_clears() -> None:
    # Car box x in [17.75, 22.25], |y| <= 0.9; pedestrian at (40, 0). The sight line from
    # (0, y_e) clears the car's far corner (22.25, +-0.9) when |y_e| (40 - 22.25) / 40 > 0.9.
    car = np.array([20.0, 0.0, 0.0, 4.5, 1.8])
    y_crit = 0.9 * 40.0 / (40.0 - 22.25)
    assert not _visible((0.0, y_crit - 1e-3), (40.0, 0.0), car)
    assert _visible((0.0, y_crit + 1e-3), (40.0, 0.0), car)
    assert not _visible((0.0, -(y_crit - 1e-3)), (40.0, 0.0), car)
    assert _visible((0.0, 0.0), (40.0, 0.0), None)


def test_range_and_ahead() -> None:
    assert _visible((0.0, 0.0), (49.9, 0.0))
    assert not _visible((0.0, 0.0), (50.1, 0.0))
    assert not _visible((10.0, 0.0), (9.0, 3.0))  # behind the ego


def test_s3_parked_car_hides_the_crossing_pedestrian_for_a_while() -> None:
    # S3: the pedestrian starts on the left sidewalk at (67, 6) and walks across behind
    # the car parked at (64, 4): its sight line passes through the car while it crosses.
    sim = Simulator()
    st = sim.reset([parse_scene_id("S3/test/0037")])  # crossing distance 41.75 m
    seen = []
    for _ in range(60):
        st = sim.step(st, np.array([1]), np.array([0.0])).state if st.ego[0, Ego.SPEED] else (st)
        st.ego[:, Ego.SPEED] = 6.0
        seen.append(bool(sim.observe(st).visible[0, 0]))
        if st.done[0]:
            break
    s = "".join("v" if v else "." for v in seen)
    assert "v" in s and "." in s.strip(".")  # seen, then hidden, then seen again
    assert s.index("v") < s.index(".", s.index("v")) < s.rindex("v")


@pytest.mark.parametrize("family", ["S9"])
def test_s9_pedestrian_hidden_by_the_corner_building(family: str) -> None:
    sim = Simulator()
    st = sim.reset([parse_scene_id(f"{family}/test/0000")])
    assert not sim.observe(st).visible[0, 0]


def test_observation_reports_kind_and_size_of_visible_agents_only() -> None:
    from envs import AgentKind

    sim = Simulator()
    st = sim.reset([parse_scene_id("S1C/test/0000")])  # incoming car at 120 m: beyond 50 m
    obs = sim.observe(st)
    assert obs.exo_kind[0].tolist() == [-1, -1]
    st.ego[:, Ego.X] = 80.0  # now the car (x = 120) is 40 m ahead
    obs = sim.observe(st)
    assert obs.visible[0, 1] and obs.exo_kind[0, 1] == AgentKind.CAR
    assert obs.exo_size[0, 1].tolist() == [4.5, 1.8]
    assert obs.exo_kind[0, 0] == -1  # the pedestrian at x = 70 is behind the ego
