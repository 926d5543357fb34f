"""HyPlan at deployment (Alg. 4): CRUDE-calibrated U, the confidence-blended L, the node
values in the recorded tree, node images of observable agents only, and the variants."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from calibration import Calibration, CalibrationFileError, Crude
from calibration.confidence import relative_confidence
from envs.scenarios import scenes
from envs.torchrl_env import CTS2Env
from hyplan.agents import AgentObservation
from hyplan.agents.hyplan import VARIANTS, HyPlanAgent, HyPlanConfig
from hyplan.models.navppo import make_navppo
from hyplan.perception import family_of


def _observation(family: str = "S1", steps: int = 4) -> AgentObservation:
    env = CTS2Env(scene_pool=scenes([family], "train")[:1])
    td = env.reset()
    for _ in range(steps):
        td.set("acc", torch.tensor(2))
        td.set("steer", torch.zeros(1))
        td = env.step(td)["next"]
    return AgentObservation(
        family_of(int(td["layout_id"])), td["ego"].double().numpy(), td["exo_pos"].double().numpy(),
        td["exo_visible"].numpy(), td["exo_hist"].double().numpy(),
        td["exo_hist_visible"].numpy(), float(td["time_s"]),
        prev_reward=float(td["prev_reward"]), prev_acc=int(td["prev_acc"]),
    )  # fmt: skip


def _calibration() -> Calibration:
    # mean(z) = -1 (the critic is optimistic by one deviation), var(z) = 4 (2x too narrow)
    conf = relative_confidence(0.05)
    return Calibration(Crude(np.array([-3.0, 1.0, -3.0, 1.0])), conf, conf, "test", "0" * 64)


class _Spy:
    """Records the calibration's inputs and outputs, and the critic's bounds."""

    def __init__(self, agent: HyPlanAgent) -> None:
        self.stats: list[tuple[np.ndarray, ...]] = []
        self.bounds: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        fn = agent.critic.value_stats
        assert fn is not None

        def stats(mean, var):
            out = fn(mean, var)
            self.stats.append((mean.copy(), var.copy(), *(np.asarray(o).copy() for o in out)))
            return out

        agent.critic.value_stats = stats
        lower, critic = agent.critic.lower, agent.critic

        def spy_lower(query):
            lo = lower(query)
            self.bounds.append((lo, critic._cache_ltr.copy(), critic._cache_upper.copy()))
            return lo

        agent.critic.lower = spy_lower  # type: ignore[method-assign]


def _agent(prune: bool = True, calibration: str = "crude", visible: bool = False,
           trials: int = 4) -> HyPlanAgent:  # fmt: skip
    torch.manual_seed(0)
    net = make_navppo().net
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=trials, time_budget_s=30.0)
    cfg = dataclasses.replace(cfg, calibration=calibration, prune=prune,
                              visible_only_nodes=visible, sample_action=False)  # fmt: skip
    agent = HyPlanAgent(net, cfg, calibration=_calibration())
    agent.reset(None, 0)
    return agent


def test_deployment_bounds_are_calibrated_and_blended() -> None:
    agent = _agent(prune=True)
    spy = _Spy(agent)
    dec = agent.act(_observation())
    assert spy.stats and spy.bounds
    for (mean, var, mu, v, phi), (lo, ltr, up) in zip(spy.stats, spy.bounds, strict=True):
        sd = np.sqrt(var)
        assert (var > 0).any()  # F = 10 MC-dropout passes, not one deterministic pass
        np.testing.assert_allclose(mu, mean - sd)  # mu + sigma mean(z), mean(z) = -1
        np.testing.assert_allclose(v, 4.0 * var)
        np.testing.assert_allclose(phi, np.clip(1.0 - 4.0 * var / 0.05, 0.0, 1.0))
        np.testing.assert_allclose(up, np.maximum(mu, ltr))  # U = max(mu~, L_tr)
        np.testing.assert_allclose(lo, (1.0 - phi) * ltr + phi * up)
    tree = dec.planner.tree
    n = len(tree["parent"])
    for key in ("L_tr", "phi", "mu_cal", "sd_cal", "closed_by_confidence"):
        assert len(tree[key]) == n
    evaluated = np.isfinite(tree["phi"])
    assert evaluated[0] and evaluated.sum() >= len(spy.stats)
    # the root's recorded values are the first query's
    mean, var, mu, v, phi = spy.stats[0]
    assert tree["phi"][0] == pytest.approx(phi[0])
    assert tree["sd_cal"][0] == pytest.approx(np.sqrt(v[0]))


def test_no_pruning_keeps_the_training_lower_bound() -> None:
    agent = _agent(prune=False)
    spy = _Spy(agent)
    agent.act(_observation())
    for (_, _, mu, _, _), (lo, ltr, up) in zip(spy.stats, spy.bounds, strict=True):
        np.testing.assert_array_equal(lo, ltr)
        np.testing.assert_allclose(up, np.maximum(mu, ltr))


def test_no_calibration_uses_the_raw_statistics() -> None:
    agent = _agent(calibration="raw")
    spy = _Spy(agent)
    agent.act(_observation())
    for mean, var, mu, v, phi in spy.stats:
        np.testing.assert_array_equal(mu, mean)
        np.testing.assert_array_equal(v, np.maximum(var, 0.0))
        np.testing.assert_allclose(phi, np.clip(1.0 - var / 0.05, 0.0, 1.0))


def test_full_confidence_closes_nodes_and_they_are_marked() -> None:
    agent = _agent(prune=True, trials=6)
    agent.calibration = None
    agent.critic.value_stats = lambda m, v: (m, v, np.ones_like(m))  # phi = 1: L = U
    dec = agent.act(_observation())
    tree = dec.planner.tree
    assert tree["closed_by_confidence"].any()
    closed = tree["closed_by_confidence"]
    assert not tree["pruned"][0] and (tree["depth"][closed] > 0).all()


def test_deployment_needs_a_calibration() -> None:
    cfg = dataclasses.replace(HyPlanConfig.for_training(), calibration="crude")
    with pytest.raises(ValueError, match="needs a Calibration"):
        HyPlanAgent(make_navppo().net, cfg)
    with pytest.raises(ValueError, match="unknown calibration"):
        dataclasses.replace(HyPlanConfig.for_training(), calibration="platt")


def test_node_images_show_only_what_the_node_could_observe() -> None:
    """S3 after 16 accelerating steps, the pedestrian still hidden behind the parked car: the
    belief's hidden-pedestrian scenarios carry one there, and the node images draw it only
    without ``visible_only``."""
    drawn = {}
    for visible in (False, True):
        agent = _agent(prune=False, visible=visible, trials=3)
        inputs = agent.critic.node_inputs
        seen: list[tuple[np.ndarray, np.ndarray]] = []

        def spy(query, model, inputs=inputs, seen=seen):
            images, x_in, hidden = inputs(query, model)
            rows = np.asarray(query.states)[query.scenario_offsets[:-1]]
            vis = model.sim.observe(model.unpack(rows)).visible
            seen.append((images.numpy(), vis, np.asarray(query.parent_ids)))
            return images, x_in, hidden

        agent.critic.node_inputs = spy  # type: ignore[method-assign]
        agent.act(_observation("S3", steps=16))
        exo_px = [img[..., 1].reshape(len(img), -1).max(1) for img, _, _ in seen]
        none_vis = [~vis.any(1) & (par >= 0) for _, vis, par in seen]
        drawn[visible] = np.concatenate(exo_px)[np.concatenate(none_vis)]
    assert drawn[True].size and (drawn[True] == 0).all()
    assert (drawn[False] > 0).any()


def test_variants_are_registered_with_their_settings() -> None:
    from hyplan.agents.registry import AGENTS, HYPLAN_VARIANT_AGENTS

    assert set(HYPLAN_VARIANT_AGENTS) == set(VARIANTS)
    for v in VARIANTS:
        assert HYPLAN_VARIANT_AGENTS[v] in AGENTS
    assert HYPLAN_VARIANT_AGENTS["full"] == "hyplan"
    assert HYPLAN_VARIANT_AGENTS["minmax-confidence"] == "hyplan_minmax"
    assert VARIANTS["no-pruning"]["prune"] == "false"
    assert VARIANTS["no-calibration"]["calibration"] == "raw"
    assert VARIANTS["no-prediction"]["agent.pipeline.predictor"] == "cv"
    assert VARIANTS["training-planner"] == {"frozen_critic": "true"}


def test_batched_node_images_equal_the_per_node_images() -> None:
    """node_inputs renders all new nodes in one render_batch call: the same pixels as
    drawing each node alone (with and without the visibility rule)."""
    for visible in (False, True):
        agent = _agent(prune=False, visible=visible, trials=4)
        critic = agent.critic
        inputs = critic.node_inputs
        checked = []

        def spy(query, model, inputs=inputs, critic=critic, visible=visible, checked=checked):
            images, x_in, hidden = inputs(query, model)
            rows = np.asarray(query.states)[query.scenario_offsets[:-1]]
            vis = model.sim.observe(model.unpack(rows)).visible if visible else None
            for j, parent in enumerate(np.asarray(query.parent_ids)):
                if parent >= 0:
                    ref = critic._node_image(rows[j], model, None if vis is None else vis[j])
                    checked.append(np.array_equal(ref, images[j].numpy()))
            return images, x_in, hidden

        critic.node_inputs = spy  # type: ignore[method-assign]
        agent.act(_observation("S3", steps=16))
        assert len(checked) > 5 and all(checked)
        assert critic.rendered == len(checked)


def test_the_frozen_critic_plans_as_the_eager_one() -> None:
    """frozen_critic changes the network call only: the same tree and values (to float
    rounding) for one seeded decision."""
    out = []
    for frozen in (False, True):
        agent = _agent(prune=True, trials=4)
        agent.critic._frozen = agent.net.frozen_evaluator() if frozen else None
        torch.manual_seed(3)  # the MC-dropout draws
        dec = agent.act(_observation())
        out.append(dec.planner.tree)
    a, b = out
    np.testing.assert_array_equal(a["parent"], b["parent"])
    np.testing.assert_allclose(a["U"], b["U"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a["phi"], b["phi"], rtol=1e-4, atol=1e-5)


def test_settled_variant_is_full_with_the_settled_stop() -> None:
    import dataclasses

    from envs import Simulator
    from hyplan.agents import make_agent

    sim = Simulator()
    full, settled = make_agent("hyplan", sim), make_agent("hyplan_settled", sim)
    assert settled.name == "hyplan_settled"
    assert settled.config.search.stop_when_settled
    assert not full.config.search.stop_when_settled
    cfg = settled.hyplan_config
    same = dataclasses.replace(cfg, agent=dataclasses.replace(
        cfg.agent, search=dataclasses.replace(cfg.agent.search, stop_when_settled=False)))
    assert same == full.hyplan_config


def test_minmax_confidence_variant_reads_the_reference_mapping(monkeypatch) -> None:
    """``hyplan_minmax`` is ``full`` with the reference's min-max getConfidence, read from
    ``hyplan.minmax.crude.json``: phi falls linearly from 1 at the least calibrated
    variance of the calibration data to 0 at the largest; a file fitted with the other
    mapping is refused by name."""
    import json

    from envs import Simulator
    from hyplan.agents import hyplan as hyplan_module
    from hyplan.agents import make_agent
    from hyplan.agents.learners import calibration_path

    assert calibration_path("hyplan").name == "hyplan.crude.json"
    assert calibration_path("hyplan", "minmax").name == "hyplan.minmax.crude.json"
    sim = Simulator()
    full, mm = make_agent("hyplan", sim), make_agent("hyplan_minmax", sim)
    assert mm.name == "hyplan_minmax"
    assert dataclasses.replace(mm.hyplan_config, confidence="relative") == full.hyplan_config
    doc = json.loads(calibration_path("hyplan", "minmax").read_text())
    lo, hi = doc["confidence"]["v_lo"], doc["confidence"]["v_hi"]
    assert doc["config"]["mapping"] == "minmax" and 0 <= lo < hi
    cal = mm.calibration
    assert cal is not None
    var = np.array([lo, 0.75 * lo + 0.25 * hi, hi, 2 * hi])
    np.testing.assert_allclose(cal.confidence(var), [1.0, 0.75, 0.0, 0.0])
    with pytest.raises(ValueError, match="unknown confidence mapping 'cubic'"):
        HyPlanConfig(confidence="cubic")
    monkeypatch.setattr(hyplan_module, "calibration_path",
                        lambda critic, mapping="relative": calibration_path(critic))
    with pytest.raises(CalibrationFileError, match="fitted with the 'relative' confidence mapping"):
        make_agent("hyplan_minmax", sim)
