"""``IntentionRenderer.render_batch``: the nodes' images equal ``render``'s, pixel for pixel.

The reference is ``render`` once per node (cv2), which is also the batch's numpy backend;
the compiled primitives are held equal to cv2's line, polygon and warp calls directly.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from envs import FAMILIES, IntentionRenderer
from envs import _render_kernels as rk
from envs.render import OUTSIDE_VALUE, _batch_args, _blas_is_fma
from envs.scenarios import PEDESTRIAN_SIZE_M

RENDERER = IntentionRenderer()


def _nodes(
    family: str, m: int, n: int, rng: np.random.Generator, nice: bool = False
) -> dict[str, object]:
    """m random nodes of ``family``: agents around the ego (some out of the image, some
    masked), constant-velocity paths of 12 steps at 0.25 s (as the critic builds them).

    ``nice``: yaws a multiple of 45 degrees and positions on a 1/8 m grid, which puts
    warp coordinates and box corners exactly on rounding ties.
    """
    st = RENDERER.static(family)
    lo = st.origin
    hi = lo + np.array(st.image.shape[::-1]) * st.res
    poses = np.stack(
        [rng.uniform(lo[0], hi[0], m), rng.uniform(lo[1], hi[1], m), rng.uniform(-np.pi, np.pi, m)],
        axis=1,
    )
    if nice:
        poses[:, :2] = np.round(poses[:, :2] * 8) / 8
        poses[:, 2] = rng.choice(np.arange(-3, 5) * np.pi / 4, m)
    ex = np.stack(
        [
            poses[:, None, 0] + rng.uniform(-30, 50, (m, n)),
            poses[:, None, 1] + rng.uniform(-30, 30, (m, n)),
            rng.uniform(-np.pi, np.pi, (m, n)),
        ],
        axis=-1,
    )
    if nice:
        ex[..., :2] = np.round(ex[..., :2] * 4) / 4
        ex[..., 2] = rng.choice(np.arange(-1, 3) * np.pi / 2, (m, n))
    boxes = np.zeros((m, n, 5))
    boxes[..., :3] = ex
    boxes[..., 3:] = PEDESTRIAN_SIZE_M
    steps = np.arange(1, 13)[:, None] * 0.25
    speed = rng.uniform(0, 8, (m, n, 1))  # fast ones leave the image
    vel = np.stack([np.cos(ex[..., 2]), np.sin(ex[..., 2])], -1) * speed
    paths = ex[..., None, :2] + steps * vel[..., None, :]
    mask = rng.random((m, n)) < 0.75
    paths[~mask] = np.nan  # padding is never read
    past = poses[0, :2] + np.stack([np.linspace(-10, 0, 8), np.linspace(0, 1, 8)], axis=1)
    return {
        "ego_poses": poses,
        "ego_size": (4.5, 1.8),
        "exo_boxes": boxes,
        "exo_mask": mask,
        "exo_paths": paths,
        "ego_past": past,
        "ego_now": poses[:, :2] + rng.normal(0, 0.2, (m, 2)),
        "ego_plan": poses[0, :2] + np.stack([np.linspace(0, 30, 60), np.zeros(60)], axis=1),
    }


def _per_node(family: str, kw: dict[str, object]) -> np.ndarray:
    return RENDERER.render_batch(family, **kw, backend="numpy")  # type: ignore[arg-type]


def _assert_same(family: str, kw: dict[str, object]) -> np.ndarray:
    got = RENDERER.render_batch(family, **kw, backend="numba")  # type: ignore[arg-type]
    want = _per_node(family, kw)
    assert got.shape == want.shape and got.dtype == np.uint8
    diff = (got != want).reshape(len(got), -1, 3).sum(axis=1)  # [m, channel]
    assert not diff.any(), f"pixels differing per node and channel:\n{diff[diff.any(1)]}"
    return got


@pytest.mark.parametrize("family", list(FAMILIES))
def test_batch_equals_render_per_node(family: str) -> None:
    rng = np.random.default_rng(sum(map(ord, family)))
    _assert_same(family, _nodes(family, 24, 6, rng))


@pytest.mark.parametrize("family", ["S1", "S9"])
def test_rounding_ties_equal_render(family: str) -> None:
    # Yaws on 45 degrees, positions on a grid: the warp's and the boxes' ties.
    kw = _nodes(family, 32, 6, np.random.default_rng(1), nice=True)
    _assert_same(family, kw)
    st = RENDERER.static(family)
    a = RENDERER.world_to_image_batch(kw["ego_poses"])  # type: ignore[arg-type]
    images = np.empty((32, 84, 84, 3), np.uint8)
    ok = rk.warp_static_batch(images, st.padded, a, st.raster_to_world, rk.TIE_EPS)
    assert not ok.all()  # some nodes did go to cv2's warp


def test_the_ordinary_node_is_warped_by_the_kernel() -> None:
    # Ties are rare off the grid: the batch does not fall back to cv2 for most nodes.
    kw = _nodes("S3", 64, 1, np.random.default_rng(2))
    a = RENDERER.world_to_image_batch(kw["ego_poses"])  # type: ignore[arg-type]
    st = RENDERER.static("S3")
    images = np.empty((64, 84, 84, 3), np.uint8)
    ok = rk.warp_static_batch(images, st.padded, a, st.raster_to_world, rk.TIE_EPS)
    assert ok.mean() > 0.9
    for j in np.flatnonzero(ok):
        want = cv2.warpAffine(
            st.image,
            a[j] @ st.raster_to_world,
            (84, 84),
            flags=cv2.INTER_NEAREST,
            borderValue=OUTSIDE_VALUE,
        )
        np.testing.assert_array_equal(images[j, :, :, 0], want)
    assert not images[:, :, :, 1:].any()


def test_edge_cases_equal_render() -> None:
    rng = np.random.default_rng(3)
    kw = _nodes("S3", 5, 4, rng)
    cases: list[dict[str, object]] = [
        {**kw, "exo_boxes": None, "exo_mask": None, "exo_paths": None},  # no exo agents
        {
            **kw,
            "exo_boxes": np.zeros((5, 0, 5)),
            "exo_mask": np.zeros((5, 0), bool),
            "exo_paths": np.zeros((5, 0, 12, 2)),
        },  # N = 0
        {**kw, "exo_mask": np.zeros((5, 4), bool)},  # all masked
        {**kw, "exo_boxes": None},  # paths only
        {**kw, "exo_paths": None},  # boxes only
        {**kw, "exo_paths": kw["exo_paths"][:, :, :1]},  # T = 1: no segments  # type: ignore[index]
        {**kw, "ego_now": None},  # the shared past alone
        {**kw, "ego_past": None},  # past = ego_now only: one point, not drawn
        {**kw, "ego_past": np.zeros((0, 2)), "ego_now": None, "ego_plan": None},
        {**kw, "ego_plan": np.array([[1.0, 2.0]])},  # one plan point: not drawn
    ]
    for i, case in enumerate(cases):
        try:
            _assert_same("S3", case)
        except AssertionError as e:
            raise AssertionError(f"case {i}") from e
    for j in range(5):  # m = 1
        one = {
            k: v[j : j + 1]
            if k in ("ego_poses", "exo_boxes", "exo_mask", "exo_paths", "ego_now")
            else v
            for k, v in kw.items()
        }
        _assert_same("S3", one)


def test_agents_out_of_the_image_and_far_away() -> None:
    rng = np.random.default_rng(4)
    kw = _nodes("S1", 8, 6, rng)
    boxes = kw["exo_boxes"].copy()  # type: ignore[attr-defined]
    paths = kw["exo_paths"].copy()  # type: ignore[attr-defined]
    boxes[:, :3, :2] += 500.0  # far outside: clipped away
    paths[:, :3] += 500.0
    paths[:, 3:, -1] += 2000.0  # the last segment leaves the image for far away
    boxes[:, 3, 3:] = 300.0  # a box larger than the image around it
    _assert_same("S1", {**kw, "exo_boxes": boxes, "exo_paths": paths})


def test_overlapping_boxes_fill_even_odd_as_cv2() -> None:
    kw = _nodes("S3", 4, 3, np.random.default_rng(5))
    boxes = kw["exo_boxes"].copy()  # type: ignore[attr-defined]
    boxes[:, :, :2] = kw["ego_poses"][:, None, :2] + [[[8.0, 0.0]]]  # type: ignore[index]
    boxes[:, 1, :2] += 0.4  # the three overlap
    boxes[:, :, 3:] = 3.0
    both = {**kw, "exo_boxes": boxes, "exo_paths": None, "exo_mask": np.ones((4, 3), bool)}
    _assert_same("S3", both)


def test_shapes_and_dtype() -> None:
    kw = _nodes("S2", 3, 2, np.random.default_rng(6))
    out = RENDERER.render_batch("S2", **kw)  # type: ignore[arg-type]
    assert out.shape == (3, 84, 84, 3) and out.dtype == np.uint8
    empty = {
        **kw,
        "ego_poses": np.zeros((0, 3)),
        "exo_boxes": None,
        "exo_mask": None,
        "exo_paths": None,
        "ego_now": None,
    }
    out = RENDERER.render_batch("S2", **empty)  # type: ignore[arg-type]
    assert out.shape == (0, 84, 84, 3) and out.dtype == np.uint8


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("ego_poses", np.zeros((3, 2))),
        ("ego_size", (4.5,)),
        ("exo_boxes", np.zeros((3, 2, 4))),
        ("exo_boxes", np.zeros((2, 2, 5))),
        ("exo_mask", np.ones((3, 3), bool)),
        ("exo_mask", np.ones((3, 2))),  # not bool
        ("exo_paths", np.zeros((3, 3, 12, 2))),  # N differs from the boxes'
        ("exo_paths", np.zeros((3, 2, 12))),
        ("ego_past", np.zeros((8, 3))),
        ("ego_now", np.zeros((2, 2))),
        ("ego_plan", np.zeros(60)),
    ],
)
def test_bad_shapes_raise_naming_the_argument(name: str, value: object) -> None:
    kw = _nodes("S2", 3, 2, np.random.default_rng(7))
    with pytest.raises(ValueError, match=name):
        RENDERER.render_batch("S2", **{**kw, name: value})  # type: ignore[arg-type]


def test_fused_transforms_equal_numpy_matmuls() -> None:
    # The kernels' fma twins of numpy's small gemv / gemm (the probe render_batch trusts).
    assert _blas_is_fma()
    rng = np.random.default_rng(8)
    poses = np.stack(
        [rng.uniform(-300, 300, 200), rng.uniform(-300, 300, 200), rng.uniform(-4, 4, 200)], axis=1
    )
    want = np.stack([RENDERER.world_to_image(*p) for p in poses])
    np.testing.assert_array_equal(RENDERER.world_to_image_batch(poses, fused=True), want)
    np.testing.assert_array_equal(RENDERER.world_to_image_batch(poses, fused=False), want)
    xy = rng.uniform(-300, 300, (200, 13, 2))
    xy[:, :4] = np.round(xy[:, :4] * 4) / 4  # exact quarters: ties under yaw 0
    fast = rk.to_px(xy, want)
    for j in range(0, 200, 7):
        np.testing.assert_array_equal(fast[j], RENDERER._to_px(want[j], xy[j]))


def test_numpy_matmul_path_equals_the_fused_one() -> None:
    # The path render_batch takes when the probe finds a BLAS that rounds otherwise.
    kw = _nodes("S4", 16, 5, np.random.default_rng(10))
    args = _batch_args(
        *(
            kw[k]
            for k in (
                "ego_poses",
                "ego_size",
                "exo_boxes",
                "exo_mask",
                "exo_paths",
                "ego_past",
                "ego_now",
                "ego_plan",
            )
        )
    )
    fused = RENDERER._render_batch_kernel("S4", args, fused=True)
    plain = RENDERER._render_batch_kernel("S4", args, fused=False)
    np.testing.assert_array_equal(plain, fused)
    np.testing.assert_array_equal(fused, _per_node("S4", kw))


def test_line_and_polygon_kernels_equal_cv2() -> None:
    rng = np.random.default_rng(9)
    for _ in range(2000):
        s = int(rng.choice([10, 60, 3000]))
        p = rng.integers(-s, 84 + s, 4)
        want = np.zeros((84, 84), np.uint8)
        cv2.line(want, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), 200, 1)
        got = np.zeros((84, 84), np.uint8)
        rk.draw_line(got, p[0], p[1], p[2], p[3], 200)
        np.testing.assert_array_equal(got, want, err_msg=str(p))
    scratch = np.empty((5, 16), np.int64)
    for _ in range(2000):
        k = int(rng.integers(1, 5))
        s = int(rng.choice([3, 10, 60, 300]))
        pts = rng.integers(-20, 104, (k, 1, 2)) + rng.integers(-s, s + 1, (k, 4, 2))
        want = np.zeros((84, 84), np.uint8)
        cv2.fillPoly(want, list(pts.astype(np.int32)), 255)
        got = np.zeros((84, 84), np.uint8)
        rk.fill_polys(got, pts.astype(np.int64), 255, scratch)
        np.testing.assert_array_equal(got, want, err_msg=str(pts.tolist()))


def test_bench_render_reports_both_ways_and_the_ratio() -> None:
    from hyplan.bench.simulation import bench_render

    r = bench_render(min_s=0.01, sizes=(2, 4))
    for m in (2, 4):
        one = r[f"render_{m}_nodes_ms_per_node"]
        batch = r[f"render_batch_{m}_nodes_ms_per_node"]
        assert one > 0 and batch > 0
        assert r[f"render_batch_{m}_nodes_speedup"] == one / batch
    assert r["render_batch_exact"] == 1.0
