"""CRUDE, the confidence mapping, the GAE targets, the reliability measures and the file,
checked against hand computations and closed forms."""

from __future__ import annotations

import json
from statistics import NormalDist

import numpy as np
import pytest

from calibration import (
    Calibration,
    CalibrationFileError,
    Crude,
    VarianceConfidence,
    expected_calibration_error,
    fit_confidence,
    fit_crude,
    lambda_returns,
    load_calibration,
    normalised_errors,
    observed_fractions,
    rewards_from_returns,
    save_calibration,
)
from calibration.confidence import relative_confidence
from calibration.fit import (
    CriticIdentity,
    FitConfig,
    fit_and_report,
    holdout_mask,
    samples_from_rows,
)
from calibration.reliability import LEVELS
from calibration.store import file_sha256


def test_normalised_errors_divide_by_the_deviation_not_the_variance() -> None:
    z = normalised_errors([1.0, 0.0], [2.0, 0.5], [5.0, -1.0])
    np.testing.assert_allclose(z, [2.0, -2.0])  # (5-1)/2, (-1-0)/0.5 (by var: 1, -4)


def test_normalised_errors_refuse_nan_and_shapes() -> None:
    with pytest.raises(ValueError, match="not finite"):
        normalised_errors([np.nan], [1.0], [0.0])
    with pytest.raises(ValueError, match="one length"):
        normalised_errors([0.0, 1.0], [1.0], [0.0])


def test_crude_calibrated_mean_variance_and_quantiles_by_hand() -> None:
    c = Crude(np.array([1.0, -1.0, 3.0, 1.0]))  # mean 1, var ((0+4+4+0)/4) = 2
    assert c.z_mean == 1.0 and c.z_var == 2.0
    mu, var = c.calibrate(np.array([0.5]), np.array([0.25]))  # sigma 0.5
    np.testing.assert_allclose(mu, [0.5 + 0.5 * 1.0])
    np.testing.assert_allclose(var, [0.25 * 2.0])
    # quantiles of sorted z (-1, 1, 1, 3), numpy linear: p = 0 -> -1, p = 1 -> 3, 0.5 -> 1
    np.testing.assert_allclose(c.quantile(10.0, 2.0, [0.0, 0.5, 1.0]), [8.0, 12.0, 16.0])
    # cdf: fraction of z <= (y - mu) / sd
    np.testing.assert_allclose(c.cdf(10.0, 2.0, np.array([7.0, 12.0, 17.0])), [0.0, 0.75, 1.0])


def test_fit_crude_recovers_a_biased_too_narrow_critic() -> None:
    rng = np.random.default_rng(0)
    n = 20_000
    mu = rng.uniform(-1, 1, n)
    sd = rng.uniform(0.05, 0.2, n)
    y = mu + sd * (0.5 + 2.0 * rng.standard_normal(n))  # bias 0.5 sd, 2x wider
    c = fit_crude(mu, sd, y)
    assert c.z_mean == pytest.approx(0.5, abs=0.05)
    assert c.z_var == pytest.approx(4.0, rel=0.05)
    # held-out: Gaussian reading is off, CRUDE's is calibrated
    mu2, sd2 = rng.uniform(-1, 1, n), rng.uniform(0.05, 0.2, n)
    y2 = mu2 + sd2 * (0.5 + 2.0 * rng.standard_normal(n))
    before = observed_fractions(mu2, sd2, y2)
    # closed form: P(Y <= mu + sd Phi^-1(p)) = Phi((Phi^-1(p) - 0.5) / 2)
    nd = NormalDist()
    want = [nd.cdf((nd.inv_cdf(float(p)) - 0.5) / 2.0) for p in LEVELS]
    np.testing.assert_allclose(before, want, atol=0.01)
    after = expected_calibration_error(observed_fractions(mu2, sd2, y2, c))
    assert expected_calibration_error(before) > 0.1 and after < 0.01


def test_observed_fractions_of_a_calibrated_gaussian_are_the_levels() -> None:
    rng = np.random.default_rng(1)
    mu, sd = np.zeros(50_000), np.full(50_000, 2.0)
    y = 2.0 * rng.standard_normal(50_000)
    obs = observed_fractions(mu, sd, y)
    assert expected_calibration_error(obs) < 0.005
    # a level by hand: P(Y <= mu + sd Phi^-1(0.9)) = 0.9
    assert obs[17] == pytest.approx(0.9, abs=0.01)
    assert NormalDist().inv_cdf(0.9) == pytest.approx(1.2816, abs=1e-4)


def test_lambda_returns_by_hand_and_the_limits() -> None:
    r = np.array([1.0, 0.0, 2.0])
    v = np.array([0.5, 1.0, 3.0])
    g, lam = 0.5, 0.5
    # t=2: 2; t=1: 0 + 0.5 (0.5 * 3 + 0.5 * 2) = 1.25; t=0: 1 + 0.5 (0.5 * 1 + 0.5 * 1.25)
    np.testing.assert_allclose(lambda_returns(r, v, g, lam), [1.5625, 1.25, 2.0])
    np.testing.assert_allclose(lambda_returns(r, v, g, 1.0), [1.5, 1.0, 2.0])  # MC returns
    np.testing.assert_allclose(lambda_returns(r, v, g, 0.0), [1.5, 1.5, 2.0])  # TD targets
    with pytest.raises(ValueError, match="differ"):
        lambda_returns(r, v[:2], 0.9, 0.9)


def test_rewards_from_returns_inverts_discounting() -> None:
    r = np.array([0.3, -0.1, 1.0, 0.2])
    g = np.array([sum(0.9**k * r[t + k] for k in range(4 - t)) for t in range(4)])
    np.testing.assert_allclose(rewards_from_returns(g, 0.9), r)


def test_relative_and_minmax_confidence_mappings() -> None:
    rel = relative_confidence(0.5)
    np.testing.assert_allclose(rel(np.array([0.0, 0.125, 0.5, 2.0, np.nan])),
                               [1.0, 0.75, 0.0, 0.0, 0.0])  # fmt: skip
    mm = fit_confidence(np.array([0.1, 0.3, 0.5]))
    assert (mm.v_lo, mm.v_hi) == (0.1, 0.5)
    np.testing.assert_allclose(mm(np.array([0.1, 0.2, 0.5, 0.05])), [1.0, 0.75, 0.0, 1.0])
    with pytest.raises(ValueError, match="no spread"):
        fit_confidence(np.array([0.2, 0.2]))
    with pytest.raises(ValueError, match="v_lo < v_hi"):
        VarianceConfidence(1.0, 1.0)


def _rows() -> list[dict]:
    rng = np.random.default_rng(2)
    rows = []
    for fam in ("S1", "S2"):
        for i in range(4):
            t = 6
            g = np.cumsum(rng.uniform(0, 0.2, t))[::-1].copy()
            mu = g + rng.normal(0, 0.1, t)
            rows.append({"scene_id": f"{fam}/calibration/{i:04d}", "family": fam,
                         "crash": i == 0, "returns": g.tolist(), "mc_mean": mu.tolist(),
                         "mc_std": rng.uniform(0.02, 0.05, t).tolist()})  # fmt: skip
    return rows


def test_samples_use_lambda_returns_of_the_recovered_rewards() -> None:
    rows = _rows()
    s = samples_from_rows(rows, gamma=0.98, lam=0.9)
    assert len(s) == 48
    r0 = rows[0]
    want = lambda_returns(rewards_from_returns(np.array(r0["returns"]), 0.98),
                          np.array(r0["mc_mean"]), 0.98, 0.9)  # fmt: skip
    np.testing.assert_allclose(s.y[:6], want)
    assert s.crash[:6].all() and not s.crash[6:12].any()


def test_holdout_is_every_second_scene_of_each_family() -> None:
    ids = np.array(["S1/c/0", "S1/c/0", "S1/c/1", "S1/c/2", "S2/c/5", "S2/c/7"])
    np.testing.assert_array_equal(holdout_mask(ids), [False, False, True, False, False, True])


def _calibration(tmp_path, sha: str | None = None) -> tuple[Calibration, object]:
    critic = tmp_path / "critic.pt"
    critic.write_bytes(b"weights")
    conf = relative_confidence(0.4)
    cal = Calibration(Crude(np.array([-1.0, 0.0, 1.0, 2.0])), conf, conf, "critic",
                      sha or file_sha256(critic), 10)  # fmt: skip
    return cal, critic


def test_calibration_file_round_trip_and_checks(tmp_path) -> None:
    cal, critic = _calibration(tmp_path)
    path = save_calibration(tmp_path / "c.crude.json", cal, "1.2.0")
    back = load_calibration(path, critic_path=critic, mc_passes=10, code_version="1.2.5+g12")
    np.testing.assert_array_equal(back.crude.z, cal.crude.z)
    mu, var, phi = back.calibrated(np.array([1.0]), np.array([0.04]))  # sd 0.2
    np.testing.assert_allclose([mu[0], var[0], phi[0]],
                               [1.0 + 0.2 * 0.5, 0.04 * 1.25, 1 - 0.05 / 0.4])  # fmt: skip
    mu, var, phi = back.uncalibrated(np.array([1.0]), np.array([0.04]))
    np.testing.assert_allclose([mu[0], var[0], phi[0]], [1.0, 0.04, 0.9])
    with pytest.raises(CalibrationFileError, match=r"running 1\.3"):
        load_calibration(path, code_version="1.3.0")
    with pytest.raises(CalibrationFileError, match="F = 10"):
        load_calibration(path, mc_passes=5)
    assert load_calibration(path, mapping="relative").crude.z.size == 4  # no mapping: relative
    with pytest.raises(CalibrationFileError, match="'relative' confidence mapping, not 'minmax'"):
        load_calibration(path, mapping="minmax")
    critic.write_bytes(b"other weights")
    with pytest.raises(CalibrationFileError, match="recalibrate"):
        load_calibration(path, critic_path=critic)


def test_corrupt_and_foreign_calibration_files_are_named(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="hyplan calibrate"):
        load_calibration(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "hyplan.crude/1", "crude": {')  # truncated
    with pytest.raises(CalibrationFileError, match=r"bad\.json"):
        load_calibration(bad)
    bad.write_text(json.dumps({"schema": "other/2"}))
    with pytest.raises(CalibrationFileError, match="schema"):
        load_calibration(bad)


def test_fit_and_report_on_rows(tmp_path) -> None:
    _, critic = _calibration(tmp_path)
    s = samples_from_rows(_rows(), 0.98, 0.9)
    ident = CriticIdentity("critic", file_sha256(critic), 10, {"per_family": 4})
    full, report = fit_and_report(s, FitConfig(), ident, tmp_path / "rel.png")
    assert full.critic_sha256 == file_sha256(critic)
    assert full.config["per_family"] == 4 and full.config["mapping"] == "relative"
    assert report["n_fit"] + report["n_heldout"] == 48 == report["n_samples"]
    assert (tmp_path / "rel.png").stat().st_size > 0
    np.testing.assert_allclose(full.crude.z, np.sort(normalised_errors(s.mu, s.sd, s.y)))
    assert full.confidence.v_hi == pytest.approx(float(np.var(s.y)))


def test_quantile_bins_and_the_share_they_explain_by_hand() -> None:
    from calibration.stats import quantile_bins, share_explained_by_bins

    x = np.array([0.0, 1.0, 2.0, 3.0])  # edges 0, 1.5, 3; the maximum in the last bin
    np.testing.assert_array_equal(quantile_bins(x, 2), [0, 0, 1, 1])
    assert quantile_bins(np.zeros(0), 2).size == 0
    assert share_explained_by_bins(np.array([1.0, 1.0, 3.0, 3.0]), x, 2) == 1.0
    assert share_explained_by_bins(np.array([1.0, 3.0, 1.0, 3.0]), x, 2) == 0.0
    assert np.isnan(share_explained_by_bins(np.ones(4), x, 2))
