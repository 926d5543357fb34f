"""The calibration file shipped beside a critic (``hyplan/checkpoints/<name>.crude.json``).

One JSON document of plain data, so it can be read and diffed by hand:

    schema          "hyplan.crude/1"
    code_version    the ``hyplan`` version that fitted it (major.minor checked on load)
    critic          {"name", "sha256"}: the checkpoint file the statistics came from; a
                    calibration fitted on other weights is refused on load
    mc_passes       F, the MC-dropout passes of the statistics
    crude           {"z": sorted normalised errors, "min_sd"}
    confidence      {"v_lo", "v_hi", "q_lo", "q_hi"}: getConfidence on calibrated variances
    raw_confidence  the same mapping fitted on the raw MC-dropout variances (the
                    ``no-calibration`` ablation)
    config          how the samples were collected and fitted (CalibrationConfig)
    report          the held-out figures (ECE before / after, phi's spread, ...)

A missing, truncated or foreign file raises :class:`CalibrationFileError` naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.confidence import VarianceConfidence
from calibration.crude import Crude

__all__ = ["SCHEMA", "Calibration", "CalibrationFileError", "file_sha256", "load_calibration",
           "major_minor", "save_calibration"]  # fmt: skip

SCHEMA = "hyplan.crude/1"

Stats = tuple[np.ndarray, np.ndarray, np.ndarray]
"""``(mean, variance, phi)`` per node."""


_REFIT = "fit it again with `hyplan calibrate`"


class CalibrationFileError(RuntimeError):
    """A calibration file that cannot be used (corrupt, foreign, or for other weights)."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes (the critic checkpoint's identity)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class Calibration:
    """What deployment needs: CRUDE, the two confidence mappings, and where they came from."""

    crude: Crude
    confidence: VarianceConfidence
    raw_confidence: VarianceConfidence
    critic_name: str
    critic_sha256: str
    mc_passes: int = 10
    config: dict[str, Any] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)
    code_version: str = ""

    def calibrated(self, mean: np.ndarray, var: np.ndarray) -> Stats:
        """``(mu~, sigma~^2, phi)`` of raw MC-dropout statistics (``calNavPPO`` +
        ``getConfidence``, Alg. 4)."""
        mu, v = self.crude.calibrate(mean, var)
        return mu, v, self.confidence(v)

    def uncalibrated(self, mean: np.ndarray, var: np.ndarray) -> Stats:
        """``(mu, sigma^2, phi)`` with the raw statistics (the ``no-calibration`` ablation)."""
        mean = np.asarray(mean, np.float64)
        var = np.maximum(np.asarray(var, np.float64), 0.0)
        return mean, var, self.raw_confidence(var)


def _confidence_dict(c: VarianceConfidence) -> dict[str, float]:
    return {"v_lo": c.v_lo, "v_hi": c.v_hi, "q_lo": c.q_lo, "q_hi": c.q_hi}


def save_calibration(path: str | os.PathLike[str], cal: Calibration, code_version: str) -> Path:
    """Write ``cal`` atomically (a crash mid-write leaves the old file); ``code_version``:
    the version of the code that fitted it."""
    doc = {
        "schema": SCHEMA,
        "code_version": str(code_version),
        "critic": {"name": cal.critic_name, "sha256": cal.critic_sha256},
        "mc_passes": int(cal.mc_passes),
        "crude": {"z": [float(x) for x in cal.crude.z], "min_sd": cal.crude.min_sd},
        "confidence": _confidence_dict(cal.confidence),
        "raw_confidence": _confidence_dict(cal.raw_confidence),
        "config": cal.config,
        "report": cal.report,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)
    return path


def major_minor(version: str) -> tuple[str, ...]:
    """``("1", "2")`` of ``"1.2.5+g12"``: the part of a code version that a stored file
    (a calibration file, a shipped checkpoint) must share with the running code. The one
    definition: it lives here, in the lowest package that checks a version, and hyplan's
    checkpoint loaders import it (calibration does not import hyplan)."""
    return tuple(version.split("+")[0].split(".")[:2])


def load_calibration(
    path: str | os.PathLike[str], critic_path: str | os.PathLike[str] | None = None,
    mc_passes: int | None = None, code_version: str | None = None, mapping: str | None = None,
) -> Calibration:  # fmt: skip
    """Read and check a calibration file.

    Args:
        critic_path: the critic checkpoint it must belong to (its SHA-256 is compared).
        mc_passes: the F the deployment will use (must equal the calibration's).
        code_version: the running code's version (its major.minor must match the file's).
        mapping: the getConfidence mapping the deployment expects (must equal the one the
            file was fitted with, ``config["mapping"]``; files without one are "relative").

    Raises:
        FileNotFoundError: no file (the message says how to make one).
        CalibrationFileError: not JSON, another schema, another code major.minor version,
            another critic's weights, another F or another confidence mapping; the message
            names the difference.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no calibration file {path}; fit one with `hyplan calibrate`")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CalibrationFileError(f"{path} is not a readable calibration file ({e}): "
                                   f"{_REFIT}") from e  # fmt: skip
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise CalibrationFileError(f"{path}: schema {got!r}, expected {SCHEMA!r}: {_REFIT}")
    running = code_version
    if running is not None and major_minor(str(doc.get("code_version", ""))) != major_minor(
        running
    ):
        raise CalibrationFileError(
            f"{path}: fitted by hyplan {doc.get('code_version')}, running {running}: {_REFIT}"
        )
    try:
        crude = Crude(np.asarray(doc["crude"]["z"], np.float64), float(doc["crude"]["min_sd"]))
        conf = VarianceConfidence(**doc["confidence"])
        raw = VarianceConfidence(**doc["raw_confidence"])
        critic = doc["critic"]
        cal = Calibration(crude, conf, raw, str(critic["name"]), str(critic["sha256"]),
                          int(doc["mc_passes"]), dict(doc.get("config", {})),
                          dict(doc.get("report", {})), str(doc["code_version"]))  # fmt: skip
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationFileError(f"{path}: malformed calibration file ({e}): {_REFIT}") from e
    if critic_path is not None:
        sha = file_sha256(critic_path)
        if sha != cal.critic_sha256:
            raise CalibrationFileError(
                f"{path} was fitted on critic {cal.critic_name} with sha256 "
                f"{cal.critic_sha256[:12]}..., but {critic_path} has {sha[:12]}...: "
                "recalibrate with `hyplan calibrate`"
            )
    if mc_passes is not None and int(mc_passes) != cal.mc_passes:
        raise CalibrationFileError(
            f"{path}: calibrated with F = {cal.mc_passes} passes, deployment uses {mc_passes}"
        )
    fitted = cal.config.get("mapping", "relative")
    if mapping is not None and fitted != mapping:
        raise CalibrationFileError(
            f"{path} was fitted with the {fitted!r} confidence mapping, not {mapping!r}"
        )
    return cal
