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
from planners.model import UpperBound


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
    """Records the calibration's inputs and outputs, and the critic's upper bounds: per
    query the node ids, ``L_tr`` (the search's lower bound, ``query.lower``), U and the
    confidence the critic handed the search (None: a plain upper bound)."""

    def __init__(self, agent: HyPlanAgent) -> None:
        self.stats: list[tuple[np.ndarray, ...]] = []
        self.uppers: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
        fn = agent.critic.value_stats
        assert fn is not None

        def stats(mean, var):
            out = fn(mean, var)
            self.stats.append((mean.copy(), var.copy(), *(np.asarray(o).copy() for o in out)))
            return out

        agent.critic.value_stats = stats
        upper = agent.critic.upper

        def spy_upper(query):
            out = upper(query)
            u, phi = (out.values, out.confidence) if isinstance(out, UpperBound) else (out, None)
            assert query.lower is not None
            self.uppers.append((np.array(query.node_ids), np.array(query.lower), np.array(u),
                                None if phi is None else np.array(phi)))  # fmt: skip
            return out

        agent.critic.upper = spy_upper  # type: ignore[method-assign]

    def bounds(self, dec) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]]:
        """Per query: the search's stored lower bound at creation, L_tr, U and phi."""
        lower = np.asarray(dec.info["tree"]["default_lower"])
        return [(lower[ids], ltr, up, phi) for ids, ltr, up, phi in self.uppers]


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
    bounds = spy.bounds(dec)
    assert spy.stats and bounds
    for (mean, var, mu, v, phi), (lo, ltr, up, given) in zip(spy.stats, bounds, strict=True):
        sd = np.sqrt(var)
        assert (var > 0).any()  # F = 10 MC-dropout passes, not one deterministic pass
        np.testing.assert_allclose(mu, mean - sd)  # mu + sigma mean(z), mean(z) = -1
        np.testing.assert_allclose(v, 4.0 * var)
        np.testing.assert_allclose(phi, np.clip(1.0 - 4.0 * var / 0.05, 0.0, 1.0))
        np.testing.assert_allclose(up, np.maximum(mu, ltr))  # U = max(mu~, L_tr)
        np.testing.assert_array_equal(given, phi)  # the search got phi with U
        np.testing.assert_allclose(lo, (1.0 - phi) * ltr + phi * up)  # the search's blend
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
    dec = agent.act(_observation())
    for (_, _, mu, _, _), (lo, ltr, up, phi) in zip(spy.stats, spy.bounds(dec), strict=True):
        assert phi is None  # a plain upper bound: the search does not blend
        np.testing.assert_array_equal(lo, ltr)
        np.testing.assert_allclose(up, np.maximum(mu, ltr))
    assert not dec.info["tree"]["confidence"].any()
    assert np.isfinite(dec.planner.tree["phi"]).all()  # still recorded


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
    # the search's rule, by hand: phi = 1 closes every unexpanded node's blended gap (L = U)
    # that L_tr leaves open by WEU with the final root gap
    cfg = agent.config.search
    searched = dec.info["tree"]
    depth, upper = tree["depth"], np.asarray(tree["U"])
    root_gap = upper[0] - tree["L"][0]
    scale = cfg.discount ** depth.astype(float)
    leaf = ~searched["expanded"] & (depth > 0) & (depth < cfg.max_depth)
    want = leaf & (scale * (upper - tree["L"]) <= cfg.xi * root_gap)
    want &= scale * (upper - tree["L_tr"]) > cfg.xi * root_gap
    np.testing.assert_array_equal(closed, want)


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
    full = VARIANTS["full"]
    assert (full.calibration, full.prune, full.sample_action) == ("crude", True, True)
    assert full.agent.pipeline.predictor == "autobots" and full.visible_only_nodes
    assert VARIANTS["no-pruning"] == dataclasses.replace(full, prune=False)
    assert VARIANTS["no-calibration"] == dataclasses.replace(full, calibration="raw")
    assert VARIANTS["no-prediction"].agent.pipeline.predictor == "cv"
    train = VARIANTS["training-planner"]
    assert train.frozen_critic and not (train.prune or train.sample_action)
    assert train.calibration == "none" and train.agent.search.num_scenarios == 100
    with pytest.raises(TypeError):
        VARIANTS["full"] = train  # type: ignore[index]


def test_set_overrides_apply_on_top_of_a_variant() -> None:
    """One factory per variant name; ``--set`` values, parsed against the declared field
    types, replace the variant's own (``prune``) and reach the search (``prune_gap``)."""
    from envs import Simulator
    from hyplan.agents import make_agent

    agent = make_agent("hyplan_no_pruning", Simulator(),
                       {"prune": "true", "search.prune_gap": "0.001", "search.max_trials": "3"})
    cfg = agent.hyplan_config
    assert agent.name == "hyplan_no_pruning" and cfg.prune and agent.critic.prune
    assert cfg.agent.search.prune_gap == 0.001 and cfg.agent.search.max_trials == 3
    assert dataclasses.replace(cfg, agent=VARIANTS["no-pruning"].agent) == VARIANTS["full"]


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
