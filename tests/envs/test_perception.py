"""Visibility: ahead, within range, and the occlusion rules: the benchmark's ("cts2", the
default: a pedestrian behind a parked car is hidden until it has walked past the car's
lateral position) and a geometric line-of-sight test against occluders."""

from __future__ import annotations

import numpy as np
import pytest

from envs import (
    Ego,
    Exo,
    Phase,
    SimConfig,
    Simulator,
    get_family,
    hidden_pedestrian_zone,
    layout,
    parse_scene_id,
)
from envs.config import PerceptionConfig
from tests.envs.helpers import open_road_state, place_pedestrian

GEOMETRIC = SimConfig(perception=PerceptionConfig(visibility="geometric"))


def _visible(ego_xy: tuple[float, float], ped_xy: tuple[float, float], car=None) -> bool:
    sim = Simulator(GEOMETRIC)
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
    sim = Simulator(GEOMETRIC)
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
    sim = Simulator(GEOMETRIC)
    st = sim.reset([parse_scene_id(f"{family}/test/0000")])
    assert not sim.observe(st).visible[0, 0]


def test_visibility_rule_is_checked() -> None:
    assert Simulator().config.perception.visibility == "cts2"
    with pytest.raises(ValueError, match="visibility"):
        PerceptionConfig(visibility="line_of_sight")  # type: ignore[arg-type]


@pytest.mark.parametrize("family", ["S3", "S7", "S8"])
def test_cts2_waiting_pedestrian_is_hidden_at_every_distance(family: str) -> None:
    # Every ego position along the road (and off its centre line) with the pedestrian ahead
    # and within 50 m: hidden while it waits behind the parked car, seen by the geometric
    # test from some of them (over or past the car).
    sim, geo = Simulator(), Simulator(GEOMETRIC)
    st = sim.reset([parse_scene_id(f"{family}/test/0100")])
    ped_x = st.exo[0, 0, Exo.X]
    xs = np.arange(ped_x - 49.5, ped_x - 0.5, 0.5)
    many = st.repeat(3 * len(xs))
    many.ego[:, Ego.X] = np.tile(xs, 3)
    many.ego[:, Ego.Y] = np.repeat([-1.5, 0.0, 1.5], len(xs))
    assert not sim.observe(many).visible[:, 0].any()
    assert geo.observe(many).visible[:, 0].any()


@pytest.mark.parametrize("family", ["S3", "S7", "S8"])
def test_cts2_pedestrian_is_seen_once_past_the_parked_car_laterally(family: str) -> None:
    # The rule in the route frame: hidden while side * lateral >= side * car lateral.
    fam = get_family(family)
    car_lat = fam.parked[0][1]
    side = np.sign(car_lat)
    sim = Simulator()
    st = sim.reset([parse_scene_id(f"{family}/test/0100")])
    st.ego[:, Ego.X] = fam.ped_along_m - 30.0
    for lateral, seen in [
        (fam.ped_lateral_m, False), (car_lat + side * 1e-9, False), (car_lat, False),
        (car_lat - side * 1e-6, True), (0.0, True), (-fam.ped_lateral_m, True),
    ]:  # fmt: skip
        st.exo[:, 0, Exo.Y] = -lateral  # straight road: y = -lateral
        assert bool(sim.observe(st).visible[0, 0]) is seen, lateral
    # Stepping a crossing: seen from the first decision that ends past the car's lateral
    # position, and from then on (also on the far sidewalk).
    st = sim.reset([parse_scene_id(f"{family}/test/0500")])  # 1.25 m/s, 44.75 m
    lat, seen = [], []
    for _ in range(80):
        st.ego[:, [Ego.X, Ego.S]] = 30.0  # the ego holds back: the pedestrian stays ahead
        st = sim.step(st, np.array([1]), np.array([0.0])).state
        lat.append(-st.exo[0, 0, Exo.Y])
        seen.append(bool(sim.observe(st).visible[0, 0]))
    lat, seen = np.array(lat), np.array(seen)
    np.testing.assert_array_equal(seen, side * lat < side * car_lat)
    assert seen.any() and not seen.all() and seen[-1]
    assert st.exo[0, 0, Exo.PHASE] == Phase.DONE


def test_cts2_s9_pedestrian_is_seen_within_50_m() -> None:
    # No occlusion by the corner building: seen from every route position with the
    # pedestrian ahead and within range; the geometric test hides it behind the building.
    sim, geo = Simulator(), Simulator(GEOMETRIC)
    st = sim.reset([parse_scene_id("S9/test/0000")])
    lay = layout("S9")
    many = st.repeat(len(lay.route))
    many.ego[:, [Ego.X, Ego.Y]] = lay.route
    many.ego[:, Ego.YAW] = lay.route_yaw
    rel = st.exo[0, 0, [Exo.X, Exo.Y]] - lay.route
    ahead = rel[:, 0] * np.cos(lay.route_yaw) + rel[:, 1] * np.sin(lay.route_yaw) > 0.0
    near = np.hypot(*rel.T) <= 50.0
    np.testing.assert_array_equal(sim.observe(many).visible[:, 0], ahead & near)
    assert (ahead & near).sum() > 50
    assert not geo.observe(many).visible[:10, 0].any()


def test_cts2_rule_hides_pedestrians_only() -> None:
    # A car standing where a pedestrian would be hidden is seen (the incoming car is
    # observed within 50 m in every family).
    from envs import AgentKind

    sim = Simulator()
    st = sim.reset([parse_scene_id("S3/test/0100")])
    st.ego[:, Ego.X] = 40.0
    st.exo[:, 1] = st.exo[:, 0]
    st.exo[:, 1, Exo.KIND] = AgentKind.CAR
    assert sim.observe(st).visible[0].tolist() == [False, True]


def test_hidden_zone_is_the_observation_rule() -> None:
    rng = np.random.default_rng(0)
    for family in ("S1", "S3", "S7", "S8", "S9", "S1C"):
        zone = hidden_pedestrian_zone(family)
        fam = get_family(family)
        assert zone.rule == "cts2" and zone.empty == (family not in ("S3", "S7", "S8"))
        assert len(zone.occluders) == 0
        sim = Simulator()
        st = sim.reset([parse_scene_id(f"{family}/test/0100")])
        pts = np.stack([rng.uniform(0, 120, 500), rng.uniform(-10, 10, 500)], 1)
        many = st.repeat(len(pts))
        many.ego[:, [Ego.X, Ego.Y]] = pts - [30.0, 0.0]  # 30 m behind: ahead and in range
        many.ego[:, Ego.YAW] = 0.0
        many.exo[:, 0, [Exo.X, Exo.Y]] = pts
        if fam.turn_radius_m is None:
            np.testing.assert_array_equal(sim.observe(many).visible[:, 0], ~zone.hides(pts))
        if not zone.empty:
            t = zone.lateral_threshold_m[0]
            np.testing.assert_array_equal(zone.hides(pts), np.sign(t) * -pts[:, 1] >= abs(t))
            assert zone.along_m[0] == fam.parked[0][0]
    # Geometric: the static occluders, seen from a sensor position.
    zone = hidden_pedestrian_zone("S3", GEOMETRIC)
    assert zone.rule == "geometric" and len(zone.planes) == 0 and len(zone.occluders) == 1
    geo = Simulator(GEOMETRIC)
    st = geo.reset([parse_scene_id("S3/test/0100")])
    pts = np.stack([rng.uniform(56, 100, 500), rng.uniform(-10, 10, 500)], 1)
    many = st.repeat(len(pts))
    many.ego[:, Ego.X] = 55.0
    many.exo[:, 0, [Exo.X, Exo.Y]] = pts
    hidden = zone.hides(pts, many.ego[:, [Ego.X, Ego.Y]])
    np.testing.assert_array_equal(geo.observe(many).visible[:, 0], ~hidden)
    assert 0 < hidden.sum() < len(pts)
    with pytest.raises(ValueError, match="sensor_xy"):
        zone.hides(pts)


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
