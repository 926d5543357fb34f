"""Benchmarks of the learning side (``hyplan bench nn`` / ``hyplan bench train``).

Both run one torch thread, as the collectors do, and time steady state: the first calls
(numba compilation, caches, allocator growth) are run untimed first.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch
from tensordict import TensorDictBase

from hyplan.learning.batches import update_batch
from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import (
    make_collector,
    make_env,
    make_loss,
    make_policy,
    scene_order,
    torch_threads,
)
from hyplan.models.navppo import make_navppo

__all__ = ["bench_episode_pool", "bench_nn", "bench_train"]


NN_BATCH_SIZES = (1, 2, 4, 8, 16, 32)
"""Belief nodes per critic call that :func:`bench_nn` times (a search expansion's new nodes:
the three actions times their observation branches; the root alone)."""

NN_PATHS = ("frozen", "eager")
"""The network calls :func:`bench_nn` can time: ``frozen`` (the deployment critic,
:class:`~hyplan.models.navppo.FrozenNodeEvaluator`) and ``eager``
(:meth:`~hyplan.models.navppo.NavPPO.evaluate_nodes_with_state`: the training critic's
call, and the one this benchmark used to time alone)."""


def bench_nn(
    passes: int = 10, sizes: tuple[int, ...] = NN_BATCH_SIZES, rounds: int = 15,
    repeats: int = 15, paths: tuple[str, ...] = NN_PATHS,
) -> dict[str, float]:  # fmt: skip
    """Cost of the critic's network call per belief node and per call, one torch thread.

    Each path evaluates ``n`` nodes (random images and states) with ``passes`` MC-dropout
    passes on (masks from a seeded generator) for each ``n`` in ``sizes``. The calls are
    timed in ``rounds`` rounds that go over every (path, size) in turn, ``repeats`` calls
    each after untimed ones, by the thread's CPU time (``time.thread_time``: with one torch
    thread all of a call's work runs in it, and the time other processes hold the core is
    not counted) and by the wall clock. A size's time is the smallest of its rounds'
    medians (load from other processes only ever adds), and a least-squares line through
    (n, time) gives the cost per node (slope) and the fixed cost per call (intercept).
    The batch of 16 nodes is reported too (DESIGN.md "Networks": one forward pass per
    expansion; target <= 5 ms).

    Returns:
        per path, ``{prefix}ms_per_node`` and ``{prefix}fixed_ms_per_call`` (CPU time),
        ``{prefix}wall_ms_per_node`` and ``{prefix}wall_fixed_ms_per_call`` [ms], the
        prefix ``nn_`` for ``frozen`` (the deployment path, the one the targets are for)
        and ``nn_eager_`` for ``eager``; ``median_ms`` and ``eager_median_ms``, the CPU
        time of a call of 16 nodes [ms]; and ``passes``.
    """
    unknown = set(paths) - set(NN_PATHS)
    if unknown:
        raise ValueError(f"unknown network paths {sorted(unknown)}; allowed: {', '.join(NN_PATHS)}")
    with torch_threads(1):
        torch.manual_seed(0)
        net = make_navppo().net.eval()
        calls = {"frozen": net.frozen_evaluator(), "eager": net.evaluate_nodes_with_state}
        inputs = {}
        for n in sorted(set(sizes) | {16}):
            images = torch.randint(0, 256, (n, 84, 84, 3), dtype=torch.uint8)
            inputs[n] = (images, torch.randn(n, net.config.x_in_size), net.initial_state(n))
        gen = torch.Generator().manual_seed(0)
        best: dict[tuple[str, str, int], float] = {}
        with net.mc_dropout(True):
            for _ in range(rounds):
                for path in paths:
                    fn = calls[path]
                    for n, (images, x_in, hidden) in inputs.items():
                        for _ in range(3):
                            fn(images, x_in, hidden, passes, gen)
                        cpu, wall = [], []
                        for _ in range(repeats):
                            c0, w0 = time.thread_time(), time.perf_counter()
                            fn(images, x_in, hidden, passes, gen)
                            wall.append(1e3 * (time.perf_counter() - w0))
                            cpu.append(1e3 * (time.thread_time() - c0))
                        for clock, times in (("cpu", cpu), ("wall", wall)):
                            key = (path, clock, n)
                            best[key] = min(best.get(key, np.inf), float(np.median(times)))
    out: dict[str, float] = {"passes": float(passes)}
    ns = np.array(sizes, float)
    for path in paths:
        prefix = "nn_" if path == "frozen" else f"nn_{path}_"
        for clock, name in (("cpu", prefix), ("wall", f"{prefix}wall_")):
            per_node, fixed = np.polyfit(ns, [best[(path, clock, n)] for n in sizes], 1)
            out[f"{name}ms_per_node"] = float(per_node)
            out[f"{name}fixed_ms_per_call"] = float(fixed)
        out["median_ms" if path == "frozen" else f"{path}_median_ms"] = best[(path, "cpu", 16)]
    return out


def _collector_rate(config: TrainConfig, decisions: int, warmup_batches: int) -> tuple[float, list]:
    """Decisions per second of ``config``'s collector after ``warmup_batches`` untimed
    batches, over batches until ``decisions`` are timed; also the batches collected."""
    torch.manual_seed(config.seed)
    modules = make_navppo(config.net)
    threads = torch.get_num_threads()
    collector = make_collector(config, modules, make_policy(config, modules), scene_order(config))
    batches = []
    try:
        it = iter(collector)
        for _ in range(warmup_batches):
            batches.append(next(it))
        frames = 0
        t0 = time.perf_counter()
        while frames < decisions:
            batches.append(next(it))
            frames += int(batches[-1].numel())
        dt = time.perf_counter() - t0
    finally:
        collector.shutdown()
        # TorchRL's multi-process collector changes this process's torch threads (at start
        # and at shutdown); the next figures run with the thread count they were given.
        torch.set_num_threads(threads)
    return frames / dt, batches


def _update_rate(config: TrainConfig, warm: TensorDictBase, timed: TensorDictBase) -> float:
    """Collected decisions per second of :func:`update_batch` wall time (one untimed
    update on ``warm`` first)."""
    torch.manual_seed(config.seed)
    modules = make_navppo(config.net)
    loss_module = make_loss(config, modules)
    opt = torch.optim.Adam(modules.net.parameters(), lr=config.lr)
    params = list(modules.net.parameters())
    update_batch(config, loss_module, opt, params, warm.clone())
    t0 = time.perf_counter()
    update_batch(config, loss_module, opt, params, timed.clone())
    return timed.numel() / (time.perf_counter() - t0)


def bench_train(
    decisions: int = 512, seed: int = 0, warmup: int = 10, workers: int = 2
) -> dict[str, float]:
    """Collection and update speed of the training, in steady state, one torch thread.

    * NavPPO collection through the training's own ``Collector`` (perception + policy +
      env + TorchRL's per-step machinery) with one env of ``B = 1`` (``T = 32``) and of
      ``B = 16`` scenes (``T = 32``), and, when ``workers > 1``, ``workers`` process
      collectors of ``B = 16`` and of ``B = 32`` each (``T = 16``; the learner receives
      their batches, ``4 * decisions`` timed). One batch (each worker's first) is
      untimed, then batches until ``decisions``.
    * The NavPPO and NavA2C updates (:func:`update_batch`, default epochs and
      minibatches) on a collected ``[16, 32]`` batch, one untimed update first.
    * HyPlan's training collection (IS-DESPOT*, K = 100): an untrained critic on one
      scene with the 75 ms budget, ``warmup`` untimed decisions then 40 timed ones, and,
      when ``workers > 1``, through ``workers`` process collectors (whole episodes, each
      worker's first untimed, then episodes until ``decisions // 2`` decisions); and the
      shipped critic with a cap of 2 trials (the long run's ``--max-trials 2``) on
      :data:`LOCKSTEP_SCENES` scenes at once, 2 untimed steps then 10: their slots one
      after the other (``_seq``), in lockstep (their critic calls batched,
      :mod:`hyplan.agents.lockstep`) and, when ``workers > 1``, in lockstep in
      ``workers`` processes at once (the sum of their rates).
    * The hybrid baselines' episode pool (:func:`bench_episode_pool`, HyLEAP).

    Returns:
        ``navppo_b1_decisions_per_s``, ``navppo_b16_decisions_per_s``,
        ``navppo_{workers}proc_b{16,32}_decisions_per_s`` (decisions per second of
        collection), ``navppo_update_decisions_per_s`` and
        ``nava2c_update_decisions_per_s`` (collected decisions per second of update wall
        time), ``hyplan_decisions_per_s``, ``hyplan_trials2_b32_seq_decisions_per_s``,
        ``hyplan_trials2_b32_decisions_per_s``, ``hyplan_{workers}proc_decisions_per_s``,
        ``hyplan_{workers}proc_trials2_b32_decisions_per_s``,
        and :func:`bench_episode_pool`'s figures.
    """
    out: dict[str, float] = {}
    with torch_threads(1):
        base = TrainConfig(method="navppo", seed=seed, out_dir="", record=False)
        b1 = dataclasses.replace(base, num_envs=1, rollout_len=32)
        out["navppo_b1_decisions_per_s"], _ = _collector_rate(b1, decisions, 1)
        b16 = dataclasses.replace(base, num_envs=16, rollout_len=32)
        out["navppo_b16_decisions_per_s"], batches = _collector_rate(b16, decisions, 1)
        out["navppo_update_decisions_per_s"] = _update_rate(b16, batches[0], batches[1])
        a2c = dataclasses.replace(b16, method="nava2c")
        out["nava2c_update_decisions_per_s"] = _update_rate(a2c, batches[0], batches[1])
        if workers > 1:  # last: the worker processes may take a moment to wind down
            for b in (16, 32):
                procs = dataclasses.replace(
                    base, num_envs=b, rollout_len=16, num_collectors=workers, backend="process"
                )
                rate, _ = _collector_rate(procs, 4 * decisions, workers)
                out[f"navppo_{workers}proc_b{b}_decisions_per_s"] = rate

        cfg = TrainConfig(method="hyplan", seed=seed, out_dir="")
        out["hyplan_decisions_per_s"] = _hyplan_rate(cfg, warmup, 40)
        # A budget that does not bind: in lockstep a search's wall time spans the round's.
        capped = dataclasses.replace(cfg, max_trials=2, time_budget_s=60.0,
                                     planner_envs=LOCKSTEP_SCENES)  # fmt: skip
        b = LOCKSTEP_SCENES
        out[f"hyplan_trials2_b{b}_seq_decisions_per_s"] = _hyplan_rate(
            capped, 2, 10, lockstep=False, shipped_critic=True
        )
        out[f"hyplan_trials2_b{b}_decisions_per_s"] = _hyplan_rate(
            capped, 2, 10, shipped_critic=True
        )
        if workers > 1:
            procs = dataclasses.replace(cfg, num_collectors=workers, backend="process")
            rate, _ = _collector_rate(procs, decisions // 2, workers)
            out[f"hyplan_{workers}proc_decisions_per_s"] = rate
            out[f"hyplan_{workers}proc_trials2_b{b}_decisions_per_s"] = _hyplan_rate_procs(
                capped, workers, 2, 10
            )
            out.update(bench_episode_pool(workers, seed=seed))
    return out


LOCKSTEP_SCENES = 32
"""Scenes per collector of the trial-capped HyPlan figures of :func:`bench_train`."""


def _hyplan_rate(
    cfg: TrainConfig, warmup: int, steps: int, lockstep: bool = True,
    shipped_critic: bool = False,
) -> float:  # fmt: skip
    """Decisions per second of HyPlan's training policy stepping its env (``planner_envs``
    scenes) ``steps`` times after ``warmup`` untimed steps, with an untrained critic or
    the shipped one (``shipped_critic``: its trees). With several scenes their slots plan
    in lockstep, or one after the other when ``lockstep`` is False."""
    from hyplan.agents.learners import checkpoint_path
    from hyplan.checkpoint import load_checkpoint

    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    modules = make_navppo(cfg.net)
    b = cfg.planner_envs
    if shipped_critic:
        shipped = load_checkpoint(checkpoint_path("hyplan"), config=cfg.net,
                                  allow_version_mismatch=True)  # fmt: skip
        modules.net.load_state_dict(shipped.model)
    policy = make_policy(cfg, modules)
    if not lockstep:
        policy.lockstep = None
    env = make_env(modules, scene_order(cfg), cfg.seed, b if b > 1 else None)
    with torch.no_grad():
        env.rollout(warmup, policy, break_when_any_done=False)
        t0 = time.perf_counter()
        env.rollout(steps, policy, break_when_any_done=False)
        return b * steps / (time.perf_counter() - t0)


def _hyplan_rate_procs(cfg: TrainConfig, workers: int, warmup: int, steps: int) -> float:
    """:func:`_hyplan_rate` in lockstep with the shipped critic in ``workers`` processes at
    once (each its own scenes, the seeds ``cfg.seed + w``, as the collectors' envs): the
    sum of their rates."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    cfgs = [dataclasses.replace(cfg, seed=cfg.seed + w) for w in range(workers)]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        rates = list(pool.map(_hyplan_rate, cfgs, [warmup] * workers, [steps] * workers,
                              [True] * workers, [True] * workers))  # fmt: skip
    return float(sum(rates))


def bench_episode_pool(
    workers: int = 2, rounds: int = 2, max_steps: int = 16, seed: int = 0
) -> dict[str, float]:
    """Episodes per second of the hybrid baselines' training episodes (HyLEAP's job,
    :class:`~hyplan.learning.hyleap.HyLEAPEpisodes`, 3 trials per search), driven by
    :class:`~hyplan.learning.episode_pool.EpisodePool` in this process (one worker) and
    in ``workers`` processes: one untimed round each (process start, numba), then
    ``rounds`` rounds of episodes of ``max_steps`` decisions at most, the same episodes.

    Returns:
        ``hyleap_pool_1_episodes_per_s``, ``hyleap_pool_{workers}proc_episodes_per_s`` and
        their ratio ``hyleap_pool_speedup``.
    """
    from hyplan.learning.episode_pool import EpisodePool
    from hyplan.learning.hyleap import HyLEAPEpisodes

    cfg = TrainConfig(method="hyleap", seed=seed, out_dir="", record=False, max_trials=3)
    weights = make_navppo(cfg.net).net.state_dict()
    episodes = list(range(rounds * workers))  # the same episodes for both
    out: dict[str, float] = {}
    for n, processes, key in ((1, False, "hyleap_pool_1_episodes_per_s"),
                              (workers, True, f"hyleap_pool_{workers}proc_episodes_per_s")):
        with EpisodePool(HyLEAPEpisodes(cfg, max_steps), n, processes) as pool:
            pool.round(weights, [len(episodes) + i for i in range(n)])  # untimed
            t0 = time.perf_counter()
            for i in range(0, len(episodes), n):
                pool.round(weights, episodes[i : i + n])
            out[key] = len(episodes) / (time.perf_counter() - t0)
    out["hyleap_pool_speedup"] = out[f"hyleap_pool_{workers}proc_episodes_per_s"] / out[
        "hyleap_pool_1_episodes_per_s"]
    return out
