"""Factories of the training recipe: scene order, env, collector policy, loss, collector.

``make_env`` wraps ``envs.CTS2Env`` (scenes walked in order) in ``InitTracker`` (episode
starts), NavPPO's LSTM primer and :class:`hyplan.perception.PerceptionTransform`
(intention image, hybrid A* steering). Two collection shapes:

* the learners (NavPPO, NavA2C): an env of ``B = num_envs`` scene slots (a slot that ends
  its episode is reset alone, through ``"_reset"``), the policy called once per step for
  all slots, and batches of ``[B, T = rollout_len]`` steps; each slot's steps are
  contiguous in time, so the losses run the LSTM over them (TorchRL's recurrent mode
  starts each row from its stored state and splits it at ``is_init``). A
  :class:`SceneTag` writes ``"train_scene"``, the slot's index into the run's scene
  order, so that the learner knows every episode's scene on every backend;
* HyPlan: one scene, whole episodes (``trajs_per_batch=1``, ``traj_format="cat"``).

``num_collectors > 1`` runs TorchRL's process or Ray backends (worker ``w`` of ``n`` walks
``order[w::n]``); each collecting process runs ``TrainConfig.threads`` torch threads.
"""

from __future__ import annotations

import contextlib
import importlib.util
import pickle
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, InitTracker, Transform, TransformedEnv

from envs.config import DEFAULT_CONFIG, SimConfig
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
    "TRAIN_SCENE_KEY",
    "SceneTag",
    "make_collector",
    "make_env",
    "make_loss",
    "make_policy",
    "scene_order",
    "torch_threads",
    "worker_pools",
]

TRAIN_SCENE_KEY = "train_scene"  # int64 [B]: index of the slot's scene in scene_order(config)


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


class SceneTag(Transform):
    """Writes ``"train_scene"`` ``[B]``: each slot's scene as an index into the run's order.

    A collector's env walks its own pool, ``order[offset::stride]`` rotated to start at
    its ``start``-th scene, and reports ``"scene_index"`` into that pool; this maps it back
    to the index into ``order`` (``scene_order(config)``), the same on every backend.

    Args:
        stride, offset: the pool is ``order[offset::stride]`` (collector ``offset`` of
            ``stride``).
        start: the rotation of that pool (scenes it had started before a resume).
        size: ``len(order[offset::stride])``.
    """

    def __init__(self, stride: int = 1, offset: int = 0, start: int = 0, size: int = 1) -> None:
        super().__init__(in_keys=["scene_index"], out_keys=[TRAIN_SCENE_KEY])
        self.stride, self.offset, self.start, self.size = stride, offset, start, size

    def _apply_transform(self, local: torch.Tensor) -> torch.Tensor:
        return ((local + self.start) % self.size) * self.stride + self.offset

    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[TRAIN_SCENE_KEY] = Unbounded(
            shape=observation_spec.shape, dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec


def worker_pools(
    order: Sequence[Scene], n: int, starts: Sequence[int] | None = None
) -> list[tuple[list[Scene], SceneTag]]:
    """Each of ``n`` collectors' scene pool and its :class:`SceneTag`.

    Collector ``w`` walks ``order[w::n]`` from its ``starts[w]``-th scene on (the count
    of scenes it had started before a resume; 0 by default), so a resumed run takes up
    the order where the stopped one left it.
    """
    out = []
    for w in range(n):
        sub = list(order[w::n])
        if not sub:
            raise ValueError(f"{len(order)} scenes cannot feed {n} collectors")
        start = (int(starts[w]) if starts is not None else 0) % len(sub)
        out.append((sub[start:] + sub[:start], SceneTag(n, w, start, len(sub))))
    return out


def make_env(
    modules: NavPPOModules,
    pool: Sequence[Scene],
    seed: int = 0,
    num_envs: int | None = None,
    tag: SceneTag | None = None,
    sim_config: SimConfig = DEFAULT_CONFIG,
) -> TransformedEnv:
    """``CTS2Env`` over ``pool`` (in order) + InitTracker + LSTM primer + perception.

    Args:
        modules: NavPPO (its LSTM primer).
        pool: the scenes, walked in order.
        seed: the env's seed.
        num_envs: ``B`` scene slots (``batch_size=[B]``); None for one unbatched scene.
        tag: appended last when given (the learners' :class:`SceneTag`).
        sim_config: the simulator's configuration (:meth:`TrainConfig.sim_config`).
    """
    env = CTS2Env(scene_pool=list(pool), shuffle=False, seed=seed, num_scenes=num_envs,
                  config=sim_config)
    transforms: list[Transform] = [InitTracker(), modules.primer.clone(), PerceptionTransform()]
    if tag is not None:
        transforms.append(tag)
    return TransformedEnv(env, Compose(*transforms))


class _EnvMaker:
    """Picklable env constructor for collector worker processes (and Ray actors).

    It sets the worker's torch threads, as the env is built in the process that collects.
    ``tag`` is ``(stride, offset, start, size)`` of the worker's :class:`SceneTag`.
    """

    def __init__(
        self,
        net_config: NavPPOConfig,
        pool: list[Scene],
        seed: int,
        threads: int = 1,
        num_envs: int | None = None,
        tag: tuple[int, int, int, int] | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
    ) -> None:
        self.net_config = net_config
        self.sim_config = sim_config
        self.pool = pool
        self.seed = seed
        self.threads = threads
        self.num_envs = num_envs
        self.tag = tag

    def __call__(self) -> TransformedEnv:
        torch.set_num_threads(self.threads)
        tag = SceneTag(*self.tag) if self.tag is not None else None
        return make_env(make_navppo(self.net_config), self.pool, self.seed, self.num_envs, tag,
                        self.sim_config)


def _steer_module() -> TensorDictModule:
    """Copies the pipeline's steering (``"planned_steer"``) to the env's ``"steer"``."""
    return TensorDictModule(lambda s: s.clone(), in_keys=[PLANNED_STEER_KEY], out_keys=["steer"])


def make_policy(config: TrainConfig, modules: NavPPOModules) -> TensorDictModule | Any:
    """The collector policy: HyPlan's planner, or the NavPPO actor with pipeline steering."""
    modules.net.train_reward = config.reward  # the critic's r_{t-1} terms (HyPlanAgent)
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
            lockstep=config.planner_envs > 1,
        )
    return TensorDictSequential(modules.actor, _steer_module())


def make_loss(config: TrainConfig, modules: NavPPOModules) -> Any:
    """The method's loss module: planner-ratio PPO, ``ClipPPOLoss`` or ``A2CLoss``."""
    if config.method == "hyplan":
        return make_hyplan_loss(
            modules, HyPlanLossConfig(gamma=config.gamma, lmbda=config.gae_lambda)
        )
    # The learners' update standardises the advantages over the whole batch
    # (hyplan.learning.batches.update_batch), so the loss must not redo it per minibatch.
    base = BaselineLossConfig(
        gamma=config.gamma, lmbda=config.gae_lambda, entropy_coef=config.entropy_coef,
        normalize_advantage=False,
    )  # fmt: skip
    if config.method == "navppo":
        return make_navppo_baseline_loss(modules, base)
    return make_nava2c_loss(modules, base)


def make_collector(
    config: TrainConfig,
    modules: NavPPOModules,
    policy: Any,
    pool: list[Scene],
    scene_starts: Sequence[int] | None = None,
) -> Any:
    """The run's TorchRL ``Collector`` (workers split the pool).

    Args:
        config: the run.
        modules: NavPPO (primer; the direct backend's env).
        policy: from :func:`make_policy`.
        pool: HyPlan: the scenes in the order to drive them. The learners: the run's
            scene order (:func:`scene_order`), split by :func:`worker_pools`.
        scene_starts: the learners: scenes each collector had started before a resume.

    The learners' collector yields ``[num_envs, rollout_len]`` batches (one worker's with
    several workers), HyPlan's one whole episode ``[T]``. With workers the learner's
    weights reach them only through ``update_policy_weights_()`` (atomic shared memory
    for processes).
    """
    if not config.batched:
        return _episode_collector(config, modules, policy, pool)
    n = config.num_collectors if config.backend != "direct" else 1
    pools = worker_pools(pool, n, scene_starts)
    common: dict[str, Any] = {"frames_per_batch": config.frames_per_batch}
    if config.backend == "direct":
        sub, tag = pools[0]
        env = make_env(modules, sub, config.seed, config.num_envs, tag, config.sim_config())
        return Collector(env, policy, total_frames=-1, **common)
    makers = [
        _EnvMaker(config.net, sub, config.seed + w, config.threads, config.num_envs,
                  (tag.stride, tag.offset, tag.start, tag.size), config.sim_config())
        for w, (sub, tag) in enumerate(pools)
    ]  # fmt: skip
    return _worker_collector(config, makers, policy, common, {})


def _episode_collector(
    config: TrainConfig, modules: NavPPOModules, policy: Any, pool: list[Scene]
) -> Any:
    """HyPlan's collector of whole episodes (one per batch) over ``pool``; each env
    drives ``config.planner_envs`` scenes at once (one unbatched scene for 1)."""
    b = config.planner_envs if config.planner_envs > 1 else None
    common: dict[str, Any] = {"frames_per_batch": b or 1}
    per_worker = {"trajs_per_batch": 1, "traj_format": "cat"}
    if config.backend == "direct":
        env = make_env(modules, pool, config.seed, b, sim_config=config.sim_config())
        return Collector(env, policy, total_frames=-1, **common, **per_worker)
    n = config.num_collectors
    makers = [
        _EnvMaker(config.net, pool[w::n], config.seed + w, config.threads, b,
                  sim_config=config.sim_config())
        for w in range(n)
    ]  # fmt: skip
    return _worker_collector(config, makers, policy, common, per_worker)


def _check_picklable(policy: Any) -> None:
    """Refuse, by name, a policy that cannot travel to a worker: TorchRL's collector would
    start the workers, which fail to unpickle it, and wait for them forever."""
    try:
        pickle.dumps(policy)
    except (pickle.PicklingError, AttributeError, TypeError) as e:
        raise RuntimeError(f"the collector policy {type(policy).__name__} cannot be sent to "
                           f"worker processes (it does not pickle: {e})") from e  # fmt: skip


def _worker_collector(
    config: TrainConfig,
    makers: list[_EnvMaker],
    policy: Any,
    common: dict[str, Any],
    per_worker: dict[str, Any],
) -> Any:
    """TorchRL's asynchronous multi-collector over ``makers``: processes or Ray actors.

    ``per_worker`` are keywords of each worker's single-process ``Collector``.
    """
    if config.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise RuntimeError("backend='ray' needs the optional Ray extra: pip install 'hyplan[ray]'")
    _check_picklable(policy)
    n = len(makers)
    if config.backend == "ray":
        return Collector(
            makers, policy, backend="ray", sync=False,
            total_frames=2**62,  # RayCollector runs while collected < total; -1 stops at once
            collector_kwargs=[dict(per_worker) for _ in range(n)],
            ray_init_config={"num_cpus": n, "include_dashboard": False,
                             "log_to_driver": False},
            **common,
        )  # fmt: skip
    from torchrl.weight_update import SharedMemWeightSyncScheme

    # Atomic: a worker keeps its own copy and sees new weights only when the trainer calls
    # update_policy_weights_() after an update (never a mix of two versions mid-batch).
    schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
    return Collector(
        makers, policy, backend=config.backend, sync=False, weight_sync_schemes=schemes,
        num_sub_threads=config.threads, total_frames=-1, **common, **per_worker,
    )  # fmt: skip
