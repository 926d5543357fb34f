"""Weighted hybrid A* and the replanning PathPlanner on hand-made road scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs.backend import use_backend
from planners.path import hybrid_astar
from planners.path.astar_heuristic import (
    _holonomic_distance,
    _holonomic_distance_reference,
    build_heuristic,
)
from planners.path.costmap import Costmap, LayoutKind, build_static_costmap
from planners.path.dubins import dubins_shortest, sample_dubins, sample_dubins_fast
from planners.path.hybrid_astar import (
    HybridAStarConfig,
    HybridAStarPlanner,
    PlanStatus,
    VehicleGeometry,
)
from planners.path.motion_primitives import _arc_poses
from planners.path.planner import PathPlanner
from planners.search._numpy_order import pairwise_sum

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


# -- compiled twins and caches -------------------------------------------------------------


def test_holonomic_dijkstra_kernel_equals_the_reference_and_hand_distances() -> None:
    # Hand case: an open 3 x 4 grid, goal in a corner: octile distances.
    free = np.ones((3, 4), dtype=bool)
    d = _holonomic_distance(free, (0, 0), 1.0)
    s2 = math.sqrt(2.0)
    np.testing.assert_allclose(d[2], [2.0, 1.0 + s2, 2.0 * s2, 1.0 + 2.0 * s2])
    free[1, :3] = False  # a wall: row 2 is reached around its end, diagonally past it
    d = _holonomic_distance(free, (0, 0), 1.0)
    assert d[2, 0] == pytest.approx(4.0 + 2.0 * s2)
    assert d[2, 3] == pytest.approx(3.0 + s2)
    assert np.isinf(_holonomic_distance(free, (1, 0), 1.0)).all()  # a blocked goal
    # The layouts' coarse grids, several goals: equal bit for bit to the pure-Python one.
    cm = intersection()
    rng = np.random.default_rng(0)
    coarse = cm.distance_m[::4, ::4] >= 0.65
    for r, c in np.argwhere(coarse)[rng.choice(int(coarse.sum()), 5, replace=False)]:
        fast = _holonomic_distance(coarse, (int(r), int(c)), 1.0)
        np.testing.assert_array_equal(fast, _holonomic_distance_reference(coarse, (r, c), 1.0))


def test_heuristic_cache_equals_the_uncached_grid_and_keys_layer_and_goal() -> None:
    free_road, parked = straight_road(), straight_road(PARKED_CAR)
    a, b = HybridAStarPlanner(UNTIMED), HybridAStarPlanner(UNTIMED)
    goal, other_goal = (60.0, -1.75), (40.0, 1.75)
    width = CAR.width_m
    for cm in (free_road, parked):
        for g in (goal, other_goal):
            cached = a._heuristic_for(cm, g)
            uncached = build_heuristic(cm, g, 1.0, width)
            np.testing.assert_array_equal(cached.distance_m, uncached.distance_m)
            assert b._heuristic_for(cm, g) is cached  # one cache for all planners
    # A different goal cell or static layer is a different grid.
    assert a._heuristic_for(free_road, goal) is not a._heuristic_for(free_road, other_goal)
    assert not np.array_equal(
        a._heuristic_for(free_road, goal).distance_m, a._heuristic_for(parked, goal).distance_m
    )
    # Two goals in one heuristic cell share it (the grid depends on the cell only).
    assert a._heuristic_for(free_road, (60.2, -1.6)) is a._heuristic_for(free_road, goal)


def _search_problems() -> list[tuple[Costmap, np.ndarray, np.ndarray]]:
    crossing = np.stack([np.full(20, 40.0), np.linspace(-4.0, 9.5, 20)], axis=1)[None]
    parked = straight_road(PARKED_CAR)
    beside = PARKED_CAR[1] + 0.5 * PARKED_CAR[4] + 0.15 + 0.5 * CAR.width_m
    return [
        (parked, np.array([5.0, -1.75, 0.0]), np.array([63.0, -1.75, 0.0])),
        (parked.with_predictions(crossing), np.array([5.0, -1.75, 0.0]),
         np.array([63.0, -1.75, 0.0])),
        (intersection(), np.array([-5.0, -1.75, 0.0]), np.array([14.75, -35.0, -math.pi / 2])),
        (parked, np.array([PARKED_CAR[0], beside, 0.0]), np.array([70.0, -1.75, 0.0])),
        (straight_road(np.array([30.0, 0.0, 0.0, 1.0, 7.0])), np.array([5.0, -1.75, 0.0]),
         np.array([60.0, -1.75, 0.0])),  # a wall: no path
    ]  # fmt: skip


def test_compiled_search_equals_the_numpy_reference() -> None:
    planner = HybridAStarPlanner(UNTIMED)
    statuses = set()
    for cm, start, goal in _search_problems():
        fast = planner.plan(start, goal, cm)
        with use_backend("numpy"):
            reference = planner.plan(start, goal, cm)
        assert fast.status is reference.status
        assert fast.expansions == reference.expansions and fast.cost == reference.cost
        np.testing.assert_array_equal(fast.path, reference.path)
        statuses.add(fast.status)
    assert statuses == {PlanStatus.SUCCESS, PlanStatus.NO_PATH}
    # Every search left the shared closed-set buffers as it found them.
    for best_g, closed in hybrid_astar._BUFFERS.pool.values():
        assert np.isinf(best_g).all() and not closed.any()


def test_expansion_mean_cost_sums_in_numpys_order() -> None:
    rng = np.random.default_rng(3)
    for n in (1, 7, 8, 12, 13, 100, 128, 129, 300):
        for _ in range(50):
            a = rng.uniform(0.0, 10.0, n).astype(np.float32)
            total = pairwise_sum(a, 0, n, hybrid_astar._F32_ZERO)
            assert total == np.add.reduce(a), n


def test_dubins_sampling_kernel_equals_the_reference() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        kinds = rng.choice(["L", "S", "R"], size=int(rng.integers(0, 4)))
        segments = [(str(k), float(rng.uniform(1e-6, 20.0))) for k in kinds]
        start = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)),
                 float(rng.uniform(-4, 4)))  # fmt: skip
        fast = sample_dubins_fast(start, segments, 6.0, 0.5)
        reference = sample_dubins(start, segments, 6.0, 0.5)
        np.testing.assert_array_equal(fast[0], reference[0])
        np.testing.assert_array_equal(fast[1], reference[1])


def test_path_validity_reads_the_static_layer_once_per_path() -> None:
    static = straight_road(PARKED_CAR)
    with_pedestrian = static.with_predictions(np.tile(np.array([[50.0, -1.75]]), (1, 10, 1)))
    planner = PathPlanner()
    goal = np.array([63.0, -1.75, 0.0])
    path, replanned = planner.update(np.array([5.0, -1.75, 0.0]), goal, with_pedestrian)
    assert replanned
    for i in (0, 5, 20):
        kept = planner.valid_index(path[i], goal, static)
        assert kept == planner.valid_index(path[i], goal, with_pedestrian) == i
        # The cached flags of the whole path give the fresh check of its remaining part.
        assert planner.search.centers_clear(static, path[i:]).all()
    # A layer with a car parked on the path: the same path is no longer valid.
    blocked = straight_road(PARKED_CAR, np.array([40.0, -1.75, 0.0, 4.5, 1.8]))
    assert planner.valid_index(path[5], goal, blocked) is None


def test_expansion_kernel_equals_the_numpy_expansion_on_random_nodes() -> None:
    # Nodes all over a map with a predicted path and parked car, half of the closed-set
    # cells closed or cheap, both clearances: the kernel's children are the reference's.
    crossing = np.stack([np.full(20, 40.0), np.linspace(-4.0, 9.5, 20)], axis=1)[None]
    cm = straight_road(PARKED_CAR).with_predictions(crossing)
    planner = HybridAStarPlanner(UNTIMED)
    prims = planner._prims
    goal = planner._to_rear(np.array([63.0, -1.75, 0.1]))
    h_grid = planner._heuristic_for(cm, (goal[0], goal[1]))
    grid = planner._search_grid(cm, h_grid, goal)
    rng = np.random.default_rng(5)
    n_cells = grid.nx * grid.ny * grid.n_yaw
    best_g = np.where(rng.random(n_cells) < 0.5, rng.uniform(0.0, 80.0, n_cells), np.inf)
    closed = rng.random(n_cells) < 0.2
    out = np.empty((6, prims.end.shape[0]))
    cells, order = np.empty(prims.end.shape[0], np.int64), np.empty(prims.end.shape[0], np.int64)
    kept_total = reached_total = 0
    for i in range(1500):
        x, y = rng.uniform(-3.0, 103.0), rng.uniform(-4.0, 4.0)
        if i % 10 == 0:  # about the goal, so that children reach it
            x, y = goal[0] - rng.uniform(0.5, 2.5), goal[1] + rng.uniform(-0.3, 0.3)
        yaw = rng.uniform(-0.6, 0.6) + (2 * math.pi if i % 3 == 0 else 0.0)
        c, s = math.cos(yaw), math.sin(yaw)
        rotated = prims.check_points @ np.array([[c, s], [-s, c]])
        g = rng.uniform(0.0, 50.0)
        steer, min_clear = int(rng.integers(0, 7)), (1.22 if i % 2 else 0.9)
        n = hybrid_astar._expand_kernel(
            rotated, x, y, yaw, c, s, g, steer, min_clear, cm.distance_m, cm.cost, prims.end,
            prims.base_cost, prims.change_cost, best_g, closed, h_grid.distance_m, tuple(grid),
            out, cells, order,
        )  # fmt: skip
        with use_backend("numpy"):
            ref = planner._expand_numpy(cm, rotated, (x, y, yaw, c, s, g), steer, min_clear,
                                        best_g, closed, h_grid, grid)  # fmt: skip
        kept = [] if ref is None else ref[7]
        assert order[:max(n, 0)].tolist() == kept
        for k in kept:
            for row, values in enumerate(ref[:5]):
                assert out[row, k] == values[k]
            assert cells[k] == ref[5][k] and bool(out[5, k]) == bool(ref[6][k])
        kept_total += len(kept)
        reached_total += sum(bool(ref[6][k]) for k in kept)
    assert kept_total > 1000 and reached_total > 0


def test_shot_footprint_kernel_equals_footprint_clear() -> None:
    cm = straight_road(PARKED_CAR)
    planner = HybridAStarPlanner(UNTIMED)
    rng = np.random.default_rng(6)
    strict = planner._min_clearance(loose=False)
    clear_count = 0
    for _ in range(300):
        poses = np.column_stack([rng.uniform(0.0, 90.0, 5), rng.uniform(-3.0, 3.0, 5),
                                 rng.uniform(-0.4, 0.4, 5)])  # fmt: skip
        want = bool(planner.footprint_clear(cm, poses).all())
        got = hybrid_astar._footprints_clear_kernel(
            poses, planner._offsets, strict, cm.distance_m, *cm.origin_xy, cm.resolution_m
        )
        assert got == int(want)
        clear_count += want
    assert 0 < clear_count < 300
    assert hybrid_astar._footprints_clear_kernel(
        np.array([[np.nan, 0.0, 0.0]]), planner._offsets, strict, cm.distance_m,
        *cm.origin_xy, cm.resolution_m,
    ) == -1  # fmt: skip


def test_scalar_heuristic_and_shot_costs_equal_their_array_forms() -> None:
    crossing = np.stack([np.full(20, 40.0), np.linspace(-4.0, 9.5, 20)], axis=1)[None]
    cm = straight_road(PARKED_CAR).with_predictions(crossing)
    planner = HybridAStarPlanner(UNTIMED)
    h_grid = planner._heuristic_for(cm, (60.0, -1.75))
    rng = np.random.default_rng(7)
    xs, ys = rng.uniform(-10.0, 110.0, 2000), rng.uniform(-10.0, 10.0, 2000)
    np.testing.assert_array_equal([h_grid.at(x, y) for x, y in zip(xs, ys)], h_grid(xs, ys))
    poses = np.column_stack([rng.uniform(-5.0, 105.0, 400), rng.uniform(-8.0, 8.0, 400),
                             rng.uniform(-4.0, 4.0, 400)])  # fmt: skip
    costs = hybrid_astar._footprint_costs_kernel(
        poses, planner._offsets, cm.cost, *cm.origin_xy, cm.resolution_m, np.float32(1000.0)
    )
    want = cm.cost_at(planner._circles(poses))
    assert costs.shape == want.shape and costs.dtype == want.dtype
    np.testing.assert_array_equal(costs, want)
    assert 0.0 < float(costs.mean()) < 1000.0


def test_centre_path_kernel_equals_to_center_and_resample() -> None:
    planner = HybridAStarPlanner(UNTIMED)
    rng = np.random.default_rng(8)
    cases = [
        np.array([[1.0, 2.0, 0.3]]),
        np.array([[1.0, 2.0, 0.3], [1.0, 2.0, 0.3]]),  # no length: the first pose
        np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi], [2.0, 0.0, 0.0]]),  # |dd| = pi
        np.array([[0.0, 0.0, 0.0], [1.0, 0.0, -math.pi], [2.0, 0.0, 0.0]]),
    ]
    for _ in range(300):
        n = int(rng.integers(2, 120))
        steps = rng.uniform(0.0, 0.4, n) * (rng.random(n) > 0.1)  # some zero-length steps
        yaw = np.cumsum(rng.normal(0.0, 0.3, n)) + rng.choice([0.0, 3.1, -3.1])
        yaw[rng.random(n) < 0.05] += 2.0 * math.pi  # heading jumps the unwrap undoes
        xy = rng.uniform(-50, 50, 2) + np.cumsum(
            steps[:, None] * np.column_stack([np.cos(yaw), np.sin(yaw)]), axis=0)
        cases.append(np.column_stack([xy, yaw]))
    for rear in cases:
        want = planner._resample(planner._to_center(rear))
        got = hybrid_astar._centre_path_kernel(rear, CAR.rear_to_center_m, 0.5)
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)
