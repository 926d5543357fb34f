"""Rank statistics shared by the calibration report and the acceptance measures."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["rank", "spearman"]


def rank(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 of ``x``, ties given their average rank."""
    x = np.asarray(x, float)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x), dtype=float)
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=r)
    return sums[inv] / counts[inv]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson r of the average ranks)."""
    if len(x) < 3:
        return math.nan
    return float(np.corrcoef(rank(x), rank(y))[0, 1])
