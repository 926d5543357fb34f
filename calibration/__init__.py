"""CRUDE calibration of the NavPPO critic and HyPlan's confidence (paper Sec. III-B, III-C).

``hyplan calibrate`` collects the critic's MC-dropout statistics on the calibration split
(:mod:`hyplan.calibrate`), fits CRUDE (:mod:`calibration.crude`) and the confidence
mapping ``getConfidence`` (:mod:`calibration.confidence`), measures the reliability before
and after (:mod:`calibration.reliability`) and stores the result beside the critic's
checkpoint (:mod:`calibration.store`); HyPlan's deployment planner reads it back.
"""

from calibration.confidence import VarianceConfidence, fit_confidence
from calibration.crude import Crude, fit_crude, normalised_errors
from calibration.reliability import expected_calibration_error, observed_fractions
from calibration.store import (
    Calibration,
    CalibrationFileError,
    load_calibration,
    save_calibration,
)
from calibration.targets import lambda_returns, rewards_from_returns

__all__ = [
    "Calibration",
    "CalibrationFileError",
    "Crude",
    "VarianceConfidence",
    "expected_calibration_error",
    "fit_confidence",
    "fit_crude",
    "lambda_returns",
    "load_calibration",
    "normalised_errors",
    "observed_fractions",
    "rewards_from_returns",
    "save_calibration",
]
