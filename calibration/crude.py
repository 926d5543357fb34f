"""CRUDE: calibrating regression uncertainty distributions empirically (Zelikman et al. 2020).

HyPlan's use (paper Sec. III-B end, Alg. 4 ``calNavPPO``; REFERENCE.md section 6): on the
calibration split the critic's ``F`` MC-dropout passes give a mean ``mu_i`` and a standard
deviation ``sigma_i`` per decision, and the realised GAE target ``y_i`` is known afterwards.
CRUDE keeps the empirical distribution of the *normalised* errors

    z_i = (y_i - mu_i) / sigma_i            (divided by the deviation, not the variance:
                                             the reference code's bug, REFERENCE.md 8)

and at deployment reads a prediction ``(mu, sigma)`` as the distribution ``mu + sigma Z``
with ``Z`` drawn from those ``z_i``:

* quantile ``p``: ``mu + sigma z_(p)`` (the empirical ``p``-quantile of ``z``);
* calibrated mean ``mu~ = mu + sigma mean(z)`` and variance ``sigma~^2 = sigma^2 var(z)``.

So CRUDE corrects a critic that is biased in proportion to its own spread (``mean(z) != 0``)
and one whose spread is too narrow or too wide overall (``var(z) != 1``); it cannot make a
spread that does not rank the errors rank them (a constant rescaling keeps the order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Crude", "fit_crude", "normalised_errors"]

MIN_SD = 1e-6
"""Deviation floor [value units]: a decision whose F passes agree to this is not divided by 0."""


def normalised_errors(
    mu: np.ndarray, sd: np.ndarray, y: np.ndarray, min_sd: float = MIN_SD
) -> np.ndarray:
    """``z = (y - mu) / max(sd, min_sd)`` for ``[n]`` arrays; ValueError on NaN or shapes."""
    mu, sd, y = (np.asarray(a, np.float64).reshape(-1) for a in (mu, sd, y))
    if not (mu.shape == sd.shape == y.shape):
        raise ValueError(f"mu {mu.shape}, sd {sd.shape} and y {y.shape} must have one length")
    bad = ~(np.isfinite(mu) & np.isfinite(sd) & np.isfinite(y))
    if bad.any():
        raise ValueError(f"{int(bad.sum())} of {mu.size} calibration samples are not finite")
    if (sd < 0).any():
        raise ValueError("a standard deviation is negative")
    return (y - mu) / np.maximum(sd, min_sd)


@dataclass(frozen=True)
class Crude:
    """The fitted empirical distribution of normalised errors.

    Attributes:
        z: ``[n]`` sorted normalised errors of the calibration samples.
        min_sd: the deviation floor used when fitting (and when applying).
    """

    z: np.ndarray
    min_sd: float = MIN_SD

    def __post_init__(self) -> None:
        z = np.asarray(self.z, np.float64).reshape(-1)
        if z.size < 2 or not np.isfinite(z).all():
            raise ValueError("CRUDE needs at least two finite normalised errors")
        object.__setattr__(self, "z", np.sort(z))

    @property
    def z_mean(self) -> float:
        """``mean(z)``: the bias in units of the critic's own deviation."""
        return float(self.z.mean())

    @property
    def z_var(self) -> float:
        """``var(z)``: how much wider (> 1) the errors are than the deviation says."""
        return float(self.z.var())

    def calibrate(self, mu: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated ``(mean, variance)`` of raw MC-dropout ``(mean, variance)`` (any shape).

        ``mu~ = mu + sigma mean(z)``, ``sigma~^2 = sigma^2 var(z)`` with ``sigma`` floored at
        ``min_sd`` as in the fit; non-finite inputs stay non-finite.
        """
        mu = np.asarray(mu, np.float64)
        sd = np.maximum(np.sqrt(np.maximum(np.asarray(var, np.float64), 0.0)), self.min_sd)
        return mu + sd * self.z_mean, sd * sd * self.z_var

    def quantile(self, mu: np.ndarray, sd: np.ndarray, p: float | np.ndarray) -> np.ndarray:
        """The calibrated ``p``-quantile ``mu + sigma z_(p)`` (numpy's linear quantile)."""
        zq = np.quantile(self.z, p)
        return np.asarray(mu, np.float64) + np.maximum(np.asarray(sd, np.float64),
                                                       self.min_sd) * zq  # fmt: skip

    def cdf(self, mu: np.ndarray, sd: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``P(Y <= y)`` under the calibrated distribution: the fraction of ``z_i <= z``."""
        z = (np.asarray(y, np.float64) - np.asarray(mu, np.float64)) / np.maximum(
            np.asarray(sd, np.float64), self.min_sd
        )
        return np.searchsorted(self.z, z, side="right") / self.z.size


def fit_crude(
    mu: np.ndarray, sd: np.ndarray, y: np.ndarray, min_sd: float = MIN_SD
) -> Crude:
    """CRUDE's fit: the sorted normalised errors of calibration samples ``[n]``."""
    return Crude(normalised_errors(mu, sd, y, min_sd), float(min_sd))
