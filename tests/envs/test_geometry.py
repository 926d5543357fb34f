"""Oriented-box geometry against slow, independent references."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.geometry import (
    box_corners,
    boxes_overlap,
    boxes_overlap_pruned,
    grown_boxes,
    points_in_boxes,
    segments_hit_boxes,
)


def _seg_intersect(p1, p2, q1, q2) -> bool:
    def orient(a, b, c) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if d1 == d2 == d3 == d4 == 0:  # collinear: the projections must overlap
        return all(
            min(p1[k], p2[k]) <= max(q1[k], q2[k]) and min(q1[k], q2[k]) <= max(p1[k], p2[k])
            for k in (0, 1)
        )
    return (d1 * d2 <= 0) and (d3 * d4 <= 0)


def _inside(p, corners) -> bool:
    sides = [
        (corners[(i + 1) % 4][0] - corners[i][0]) * (p[1] - corners[i][1])
        - (corners[(i + 1) % 4][1] - corners[i][1]) * (p[0] - corners[i][0])
        for i in range(4)
    ]
    return all(s >= 0 for s in sides) or all(s <= 0 for s in sides)


def slow_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Convex polygons meet iff a corner of one lies in the other or two edges cross."""
    ca, cb = box_corners(a[None])[0], box_corners(b[None])[0]
    if any(_inside(p, cb) for p in ca) or any(_inside(p, ca) for p in cb):
        return True
    return any(
        _seg_intersect(ca[i], ca[(i + 1) % 4], cb[j], cb[(j + 1) % 4])
        for i in range(4)
        for j in range(4)
    )


box_strategy = st.tuples(
    st.floats(-5, 5),
    st.floats(-5, 5),
    st.floats(-math.pi, math.pi),
    st.floats(0.2, 5),
    st.floats(0.2, 3),
).map(np.array)


@settings(max_examples=300, deadline=None)
@given(box_strategy, box_strategy)
def test_sat_matches_polygon_reference(a: np.ndarray, b: np.ndarray) -> None:
    assert bool(boxes_overlap(a, b)) == slow_overlap(a, b)
    assert bool(boxes_overlap_pruned(a[None], b[None])[0]) == slow_overlap(a, b)


def test_rotated_diamond_touching_the_front() -> None:
    ego = np.array([0.0, 0.0, 0.0, 4.5, 1.8])
    half_diag = 0.3 * math.sqrt(2)
    near = np.array([2.25 + half_diag - 0.01, 0.0, math.pi / 4, 0.6, 0.6])
    far = np.array([2.25 + half_diag + 0.01, 0.0, math.pi / 4, 0.6, 0.6])
    assert boxes_overlap(ego, near)
    assert not boxes_overlap(ego, far)
    # An axis-aligned bounding box of the diamond would wrongly overlap here:
    corner_gap = np.array([2.25 + 0.35, 0.9 + 0.35, math.pi / 4, 0.6, 0.6])
    assert not boxes_overlap(ego, corner_gap)


def test_points_in_rotated_box() -> None:
    box = np.array([1.0, 1.0, math.pi / 2, 4.0, 2.0])  # 2 m wide in x, 4 m long in y
    pts = np.array([[1.0, 2.9], [1.0, 3.1], [1.9, 1.0], [2.1, 1.0]])
    assert points_in_boxes(pts, box).tolist() == [True, False, True, False]


def test_segment_hits_box_matches_dense_sampling() -> None:
    rng = np.random.default_rng(0)
    boxes = np.column_stack(
        [
            rng.uniform(-3, 3, 400),
            rng.uniform(-3, 3, 400),
            rng.uniform(-3, 3, 400),
            rng.uniform(0.5, 4, 400),
            rng.uniform(0.5, 2, 400),
        ]
    )
    p0 = rng.uniform(-6, 6, (400, 2))
    p1 = rng.uniform(-6, 6, (400, 2))
    fast = segments_hit_boxes(p0, p1, boxes)
    t = np.linspace(0, 1, 4001)
    pts = p0[:, None] + t[None, :, None] * (p1 - p0)[:, None]
    dense = points_in_boxes(pts, boxes[:, None]).any(axis=1)
    # Dense sampling can only miss grazing hits; it never invents one.
    assert (dense <= fast).all()
    assert (fast != dense).sum() <= 2


def test_grown_box_extents() -> None:
    ego = np.array([10.0, 0.0, math.pi / 2, 4.5, 1.8])
    g = grown_boxes(ego, 1.5, 0.5, 0.5)
    corners = box_corners(g[None])[0]
    assert corners[:, 1].max() == np.float64(2.25 + 1.5)
    assert corners[:, 1].min() == -(2.25 + 0.5)
    np.testing.assert_allclose([corners[:, 0].min(), corners[:, 0].max()], [10 - 1.4, 10 + 1.4])
