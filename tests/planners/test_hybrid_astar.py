"""Weighted hybrid A* and the replanning PathPlanner on hand-made road scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planners.costmap import Costmap, LayoutKind, build_static_costmap
from planners.dubins import dubins_shortest, sample_dubins
from planners.hybrid_astar import HybridAStarConfig, HybridAStarPlanner, PlanStatus, VehicleGeometry
from planners.motion_primitives import _arc_poses
from planners.path_planner import PathPlanner

ROAD, SIDEWALK, OBSTACLE = LayoutKind.ROAD, LayoutKind.SIDEWALK, LayoutKind.OBSTACLE
CAR = VehicleGeometry()
PARKED_CAR = np.array([30.0, -2.4, 0.0, 4.5, 1.8])  # half of it in the ego's (right) lane

# Tests are bounded by expansion caps, not wall time (which depends on the machine's load).
UNTIMED = HybridAStarConfig(max_time_ms=1e6)


def straight_road(*obstacles: np.ndarray, length_m: float = 100.0) -> Costmap:
    """Two 3.5 m lanes along +x (y in [-3.5, 3.5]) with 3 m sidewalks, x in [0, length]."""
    rects = [
        [length_m / 2, 0.0, 0.0, length_m + 10.0, 7.0],
        [length_m / 2, 5.0, 0.0, length_m + 10.0, 3.0],
        [length_m / 2, -5.0, 0.0, length_m + 10.0, 3.0],
        *obstacles,
    ]
    kinds = [ROAD, SIDEWALK, SIDEWALK] + [OBSTACLE] * len(obstacles)
    return build_static_costmap(
        np.array(rects), np.array(kinds), origin_xy=(-5.0, -8.0), size_m=(length_m + 10.0, 16.0)
    )


def intersection() -> Costmap:
    """S9-like: a road along +x that meets a road along -y at a right-angle corner."""
    rects = [
        [5.0, 0.0, 0.0, 30.0, 7.0],  # x in [-10, 20]
        [16.5, -20.0, math.pi / 2, 47.0, 7.0],  # x in [13, 20], y in [-43.5, 3.5]
        [3.0, 5.0, 0.0, 40.0, 3.0],
        [1.5, -5.0, 0.0, 23.0, 3.0],
        [11.5, -23.0, math.pi / 2, 40.0, 3.0],
        [21.5, -20.0, math.pi / 2, 50.0, 3.0],
    ]
    kinds = [ROAD, ROAD, SIDEWALK, SIDEWALK, SIDEWALK, SIDEWALK]
    return build_static_costmap(
        np.array(rects), np.array(kinds), origin_xy=(-12.0, -45.0), size_m=(40.0, 55.0)
    )


def footprints(path: np.ndarray) -> np.ndarray:
    """Ego rectangles ``[P, 5]`` at footprint-centre poses ``[P, 3]``."""
    n = len(path)
    return np.column_stack([path, np.full(n, CAR.length_m), np.full(n, CAR.width_m)])


def corners(rect: np.ndarray) -> np.ndarray:
    cx, cy, yaw, length, width = rect
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-math.sin(yaw), math.cos(yaw)])
    return np.array(
        [[cx, cy] + sx * 0.5 * length * u + sy * 0.5 * width * v
         for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    )  # fmt: skip


def rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two oriented rectangles (cx, cy, yaw, length, width)."""
    ca, cb = corners(a), corners(b)
    for yaw in (a[2], b[2]):
        for axis in (np.array([math.cos(yaw), math.sin(yaw)]),
                     np.array([-math.sin(yaw), math.cos(yaw)])):  # fmt: skip
            pa, pb = ca @ axis, cb @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def path_length(path: np.ndarray) -> float:
    return float(np.hypot(np.diff(path[:, 0]), np.diff(path[:, 1])).sum())


def test_primitives_turn_both_ways() -> None:
    # A reference bug treated every negative steering angle as straight: right turns must
    # mirror left turns exactly.
    s = np.array([1.0, 2.0])
    poses = _arc_poses(np.array([-0.5, 0.0, 0.5]), s, wheelbase_m=2.7)
    right, straight, left = poses
    assert np.all(right[:, 1] < 0.0) and np.all(right[:, 2] < 0.0)
    assert np.all(left[:, 1] > 0.0) and np.all(left[:, 2] > 0.0)
    np.testing.assert_allclose(right[:, 0], left[:, 0])
    np.testing.assert_allclose(right[:, 1:], -left[:, 1:])
    np.testing.assert_allclose(straight, [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    # Closed form: yaw rate tan(delta)/L per metre, chord 2 R sin(dyaw / 2).
    radius = 2.7 / math.tan(0.5)
    assert left[1, 2] == pytest.approx(2.0 / radius)
    assert math.hypot(*left[1, :2]) == pytest.approx(2.0 * radius * math.sin(1.0 / radius))


def test_dubins_reaches_the_goal_and_is_no_longer_than_a_hand_path() -> None:
    start, goal, radius = (0.0, 0.0, 0.0), (10.0, -10.0, -math.pi / 2), 5.0
    found = dubins_shortest(start, goal, radius)
    assert found is not None
    length, segments = found
    # Straight-right-straight (10 + 2.5 pi = 17.85 m) is not a Dubins word; the optimum is
    # RSR: 45 degrees right on the circle about (0, -5), the 7.07 m tangent between the two
    # circle centres (0, -5) and (5, -10), then 45 degrees right about (5, -10).
    assert length == pytest.approx(math.hypot(5.0, 5.0) + 2.0 * radius * math.pi / 4, abs=1e-6)
    assert [kind for kind, _ in segments] == ["R", "S", "R"]
    assert segments[0][1] == pytest.approx(radius * math.pi / 4)
    poses, curvature = sample_dubins(start, segments, radius, 0.5)
    np.testing.assert_allclose(poses[-1], goal, atol=1e-9)
    assert curvature.min() == pytest.approx(-1.0 / radius)


def test_open_road_gives_a_straight_path_of_euclidean_length() -> None:
    cm = straight_road()
    result = HybridAStarPlanner(UNTIMED).plan(
        np.array([5.0, -1.75, 0.0]), np.array([60.0, -1.75, 0.0]), cm
    )
    assert result.success and result.status is PlanStatus.SUCCESS
    assert path_length(result.path) == pytest.approx(55.0, rel=0.01)
    assert np.abs(result.path[:, 1] + 1.75).max() < 0.05
    np.testing.assert_allclose(result.path[0], [5.0, -1.75, 0.0], atol=1e-9)
    np.testing.assert_allclose(result.path[-1, :2], [60.0, -1.75], atol=1.0)
    spacing = np.hypot(np.diff(result.path[:, 0]), np.diff(result.path[:, 1]))
    np.testing.assert_allclose(spacing, 0.5, atol=0.02)
    assert result.cost >= 55.0
    assert result.time_ms > 0.0


def test_path_around_a_parked_car_keeps_the_footprint_clear() -> None:
    cm = straight_road(PARKED_CAR)
    planner = HybridAStarPlanner(UNTIMED)
    result = planner.plan(np.array([5.0, -1.75, 0.0]), np.array([60.0, -1.75, 0.0]), cm)
    assert result.success
    grown = PARKED_CAR + np.array([0.0, 0.0, 0.0, 0.2, 0.2])  # 0.1 m margin all around
    hits = [i for i, rect in enumerate(footprints(result.path)) if rects_overlap(rect, grown)]
    assert hits == []
    # The car passes the parked car on its left, then returns to its lane.
    beside = np.abs(result.path[:, 0] - PARKED_CAR[0]) < 1.0
    assert result.path[beside, 1].min() > PARKED_CAR[1] + 0.5 * (PARKED_CAR[4] + CAR.width_m)
    assert abs(result.path[-1, 1] + 1.75) < 1.0
    # Never off the road: every footprint corner on a road cell.
    all_corners = np.concatenate([corners(r) for r in footprints(result.path)])
    assert not cm.is_lethal_at(all_corners).any()
    assert path_length(result.path) < 1.15 * 55.0


def test_wall_across_the_road_reports_no_path() -> None:
    cm = straight_road(np.array([40.0, 0.0, 0.0, 1.0, 7.0]))
    result = HybridAStarPlanner(UNTIMED).plan(
        np.array([5.0, -1.75, 0.0]), np.array([60.0, -1.75, 0.0]), cm
    )
    assert not result.success
    assert result.status is PlanStatus.NO_PATH
    assert result.cost == math.inf
    assert result.path.shape[1] == 3 and len(result.path) >= 1


def test_goal_and_start_in_collision_are_reported() -> None:
    cm = straight_road(PARKED_CAR)
    planner = HybridAStarPlanner(UNTIMED)
    bad_goal = planner.plan(np.array([5.0, -1.75, 0.0]), PARKED_CAR[:3], cm)
    assert bad_goal.status is PlanStatus.GOAL_IN_COLLISION and not bad_goal.success
    bad_start = planner.plan(np.array([5.0, 6.0, 0.0]), np.array([60.0, -1.75, 0.0]), cm)
    assert bad_start.status is PlanStatus.START_IN_COLLISION


def test_right_angle_turn_at_an_intersection() -> None:
    cm = intersection()
    goal = np.array([14.75, -30.0, -math.pi / 2])
    result = HybridAStarPlanner(UNTIMED).plan(np.array([0.0, -1.75, 0.0]), goal, cm)
    assert result.success
    np.testing.assert_allclose(result.path[-1, :2], goal[:2], atol=1.0)
    assert abs(math.remainder(result.path[-1, 2] - goal[2], 2 * math.pi)) < math.radians(10.5)
    all_corners = np.concatenate([corners(r) for r in footprints(result.path)])
    assert not cm.is_lethal_at(all_corners).any()
    # The heading turns by a quarter to the right overall.
    assert np.unwrap(result.path[:, 2])[-1] == pytest.approx(-math.pi / 2, abs=0.2)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_swerve_uses_left_and_right_steering(side: float) -> None:
    # An obstacle on one half of a wide road straight ahead: the car must steer away from
    # it and back. No analytic shot except the (blocked) one from the start, so only the
    # motion primitives can solve it.
    rects = np.array([[25.0, 0.0, 0.0, 60.0, 14.0], [25.0, 2.0 * side, 0.0, 3.0, 4.0]])
    cm = build_static_costmap(rects, np.array([ROAD, OBSTACLE]), origin_xy=(-5.0, -7.0),
                              size_m=(60.0, 14.0))  # fmt: skip
    config = HybridAStarConfig(max_time_ms=1e6, shot_interval=10**9, shot_always_within_m=0.0)
    result = HybridAStarPlanner(config).plan(np.array([5.0, 0.0, 0.0]), np.array([45.0, 0.0, 0.0]),
                                             cm)  # fmt: skip
    assert result.success
    turn = np.diff(np.unwrap(result.path[:, 2]))
    assert turn.max() > 0.01 and turn.min() < -0.01  # both steering signs used
    first = turn[np.abs(turn) > 0.01][0]
    assert np.sign(first) == -side  # away from the obstacle first
    beside = np.abs(result.path[:, 0] - 25.0) < 1.5
    assert np.all(side * result.path[beside, 1] < -0.9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_heuristic_is_admissible_in_open_space(seed: int) -> None:
    # Plan with w = 1 and compare the heuristic at every pose of the found path with the
    # rear-axle length still to go (a lower bound of the cost still to go).
    rng = np.random.default_rng(seed)
    rects = np.array([[40.0, 0.0, 0.0, 100.0, 60.0]])
    cm = build_static_costmap(rects, np.array([ROAD]), origin_xy=(-10.0, -30.0),
                              size_m=(100.0, 60.0))  # fmt: skip
    planner = HybridAStarPlanner(HybridAStarConfig(max_time_ms=1e6, heuristic_weight=1.0))
    start = np.array([0.0, 0.0, 0.0])
    for _ in range(2):
        goal = np.array([rng.uniform(25.0, 60.0), rng.uniform(-15.0, 15.0), rng.uniform(-0.5, 0.5)])
        result = planner.plan(start, goal, cm)
        assert result.success
        h = planner.heuristic(cm, goal, result.path)
        assert h[0] <= result.cost
        r = CAR.rear_to_center_m
        rear = result.path[:, :2] - r * np.column_stack(
            [np.cos(result.path[:, 2]), np.sin(result.path[:, 2])]
        )
        step = np.hypot(np.diff(rear[:, 0]), np.diff(rear[:, 1]))
        to_go = np.concatenate([np.cumsum(step[::-1])[::-1], [0.0]])
        assert np.all(h <= to_go + 1e-6)
        # ...and it is informative: at the start within 10 % of the length.
        assert h[0] >= 0.9 * to_go[0] - 3.0


def test_grid_heuristic_sees_around_the_corner() -> None:
    # At the intersection the straight line to the goal cuts through the buildings; the
    # holonomic-with-obstacles term follows the roads, so it exceeds the Euclidean distance,
    # yet stays below the cost of the path the car really drives (w = 1).
    cm = intersection()
    planner = HybridAStarPlanner(HybridAStarConfig(max_time_ms=1e6, heuristic_weight=1.0))
    start = np.array([0.0, -1.75, 0.0])
    goal = np.array([14.75, -30.0, -math.pi / 2])
    rear = start[:2] - np.array([CAR.rear_to_center_m, 0.0])
    goal_rear = goal[:2] - np.array([0.0, -CAR.rear_to_center_m])
    euclid = float(np.hypot(*(goal_rear - rear)))
    h = planner.heuristic(cm, goal, start[None])[0]
    assert h > euclid + 3.0
    result = planner.plan(start, goal, cm)
    assert result.success and h <= result.cost


def test_path_planner_keeps_a_valid_path_and_replans_when_blocked() -> None:
    cm = straight_road()
    planner = PathPlanner()
    goal = np.array([60.0, -1.75, 0.0])
    path, replanned = planner.update(np.array([5.0, -1.75, 0.0]), goal, cm)
    assert replanned and planner.last_result is not None and planner.last_result.success
    first = planner.path
    # The ego follows the path: no replan, the same path object, trimmed to the ego.
    for i in (4, 10):
        kept, replanned = planner.update(path[i], goal, cm)
        assert not replanned
        assert planner.path is first
        np.testing.assert_allclose(kept[0], path[i])
    # Drifting 2 m off the path forces a replan.
    _, replanned = planner.update(path[10] + np.array([0.0, 2.0, 0.0]), goal, cm)
    assert replanned
    # A car parks on the path: replan, and the new path avoids it.
    _, replanned = planner.update(np.array([10.0, -1.75, 0.0]), goal, cm)
    assert replanned
    blocked = straight_road(PARKED_CAR)
    new_path, replanned = planner.update(np.array([10.0, -1.75, 0.0]), goal, blocked)
    assert replanned and planner.last_result is not None and planner.last_result.success
    assert not any(rects_overlap(rect, PARKED_CAR) for rect in footprints(new_path))
    _, replanned = planner.update(new_path[3], goal, blocked)
    assert not replanned


def test_parked_car_replan_time_budget() -> None:
    # The performance target is 30 ms on 2 cores; assert a loose bound so a loaded CI
    # machine does not flake, and report the real numbers in the benchmark script.
    cm = straight_road(PARKED_CAR)
    planner = HybridAStarPlanner(UNTIMED)
    times = []
    for x0 in (2.0, 5.0, 8.0):
        result = planner.plan(np.array([x0, -1.75, 0.0]), np.array([x0 + 55.0, -1.75, 0.0]), cm)
        assert result.success
        times.append(result.time_ms)
    assert min(times) < 100.0


def test_predicted_paths_are_soft_costs() -> None:
    static = straight_road()
    planner = HybridAStarPlanner(UNTIMED)
    start, goal = np.array([5.0, -1.75, 0.0]), np.array([60.0, -1.75, 0.0])
    # A pedestrian predicted to cross the whole road at x = 30 does not block the road...
    crossing = np.stack([np.full(20, 30.0), np.linspace(6.0, -6.0, 20)], axis=1)[None]
    result = planner.plan(start, goal, static.with_predictions(crossing))
    assert result.success
    assert result.cost > planner.plan(start, goal, static).cost
    # ...while one predicted to stand in the ego lane pushes the path away from it.
    standing = np.tile(np.array([[30.0, -1.75]]), (1, 10, 1))
    plain = planner.plan(start, goal, static)
    avoided = planner.plan(start, goal, static.with_predictions(standing))
    assert avoided.success

    def gap(path: np.ndarray) -> float:
        return float(np.hypot(path[:, 0] - 30.0, path[:, 1] + 1.75).min())

    assert gap(plain.path) < 0.3
    assert gap(avoided.path) > 1.5


def test_start_slightly_too_close_to_an_obstacle_still_plans() -> None:
    # Beside the parked car with a 0.15 m gap: inside the circles' margin, yet not touching.
    cm = straight_road(PARKED_CAR)
    planner = HybridAStarPlanner(UNTIMED)
    y = PARKED_CAR[1] + 0.5 * PARKED_CAR[4] + 0.15 + 0.5 * CAR.width_m
    start = np.array([PARKED_CAR[0], y, 0.0])
    assert not planner.centers_clear(cm, start[None])[0]
    assert not rects_overlap(footprints(start[None])[0], PARKED_CAR)
    result = planner.plan(start, np.array([70.0, -1.75, 0.0]), cm)
    assert result.success
    # Beyond the grace distance the strict check holds again.
    far = np.hypot(result.path[:, 0] - start[0], result.path[:, 1] - start[1]) > 3.0 + 2.0
    assert planner.centers_clear(cm, result.path[far]).all()
    # A start that really overlaps the car is still refused.
    inside = planner.plan(np.array([PARKED_CAR[0], -1.2, 0.0]), np.array([70.0, -1.75, 0.0]), cm)
    assert inside.status is PlanStatus.START_IN_COLLISION


def test_pedestrian_predicted_across_the_whole_road_stays_within_budget() -> None:
    cm = straight_road(PARKED_CAR).with_predictions(
        np.stack([np.full(20, 40.0), np.linspace(-4.0, 9.5, 20)], axis=1)[None]
    )
    result = HybridAStarPlanner(UNTIMED).plan(
        np.array([5.0, -1.75, 0.0]), np.array([63.0, -1.75, 0.0]), cm
    )
    assert result.success
    assert result.expansions < 200
