"""The "waits, then crosses within d" hypothesis: the gap rule on the belief, the env's own
WAIT phase in the sampled scenarios, and IS-DESPOTp's root belief on the traced scene."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from envs import Action, Ego, Exo, Phase, Simulator, parse_scene_id
from envs.scenarios import GRIDS
from hyplan.agents import AgentObservation, Decision, run_episode
from hyplan.agents.despot import DespotAgent, hand_made_bounds
from hyplan.agents.isdespotp import isdespotp_config
from planners.driving.belief import BENCHMARK_TRIGGER_DISTANCES_M, BeliefConfig, IntentionBelief
from planners.driving.model import DrivingModel, DrivingModelConfig, DrivingWorld
from planners.search import DespotConfig

GAMMA = 0.98
PED_XY = np.array([70.0, -6.0])  # S5's pedestrian: 70 m along, 6 m right of the lane


def _ego_at(x: float, speed: float = 10.0) -> np.ndarray:
    ego = np.zeros(len(Ego))
    ego[[Ego.X, Ego.S, Ego.SPEED]] = x, x, speed
    return ego


def _model(belief: IntentionBelief, x: float, sim: Simulator) -> DrivingModel:
    world = DrivingWorld.from_layout("S5", _ego_at(x), 0.0)
    return DrivingModel(world, belief, DrivingModelConfig(), sim, GAMMA)


def _waiting_until(gap_end: float, sim: Simulator) -> tuple[IntentionBelief, DrivingModel]:
    """A belief that has seen S5's pedestrian standing while the gap fell from 50 m to
    ``gap_end`` in 2.5 m steps (10 m/s), a model built at every decision as the agent does."""
    belief = IntentionBelief(2)
    vis = np.array([True, False])
    model = None
    for gap in np.arange(50.0, gap_end - 1e-9, -2.5):
        belief.update(np.stack([PED_XY, np.zeros(2)]), vis)
        model = _model(belief, PED_XY[0] - gap, sim)
    assert model is not None
    return belief, model


def test_prior_is_the_benchmark_grids_never_a_scene() -> None:
    cfg = BeliefConfig()
    every = {d for g in GRIDS.values() for d in g.distances_m}
    assert set(cfg.trigger_distances_m) == every == set(BENCHMARK_TRIGGER_DISTANCES_M)
    np.testing.assert_allclose(cfg.trigger_prior(), 1.0 / len(every))
    assert math.isclose(cfg.prior().sum(), 1.0)


def test_waiting_as_the_gap_shrinks_keeps_only_triggers_below_it() -> None:
    sim = Simulator()
    belief, model = _waiting_until(20.0, sim)
    cfg = belief.config
    d = np.asarray(cfg.trigger_distances_m)
    kept = belief.trigger_probs[0] > 0
    # d <= 20 m: the env starts a pedestrian once the gap is *below* d, so d = 20.0 (a train
    # distance) still waits at gap 20; every test distance (x.75) kept is below 20 m.
    np.testing.assert_array_equal(kept, d <= 20.0)
    assert d[kept].max() == 20.0 and (d[kept & (d % 1 == 0.75)] < 20.0).all()
    np.testing.assert_allclose(belief.trigger_probs[0][kept], 1.0 / kept.sum())
    assert belief.waiting_gap_m[0] == 20.0
    # Still a live hypothesis, but it lost mass to "stop" as the ego came closer.
    trig, stop = belief.probs[0, cfg.trigger_index], belief.probs[0, cfg.stop_index]
    assert 0.05 < trig < stop
    # Building the model again at the same decision changes nothing (idempotent).
    before = belief.probs.copy()
    _model(belief, PED_XY[0] - 20.0, sim)
    np.testing.assert_array_equal(belief.probs, before)
    # Sampled scenarios carry it as the env's WAIT phase with the kept trigger distances.
    batch = model.sample_scenarios(2000, np.random.default_rng(0))
    ex = model.layout.exo_view(batch.states)[:, 0]
    waits = ex[:, Exo.PHASE] == Phase.PRE
    assert 0.05 < waits.mean() < 0.5
    assert (ex[waits, Exo.TRIGGER_GAP] <= 20.0).all()
    assert np.isin(ex[waits, Exo.TRIGGER_GAP], d).all()
    assert np.isin(ex[waits, Exo.CROSS_SPEED], cfg.trigger_speeds_mps).all()
    np.testing.assert_allclose(
        ex[waits][:, [Exo.CROSS_DX, Exo.CROSS_DY]], [[0.0, 1.0]] * waits.sum()
    )
    np.testing.assert_allclose(ex[waits, Exo.ALONG] - 50.0, 20.0)  # ALONG - S = the gap
    np.testing.assert_allclose(ex[waits, Exo.CROSS_LEFT], 6.0 + 6.5)
    np.testing.assert_allclose(model.layout.exo_view(batch.states)[waits, 0, Exo.SPEED], 0.0)
    np.testing.assert_allclose(batch.states[waits, model.layout.goal_heading][:, 0], math.pi / 2)


def test_walking_once_retires_the_hypothesis() -> None:
    sim = Simulator()
    belief, _ = _waiting_until(30.0, sim)
    pos = PED_XY.copy()
    for _ in range(4):  # now it crosses at 1.5 m/s
        pos = pos + np.array([0.0, 1.5 * 0.25])
        belief.update(np.stack([pos, np.zeros(2)]), np.array([True, False]))
    assert belief.walked[0]
    assert belief.probs[0, belief.config.trigger_index] < 0.02
    assert belief.mass_near(0, math.pi / 2, math.radians(10.0)) > 0.8


def test_sampled_waiting_pedestrians_start_when_the_ego_comes_within_d() -> None:
    sim = Simulator()
    _, model = _waiting_until(20.0, sim)
    batch = model.sample_scenarios(600, np.random.default_rng(1))
    lay = model.layout
    waits = lay.exo_view(batch.states)[:, 0, Exo.PHASE] == Phase.PRE
    states = batch.states[waits]
    trigger = lay.exo_view(states)[:, 0, Exo.TRIGGER_GAP]
    n = len(states)
    started_any = still_any = False
    for _ in range(6):  # 10 m/s, MAINTAIN, no noise: the gap falls 2.5 m a decision
        out = model.step(
            states, np.full(n, Action.MAINTAIN), np.zeros((n, model.num_random)), depth=0
        )
        states = out.next_states
        ex = lay.exo_view(states)[:, 0]
        gap = ex[:, Exo.ALONG] - states[:, Ego.S]
        started = ex[:, Exo.PHASE] != Phase.PRE
        live = ~out.terminal
        # The env's rule, per 0.05 s substep: started iff the gap fell below d (0.5 m a
        # substep at 10 m/s).
        assert (started[live & (trigger > gap + 0.5 + 1e-9)]).all()
        assert (~started[live & (trigger < gap - 1e-9)]).all()
        started_any |= bool(started.any())
        still_any |= bool((~started).any())
    assert started_any and still_any


class _ScriptedEgo:
    """Drives at 8 m/s while an IS-DESPOTp agent plans every decision (its belief is what
    is checked, whatever action its search picks)."""

    def __init__(self, agent: DespotAgent) -> None:
        self.name = "scripted"
        self.agent = agent
        self.waiting_masses: list[float] = []
        self.waiting_support_ok: list[bool] = []

    def reset(self, scene: object = None, seed: int | None = None) -> None:
        self.agent.reset(None, seed)

    def act(self, obs: AgentObservation) -> Decision:
        dec = self.agent.act(obs)
        b = self.agent.belief
        world = obs.world
        assert world is not None
        waiting = world.exo[0, 0, Exo.PHASE] == Phase.PRE
        if waiting and obs.exo_visible[0] and b.standing[0]:
            gap = world.exo[0, 0, Exo.ALONG] - world.ego[0, Ego.S]
            self.waiting_masses.append(float(b.probs[0, b.config.trigger_index]))
            d = np.asarray(b.config.trigger_distances_m)
            self.waiting_support_ok.append(bool((d[b.trigger_probs[0] > 0] <= gap + 1.0).all()))
        fast = obs.ego[Ego.SPEED] < 8.0
        dec.acc = int(Action.ACCELERATE if fast else Action.MAINTAIN)
        return dec


def test_isdespotp_root_belief_on_the_traced_scene_keeps_the_crossing_hypothesis() -> None:
    """S5/test/0843 (d = 19.75 m): while its pedestrian waits in view, IS-DESPOTp's root
    belief gives "waits, then crosses" mass > 0, on distances below the gaps seen so far."""
    sim = Simulator()
    cfg = dataclasses.replace(
        isdespotp_config(),
        search=DespotConfig(num_scenarios=64, max_trials=3, time_budget_s=10.0),
    )
    agent = DespotAgent("isdespotp", cfg, sim.config, bounds=hand_made_bounds)
    driver = _ScriptedEgo(agent)
    run_episode(sim, parse_scene_id("S5/test/0843"), driver, max_steps=40)  # type: ignore[arg-type]
    assert len(driver.waiting_masses) >= 5
    assert min(driver.waiting_masses) > 0.05
    assert all(driver.waiting_support_ok)
