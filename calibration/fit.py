"""Calibration samples from episodes, the held-out evaluation and the fit (Alg. 3's end).

:func:`samples_from_rows` turns recorded episodes (the rows ``hyplan calibrate`` collects:
per decision the mean / deviation of the critic's F MC-dropout passes and the realised
discounted returns) into samples ``(mu, sigma, y)``, ``y`` the GAE (lambda-return) target
with ``V = mu`` (:mod:`calibration.targets`). :func:`fit_and_report` splits the scenes into
a fit half and a held-out half (alternate scenes of each family), fits CRUDE and the
confidence mapping on the fit half, measures the held-out ECE before and after CRUDE, phi's
spread and how much of it the value level alone explains; then fits the calibration that
is shipped on all samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.confidence import MAPPINGS, fit_confidence, relative_confidence
from calibration.crude import Crude, fit_crude
from calibration.reliability import (
    LEVELS,
    draw_reliability,
    expected_calibration_error,
    observed_fractions,
)
from calibration.stats import share_explained_by_bins, spearman
from calibration.store import Calibration
from calibration.targets import lambda_returns, rewards_from_returns

__all__ = ["CriticIdentity", "FitConfig", "Samples", "fit_and_report", "holdout_mask",
           "samples_from_rows"]  # fmt: skip


@dataclass(frozen=True)
class FitConfig:
    """How the confidence mapping is fitted (:mod:`calibration.confidence`).

    Attributes:
        mapping: ``"relative"`` (default) or ``"minmax"`` (the reference's).
        q_lo, q_hi: the ``"minmax"`` mapping's variance quantiles at phi = 1 and phi = 0.
    """

    mapping: str = "relative"
    q_lo: float = 0.0
    q_hi: float = 1.0

    def __post_init__(self) -> None:
        if self.mapping not in MAPPINGS:
            raise ValueError(f"unknown mapping {self.mapping!r}; allowed: {', '.join(MAPPINGS)}")


@dataclass(frozen=True)
class Samples:
    """Per-decision calibration samples ``[n]``."""

    scene_id: np.ndarray  # str
    family: np.ndarray  # str
    mu: np.ndarray
    sd: np.ndarray
    y: np.ndarray
    crash: np.ndarray  # bool, the decision's episode crashed

    def select(self, mask: np.ndarray) -> Samples:
        return Samples(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    def __len__(self) -> int:
        return int(self.mu.size)


def samples_from_rows(rows: Sequence[dict[str, Any]], gamma: float, lam: float) -> Samples:
    """One sample per decision: ``(mu, sigma)`` of the F passes and the lambda-return ``y``
    with ``V = mu`` and the rewards recovered from the rows' discounted returns."""
    cols: dict[str, list[Any]] = {k: [] for k in ("scene_id", "family", "mu", "sd", "y", "crash")}
    for r in rows:
        mu = np.asarray(r["mc_mean"], np.float64)
        sd = np.asarray(r["mc_std"], np.float64)
        g = np.asarray(r["returns"], np.float64)
        if mu.size != g.size or sd.size != g.size:
            raise ValueError(f"{r['scene_id']}: {mu.size} MC statistics for {g.size} decisions")
        y = lambda_returns(rewards_from_returns(g, gamma), mu, gamma, lam)
        n = g.size
        cols["scene_id"] += [r["scene_id"]] * n
        cols["family"] += [r["family"]] * n
        cols["mu"].append(mu)
        cols["sd"].append(sd)
        cols["y"].append(y)
        cols["crash"] += [bool(r["crash"])] * n
    cat = {k: (np.concatenate(v) if k in ("mu", "sd", "y") and v else np.asarray(v))
           for k, v in cols.items()}  # fmt: skip
    return Samples(cat["scene_id"], cat["family"], cat["mu"], cat["sd"], cat["y"],
                   cat["crash"].astype(bool))  # fmt: skip


def holdout_mask(scene_ids: np.ndarray) -> np.ndarray:
    """``[n]`` True for the held-out half: every second scene (sorted ids) of each family."""
    ids = np.asarray(scene_ids)
    held = np.zeros(ids.size, bool)
    fams = np.array([s.split("/")[0] for s in ids])
    for f in np.unique(fams):
        uniq = sorted(set(ids[fams == f]))
        out = set(uniq[1::2])
        held |= (fams == f) & np.isin(ids, list(out))
    return held


@dataclass(frozen=True)
class CriticIdentity:
    """Which critic the samples came from: name, checkpoint SHA-256, F passes, and the
    collection settings (stored in the calibration file)."""

    name: str
    sha256: str
    mc_passes: int = 10
    settings: dict[str, Any] = field(default_factory=dict)


def _calibration(s: Samples, crude: Crude, config: FitConfig, critic: CriticIdentity,
                 report: dict[str, Any]) -> Calibration:  # fmt: skip
    if config.mapping == "relative":
        conf = raw = relative_confidence(float(np.var(s.y)))
    else:
        _, cal_var = crude.calibrate(s.mu, s.sd**2)
        conf = fit_confidence(cal_var, config.q_lo, config.q_hi)
        raw = fit_confidence(s.sd**2, config.q_lo, config.q_hi)
    settings = {**critic.settings, **asdict(config)}
    return Calibration(crude, conf, raw, critic.name, critic.sha256, critic.mc_passes,
                       settings, report)  # fmt: skip


def fit_and_report(
    samples: Samples, config: FitConfig, critic: CriticIdentity,
    png_path: str | Path | None = None,
) -> tuple[Calibration, dict[str, Any]]:  # fmt: skip
    """Held-out evaluation on half the scenes, then the calibration fitted on all of them.

    Returns ``(calibration fitted on all samples, report)``; the report holds the held-out
    ECE before / after CRUDE, mean(z) and var(z), phi's quantiles over the held-out decisions
    and the share of phi's variance the value level explains, and r(mu, y).
    """
    held = holdout_mask(samples.scene_id)
    fit_s, test_s = samples.select(~held), samples.select(held)
    if len(fit_s) < 2 or len(test_s) < 2:
        raise ValueError(f"too few samples to fit and hold out ({len(fit_s)}, {len(test_s)})")
    crude_half = fit_crude(fit_s.mu, fit_s.sd, fit_s.y)
    half = _calibration(fit_s, crude_half, config, critic, {})
    before = observed_fractions(test_s.mu, test_s.sd, test_s.y)
    after = observed_fractions(test_s.mu, test_s.sd, test_s.y, crude_half)
    _, _, phi = half.calibrated(test_s.mu, test_s.sd**2)
    _, _, phi_raw = half.uncalibrated(test_s.mu, test_s.sd**2)
    err = np.abs(test_s.mu - test_s.y)
    report: dict[str, Any] = {
        "n_samples": len(samples), "n_fit": len(fit_s), "n_heldout": len(test_s),
        "n_scenes": int(np.unique(samples.scene_id).size),
        "ece_before": expected_calibration_error(before),
        "ece_after": expected_calibration_error(after),
        "observed_before": before.tolist(), "observed_after": after.tolist(),
        "levels": LEVELS.tolist(),
        "z_mean_fit": crude_half.z_mean, "z_var_fit": crude_half.z_var,
        "pearson_mu_y": float(np.corrcoef(samples.mu, samples.y)[0, 1]),
        "phi_quantiles_heldout": dict(zip(("q05", "q25", "q50", "q75", "q95"),
                                          np.quantile(phi, [.05, .25, .5, .75, .95]).tolist())),
        "phi_mean_heldout": float(phi.mean()),
        "phi_raw_mean_heldout": float(phi_raw.mean()),
        "phi_explained_by_mu_deciles": share_explained_by_bins(phi, test_s.mu),
        "spearman_phi_err_heldout": spearman(phi, err),
        "phi_mean_crash_episodes": float(phi[test_s.crash].mean()) if test_s.crash.any()
        else math.nan,
        "phi_mean_other_episodes": float(phi[~test_s.crash].mean()),
    }  # fmt: skip
    crude_all = fit_crude(samples.mu, samples.sd, samples.y)
    report.update(z_mean=crude_all.z_mean, z_var=crude_all.z_var)
    cal = _calibration(samples, crude_all, config, critic, report)
    if png_path is not None:
        draw_reliability({"raw MC dropout (Gaussian)": before, "CRUDE": after}, png_path,
                         title=f"{critic.name}: held-out calibration decisions "
                               f"(n = {len(test_s)})")  # fmt: skip
    return cal, report


