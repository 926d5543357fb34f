"""Rank and binning statistics shared by the calibration report and the acceptance measures."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["quantile_bins", "rank", "share_explained_by_bins", "spearman"]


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


def quantile_bins(x: np.ndarray, bins: int = 10) -> np.ndarray:
    """``[n]`` the bin ``0 .. bins - 1`` of each ``x`` among ``bins`` quantile bins of ``x``
    (the edges are ``x``'s quantiles; the maximum falls in the last bin)."""
    x = np.asarray(x, float)
    if x.size == 0:
        return np.zeros(0, np.int64)
    edges = np.quantile(x, np.linspace(0.0, 1.0, bins + 1))
    return np.clip(np.searchsorted(edges, x, side="right") - 1, 0, bins - 1)


def share_explained_by_bins(y: np.ndarray, x: np.ndarray, bins: int = 10) -> float:
    """The share of ``y``'s variance that the quantile bins of ``x`` explain (between-bin
    variance over the total); NaN with fewer than ``bins`` samples or a constant ``y``."""
    y = np.asarray(y, float)
    if y.size < bins or y.var() == 0:
        return math.nan
    which = quantile_bins(x, bins)
    means = np.array([y[which == b].mean() if (which == b).any() else 0.0 for b in range(bins)])
    return float(np.mean((means[which] - y.mean()) ** 2) / y.var())
