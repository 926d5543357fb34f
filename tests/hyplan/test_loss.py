"""Planner-ratio PPO loss, recurrent GAE and the baseline losses against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.modules import ProbabilisticActor, set_recurrent_mode
from torchrl.objectives.value import GAE

from envs.config import DISCOUNT
from envs.state import Ego
from envs.torchrl_env import CTS2Env
from hyplan.keys import PLANNER_PI_KEY
from hyplan.loss import (
    BaselineLossConfig,
    HyPlanLossConfig,
    PlannerRatioPPOLoss,
    SharedTrunkClipPPOLoss,
    compute_advantage,
    make_gae,
    make_hyplan_loss,
    make_nava2c_loss,
    make_navppo_baseline_loss,
    total_loss,
)
from hyplan.models.navppo import CELL_KEY, HIDDEN_KEY, NavPPOModules, make_navppo

torch.set_num_threads(1)
H = 128
GAMMA, LMBDA = 0.99, 0.9


# -- a linear actor-critic with known weights, for the hand computations ---------------


def _stub(w_actor: np.ndarray, b_actor: np.ndarray, w_critic: np.ndarray, b_critic: float):
    lin_a = nn.Linear(w_actor.shape[1], 3)
    lin_c = nn.Linear(w_critic.shape[0], 1)
    with torch.no_grad():
        lin_a.weight.copy_(torch.as_tensor(w_actor))
        lin_a.bias.copy_(torch.as_tensor(b_actor))
        lin_c.weight.copy_(torch.as_tensor(w_critic)[None])
        lin_c.bias.fill_(b_critic)
    actor = ProbabilisticActor(
        TensorDictModule(lin_a, in_keys=["obs"], out_keys=["logits"]),
        in_keys=["logits"],
        out_keys=["acc"],
        distribution_class=CategoricalDist,
        return_log_prob=True,
        log_prob_key="acc_log_prob",
    )
    critic = TensorDictModule(lin_c, in_keys=["obs"], out_keys=["state_value"])
    return actor, critic


def _log_softmax(x: np.ndarray) -> np.ndarray:
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def test_every_term_against_hand_computation() -> None:
    rng = np.random.default_rng(0)
    w_a, b_a = rng.normal(size=(3, 2)), rng.normal(size=3)
    w_c, b_c = rng.normal(size=2), 0.3
    obs = rng.normal(size=(4, 2))
    acc = np.array([0, 2, 1, 2])
    planner = np.array([[0.7, 0.2, 0.1], [0.05, 0.05, 0.9], [0.3, 0.4, 0.3], [0.6, 0.3, 0.1]])
    adv = np.array([1.5, -0.7, 0.4, -2.0])
    target = np.array([0.2, -1.0, 0.5, 3.0])
    cfg = HyPlanLossConfig(clip_epsilon=0.2, critic_coef=0.5, l2_coef=1e-3, lmbda=LMBDA)
    actor, critic = _stub(w_a, b_a, w_c, b_c)
    loss = PlannerRatioPPOLoss(actor, critic, cfg)
    td = TensorDict(
        {
            "obs": torch.as_tensor(obs, dtype=torch.float32),
            "acc": torch.as_tensor(acc),
            PLANNER_PI_KEY: torch.as_tensor(planner, dtype=torch.float32),
            "advantage": torch.as_tensor(adv, dtype=torch.float32)[:, None],
            "value_target": torch.as_tensor(target, dtype=torch.float32)[:, None],
        },
        [4],
    )
    out = loss(td)

    w_a32, b_a32 = w_a.astype(np.float32), b_a.astype(np.float32)  # the weights as stored
    w_c32, b_c32 = w_c.astype(np.float32), np.float32(b_c)
    logp = _log_softmax(obs @ w_a32.T.astype(np.float64) + b_a32)
    rho = np.exp(logp[np.arange(4), acc]) / planner[np.arange(4), acc]
    clipped = np.clip(rho, 0.8, 1.2)
    j_pi = np.minimum(rho * adv, clipped * adv).mean()
    value = obs @ w_c32.astype(np.float64) + b_c32
    critic_term = 0.5 * ((value - target) ** 2).mean()
    l2 = 1e-3 * (
        (w_a32.astype(np.float64) ** 2).sum()
        + (b_a32.astype(np.float64) ** 2).sum()
        + (w_c32.astype(np.float64) ** 2).sum()
        + float(b_c32) ** 2
    )
    probs = np.exp(logp)
    entropy = -(probs * logp).sum(-1).mean()
    kl = (probs * (logp - np.log(planner))).sum(-1).mean()
    assert 0 < (np.abs(rho - 1) > 0.2).sum() < 4  # the batch exercises both branches

    assert out["loss_objective"].item() == pytest.approx(-j_pi, abs=1e-6)
    assert out["loss_critic"].item() == pytest.approx(critic_term, abs=1e-6)
    assert out["loss_l2"].item() == pytest.approx(l2, abs=1e-6)
    assert out["ratio_mean"].item() == pytest.approx(rho.mean(), abs=1e-6)
    assert out["ratio_max"].item() == pytest.approx(rho.max(), abs=1e-6)
    assert out["clip_fraction"].item() == pytest.approx((np.abs(rho - 1) > 0.2).mean())
    assert out["entropy"].item() == pytest.approx(entropy, abs=1e-6)
    assert out["kl_planner"].item() == pytest.approx(kl, abs=1e-6)
    assert "loss_entropy" not in out  # the paper's loss has no entropy term
    total = total_loss(out).item()
    assert total == pytest.approx(-j_pi + critic_term + l2, abs=1e-6)


def test_critic_term_is_c_times_mean_squared_advantage_at_the_first_epoch() -> None:
    # value_target = A + V_old: at theta = theta_old the regression equals c E[A^2].
    rng = np.random.default_rng(1)
    actor, critic = _stub(rng.normal(size=(3, 2)), rng.normal(size=3), rng.normal(size=2), 0.0)
    obs = torch.as_tensor(rng.normal(size=(6, 2)), dtype=torch.float32)
    adv = torch.as_tensor(rng.normal(size=(6, 1)), dtype=torch.float32)
    with torch.no_grad():
        v_old = critic(TensorDict({"obs": obs}, [6]))["state_value"]
    td = TensorDict(
        {
            "obs": obs,
            "acc": torch.zeros(6, dtype=torch.long),
            PLANNER_PI_KEY: torch.full((6, 3), 1 / 3),
            "advantage": adv,
            "value_target": adv + v_old,
        },
        [6],
    )
    out = PlannerRatioPPOLoss(actor, critic, HyPlanLossConfig(critic_coef=0.5))(td)
    assert out["loss_critic"].item() == pytest.approx(0.5 * (adv**2).mean().item(), rel=1e-5)


@pytest.mark.parametrize("advantage", [1.0, -1.0])
def test_gradient_step_moves_log_prob_with_the_advantage_sign(advantage: float) -> None:
    actor, critic = _stub(np.zeros((3, 2)), np.zeros(3), np.zeros(2), 0.0)
    td = TensorDict(
        {
            "obs": torch.tensor([[1.0, -0.5]]),
            "acc": torch.tensor([2]),
            PLANNER_PI_KEY: torch.full((1, 3), 1 / 3),  # rho = 1: inside the clip range
            "advantage": torch.tensor([[advantage]]),
            "value_target": torch.zeros(1, 1),
        },
        [1],
    )
    loss = PlannerRatioPPOLoss(actor, critic, HyPlanLossConfig(l2_coef=0.0))

    def log_prob() -> float:
        with torch.no_grad():
            return actor.get_dist(td.copy()).log_prob(td["acc"]).item()

    before = log_prob()
    opt = torch.optim.SGD(actor.parameters(), lr=0.1)
    loss(td)["loss_objective"].backward()
    opt.step()
    after = log_prob()
    assert math.copysign(1.0, after - before) == math.copysign(1.0, advantage)
    assert abs(after - before) > 1e-3


def test_clipped_ratio_gives_no_policy_gradient() -> None:
    actor, critic = _stub(np.zeros((3, 2)), np.zeros(3), np.zeros(2), 0.0)
    td = TensorDict(
        {
            "obs": torch.tensor([[1.0, -0.5]]),
            "acc": torch.tensor([0]),
            # pi_psi(0) = 1/3, planner 0.2: rho = 1.67 > 1.2 with A > 0, so the clip binds.
            PLANNER_PI_KEY: torch.tensor([[0.2, 0.4, 0.4]]),
            "advantage": torch.tensor([[1.0]]),
            "value_target": torch.zeros(1, 1),
        },
        [1],
    )
    loss = PlannerRatioPPOLoss(actor, critic, HyPlanLossConfig(l2_coef=0.0))
    out = loss(td)
    assert out["loss_objective"].item() == pytest.approx(-1.2, abs=1e-6)
    assert out["clip_fraction"].item() == 1.0
    out["loss_objective"].backward()
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in actor.parameters())


def test_planner_pi_with_a_zero_entry_is_refused() -> None:
    actor, critic = _stub(np.zeros((3, 2)), np.zeros(3), np.zeros(2), 0.0)
    td = TensorDict(
        {
            "obs": torch.zeros(1, 2),
            "acc": torch.tensor([0]),
            PLANNER_PI_KEY: torch.tensor([[0.0, 0.5, 0.5]]),
            "advantage": torch.ones(1, 1),
            "value_target": torch.zeros(1, 1),
        },
        [1],
    )
    with pytest.raises(ValueError, match="planner_pi"):
        PlannerRatioPPOLoss(actor, critic)(td)


# -- NavPPO episodes -----------------------------------------------------------------


def _obs(g: torch.Generator) -> dict[str, torch.Tensor]:
    ego = torch.rand(len(Ego), generator=g)
    return {
        "intention_image": torch.randint(0, 256, (84, 84, 3), generator=g).to(torch.uint8),
        "prev_reward": torch.randn(1, generator=g),
        "prev_acc": torch.randint(0, 3, (), generator=g),
        "ego": ego,
    }


def _rollout(
    m: NavPPOModules, rewards: list[float], ends: dict[int, str], seed: int = 0
) -> TensorDict:
    """A [T] batch as a collector writes it: step t ends an episode where ``ends[t]`` is
    "terminated" or "truncated"; the next step then starts a fresh one (is_init, zero
    state). ``planner_pi`` is the actor's own policy, so the first-epoch ratio is 1."""
    g = torch.Generator().manual_seed(seed)
    steps = []
    cur, init = _obs(g), True
    h = c = torch.zeros(1, H)
    for t, r in enumerate(rewards):
        td = TensorDict({**cur, "is_init": torch.tensor([init]), HIDDEN_KEY: h, CELL_KEY: c}, [])
        with torch.no_grad():
            m.actor(td)
        end = ends.get(t)
        nxt = _obs(g)
        td["next"] = TensorDict(
            {
                **nxt,
                "is_init": torch.tensor([False]),
                "reward": torch.tensor([r]),
                "done": torch.tensor([end is not None]),
                "terminated": torch.tensor([end == "terminated"]),
                HIDDEN_KEY: td["next", HIDDEN_KEY],
                CELL_KEY: td["next", CELL_KEY],
            },
            [],
        )
        td[PLANNER_PI_KEY] = torch.softmax(td["logits"], -1)
        steps.append(td)
        if end is not None:
            cur, init, h, c = _obs(g), True, torch.zeros(1, H), torch.zeros(1, H)
        else:
            cur, init, h, c = nxt, False, td["next", HIDDEN_KEY], td["next", CELL_KEY]
    return torch.stack(steps, 0)


def _slow_gae(m: NavPPOModules, ep: TensorDict) -> tuple[np.ndarray, np.ndarray]:
    """One step at a time: V(I_t, s_{t-1}, x_t) and V(I_{t+1}, s_t, x_{t+1}) by stepping
    the LSTM with the stored states, then the GAE recursion as in the paper."""
    t_len = ep.shape[0]
    v, v_next = np.zeros(t_len), np.zeros(t_len)
    keys = ["intention_image", "prev_reward", "prev_acc", "ego", HIDDEN_KEY, CELL_KEY]
    with torch.no_grad():
        for t in range(t_len):
            root = ep[t].select(*keys, "is_init").clone()
            v[t] = m.critic(root)["state_value"].item()
            nxt = ep[t]["next"].select(*keys).clone()
            nxt["is_init"] = torch.tensor([False])
            v_next[t] = m.critic(nxt)["state_value"].item()
    r = ep["next", "reward"][:, 0].double().numpy()
    done = ep["next", "done"][:, 0].numpy()
    term = ep["next", "terminated"][:, 0].numpy()
    adv = np.zeros(t_len)
    running = 0.0
    for t in reversed(range(t_len)):
        delta = r[t] + GAMMA * (1.0 - term[t]) * v_next[t] - v[t]
        running = delta + GAMMA * LMBDA * (1.0 - done[t]) * running
        adv[t] = running
    return adv, adv + v


REWARDS = [0.0, 0.0, 1.0, 0.0, 0.5, -1.0, 0.0]
ENDS = {2: "terminated", 6: "truncated"}


@pytest.fixture(scope="module")
def modules() -> NavPPOModules:
    torch.manual_seed(0)
    return make_navppo()


def test_recurrent_gae_matches_slow_loop(modules: NavPPOModules) -> None:
    ep = _rollout(modules, REWARDS, ENDS)
    compute_advantage(ep, make_gae(modules.critic, GAMMA, LMBDA))
    adv, target = _slow_gae(modules, ep)
    np.testing.assert_allclose(ep["advantage"][:, 0].numpy(), adv, atol=2e-5)
    np.testing.assert_allclose(ep["value_target"][:, 0].numpy(), target, atol=2e-5)


def test_hyplan_loss_on_an_episode_reproduces_collection(modules: NavPPOModules) -> None:
    ep = _rollout(modules, REWARDS, ENDS, seed=1)
    loss = make_hyplan_loss(modules, HyPlanLossConfig(gamma=GAMMA, lmbda=LMBDA))
    compute_advantage(ep, loss.value_estimator)
    out = loss(ep)
    # The recurrent pass rebuilds the collection-time LSTM states, reset included, so the
    # learner's probabilities equal the planner_pi we stored from them: rho = 1, KL = 0.
    assert out["ratio_mean"].item() == pytest.approx(1.0, abs=1e-5)
    assert out["ratio_max"].item() == pytest.approx(1.0, abs=1e-5)
    assert abs(out["kl_planner"].item()) < 1e-5
    adv = ep["advantage"]
    assert out["loss_critic"].item() == pytest.approx(0.5 * (adv**2).mean().item(), rel=1e-4)
    # Without a precomputed advantage the loss runs the same estimator itself.
    again = loss(ep.exclude("advantage", "value_target"))
    assert again["loss_critic"].item() == pytest.approx(out["loss_critic"].item(), rel=1e-5)
    modules.net.zero_grad()
    total_loss(out).backward()
    net = modules.net
    for p in (
        net.encoder.module.cnn[0].weight,
        net.lstm.lstm.weight_hh_l0,
        net.actor_head.module.linear.weight,
        net.critic_head.module.linear.weight,
    ):
        assert p.grad is not None and p.grad.abs().max() > 0


def test_backpropagation_runs_through_time_and_stops_at_resets(modules: NavPPOModules) -> None:
    ep = _rollout(modules, REWARDS, ENDS, seed=2)
    prev_reward = ep["prev_reward"].clone().requires_grad_(True)
    ep["prev_reward"] = prev_reward
    with set_recurrent_mode(True), torch.no_grad():
        v = modules.critic(ep.clone())["state_value"]
    # Only step 2 has a critic error and no step has an advantage: any gradient on x_0
    # must come from V_2 through the LSTM state, i.e. from backpropagation through time.
    target = v.clone()
    target[2] += 1.0
    ep["value_target"], ep["advantage"] = target, torch.zeros_like(v)
    loss = make_hyplan_loss(modules, HyPlanLossConfig(l2_coef=0.0))
    (grad,) = torch.autograd.grad(total_loss(loss(ep)), prev_reward)
    assert grad[0].abs().item() > 0 and grad[1].abs().item() > 0
    assert grad[3:].abs().max().item() == 0
    # Across a reset nothing leaks: V_4 (episode 2, t >= 3) does not depend on episode 1.
    with set_recurrent_mode(True):
        values = modules.critic(ep.clone())["state_value"][:, 0]
    (grad_next,) = torch.autograd.grad(values[4], prev_reward)
    assert grad_next[:3].abs().max().item() == 0
    assert grad_next[3].abs().item() > 0


def test_navppo_baseline_clip_ppo(modules: NavPPOModules) -> None:
    ep = _rollout(modules, REWARDS, ENDS, seed=3)
    cfg = BaselineLossConfig()
    loss = make_navppo_baseline_loss(modules, cfg)
    assert loss.entropy_coeff.item() == pytest.approx(0.01)
    assert loss.critic_coeff.item() == pytest.approx(0.5)
    ref = compute_advantage(ep.clone(), make_gae(modules.critic, cfg.gamma, cfg.lmbda))
    with set_recurrent_mode(True), torch.no_grad():
        own = loss.value_estimator(ep.clone())
        out = loss(ep)
    torch.testing.assert_close(own["advantage"], ref["advantage"], atol=1e-5, rtol=1e-5)
    assert out["mean_ratio"].item() == pytest.approx(1.0, abs=1e-5)
    assert out["loss_entropy"].item() == pytest.approx(-0.01 * out["entropy"].item(), rel=1e-5)


def test_nava2c_monte_carlo_returns(modules: NavPPOModules) -> None:
    ep = _rollout(modules, REWARDS, ENDS, seed=4)
    loss = make_nava2c_loss(modules)
    with set_recurrent_mode(True), torch.no_grad():
        est = loss.value_estimator(ep.clone())
        out = loss(ep)
    # The first episode terminates at t = 2 with rewards (0, 0, 1): G = (g^2, g, 1).
    g = DISCOUNT  # the default of BaselineLossConfig.gamma
    assert BaselineLossConfig().gamma == HyPlanLossConfig().gamma == g
    np.testing.assert_allclose(est["value_target"][:3, 0].numpy(), [g**2, g, 1.0], atol=1e-5)
    # Entropy enters as a bonus (-coef * H), not a penalty (REFERENCE.md section 8).
    assert out["loss_entropy"].item() == pytest.approx(-0.01 * out["entropy"].item(), rel=1e-5)
    assert out["loss_entropy"].item() < 0


class _ZeroImage(Transform):
    """Stands in for the perception pipeline: a black intention image on every step."""

    def _call(self, td: TensorDictBase) -> TensorDictBase:
        td.set("intention_image", torch.zeros(*td.batch_size, 84, 84, 3, dtype=torch.uint8))
        return td

    def _reset(self, td: TensorDictBase, td_reset: TensorDictBase) -> TensorDictBase:
        return self._call(td_reset)

    def transform_observation_spec(self, spec: Composite) -> Composite:
        spec["intention_image"] = Bounded(0, 255, shape=(*spec.shape, 84, 84, 3), dtype=torch.uint8)
        return spec


def test_collector_batch_with_a_reset(modules: NavPPOModules) -> None:
    # CTS2Env + InitTracker + the LSTM primer in a TorchRL Collector; 130 steps hold more
    # than one 100-step (25 s) episode, so the batch has a reset in the middle.
    env = TransformedEnv(
        CTS2Env(num_scenes=None), Compose(InitTracker(), _ZeroImage(), modules.primer)
    )
    stand_in = TensorDictModule(
        lambda logits: (torch.softmax(logits, -1), torch.zeros(*logits.shape[:-1], 1)),
        in_keys=["logits"],
        out_keys=[PLANNER_PI_KEY, "steer"],
    )  # the planner's policy := the actor's, and straight steering
    collector = Collector(
        env, TensorDictSequential(modules.actor, stand_in), frames_per_batch=130, total_frames=130
    )
    data = next(iter(collector))
    collector.shutdown()
    assert data["is_init"][1:].any()
    loss = make_hyplan_loss(modules)
    compute_advantage(data, loss.value_estimator)
    out = loss(data)
    assert out["ratio_mean"].item() == pytest.approx(1.0, abs=1e-5)
    assert out["ratio_max"].item() == pytest.approx(1.0, abs=1e-5)


# -- [B, T] batches of the learners (num_envs slots, rollout_len steps) ---------------


def _linear_critic() -> TensorDictModule:
    """V(obs) = obs: the values are the numbers written into the batch."""
    lin = nn.Linear(1, 1)
    with torch.no_grad():
        lin.weight.fill_(1.0)
        lin.bias.zero_()
    return TensorDictModule(lin, in_keys=["obs"], out_keys=["state_value"])


def test_gae_over_slots_with_an_episode_boundary_by_hand() -> None:
    # gamma = lambda = 0.5 (gamma * lambda = 0.25). Slot 0 terminates at t = 1 (no
    # bootstrap, no carry) and starts a new episode at t = 2, cut by the batch end (it
    # bootstraps from V'_2). Slot 1 is truncated at t = 0 (bootstrap, no carry).
    #   slot 0: delta = (1 + .5*2 - 1, 1 + 0 - 2, 0 + .5*3 - 4) = (1, -1, -2.5)
    #           A = (1 + .25*(-1), -1, -2.5) = (0.75, -1, -2.5); G = A + V = (1.75, 1, 1.5)
    #   slot 1: delta = (0 + .5*4 - 2, .5 + .5*1 - 1, 1 + .5*2 - 1) = (0, 0, 1)
    #           A = (0, 0 + .25*1, 1) = (0, 0.25, 1); G = (2, 1.25, 2)
    v = torch.tensor([[1.0, 2.0, 4.0], [2.0, 1.0, 1.0]])
    v_next = torch.tensor([[2.0, 8.0, 3.0], [4.0, 1.0, 2.0]])  # 8: terminal, never used
    done = torch.tensor([[False, True, False], [True, False, False]])
    term = torch.tensor([[False, True, False], [False, False, False]])
    td = TensorDict(
        {
            "obs": v[..., None],
            "is_init": torch.tensor([[True, False, True], [False, True, False]])[..., None],
            "next": {
                "obs": v_next[..., None],
                "reward": torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.5, 1.0]])[..., None],
                "done": done[..., None],
                "terminated": term[..., None],
                "is_init": torch.zeros(2, 3, 1, dtype=torch.bool),
            },
        },
        [2, 3],
    )
    # The estimator of the baselines' losses: TorchRL's GAE with vmap off.
    gae = GAE(gamma=0.5, lmbda=0.5, value_network=_linear_critic(), average_gae=False,
              deactivate_vmap=True)  # fmt: skip
    compute_advantage(td, gae)
    expected_adv = [[0.75, -1.0, -2.5], [0.0, 0.25, 1.0]]
    expected_target = [[1.75, 1.0, 1.5], [2.0, 1.25, 2.0]]
    np.testing.assert_allclose(td["advantage"][..., 0].numpy(), expected_adv, atol=1e-6)
    np.testing.assert_allclose(td["value_target"][..., 0].numpy(), expected_target, atol=1e-6)


def _slots_mid_episode(m: NavPPOModules, t_len: int) -> TensorDict:
    """A [2, t_len] batch whose rows start mid-episode, each with its stored (non-zero)
    LSTM state: the second halves of two 2 * t_len rollouts with resets inside."""
    rows = [
        _rollout(m, [0.1 * (t % 3) for t in range(2 * t_len)], ends, seed=s)[t_len:]
        for s, ends in ((5, {1: "terminated", 9: "truncated"}), (6, {6: "terminated"}))
    ]
    return torch.stack(rows, 0)


def test_recurrent_gae_over_slots_starts_from_the_stored_state(modules: NavPPOModules) -> None:
    batch = _slots_mid_episode(modules, 6)  # slot 0: a reset at t = 4; slot 1: at t = 1
    assert batch[HIDDEN_KEY][:, 0].abs().min() > 0  # the rows do not start from zero
    assert bool(batch["is_init"][0, 4]) and bool(batch["is_init"][1, 1])
    compute_advantage(batch, make_gae(modules.critic, GAMMA, LMBDA))
    for b in range(2):
        adv, target = _slow_gae(modules, batch[b])
        np.testing.assert_allclose(batch["advantage"][b, :, 0].numpy(), adv, atol=2e-5)
        np.testing.assert_allclose(batch["value_target"][b, :, 0].numpy(), target, atol=2e-5)


@pytest.mark.parametrize("rows", [[0, 1], [1]])
def test_clip_ppo_on_slot_slices_reproduces_collection(modules: NavPPOModules, rows) -> None:
    # A minibatch of whole slots: the recurrent pass starts each row from its stored state
    # and resets at is_init, so the first-epoch ratio to the collected log-prob is 1.
    batch = _slots_mid_episode(modules, 6)
    loss = make_navppo_baseline_loss(modules)
    with set_recurrent_mode(True), torch.no_grad():
        loss.value_estimator(batch)
    out = loss(batch[torch.tensor(rows)])
    assert out["mean_ratio"].item() == pytest.approx(1.0, abs=1e-5)
    assert out["max_ratio"].item() == pytest.approx(1.0, abs=1e-5)


def test_batched_collector_slots_reproduce_collection(modules: NavPPOModules) -> None:
    # CTS2Env with 2 scene slots in the training's Collector, 3 batches of [2, 45] (a 25 s
    # episode is at most 100 steps): the later batches have rows that start mid-episode
    # and partial resets of one slot inside a row, so the primer's zero state of a reset
    # slot and the stored state of the others both enter the recurrent pass.
    torch.manual_seed(0)  # the sampled actions (and so the episode ends) do not depend on order
    env = TransformedEnv(
        CTS2Env(num_scenes=2), Compose(InitTracker(), _ZeroImage(), modules.primer.clone())
    )
    steer = TensorDictModule(lambda a: torch.zeros(*a.shape, 1), in_keys=["acc"],
                             out_keys=["steer"])  # fmt: skip
    collector = Collector(env, TensorDictSequential(modules.actor, steer),
                          frames_per_batch=90, total_frames=270)  # fmt: skip
    batches = list(collector)
    collector.shutdown()
    assert [b.batch_size for b in batches] == [torch.Size([2, 45])] * 3
    loss = make_navppo_baseline_loss(modules)
    continued = reset_inside = 0
    for batch in batches[1:]:
        starts = batch["is_init"][:, 0, 0]
        continued += int((~starts).sum())
        reset_inside += int(batch["is_init"][:, 1:].sum())
        assert batch[HIDDEN_KEY][~starts, 0].abs().min() > 0  # continuing: the stored state
        assert (batch[HIDDEN_KEY][batch["is_init"][..., 0]] == 0).all()  # reset: zero state
        with set_recurrent_mode(True), torch.no_grad():
            loss.value_estimator(batch)
        for rows in ([0, 1], [0], [1]):
            out = loss(batch[torch.tensor(rows)])
            assert out["mean_ratio"].item() == pytest.approx(1.0, abs=1e-5), rows
            assert out["max_ratio"].item() == pytest.approx(1.0, abs=1e-5), rows
    assert continued >= 1 and reset_inside >= 1


def test_shared_trunk_clip_ppo_equals_the_two_trunk_loss(modules: NavPPOModules) -> None:
    # The shared-trunk loss (critic = value head on the actor pass's LSTM output) gives
    # the two-trunk loss's values and gradients after a step has moved the weights off
    # the collection's (so ratios differ from 1 and every term has a gradient).
    batch = _slots_mid_episode(modules, 6)
    shared = make_navppo_baseline_loss(modules)
    plain = make_navppo_baseline_loss(modules, shared_trunk=False)
    assert isinstance(shared, SharedTrunkClipPPOLoss)
    assert not isinstance(plain, SharedTrunkClipPPOLoss)
    compute_advantage(batch, shared.value_estimator)
    ref = compute_advantage(batch.clone(), plain.value_estimator)
    torch.testing.assert_close(batch["advantage"], ref["advantage"])
    net = modules.net
    state = {k: v.clone() for k, v in net.state_dict().items()}
    try:
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.01 * torch.randn_like(p))
        grads, outs = [], []
        for loss in (shared, plain):
            net.zero_grad()
            out = loss(batch.clone())
            total_loss(out).backward()
            outs.append(out)
            grads.append([p.grad.clone() for p in net.parameters()])
    finally:
        net.load_state_dict(state)
        net.zero_grad()
    assert abs(outs[1]["mean_ratio"].item() - 1.0) > 1e-4  # off-policy: a real test
    for k in ("loss_objective", "loss_critic", "loss_entropy", "mean_ratio"):
        assert outs[0][k].item() == pytest.approx(outs[1][k].item(), rel=1e-5, abs=1e-7), k
    for g_shared, g_plain in zip(grads[0], grads[1], strict=True):
        torch.testing.assert_close(g_shared, g_plain, rtol=1e-4, atol=1e-7)
    assert grads[0][0].abs().max() > 0  # the first conv layer gets a gradient
    # The collection's features in the data are never read in place of the actor pass's.
    stale = batch.clone()
    stale["navppo_features"] = torch.full_like(stale["navppo_features"], 3.0)
    assert shared(stale)["loss_critic"].item() == pytest.approx(
        shared(batch.clone())["loss_critic"].item(), rel=1e-6
    )
