"""``getConfidence``: the learner's confidence ``phi in [0, 1]`` from a calibrated variance.

The paper (Sec. III-C) uses "the inverse of" the calibrated variance as the confidence in
``[0, 1]``; both mappings here are a decreasing line in the variance, clipped,

    phi(s2) = clip((v_hi - s2) / (v_hi - v_lo), 0, 1),

with constants from the calibration data, not hand-picked:

* ``"relative"`` (default): ``v_lo = 0``, ``v_hi = Var(y)``, the variance of the
  calibration targets. ``phi = 1 - s2 / Var(y)`` is the share of the value's spread over
  the benchmark that the critic's calibrated uncertainty rules out (a prediction as
  uncertain as knowing nothing gets 0). A narrower spread gives a higher phi, so a critic
  whose raw MC-dropout spread is too narrow is over-confident without CRUDE: the
  ``no-calibration`` ablation applies the same constants to the raw variance.
* ``"minmax"``: the reference code's (REFERENCE.md 3): ``v_lo, v_hi`` the ``q_lo`` and
  ``q_hi`` quantiles (default the minimum and maximum) of the variances it is applied to.
  Min-max scaling is blind to CRUDE's constant rescaling of the variance, so under it
  calibration changes only the mean.

phi reaches the search with the upper bound (:class:`planners.model.UpperBound`); the
search does the rest of vertical pruning (the blend, the closed nodes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MAPPINGS", "VarianceConfidence", "fit_confidence", "relative_confidence"]


@dataclass(frozen=True)
class VarianceConfidence:
    """``phi = clip((v_hi - s2) / (v_hi - v_lo), 0, 1)`` (module docstring).

    Attributes:
        v_lo: the variance given full confidence (phi = 1) and below.
        v_hi: the variance given no confidence (phi = 0) and above (> v_lo).
        q_lo, q_hi: the quantiles of the calibration variances they came from (NaN for
            the ``"relative"`` mapping).
    """

    v_lo: float
    v_hi: float
    q_lo: float = 0.0
    q_hi: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.v_lo) and np.isfinite(self.v_hi) and self.v_hi > self.v_lo):
            raise ValueError(f"need finite v_lo < v_hi, got {self.v_lo}, {self.v_hi}")

    def __call__(self, var: np.ndarray) -> np.ndarray:
        """``phi`` per variance (any shape); a NaN variance gets phi = 0 (no confidence)."""
        v = np.asarray(var, np.float64)
        phi = np.clip((self.v_hi - v) / (self.v_hi - self.v_lo), 0.0, 1.0)
        return np.where(np.isfinite(v), phi, 0.0)


MAPPINGS = ("relative", "minmax")


def relative_confidence(target_var: float) -> VarianceConfidence:
    """``phi = clip(1 - s2 / target_var, 0, 1)`` (the ``"relative"`` mapping)."""
    if not (np.isfinite(target_var) and target_var > 0):
        raise ValueError(f"the calibration targets have no spread (variance {target_var})")
    return VarianceConfidence(0.0, float(target_var), math.nan, math.nan)


def fit_confidence(var: np.ndarray, q_lo: float = 0.0, q_hi: float = 1.0) -> VarianceConfidence:
    """The ``"minmax"`` mapping: its ends are the ``q_lo`` / ``q_hi`` quantiles of ``var``."""
    v = np.asarray(var, np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size < 2:
        raise ValueError("fit_confidence needs at least two finite variances")
    if not 0.0 <= q_lo < q_hi <= 1.0:
        raise ValueError(f"need 0 <= q_lo < q_hi <= 1, got {q_lo}, {q_hi}")
    lo, hi = np.quantile(v, [q_lo, q_hi])
    if not hi > lo:
        raise ValueError(f"the calibration variances have no spread ({lo} .. {hi})")
    return VarianceConfidence(float(lo), float(hi), float(q_lo), float(q_hi))
