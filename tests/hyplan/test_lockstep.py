"""Lockstep planning: several searches' critic calls in one forward pass.

The evaluator is checked against the network's own per-call evaluation (each thread's
rows are its own nodes' values and states, to float rounding), its round count against
the calls the threads made, and the HyPlan training policy in lockstep against the same
policy planning the slots one after the other (the same actions and trees).
"""

from __future__ import annotations

import dataclasses
import pickle
import threading

import numpy as np
import pytest
import torch

from calibration import Calibration, Crude, VarianceConfidence
from hyplan.agents.hyplan import HyPlanTrainingPolicy
from hyplan.agents.lockstep import LockstepEvaluator, LockstepRunner
from hyplan.learning import TrainConfig, make_policy, scene_order
from hyplan.learning.factories import make_env
from hyplan.models.navppo import NavPPO, make_navppo


def _inputs(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...]]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (n, 84, 84, 3), dtype=torch.uint8, generator=g)
    x_in = torch.randn(n, 5, generator=g)
    h, c = torch.randn(n, 128, generator=g), torch.randn(n, 128, generator=g)
    return images, x_in, (h, c)


def _run_threads(ev: LockstepEvaluator, plans: list[list[int]], passes: int = 1,
                 seeds: list[int] | None = None) -> list[list]:  # fmt: skip
    """Thread t makes calls of plans[t] nodes, one after the other (with ``seeds``: its
    masks from its own generator seeded ``seeds[t]``); returns each thread's (inputs,
    outputs) per call."""
    out: list[list] = [[] for _ in plans]

    def work(t: int) -> None:
        gen = None if seeds is None else torch.Generator().manual_seed(seeds[t])
        try:
            for k, n in enumerate(plans[t]):
                args = _inputs(n, 100 * t + k)
                out[t].append((args, ev(*args, passes=passes, generator=gen)))
        finally:
            ev.leave()

    for _ in plans:
        ev.join()
    threads = [threading.Thread(target=work, args=(t,)) for t in range(len(plans))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
        assert not th.is_alive(), "a lockstep thread hung"
    return out


def test_each_thread_gets_its_own_nodes_values_from_shared_passes() -> None:
    torch.manual_seed(0)
    net = NavPPO().eval()
    ev = LockstepEvaluator(net)
    # Thread 2 leaves after one call: the second round must not wait for it.
    plans = [[3, 1], [2, 4], [5]]
    out = _run_threads(ev, plans)
    assert (ev.calls, ev.requests, ev.nodes) == (2, 5, 15)
    with torch.no_grad():
        for calls in out:
            for (images, x_in, hidden), (got, (h1, c1)) in calls:
                want, (h2, c2) = net.evaluate_nodes_with_state(images, x_in, hidden, 1)
                assert got.value_mean.shape == (images.shape[0],)
                torch.testing.assert_close(got.value_mean, want.value_mean, atol=1e-5, rtol=0)
                torch.testing.assert_close(got.logits, want.logits, atol=1e-5, rtol=0)
                torch.testing.assert_close(h1, h2, atol=1e-5, rtol=0)
                torch.testing.assert_close(c1, c2, atol=1e-5, rtol=0)
                assert torch.equal(got.value_var, torch.zeros_like(got.value_var))


def test_each_call_draws_its_masks_from_its_own_generator() -> None:
    """With MC dropout, the shared passes give each thread the values its own calls would
    give with its generator (the same masks), whatever the others' nodes in the batch."""
    torch.manual_seed(0)
    net = NavPPO().eval()
    ev = LockstepEvaluator(net)
    plans, seeds = [[3, 1], [2, 4], [5]], [11, 12, 13]
    out = _run_threads(ev, plans, passes=10, seeds=seeds)
    assert ev.calls == 2
    with torch.no_grad(), net.mc_dropout(True):
        for calls, seed in zip(out, seeds, strict=True):
            gen = torch.Generator().manual_seed(seed)
            for (images, x_in, hidden), (got, _) in calls:
                want, _ = net.evaluate_nodes_with_state(images, x_in, hidden, 10, gen)
                assert bool((want.value_var > 0).all())
                torch.testing.assert_close(got.value_mean, want.value_mean, atol=1e-5, rtol=0)
                torch.testing.assert_close(got.value_var, want.value_var, atol=1e-5, rtol=0)


def test_mc_dropout_passes_are_switched_by_the_evaluator_and_restored() -> None:
    torch.manual_seed(0)
    net = NavPPO().eval()
    ev = LockstepEvaluator(net)
    images, x_in, hidden = _inputs(4, 0)
    got, _ = ev(images, x_in, hidden, passes=10)  # no thread joined: evaluated at once
    assert bool((got.value_var > 0).all())  # ten dropout passes disagree
    assert not any(d.active for d in net.mc_dropout_layers())
    one, _ = ev(images, x_in, hidden, passes=1)
    assert torch.equal(one.value_var, torch.zeros(4))


def test_a_failing_forward_pass_reaches_every_thread_that_waited() -> None:
    net = NavPPO().eval()
    ev = LockstepEvaluator(net)
    net.encoder.module.forward = None  # type: ignore[assignment]  # calling it raises
    errors: list[BaseException] = []

    def work(t: int) -> None:
        try:
            ev(*_inputs(2, t), passes=1)
        except TypeError as exc:
            errors.append(exc)
        finally:
            ev.leave()

    for _ in range(3):
        ev.join()
    threads = [threading.Thread(target=work, args=(t,)) for t in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert len(errors) == 3
    with pytest.raises(RuntimeError, match="without a join"):
        ev.leave()


def test_the_runner_keeps_slot_order_and_pickles_without_its_threads() -> None:
    ev = LockstepEvaluator(NavPPO().eval())
    runner = LockstepRunner(ev)
    assert runner.map(lambda i, x: (i, x * 2), [5, 6, 7]) == [(0, 10), (1, 12), (2, 14)]
    assert ev._active == 0  # every slot left
    clone = pickle.loads(pickle.dumps(runner))
    assert clone.map(lambda i, x: i + x, [1, 1]) == [1, 2]
    runner.close()


def test_lockstep_needs_a_trial_cap() -> None:
    with pytest.raises(ValueError, match=r"planner_envs=4 .* set max_trials"):
        TrainConfig(method="hyplan", planner_envs=4)
    TrainConfig(method="hyplan", planner_envs=4, max_trials=2)  # accepted
    with pytest.raises(ValueError, match="planner_envs must be >= 1"):
        TrainConfig(method="hyplan", planner_envs=0)


def _rollout(cfg: TrainConfig, steps: int, mc: bool = False) -> tuple[list, object]:
    """``steps`` steps of 3 scenes; with ``mc`` the critic's F = 10 MC-dropout passes give
    phi = 1 - 20 var (clipped; the raw statistics), which prunes: the masks then shape
    every tree."""
    torch.manual_seed(0)
    modules = make_navppo(cfg.net)
    policy = make_policy(cfg, modules)
    if mc:
        conf = VarianceConfidence(0.0, 0.05)  # phi = (0.05 - var) / 0.05
        cal = Calibration(Crude(np.array([-3.0, 1.0, -3.0, 1.0])), conf, conf, "test", "0" * 64)
        deployed = dataclasses.replace(policy.config, calibration="raw", prune=True)
        policy = HyPlanTrainingPolicy(modules.net, modules.actor, deployed, calibration=cal,
                                      lockstep=cfg.planner_envs > 1)  # fmt: skip
        torch.manual_seed(123 if cfg.planner_envs > 1 else 0)  # the global RNG plays no part
    env = make_env(modules, scene_order(cfg), cfg.seed, 3, sim_config=cfg.sim_config())
    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)
    return td, policy


@pytest.mark.parametrize("mc", [False, True], ids=["training-bounds", "mc-dropout"])
def test_the_training_policy_in_lockstep_plans_as_one_slot_after_the_other(mc: bool) -> None:
    """Three scenes, trial-capped searches: the lockstep policy takes the same actions with
    the same trees (node counts) and root values as the sequential one, while its critic
    evaluates the three searches' nodes in shared passes; with MC dropout each search's
    masks come from its own agent's generator in both."""
    base = dict(method="hyplan", seed=1, num_scenarios=20, max_trials=2, time_budget_s=5.0,
                families=("S1", "S6"), out_dir="")  # fmt: skip
    seq, _ = _rollout(TrainConfig(**base), 6, mc)
    lock, policy = _rollout(TrainConfig(**base, planner_envs=3), 6, mc)
    assert torch.equal(seq["acc"], lock["acc"])
    assert torch.equal(seq["planner_bnn"], lock["planner_bnn"])
    torch.testing.assert_close(seq["planner_value"], lock["planner_value"], atol=1e-5, rtol=0)
    ev = policy.lockstep.evaluator
    assert ev.requests > ev.calls  # several searches' calls answered per pass
    assert ev._active == 0


def test_a_training_run_in_lockstep_logs_whole_episodes_of_the_pool(tmp_path) -> None:
    """``hyplan train --planner-envs 3``: whole episodes of distinct scenes of the pool, one
    update each; a resumed run may change the number of scenes in lockstep."""
    from hyplan.learning import LOG_NAME, train

    cfg = TrainConfig(method="hyplan", episodes=3, out_dir=str(tmp_path), families=("S1",),
                      num_scenarios=16, max_trials=1, time_budget_s=30.0, max_depth=5,
                      planner_envs=3, checkpoint_every=1, record=False)  # fmt: skip
    res = train(cfg)
    assert res.counters["episodes"] == 3 and res.counters["updates"] == 3
    ids = [e.scene_id for e in res.episodes]
    pool = [s.scene_id for s in scene_order(cfg)]
    assert len(set(ids)) == 3 and set(ids) <= set(pool[:3])  # the three slots' scenes
    assert res.counters["frames"] == sum(e.length for e in res.episodes)
    import dataclasses

    more = train(dataclasses.replace(cfg, episodes=4, planner_envs=1), resume=True)
    assert more.counters["episodes"] == 4
    assert len((tmp_path / LOG_NAME).read_text().splitlines()) == 4


def _draw_in_child(crit, queue) -> None:
    import torch

    queue.put(torch.rand(4, generator=crit.generator).tolist())


def test_a_critic_crosses_to_a_spawned_process_with_its_generator_state():
    """torch.multiprocessing cannot send a torch.Generator to a spawned process (its state
    goes through shared memory: "unable to resize file"), which broke HyPlan's training
    collectors; the critic sends its generator's state as bytes, so the child draws the
    same masks as the parent would."""
    import torch
    import torch.multiprocessing as tmp

    from hyplan.agents.critic import NodeCritic

    gen = torch.Generator().manual_seed(11)
    torch.rand(3, generator=gen)
    crit = NodeCritic.__new__(NodeCritic)
    crit.__dict__.update({"generator": gen, "other": 5})
    ctx = tmp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_draw_in_child, args=(crit, queue))
    proc.start()
    drawn = queue.get(timeout=120)
    proc.join(60)
    assert proc.exitcode == 0
    assert drawn == torch.rand(4, generator=gen).tolist()
