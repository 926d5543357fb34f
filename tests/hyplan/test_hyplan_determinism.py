"""HyPlan is deterministic under a trial cap: its MC-dropout masks come from the critic's own
generator, seeded per episode, so an episode does not depend on what the agent or torch's
global generator did before it (the evaluation-level check, one worker against two and a
resumed run, is in test_evaluation.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from calibration import Calibration, Crude
from calibration.confidence import relative_confidence
from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents import run_episode
from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
from hyplan.models.navppo import make_navppo

torch.set_num_threads(1)
SCENE, OTHER = scenes(["S1"], "test")[0], scenes(["S4"], "test")[0]


def _agent() -> HyPlanAgent:
    """An untrained critic with F = 10 passes whose raw variance drives phi (pruning on), a
    trial cap, the frozen (deployment) network path."""
    torch.manual_seed(0)
    net = make_navppo().net
    with torch.no_grad():
        net.critic_head.module.linear.bias.fill_(1.0)  # optimistic: U > L_tr, trees grow
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=4, time_budget_s=30.0,
                                    max_depth=6, sample_action=True)  # fmt: skip
    cfg = dataclasses.replace(cfg, calibration="raw", prune=True, frozen_critic=True)
    conf = relative_confidence(0.05)
    cal = Calibration(Crude(np.array([0.0, 1.0, 0.0, 1.0])), conf, conf, "test", "0" * 64)
    return HyPlanAgent(net, cfg, calibration=cal)


def _trees(agent: HyPlanAgent, sim: Simulator, scene, seed: int) -> list[dict]:
    """The first three decisions' trees of ``scene`` (the episode loop's reset and seed)."""
    out: list[dict] = []
    run_episode(sim, scene, agent, max_steps=3, seed=seed,
                on_step=lambda rec, dec: out.append(dict(dec.planner.tree)))  # fmt: skip
    return out


def _same(a: list[dict], b: list[dict]) -> bool:
    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k], equal_nan=True) for k in x)
        for x, y in zip(a, b)
    )


def test_an_episode_does_not_depend_on_what_ran_before_it() -> None:
    sim = Simulator()
    agent = _agent()
    torch.manual_seed(5)
    np.random.seed(5)  # noqa: NPY002  (numpy's global generator is what is checked)
    torch_state, np_state = torch.get_rng_state(), np.random.get_state()[1].copy()  # noqa: NPY002
    first = _trees(agent, sim, SCENE, seed=0)
    # no draw from torch's or numpy's global generators anywhere in the agent's path
    assert torch.equal(torch.get_rng_state(), torch_state)
    assert np.array_equal(np.random.get_state()[1], np_state)  # noqa: NPY002
    assert len(first) == 3 and len(first[0]["parent"]) > 4
    phi = np.concatenate([t["phi"] for t in first])
    assert np.nanmax(phi) > 0.0 and np.nanstd(phi) > 0.0  # the masks shape the bounds
    _trees(agent, sim, OTHER, seed=0)  # another episode draws masks in between
    torch.manual_seed(6)  # and the global generator is elsewhere
    torch.rand(1000)
    again = _trees(agent, sim, SCENE, seed=0)
    assert _same(first, again)
    # a fresh agent (a worker process, a resumed run) gives the same episode
    assert _same(first, _trees(_agent(), sim, SCENE, seed=0))
    # another run seed: other masks, so other node values
    other = _trees(_agent(), sim, SCENE, seed=1)
    assert not np.array_equal(other[0]["phi"], first[0]["phi"], equal_nan=True)


def test_reset_seeds_the_critic_generator_from_the_episode_seed() -> None:
    """With a scene: scene_seed(run seed, scene), as the action's sampling; without one (a
    collector slot): the seed given, else the config's."""
    from hyplan.agents.base import scene_seed

    agent = _agent()

    def draw() -> torch.Tensor:
        return torch.rand(4, generator=agent.critic.generator)

    agent.reset(SCENE, 3)
    a = draw()
    assert torch.equal(a, torch.rand(4, generator=torch.Generator().manual_seed(
        scene_seed(3, SCENE))))  # fmt: skip
    agent.reset(None, 17)
    assert torch.equal(draw(), torch.rand(4, generator=torch.Generator().manual_seed(17)))
    agent.reset()
    assert torch.equal(draw(), torch.rand(4, generator=torch.Generator().manual_seed(0)))
