"""Intention belief: concentration on the true intention, re-seeding, occluded spots."""

from __future__ import annotations

import math

import numpy as np

from envs import Ego, Simulator, layout, parse_scene_id
from planners.belief import BeliefConfig, IntentionBelief, intention_headings, occluded_spots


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


def test_standing_pedestrian_favours_stop() -> None:
    b = IntentionBelief(1)
    for _ in range(4):
        b.update(np.array([[3.0, 4.0]]), np.array([True]))
    assert b.probs[0, b.config.stop_index] > 0.8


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
    walking = intent[:, 0] != b.config.stop_index
    np.testing.assert_allclose(speed[walking, 0], b.speed_mps[0])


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
