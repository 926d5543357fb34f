"""Collector workers: the process backend and Ray (optional extra) collect the learners'
[num_envs, rollout_len] batches with the learner's current weights.

The check that weights reach the workers: after the trainer sets the actor so that it
always brakes (a huge DECELERATE bias) and calls ``update_policy_weights_()``, the episodes
collected afterwards by every worker hold DECELERATE only, whereas the untrained actor
samples all three actions.
"""

from __future__ import annotations

import importlib.util

import pytest
import torch

from envs.actions import Action
from hyplan.learning import TrainConfig, make_collector, make_policy, scene_order
from hyplan.learning.factories import TRAIN_SCENE_KEY
from hyplan.models.navppo import make_navppo

pytestmark = pytest.mark.slow


def _force_decelerate(modules) -> None:
    head = modules.net.actor_head.module.linear
    with torch.no_grad():
        head.weight.zero_()
        head.bias.copy_(torch.tensor([-50.0, -50.0, -50.0]))
        head.bias[int(Action.DECELERATE)] = 50.0


def _check_backend(backend: str, tmp_path) -> None:
    cfg = TrainConfig(method="navppo", episodes=4, num_collectors=2, backend=backend,
                      out_dir=str(tmp_path), families=("S1",), seed=3, num_envs=2,
                      rollout_len=16)  # fmt: skip
    torch.manual_seed(0)
    modules = make_navppo(cfg.net)
    collector = make_collector(cfg, modules, make_policy(cfg, modules), scene_order(cfg))
    if backend == "process":
        assert collector.num_sub_threads == cfg.threads == 1  # one torch thread per worker
    try:
        if backend == "ray":  # as the training loop does: the remote workers' first weights
            collector.update_policy_weights_()
        it = iter(collector)
        first = next(it)
        assert first.batch_size == torch.Size([2, 16])  # one worker's [num_envs, T] batch
        # Worker w walks the scenes w, w + 2, ... of the order; its first slots start there.
        worker = int(first[TRAIN_SCENE_KEY][0, 0]) % 2
        assert first[TRAIN_SCENE_KEY][:, 0].tolist() == [worker, worker + 2]
        assert bool(first["is_init"][:, 0].all())
        acts = set(first["acc"].reshape(-1).tolist())
        assert len(acts) >= 2, f"the untrained actor should sample several actions, got {acts}"
        _force_decelerate(modules)
        collector.update_policy_weights_()
        # Episodes already in flight (or queued, on a loaded machine) used the old weights;
        # within a few more batches both workers run the new ones: two batches in a row
        # that hold DECELERATE only (the untrained actor samples all three actions).
        braking = []
        for _ in range(8):
            batch = next(it)
            braking.append(set(batch["acc"].reshape(-1).tolist()) == {int(Action.DECELERATE)}
                           and int(batch.numel()) >= 2)  # fmt: skip
            if braking[-2:] == [True, True]:
                break
    finally:
        collector.shutdown()
    assert braking[-2:] == [True, True], braking


def test_process_workers_receive_weights(tmp_path) -> None:
    _check_backend("process", tmp_path)


@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="Ray is optional: pip install 'hyplan[ray]'"
)
def test_ray_workers_receive_weights(tmp_path) -> None:
    _check_backend("ray", tmp_path)


def _constant_critic(modules, value: float) -> None:
    """The critic head outputs ``value`` for every input (zero weights, that bias)."""
    head = modules.net.critic_head.module.linear
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(value)


@pytest.mark.parametrize("planner_envs", [1, 2])
def test_hyplan_process_workers_plan_with_the_learners_critic(tmp_path, planner_envs) -> None:
    """HyPlan's training policy (IS-DESPOT* with the critic's bounds) pickles into worker
    processes (it did not: its agent factory was a closure), and a critic the trainer
    changes reaches the workers' searches: the root value they record becomes the
    constant the trainer set. With two scenes per worker in lockstep too (the shared
    evaluator's network is the policy's, which the trainer's weights reach)."""
    cfg = TrainConfig(method="hyplan", episodes=4, num_collectors=2, backend="process",
                      out_dir=str(tmp_path), families=("S1",), seed=3, num_scenarios=10,
                      max_trials=1, time_budget_s=1.0, planner_envs=planner_envs)  # fmt: skip
    torch.manual_seed(0)
    modules = make_navppo(cfg.net)
    _constant_critic(modules, 0.25)
    collector = make_collector(cfg, modules, make_policy(cfg, modules), scene_order(cfg))
    values = []
    try:
        it = iter(collector)
        first = next(it)  # one whole episode of one worker
        assert torch.allclose(first["planner_value"], torch.full_like(first["planner_value"],
                                                                      0.25))  # fmt: skip
        _constant_critic(modules, 0.75)
        collector.update_policy_weights_()
        for _ in range(12):  # episodes in flight ran on the old weights
            ep = next(it)
            values.append(round(float(ep["planner_value"].mean()), 4))
            if values[-2:] == [0.75, 0.75]:
                break
    finally:
        collector.shutdown()
    assert values[-2:] == [0.75, 0.75], values


def test_a_policy_that_does_not_pickle_is_refused_before_workers_start(tmp_path) -> None:
    cfg = TrainConfig(method="navppo", episodes=1, num_collectors=2, backend="process",
                      out_dir=str(tmp_path), families=("S1",), num_envs=1)  # fmt: skip
    modules = make_navppo(cfg.net)
    policy = make_policy(cfg, modules)
    policy.not_picklable = lambda x: x  # a closure: the failure HyPlan's policy once had
    with pytest.raises(RuntimeError, match="does not pickle"):
        make_collector(cfg, modules, policy, scene_order(cfg))
