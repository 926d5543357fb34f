"""The training recipe of HyPlan and of the NavPPO / NavA2C learners (paper Alg. 3, Sect. III-B).

``train(TrainConfig(method=...))`` runs a ``torchrl.collectors.Collector`` over
``envs.CTS2Env(split="train")`` scenes in a seeded random order, transformed by
``InitTracker`` (episode starts), NavPPO's LSTM primer and
:class:`hyplan.perception.PerceptionTransform` (intention image, hybrid A* steering). The
collector yields whole episodes (``trajs_per_batch``, ``traj_format="cat"``), because the
losses run the LSTM over the time dimension (BPTT through the episode).

* ``"hyplan"`` (Alg. 3): the collector policy is IS-DESPOT* with ``L = L_tr`` and the
  NavPPO critic as ``U`` (:class:`hyplan.hyplan_policy.HyPlanTrainingPolicy`); the action
  is sampled from the planner's policy ``pi^{IS-DESPOT*}``; after every episode (or every
  ``update_every`` episodes) NavPPO minimises the planner-ratio PPO loss
  (:class:`hyplan.loss.PlannerRatioPPOLoss`) for ``ppo_epochs`` epochs over the episode.
* ``"navppo"`` / ``"nava2c"`` (REFERENCE.md section 7): the NavPPO actor drives (speed
  only, steering from the pipeline); TorchRL's ``ClipPPOLoss`` (4 epochs per episode, GAE)
  or ``A2CLoss`` (Monte-Carlo returns, one update per episode).

A run folder holds ``checkpoint.pt`` (weights, optimizer, counters, RNG states; see
:mod:`hyplan.checkpoint`), ``log.jsonl`` (one JSON object per episode) and ``curves.png``.
``resume=True`` continues a stopped run: the scene order is a fixed permutation of the
pool (so the next scene is a function of the episodes done), and the torch / numpy RNG
states and the counters are restored; for the learners on one collector this reproduces
the uninterrupted run exactly (tested). A HyPlan run with a wall-clock planning budget is
not bit-reproducible in the first place (the tree depends on timing); with ``max_trials``
and no binding budget it is.

Several local collector processes (``num_collectors > 1``, backend ``"process"``) or Ray
(``backend="ray"``, the optional ``ray`` extra) use TorchRL's ``Collector`` backends; the
learner's weights are pushed to them after each update (``update_policy_weights_``).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv

from envs.scenarios import Scene, scenes
from envs.state import AgentKind
from envs.torchrl_env import CTS2Env
from hyplan.checkpoint import (
    CheckpointMismatchError,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from hyplan.loss import (
    BaselineLossConfig,
    HyPlanLossConfig,
    compute_advantage,
    make_hyplan_loss,
    make_nava2c_loss,
    make_navppo_baseline_loss,
    total_loss,
)
from hyplan.models.navppo import NavPPOConfig, NavPPOModules, make_navppo
from hyplan.perception import PLANNED_STEER_KEY, PerceptionTransform
from hyplan.recording import RunWriter
from hyplan.version import code_version

__all__ = [
    "METHODS",
    "EpisodeLog",
    "TrainConfig",
    "TrainResult",
    "add_train_arguments",
    "bench_nn",
    "bench_train",
    "checkpoint_kind",
    "export_checkpoint",
    "cmd_train",
    "make_env",
    "make_policy",
    "plot_curves",
    "scene_order",
    "train",
]

METHODS: tuple[str, ...] = ("hyplan", "navppo", "nava2c")
CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.jsonl"
PLOT_NAME = "curves.png"
_BACKENDS = ("direct", "process", "ray")
# Fields that may change between a run and its resumption.
_RESUMABLE_FIELDS = ("episodes", "out_dir", "checkpoint_every", "max_wall_s", "record")


@dataclass(frozen=True)
class TrainConfig:
    """One training run (paper Alg. 3; REFERENCE.md sections 4 and 7).

    Args:
        method: ``"hyplan"`` (IS-DESPOT* drives, planner-ratio PPO), ``"navppo"``
            (ClipPPO) or ``"nava2c"`` (A2C).
        episodes: episodes to train in total (a resumed run continues to this count).
        lr: Adam learning rate.
        gamma: discount of GAE and of the planner (paper: 0.98).
        gae_lambda: GAE lambda of HyPlan and NavPPO (NavA2C uses Monte-Carlo returns).
        ppo_epochs: epochs over each update's episodes (HyPlan and NavPPO; NavA2C: 1).
        update_every: episodes per update (1 = after every episode, as in Alg. 3).
        entropy_coef: entropy bonus of the baselines (reference: 0.01); HyPlan has none.
        normalize_advantage: NavPPO: standardise the advantages of each update (as most
            PPO implementations do); off reproduces the reference's raw advantages.
        max_grad_norm: gradient norm clip per update step.
        num_collectors: collector workers (> 1: one process each, or Ray actors).
        backend: ``"direct"`` (in-process), ``"process"`` or ``"ray"``.
        seed: seeds torch, the scene order and the planner.
        split: scene split to train on.
        families: scenario families (None = all).
        num_scenarios: K of IS-DESPOT* during HyPlan training.
        time_budget_s: planning budget per decision during HyPlan training.
        max_trials: trial cap of the search (None = budget only).
        max_depth: D of the search.
        checkpoint_every: write the checkpoint every this many episodes (and at the end).
        max_wall_s: stop (with a checkpoint) after this much wall time in this call.
        out_dir: the run folder.
        record: write every training episode to MCAP under ``out_dir/episodes`` (one
            collector only: with several workers the scene of an episode is not known here).
        net: NavPPO sizes.
    """

    method: str = "navppo"
    episodes: int = 200
    lr: float = 3e-4
    gamma: float = 0.98
    gae_lambda: float = 0.9
    ppo_epochs: int = 4
    update_every: int = 1
    entropy_coef: float = 0.01
    normalize_advantage: bool = False
    max_grad_norm: float = 1.0
    num_collectors: int = 1
    backend: str = "direct"
    seed: int = 0
    split: str = "train"
    families: tuple[str, ...] | None = None
    num_scenarios: int = 100
    time_budget_s: float = 0.075
    max_trials: int | None = None
    max_depth: int = 20
    checkpoint_every: int = 10
    max_wall_s: float | None = None
    out_dir: str = "runs/train"
    record: bool = True
    net: NavPPOConfig = field(default_factory=NavPPOConfig)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}, got {self.backend!r}")
        if self.episodes < 0 or self.ppo_epochs < 1 or self.update_every < 1:
            raise ValueError("episodes >= 0, ppo_epochs >= 1 and update_every >= 1 required")
        if self.num_collectors < 1:
            raise ValueError("num_collectors must be >= 1")
        if self.backend == "direct" and self.num_collectors > 1:
            raise ValueError("backend='direct' runs one collector; use 'process' or 'ray'")
        if not (0.0 < self.gamma <= 1.0 and 0.0 <= self.gae_lambda <= 1.0):
            raise ValueError("gamma in (0, 1] and gae_lambda in [0, 1] required")
        if self.lr <= 0.0 or self.checkpoint_every < 1:
            raise ValueError("lr > 0 and checkpoint_every >= 1 required")

    @property
    def epochs(self) -> int:
        """Epochs per update: one for A2C, ``ppo_epochs`` otherwise."""
        return 1 if self.method == "nava2c" else self.ppo_epochs

    def identity(self) -> dict[str, Any]:
        """The fields a resumed run must share with the stopped one."""
        d = config_to_dict(self)
        for k in _RESUMABLE_FIELDS:
            d.pop(k)
        return d


@dataclass(frozen=True)
class EpisodeLog:
    """One line of ``log.jsonl``: an episode's outcome, the update's losses, planner stats."""

    episode: int
    scene_id: str
    ret: float
    length: int
    crash: bool
    near_miss: bool
    goal: bool
    wall_s: float
    losses: dict[str, float]
    planner: dict[str, float]
    value_mean: float | None = None


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns."""

    run_dir: Path
    checkpoint: Path
    log: Path
    counters: dict[str, int]
    episodes: list[EpisodeLog]


def checkpoint_kind(method: str) -> str:
    """Checkpoint ``kind`` of a method's NavPPO weights, e.g. ``"navppo/hyplan"``."""
    return f"navppo/{method}"


# --------------------------------------------------------------------------- env, policy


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
    """Picklable env constructor for collector worker processes."""

    def __init__(self, net_config: NavPPOConfig, pool: list[Scene], seed: int) -> None:
        self.net_config = net_config
        self.pool = pool
        self.seed = seed

    def __call__(self) -> TransformedEnv:
        torch.set_num_threads(1)
        return make_env(make_navppo(self.net_config), self.pool, self.seed)


def _steer_module() -> TensorDictModule:
    """Copies the pipeline's steering (``"planned_steer"``) to the env's ``"steer"``."""
    return TensorDictModule(lambda s: s.clone(), in_keys=[PLANNED_STEER_KEY], out_keys=["steer"])


def make_policy(config: TrainConfig, modules: NavPPOModules) -> TensorDictModule | Any:
    """The collector policy: HyPlan's planner, or the NavPPO actor with pipeline steering."""
    if config.method == "hyplan":
        from hyplan.hyplan_policy import HyPlanPolicyConfig, HyPlanTrainingPolicy

        return HyPlanTrainingPolicy(
            modules.net,
            modules.actor,
            HyPlanPolicyConfig.for_training(
                num_scenarios=config.num_scenarios,
                time_budget_s=config.time_budget_s,
                max_trials=config.max_trials,
                max_depth=config.max_depth,
                discount=config.gamma,
                seed=config.seed,
            ),
        )
    return TensorDictSequential(modules.actor, _steer_module())


def _make_loss(config: TrainConfig, modules: NavPPOModules) -> Any:
    if config.method == "hyplan":
        return make_hyplan_loss(
            modules, HyPlanLossConfig(gamma=config.gamma, lmbda=config.gae_lambda)
        )
    base = BaselineLossConfig(
        gamma=config.gamma, lmbda=config.gae_lambda, entropy_coef=config.entropy_coef,
        normalize_advantage=config.normalize_advantage,
    )
    if config.method == "navppo":
        return make_navppo_baseline_loss(modules, base)
    return make_nava2c_loss(modules, base)


def _make_collector(
    config: TrainConfig, modules: NavPPOModules, policy: Any, pool: list[Scene]
) -> Any:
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
    makers = [_EnvMaker(config.net, pool[w::n], config.seed + w) for w in range(n)]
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
        **common,
    )  # fmt: skip


# --------------------------------------------------------------------------- the loop


def _episode_recorder(config: TrainConfig, run_dir: Path) -> RunWriter | None:
    if not config.record or config.num_collectors != 1:
        return None
    return RunWriter(
        run_dir / "episodes",
        {"code_version": code_version(), "config": config_to_dict(config),
         "methods": [f"{config.method}-train"], "split": config.split, "seed": config.seed},
        exist_ok=True, pedestrian_kinds={int(AgentKind.PEDESTRIAN)},
    )  # fmt: skip


def _record_episode(run: RunWriter, ep: TensorDictBase, scene: Scene, config: TrainConfig) -> None:
    """One collected training episode to MCAP (what the agent observed: the exo states are
    the observed positions, the rest of the exo state is not in the tensordict)."""
    nxt = ep.get("next")

    def arr(td: TensorDictBase, key: str) -> np.ndarray:
        return td.get(key).detach().cpu().numpy()

    ego, acc, steer = arr(nxt, "ego"), arr(ep, "acc"), arr(ep, "steer").reshape(-1)
    pos, vis, kind = arr(nxt, "exo_pos"), arr(nxt, "exo_visible"), arr(nxt, "exo_kind")
    seen_ped = arr(ep, "exo_visible") & (arr(ep, "exo_kind") == int(AgentKind.PEDESTRIAN))
    t0, t1 = arr(ep, "time_s").reshape(-1), arr(nxt, "time_s").reshape(-1)
    rc, ev = nxt.get("reward_components"), nxt.get("events")
    comps = {k: arr(rc, k).reshape(-1) for k in list(rc.keys())}
    events = {k: arr(ev, k).reshape(-1) for k in list(ev.keys())}
    images = arr(ep, "intention_image") if "intention_image" in ep.keys() else None  # noqa: SIM118
    stats = {name: arr(ep, f"planner_{key}").reshape(-1) for name, key in (
        ("PT", "pt_ms"), ("PTN", "ptn"), ("PTD", "ptd"), ("BNN", "bnn"), ("OBF", "obf"),
        ("NNET", "nnet_ms")) if f"planner_{key}" in ep.keys()}  # noqa: SIM118  # fmt: skip
    pi = arr(ep, "planner_pi") if "planner_pi" in ep.keys() else None  # noqa: SIM118
    nan = np.full(pos.shape[1], np.nan)
    meta = {"method": f"{config.method}-train", "scene_id": scene.scene_id,
            "scenario": scene.family, "split": scene.split, "seed": config.seed}  # fmt: skip
    with run.episode(meta, overwrite=True) as writer:
        from envs import layout

        lay = layout(scene.family)
        writer.write_scene({"rects": lay.rects, "kinds": [n.upper() for n in lay.names],
                            "route": lay.route, "goal": lay.goal})  # fmt: skip
        for t in range(ego.shape[0]):
            step: dict[str, Any] = {
                "ego": dict(zip(("x", "y", "yaw", "speed", "steer"), ego[t, :5], strict=True)),
                "exo": {"x": pos[t, :, 0], "y": pos[t, :, 1], "yaw": nan, "speed": nan,
                        "kind": kind[t], "present": vis[t], "visible": vis[t]},
                "action": {"acc": int(acc[t]), "steer": float(steer[t])},
                "reward": {k: float(v[t]) for k, v in comps.items()},
                "events": {k: bool(v[t]) for k, v in events.items()},
                "t_end_s": float(t1[t]),
                "ped_visible": bool(seen_ped[t].any()),
            }  # fmt: skip
            if images is not None:
                step["image"] = images[t]
            if stats:
                step["planner"] = {"stats": {k: float(v[t]) for k, v in stats.items()},
                                   "pi": None if pi is None else pi[t]}  # fmt: skip
            writer.write_step(float(t0[t]), step)


def _episode_stats(ep: TensorDictBase) -> dict[str, Any]:
    nxt = ep.get("next")
    ev = nxt.get("events")
    crash = bool(ev.get("crash").any())
    return {
        "ret": float(nxt.get("reward").sum()),
        "length": int(ep.batch_size[0]),
        "crash": crash,
        "near_miss": bool(ev.get("near_miss").any()) and not crash,
        "goal": bool(ev.get("goal").any()),
    }


def _planner_stats(ep: TensorDictBase) -> dict[str, float]:
    out: dict[str, float] = {}
    for key in ep.keys():  # noqa: SIM118 (a TensorDict's top-level keys)
        if isinstance(key, str) and key.startswith("planner_") and key != "planner_pi":
            out[key.removeprefix("planner_")] = float(ep.get(key).float().mean())
    return out


def _update(
    config: TrainConfig,
    loss_module: Any,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    episodes: list[TensorDictBase],
) -> dict[str, float]:
    """``epochs`` gradient steps over the episodes (advantages fixed before the first)."""
    for ep in episodes:
        compute_advantage(ep, loss_module.value_estimator)
    sums: dict[str, float] = {}
    steps = 0
    for _ in range(config.epochs):
        optimizer.zero_grad(set_to_none=True)
        total = torch.zeros(())
        for ep in episodes:
            out = loss_module(ep)
            total = total + total_loss(out) / len(episodes)
            for k, v in out.items():
                if isinstance(k, str):
                    sums[k] = sums.get(k, 0.0) + float(v.detach()) / len(episodes)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
        optimizer.step()
        steps += 1
    return {k: v / steps for k, v in sums.items()}


def _rng_state(policy: Any) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if hasattr(policy, "rng_state"):
        state["policy"] = policy.rng_state()
    return state


def _load_run(
    run_dir: Path, config: TrainConfig, modules: NavPPOModules, optimizer: torch.optim.Optimizer
) -> tuple[dict[str, int], dict[str, Any]]:
    path = run_dir / CHECKPOINT_NAME
    ckpt = load_checkpoint(
        path, config=config.net, kind=checkpoint_kind(config.method), model=modules.net,
        optimizer=optimizer,
    )  # fmt: skip
    saved = ckpt.extra.get("train_identity", {})
    if saved != config.identity():
        diffs = [
            (f"train.{k}", saved.get(k, "<missing>"), v)
            for k, v in config.identity().items()
            if saved.get(k, "<missing>") != v
        ]
        raise CheckpointMismatchError(path, diffs or [("train", saved, config.identity())])
    return dict(ckpt.counters), dict(ckpt.extra.get("rng", {}))


def train(
    config: TrainConfig,
    progress: Callable[[EpisodeLog], None] | None = None,
    resume: bool = False,
) -> TrainResult:
    """Train NavPPO by ``config.method`` for ``config.episodes`` episodes (paper Alg. 3).

    Args:
        config: the run.
        progress: called with each episode's log line (the CLI draws a progress bar).
        resume: continue the run in ``config.out_dir`` from its checkpoint.

    Returns:
        The run folder, checkpoint and log paths, the counters and this call's episodes.

    Raises:
        CheckpointMismatchError: resuming a run of another config, kind or code version.
    """
    torch.set_num_threads(1)
    run_dir = Path(config.out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    modules = make_navppo(config.net)
    optimizer = torch.optim.Adam(modules.net.parameters(), lr=config.lr)
    counters = {"episodes": 0, "frames": 0, "updates": 0, "wall_ms": 0}
    rng: dict[str, Any] = {}
    if resume:
        counters, rng = _load_run(run_dir, config, modules, optimizer)
    elif (run_dir / LOG_NAME).exists():
        (run_dir / LOG_NAME).unlink()
    pool = scene_order(config)
    start = counters["episodes"] % len(pool)
    pool = pool[start:] + pool[:start]

    policy = make_policy(config, modules)
    loss_module = _make_loss(config, modules)
    params = list(modules.net.parameters())
    collector = _make_collector(config, modules, policy, pool)
    # Restore the RNG streams after the collector's construction, which draws from them.
    if "torch" in rng:
        torch.set_rng_state(rng["torch"])
    if "policy" in rng and hasattr(policy, "set_rng_state"):
        policy.set_rng_state(rng["policy"])

    logs: list[EpisodeLog] = []
    pending: list[TensorDictBase] = []
    recorder = _episode_recorder(config, run_dir)
    t_run = time.perf_counter()
    wall0 = counters["wall_ms"]

    def save() -> None:
        counters["wall_ms"] = wall0 + int(1e3 * (time.perf_counter() - t_run))
        save_checkpoint(
            run_dir / CHECKPOINT_NAME, modules.net, config.net,
            kind=checkpoint_kind(config.method), optimizer=optimizer, counters=counters,
            extra={
                "train_identity": config.identity(),
                "train_config": config_to_dict(config),
                "rng": _rng_state(policy),
            },
        )  # fmt: skip

    try:
        if counters["episodes"] >= config.episodes:
            return TrainResult(run_dir, run_dir / CHECKPOINT_NAME, run_dir / LOG_NAME, counters, [])
        t_ep = time.perf_counter()
        for batch in collector:
            ep = batch.reshape(-1) if batch.batch_dims > 1 else batch
            stats = _episode_stats(ep)
            scene_id = "?"  # workers walk their own slices of the order
            if config.num_collectors == 1:
                scene_id = pool[int(ep.get("scene_index")[0])].scene_id
            pending.append(ep)
            if recorder is not None and scene_id != "?":
                _record_episode(recorder, ep, pool[int(ep.get("scene_index")[0])], config)
            losses: dict[str, float] = {}
            if len(pending) >= config.update_every:
                losses = _update(config, loss_module, optimizer, params, pending)
                counters["updates"] += 1
                pending = []
                if config.backend != "direct":
                    collector.update_policy_weights_()
            counters["episodes"] += 1
            counters["frames"] += stats["length"]
            value = ep.get("planner_value", None)
            value_mean = float(value.nanmean()) if value is not None else None
            log = EpisodeLog(
                episode=counters["episodes"], scene_id=scene_id, wall_s=time.perf_counter() - t_ep,
                losses=losses, planner=_planner_stats(ep), value_mean=value_mean, **stats,
            )  # fmt: skip
            t_ep = time.perf_counter()
            logs.append(log)
            with (run_dir / LOG_NAME).open("a") as fh:
                fh.write(json.dumps(dataclasses.asdict(log)) + "\n")
            if progress is not None:
                progress(log)
            done = counters["episodes"] >= config.episodes or (
                config.max_wall_s is not None and time.perf_counter() - t_run >= config.max_wall_s
            )
            if done or counters["episodes"] % config.checkpoint_every == 0:
                save()
            if done:
                break
    finally:
        collector.shutdown()
    if (run_dir / LOG_NAME).exists():
        plot_curves(run_dir / LOG_NAME, run_dir / PLOT_NAME)
    return TrainResult(run_dir, run_dir / CHECKPOINT_NAME, run_dir / LOG_NAME, counters, logs)


def export_checkpoint(run_checkpoint: str | Path, out_path: str | Path) -> Path:
    """Write a run's weights without the optimizer state (the shipped form, ~2.5 MB).

    The config, kind, counters and the run's training config travel along; the code
    version is the running one (the weights are the same bits).
    """
    ckpt = load_checkpoint(run_checkpoint, allow_version_mismatch=True)
    from hyplan.checkpoint import config_from_dict

    net_config = config_from_dict(NavPPOConfig, ckpt.config)
    modules = make_navppo(net_config)
    modules.net.load_state_dict(ckpt.model, strict=True)
    extra = {k: v for k, v in ckpt.extra.items() if k != "rng"}
    return save_checkpoint(
        out_path, modules.net, net_config, kind=ckpt.kind, counters=ckpt.counters, extra=extra
    )


# --------------------------------------------------------------------------- curves


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """The episode records of a ``log.jsonl`` (a torn last line is skipped)."""
    out: list[dict[str, Any]] = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if x.size == 0:
        return x
    w = max(1, min(window, x.size))
    c = np.cumsum(np.insert(x.astype(np.float64), 0, 0.0))
    head = c[1:w] / np.arange(1, w)
    return np.concatenate([head, (c[w:] - c[:-w]) / w])


def plot_curves(log_path: str | Path, out_path: str | Path, window: int = 100) -> Path:
    """Draw the training curves (return, crash / goal rate, loss) to a PNG with OpenCV.

    Three panels over episodes: the moving average of the return; the moving crash,
    near-miss and goal rates; the moving total loss. No plotting library is needed.
    """
    import cv2

    rows = read_log(log_path)
    ret = np.array([r["ret"] for r in rows], np.float64)
    crash = np.array([r["crash"] for r in rows], np.float64)
    goal = np.array([r["goal"] for r in rows], np.float64)
    near = np.array([r["near_miss"] for r in rows], np.float64)
    loss = np.array(
        [sum(v for k, v in r["losses"].items() if k.startswith("loss_")) if r["losses"]
         else np.nan for r in rows], np.float64,
    )  # fmt: skip
    panels = [
        ("return (moving avg)", [(_moving_average(ret, window), (200, 80, 20))]),
        (
            "rates: crash (red), near miss (orange), goal (green)",
            [
                (_moving_average(crash, window), (30, 30, 220)),
                (_moving_average(near, window), (0, 150, 255)),
                (_moving_average(goal, window), (40, 160, 40)),
            ],
        ),
        (
            "total loss (moving avg)",
            [(_moving_average(np.nan_to_num(loss), window), (120, 60, 120))],
        ),
    ]
    w, h, pad = 900, 260, 50
    img = np.full((h * len(panels), w, 3), 255, np.uint8)
    n = max(len(rows), 2)
    for p, (title, series) in enumerate(panels):
        y0 = p * h
        vals = np.concatenate([s for s, _ in series]) if series and len(rows) else np.zeros(1)
        lo, hi = float(np.min(vals)), float(np.max(vals))
        if p == 1:
            lo, hi = 0.0, 1.0
        if hi - lo < 1e-9:
            hi = lo + 1.0
        cv2.rectangle(img, (pad, y0 + 30), (w - 20, y0 + h - 30), (0, 0, 0), 1)
        cv2.putText(img, title, (pad, y0 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        for v, y in ((hi, y0 + 30), (lo, y0 + h - 30)):
            cv2.putText(img, f"{v:.3g}", (2, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        cv2.putText(img, f"episodes: {len(rows)}", (w - 170, y0 + h - 10),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)  # fmt: skip
        for s, colour in series:
            if s.size < 2:
                continue
            xs = pad + (np.arange(s.size) / (n - 1)) * (w - 20 - pad)
            ys = y0 + h - 30 - (s - lo) / (hi - lo) * (h - 60)
            pts = np.stack([xs, ys], 1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, colour, 2)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    return out


# --------------------------------------------------------------------------- benchmarks


def bench_nn(nodes: int = 16, passes: int = 10, repeats: int = 50) -> dict[str, float]:
    """Time :meth:`NavPPO.evaluate_nodes` for ``nodes`` belief nodes, ``passes`` MC-dropout
    passes (DESIGN.md "Networks": one forward pass per expansion; target <= 5 ms)."""
    torch.set_num_threads(1)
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


def bench_train(decisions: int = 40, seed: int = 0) -> dict[str, float]:
    """Decisions per second of collection: HyPlan training (K = 100, 75 ms budget) and the
    pure learners (NavPPO actor with pipeline steering), plus one update's time."""
    torch.set_num_threads(1)
    out: dict[str, float] = {}
    for method in ("navppo", "hyplan"):
        cfg = TrainConfig(method=method, seed=seed, out_dir="")
        torch.manual_seed(seed)
        modules = make_navppo(cfg.net)
        policy = make_policy(cfg, modules)
        env = make_env(modules, scene_order(cfg), seed)
        t0 = time.perf_counter()
        with torch.no_grad():
            data = env.rollout(decisions, policy, break_when_any_done=False)
        dt = time.perf_counter() - t0
        out[f"{method}_decisions_per_s"] = decisions / dt
        if method == "navppo":
            loss_module = _make_loss(cfg, modules)
            opt = torch.optim.Adam(modules.net.parameters(), lr=cfg.lr)
            t0 = time.perf_counter()
            _update(cfg, loss_module, opt, list(modules.net.parameters()), [data])
            out["navppo_update_s_per_step"] = (time.perf_counter() - t0) / decisions
    return out


# --------------------------------------------------------------------------- CLI


def add_train_arguments(parser: Any) -> None:
    """Arguments of ``hyplan train`` (the lead wires this into ``hyplan/cli.py``)."""
    d = TrainConfig()
    parser.add_argument("--method", choices=METHODS, default=d.method, help="what to train")
    parser.add_argument("--episodes", type=int, default=d.episodes, help="episodes in total")
    parser.add_argument("--out", default=d.out_dir, help="run folder (checkpoint, log, plot)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of torch, scenes, planner")
    parser.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    parser.add_argument("--gamma", type=float, default=d.gamma, help="discount")
    parser.add_argument("--gae-lambda", type=float, default=d.gae_lambda, help="GAE lambda")
    parser.add_argument("--ppo-epochs", type=int, default=d.ppo_epochs, help="epochs per update")
    parser.add_argument("--update-every", type=int, default=d.update_every,
                        help="episodes per update (1 = Alg. 3)")  # fmt: skip
    parser.add_argument("--num-collectors", type=int, default=d.num_collectors,
                        help="collector workers")  # fmt: skip
    parser.add_argument(
        "--backend",
        choices=_BACKENDS,
        default=None,
        help="collector backend (default: direct; process if workers > 1)",
    )
    parser.add_argument("--entropy-coef", type=float, default=d.entropy_coef,
                        help="entropy bonus (navppo, nava2c)")
    parser.add_argument("--normalize-advantage", action="store_true",
                        help="standardise each update's advantages (navppo)")
    parser.add_argument("--split", default=d.split, help="scene split")
    parser.add_argument("--families", nargs="*", default=None, help="scenario families")
    parser.add_argument("--num-scenarios", type=int, default=d.num_scenarios,
                        help="K of IS-DESPOT* (hyplan)")  # fmt: skip
    parser.add_argument("--time-budget", type=float, default=d.time_budget_s,
                        help="planning budget per decision, s (hyplan)")  # fmt: skip
    parser.add_argument("--max-trials", type=int, default=None, help="trial cap (hyplan)")
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every,
                        help="episodes between checkpoints")  # fmt: skip
    parser.add_argument("--max-wall-s", type=float, default=None,
                        help="stop after this many seconds (checkpoint written)")  # fmt: skip


def config_from_args(args: Any) -> TrainConfig:
    """The :class:`TrainConfig` of parsed ``hyplan train`` arguments."""
    backend = args.backend or ("process" if args.num_collectors > 1 else "direct")
    return TrainConfig(
        method=args.method, episodes=args.episodes, lr=args.lr, gamma=args.gamma,
        gae_lambda=args.gae_lambda, ppo_epochs=args.ppo_epochs, update_every=args.update_every,
        num_collectors=args.num_collectors, backend=backend, seed=args.seed, split=args.split,
        families=tuple(args.families) if args.families else None,
        num_scenarios=args.num_scenarios, time_budget_s=args.time_budget,
        max_trials=args.max_trials, checkpoint_every=args.checkpoint_every,
        max_wall_s=args.max_wall_s, out_dir=args.out,
        entropy_coef=args.entropy_coef, normalize_advantage=args.normalize_advantage,
    )  # fmt: skip


def cmd_train(args: Any) -> int:
    """``hyplan train``: run :func:`train` with a tqdm bar on stderr; print the summary."""
    import sys

    from tqdm import tqdm

    config = config_from_args(args)
    bar = tqdm(total=config.episodes, file=sys.stderr, desc=f"train {config.method}")
    if args.resume and (Path(config.out_dir) / CHECKPOINT_NAME).exists():
        done = load_checkpoint(Path(config.out_dir) / CHECKPOINT_NAME, allow_version_mismatch=True)
        bar.update(done.counters.get("episodes", 0))

    def progress(log: EpisodeLog) -> None:
        bar.update(1)
        bar.set_postfix(ret=f"{log.ret:.2f}", crash=int(log.crash), goal=int(log.goal))

    try:
        result = train(config, progress=progress, resume=args.resume)
    finally:
        bar.close()
    c = result.counters
    rows = read_log(result.log)
    last = rows[-50:]

    def mean(k: str) -> float:
        return sum(float(r[k]) for r in last) / max(len(last), 1)

    print(
        f"{config.method}: {c['episodes']} episodes, {c['frames']} decisions, "
        f"{c['updates']} updates, {c['wall_ms'] / 1e3:.0f} s; last {len(last)} episodes: "
        f"return {mean('ret'):.3f}, crash {100 * mean('crash'):.0f}%, "
        f"goal {100 * mean('goal'):.0f}%"
    )
    print(f"checkpoint: {result.checkpoint}\nlog: {result.log}")
    print(f"curves: {result.run_dir / PLOT_NAME}")
    return 0 if math.isfinite(mean("ret")) else 1
