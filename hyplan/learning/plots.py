"""Training curves of a run folder: ``log.jsonl`` read back and drawn to ``curves.png``.

Three panels over episodes (moving averages): the return; the crash, near-miss and goal
rates; the total loss. Drawn with OpenCV, so no plotting library is needed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_curves", "read_log"]


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """The episode records of a ``log.jsonl`` (a torn last line is skipped)."""
    out: list[dict[str, Any]] = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if x.size == 0:
        return x
    w = max(1, min(window, x.size))
    c = np.cumsum(np.insert(x.astype(np.float64), 0, 0.0))
    head = c[1:w] / np.arange(1, w)
    return np.concatenate([head, (c[w:] - c[:-w]) / w])


def plot_curves(log_path: str | Path, out_path: str | Path, window: int = 100) -> Path:
    """Draw the training curves (return, crash / goal rate, loss) to a PNG with OpenCV.

    Three panels over episodes: the moving average of the return; the moving crash,
    near-miss and goal rates; the moving total loss. No plotting library is needed.
    """
    import cv2

    rows = read_log(log_path)
    ret = np.array([r["ret"] for r in rows], np.float64)
    crash = np.array([r["crash"] for r in rows], np.float64)
    goal = np.array([r["goal"] for r in rows], np.float64)
    near = np.array([r["near_miss"] for r in rows], np.float64)
    loss = np.array(
        [sum(v for k, v in r["losses"].items() if k.startswith("loss_")) if r["losses"]
         else np.nan for r in rows], np.float64,
    )  # fmt: skip
    panels = [
        ("return (moving avg)", [(_moving_average(ret, window), (200, 80, 20))]),
        (
            "rates: crash (red), near miss (orange), goal (green)",
            [
                (_moving_average(crash, window), (30, 30, 220)),
                (_moving_average(near, window), (0, 150, 255)),
                (_moving_average(goal, window), (40, 160, 40)),
            ],
        ),
        (
            "total loss (moving avg)",
            [(_moving_average(np.nan_to_num(loss), window), (120, 60, 120))],
        ),
    ]
    w, h, pad = 900, 260, 50
    img = np.full((h * len(panels), w, 3), 255, np.uint8)
    n = max(len(rows), 2)
    for p, (title, series) in enumerate(panels):
        y0 = p * h
        vals = np.concatenate([s for s, _ in series]) if series and len(rows) else np.zeros(1)
        lo, hi = float(np.min(vals)), float(np.max(vals))
        if p == 1:
            lo, hi = 0.0, 1.0
        if hi - lo < 1e-9:
            hi = lo + 1.0
        cv2.rectangle(img, (pad, y0 + 30), (w - 20, y0 + h - 30), (0, 0, 0), 1)
        cv2.putText(img, title, (pad, y0 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        for v, y in ((hi, y0 + 30), (lo, y0 + h - 30)):
            cv2.putText(img, f"{v:.3g}", (2, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        cv2.putText(img, f"episodes: {len(rows)}", (w - 170, y0 + h - 10),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)  # fmt: skip
        for s, colour in series:
            if s.size < 2:
                continue
            xs = pad + (np.arange(s.size) / (n - 1)) * (w - 20 - pad)
            ys = y0 + h - 30 - (s - lo) / (hi - lo) * (h - 60)
            pts = np.stack([xs, ys], 1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, colour, 2)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    return out
