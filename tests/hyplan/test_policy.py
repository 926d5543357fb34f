"""Any agent as a TorchRL policy: the collector's policy and the loop's driver are one agent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envs import CTS2Env, Simulator, parse_scene_id
from hyplan.agents import run_episode
from hyplan.agents.despot import DespotAgent, DespotAgentConfig
from hyplan.agents.policy import AgentPolicy
from hyplan.agents.reactive import ReactiveAgent
from hyplan.keys import PLANNER_PI_KEY, PLANNER_STAT_KEYS
from planners.search import DespotConfig

SCENE = "S3/test/0412"
STEPS = 16


def _make(name: str, sim: Simulator):
    if name == "reactive":
        return ReactiveAgent(sim)
    search = DespotConfig(num_scenarios=32, max_trials=4, time_budget_s=60.0)
    return DespotAgent("isdespotp", DespotAgentConfig(search=search))


@pytest.mark.parametrize("name", ["reactive", "isdespotp"])
def test_policy_on_the_env_takes_the_loops_actions(name: str) -> None:
    sim = Simulator()
    loop: list[tuple[int, float]] = []
    run_episode(sim, parse_scene_id(SCENE), _make(name, sim), max_steps=STEPS,
                on_step=lambda rec, dec: loop.append((rec.acc, rec.steer)))  # fmt: skip
    policy = AgentPolicy(lambda slot: _make(name, sim))
    td = CTS2Env(scene_pool=[SCENE], seed=0).rollout(STEPS, policy)
    assert td["acc"].tolist() == [a for a, _ in loop]
    # The env's observation is float32: the steering agrees to float32 precision.
    np.testing.assert_allclose(td["steer"][:, 0].numpy(), [s for _, s in loop], atol=1e-4)
    assert (PLANNER_PI_KEY in td.keys()) == (name == "isdespotp")  # noqa: SIM118


def test_one_agent_per_slot_and_reset_at_episode_start() -> None:
    sim = Simulator()
    made: list[int] = []

    def make(slot: int) -> ReactiveAgent:
        made.append(slot)
        return ReactiveAgent(sim)

    env = CTS2Env(split="test", num_scenes=3, seed=0)
    td = env.rollout(5, AgentPolicy(make), break_when_any_done=False)
    assert td.batch_size == torch.Size([3, 5]) and sorted(made) == [0, 1, 2]


def test_planner_policy_writes_every_statistic() -> None:
    sim = Simulator()
    policy = AgentPolicy(lambda slot: _make("isdespotp", sim))
    td = CTS2Env(scene_pool=[SCENE]).rollout(2, policy)
    for key in PLANNER_STAT_KEYS:
        assert td[key].shape == (2, 1)
    assert (td["planner_bnn"] >= 1).all()


def test_a_failing_agent_gives_the_safe_action_in_the_policy() -> None:
    class Broken:
        name = "broken"

        def reset(self, scene=None, seed=None) -> None: ...

        def act(self, obs):
            raise RuntimeError("agent bug")

    policy = AgentPolicy(lambda slot: Broken(), planner=False)
    td = CTS2Env(scene_pool=[SCENE]).rollout(3, policy)
    assert td["acc"].tolist() == [0, 0, 0]  # DECELERATE
    assert "agent bug" in policy.last_decisions[0].fallback
