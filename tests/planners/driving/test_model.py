"""Driving POMDP: the step against the simulator, proposals by hand, bounds by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import Action, Ego, Exo, Phase, Simulator, layout, parse_scene_id
from envs.config import DISCOUNT
from envs.control import pure_pursuit
from envs.state import WorldState
from hyplan.agents.reactive import ReactiveConfig, reactive_action
from planners.driving.belief import IntentionBelief
from planners.driving.bounds import grip_speed_profile, head_on_steps_numpy, profile_speed
from planners.driving.model import DrivingModel, DrivingModelConfig, DrivingWorld, obs_keys
from planners.model import DespotModel
from tests.envs.helpers import open_road_state, place_pedestrian

GAMMA = 0.98


def _model(family: str = "S1", ego: np.ndarray | None = None, **cfg: object) -> DrivingModel:
    sim = Simulator()
    if ego is None:
        ego = sim.reset([parse_scene_id(f"{family}/test/0000")]).ego[0]
    world = DrivingWorld.from_layout(family, ego, 0.0)
    config = DrivingModelConfig(**cfg)  # type: ignore[arg-type]
    return DrivingModel(world, None, config, sim, discount=GAMMA)


def test_protocol() -> None:
    m = _model()
    assert isinstance(m, DespotModel)
    assert m.num_actions == 3 and m.num_random == 5
    assert math.isfinite(m.fallback_lower) and m.fallback_lower < -2.0


def test_discount_is_the_one_value_and_is_required() -> None:
    assert GAMMA == DISCOUNT
    m = _model()
    assert m.discount == GAMMA and m.bound_params().discount == GAMMA
    assert not hasattr(DrivingModelConfig(), "discount")
    with pytest.raises(TypeError):
        DrivingModel(m.world, None, None, None)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="discount"):
        DrivingModel(m.world, None, None, None, discount=1.0)
    # The fallback value counts the worst step forever at this discount.
    half = DrivingModel(m.world, None, None, None, discount=0.5)
    assert half.fallback_lower > m.fallback_lower


def test_step_matches_simulator() -> None:
    sim = Simulator()
    st = sim.reset([parse_scene_id("S4/test/0500")]).repeat(3)
    st.ego[:, Ego.SPEED] = 9.0
    st.exo[:, 0, Exo.PHASE] = Phase.CROSS  # walking already, so the exo moves too
    m = _model("S4", st.ego[0], speed_fail_prob=0.0, heading_noise_rad=0.0, use_proposals=False)
    acts = np.array([Action.DECELERATE, Action.MAINTAIN, Action.ACCELERATE])
    packed = m.pack(st)
    out = m.step(packed, acts, np.full((3, m.num_random), 0.5), depth=0)
    ref = sim.step(st, acts, pure_pursuit(st.ego, layout("S4").route, sim.config.ego))
    lay = m.layout
    np.testing.assert_allclose(out.next_states[:, lay.ego], ref.state.ego, atol=1e-12)
    np.testing.assert_allclose(lay.exo_view(out.next_states), ref.state.exo, atol=1e-12)
    np.testing.assert_allclose(out.rewards, ref.reward, atol=1e-12)
    np.testing.assert_array_equal(out.terminal, ref.terminated | ref.truncated)
    np.testing.assert_allclose(out.importance, 1.0)


def test_speed_proposal_weights_by_hand() -> None:
    m = _model()
    st = np.repeat(m.pack(open_road_state(Simulator(), speed=5.0)), 4, axis=0)
    u = np.full((4, m.num_random), 0.5)
    u[:, 0] = [0.1, 0.5, 0.1, 0.1]  # below q = 0.2: the change fails
    acts = np.array([Action.ACCELERATE, Action.ACCELERATE, Action.MAINTAIN, Action.DECELERATE])
    out = m.step(st, acts, u, depth=0)
    np.testing.assert_allclose(out.importance, [0.05 / 0.2, 0.95 / 0.8, 1.0, 0.05 / 0.2])
    v = out.next_states[:, Ego.SPEED]
    # A failed change keeps the speed; the successful one accelerates by 1.389 m/s.
    np.testing.assert_allclose(v, [5.0, 5.0 + 5.556 * 0.25, 5.0, 5.0], atol=1e-9)
    # The action cost is paid for the command even when it fails.
    assert out.rewards[0] < out.rewards[2] - 0.009


def test_heading_proposal_weight_by_hand() -> None:
    sim = Simulator()
    st = place_pedestrian(open_road_state(sim, speed=0.0), 3.0, 2.0)  # 3.6 m... set closer
    st.exo[0, 0, [Exo.X, Exo.Y]] = [2.0, 2.0]  # 2.83 m from the ego centre: inside 3.5 m
    goal = 0.0  # walking along +x, the car is at bearing -135 degrees from it
    st.exo[0, 0, Exo.PHASE] = Phase.CROSS
    st.exo[0, 0, [Exo.CROSS_DX, Exo.CROSS_DY, Exo.CROSS_SPEED, Exo.CROSS_LEFT]] = [1, 0, 1, 50]
    m = _model(ego=st.ego[0])
    packed = m.pack(st, goal_heading=np.array([[goal, 0.0]]))
    u = np.zeros((1, m.num_random))
    u[0, 0] = 0.9
    u[0, 1] = 0.3  # z = sqrt(-2 ln(1 - 0.3)) cos(0)
    out = m.step(packed, np.array([Action.MAINTAIN]), u, depth=0)
    s = 0.05 * math.pi
    bias = -7 * math.pi / 64  # towards the car (clockwise), at most 7 pi / 64
    z = math.sqrt(-2.0 * math.log(0.7))
    theta = goal + bias + s * z

    def pdf(x: float, mu: float) -> float:
        return math.exp(-0.5 * ((x - mu) / s) ** 2) / (s * math.sqrt(2 * math.pi))

    assert out.importance[0] == pytest.approx(pdf(theta, goal) / pdf(theta, goal + bias))
    ex = m.layout.exo_view(out.next_states)[0, 0]
    assert ex[Exo.CROSS_DX] == pytest.approx(math.cos(theta))
    assert ex[Exo.CROSS_DY] == pytest.approx(math.sin(theta))


def _walker(
    st: WorldState, slot: int, x: float, y: float, heading: float, speed: float
) -> WorldState:
    """A pedestrian walking (phase CROSS) from (x, y) along ``heading`` at ``speed``."""
    place_pedestrian(st, x, y, heading, slot=slot)
    d = [math.cos(heading), math.sin(heading)]
    st.exo[0, slot, Exo.PHASE] = Phase.CROSS
    st.exo[0, slot, [Exo.CROSS_DX, Exo.CROSS_DY]] = d
    st.exo[0, slot, [Exo.CROSS_SPEED, Exo.CROSS_LEFT, Exo.SPEED]] = [speed, 50.0, speed]
    st.exo[0, slot, [Exo.VX, Exo.VY]] = [speed * d[0], speed * d[1]]
    return st


def _paper_by_hand(m: DrivingModel, v: float, steps: float | None) -> float:
    """The paper's L_tr by hand, with the simulator's reward weights."""
    rw, vmax = m.sim_config.reward, m.sim_config.ego.max_speed_mps
    r_move = rw.speed * (v - vmax) / vmax
    if steps is None:  # no agent approaches: keep speed to the timeout (100 decisions)
        return r_move * (1 - GAMMA**100) / (1 - GAMMA)
    crash = -rw.crash * (rw.crash_base + (rw.crash_offset + v / vmax) ** rw.crash_exponent)
    return r_move * (1 - GAMMA**steps) / (1 - GAMMA) + GAMMA**steps * crash


def test_paper_lower_head_on_by_hand() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    x0, y0 = st.ego[0, Ego.X], st.ego[0, Ego.Y]
    _walker(st, 0, x0 + 20.0, y0, math.pi, 1.0)  # 20 m ahead, towards the car at 1 m/s
    m = _model(ego=st.ego[0], lower_bound="paper")
    assert m.config.lower_bound == "paper"
    steps = math.ceil(4 * (20.0 - 3.25) / (1.0 + 10.0 + 0.3))
    assert steps == 6
    lay = m.layout
    packed = m.pack(st)
    got = head_on_steps_numpy(
        packed[:, lay.ego], lay.exo_view(packed), packed[:, lay.goal_heading], m.bound_params()
    )
    assert got[0] == steps
    assert m.lower_tr_states(packed)[0] == pytest.approx(_paper_by_hand(m, 10.0, 6), rel=1e-12)
    # Pessimistic: far below the goal heuristic, with no goal reward in it.
    assert m.lower_tr_states(packed)[0] < -0.5 < m.upper_heuristic_states(packed)[0]


@pytest.mark.parametrize(
    "case", ["walks away", "stopped", "behind the ego", "absent", "stands still", "waits"]
)
def test_paper_lower_without_an_approaching_agent(case: str) -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    x0, y0 = st.ego[0, Ego.X], st.ego[0, Ego.Y]
    # 20 m ahead, 3 m beside the ego's path, walking with a component along the car's way.
    _walker(st, 0, x0 + 20.0, y0 + 3.0, math.radians(80.0), 1.0)
    if case == "stopped":
        _walker(st, 0, x0 + 20.0, y0 + 3.0, math.pi, 1.0)
        st.exo[0, 0, Exo.PHASE] = Phase.DONE
    elif case == "behind the ego":
        _walker(st, 0, x0 - 5.0, y0, math.pi / 2, 1.0)
    elif case == "absent":
        st.exo[0, 0, Exo.PRESENT] = 0.0
    elif case == "stands still":
        _walker(st, 0, x0 + 20.0, y0 + 3.0, math.pi, 0.0)
    elif case == "waits":  # for its trigger, to cross towards the lane: not moving yet
        _walker(st, 0, x0 + 20.0, y0 + 3.0, -math.pi / 2, 0.0)
        st.exo[0, 0, Exo.PHASE] = Phase.PRE
        st.exo[0, 0, [Exo.TRIGGER_GAP, Exo.CROSS_SPEED, Exo.ALONG]] = [10.0, 1.5, x0 + 20.0]
    m = _model(ego=st.ego[0], lower_bound="paper")
    expect = _paper_by_hand(m, 10.0, None)
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(expect, rel=1e-12)


@pytest.mark.parametrize("case", ["stopped", "walks away slowly"])
def test_paper_lower_counts_an_agent_in_the_ego_path(case: str) -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    x0, y0 = st.ego[0, Ego.X], st.ego[0, Ego.Y]
    _walker(st, 0, x0 + 20.0, y0 + 1.0, 0.0, 1.0)  # in the path (|1 m| <= 0.9 + 0.3)
    v_ped = 1.0
    if case == "stopped":
        st.exo[0, 0, Exo.PHASE] = Phase.DONE
        v_ped = 0.0
    m = _model(ego=st.ego[0], lower_bound="paper")
    steps = math.ceil(4 * (math.hypot(20.0, 1.0) - 3.25) / (v_ped + 10.0 + 0.3))
    expect = _paper_by_hand(m, 10.0, steps)
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(expect, rel=1e-12)
    # The reference's definition (no path rule) ignores it: keep speed, no crash.
    ref = _model(ego=st.ego[0], lower_bound="paper", head_on_in_path=False)
    expect_ref = _paper_by_hand(ref, 10.0, None)
    assert ref.lower_tr_states(ref.pack(st))[0] == pytest.approx(expect_ref, rel=1e-12)
    # An ego standing still does not close in on a pedestrian standing in its path.
    if case == "stopped":
        st.ego[0, Ego.SPEED] = 0.0
        still = _model(ego=st.ego[0], lower_bound="paper")
        expect_still = _paper_by_hand(still, 0.0, None)
        assert still.lower_tr_states(still.pack(st))[0] == pytest.approx(expect_still)


def test_paper_lower_takes_the_nearest_of_all_approaching_agents() -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    x0, y0 = st.ego[0, Ego.X], st.ego[0, Ego.Y]
    # Slot 0 walks away (the reference's loop would stop here); slot 1, 15 m ahead, crosses
    # the lane perpendicularly: a head-on approach whatever its heading.
    _walker(st, 0, x0 + 8.0, y0 + 3.0, 0.0, 1.5)
    _walker(st, 1, x0 + 15.0, y0 + 4.0, -math.pi / 2, 1.5)
    m = _model(ego=st.ego[0], lower_bound="paper")
    d1 = math.hypot(15.0, 4.0)
    k1 = math.ceil(4 * (d1 - 3.25) / (1.5 + 10.0 + 0.3))
    expect = _paper_by_hand(m, 10.0, k1)
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(expect, rel=1e-12)
    # Both approach: the nearer collision counts.
    _walker(st, 0, x0 + 30.0, y0, math.pi, 1.0)
    k0 = math.ceil(4 * (30.0 - 3.25) / (1.0 + 10.0 + 0.3))
    assert k0 > k1
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(expect, rel=1e-12)
    _walker(st, 1, x0 + 40.0, y0 + 4.0, -math.pi / 2, 1.5)
    expect0 = _paper_by_hand(m, 10.0, k0)
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(expect0, rel=1e-12)


def test_paper_lower_reads_the_simulator_reward_weights() -> None:
    from dataclasses import replace

    from envs.config import SimConfig

    base = SimConfig()
    cfg = replace(base, reward=replace(base.reward, speed=0.3, crash=2.0))
    sim = Simulator(cfg)
    st = open_road_state(sim, speed=10.0)
    _walker(st, 0, st.ego[0, Ego.X] + 20.0, st.ego[0, Ego.Y], math.pi, 1.0)
    world = DrivingWorld.from_layout("S1", st.ego[0], 0.0)
    m = DrivingModel(world, None, DrivingModelConfig(lower_bound="paper"), sim, discount=GAMMA)
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(_paper_by_hand(m, 10.0, 6))
    assert m.sim_config.reward.speed == 0.3


def test_crossing_lower_head_on_by_hand() -> None:
    sim = Simulator()
    st = place_pedestrian(open_road_state(sim, speed=10.0), 30.0, 0.0)
    st.exo[0, 0, [Exo.VX, Exo.VY, Exo.SPEED]] = [-1.0, 0.0, 1.0]
    m = _model(ego=st.ego[0], lower_bound="crossing")
    v, vmax = 10.0, 13.89
    # Contact when the gap is half the car plus half the pedestrian: (30 - 2.55) / 11 s.
    t_hit = (30.0 - 2.25 - 0.3) / 11.0
    k = math.ceil(t_hit / 0.25)
    assert k == 10
    rw = m.sim_config.reward
    r_speed = rw.speed * (v - vmax) / vmax
    crash = -rw.crash * (rw.crash_base + (rw.crash_offset + v / vmax) ** rw.crash_exponent)
    expect = r_speed * (1 - GAMMA ** (k - 1)) / (1 - GAMMA) + GAMMA ** (k - 1) * crash
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(expect, rel=1e-12)
    # A pedestrian walking away across the road is not on a collision course.
    st.exo[0, 0, [Exo.X, Exo.Y, Exo.VX, Exo.VY]] = [30.0, -3.0, 0.0, -1.0]
    away = m.lower_tr_states(m.pack(st))[0]
    assert away > -0.1


@pytest.mark.parametrize("local_goal_m", [None, 25.0])
def test_crossing_lower_without_collision_is_keep_speed_value(local_goal_m: float | None) -> None:
    sim = Simulator()
    st = open_road_state(sim, speed=10.0)
    m = _model(ego=st.ego[0], lower_bound="crossing", local_goal_m=local_goal_m)
    # To the route's goal (its 3 m radius off), or to the local goal 25 m on.
    rem = m.world.remaining_m - 3.0 if local_goal_m is None else 25.0
    assert m.world.remaining_m - 3.0 > 25.0
    k = math.ceil(rem / 2.5)
    rw = m.sim_config.reward
    r_speed = rw.speed * (10.0 - 13.89) / 13.89
    expect = r_speed * (1 - GAMMA**k) / (1 - GAMMA) + GAMMA ** (k - 1) * rw.goal
    assert m.lower_tr_states(m.pack(st))[0] == pytest.approx(expect, rel=1e-12)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_local_goal_ends_a_scenario_with_the_goal_reward(backend: str) -> None:
    """A scenario whose ego passes 25 m from the root ends with the goal reward on top of
    the simulator's step reward; one short of it goes on; the upper bound counts the
    fewest steps to the local goal, by hand."""
    sim = Simulator(backend=backend)
    st = open_road_state(sim, speed=10.0).repeat(2)
    root_s = float(st.ego[0, Ego.S])
    m = DrivingModel(
        DrivingWorld.from_layout("S1", st.ego[0], 0.0), None,
        DrivingModelConfig(speed_fail_prob=0.0, use_proposals=False), sim, discount=GAMMA,
    )  # fmt: skip
    assert m.local_goal_s == pytest.approx(root_s + 25.0)
    # One scenario 1 m before the local goal (a 2.5 m step takes it past), one 4 m before.
    st.ego[0, Ego.S] = root_s + 24.0
    st.ego[1, Ego.S] = root_s + 21.0
    acts = np.array([Action.MAINTAIN, Action.MAINTAIN])
    out = m.step(m.pack(st), acts, np.full((2, m.num_random), 0.5), depth=0)
    ref = sim.step(st, acts, pure_pursuit(st.ego, layout("S1").route, sim.config.ego))
    assert not (ref.terminated | ref.truncated).any()
    np.testing.assert_array_equal(out.terminal, [True, False])
    bonus = np.array([sim.config.reward.goal, 0.0])
    np.testing.assert_allclose(out.rewards, ref.reward + bonus, atol=1e-12)
    # U at full acceleration from 10 m/s (2.67 m in a step): 1 m before the local goal one
    # step (the goal reward undiscounted), 4 m before two.
    goal = sim.config.reward.goal
    np.testing.assert_allclose(m.upper_heuristic_states(m.pack(st)), [goal, GAMMA * goal])
    # Without a local goal, nothing ends.
    off = DrivingModel(m.world, None, DrivingModelConfig(local_goal_m=None, speed_fail_prob=0.0,
                       use_proposals=False), sim, discount=GAMMA)  # fmt: skip
    assert off.local_goal_s == math.inf
    assert not off.step(m.pack(st), acts, np.full((2, m.num_random), 0.5), 0).terminal.any()
    with pytest.raises(ValueError, match="local_goal_m"):
        DrivingModelConfig(local_goal_m=0.0)


def test_lower_bound_option_is_checked() -> None:
    with pytest.raises(ValueError, match="lower_bound"):
        DrivingModelConfig(lower_bound="optimistic")


@pytest.mark.parametrize("scene_id", ["S1/test/0100", "S4/test/0900", "S9/test/0300"])
def test_upper_bound_dominates_realised_returns(scene_id: str) -> None:
    sim = Simulator()
    st = sim.reset([parse_scene_id(scene_id)])
    m = _model(scene_id.split("/")[0], st.ego[0])
    uppers, rewards = [], []
    obs = sim.observe(st)
    while not st.done[0]:
        uppers.append(m.upper_heuristic_states(m.pack(st))[0])
        acc, steer = reactive_action(
            sim, ReactiveConfig(), st.ego, st.route, obs.exo_pos, obs.visible
        )
        res = sim.step(st, acc, steer)
        rewards.append(float(res.reward[0]))
        st = res.state
        obs = sim.observe(st)
    returns = np.zeros(len(rewards) + 1)
    for t in range(len(rewards) - 1, -1, -1):
        returns[t] = rewards[t] + GAMMA * returns[t + 1]
    assert (np.asarray(uppers) >= returns[:-1] - 1e-9).all()
    assert uppers[0] > 0.2  # not trivially loose: the goal is reachable in time


def test_obs_keys_share_bins() -> None:
    v = np.array([2.0, 2.5, 2.0, 4.0])
    xy = np.array([[[10.2, 3.3]], [[10.9, 3.9]], [[11.1, 3.3]], [[10.2, 3.3]]])
    present = np.ones((4, 1), bool)
    k = obs_keys(v, xy, present)
    assert k.dtype == np.int64
    assert k[0] == k[1]  # same speed bin (1.389-2.778) and same 1 m cells
    assert k[0] != k[2]  # x cell differs
    assert k[0] != k[3]  # speed bin differs
    absent = obs_keys(v[:1], xy[:1], np.zeros((1, 1), bool))
    assert absent[0] != k[0]


def test_sampled_scenarios_follow_the_belief_and_hide_pedestrians() -> None:
    sim = Simulator()
    st = sim.reset([parse_scene_id("S3/test/0100")])
    st.ego[0, Ego.X] = 50.0
    st.ego[0, Ego.S] = 50.0
    belief = IntentionBelief(2)
    belief.update(np.array([[60.0, -6.0], [0.0, 0.0]]), np.array([True, False]))
    belief.update(np.array([[60.0, -6.3], [0.0, 0.0]]), np.array([True, False]))
    world = DrivingWorld.from_layout("S3", st.ego[0], 0.0)
    m = DrivingModel(world, belief, DrivingModelConfig(), sim, GAMMA)
    assert m.hidden.count >= 1
    batch = m.sample_scenarios(400, np.random.default_rng(1))
    exo = m.layout.exo_view(batch.states)
    np.testing.assert_allclose(exo[:, 0, [Exo.X, Exo.Y]], [[60.0, -6.3]] * 400)
    hidden = exo[:, 1, Exo.PRESENT] > 0.5
    assert 0.2 < hidden.mean() < 0.4  # hidden_prob = 0.3
    assert (exo[hidden, 1, Exo.PHASE] == Phase.PRE).all()
    np.testing.assert_allclose(batch.weights, 1.0)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_forbidden_commands_end_with_the_crash_penalty(backend: str) -> None:
    """The reference's forbidden actions: DECELERATE at standstill and ACCELERATE at top
    speed end the scenario with the crash penalty at that speed; MAINTAIN goes on."""
    sim = Simulator(backend=backend)
    st = open_road_state(sim, speed=0.0).repeat(4)
    vmax = sim.config.ego.max_speed_mps
    st.ego[2:, Ego.SPEED] = vmax
    m = DrivingModel(
        DrivingWorld.from_layout("S1", st.ego[0], 0.0), None,
        DrivingModelConfig(speed_fail_prob=0.0, use_proposals=False), sim, discount=GAMMA,
    )  # fmt: skip
    acts = np.array([Action.DECELERATE, Action.MAINTAIN, Action.ACCELERATE, Action.MAINTAIN])
    out = m.step(m.pack(st), acts, np.full((4, m.num_random), 0.5), depth=0)
    rw = sim.config.reward
    np.testing.assert_array_equal(out.terminal, [True, False, True, False])
    assert out.rewards[0] == pytest.approx(-rw.crash * (rw.crash_base + rw.crash_offset**1.4))
    assert out.rewards[2] == pytest.approx(-rw.crash * (rw.crash_base + 1.5**1.4))
    off = DrivingModel(m.world, None, DrivingModelConfig(
        forbid_idle_changes=False, speed_fail_prob=0.0, use_proposals=False), sim, GAMMA)
    assert not off.step(m.pack(st), acts, np.full((4, m.num_random), 0.5), 0).terminal.any()


def test_model_steps_the_reference_planner_reward() -> None:
    """``reward="reference"``: the env's goal and crash weights, -0.01 for both speed
    changes, the 0.5 / 100 speed weight, no near-miss term; ``"env"`` keeps the env's."""
    from envs.config import DEFAULT_CONFIG
    from planners.driving.model import model_sim_config

    env = DEFAULT_CONFIG
    ref = model_sim_config(env, DrivingModelConfig()).reward
    assert (ref.goal, ref.crash, ref.crash_exponent) == (
        env.reward.goal, env.reward.crash, env.reward.crash_exponent
    )
    assert ref.near_miss == 0.0 and ref.speed == pytest.approx(0.005)
    assert ref.action_cost(Action.DECELERATE) == ref.action_cost(Action.ACCELERATE) == 0.01
    # Standing still costs the model 0.005 per step (the env's hybrid reward: 7e-4).
    assert ref.speed_term(0.0, 13.89) == pytest.approx(-0.005)
    assert env.reward.speed_term(0.0, 13.89) == pytest.approx(-0.5 * 13.89 / 10_000)
    assert model_sim_config(env, DrivingModelConfig(reward="env")) is env
    with pytest.raises(ValueError, match="reward"):
        DrivingModelConfig(reward="nosuch")


def test_grip_speed_profile_by_hand() -> None:
    """A 40 m straight, then a quarter circle of radius 6 m: at the arc the grip speed
    sqrt(a_lat R); d metres before it sqrt(a_lat R + 2 b d), b the DECELERATE rate."""
    sim = Simulator()
    a_lat, b = sim.config.ego.max_lateral_accel_mps2, 5.556
    straight = np.stack([np.arange(0.0, 40.0, 0.5), np.zeros(80)], axis=1)
    th = np.linspace(0.0, np.pi / 2, 48)
    arc = np.stack([40.0 + 6.0 * np.sin(th), -6.0 + 6.0 * np.cos(th)], axis=1)
    path = np.concatenate([straight, arc[1:]])
    s, v = grip_speed_profile(path, np.array([10.0, 0.0]), 100.0, sim.config)
    assert s[0] == pytest.approx(100.0) and np.all(np.diff(s) > 0)
    v_arc = math.sqrt(a_lat * 6.0)
    on_arc = profile_speed(s, v, np.array([100.0 + 30.0 + 3.0]))[0]  # 3 m into the arc
    assert on_arc == pytest.approx(v_arc, rel=0.02)
    before = profile_speed(s, v, np.array([100.0 + 10.0]))[0]  # 20 m before the arc
    assert before == pytest.approx(math.sqrt(v_arc**2 + 2 * b * 20.0), rel=0.02)
    assert np.isinf(profile_speed(*grip_speed_profile(straight, straight[0], 0.0, sim.config),
                                  np.array([5.0]))[0])  # fmt: skip


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_local_goal_too_fast_for_the_corner_ends_off_road(backend: str) -> None:
    """S9: a scenario reaching its local goal faster than the corner ahead allows ends with
    the off-road penalty, one slow enough with the goal reward; without the grip check
    both get the goal reward."""
    sim = Simulator(backend=backend)
    st = sim.reset([parse_scene_id("S9/test/0000")]).repeat(2)
    st.exo[:, :, Exo.PRESENT] = 0.0
    root = st.ego[0].copy()
    # The corner spans S = 12-22 m; a local goal 14 m from the start lies inside it.
    cfg = {"speed_fail_prob": 0.0, "use_proposals": False, "local_goal_m": 14.0}
    m = DrivingModel(DrivingWorld.from_layout("S9", root, 0.0), None,
                     DrivingModelConfig(**cfg), sim, discount=GAMMA)  # fmt: skip
    s_prof, v_prof = m.grip_profile()
    assert v_prof.min() < 8.0  # the corner binds
    # Both scenarios 1 m short of the local goal (a step crosses it); one at 13 m/s, one
    # at 4 m/s, on the route where they are (S only moves the goal, not the ego).
    st.ego[:, Ego.S] = root[Ego.S] + 13.5
    st.ego[0, Ego.SPEED], st.ego[1, Ego.SPEED] = 13.0, 4.0
    v_there = profile_speed(s_prof, v_prof, root[Ego.S] + np.array([14.5, 16.75]))
    assert (v_there < 13.0).all() and (v_there > 4.0).all()
    acts = np.array([Action.MAINTAIN, Action.MAINTAIN])
    u = np.full((2, m.num_random), 0.5)
    out = m.step(m.pack(st), acts, u, depth=0)
    ref = sim.step(st, acts, pure_pursuit(st.ego, layout("S9").route, sim.config.ego))
    rw = sim.config.reward
    np.testing.assert_array_equal(out.terminal, [True, True])
    np.testing.assert_allclose(out.rewards - ref.reward, [-rw.off_road, rw.goal], atol=1e-12)
    off = DrivingModel(m.world, None, DrivingModelConfig(local_goal_grip=False, **cfg), sim, GAMMA)
    np.testing.assert_allclose(off.step(m.pack(st), acts, u, 0).rewards - ref.reward, rw.goal)


def test_lower_bound_capped_where_the_car_cannot_slow_down_for_the_corner() -> None:
    """S9, 2 m before the corner: at 13 m/s no braking makes the corner (grip speed 6.9
    m/s), so L_tr is at most one decision's speed term and then the off-road penalty; at
    4 m/s the head-on bound stands; without the grip check nothing is capped."""
    sim = Simulator()
    st = sim.reset([parse_scene_id("S9/test/0000")]).repeat(2)
    st.exo[:, :, Exo.PRESENT] = 0.0
    m = _model("S9", st.ego[0].copy())
    st.ego[:, Ego.S] = 10.0
    st.ego[0, Ego.SPEED], st.ego[1, Ego.SPEED] = 13.0, 4.0
    rw, vmax = m.sim_config.reward, 13.89
    capped = m.lower_tr_states(m.pack(st))
    assert capped[0] == pytest.approx(rw.speed * (13.0 - vmax) / vmax - GAMMA * rw.off_road)
    raw = _model("S9", m.world.ego, local_goal_grip=False).lower_tr_states(m.pack(st))
    assert capped[1] == raw[1] and raw[0] > capped[0] + 0.5


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_local_goal_plus_lower_bound_sees_a_pedestrian_beyond_it(backend: str) -> None:
    """``local_goal_value="goal+lower"``: at the local goal a scenario gets the goal reward
    plus gamma L_tr of the state reached; with a pedestrian walking into the lane 10 m
    beyond, that is far below the plain goal reward; on an empty road both agree to L_tr's
    few-thousandths."""
    sim = Simulator(backend=backend)
    st = open_road_state(sim, speed=10.0).repeat(2)
    root = st.ego[0].copy()
    st.ego[:, Ego.S] = root[Ego.S] + 24.0  # a 2.5 m step reaches the local goal
    st.ego[:, Ego.X] = 24.0
    place_pedestrian(st, 36.5, 3.0, yaw=-math.pi / 2)
    st.exo[0, 0, [Exo.VX, Exo.VY, Exo.SPEED]] = [0.0, -1.5, 1.5]
    st.exo[0, 0, Exo.PHASE] = Phase.CROSS
    st.exo[0, 0, [Exo.CROSS_DX, Exo.CROSS_DY, Exo.CROSS_SPEED, Exo.CROSS_LEFT]] = [0, -1, 1.5, 9]
    st.exo[1, 0, Exo.PRESENT] = 0.0  # scenario 1: nobody
    world = DrivingWorld.from_layout("S1", root, 0.0)
    cfg = {"speed_fail_prob": 0.0, "use_proposals": False, "heading_noise_rad": 0.0}
    plain = DrivingModel(world, None, DrivingModelConfig(**cfg), sim, GAMMA)
    both = DrivingModel(world, None, DrivingModelConfig(local_goal_value="goal+lower", **cfg),
                        sim, GAMMA)  # fmt: skip
    packed = plain.pack(st, goal_heading=np.full((2, plain.layout.num_exo), -math.pi / 2))
    acts = np.array([Action.MAINTAIN, Action.MAINTAIN])
    u = np.full((2, plain.num_random), 0.5)
    a, b = plain.step(packed, acts, u, 0), both.step(packed, acts, u, 0)
    np.testing.assert_array_equal(a.terminal, [True, True])
    np.testing.assert_array_equal(b.terminal, [True, True])
    expect = a.rewards + GAMMA * both.lower_tr_states(a.next_states)
    np.testing.assert_allclose(b.rewards, expect, atol=1e-12)
    assert b.rewards[0] < a.rewards[0] - 1.0  # the pedestrian ahead: a crash-sized term
    assert abs(b.rewards[1] - a.rewards[1]) < 0.05
    with pytest.raises(ValueError, match="local_goal_value"):
        DrivingModelConfig(local_goal_value="nosuch")
