"""Costmap rasterisation, distance transform and predicted-path layer against hand math."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs.backend import use_backend
from planners.path.costmap import (
    CellClass,
    Costmap,
    CostmapConfig,
    LayoutKind,
    PredictionTimeWindow,
    build_costmap,
    build_static_costmap,
    clearance_at_reference,
    cost_at_reference,
    distance_at_reference,
    rasterize_rectangles,
    time_gate,
)


def test_axis_aligned_rectangle_covers_the_hand_computed_cells() -> None:
    # x in [1, 5], y in [3, 5] on 1 m cells from the origin: cell centres x = 1.5..4.5
    # (columns 1-4) and y = 3.5, 4.5 (rows 3, 4).
    mask = rasterize_rectangles(np.array([[3.0, 4.0, 0.0, 4.0, 2.0]]), (0.0, 0.0), (10, 10), 1.0)
    expected = np.zeros((10, 10), dtype=bool)
    expected[3:5, 1:5] = True
    np.testing.assert_array_equal(mask, expected)


def test_origin_offset_and_resolution() -> None:
    # Same rectangle on 0.5 m cells from origin (-1, 2): x in [1, 5] -> columns 4..11,
    # y in [3, 5] -> rows 2..5.
    mask = rasterize_rectangles(np.array([[3.0, 4.0, 0.0, 4.0, 2.0]]), (-1.0, 2.0), (8, 16), 0.5)
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (2, 5, 4, 11)
    assert mask.sum() == 4 * 8


def test_rotated_rectangle_is_a_diamond() -> None:
    # A square of side 2 sqrt(2) turned by 45 degrees about (5, 5) is |dx| + |dy| <= 2.
    side = 2.0 * math.sqrt(2.0)
    mask = rasterize_rectangles(
        np.array([[5.0, 5.0, math.pi / 4, side, side]]), (0.0, 0.0), (10, 10), 1.0
    )
    expected = np.zeros((10, 10), dtype=bool)
    expected[3:7, 4:6] = True  # dx = +-0.5, dy = +-0.5 and +-1.5
    expected[4:6, 3:7] = True  # dx = +-1.5, dy = +-0.5
    np.testing.assert_array_equal(mask, expected)
    assert mask.sum() == 12


def test_quarter_turn_swaps_the_extents() -> None:
    mask = rasterize_rectangles(
        np.array([[5.0, 5.0, math.pi / 2, 6.0, 2.0]]), (0, 0), (10, 10), 1.0
    )
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (2, 7, 4, 5)


def _road_scene(with_obstacle: bool = True):
    rects = [[10.0, 0.0, 0.0, 20.0, 7.0], [10.0, 5.0, 0.0, 20.0, 3.0], [10.0, -5.0, 0.0, 20.0, 3.0]]
    kinds = [LayoutKind.ROAD, LayoutKind.SIDEWALK, LayoutKind.SIDEWALK]
    if with_obstacle:
        rects.append([12.0, -2.0, 0.0, 4.0, 2.0])
        kinds.append(LayoutKind.OBSTACLE)
    return np.array(rects), np.array(kinds)


def test_classes_and_lethal_mask() -> None:
    rects, kinds = _road_scene()
    cm = build_static_costmap(rects, kinds, origin_xy=(0.0, -8.0), size_m=(20.0, 16.0))
    assert cm.shape == (64, 80)
    points = np.array([[5.0, 1.0], [5.0, 5.0], [12.0, -2.0], [5.0, 7.5], [-3.0, 0.0]])
    np.testing.assert_array_equal(
        cm.class_at(points),
        [CellClass.ROAD, CellClass.SIDEWALK, CellClass.OBSTACLE, CellClass.OUTSIDE,
         CellClass.OUTSIDE],
    )  # fmt: skip
    np.testing.assert_array_equal(cm.is_lethal_at(points), [False, True, True, True, True])
    assert cm.cost_at(points[:1])[0] == 0.0
    assert np.all(cm.cost_at(points[1:]) == np.float32(CostmapConfig().lethal_cost))


def test_sidewalk_can_be_made_passable_but_costly() -> None:
    rects, kinds = _road_scene(with_obstacle=False)
    config = CostmapConfig(sidewalk_lethal=False, sidewalk_cost=7.0, inflation_cost=0.0)
    cm = build_static_costmap(rects, kinds, origin_xy=(0.0, -8.0), size_m=(20.0, 16.0),
                              config=config)  # fmt: skip
    assert not cm.is_lethal_at(np.array([[5.0, 5.0]]))[0]
    assert cm.cost_at(np.array([[5.0, 5.0]]))[0] == pytest.approx(7.0)


def test_distance_transform_matches_the_analytic_distance() -> None:
    # Road everywhere, one 2 m x 2 m obstacle at (10, 10); the map border is lethal too.
    rects = np.array([[10.0, 10.0, 0.0, 20.0, 20.0], [10.0, 10.0, 0.0, 2.0, 2.0]])
    kinds = np.array([LayoutKind.ROAD, LayoutKind.OBSTACLE])
    res = 0.25
    cm = build_static_costmap(rects, kinds, origin_xy=(0.0, 0.0), size_m=(20.0, 20.0),
                              resolution_m=res)  # fmt: skip
    points = np.array([[15.0, 10.0], [10.0, 6.0], [13.0, 13.0], [18.0, 10.0], [10.0, 10.0]])
    analytic = np.array([4.0, 3.0, math.hypot(2.0, 2.0), 2.0, -0.0])
    clearance = cm.clearance_at(points)
    np.testing.assert_allclose(clearance[:4], analytic[:4], atol=res)
    assert clearance[4] <= 0.0
    # distance_m itself is centre-to-centre: at the cell centre (15.125, 10.125) the nearest
    # lethal centre is (10.875, 10.125), 4.25 m away.
    row, col, _ = cm.world_to_cell(np.array([15.1, 10.1]))
    assert cm.distance_m[row, col] == pytest.approx(4.25, abs=1e-4)


def test_predicted_cost_decays_along_time_and_is_soft() -> None:
    rects, kinds = _road_scene(with_obstacle=False)
    config = CostmapConfig(inflation_cost=0.0, prediction_cost=5.0, prediction_decay=0.8,
                           prediction_radius_m=1.0)  # fmt: skip
    # One agent walking along x, 3 m per step (more than twice the 1 m radius, so the discs
    # do not overlap); a second agent unseen (NaN) that must draw nothing.
    path = np.stack([2.0 + 3.0 * np.arange(6), np.full(6, 1.0)], axis=1)
    paths = np.stack([path, np.full_like(path, np.nan)])
    cm = build_costmap(rects, kinds, paths, origin_xy=(0.0, -8.0), size_m=(20.0, 16.0),
                       config=config)  # fmt: skip
    at_points = cm.cost_at(path)
    np.testing.assert_allclose(at_points, 5.0 * 0.8 ** np.arange(6), rtol=1e-6)
    assert np.all(np.diff(at_points) < 0.0)
    # Between points t and t+1 the stroke carries the cost of t+1.
    mid = 0.5 * (path[2] + path[3]) + np.array([0.0, 0.2])
    assert cm.cost_at(mid[None])[0] == pytest.approx(5.0 * 0.8**3, rel=1e-6)
    # Outside the radius: nothing; and the layer is never lethal.
    assert cm.cost_at(np.array([[5.0, -2.0]]))[0] == 0.0
    assert cm.cost[~cm.lethal].max() == pytest.approx(5.0)
    assert cm.lethal.sum() == build_costmap(rects, kinds, None, origin_xy=(0.0, -8.0),
                                            size_m=(20.0, 16.0)).lethal.sum()  # fmt: skip


def test_with_predictions_reuses_the_static_layer() -> None:
    rects, kinds = _road_scene()
    static = build_static_costmap(rects, kinds, origin_xy=(0.0, -8.0), size_m=(20.0, 16.0))
    paths = np.array([[[5.0, 1.0], [6.0, 1.0]]])
    dynamic = static.with_predictions(paths)
    assert dynamic.distance_m is static.distance_m
    assert dynamic.static_key == static.static_key
    assert dynamic.cost is not static.cost
    assert dynamic.cost_at(np.array([[5.0, 1.0]]))[0] > static.cost_at(np.array([[5.0, 1.0]]))[0]
    np.testing.assert_array_equal(static.with_predictions(None).cost, static.static_cost)
    assert not static.cost.flags.writeable


def test_inflation_prefers_cells_far_from_lethal() -> None:
    rects, kinds = _road_scene(with_obstacle=False)
    cm = build_static_costmap(rects, kinds, origin_xy=(0.0, -8.0), size_m=(20.0, 16.0))
    near_kerb, lane_centre = cm.cost_at(np.array([[10.0, 3.2], [10.0, 1.75]]))
    assert near_kerb > 0.0
    assert lane_centre == 0.0


def test_time_gate_keeps_points_the_ego_reaches_about_then() -> None:
    # A pedestrian 10 m ahead of an ego at 10 m/s: the ego gets there in 1.0 s. Its
    # predicted points are at t = 0, 0.25, ... 2.75 s (it stands still, so every point is
    # 10 m away); a 0.5 s window keeps t in [0.5, 1.5]: indices 2..6.
    path = np.tile(np.array([[10.0, 0.0]]), (12, 1))[None]
    window = PredictionTimeWindow((0.0, 0.0), 10.0, 0.25, 0.5)
    gated = time_gate(path, window)
    kept = np.flatnonzero(np.isfinite(gated[0, :, 0]))
    np.testing.assert_array_equal(kept, [2, 3, 4, 5, 6])
    assert np.isfinite(path).all()  # the input is not changed
    # A stopped ego uses the speed floor (2 m/s): arrival 5 s, beyond every point.
    stopped = time_gate(path, PredictionTimeWindow((0.0, 0.0), 0.0, 0.25, 0.5))
    assert not np.isfinite(stopped).any()


def test_time_window_drops_the_costs_of_points_out_of_time() -> None:
    rects, kinds = _road_scene(with_obstacle=False)
    static = build_static_costmap(rects, kinds, origin_xy=(0.0, -8.0), size_m=(20.0, 16.0))
    # Crossing pedestrian at x = 6 walking +y at 2 m/s from y = -3; ego at the origin at
    # 6 m/s. Point k (t = 0.25 k s, y = -3 + 0.5 k) is reached at hypot(6, y) / 6 s; with a
    # 0.3 s window only k = 3, 4, 5 (arrival 1.031, 1.014, 1.004 s) are kept.
    t = np.arange(12) * 0.25
    paths = np.stack([np.full(12, 6.0), -3.0 + 2.0 * t], axis=-1)[None]
    window = PredictionTimeWindow((0.0, 0.0), 6.0, 0.25, 0.3)
    kept = np.flatnonzero(np.isfinite(time_gate(paths, window)[0, :, 0]))
    np.testing.assert_array_equal(kept, [3, 4, 5])
    ungated = static.with_predictions(paths)
    gated = static.with_predictions(paths, window)
    now, then, later = np.array([[6.0, -3.0]]), np.array([[6.0, -1.0]]), np.array([[6.0, 1.5]])
    assert ungated.cost_at(now)[0] > static.cost_at(now)[0]
    assert gated.cost_at(now)[0] == static.cost_at(now)[0]  # t = 0: gone when the ego comes
    assert gated.cost_at(then)[0] > static.cost_at(then)[0]
    assert gated.cost_at(later)[0] == static.cost_at(later)[0]  # t = 2.25 s: not there yet


# -- compiled twins (envs.backend) ---------------------------------------------------------


def _layout_costmap() -> Costmap:
    from planners.pipeline import PerceptionPipeline

    return PerceptionPipeline().static_costmap("S9")  # 253 x 181 cells, obstacles and corners


def test_point_queries_equal_the_numpy_references() -> None:
    cm = _layout_costmap()
    rng = np.random.default_rng(0)
    (w_m, h_m), (ox, oy) = cm.size_m, cm.origin_xy
    points = np.concatenate([
        np.column_stack([rng.uniform(ox - 5, ox + w_m + 5, 4000),
                         rng.uniform(oy - 5, oy + h_m + 5, 4000)]),
        # exactly on cell edges and centres, the map's border included
        np.column_stack([ox + 0.125 * rng.integers(-2, 8 * int(w_m) + 2, 2000),
                         oy + 0.125 * rng.integers(-2, 8 * int(h_m) + 2, 2000)]),
    ]).reshape(-1, 3, 2)  # fmt: skip
    for fast, reference in (
        (cm.cost_at, cost_at_reference),
        (cm.distance_at, distance_at_reference),
        (cm.clearance_at, clearance_at_reference),
    ):
        got, want = fast(points), reference(cm, points)
        assert got.shape == want.shape == (2000, 3) and got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
        with use_backend("numpy"):
            np.testing.assert_array_equal(fast(points), want)
    # Hand values: the cell centre holds the distance transform's value, off the map the
    # clearance is minus one cell and the cost lethal.
    r, c = 100, 90
    centre = np.array([ox + (c + 0.5) * 0.25, oy + (r + 0.5) * 0.25])
    assert cm.distance_at(centre) == pytest.approx(float(cm.distance_m[r, c]))
    assert cm.clearance_at(np.array([ox - 1.0, oy]))[()] == -0.25
    assert cm.cost_at(np.array([[ox - 1.0, oy]]))[0] == np.float32(1000.0)
    # A non-finite point raises as the reference does; the cost of one is lethal.
    bad = np.array([[np.nan, 0.0]])
    with np.errstate(invalid="ignore"), pytest.raises(IndexError):
        cm.clearance_at(bad)
    with np.errstate(invalid="ignore"):
        assert cm.cost_at(bad)[0] == cost_at_reference(cm, bad)[0] == np.float32(1000.0)


def test_predictions_drawn_on_their_box_equal_the_whole_map_reference() -> None:
    from planners.path import costmap as costmap_module

    cm = _layout_costmap()
    rng = np.random.default_rng(1)
    (w_m, h_m), origin = cm.size_m, np.array(cm.origin_xy)
    for trial in range(60):
        n = int(rng.integers(1, 4))
        start = origin + rng.uniform(0.0, 1.0, 2) * [w_m, h_m]
        if trial % 6 == 0:  # about the map's corner: strokes cut by the border or off it
            start = origin + rng.uniform(-20.0, 3.0, 2)
        vel = rng.normal(size=(n, 2)) * 2.0
        paths = start + rng.normal(size=(n, 1, 2)) * 3.0 + vel[:, None] * 0.25 * np.arange(12)[
            None, :, None]  # fmt: skip
        paths[rng.random((n, 12)) < 0.1] = np.nan
        if trial % 5 == 0:
            paths[0] = np.nan  # an unseen agent
        window = None
        if trial % 3 == 0:
            window = PredictionTimeWindow((float(start[0]), float(start[1])), 5.0, 0.25, 1.0)
        fast = cm.with_predictions(paths, window).cost
        with use_backend("numpy"):
            reference = cm.with_predictions(paths, window).cost
        assert fast.dtype == reference.dtype
        np.testing.assert_array_equal(fast, reference)
    # Nothing seen: the capped static layer; the drawing layer is left zeroed.
    nothing = cm.with_predictions(np.full((2, 12, 2), np.nan)).cost
    np.testing.assert_array_equal(nothing, np.minimum(cm.static_cost, np.float32(1000.0)))
    assert not costmap_module._scratch_layer(cm.shape).any()
