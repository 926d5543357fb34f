"""Intention belief: concentration on the true intention, re-seeding, occluded spots."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from envs import Ego, Exo, Simulator, hidden_pedestrian_zone, layout, parse_scene_id
from envs.config import PerceptionConfig, SimConfig
from planners.driving.belief import (
    BeliefConfig,
    IntentionBelief,
    OccludedSpots,
    hidden_spots,
    intention_headings,
    occluded_spots,
)
from planners.driving.model import DrivingModel, DrivingModelConfig, DrivingWorld


def _walk(belief: IntentionBelief, heading: float, speed: float, steps: int) -> None:
    pos = np.array([[10.0, 5.0], [0.0, 0.0]])
    d = np.array([math.cos(heading), math.sin(heading)]) * speed * belief.config.dt_s
    for _ in range(steps):
        belief.update(pos, np.array([True, False]))
        pos = pos.copy()
        pos[0] += d


def test_headings_grid() -> None:
    h = intention_headings(180)
    assert h.shape == (180,)
    assert math.isclose(h[45], -math.pi / 2, abs_tol=1e-12)
    assert math.isclose(h[1] - h[0], math.radians(2.0))


def test_scripted_crossing_concentrates_on_true_intention() -> None:
    b = IntentionBelief(2)
    _walk(b, -math.pi / 2, 1.2, steps=6)
    assert b.mass_near(0, -math.pi / 2, math.radians(10.0)) > 0.8
    assert abs(b.speed_mps[0] - 1.2) < 0.1
    # The slot never seen stays at the prior and is not tracked.
    assert not b.tracked[1]
    np.testing.assert_allclose(b.probs[1], b.config.prior())
    assert b.reseeds == 0


def test_standing_pedestrian_favours_stop_and_trigger() -> None:
    b = IntentionBelief(1)
    for _ in range(4):
        b.update(np.array([[3.0, 4.0]]), np.array([True]))
    cfg = b.config
    stop, trigger = b.probs[0, cfg.stop_index], b.probs[0, cfg.trigger_index]
    assert stop + trigger > 0.8
    # Equal priors and equal likelihoods while no gap is known.
    assert stop == pytest.approx(trigger)
    assert cfg.prior()[cfg.trigger_index] == cfg.prior_trigger == 0.2
    assert b.standing[0] and not b.walked[0]


def test_reseed_when_every_particle_disagrees() -> None:
    cfg = BeliefConfig(smoothing=0.0)
    b = IntentionBelief(1, cfg)
    b.update(np.array([[0.0, 0.0]]), np.array([True]))
    b.probs[0] = 0.0
    b.probs[0, 90] = 1.0  # certain: walking at heading 0
    b.update(np.array([[-0.3, 0.0]]), np.array([True]))  # walks at 180 degrees
    assert b.reseeds == 1 and b.reseeded[0]
    np.testing.assert_allclose(b.probs[0], cfg.prior())
    assert "disagrees" in b.reseed_reasons[0]


def test_reseed_on_jump_and_degenerate_rows() -> None:
    b = IntentionBelief(2)
    b.update(np.array([[0.0, 0.0], [5.0, 5.0]]), np.array([True, True]))
    b.probs[1] = np.nan
    b.update(np.array([[20.0, 0.0], [5.0, 5.0]]), np.array([True, True]))  # 80 m/s jump
    assert b.reseeds == 2
    assert np.isfinite(b.probs).all()
    np.testing.assert_allclose(b.probs.sum(axis=1), 1.0)
    assert any("jump" in r for r in b.reseed_reasons)
    assert any("degenerate" in r for r in b.reseed_reasons)


def test_update_is_fast() -> None:
    b = IntentionBelief(2)
    pos = np.array([[0.0, 0.0], [3.0, 0.0]])
    times = []
    for t in range(60):
        b.update(pos + t * 0.3, np.array([True, True]))
        times.append(b.update_ms)
    assert np.median(times) < 1.0


def test_sample_follows_probabilities() -> None:
    b = IntentionBelief(2)
    _walk(b, -math.pi / 2, 1.2, steps=6)
    intent, heading, speed = b.sample(2000, np.random.default_rng(0))
    near = np.abs(heading[:, 0] + math.pi / 2) <= math.radians(10.0) + 1e-9
    assert abs(near.mean() - b.mass_near(0, -math.pi / 2, math.radians(10.0))) < 0.05
    walking = intent[:, 0] < b.config.num_headings
    np.testing.assert_allclose(speed[walking, 0], b.speed_mps[0])
    trig = intent[:, 0] == b.config.trigger_index
    assert np.isnan(heading[trig | (intent[:, 0] == b.config.stop_index), 0]).all()
    assert np.isin(speed[trig, 0], b.config.trigger_speeds_mps).all()


def test_occluded_spots_behind_parked_car() -> None:
    lay = layout("S3")
    car = lay.obstacles[0]
    close = occluded_spots(np.array([50.0, 0.0]), 0.0, lay.obstacles, lay.route, lay.route_yaw)
    assert close.count >= 1
    # Behind the car as seen from the lane: farther from the route than the car's centre.
    assert (np.abs(close.positions[:, 1]) > abs(car[1])).all()
    # Walking out towards the route line (the car is on the left, y > 0: walk to -y).
    assert (close.walk_dirs[:, 1] < -0.99).all()
    past = occluded_spots(np.array([80.0, 0.0]), 0.0, lay.obstacles, lay.route, lay.route_yaw)
    assert past.count == 0  # behind the ego: nothing hidden ahead
    free = occluded_spots(np.array([0.0, 0.0]), 0.0, np.zeros((0, 5)), lay.route, lay.route_yaw)
    assert free.count == 0


def test_true_s3_pedestrian_is_hidden_where_spots_are() -> None:
    sim = Simulator()
    st = sim.reset([parse_scene_id("S3/test/0100")])
    st.ego[0, Ego.X] = 50.0
    assert not sim.observe(st).visible[0, 0]


def _rule(visibility: str) -> SimConfig:
    return dataclasses.replace(
        SimConfig(), perception=dataclasses.replace(PerceptionConfig(), visibility=visibility)
    )


def _spots(family: str, ego_x: float, visibility: str = "cts2") -> OccludedSpots:
    lay = layout(family)
    zone = hidden_pedestrian_zone(family, _rule(visibility))
    sensor = lay.route[int(ego_x / 0.5)]
    yaw = float(lay.route_yaw[int(ego_x / 0.5)])
    return hidden_spots(zone, sensor, yaw, lay.obstacles, lay.route, lay.route_yaw)


@pytest.mark.parametrize("family", ["S1", "S2", "S4", "S5", "S6", "S9"])
def test_cts2_hides_nothing_without_a_parked_car_on_the_pedestrian_side(family: str) -> None:
    for ego_x in (0.0, 10.0, 30.0):
        assert _spots(family, ego_x).count == 0


@pytest.mark.parametrize("family", ["S3", "S7", "S8"])
def test_cts2_spots_lie_beyond_the_parked_car_and_stay_hidden(family: str) -> None:
    zone = hidden_pedestrian_zone(family, _rule("cts2"))
    (threshold,) = zone.lateral_threshold_m
    car = layout(family).obstacles[0]
    sim = Simulator(_rule("cts2"))
    for ego_x in (20.0, 40.0, 60.0):
        spots = _spots(family, ego_x)
        assert spots.count >= 3
        lateral = -spots.positions[:, 1]  # route frame on a straight road: y = -lateral
        side = np.sign(threshold)
        assert (side * lateral > side * threshold).all()  # laterally beyond the car
        # Walking out towards the lane; never inside the parked car.
        assert (spots.walk_dirs[:, 1] * side > 0.99).all()
        inside = (np.abs(spots.positions[:, 0] - car[0]) < 0.5 * car[3] + 0.3) & (
            np.abs(spots.positions[:, 1] - car[1]) < 0.5 * car[4] + 0.3
        )
        assert not inside.any()
        # The simulator's rule hides a pedestrian standing at every spot.
        st = sim.reset([parse_scene_id(f"{family}/test/0100")])
        st.ego[0, Ego.X] = ego_x
        for xy in spots.positions:
            st.exo[0, 0, [Exo.X, Exo.Y]] = xy
            assert not sim.observe(st).visible[0, 0]
    assert _spots(family, 75.0).count == 0  # all behind the ego


def test_model_follows_the_visibility_rule_in_force() -> None:
    def model(family: str, visibility: str) -> DrivingModel:
        sim = Simulator(_rule(visibility))
        ego = sim.reset([parse_scene_id(f"{family}/test/0100")]).ego[0]
        ego[[Ego.X, Ego.S]] = 30.0
        world = DrivingWorld.from_layout(family, ego, 0.0)
        return DrivingModel(world, IntentionBelief(2), DrivingModelConfig(), sim, 0.98)

    assert model("S9", "cts2").hidden.count == 0
    cts2, geometric = model("S3", "cts2").hidden, model("S3", "geometric").hidden
    np.testing.assert_allclose(cts2.positions, _spots("S3", 30.0).positions)
    np.testing.assert_allclose(geometric.positions, _spots("S3", 30.0, "geometric").positions)
    assert cts2.count == len(BeliefConfig().hidden_ahead_m) != geometric.count
