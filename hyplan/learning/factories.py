"""Factories of the training recipe: scene order, env, collector policy, loss, collector.

``make_env`` wraps ``envs.CTS2Env`` (scenes walked in order) in ``InitTracker`` (episode
starts), NavPPO's LSTM primer and :class:`hyplan.perception.PerceptionTransform`
(intention image, hybrid A* steering). The collector yields whole episodes
(``trajs_per_batch=1``, ``traj_format="cat"``) because the losses run the LSTM over the
time dimension (BPTT through the episode). ``num_collectors > 1`` runs TorchRL's process
or Ray backends; each collecting process runs ``TrainConfig.threads`` torch threads.
"""

from __future__ import annotations

import contextlib
import importlib.util
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv

from envs.scenarios import Scene, scenes
from envs.torchrl_env import CTS2Env
from hyplan.learning.config import TrainConfig
from hyplan.loss import (
    BaselineLossConfig,
    HyPlanLossConfig,
    make_hyplan_loss,
    make_nava2c_loss,
    make_navppo_baseline_loss,
)
from hyplan.models.navppo import NavPPOConfig, NavPPOModules, make_navppo
from hyplan.perception import PLANNED_STEER_KEY, PerceptionTransform

__all__ = [
    "make_collector",
    "make_env",
    "make_loss",
    "make_policy",
    "scene_order",
    "torch_threads",
]


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (None: leave them), then restore the count.

    One thread is what a collecting or evaluating process wants on a shared CPU: a
    NavA2C decision took 73 ms with torch's default threads and 2.4 ms with one on the
    project's busy 2-core machine (the small per-decision ops lose to thread hand-off).
    """
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def scene_order(config: TrainConfig) -> list[Scene]:
    """The training scenes in the run's random order (a seeded permutation of the split).

    The env walks this list in order, so the scene of episode ``e`` is ``order[e % len]``
    for one collector: a resumed run starts at ``order[episodes_done]``.
    """
    fams = list(config.families) if config.families is not None else None
    pool = scenes(fams, config.split)
    perm = np.random.default_rng(config.seed).permutation(len(pool))
    return [pool[int(i)] for i in perm]


def make_env(modules: NavPPOModules, pool: Sequence[Scene], seed: int = 0) -> TransformedEnv:
    """``CTS2Env`` over ``pool`` (in order) + InitTracker + LSTM primer + perception."""
    env = CTS2Env(scene_pool=list(pool), shuffle=False, seed=seed)
    return TransformedEnv(
        env, Compose(InitTracker(), modules.primer.clone(), PerceptionTransform())
    )


class _EnvMaker:
    """Picklable env constructor for collector worker processes (and Ray actors).

    It sets the worker's torch threads, as the env is built in the process that collects.
    """

    def __init__(
        self, net_config: NavPPOConfig, pool: list[Scene], seed: int, threads: int = 1
    ) -> None:
        self.net_config = net_config
        self.pool = pool
        self.seed = seed
        self.threads = threads

    def __call__(self) -> TransformedEnv:
        torch.set_num_threads(self.threads)
        return make_env(make_navppo(self.net_config), self.pool, self.seed)


def _steer_module() -> TensorDictModule:
    """Copies the pipeline's steering (``"planned_steer"``) to the env's ``"steer"``."""
    return TensorDictModule(lambda s: s.clone(), in_keys=[PLANNED_STEER_KEY], out_keys=["steer"])


def make_policy(config: TrainConfig, modules: NavPPOModules) -> TensorDictModule | Any:
    """The collector policy: HyPlan's planner, or the NavPPO actor with pipeline steering."""
    if config.method == "hyplan":
        from hyplan.agents.hyplan import HyPlanConfig, HyPlanTrainingPolicy

        return HyPlanTrainingPolicy(
            modules.net,
            modules.actor,
            HyPlanConfig.for_training(
                num_scenarios=config.num_scenarios,
                time_budget_s=config.time_budget_s,
                max_trials=config.max_trials,
                max_depth=config.max_depth,
                discount=config.gamma,
                seed=config.seed,
            ),
        )
    return TensorDictSequential(modules.actor, _steer_module())


def make_loss(config: TrainConfig, modules: NavPPOModules) -> Any:
    """The method's loss module: planner-ratio PPO, ``ClipPPOLoss`` or ``A2CLoss``."""
    if config.method == "hyplan":
        return make_hyplan_loss(
            modules, HyPlanLossConfig(gamma=config.gamma, lmbda=config.gae_lambda)
        )
    base = BaselineLossConfig(
        gamma=config.gamma, lmbda=config.gae_lambda, entropy_coef=config.entropy_coef,
        normalize_advantage=config.normalize_advantage,
    )  # fmt: skip
    if config.method == "navppo":
        return make_navppo_baseline_loss(modules, base)
    return make_nava2c_loss(modules, base)


def make_collector(
    config: TrainConfig, modules: NavPPOModules, policy: Any, pool: list[Scene]
) -> Any:
    """A TorchRL ``Collector`` of whole episodes over ``pool`` (workers split it).

    With workers the learner's weights reach them only through
    ``update_policy_weights_()`` (atomic shared memory for processes).
    """
    common: dict[str, Any] = {
        "frames_per_batch": 1,
        "total_frames": -1,
        "trajs_per_batch": 1,
        "traj_format": "cat",
    }
    if config.backend == "direct":
        return Collector(make_env(modules, pool, config.seed), policy, **common)
    if config.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise RuntimeError("backend='ray' needs the optional Ray extra: pip install 'hyplan[ray]'")
    n = config.num_collectors
    makers = [_EnvMaker(config.net, pool[w::n], config.seed + w, config.threads) for w in range(n)]
    if config.backend == "ray":
        # Each Ray actor runs a single-process Collector that gathers whole episodes.
        per_worker = {"trajs_per_batch": 1, "traj_format": "cat"}
        return Collector(
            makers, policy, backend="ray", sync=False, frames_per_batch=1,
            total_frames=2**62,  # RayCollector runs while collected < total; -1 stops at once
            collector_kwargs=[dict(per_worker) for _ in range(n)],
            ray_init_config={"num_cpus": n, "include_dashboard": False,
                             "log_to_driver": False},
        )  # fmt: skip
    from torchrl.weight_update import SharedMemWeightSyncScheme

    # Atomic: a worker keeps its own copy and sees new weights only when the trainer calls
    # update_policy_weights_() after an update (never a mix of two versions mid-episode).
    schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
    return Collector(
        makers, policy, backend=config.backend, sync=False, weight_sync_schemes=schemes,
        num_sub_threads=config.threads, **common,
    )  # fmt: skip
