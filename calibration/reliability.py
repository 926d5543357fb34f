"""How well a predictive distribution is calibrated: reliability curves, ECE, the diagram.

For a regression the reliability curve (Kuleshov et al. 2018, the measure CRUDE reports)
compares, at levels ``p``, the predicted ``p``-quantile with what happened: the fraction of
held-out samples whose target lies below it should be ``p``. The expected calibration
error is the mean ``|observed - p|`` over the levels. Before CRUDE the MC-dropout passes are
read as a Gaussian ``N(mu, sigma^2)``; after it, as ``mu + sigma Z`` with CRUDE's ``Z``.
"""

from __future__ import annotations

from pathlib import Path
from statistics import NormalDist

import cv2
import numpy as np

from calibration.crude import MIN_SD, Crude

__all__ = ["LEVELS", "draw_reliability", "expected_calibration_error", "observed_fractions"]

LEVELS = np.round(np.arange(0.05, 0.96, 0.05), 2)
"""The quantile levels of the curves: 0.05, 0.10, ..., 0.95."""


def observed_fractions(
    mu: np.ndarray, sd: np.ndarray, y: np.ndarray, crude: Crude | None = None,
    levels: np.ndarray = LEVELS,
) -> np.ndarray:  # fmt: skip
    """``[L]`` the fraction of samples with ``y <= q_p`` per level ``p``.

    ``q_p`` is the Gaussian quantile ``mu + sigma Phi^-1(p)`` without ``crude``, the CRUDE
    quantile ``mu + sigma z_(p)`` with it.
    """
    mu, sd, y = (np.asarray(a, np.float64).reshape(-1) for a in (mu, sd, y))
    sd = np.maximum(sd, MIN_SD if crude is None else crude.min_sd)
    out = np.empty(len(levels))
    for i, p in enumerate(levels):
        if crude is None:
            q = mu + sd * NormalDist().inv_cdf(float(p))
        else:
            q = crude.quantile(mu, sd, float(p))
        out[i] = float(np.mean(y <= q))
    return out


def expected_calibration_error(observed: np.ndarray, levels: np.ndarray = LEVELS) -> float:
    """``mean |observed_p - p|`` over the levels."""
    return float(np.mean(np.abs(np.asarray(observed) - np.asarray(levels))))


def draw_reliability(
    curves: dict[str, np.ndarray], out_path: str | Path, title: str = "reliability",
    levels: np.ndarray = LEVELS, size: int = 480,
) -> Path:  # fmt: skip
    """A reliability diagram (predicted level vs observed fraction, the diagonal = perfect)
    of named curves, drawn with OpenCV to a PNG; the legend gives each curve's ECE."""
    colours = [(200, 80, 30), (30, 140, 30), (30, 30, 200), (150, 30, 150)]
    img = np.full((size, size, 3), 255, np.uint8)
    m = 50
    span = size - 2 * m

    def px(p: float, f: float) -> tuple[int, int]:
        return int(m + p * span), int(size - m - f * span)

    cv2.rectangle(img, px(0, 0), px(1, 1), (0, 0, 0), 1)
    for t in np.linspace(0, 1, 6):
        cv2.putText(img, f"{t:.1f}", (px(t, 0)[0] - 10, size - m + 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)  # fmt: skip
        cv2.putText(img, f"{t:.1f}", (m - 32, px(0, t)[1] + 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)  # fmt: skip
    cv2.line(img, px(0, 0), px(1, 1), (160, 160, 160), 1, cv2.LINE_AA)
    for i, (name, obs) in enumerate(curves.items()):
        col = colours[i % len(colours)]
        pts = np.array([px(p, f) for p, f in zip(levels, obs)], np.int32)
        cv2.polylines(img, [pts], False, col, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, tuple(int(v) for v in p), 3, col, -1)
        ece = expected_calibration_error(obs, levels)
        cv2.putText(img, f"{name}: ECE {ece:.3f}", (m + 8, m + 18 + 18 * i),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, title, (m, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "predicted quantile level p", (size // 2 - 90, size - 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, "observed P(y <= q_p)", (4, m - 8),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    return out
