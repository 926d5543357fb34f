"""Constant-velocity prediction and finite-difference velocities against hand math."""

from __future__ import annotations

import numpy as np
import pytest

from planners.path.prediction import (
    ConstantVelocityPredictor,
    TrajectoryPredictor,
    velocity_from_history,
)


def test_constant_velocity_is_p_plus_v_t_exactly() -> None:
    positions = np.array([[70.0, -6.0], [64.0, 4.0]])
    velocities = np.array([[0.0, 1.5], [-9.0, 0.25]])
    paths = ConstantVelocityPredictor().predict(
        positions, velocities, np.array([True, True]), horizon_steps=4, dt_s=0.25
    )
    assert paths.shape == (2, 4, 2)
    expected = np.empty((2, 4, 2))
    for n in range(2):
        for k in range(4):
            expected[n, k] = positions[n] + velocities[n] * (0.25 * (k + 1))
    np.testing.assert_array_equal(paths, expected)
    # A hand value: the pedestrian after 4 x 0.25 s = 1 s at 1.5 m/s is 1.5 m further.
    np.testing.assert_array_equal(paths[0, -1], [70.0, -4.5])


def test_invisible_agents_get_nan_paths() -> None:
    paths = ConstantVelocityPredictor().predict(
        np.zeros((3, 2)), np.ones((3, 2)), np.array([True, False, True]), 5, 0.1
    )
    assert np.isnan(paths[1]).all()
    assert np.isfinite(paths[[0, 2]]).all()


def test_velocity_from_history_by_finite_difference() -> None:
    dt = 0.25
    h, n = 4, 4
    history = np.zeros((h, n, 2))
    valid = np.ones((h, n), dtype=bool)
    # Agent 0: 1.2 m/s along +y, seen all the time.
    history[:, 0] = np.stack([np.zeros(h), 1.2 * dt * np.arange(h)], axis=1)
    # Agent 1: walked 0.5 m per step along x, last sample occluded (and garbage).
    history[:, 1] = np.stack([0.5 * np.arange(h), np.zeros(h)], axis=1)
    history[3, 1] = [100.0, 100.0]
    valid[3, 1] = False
    # Agent 2: seen only at rows 0 and 3, 3 m apart -> 3 m / 0.75 s = 4 m/s.
    history[0, 2] = [10.0, 0.0]
    history[3, 2] = [13.0, 0.0]
    valid[1:3, 2] = False
    # Agent 3: a single sample, velocity unknown.
    valid[:3, 3] = False
    velocities, known = velocity_from_history(history, valid, dt)
    np.testing.assert_allclose(velocities[0], [0.0, 1.2])
    np.testing.assert_allclose(velocities[1], [2.0, 0.0])
    np.testing.assert_allclose(velocities[2], [4.0, 0.0])
    np.testing.assert_array_equal(velocities[3], [0.0, 0.0])
    np.testing.assert_array_equal(known, [True, True, True, False])


def test_history_and_prediction_chain() -> None:
    dt = 0.5
    truth_v = np.array([[1.0, -0.5]])
    history = np.array([[[0.0, 0.0]], [[0.5, -0.25]], [[1.0, -0.5]]])
    v, known = velocity_from_history(history, np.ones((3, 1), dtype=bool), dt)
    np.testing.assert_allclose(v, truth_v)
    paths = ConstantVelocityPredictor().predict(history[-1], v, known, 2, dt)
    np.testing.assert_allclose(paths[0], [[1.5, -0.75], [2.0, -1.0]])


def test_constant_velocity_satisfies_the_protocol() -> None:
    assert isinstance(ConstantVelocityPredictor(), TrajectoryPredictor)
    with pytest.raises(ValueError):
        velocity_from_history(np.zeros((2, 3, 2)), np.ones((2, 4), dtype=bool), 0.1)
