"""CTS2Env: TorchRL specs, seeding, batching, ParallelEnv, the collector and bad input."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from envs import CTS2Env, InvalidActionError, Simulator
from hyplan.agents.policy import AgentPolicy
from hyplan.agents.reactive import ReactiveAgent


def reactive_policy() -> AgentPolicy:
    """The reactive reference agent as a TorchRL policy (one agent per batch slot)."""
    sim = Simulator()
    return AgentPolicy(lambda i: ReactiveAgent(sim))


def test_check_env_specs_single_and_batched() -> None:
    check_env_specs(CTS2Env(split="test", families="S3"))
    check_env_specs(CTS2Env(split="test", num_scenes=3, shuffle=True, seed=1))


def _random_rollout(seed: int) -> TensorDict:
    env = CTS2Env(split="train", shuffle=True, seed=seed)
    torch.manual_seed(seed)
    return env.rollout(40, break_when_any_done=False)


def test_same_seed_same_episode() -> None:
    a, b = _random_rollout(3), _random_rollout(3)
    assert torch.equal(a["next", "ego"], b["next", "ego"])
    assert torch.equal(a["scene_index"], b["scene_index"])
    c = _random_rollout(4)
    assert not torch.equal(a["next", "ego"], c["next", "ego"])


def test_observation_content_and_reward_components() -> None:
    env = CTS2Env(scene_pool=["S4/test/0100"])
    td = env.rollout(200, reactive_policy())
    last = td[-1]["next"]
    comps = last["reward_components"]
    total = sum(comps[k] for k in comps.keys())  # noqa: SIM118 (TensorDict)
    torch.testing.assert_close(total, last["reward"])
    assert td["next", "done"][-1].item() and not td["next", "done"][:-1].any()
    assert td["next", "events", "goal"][-1].item()
    # prev_reward of step t+1 is the reward of step t
    torch.testing.assert_close(td["next", "prev_reward"][1:], td["next", "reward"][1:])
    torch.testing.assert_close(td["prev_reward"][1:], td["next", "reward"][:-1])
    # history: the newest entry is the current observation
    torch.testing.assert_close(td["next", "exo_hist"][:, -1], td["next", "exo_pos"])
    torch.testing.assert_close(td["next", "exo_hist"][1:, -2], td["next", "exo_hist"][:-1, -1])
    assert (td["layout_id"] == 3).all()


def test_scene_index_in_reset_selects_the_scene() -> None:
    env = CTS2Env(split="test", families="S3")
    td = env.reset(TensorDict({"scene_index": torch.tensor(412)}, batch_size=[]))
    assert td["scene_index"].item() == 412
    assert env.current_scenes()[0].scene_id == "S3/test/0412"


def test_bad_actions_raise_before_the_state_changes() -> None:
    env = CTS2Env(split="test", families="S1")
    td = env.reset()
    before = env.world.ego.copy()
    cases = [
        ({"acc": torch.tensor(1.0), "steer": torch.zeros(1)}, "integer action index"),
        ({"acc": torch.tensor(3), "steer": torch.zeros(1)}, "allowed: 0=DECELERATE"),
        ({"acc": torch.tensor(1), "steer": torch.tensor([float("nan")])}, "finite"),
        ({"acc": torch.tensor(1), "steer": torch.tensor([1.2])}, "steer out of range"),
        ({"acc": torch.tensor([1, 1]), "steer": torch.zeros(1)}, "shape"),
    ]
    for action, msg in cases:
        bad = td.clone()
        bad.update(action)
        with pytest.raises(InvalidActionError, match=msg):
            env.step(bad)
        np.testing.assert_array_equal(env.world.ego, before)


def test_batched_env_resets_done_slots_only() -> None:
    env = CTS2Env(split="test", num_scenes=4, seed=0)
    td = env.rollout(120, reactive_policy(), break_when_any_done=False)
    assert td.batch_size == torch.Size([4, 120])
    done = td["next", "done"].squeeze(-1)
    assert done.any()
    # after a done step the slot shows a new scene starting at t = 0
    b, t = map(int, done.nonzero()[0])
    assert td["time_s"][b, t + 1].item() == 0.0
    assert td["scene_index"][b, t + 1] != td["scene_index"][b, t]


@pytest.mark.slow
def test_parallel_env_and_collector() -> None:
    penv = ParallelEnv(2, functools.partial(CTS2Env, split="test", families="S1"))
    try:
        check_env_specs(penv)
    finally:
        penv.close()
    coll = Collector(
        lambda: CTS2Env(split="test", families="S4"),
        reactive_policy(),
        frames_per_batch=64,
        total_frames=128,
        auto_register_policy_transforms=False,  # the agents keep their own state
    )
    batches = list(coll)
    coll.shutdown()
    assert len(batches) == 2 and batches[0].numel() == 64
    assert batches[0]["next", "events", "goal"].any()


def test_parallel_env_steps() -> None:
    penv = ParallelEnv(2, functools.partial(CTS2Env, split="test", families="S1"))
    try:
        td = penv.rollout(10, reactive_policy())
        assert td.batch_size == torch.Size([2, 10])
        assert (td["next", "ego"][:, -1, 0] > 0).all()
    finally:
        penv.close()
