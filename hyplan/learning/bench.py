"""Benchmarks of the learning side (``hyplan bench nn`` / ``hyplan bench train``).

Both run one torch thread, as the collectors do, and time steady state: the first calls
(numba compilation, caches, allocator growth) are run untimed first.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import make_env, make_loss, make_policy, scene_order, torch_threads
from hyplan.learning.loop import update
from hyplan.models.navppo import make_navppo

__all__ = ["bench_nn", "bench_train"]


def bench_nn(nodes: int = 16, passes: int = 10, repeats: int = 50) -> dict[str, float]:
    """Time :meth:`NavPPO.evaluate_nodes` for ``nodes`` belief nodes, ``passes`` MC-dropout
    passes (DESIGN.md "Networks": one forward pass per expansion; target <= 5 ms).

    Five untimed calls come first; the figures are over the next ``repeats`` calls [ms].
    """
    with torch_threads(1):
        torch.manual_seed(0)
        net = make_navppo().net.eval()
        images = torch.randint(0, 256, (nodes, 84, 84, 3), dtype=torch.uint8)
        x_in = torch.randn(nodes, net.config.x_in_size)
        hidden = net.initial_state(nodes)
        times = []
        with net.mc_dropout(True):
            for i in range(repeats + 5):
                t0 = time.perf_counter()
                net.evaluate_nodes(images, x_in, hidden, passes)
                if i >= 5:
                    times.append(1e3 * (time.perf_counter() - t0))
    arr = np.array(times)
    return {
        "nodes": float(nodes),
        "passes": float(passes),
        "mean_ms": float(arr.mean()),
        "median_ms": float(np.median(arr)),
        "p90_ms": float(np.percentile(arr, 90)),
        "target_ms": 5.0,
    }


def bench_train(decisions: int = 40, seed: int = 0, warmup: int = 10) -> dict[str, float]:
    """Collection and update speed of the training, in steady state.

    For NavPPO (the actor with pipeline steering) and HyPlan (IS-DESPOT*, K = 100,
    75 ms budget, untrained critic) the env first runs ``warmup`` untimed decisions (numba
    compilation, the first hybrid A* and render calls), then ``decisions`` timed ones,
    each rollout starting with a reset. The NavPPO update (4 PPO epochs) is likewise run
    once untimed on the warm-up data, then timed on the ``decisions`` collected.

    Returns:
        ``navppo_decisions_per_s``, ``hyplan_decisions_per_s`` (decisions per second of
        collection: perception + policy + env) and ``navppo_update_s_per_step`` (one
        update's wall time per decision of its episode data, s).
    """
    out: dict[str, float] = {}
    with torch_threads(1):
        for method in ("navppo", "hyplan"):
            cfg = TrainConfig(method=method, seed=seed, out_dir="")  # type: ignore[arg-type]
            torch.manual_seed(seed)
            modules = make_navppo(cfg.net)
            policy = make_policy(cfg, modules)
            env = make_env(modules, scene_order(cfg), seed)
            with torch.no_grad():
                warm = env.rollout(warmup, policy, break_when_any_done=False)
                t0 = time.perf_counter()
                data = env.rollout(decisions, policy, break_when_any_done=False)
                dt = time.perf_counter() - t0
            out[f"{method}_decisions_per_s"] = decisions / dt
            if method == "navppo":
                loss_module = make_loss(cfg, modules)
                opt = torch.optim.Adam(modules.net.parameters(), lr=cfg.lr)
                params = list(modules.net.parameters())
                update(cfg, loss_module, opt, params, [warm])
                t0 = time.perf_counter()
                update(cfg, loss_module, opt, params, [data])
                out["navppo_update_s_per_step"] = (time.perf_counter() - t0) / decisions
    return out
