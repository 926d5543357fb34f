"""The driving model's compiled kernels equal their numpy references."""

from __future__ import annotations

import numpy as np

from envs import Ego, Exo, Simulator, scene
from planners.driving_model import DrivingModel


def test_collision_step_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    sim = Simulator()
    st = sim.reset([scene("S1", "test", int(i)) for i in rng.integers(0, 1288, 400)])
    ego, exo = st.ego.copy(), st.exo.copy()
    ego[:, Ego.X] = rng.uniform(40, 75, len(ego))
    ego[:, Ego.Y] = rng.uniform(-2, 2, len(ego))
    ego[:, Ego.YAW] = rng.uniform(-0.3, 0.3, len(ego))
    ego[:, Ego.SPEED] = rng.uniform(0, 13.89, len(ego))
    exo[:, 0, Exo.VX] = rng.uniform(-1, 1, len(ego))
    exo[:, 0, Exo.VY] = rng.uniform(-2.5, 2.5, len(ego))
    exo[::7, 0, Exo.VX] = exo[::7, 0, Exo.VY] = 0.0  # standing pedestrians
    exo[::11, 0, Exo.PRESENT] = 0.0
    model = DrivingModel.__new__(DrivingModel)  # only the configs are needed
    from planners.driving_model import DrivingModelConfig

    model.config = DrivingModelConfig()
    model.sim_config = sim.config
    fast = model._collision_step(ego, exo)
    slow = model._collision_step_numpy(ego, exo)
    np.testing.assert_array_equal(fast, slow)
    assert np.isfinite(fast).sum() > 20 and (~np.isfinite(fast)).sum() > 20


def test_obs_keys_kernel_matches_numpy() -> None:
    from planners.driving_model import obs_keys, obs_keys_numpy

    rng = np.random.default_rng(2)
    speed = rng.uniform(0, 13.89, 500)
    xy = rng.uniform(-80, 80, (500, 2, 2))
    present = rng.random((500, 2)) < 0.7
    np.testing.assert_array_equal(obs_keys(speed, xy, present), obs_keys_numpy(speed, xy, present))
    assert len(np.unique(obs_keys(speed, xy, present))) > 450
