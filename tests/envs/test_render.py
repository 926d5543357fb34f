"""The 84x84x3 intention image: channels, geometry and the cached static layer."""

from __future__ import annotations

import numpy as np
import pytest

from envs import IntentionRenderer
from envs.render import EGO_BOX_VALUE, EGO_PAST_VALUE, EGO_PLAN_VALUE, OUTSIDE_VALUE


def test_channels_and_geometry() -> None:
    r = IntentionRenderer()
    ego = np.array([50.0, 0.0, 0.0])
    plan = np.stack([np.linspace(52, 75, 30), np.zeros(30)], axis=1)
    past = np.stack([np.linspace(40, 48, 10), np.zeros(10)], axis=1)
    ped = np.array([[60.0, -3.0, 0.0, 0.6, 0.6]])
    paths = np.array([[[60.0, -3.0], [60.0, -1.0], [60.0, 1.0]]])
    img = r.render("S3", ego, exo_boxes=ped, exo_paths=paths, ego_past=past, ego_plan=plan)
    assert img.shape == (84, 84, 3) and img.dtype == np.uint8
    # 0.5 m per pixel, ego at row 63 column 42, heading up:
    # world (x, y) -> (row 63 - 2 (x - 50), col 42 - 2 y)
    assert img[63, 42, 2] == EGO_BOX_VALUE
    assert img[63, 42, 0] == 0  # road under the ego
    assert img[63 - 2 * 20, 42, 2] == EGO_PLAN_VALUE  # 20 m ahead on the plan
    assert img[63 + 2 * 7, 42, 2] == EGO_PAST_VALUE  # 7 m behind on the past path
    assert img[63 - 20, 42 + 6, 1] == 255  # the pedestrian 10 m ahead, 3 m right
    # S3's parked car at (64, 4): 14 m ahead, 4 m left
    assert img[63 - 28, 42 - 8, 0] == 255
    # sidewalk on the right starts at y = -5.25, outside beyond -8.25
    assert img[63, 42 + 13, 0] == 120
    assert img[63, 42 + 20, 0] == OUTSIDE_VALUE


def test_rotated_ego_sees_the_road_ahead() -> None:
    r = IntentionRenderer()
    # S9 after the turn the ego heads -y; the road continues up in the image.
    img = r.render("S9", np.array([18.0, -15.0, -np.pi / 2]))
    assert (img[5:60, 42, 0] == 0).all()
    # Heading -y, the ego's right is -x: 7 m to the right (x = 11) is the corner building,
    # 7 m to the left (x = 25) the far sidewalk of the new road.
    assert img[63, 42 + 14, 0] == 255
    assert img[63, 42 - 14, 0] == 120


def test_static_layer_is_cached(monkeypatch: pytest.MonkeyPatch) -> None:
    """The layout is rasterised once per family, however many images are drawn (counted,
    not timed: the benchmark measures the time)."""
    import envs.render as render_module

    built: list[str] = []
    raster = render_module._StaticRaster

    def counting(family: str, metres_per_px: float) -> object:
        built.append(family)
        return raster(family, metres_per_px)

    monkeypatch.setattr(render_module, "_StaticRaster", counting)
    r = IntentionRenderer()
    r.render("S1", np.array([10.0, 0.0, 0.0]))
    s = r.static("S1")
    r.render("S1", np.array([20.0, 0.0, 0.0]))
    r.render("S1", np.array([30.0, 0.0, 0.0]))
    assert r.static("S1") is s
    assert built == ["S1"]
    r.render("S3", np.array([20.0, 0.0, 0.0]))
    assert built == ["S1", "S3"]


def test_box_corners_equal_the_geometry_module() -> None:
    # The renderer's per-box corners repeat envs.geometry.box_corners' float operations.
    from envs.geometry import box_corners
    from envs.render import _box_corners

    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(-100, 100, (500, 2)), rng.uniform(-10, 10, 500),
                             rng.uniform(0.3, 6.0, (500, 2))])  # fmt: skip
    np.testing.assert_array_equal(_box_corners(boxes), box_corners(boxes))
    # Hand values: a 4 x 2 box at the origin heading +y, front-left corner first.
    square = _box_corners(np.array([[0.0, 0.0, np.pi / 2, 4.0, 2.0]]))[0]
    np.testing.assert_allclose(square, [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
