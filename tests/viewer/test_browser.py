"""The viewer in a real browser: headless Chromium connects, draws the scene and the image,
and shows the legend and a tree node's values beside, not over, the scene.

Needs ``/usr/bin/chromium`` (Debian package ``chromium``); skipped with the reason when it
is missing. WebGL runs on SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``)
since the test machines have no GPU. The browser is driven over the DevTools protocol
(``tests/viewer/_cdp.py``): it takes screenshots until the page looks right or a deadline
passes, so a slow, loaded machine only makes the test wait longer. Checks pixel statistics of
known regions: the 3D canvas is not uniform and shows the road and the ego in their colours,
and the GUI panel shows the intention image of the step on the timeline. Then, from the
page's DOM (``Runtime.evaluate``, polled to the same deadline): the control panel is docked
beside the canvas, not over it, the legend lists the tree's marks, and the Belief tree panel
shows the selected node's values, HyPlan's confidence arrays included.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

import viewer
from tests.viewer.conftest import step_image, tree_for
from viewer import geometry as geo
from viewer.app import PANEL_WIDTH_PX, ViewerApp
from viewer.scene_view import EGO_RGB

from ._cdp import Chromium

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WIDTH, HEIGHT = 1280, 1400  # tall: the image and the step panel fit on screen
STEP = 40
NODE = 12  # closed by confidence, evaluated by the critic (phi 0.9)
DEADLINE_S = 120.0  # page load + viser fade-in + first frames on a loaded 2-core machine
POLL_S = 1.0
PANEL_X = WIDTH - PANEL_WIDTH_PX  # the docked control panel's column starts here

# The canvas's box, the control panel's (the Mantine paper holding the "Playback" folder),
# and whether the page shows a panel at three points just inside the canvas's right edge.
_LAYOUT_JS = """(() => {
  const c = document.querySelector('canvas');
  const panel = [...document.querySelectorAll('.mantine-Paper-root')]
    .find(p => p.innerText.includes('Playback'));
  if (!c || !panel) return null;
  const r = c.getBoundingClientRect();
  const covered = [0.25, 0.5, 0.75].map(f => {
    const e = document.elementFromPoint(r.right - 4, r.top + f * r.height);
    return e === null || e.closest('.mantine-Paper-root') !== null;
  });
  return JSON.stringify({canvas_right: r.right, panel_left: panel.getBoundingClientRect().left,
                         covered: covered});
})()"""


@pytest.fixture()
def browser_app(goal_file: Path, free_port: int) -> Iterator[ViewerApp]:
    a = viewer.serve(goal_file, port=free_port)
    a.set_step(STEP)
    a.select_node(NODE)  # what a click on the node does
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


def _expected_texts() -> list[str]:
    """What the page's text must contain: legend rows and node NODE's values."""
    tree = tree_for(STEP, confidence=True)
    return [
        "Legend", "chosen action path", "pruned (gap closed, not expanded)",
        "closed by confidence: L = (1-phi) L_tr + phi U closed the gap",
        "has hidden children: click the node to expand", "ego vehicle",
        f"Node {NODE} of 15 (depth 3)",
        f"L {float(tree['L'][NODE]):.3g}", f"U {float(tree['U'][NODE]):.3g}",
        f"L_tr (hand-made lower bound) {float(tree['L_tr'][NODE]):.3g}",
        "phi (learner's confidence) 0.9",
        f"sd_cal (critic's calibrated std) {float(tree['sd_cal'][NODE]):.3g}",
        "closed_by_confidence (closed by the confidence blend) True",
    ]


def _evaluate(browser: Chromium, expression: str) -> object:
    res = browser.call("Runtime.evaluate", expression=expression, returnByValue=True)
    return res.get("result", {}).get("value")


def _page_text(browser: Chromium) -> str:
    """The page's rendered text, whitespace (table tabs, line breaks) folded to spaces."""
    return " ".join(str(_evaluate(browser, "document.body.innerText") or "").split())


def _layout(browser: Chromium) -> dict[str, object] | None:
    value = _evaluate(browser, _LAYOUT_JS)
    return json.loads(value) if isinstance(value, str) else None


def _layout_ok(layout: dict[str, object] | None) -> bool:
    if layout is None:
        return False
    right, left = layout["canvas_right"], layout["panel_left"]
    return (isinstance(right, int | float) and isinstance(left, int | float)
            and right <= left + 2 and left >= PANEL_X - 40
            and layout["covered"] == [False] * 3)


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
        print(f"screenshot {shot}: {stats} after {n_shots} shots, "
              f"{time.monotonic() - t0:.1f} s")
        assert browser_app.n_clients_seen >= 1, "the page never opened a viser connection"
        assert _ok(stats), f"the page did not draw the scene and the image: {stats} ({shot})"
        # The text and the layout came with the messages drawn above; poll anyway, a
        # loaded machine may still be laying the page out.
        expected = _expected_texts()
        while True:
            text = _page_text(browser)
            missing = [e for e in expected if e not in text]
            layout = _layout(browser)
            if (not missing and _layout_ok(layout)) or time.monotonic() - t0 > DEADLINE_S:
                break
            time.sleep(POLL_S)
    assert not missing, f"the page lacks {missing}; its text: {text[:3000]}"
    assert _layout_ok(layout), f"the control panel covers the canvas: {layout}"
