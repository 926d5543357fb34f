"""The viewer in a real browser: headless Chromium connects, draws the scene and the image.

Needs ``/usr/bin/chromium`` (Debian package ``chromium``); skipped with the reason when it
is missing. WebGL runs on SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``)
since the test machines have no GPU. The browser is driven over the DevTools protocol
(``tests/viewer/_cdp.py``): it takes screenshots until the page looks right or a deadline
passes, so a slow, loaded machine only makes the test wait longer. Checks pixel statistics of
known regions: the 3D canvas is not uniform and shows the road and the ego in their colours,
and the GUI panel shows the intention image of the step on the timeline.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

import viewer
from tests.viewer.conftest import step_image
from viewer import geometry as geo
from viewer.app import ViewerApp
from viewer.scene_view import EGO_RGB

from ._cdp import Chromium

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WIDTH, HEIGHT = 1280, 1400  # tall: the whole control panel, image included, fits on screen
STEP = 40
DEADLINE_S = 120.0  # page load + viser fade-in + first frames on a loaded 2-core machine
POLL_S = 1.0
PANEL_X = 940  # viser's control panel sits right of this column at 1280 px wide


@pytest.fixture()
def browser_app(goal_file: Path, free_port: int) -> Iterator[ViewerApp]:
    a = viewer.serve(goal_file, port=free_port)
    a.set_step(STEP)
    yield a
    a.stop()


def _count_near(region: np.ndarray, rgb: tuple[int, int, int], tol: int) -> int:
    return int((np.abs(region.astype(int) - rgb).max(axis=-1) <= tol).sum())


def _looks_right(img: np.ndarray, image_rgb: tuple[int, int, int]) -> dict[str, float]:
    scene = img[150:, :PANEL_X]  # below the software-WebGL notice, left of the panel
    panel = img[:, PANEL_X:]
    road_rgb = geo.KIND_STYLE["ROAD"][0]
    return {
        "scene_std": float(scene.std()),
        "road_px": _count_near(scene, road_rgb, 14),
        "ego_px": _count_near(scene, EGO_RGB, 20),
        "image_px": _count_near(panel, image_rgb, 8),
        "panel_white_px": _count_near(panel[:60], (255, 255, 255), 3),
    }


def _ok(stats: dict[str, float]) -> bool:
    return (stats["scene_std"] > 10 and stats["road_px"] > 2000 and stats["ego_px"] > 20
            and stats["image_px"] > 20000 and stats["panel_white_px"] > 5000)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed "
                    "(apt-get install -y chromium)")
def test_browser_draws_scene_and_image(browser_app: ViewerApp, tmp_path: Path) -> None:
    t0 = time.monotonic()
    image_rgb = tuple(int(c) for c in step_image(STEP)[0, 0])
    stats: dict[str, float] = {}
    shot = tmp_path / "viewer.png"
    n_shots = 0
    with Chromium(CHROMIUM, tmp_path / "profile", WIDTH, HEIGHT) as browser:  # type: ignore[arg-type]
        browser.navigate(browser_app.url)
        while time.monotonic() - t0 < DEADLINE_S:
            time.sleep(POLL_S)
            img = browser.screenshot()
            n_shots += 1
            assert img.shape[:2] == (HEIGHT, WIDTH)
            stats = _looks_right(img, image_rgb)  # type: ignore[arg-type]
            if _ok(stats):
                break
        cv2.imwrite(str(shot), img[:, :, ::-1])
    print(f"screenshot {shot}: {stats} after {n_shots} shots, {time.monotonic() - t0:.1f} s")
    assert browser_app.n_clients_seen >= 1, "the page never opened a viser connection"
    assert _ok(stats), f"the page did not draw the scene and the image: {stats} ({shot})"
