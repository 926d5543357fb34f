"""AutoBots (planners.path.autobots, hyplan.learning.autobots): the loss against hand math, the
model's masking and set properties, a tiny overfit, checkpoints and the pipeline wiring."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import Simulator, parse_scene_id
from hyplan.checkpoint import CheckpointMismatchError, save_checkpoint
from hyplan.models.autobots import SHIPPED_CHECKPOINT, load_autobots, register_shipped_predictor
from planners.path.autobots import (
    AUTOBOTS_KIND,
    AutobotsConfig,
    AutobotsModel,
    AutobotsPredictor,
    agent_inputs,
    autobots_loss,
    bivariate_nll,
    min_ade_fde,
    scene_inputs,
    to_ego_frame,
    to_world,
)
from planners.path.prediction import ConstantVelocityPredictor, PredictionContext
from planners.pipeline import PerceptionPipeline, PipelineConfig

torch.set_num_threads(1)

TINY = AutobotsConfig(d_model=32, num_heads=2, ff_dim=64, num_modes=2)


def _model(cfg: AutobotsConfig = TINY, seed: int = 0) -> AutobotsModel:
    torch.manual_seed(seed)
    return AutobotsModel(cfg).eval()


def _random_inputs(b: int = 2, a: int = 4, seed: int = 1) -> tuple[torch.Tensor, ...]:
    rng = np.random.default_rng(seed)
    rel = rng.normal(0.0, 10.0, size=(b, a, TINY.history_len, 2))
    valid = rng.random((b, a, TINY.history_len)) < 0.8
    valid[..., -1] = True
    is_ego = np.zeros((b, a), bool)
    is_ego[:, 0] = True
    return agent_inputs(rel, valid, is_ego, TINY)


# -- the loss against hand computations --------------------------------------------------------


def test_bivariate_nll_one_step_one_mode_by_hand() -> None:
    mu, sigma, rho, y = (1.0, 2.0), (0.5, 2.0), 0.3, (1.5, 1.0)
    # dx = 0.5 / 0.5 = 1, dy = -1 / 2 = -0.5, z = 1 + 0.25 - 2 * 0.3 * 1 * (-0.5) = 1.55;
    # log(2 pi) + log(0.5 * 2) + 0.5 log(0.91) + 1.55 / 1.82 = 1.8379 + 0 - 0.0472 + 0.8516
    hand = math.log(2 * math.pi * 0.5 * 2.0 * math.sqrt(1 - 0.09)) + 1.55 / (2 * 0.91)
    got = bivariate_nll(torch.tensor(mu), torch.tensor(sigma), torch.tensor(rho), torch.tensor(y))
    assert float(got) == pytest.approx(hand, abs=1e-6)
    assert hand == pytest.approx(2.6424, abs=1e-4)
    # ... and against torch's multivariate normal.
    cov = torch.tensor([[0.25, 0.3 * 0.5 * 2.0], [0.3 * 0.5 * 2.0, 4.0]])
    ref = -torch.distributions.MultivariateNormal(torch.tensor(mu), cov).log_prob(torch.tensor(y))
    assert float(got) == pytest.approx(float(ref), abs=1e-5)


def test_loss_of_one_mode_one_step_is_the_nll_plus_100_ade_fde() -> None:
    cfg = AutobotsConfig(horizon_steps=1, num_modes=1)
    mu = torch.tensor([1.0, 2.0]).reshape(1, 1, 1, 1, 2)
    out_sigma = torch.tensor([0.5, 2.0]).reshape(1, 1, 1, 1, 2)
    rho = torch.full((1, 1, 1, 1), 0.3)
    from planners.path.autobots import AutobotsOutput

    out = AutobotsOutput(mu, out_sigma, rho, torch.zeros(1, 1, 1))
    target = torch.tensor([1.5, 1.0]).reshape(1, 1, 1, 2)
    parts = autobots_loss(out, target, torch.ones(1, 1, dtype=torch.bool))
    dist = math.hypot(0.5, 1.0)  # ADE = FDE for one step
    assert float(parts["nll"]) == pytest.approx(2.6424, abs=1e-4)
    assert float(parts["kl"]) == pytest.approx(0.0, abs=1e-7)  # one mode: post = pi = 1
    assert float(parts["entropy"]) == pytest.approx(0.0, abs=1e-7)
    assert float(parts["ade"]) == pytest.approx(dist) and float(parts["fde"]) == pytest.approx(dist)
    assert float(parts["total"]) == pytest.approx(2.6424 + 100 * 2 * dist, abs=1e-3)
    assert cfg.num_modes == 1


def test_min_over_modes_ade_fde_by_hand() -> None:
    target = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    modes = torch.tensor([
        [[0.0, 1.0], [1.0, 1.0]],  # errors 1, 1: ADE 1, FDE 1 (sum 2)
        [[0.0, 0.0], [1.0, 3.0]],  # errors 0, 3: ADE 1.5, FDE 3 (sum 4.5)
        [[0.0, 0.0], [1.0, 1.5]],  # errors 0, 1.5: ADE 0.75, FDE 1.5 (sum 2.25)
    ])  # fmt: skip
    ade, fde = min_ade_fde(modes, target)
    assert float(ade) == pytest.approx(1.0) and float(fde) == pytest.approx(1.0)
    ade2, fde2 = min_ade_fde(modes[1:], target)  # without the first: the third wins
    assert float(ade2) == pytest.approx(0.75) and float(fde2) == pytest.approx(1.5)


def test_mode_posterior_weights_the_nll() -> None:
    """Two modes, one at the target and one far: the posterior puts ~all weight on the near
    one, so the NLL is the near mode's; the KL is -log pi(near) when pi is uniform."""
    t = 3
    mu = torch.zeros(1, 1, 2, t, 2)
    mu[0, 0, 1] = 10.0
    sigma = torch.ones(1, 1, 2, t, 2)
    out_rho = torch.zeros(1, 1, 2, t)
    from planners.path.autobots import AutobotsOutput

    out = AutobotsOutput(mu, sigma, out_rho, torch.log(torch.full((1, 1, 2), 0.5)))
    parts = autobots_loss(out, torch.zeros(1, 1, t, 2), torch.ones(1, 1, dtype=torch.bool))
    assert float(parts["nll"]) == pytest.approx(t * math.log(2 * math.pi), abs=1e-4)
    assert float(parts["kl"]) == pytest.approx(math.log(2.0), abs=1e-4)
    assert float(parts["entropy"]) == pytest.approx(math.log(2.0), abs=1e-6)
    assert float(parts["ade"]) == pytest.approx(0.0, abs=1e-6)


# -- the model -----------------------------------------------------------------------------


def test_decoder_is_causal_over_the_future_steps() -> None:
    """Changing the learned queries of steps > t leaves every output at steps <= t as it
    was (and changes the later ones)."""
    model = _model()
    features, valid, anchor = _random_inputs()
    base = model(features, valid, anchor)
    t = 5
    with torch.no_grad():
        model.queries[:, t + 1 :] += torch.randn_like(model.queries[:, t + 1 :])
    moved = model(features, valid, anchor)
    torch.testing.assert_close(moved.mu[..., : t + 1, :], base.mu[..., : t + 1, :])
    torch.testing.assert_close(moved.sigma[..., : t + 1, :], base.sigma[..., : t + 1, :])
    torch.testing.assert_close(moved.rho[..., : t + 1], base.rho[..., : t + 1])
    assert (moved.mu[..., t + 1 :, :] - base.mu[..., t + 1 :, :]).abs().max() > 1e-3


def test_outputs_are_permutation_equivariant_over_agents() -> None:
    model = _model()
    features, valid, anchor = _random_inputs(a=5)
    perm = torch.tensor([3, 0, 4, 1, 2])
    out = model(features, valid, anchor)
    out_p = model(features[:, perm], valid[:, perm], anchor[:, perm])
    torch.testing.assert_close(out_p.mu, out.mu[:, perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out_p.sigma, out.sigma[:, perm], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out_p.log_probs, out.log_probs[:, perm], atol=1e-5, rtol=1e-4)


def test_agents_without_valid_history_do_not_poison_the_others() -> None:
    model = _model()
    features, valid, anchor = _random_inputs(a=3)
    valid[:, 2] = False  # an empty slot
    out = model(features, valid, anchor)
    assert torch.isfinite(out.mu).all() and torch.isfinite(out.log_probs).all()
    features2 = features.clone()
    features2[:, 2] = 123.0  # what an empty slot holds does not matter
    torch.testing.assert_close(model(features2, valid, anchor).mu[:, :2], out.mu[:, :2])


def test_tiny_overfit_on_straight_lines_and_starts() -> None:
    """Four agents walking straight lines and two standing ones that start walking (at
    1.2 m/s, towards -y) right after now: 150 Adam steps bring the mean paths within
    0.2 m ADE of the truth, where constant velocity is off by 1.95 m for the starters."""
    cfg = AutobotsConfig(d_model=32, num_heads=2, ff_dim=64, num_modes=1)
    torch.manual_seed(0)
    model = AutobotsModel(cfg)
    h, t, dt = cfg.history_len, cfg.horizon_steps, cfg.dt_s
    vel = np.array([[1.0, 0.0], [0.0, 1.5], [-1.0, 0.5], [2.0, -1.0], [0.0, 0.0], [0.0, 0.0]])
    start = np.array([[5.0, 3.0], [10.0, -4.0], [20.0, 6.0], [8.0, 2.0], [15.0, 4.0], [30.0, 5.0]])
    steps = np.arange(-h + 1, t + 1) * dt
    track = start[:, None] + vel[:, None] * steps[None, :, None]  # [6, H + T, 2]
    track[4:, h:, 1] -= 1.2 * steps[h:]  # the two standing ones start walking
    b = len(vel)
    rel = np.zeros((b, 2, h, 2))
    rel[:, 1] = track[:, :h]
    valid = np.ones((b, 2, h), bool)
    is_ego = np.zeros((b, 2), bool)
    is_ego[:, 0] = True
    future = torch.zeros(b, 2, t, 2)
    future[:, 1] = torch.tensor(track[:, h:], dtype=torch.float32)
    features, valid_t, anchor = agent_inputs(rel, valid, is_ego, cfg)
    cv_ade = (anchor[4:, 1] - future[4:, 1]).norm(dim=-1).mean()
    assert float(cv_ade) == pytest.approx(1.2 * dt * (t + 1) / 2, abs=1e-5)  # 1.95 m
    target = torch.zeros(b, 2, dtype=torch.bool)
    target[:, 1] = True
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(150):
        parts = autobots_loss(model(features, valid_t, anchor, target), future, target)
        opt.zero_grad()
        parts["total"].backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        ade, _ = min_ade_fde(model(features, valid_t, anchor).mu[:, 1], future[:, 1])
    assert float(ade.max()) < 0.2


# -- the predictor -------------------------------------------------------------------------


def _context(n: int = 3) -> tuple[PredictionContext, np.ndarray, np.ndarray, np.ndarray]:
    h = 8
    hist = np.zeros((h, n, 2))
    hist[:, 0] = np.array([40.0, -5.0]) + np.arange(h)[:, None] * [0.0, 0.3]  # walking
    hist[:, 1] = [30.0, 4.0]
    hist[:, 2] = [60.0, 1.0]
    vis = np.ones((h, n), bool)
    vis[:-1, 1] = False  # seen only now: one sample
    vis[-1, 2] = False  # not seen now
    ego_hist = np.array([[20.0 + 2.0 * i, 0.0] for i in range(5)])
    ctx = PredictionContext(hist, vis, ego_hist, 0.0, 8.0, 0.25)
    pos = hist[-1]
    vel = np.array([[0.0, 1.2], [0.0, 0.0], [0.0, 0.0]])
    return ctx, pos, vel, vis[-1]


def test_predictor_shapes_nan_and_fallback_rules() -> None:
    pred = AutobotsPredictor(_model())
    ctx, pos, vel, visible = _context()
    paths = pred.predict(pos, vel, visible, 12, 0.25, context=ctx)
    cv = ConstantVelocityPredictor().predict(pos, vel, visible, 12, 0.25)
    assert paths.shape == (3, 12, 2)
    assert np.isfinite(paths[0]).all() and not np.allclose(paths[0], cv[0])  # the model's
    np.testing.assert_array_equal(paths[1], cv[1])  # < 2 valid samples: constant velocity
    assert np.isnan(paths[2]).all()  # not visible now
    np.testing.assert_array_equal(pred.predict(pos, vel, visible, 12, 0.25), cv)  # no context
    assert pred.predict(pos, vel, visible, 6, 0.25, context=ctx).shape == (3, 6, 2)
    with pytest.raises(ValueError, match=r"12 steps of 0\.25 s"):
        pred.predict(pos, vel, visible, 12, 0.1, context=ctx)


def test_scene_inputs_put_the_ego_at_the_origin_heading_along_x() -> None:
    ctx, *_ = _context()
    ego_hist = ctx.ego_history
    rel, valid, is_ego, origin = scene_inputs(ctx.history, ctx.history_visible, ego_hist,
                                              math.pi / 2, 8)  # fmt: skip
    assert rel.shape == (4, 8, 2) and valid.shape == (4, 8) and is_ego.tolist()[0]
    np.testing.assert_allclose(rel[0, -1], [0.0, 0.0], atol=1e-12)
    assert valid[0].sum() == 5 and not valid[0, :3].any()  # 5 ego samples, padded in front
    # Heading +y: a point 2 m further along +y is 2 m ahead (x), one at +x is to the right.
    np.testing.assert_allclose(rel[0, -2], [0.0, 2.0], atol=1e-12)  # the ego came from -x
    pts = np.array([[28.0, 2.0], [29.0, 0.0]])
    np.testing.assert_allclose(to_ego_frame(pts, origin), [[2.0, 0.0], [0.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose(to_world(to_ego_frame(pts, origin), origin), pts, atol=1e-12)


# -- checkpoints ---------------------------------------------------------------------------


def test_checkpoint_round_trip_and_version_mismatch(tmp_path: Path) -> None:
    model = _model()
    path = save_checkpoint(tmp_path / "ab.pt", model, TINY, kind=AUTOBOTS_KIND)
    loaded = load_autobots(path, TINY)
    features, valid, anchor = _random_inputs()
    expected = model(features, valid, anchor).mu
    torch.testing.assert_close(loaded(features, valid, anchor).mu, expected)
    with pytest.raises(CheckpointMismatchError, match=r"ab\.pt.*config\.version"):
        load_autobots(path, AutobotsConfig(d_model=32, num_heads=2, ff_dim=64, num_modes=2,
                                           version=2))  # fmt: skip
    with pytest.raises(FileNotFoundError, match=r"missing\.pt.*--method autobots"):
        load_autobots(tmp_path / "missing.pt")


def test_shipped_checkpoint_loads_and_is_small() -> None:
    assert SHIPPED_CHECKPOINT.stat().st_size < 2_000_000
    model = load_autobots()
    assert model.config == AutobotsConfig() and not model.training


# -- the pipeline --------------------------------------------------------------------------


def test_pipeline_with_autobots_predicts_finite_paths_for_visible_agents() -> None:
    sim = Simulator()
    st = sim.reset([parse_scene_id("S1/test/0100")])
    register_shipped_predictor()
    pp = PerceptionPipeline(PipelineConfig(render_image=False, predictor="autobots"))
    assert isinstance(pp.predictor, AutobotsPredictor)
    hist = np.zeros((8, 2, 2))
    hvis = np.zeros((8, 2), bool)
    st.ego[0, 0] = st.ego[0, 5] = 20.0
    for _ in range(4):  # four decisions at 8 m/s: the pedestrian in range, two+ samples
        st.ego[0, 0] += 2.0
        st.ego[0, 5] += 2.0
        st.ego[0, 3] = 8.0
        o = sim.observe(st)
        hist = np.concatenate([hist[1:], o.exo_pos[0][None]])
        hvis = np.concatenate([hvis[1:], o.visible[0][None]])
        p = pp.perceive("S1", st.ego[0], o.exo_pos[0], o.visible[0], hist, hvis)
    assert o.visible[0, 0] and not o.visible[0, 1]
    assert p.exo_paths.shape == (2, 12, 2)
    assert np.isfinite(p.exo_paths[0]).all() and np.isnan(p.exo_paths[1]).all()
    # a standing pedestrian's path stays within a few metres of where it stands
    assert np.abs(p.exo_paths[0] - o.exo_pos[0, 0]).max() < 10.0


def test_pipeline_predictor_names() -> None:
    assert PipelineConfig().predictor == "cv"
    assert isinstance(PerceptionPipeline(PipelineConfig(render_image=False)).predictor,
                      ConstantVelocityPredictor)  # fmt: skip
    with pytest.raises(ValueError, match="unknown predictor 'lstm'"):
        PerceptionPipeline(PipelineConfig(predictor="lstm"))


def test_recorded_windows_are_in_the_ego_frame_with_true_futures() -> None:
    from hyplan.learning.autobots import record_windows

    w = record_windows("train", families=("S1",), scenes_per_family=2, seed=0)
    assert len(w) > 0 and w.rel.shape[1:] == (3, 8, 2) and w.future.shape[1:] == (3, 12, 2)
    np.testing.assert_allclose(w.rel[:, 0, -1], 0.0, atol=1e-4)  # the ego now: the origin
    assert w.valid[:, 0, -1].all() and w.target[:, 1].all() and not w.target[:, 0].any()
    # the visible pedestrian's current observation is its true position (one step before
    # the first future point, at most its speed x 0.25 s away)
    step = np.linalg.norm(w.future[:, 1, 0] - w.rel[:, 1, -1], axis=-1)
    assert step.max() < 3.0 * 0.25 + 1e-4
    assert set(np.unique(w.kind[:, 1])) == {0}  # S1's one exo agent is the pedestrian


def test_traced_single_decisions_equal_the_eager_model() -> None:
    model = _model()
    traced, eager = AutobotsPredictor(model), AutobotsPredictor(model, traced=False)
    rng = np.random.default_rng(4)
    for trial in range(4):  # one and two agents to decode: two traces
        hist = rng.normal(0.0, 10.0, size=(8, 2, 2))
        vis = rng.random((8, 2)) < 0.7
        vis[-1] = [True, trial % 2 == 0]
        vis[-2] = True
        ctx = PredictionContext(hist, vis, np.cumsum(rng.normal(size=(8, 2)), 0), 0.3, 8.0, 0.25)
        args = (hist[-1], np.zeros((2, 2)), vis[-1], 12, 0.25)
        a = traced.predict(*args, context=ctx)
        b = eager.predict(*args, context=ctx)
        np.testing.assert_allclose(a, b, atol=1e-5)
    assert len(traced._traces) == 2
