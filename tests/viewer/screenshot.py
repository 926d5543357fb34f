"""Screenshots of the replay viewer in headless Chromium, for the README's pictures.

    python -m tests.viewer.screenshot EPISODE.mcap --out docs/images/viewer.png \\
        [--step N|ped] [--node K] [--close] [--scene-only] [--width 1280 --height 900]
        [--max-width 1000]

The same machinery as the browser test (``tests/viewer/_cdp.py``): the viewer serves the
file (``viewer.serve``, the app ``hyplan view`` runs), the step and the belief-tree node are
chosen as a click would choose them, and Chromium takes screenshots until two in a row are
the same and the 3D canvas is drawn (or a deadline passes: then it fails, naming why).
``--close`` moves the camera over the ego and the road users within 50 m of it (a top
view of that step's situation); ``--scene-only`` keeps the 3D canvas without the control
panel; ``--step ped`` shows the first step at which a pedestrian is seen. Chromium's notice
that WebGL runs in software (the machines have no GPU) is closed before the shot. The
picture is scaled down to ``--max-width`` and written as an 8-bit PNG.
``make images`` runs it for every picture under ``docs/images/``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from tests.viewer._cdp import Chromium

_CLOSE_NOTICES_JS = """document.querySelectorAll('.mantine-Notification-root, [role=alert]')
  .forEach(e => e.remove())"""
DEADLINE_S = 180.0  # page load + viser's fade-in + the first frames on a loaded machine
SETTLE_S = 2.0  # after the first drawn frame, time for the last messages to arrive


def _drawn(img: np.ndarray, panel_px: int) -> bool:
    """The 3D canvas (left of the control panel, below the top bar) is not uniform."""
    scene = img[150:, : img.shape[1] - panel_px]
    return float(scene.std()) > 10.0


def first_seen_step(source: Path) -> int:
    """The first step of the episode at which a pedestrian is seen (0 if none is)."""
    from hyplan.recording import read_episode

    seen = np.flatnonzero(read_episode(source).steps.ped_visible)
    return int(seen[0]) if seen.size else 0


Camera = tuple[tuple[float, float, float], tuple[float, float, float]]  # position, look_at


def close_view(source: Path, step: int, reach_m: float = 50.0, margin_m: float = 8.0,
               aspect: float = 1.4) -> Camera:
    """Camera ``(position, look_at)`` over the ego and the present road users within
    ``reach_m`` of it at ``step``, nearly top-down as the viewer's own framing."""
    from hyplan.recording import read_episode
    from viewer.scene_view import DEFAULT_FOV_RAD

    st = read_episode(source).steps
    ego = np.array([st.ego["x"][step], st.ego["y"][step]], float)
    pts = [ego]
    for x, y, present in zip(st.exo["x"][step], st.exo["y"][step], st.exo["present"][step],
                             strict=True):
        p = np.array([x, y], float)
        if present and np.isfinite(p).all() and np.hypot(*(p - ego)) <= reach_m:
            pts.append(p)
    lo, hi = np.min(pts, axis=0) - margin_m, np.max(pts, axis=0) + margin_m
    (cx, cy), (w, h) = (lo + hi) / 2, np.maximum(hi - lo, (60.0, 26.0))
    dist = 0.5 * max(h, w / aspect) / np.tan(0.5 * DEFAULT_FOV_RAD)
    return (float(cx), float(cy - 0.05 * dist), float(dist)), (float(cx), float(cy), 0.0)


def take(source: Path, out: Path, step: int | None = None, node: int | None = None,
         close: bool = False, scene_only: bool = False, width: int = 1280, height: int = 900,
         max_width: int = 1000, port: int = 18700) -> Path:
    """Serve ``source``, show ``step`` (default: the middle one) and ``node``, save a PNG."""
    import viewer
    from viewer.app import PANEL_WIDTH_PX

    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    if binary is None:
        raise SystemExit("screenshot: chromium is not installed (apt-get install chromium)")
    app = viewer.serve(source, port=port)
    step = app.n_steps // 2 if step is None else min(step, app.n_steps - 1)
    aspect = (width - PANEL_WIDTH_PX) / height  # the 3D canvas beside the docked panel
    camera = close_view(source, step, aspect=aspect) if close else None
    tmp: Path | None = None
    try:
        app.set_step(step)
        if node is not None:
            app.select_node(node)
        tmp = Path(tempfile.mkdtemp(prefix="hyplan-shot-"))  # Chromium's profile and log
        t0 = time.monotonic()
        with Chromium(binary, tmp / "profile", width, height) as browser:
            browser.navigate(app.url)
            last, drawn_at = None, None
            while True:
                time.sleep(1.0)
                browser.call("Runtime.evaluate", expression=_CLOSE_NOTICES_JS)
                img = browser.screenshot()
                if drawn_at is None and _drawn(img, PANEL_WIDTH_PX):
                    drawn_at = time.monotonic()
                if camera is not None and drawn_at is not None:
                    # Each round: the viewer aims its own framing again if the canvas
                    # changes size (the control panel docking).
                    for client in app.server.get_clients().values():
                        with client.atomic():
                            client.camera.position, client.camera.look_at = camera
                settled = (drawn_at is not None and time.monotonic() - drawn_at > SETTLE_S
                           and last is not None and np.array_equal(img, last))
                if settled:
                    break
                if time.monotonic() - t0 > DEADLINE_S:
                    raise SystemExit(f"screenshot: the page did not settle in {DEADLINE_S:.0f} s"
                                     f" (drawn: {drawn_at is not None})")
                last = img
    finally:
        app.stop()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    if scene_only:
        img = img[:, : img.shape[1] - PANEL_WIDTH_PX]
    if img.shape[1] > max_width:
        scale = max_width / img.shape[1]
        img = cv2.resize(img, (max_width, round(img.shape[0] * scale)),
                         interpolation=cv2.INTER_AREA)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Screenshot of `hyplan view` in headless Chromium.")
    p.add_argument("source", type=Path, help="an episode .mcap file")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--step", help="the step on the timeline, or 'ped', 'ped-8': the first "
                   "with a pedestrian seen, 8 steps before it (default: the middle one)")
    p.add_argument("--node", type=int, help="the belief-tree node to select")
    p.add_argument("--close", action="store_true",
                   help="camera over the ego and the road users near it")
    p.add_argument("--scene-only", action="store_true", help="leave the control panel out")
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=900)
    p.add_argument("--max-width", type=int, default=1000, help="scale the PNG down to this")
    p.add_argument("--port", type=int, default=18700)
    args = p.parse_args(argv)
    if args.step is not None and args.step.startswith("ped"):  # ped, ped-8, ped+2
        step = max(first_seen_step(args.source) + int(args.step[3:] or 0), 0)
    else:
        step = None if args.step is None else int(args.step)
    path = take(args.source, args.out, step, args.node, args.close, args.scene_only,
                args.width, args.height, args.max_width, args.port)
    print(f"{path} ({path.stat().st_size // 1024} KiB)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
