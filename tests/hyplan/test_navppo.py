"""NavPPO network: shapes, LSTM state, MC dropout, batched node evaluation (paper Sect. III-B)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDict

from envs.actions import Action
from envs.state import Ego
from hyplan.models.navppo import (
    CELL_KEY,
    HIDDEN_KEY,
    LSTM_OUT_KEY,
    NavPPOConfig,
    NavPPOModules,
    build_x_in,
    dropout_masks,
    make_navppo,
)

torch.set_num_threads(1)
H = 128


def _obs(batch: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    ego = torch.rand(batch, len(Ego), generator=g)
    ego[:, Ego.SPEED] = 10.0 * torch.rand(batch, generator=g)
    return TensorDict(
        {
            "intention_image": torch.randint(0, 256, (batch, 84, 84, 3), generator=g).to(
                torch.uint8
            ),
            "prev_reward": torch.randn(batch, 1, generator=g),
            "prev_acc": torch.randint(0, 3, (batch,), generator=g),
            "ego": ego,
        },
        [batch],
    )


def _step_input(obs: TensorDict, h: torch.Tensor, c: torch.Tensor, init: bool) -> TensorDict:
    b = obs.batch_size[0]
    td = obs.clone()
    td.set("is_init", torch.full((b, 1), init))
    td.set(HIDDEN_KEY, h)
    td.set(CELL_KEY, c)
    return td


@pytest.fixture(scope="module")
def modules() -> NavPPOModules:
    torch.manual_seed(0)
    return make_navppo()


def test_config_sizes_and_validation() -> None:
    cfg = NavPPOConfig()
    assert cfg.conv_out_hw == 7  # 84 -> 20 -> 9 -> 7
    assert cfg.x_in_size == 5 and cfg.embed_size == 261 and cfg.num_actions == 3
    assert cfg.dropout_p("critic") == 0.5 and cfg.dropout_p("actor") == 0.0
    with pytest.raises(ValueError, match="mc_dropout_heads"):
        NavPPOConfig(mc_dropout_heads=("value",))
    with pytest.raises(ValueError, match="mc_dropout_p"):
        NavPPOConfig(mc_dropout_p=1.0)
    both = make_navppo(NavPPOConfig(mc_dropout_heads=("actor", "critic"), mc_dropout_p=0.3))
    assert both.net.actor_head.module.dropout.p == pytest.approx(0.3)
    assert both.net.critic_head.module.dropout.p == pytest.approx(0.3)


def test_build_x_in_layout() -> None:
    x = build_x_in(
        torch.tensor([[-0.5], [1.0]]),
        torch.tensor([int(Action.DECELERATE), int(Action.ACCELERATE)]),
        torch.tensor([3.0, 12.0]),
    )
    expected = torch.tensor([[-0.5, 1, 0, 0, 3.0], [1.0, 0, 0, 1, 12.0]])
    torch.testing.assert_close(x, expected)


def test_module_shapes(modules: NavPPOModules) -> None:
    b = 3
    td = _step_input(_obs(b, 1), torch.zeros(b, 1, H), torch.zeros(b, 1, H), True)
    out = modules.actor(td.clone())
    assert out["acc"].shape == (b,) and out["acc"].dtype == torch.int64
    assert ((out["acc"] >= 0) & (out["acc"] < 3)).all()
    assert out["acc_log_prob"].shape == (b,)
    assert out["logits"].shape == (b, 3)
    assert out["x_in"].shape == (b, 5)
    assert out["navppo_embed"].shape == (b, 256 + 5)
    assert out[LSTM_OUT_KEY].shape == (b, H)
    assert out["next", HIDDEN_KEY].shape == (b, 1, H)
    assert out["next", CELL_KEY].shape == (b, 1, H)
    lp = torch.log_softmax(out["logits"], -1).gather(-1, out["acc"][:, None])[:, 0]
    torch.testing.assert_close(out["acc_log_prob"], lp)
    value = modules.critic(td.clone())["state_value"]
    assert value.shape == (b, 1)
    primer_keys = set(modules.primer.primers.keys())
    assert primer_keys == {HIDDEN_KEY, CELL_KEY}
    assert modules.primer.primers[HIDDEN_KEY].shape == (1, H)


def test_image_must_be_uint8(modules: NavPPOModules) -> None:
    td = _step_input(_obs(1, 2), torch.zeros(1, 1, H), torch.zeros(1, 1, H), True)
    td["intention_image"] = td["intention_image"].float() / 255
    with pytest.raises(TypeError, match="uint8"):
        modules.critic(td)


def test_lstm_state_is_carried_and_is_init_resets_it(modules: NavPPOModules) -> None:
    b = 2
    o1, o2 = _obs(b, 3), _obs(b, 4)
    z = torch.zeros(b, 1, H)
    step1 = modules.critic(_step_input(o1, z, z, True))
    h1, c1 = step1["next", HIDDEN_KEY], step1["next", CELL_KEY]
    assert h1.abs().sum() > 0
    carried = modules.critic(_step_input(o2, h1, c1, False))["state_value"]
    fresh = modules.critic(_step_input(o2, z, z, True))["state_value"]
    # is_init must zero the carried state: same as a fresh start.
    reset = modules.critic(_step_input(o2, h1, c1, True))["state_value"]
    assert (carried - fresh).abs().min() > 1e-6
    torch.testing.assert_close(reset, fresh)


def test_mc_dropout_off_in_training_identical_passes(modules: NavPPOModules) -> None:
    net = modules.net
    b, f = 4, 10
    td = _step_input(_obs(b, 5), torch.zeros(b, 1, H), torch.zeros(b, 1, H), True)
    net.train()
    assert not net.mc_dropout_active
    values = net.mc_dropout_values(td, f)
    assert values.shape == (b, f)
    assert (values - values[:, :1]).abs().max() == 0.0
    det = modules.critic(td.clone())["state_value"][:, 0]
    torch.testing.assert_close(values[:, 0], det)


def test_mc_dropout_on_gives_distinct_passes_with_unbiased_mean(modules: NavPPOModules) -> None:
    net = modules.net
    b = 2
    td = _step_input(_obs(b, 6), torch.zeros(b, 1, H), torch.zeros(b, 1, H), True)
    det = net.mc_dropout_values(td, 1)[:, 0]
    net.eval()  # deployment: eval mode, yet the MC-dropout flag keeps dropout on
    try:
        with net.mc_dropout(True):
            assert net.mc_dropout_active
            ten = net.mc_dropout_values(td, 10)
            many = net.mc_dropout_values(td, 4000)
        assert not net.mc_dropout_active
    finally:
        net.train()
    assert ten.shape == (b, 10)
    for row in ten:
        assert len(torch.unique(row)) == 10
    mean, std = many.mean(-1), many.std(-1)
    assert (std > 0).all()
    # Inverted dropout is unbiased: the MC mean is the deterministic value within 4 s.e.
    assert ((mean - det).abs() < 4 * std / 4000**0.5).all()


def test_mc_dropout_values_runs_trunk_once(modules: NavPPOModules) -> None:
    """The trunk once; the head's F passes are one batched matmul, not F module calls."""
    net = modules.net
    calls = {"encoder": 0, "lstm": 0, "head": 0}

    def counter(name: str) -> Callable[..., None]:
        def hook(*_: object) -> None:
            calls[name] += 1

        return hook

    handles = [
        net.encoder.module.register_forward_hook(counter("encoder")),
        net.lstm.lstm.register_forward_hook(counter("lstm")),
        net.critic_head.module.linear.register_forward_hook(counter("head")),
    ]
    try:
        td = _step_input(_obs(3, 7), torch.zeros(3, 1, H), torch.zeros(3, 1, H), True)
        with net.mc_dropout(True):
            values = net.mc_dropout_values(td, 10)
    finally:
        for h in handles:
            h.remove()
    assert values.shape == (3, 10)
    assert calls == {"encoder": 1, "lstm": 1, "head": 0}


def test_evaluate_nodes_batch_equals_single_nodes(modules: NavPPOModules) -> None:
    net = modules.net
    n = 5
    obs = _obs(n, 8)
    x_in = build_x_in(obs["prev_reward"], obs["prev_acc"], obs["ego"][:, Ego.SPEED])
    g = torch.Generator().manual_seed(9)
    h, c = torch.randn(n, H, generator=g) * 0.3, torch.randn(n, H, generator=g) * 0.3
    batch, (h1, c1) = net.evaluate_nodes_with_state(obs["intention_image"], x_in, (h, c), 10)
    assert batch.value_mean.shape == (n,) and batch.value_var.shape == (n,)
    assert batch.logits.shape == (n, 3)
    assert (batch.value_var == 0).all()  # dropout off
    for i in range(n):
        one = net.evaluate_nodes(
            obs["intention_image"][i : i + 1], x_in[i : i + 1], (h[i : i + 1], c[i : i + 1]), 10
        )
        torch.testing.assert_close(one.value_mean[0], batch.value_mean[i], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(one.logits[0], batch.logits[i], atol=1e-5, rtol=1e-5)
    # The planner path and the TensorDict path are the same network.
    td = _step_input(obs, h[:, None], c[:, None], False)
    out = modules.critic(td.clone())
    torch.testing.assert_close(out["state_value"][:, 0], batch.value_mean, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["next", HIDDEN_KEY][:, 0], h1, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["next", CELL_KEY][:, 0], c1, atol=1e-5, rtol=1e-5)
    logits = modules.actor(td.clone())["logits"]
    torch.testing.assert_close(logits, batch.logits, atol=1e-5, rtol=1e-5)


def test_evaluate_nodes_dropout_statistics(modules: NavPPOModules) -> None:
    net = modules.net
    n = 4
    obs = _obs(n, 10)
    x_in = build_x_in(obs["prev_reward"], obs["prev_acc"], obs["ego"][:, Ego.SPEED])
    hidden = net.initial_state(n)
    det = net.evaluate_nodes(obs["intention_image"], x_in, hidden, 10)
    with net.mc_dropout(True):
        mc = net.evaluate_nodes(obs["intention_image"], x_in, hidden, 10)
        one = net.evaluate_nodes(obs["intention_image"], x_in, hidden, 1)
    assert (mc.value_var > 0).all()
    assert (one.value_var == 0).all()
    assert (mc.value_mean != det.value_mean).all()
    torch.testing.assert_close(mc.logits, det.logits)  # logits are the dropout-free pass


def test_frozen_evaluator_equals_the_eager_one_and_follows_weight_changes() -> None:
    """The deployment fast path (traced encoder, the LSTM step's gate equations) gives the
    eager outputs, the same MC-dropout draws, and retraces after an in-place weight change."""
    torch.manual_seed(0)
    net = make_navppo().net
    fast = net.frozen_evaluator()
    for m, passes, mc in ((3, 10, True), (1, 1, False), (5, 10, True)):
        imgs = torch.randint(0, 256, (m, 84, 84, 3), dtype=torch.uint8)
        x = torch.randn(m, 5)
        h, c = torch.randn(m, net.config.lstm_hidden), torch.randn(m, net.config.lstm_hidden)
        net.set_mc_dropout(mc)
        torch.manual_seed(7)
        (ev, (h1, c1)) = net.evaluate_nodes_with_state(imgs, x, (h, c), passes)
        torch.manual_seed(7)
        (fv, (fh, fc)) = fast(imgs, x, (h, c), passes)
        for a, b in ((ev.value_mean, fv.value_mean), (ev.value_var, fv.value_var),
                     (ev.logits, fv.logits), (h1, fh), (c1, fc)):  # fmt: skip
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    net.set_mc_dropout(False)
    imgs = torch.randint(0, 256, (2, 84, 84, 3), dtype=torch.uint8)
    x, h = torch.randn(2, 5), torch.zeros(2, net.config.lstm_hidden)
    before = fast(imgs, x, (h, h))[0].value_mean
    with torch.no_grad():
        next(net.encoder.module.parameters()).add_(0.5)  # an optimiser step, in place
    after = fast(imgs, x, (h, h))[0].value_mean
    eager = net.evaluate_nodes_with_state(imgs, x, (h, h), 1)[0].value_mean
    torch.testing.assert_close(after, eager, rtol=1e-5, atol=1e-5)
    assert not torch.equal(before, after)


def _node_inputs(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, tuple]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (n, 84, 84, 3), dtype=torch.uint8, generator=g)
    x_in = torch.randn(n, 5, generator=g)
    h, c = torch.randn(n, H, generator=g), torch.randn(n, H, generator=g)
    return images, x_in, (0.3 * h, 0.3 * c)


@pytest.mark.parametrize("p", [0.5, 0.2])
def test_dropout_masks_are_inverted_dropout_from_the_given_generator(p: float) -> None:
    """Entries 0 or 1 / (1 - p), kept with probability 1 - p, independent of their
    neighbours; the same seed gives the same masks, another seed others; drawing for two
    callers one after the other gives their masks concatenated; the global RNG is untouched."""
    n, f, h = 200, 10, 40  # 40: not a multiple of the 32 bits of a word
    state = torch.get_rng_state()
    m = dropout_masks(n, f, h, p, torch.Generator().manual_seed(1))
    assert torch.equal(torch.get_rng_state(), state)
    assert m.shape == (n, f, h) and m.dtype == torch.float32
    assert set(torch.unique(m).tolist()) == {0.0, 1.0 / (1.0 - p)}
    keep = (m > 0).double()
    se = (p * (1 - p) / keep.numel()) ** 0.5
    assert abs(float(keep.mean()) - (1 - p)) < 4 * se
    # neighbours along the features, the passes and the nodes: P(both kept) = (1 - p)^2
    for a, b in ((keep[..., 1:], keep[..., :-1]), (keep[:, 1:], keep[:, :-1]),
                 (keep[1:], keep[:-1])):  # fmt: skip
        assert abs(float((a * b).mean()) - (1 - p) ** 2) < 6 * se
    assert torch.equal(m, dropout_masks(n, f, h, p, torch.Generator().manual_seed(1)))
    assert not torch.equal(m, dropout_masks(n, f, h, p, torch.Generator().manual_seed(2)))
    g = torch.Generator().manual_seed(1)
    parts = torch.cat([dropout_masks(k, f, h, p, g) for k in (120, 80)])
    assert torch.equal(parts, m)
    assert torch.equal(dropout_masks(3, f, h, 0.0), torch.ones(3, f, h))


def test_batched_dropout_passes_equal_whole_network_passes() -> None:
    """The trunk once and the head's F passes as one matmul (eager and frozen paths) give
    the values of F whole forward passes with the same masks (mc_passes_reference), to
    float rounding: running from the dropout layer on is exact."""
    torch.manual_seed(0)
    net = make_navppo().net.eval()
    n, f = 6, 10
    images, x_in, hidden = _node_inputs(n, 3)
    masks = net.dropout_masks(n, f, torch.Generator().manual_seed(11))
    slow = net.mc_passes_reference(images, x_in, hidden, masks)  # [n, F]
    assert slow.shape == (n, f) and float(slow.std(-1).min()) > 0
    with net.mc_dropout(True):
        feats = net.evaluate_nodes_with_state(images, x_in, hidden, 1)[1][0]
        torch.testing.assert_close(net.critic_passes(feats, f, masks=masks), slow,
                                   atol=1e-5, rtol=0)  # fmt: skip
        for evaluate in (net.evaluate_nodes_with_state, net.frozen_evaluator()):
            ev, _ = evaluate(images, x_in, hidden, f, torch.Generator().manual_seed(11))
            torch.testing.assert_close(ev.value_mean, slow.mean(-1), atol=1e-5, rtol=0)
            torch.testing.assert_close(ev.value_var, slow.var(-1), atol=1e-5, rtol=0)
    # by hand for one node and pass: w . (mask * h) + b on the LSTM output
    lin = net.critic_head.module.linear
    with torch.no_grad():
        want = float(lin.weight[0] @ (masks[2, 4] * feats[2]) + lin.bias[0])
    assert float(slow[2, 4]) == pytest.approx(want, abs=1e-5)


def test_mc_dropout_values_follow_the_generator_seed_only() -> None:
    """Two evaluations with the same seed give identical MC-dropout values whatever the
    global RNG did in between; another seed gives other values; no global draw."""
    torch.manual_seed(0)
    net = make_navppo().net.eval()
    images, x_in, hidden = _node_inputs(4, 5)
    fast = net.frozen_evaluator()
    with net.mc_dropout(True):
        out = {}
        for name, evaluate in (("eager", net.evaluate_nodes_with_state), ("frozen", fast)):
            for seed in (7, 7, 8):
                torch.manual_seed(100 + len(out))  # the global RNG differs every time
                state = torch.get_rng_state()
                ev, _ = evaluate(images, x_in, hidden, 10, torch.Generator().manual_seed(seed))
                assert torch.equal(torch.get_rng_state(), state)
                out.setdefault((name, seed), []).append(ev)
    for name in ("eager", "frozen"):
        a, b = out[(name, 7)]
        assert torch.equal(a.value_mean, b.value_mean) and torch.equal(a.value_var, b.value_var)
        (c,) = out[(name, 8)]
        assert (c.value_mean != a.value_mean).all() and (c.value_var != a.value_var).all()
    torch.testing.assert_close(out[("eager", 8)][0].value_var,
                               out[("frozen", 8)][0].value_var, atol=1e-5, rtol=0)  # fmt: skip
