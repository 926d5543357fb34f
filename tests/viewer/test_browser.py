"""The viewer in a real browser: headless Chromium connects, draws the scene and the image.

Needs ``/usr/bin/chromium`` (Debian package ``chromium``); skipped with the reason when it
is missing. WebGL runs on SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``)
since the test machines have no GPU. Checks pixel statistics of known regions of the
screenshot: the 3D canvas is not uniform and shows the road and the ego in their colours,
and the GUI panel shows the intention image of the step on the timeline.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

import viewer
from tests.viewer.conftest import step_image
from viewer import geometry as geo
from viewer.app import _EGO_RGB, ViewerApp

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WIDTH, HEIGHT = 1280, 1400  # tall: the whole control panel, image included, fits on screen
STEP = 40
# Virtual time lets the page settle without wall-clock waits; too little catches viser's
# fade-in, so a second try gets more.
BUDGETS_MS = (5000, 8000, 12000)
PANEL_X = 940  # viser's control panel sits right of this column at 1280 px wide


@pytest.fixture()
def browser_app(goal_file: Path, free_port: int) -> Iterator[ViewerApp]:
    a = viewer.serve(goal_file, port=free_port)
    a.set_step(STEP)
    yield a
    a.stop()


def _screenshot(url: str, out: Path, budget_ms: int) -> np.ndarray | None:
    profile = out.parent / f"profile-{budget_ms}"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
           "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--no-first-run", "--disable-quic", f"--user-data-dir={profile}",
           f"--window-size={WIDTH},{HEIGHT}", f"--virtual-time-budget={budget_ms}",
           f"--screenshot={out}", url]
    subprocess.run(cmd, capture_output=True, timeout=60, check=False)
    img = cv2.imread(str(out))
    return None if img is None else img[:, :, ::-1]


def _count_near(region: np.ndarray, rgb: tuple[int, int, int], tol: int) -> int:
    return int((np.abs(region.astype(int) - rgb).max(axis=-1) <= tol).sum())


def _looks_right(img: np.ndarray, image_rgb: tuple[int, int, int]) -> dict[str, float]:
    scene = img[150:, :PANEL_X]  # below the software-WebGL notice, left of the panel
    panel = img[:, PANEL_X:]
    road_rgb = geo.KIND_STYLE["ROAD"][0]
    return {
        "scene_std": float(scene.std()),
        "road_px": _count_near(scene, road_rgb, 14),
        "ego_px": _count_near(scene, _EGO_RGB, 20),
        "image_px": _count_near(panel, image_rgb, 8),
        "panel_white_px": _count_near(panel[:60], (255, 255, 255), 3),
    }


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed "
                    "(apt-get install -y chromium)")
def test_browser_draws_scene_and_image(browser_app: ViewerApp, tmp_path: Path) -> None:
    t0 = time.monotonic()
    image_rgb = tuple(int(c) for c in step_image(STEP)[0, 0])
    stats: dict[str, float] = {}
    ok = False
    for budget in BUDGETS_MS:
        shot = tmp_path / f"viewer-{budget}.png"
        img = _screenshot(browser_app.url, shot, budget)
        assert img is not None, f"chromium wrote no screenshot to {shot}"
        assert img.shape[:2] == (HEIGHT, WIDTH)
        stats = _looks_right(img, image_rgb)  # type: ignore[arg-type]
        ok = (stats["scene_std"] > 10 and stats["road_px"] > 2000 and stats["ego_px"] > 20
              and stats["image_px"] > 20000 and stats["panel_white_px"] > 5000)
        if ok:
            break
    print(f"screenshot {shot}: {stats} in {time.monotonic() - t0:.1f} s")
    assert browser_app.n_clients_seen >= 1, "the page never opened a viser connection"
    assert ok, f"the page did not draw the scene and the image: {stats} ({shot})"
