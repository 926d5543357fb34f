"""The training issue's acceptance measures against hand-computed cases."""

import math

import numpy as np
import pytest

from envs.actions import Action
from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.analysis.acceptance import (
    ConstantActionAgent,
    discounted_returns,
    dropout_spread_stats,
    lane_entry_speed,
    measure_episodes,
    rank,
    route_frame,
    spearman,
    value_return_by_outcome,
)

# An L-shaped route: 10 m along +x, then 10 m along -y (a right turn).
ROUTE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, -10.0]])


def test_route_frame_on_both_legs():
    along, lat = route_frame(ROUTE, np.array([[4.0, 1.0], [4.0, -0.5], [11.0, -6.0]]))
    # (4, 1): 4 m along the first leg, 1 m to its left; (11, -6): 16 m along, 1 m off
    # the second leg, which heads -y, so +x is on its left.
    np.testing.assert_allclose(along, [4.0, 4.0, 16.0])
    np.testing.assert_allclose(lat, [1.0, -0.5, 1.0])


def test_lane_entry_speed_first_entry_ahead():
    t = 5
    ego = np.stack([np.arange(t) * 1.0, np.zeros(t)], -1)  # x = 0, 1, 2, 3, 4
    speed = np.array([4.0, 5.0, 6.0, 7.0, 8.0])
    # Pedestrian 0 walks in from y = 4 at x = 8: lateral 4, 3, 2, 1.5, 1 -> in the lane
    # (|lat| <= 1.75) from t = 3. Pedestrian 1 is in the lane from the start (no entry).
    p0 = np.stack([np.full(t, 8.0), np.array([4.0, 3.0, 2.0, 1.5, 1.0])], -1)
    p1 = np.stack([np.full(t, 6.0), np.zeros(t)], -1)
    peds = np.stack([p0, p1], 1)
    mask = np.ones((t, 2), bool)
    assert lane_entry_speed(ROUTE, ego, speed, peds, mask) == 7.0
    # A pedestrian entering behind the ego does not count.
    behind = peds.copy()
    behind[:, 0, 0] = -3.0
    assert lane_entry_speed(ROUTE, ego, speed, behind[:, :1], mask[:, :1]) is None
    # Appearing inside the lane (absent before) is not an entry.
    late = mask.copy()
    late[:3, 0] = False
    assert lane_entry_speed(ROUTE, ego, speed, peds[:, :1], late[:, :1]) is None


def test_discounted_returns():
    np.testing.assert_allclose(discounted_returns([1.0, 0.0, 2.0], 0.5), [1.5, 1.0, 2.0])


def test_rank_and_spearman():
    np.testing.assert_allclose(rank(np.array([3.0, 1.0, 3.0, 2.0])), [2.5, 0.0, 2.5, 1.0])
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    # ranks (0,1,2,3,4) vs (1,0,2,4,3): 1 - 6 sum d^2 / (n (n^2 - 1)) = 1 - 6*4/120 = 0.8
    assert spearman(x, np.array([2.0, 1.0, 3.0, 5.0, 4.0])) == pytest.approx(0.8)


def test_dropout_spread_stats_by_hand():
    mu = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    sd = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    g = np.array([0.1, -0.3, 0.5, 1.3, 0.8, 1.5])  # errors 0.1, 0.3, 0.5, 0.3, 0.2, 0.5
    crash = np.array([False, False, True, False, False, True])
    s = dropout_spread_stats(mu, sd, g, crash, bins=2)
    assert s["n"] == 6
    assert s["err_over_sd"] == pytest.approx((1.9 / 6) / (2.1 / 6))
    assert s["sd_crash"] == pytest.approx(0.45)
    assert s["err_crash"] == pytest.approx(0.5)
    assert s["sd_other"] == pytest.approx(0.3)
    # Within the mu = 0 bin sd and error rank alike (r = 1); in the mu = 1 bin the scaled
    # ranks are sd (0, .5, 1) and err (.5, 0, 1): pooled Pearson of
    # (0,.5,1,0,.5,1) with (0,.5,1,.5,0,1).
    a = np.array([0, 0.5, 1, 0, 0.5, 1])
    b = np.array([0, 0.5, 1, 0.5, 0, 1])
    assert s["spearman_sd_err_within_mu_deciles"] == pytest.approx(np.corrcoef(a, b)[0, 1])
    assert s["spearman_sd_mu"] > 0.8


def test_always_accelerate_measures_a_real_episode():
    sim = Simulator()
    sc = scenes(["S1"], "calibration", limit=1)
    agent = ConstantActionAgent(sim, int(Action.ACCELERATE))
    m = measure_episodes(agent, sc, sim, gamma=1.0)[0]
    assert len(m.values) == len(m.returns) > 0
    assert np.isnan(m.values).all()  # no critic
    # undiscounted, G_0 is the episode's return as the loop sums it
    assert m.returns[0] == pytest.approx(m.ret, abs=1e-9)
    assert math.isfinite(m.ret)


def test_rescore_reward_equals_the_simulator_under_the_other_reward():
    from dataclasses import replace

    from envs.config import DEFAULT_CONFIG, RewardConfig
    from hyplan.analysis.acceptance import rescore_reward

    src, dst = RewardConfig(), RewardConfig.reference()
    a = Simulator(DEFAULT_CONFIG)
    b = Simulator(replace(DEFAULT_CONFIG, reward=dst))
    rng = np.random.default_rng(3)
    checked = 0
    for sc in scenes(["S1", "S4"], "calibration", limit=2):
        sa, sb = a.reset([sc]), b.reset([sc])
        while not sa.done[0]:
            acc = np.array([rng.choice(3, p=[0.2, 0.3, 0.5])])
            ra, rb = a.step(sa, acc, np.zeros(1)), b.step(sb, acc, np.zeros(1))
            comps = {k: float(v[0]) for k, v in ra.components.items()}
            assert rescore_reward(comps, int(acc[0]), src, dst) == pytest.approx(
                float(rb.reward[0]), abs=1e-12)
            sa, sb = ra.state, rb.state
            checked += 1
    assert checked > 20
    with pytest.raises(ValueError, match="near-miss rule"):
        rescore_reward({}, 0, dst, RewardConfig.legacy())


def test_root_mc_probe_spreads_and_restores_the_dropout():
    import torch

    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
    from hyplan.analysis.acceptance import root_mc_probe
    from hyplan.models.navppo import NavPPO

    torch.manual_seed(0)
    net = NavPPO()
    net.eval()
    sim = Simulator()
    cfg = HyPlanConfig.for_training(num_scenarios=10, time_budget_s=1.0, max_trials=1,
                                    sample_action=False)  # fmt: skip
    agent = HyPlanAgent(net, cfg, sim.config)
    sc = scenes(["S1"], "calibration", limit=1)
    ten = measure_episodes(agent, sc, sim, mc_probe=root_mc_probe(10))[0]
    assert len(ten.mc_mean) == len(ten.mc_std) == len(ten.values) > 0
    assert (ten.mc_std > 0).all()  # p = 0.5 dropout: ten passes disagree
    assert not net.mc_dropout_active  # switched back off after each probe
    # the dropout mean scatters around the deterministic root value, within a few sd
    z = (ten.mc_mean - ten.values) / (ten.mc_std / np.sqrt(10))
    assert np.median(np.abs(z)) < 3.0


def test_value_return_by_outcome_by_hand():
    # two goal episodes' decisions, one timeout's, one crash's (its value stays high)
    v = np.array([0.2, 0.4, 0.6, 0.3, 0.3, 0.5, 0.5, np.nan])
    g = np.array([0.3, 0.5, 0.6, -0.1, -0.2, -1.5, -1.6, 0.0])
    crash = np.array([0, 0, 0, 0, 0, 1, 1, 0], bool)
    goal = np.array([1, 1, 1, 0, 0, 0, 0, 1], bool)
    s = value_return_by_outcome(v, g, crash, goal)
    ok = slice(0, 7)
    assert s["r_all"] == pytest.approx(np.corrcoef(v[ok], g[ok])[0, 1])
    assert s["r_without_crash"] == pytest.approx(np.corrcoef(v[:5], g[:5])[0, 1])
    assert s["r_goal"] == pytest.approx(np.corrcoef(v[:3], g[:3])[0, 1])
    assert s["r_goal"] > 0.9 and s["r_all"] < 0.2  # the crash decisions cost the r
    assert s["share_crash"] == pytest.approx(2 / 7) and s["share_timeout"] == pytest.approx(2 / 7)
    assert s["value_crash"] == pytest.approx(0.5) and s["return_crash"] == pytest.approx(-1.55)
    assert s["value_goal"] == pytest.approx(0.4) and s["return_timeout"] == pytest.approx(-0.15)
