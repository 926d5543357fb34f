"""Training data and training of the AutoBots predictor (:mod:`planners.path.autobots`; paper
Sec. III-A, REFERENCE.md 5).

* :func:`record_windows` drives the simulator over a split's scenes with a mix of ego
  policies that approach the pedestrians (the reactive agent, the reactive agent under a
  random speed cap, and a driver that ignores pedestrians, each with random actions now and
  then), so that the data holds pedestrians that start to walk as the ego comes close; it
  cuts :class:`Windows` of ``H`` observed + ``T`` future decisions, one per decision with
  an exo agent visible, everything in the ego's frame at the window's current decision.
* :func:`train_autobots` fits the model with Adam on random minibatches of windows and
  writes a :mod:`hyplan.checkpoint` file (kind ``"autobots"``, config = the model's).
* :func:`window_errors` scores a model (and constant velocity) on windows, as the deployed
  predictor computes its paths (constant velocity for agents with < 2 valid samples).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from envs.actions import Action
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.scenarios import scenes
from envs.sim import Simulator
from envs.state import AgentKind, Ego, Exo
from hyplan.agents.reactive import ReactiveConfig, curve_action, reactive_action
from hyplan.checkpoint import config_to_dict, save_checkpoint
from planners.path.autobots import (
    AUTOBOTS_KIND,
    AutobotsConfig,
    AutobotsModel,
    AutobotsPredictor,
    LossWeights,
    agent_inputs,
    autobots_loss,
    to_ego_frame,
)
from planners.path.prediction import velocity_from_history

__all__ = [
    "AutobotsTrainConfig",
    "AutobotsTrainResult",
    "Windows",
    "record_windows",
    "train_autobots",
    "window_errors",
]

STANDING_STEP_M = 0.01
"""A pedestrian moved less than this over the last decision: it stands now."""
STARTS_MOVING_M = 0.25
"""...and more than this from where it stands by the end of the horizon: it starts walking."""


@dataclass(frozen=True)
class Windows:
    """``M`` training windows; agent 0 is the ego, agents ``1..N`` the exo slots; ego frame.

    Attributes:
        rel: ``[M, A, H, 2]`` m, the observed history (0 where not valid).
        valid: ``[M, A, H]`` bool, observed (the ego's own past: every decision so far).
        is_ego: ``[M, A]`` bool.
        future: ``[M, A, T, 2]`` m, the true positions of the next ``T`` decisions (the ego's
            included; the loss reads the exo agents' only).
        target: ``[M, A]`` bool, exo agents visible now (the ones to predict).
        kind: ``[M, A]`` :class:`AgentKind` (-1 for the ego).
        starts: ``[M, A]`` bool, pedestrians standing now that walk within the horizon.
        origin: ``[M, 3]`` (x m, y m, yaw rad), the ego pose of the frame.
        ego_speed: ``[M]`` m/s now.
        scene: ``[M]`` int, index of the window's scene in the recorded list.
    """

    rel: np.ndarray
    valid: np.ndarray
    is_ego: np.ndarray
    future: np.ndarray
    target: np.ndarray
    kind: np.ndarray
    starts: np.ndarray
    origin: np.ndarray
    ego_speed: np.ndarray
    scene: np.ndarray

    def __len__(self) -> int:
        return int(self.rel.shape[0])


def _ego_actions(
    sim: Simulator,
    state_ego: np.ndarray,
    route: np.ndarray,
    obs_pos: np.ndarray,
    visible: np.ndarray,
    prev_pos: np.ndarray,
    style: np.ndarray,
    cap_mps: np.ndarray,
    rng: np.random.Generator,
    random_action_p: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``(acc [B], steer [B])`` of the data-collection drivers (see the module docstring)."""
    rc = ReactiveConfig()
    acc, steer = reactive_action(sim, rc, state_ego, route, obs_pos, visible, prev_pos)
    curve = curve_action(sim, state_ego, route, rc.brake_mps2, rc.grip_fraction)
    v = state_ego[:, Ego.SPEED]
    capped = np.where(v < cap_mps, int(Action.ACCELERATE), int(Action.MAINTAIN))
    capped = np.where(v > cap_mps + 1.0, int(Action.DECELERATE), capped)
    acc = np.where(style == 1, np.minimum(acc, capped), acc)
    acc = np.where(style == 2, np.minimum(curve, capped), acc)
    rand = rng.integers(0, 3, size=len(acc))
    acc = np.where(rng.random(len(acc)) < random_action_p, np.minimum(rand, curve), acc)
    return acc.astype(np.int64), steer


def _rollout(
    sim: Simulator, scene_list: list, rng: np.random.Generator, random_action_p: float
) -> dict[str, np.ndarray]:
    """Steps every scene to its end; ``[S + 1, B, ...]`` arrays of the states and observations."""
    cfg = sim.config
    b = len(scene_list)
    state = sim.reset(scene_list)
    style = rng.choice(3, size=b, p=[0.4, 0.3, 0.3])
    cap = rng.uniform(3.0, cfg.ego.max_speed_mps, size=b)
    ego, exo, kind, opos, ovis, alive = [], [], [], [], [], []
    was_done = np.zeros(b, bool)
    prev = np.full((b, cfg.max_exo, 2), np.nan)
    for _ in range(cfg.timing.max_decisions + 1):
        obs = sim.observe(state)
        ego.append(state.ego.copy())
        exo.append(state.exo[..., [Exo.X, Exo.Y]].copy())
        kind.append(state.exo[..., Exo.KIND].astype(np.int64))
        opos.append(obs.exo_pos.copy())
        ovis.append(obs.visible.copy())
        alive.append(~was_done)
        if state.done.all():
            break
        was_done = state.done.copy()
        acc, steer = _ego_actions(sim, state.ego, state.route, obs.exo_pos, obs.visible, prev,
                                  style, cap, rng, random_action_p)  # fmt: skip
        prev = np.where(obs.visible[..., None], obs.exo_pos, np.nan)
        state = sim.step(state, acc, steer, keep_substeps=False).state
    named = dict(ego=ego, exo=exo, kind=kind, opos=opos, ovis=ovis, alive=alive)
    return {k: np.stack(v) for k, v in named.items()}


def _cut_windows(rec: dict[str, np.ndarray], h: int, t: int, scene_offset: int) -> Windows:
    """The windows of one rollout (see :class:`Windows`)."""
    steps, _, n = rec["ovis"].shape
    alive = rec["alive"]
    s_idx, b_idx = [], []
    for s in range(steps - t):
        ok = alive[s + t] & rec["ovis"][s].any(axis=1)
        s_idx.append(np.full(int(ok.sum()), s))
        b_idx.append(np.flatnonzero(ok))
    si, bi = np.concatenate(s_idx), np.concatenate(b_idx)
    m = len(si)
    hist_rows = si[:, None] + np.arange(-h + 1, 1)[None, :]  # [M, H]
    in_ep = hist_rows >= 0
    rows = np.maximum(hist_rows, 0)
    fut_rows = si[:, None] + np.arange(1, t + 1)[None, :]  # [M, T]
    ego = rec["ego"]
    origin = ego[si, bi][:, [Ego.X, Ego.Y, Ego.YAW]]
    a = 1 + n
    pos = np.zeros((m, a, h, 2))
    valid = np.zeros((m, a, h), bool)
    pos[:, 0] = ego[rows, bi[:, None]][..., [Ego.X, Ego.Y]]
    valid[:, 0] = in_ep
    pos[:, 1:] = rec["opos"][rows, bi[:, None]].transpose(0, 2, 1, 3)
    valid[:, 1:] = (rec["ovis"][rows, bi[:, None]] & in_ep[..., None]).transpose(0, 2, 1)
    future = np.zeros((m, a, t, 2))
    future[:, 0] = ego[fut_rows, bi[:, None]][..., [Ego.X, Ego.Y]]
    future[:, 1:] = rec["exo"][fut_rows, bi[:, None]].transpose(0, 2, 1, 3)
    org = origin[:, None, None, :]
    rel = np.where(valid[..., None], to_ego_frame(pos, org), 0.0)
    future_rel = to_ego_frame(future, org)
    kind = np.full((m, a), -1, np.int64)
    kind[:, 1:] = rec["kind"][si, bi]
    target = np.zeros((m, a), bool)
    target[:, 1:] = rec["ovis"][si, bi]
    now = rec["exo"][si, bi]  # [M, N, 2]
    before = rec["exo"][np.maximum(si - 1, 0), bi]
    standing = np.hypot(*(now - before).transpose(2, 0, 1)) < STANDING_STEP_M
    moved = np.hypot(*(rec["exo"][si + t, bi] - now).transpose(2, 0, 1)) > STARTS_MOVING_M
    starts = np.zeros((m, a), bool)
    starts[:, 1:] = target[:, 1:] & standing & moved & (kind[:, 1:] == AgentKind.PEDESTRIAN)
    is_ego = np.zeros((m, a), bool)
    is_ego[:, 0] = True
    return Windows(
        rel=rel.astype(np.float32), valid=valid, is_ego=is_ego,
        future=future_rel.astype(np.float32), target=target, kind=kind, starts=starts,
        origin=origin, ego_speed=ego[si, bi, Ego.SPEED], scene=scene_offset + bi,
    )  # fmt: skip


def _concat(parts: list[Windows]) -> Windows:
    names = Windows.__dataclass_fields__
    return Windows(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in names})


def record_windows(
    split: str = "train",
    families: tuple[str, ...] | None = None,
    scenes_per_family: int | None = None,
    seed: int = 0,
    model: AutobotsConfig | None = None,
    random_action_p: float = 0.1,
    sim_config: SimConfig = DEFAULT_CONFIG,
    chunk: int = 1024,
) -> Windows:
    """Drive every scene of ``split`` once (see the module docstring) and cut its windows.

    Args:
        split, families, scenes_per_family: the scenes (:func:`envs.scenarios.scenes`'s
            ``split``, ``families`` and ``limit``).
        seed: the drivers' styles, speed caps and random actions.
        model: ``H`` and ``T`` (``history_len``, ``horizon_steps``; default config).
        random_action_p: chance of a random action (never faster than the curves allow).
        chunk: scenes stepped together.
    """
    cfg = model or AutobotsConfig()
    scene_list = scenes(list(families) if families else None, split, scenes_per_family)
    sim = Simulator(sim_config)
    rng = np.random.default_rng(seed)
    parts = []
    for lo in range(0, len(scene_list), chunk):
        rec = _rollout(sim, scene_list[lo : lo + chunk], rng, random_action_p)
        parts.append(_cut_windows(rec, cfg.history_len, cfg.horizon_steps, lo))
    return _concat(parts)


# -- training ----------------------------------------------------------------------------


@dataclass(frozen=True)
class AutobotsTrainConfig:
    """One AutoBots training run.

    Attributes:
        split: scenes the windows are recorded from.
        families: scenario families (None = the benchmark's nine).
        scenes_per_family: a stratified sample of this many scenes per family (None = all).
        seed: seeds the drivers, torch's initialisation and the minibatch order.
        steps: Adam steps.
        batch_size: windows per step.
        lr: Adam learning rate (linearly decayed to 10 % over the run).
        max_grad_norm: gradient norm clip.
        max_wall_s: stop training (and save) when the run, recording included, has taken
            this much wall time, s (the step count then depends on the machine's speed).
        random_action_p: chance of a random ego action per decision while recording.
        weights: the loss's weights.
        model: the network's sizes.
    """

    split: str = "train"
    families: tuple[str, ...] | None = None
    scenes_per_family: int | None = None
    seed: int = 0
    steps: int = 3000
    batch_size: int = 128
    lr: float = 1e-3
    max_grad_norm: float = 1.0
    max_wall_s: float = 870.0
    random_action_p: float = 0.1
    weights: LossWeights = field(default_factory=LossWeights)
    model: AutobotsConfig = field(default_factory=AutobotsConfig)


@dataclass(frozen=True)
class AutobotsTrainResult:
    """What :func:`train_autobots` did.

    Attributes:
        checkpoint: the file written.
        windows: training windows recorded; agents: exo agents with a target in them.
        steps: Adam steps taken; record_s, train_s: wall time of each phase, s.
        log: ``(step, total, nll, ade, fde)`` every ``log_every`` steps (means since the last).
    """

    checkpoint: Path
    windows: int
    agents: int
    steps: int
    record_s: float
    train_s: float
    log: list[tuple[int, float, float, float, float]]


def _batch(w: Windows, idx: np.ndarray, cfg: AutobotsConfig) -> tuple[torch.Tensor, ...]:
    features, valid, anchor = agent_inputs(w.rel[idx], w.valid[idx], w.is_ego[idx], cfg)
    return (
        features,
        valid,
        anchor,
        torch.from_numpy(w.future[idx]),
        torch.from_numpy(w.target[idx]),
    )


def train_autobots(
    config: AutobotsTrainConfig,
    out: str | Path,
    windows: Windows | None = None,
    progress: Callable[[int, dict[str, float]], None] | None = None,
    log_every: int = 100,
) -> AutobotsTrainResult:
    """Record the windows (unless given), fit AutoBots, write the checkpoint to ``out``."""
    torch.manual_seed(config.seed)
    t0 = time.perf_counter()
    if windows is None:
        windows = record_windows(config.split, config.families, config.scenes_per_family,
                                 config.seed, config.model, config.random_action_p)  # fmt: skip
    keep = np.flatnonzero(windows.target.any(axis=1))
    record_s = time.perf_counter() - t0
    model = AutobotsModel(config.model)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 1.0 - 0.9 * min(s / max(config.steps, 1), 1.0)
    )
    rng = np.random.default_rng(config.seed)
    log: list[tuple[int, float, float, float, float]] = []
    acc = np.zeros(4)
    t1 = time.perf_counter()
    step = 0
    while step < config.steps and time.perf_counter() - t0 < config.max_wall_s:
        idx = keep[rng.integers(0, len(keep), size=config.batch_size)]
        features, valid, anchor, future, target = _batch(windows, idx, config.model)
        pred = model(features, valid, anchor, target)
        parts = autobots_loss(pred, future, target, config.weights)
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
        opt.step()
        sched.step()
        step += 1
        acc += [float(parts[k].detach()) for k in ("total", "nll", "ade", "fde")]
        if step % log_every == 0:
            mean = acc / log_every
            log.append((step, *map(float, mean)))
            if progress is not None:
                progress(step, dict(zip(("total", "nll", "ade", "fde"), mean, strict=True)))
            acc[:] = 0.0
    train_s = time.perf_counter() - t1
    model.eval()
    path = save_checkpoint(
        out, model, config.model, kind=AUTOBOTS_KIND,
        counters={"steps": step, "windows": len(keep), "wall_ms": int(1e3 * (record_s + train_s))},
        extra={"train_config": config_to_dict(config), "log": [list(r) for r in log]},
    )  # fmt: skip
    return AutobotsTrainResult(path, len(keep), int(windows.target.sum()), step, record_s,
                               train_s, log)  # fmt: skip


# -- evaluation --------------------------------------------------------------------------


def window_errors(
    predictor: AutobotsPredictor, windows: Windows, batch: int = 2048
) -> dict[str, np.ndarray]:
    """Per-agent errors of AutoBots and constant velocity on ``windows``, as deployed.

    Constant velocity extrapolates the finite-difference velocity of the two latest valid
    history samples (:func:`planners.path.prediction.velocity_from_history`, the pipeline's);
    AutoBots predicts its most probable mode's mean, and constant velocity for agents with
    fewer than two valid samples (:class:`planners.path.autobots.AutobotsPredictor`'s rule).

    Returns:
        ``{"ade_ab", "fde_ab", "ade_cv", "fde_cv"}`` m, ``[M, A]`` (NaN where no target).
    """
    cfg = predictor.config
    t = cfg.horizon_steps
    m, a = windows.target.shape
    h = windows.rel.shape[2]
    hist = windows.rel.transpose(2, 0, 1, 3).reshape(h, m * a, 2)
    vis = windows.valid.transpose(2, 0, 1).reshape(h, m * a)
    vel, _ = velocity_from_history(hist, vis, cfg.dt_s)
    vel = vel.reshape(m, a, 2)
    current = windows.rel[:, :, -1]
    times = cfg.dt_s * np.arange(1, t + 1)
    cv = current[:, :, None] + vel[:, :, None] * times[None, None, :, None]
    ab = np.empty_like(cv)
    for lo in range(0, m, batch):
        sl = slice(lo, lo + batch)
        ab[sl] = predictor.predict_batch(windows.rel[sl], windows.valid[sl], windows.is_ego[sl])
    few = windows.valid.sum(axis=-1) < 2
    ab[few] = cv[few]
    out = {}
    for name, pred in (("ab", ab), ("cv", cv)):
        err = np.linalg.norm(pred - windows.future, axis=-1)
        out[f"ade_{name}"] = np.where(windows.target, err.mean(axis=-1), np.nan)
        out[f"fde_{name}"] = np.where(windows.target, err[..., -1], np.nan)
    return out
