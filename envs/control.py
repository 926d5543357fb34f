"""Reference controllers that drive the env before (and beside) the planners.

- :func:`pure_pursuit`: steering towards a look-ahead point on a path (Coulter 1992),
  vectorised over scenes; the planners reuse it to follow their hybrid A* paths.
- :class:`ReactiveAgent`: pure pursuit on the route plus a simple reactive speed rule.
- :class:`OracleAgent`: privileged; it sees every pedestrian's future exactly (it rolls the
  deterministic simulator forward) and brakes only as much as needed. Its crashes are the
  ones no method could avoid: the benchmark's floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.actions import Action
from envs.config import EgoConfig
from envs.geometry import wrap_angle
from envs.sim import Observation, Simulator
from envs.state import Ego, WorldState


@dataclass(frozen=True)
class PurePursuitConfig:
    min_lookahead_m: float = 4.0
    lookahead_per_mps: float = 0.5  # look-ahead grows with speed: L_d = max(min, k v)


def pure_pursuit(
    ego: np.ndarray, path: np.ndarray, cfg_ego: EgoConfig, cfg: PurePursuitConfig | None = None
) -> np.ndarray:
    """Steering angles ``[B]`` (rad, within the bound) that follow ``path``.

    Args:
        ego: ``[B, len(Ego)]``.
        path: ``[B, P, 2]`` m (or ``[P, 2]`` shared by all scenes), ordered along the path.
    The target is the first path point at least ``L_d`` ahead of the rear axle's nearest
    path point; ``delta = atan(2 L sin(alpha) / L_d)`` with ``alpha`` the wrapped bearing
    of the target relative to the heading (wrapping avoids a reference-code bug).
    Runs the compiled twin (``envs._kernels``); :func:`pure_pursuit_numpy` is the reference.
    """
    from envs._kernels import pure_pursuit_kernel

    cfg = cfg or PurePursuitConfig()
    if path.ndim == 2:
        path = path[None]
    return pure_pursuit_kernel(
        np.ascontiguousarray(ego, dtype=np.float64), np.ascontiguousarray(path, dtype=np.float64),
        cfg_ego.rear_to_cg_m, cfg_ego.wheelbase_m, cfg_ego.max_steer_rad, cfg.min_lookahead_m,
        cfg.lookahead_per_mps,
    )  # fmt: skip


def pure_pursuit_numpy(
    ego: np.ndarray, path: np.ndarray, cfg_ego: EgoConfig, cfg: PurePursuitConfig | None = None
) -> np.ndarray:
    """The vectorised reference of :func:`pure_pursuit`."""
    cfg = cfg or PurePursuitConfig()
    if path.ndim == 2:
        path = path[None]
    yaw = ego[:, Ego.YAW]
    c, s = np.cos(yaw), np.sin(yaw)
    rear = ego[:, [Ego.X, Ego.Y]] - cfg_ego.rear_to_cg_m * np.stack([c, s], axis=1)
    d = path - rear[:, None, :]  # [B, P, 2]
    dist = np.hypot(d[..., 0], d[..., 1])
    nearest = dist.argmin(axis=1)
    ld = np.maximum(cfg.min_lookahead_m, cfg.lookahead_per_mps * ego[:, Ego.SPEED])
    p = np.arange(path.shape[1])[None, :]
    candidate = (p >= nearest[:, None]) & (dist >= ld[:, None])
    target = np.where(candidate.any(axis=1), candidate.argmax(axis=1), path.shape[1] - 1)
    tgt = np.take_along_axis(d, target[:, None, None], axis=1)[:, 0]  # [B, 2]
    alpha = wrap_angle(np.arctan2(tgt[:, 1], tgt[:, 0]) - yaw)
    ld_eff = np.maximum(np.hypot(tgt[:, 0], tgt[:, 1]), 1e-3)
    delta = np.arctan2(2.0 * cfg_ego.wheelbase_m * np.sin(alpha), ld_eff)
    return np.clip(delta, -cfg_ego.max_steer_rad, cfg_ego.max_steer_rad)


@dataclass(frozen=True)
class ReactiveConfig:
    corridor_half_width_m: float = 2.4  # a pedestrian this close to the ego's line is in the way
    brake_mps2: float = 5.556
    margin_m: float = 4.0  # keep this gap in front of the bumper when stopped
    target_speed_mps: float = 13.89


class ReactiveAgent:
    """Follows the route; brakes for visible pedestrians in or heading into its corridor."""

    def __init__(self, sim: Simulator, config: ReactiveConfig | None = None) -> None:
        self.sim = sim
        self.config = config or ReactiveConfig()

    def act(
        self, state: WorldState, obs: Observation, prev_pos: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(acc [B] int, steer [B] rad)`` for the scenes of ``state``."""
        return self.act_arrays(state.ego, state.route, obs.exo_pos, obs.visible, prev_pos)

    def act_arrays(
        self,
        ego: np.ndarray,
        route: np.ndarray,
        exo_pos: np.ndarray,
        visible: np.ndarray,
        prev_pos: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(acc [B] int, steer [B] rad)`` from observations only.

        Args:
            ego: ``[B, len(Ego)]``; route ``[B, P, 2]``; exo_pos ``[B, N, 2]``;
                visible ``[B, N]``.
            prev_pos: ``[B, N, 2]`` observed positions one decision ago (NaN if unseen),
                to estimate the pedestrians' lateral velocity.
        """
        cfg, ego_cfg = self.config, self.sim.config.ego
        steer = pure_pursuit(ego, route, ego_cfg)
        yaw = ego[:, Ego.YAW]
        c, s = np.cos(yaw), np.sin(yaw)
        rel = exo_pos - ego[:, None, [Ego.X, Ego.Y]]
        fwd = rel[..., 0] * c[:, None] + rel[..., 1] * s[:, None]
        lat = -rel[..., 0] * s[:, None] + rel[..., 1] * c[:, None]
        v = ego[:, Ego.SPEED]
        in_way = np.abs(lat) < cfg.corridor_half_width_m
        if prev_pos is not None:
            dt = self.sim.config.timing.decision_dt_s
            vel = (exo_pos - prev_pos) / dt
            v_lat = -vel[..., 0] * s[:, None] + vel[..., 1] * c[:, None]
            towards = -np.sign(lat) * v_lat  # > 0 when closing in on the ego's line
            t_reach = (fwd - 0.5 * ego_cfg.length_m) / np.maximum(v[:, None], 1.0)
            closing = np.nan_to_num(towards) > 0.2
            in_way |= closing & (np.abs(lat) - cfg.corridor_half_width_m < towards * t_reach)
        danger = visible & in_way & (fwd > 0.0)
        gap = np.where(danger, fwd - 0.5 * ego_cfg.length_m, np.inf).min(axis=1)
        stop = v**2 / (2.0 * cfg.brake_mps2) + v * self.sim.config.timing.decision_dt_s
        acc = np.where(
            gap < stop + cfg.margin_m,
            Action.DECELERATE,
            np.where(v < cfg.target_speed_mps - 1e-6, Action.ACCELERATE, Action.MAINTAIN),
        ).astype(np.int64)
        return acc, steer


@dataclass(frozen=True)
class OracleConfig:
    horizon_decisions: int = 40


class OracleAgent:
    """Exact look-ahead: the most aggressive action that still has a safe future.

    For each first action (accelerate, maintain, decelerate) it rolls the true world
    forward under three continuations (always decelerate, maintain, accelerate; steering by
    pure pursuit) and picks the fastest first action for which some continuation has
    neither crash nor near miss; failing that, one without a crash; failing that, it
    brakes. The nine rollouts run as one batch of the simulator.
    """

    def __init__(self, sim: Simulator, config: OracleConfig | None = None) -> None:
        self.sim = sim
        self.config = config or OracleConfig()
        self._first = np.repeat([Action.ACCELERATE, Action.MAINTAIN, Action.DECELERATE], 3)
        self._cont = np.tile([Action.DECELERATE, Action.MAINTAIN, Action.ACCELERATE], 3)

    def act(self, state: WorldState) -> tuple[np.ndarray, np.ndarray]:
        b = state.batch_size
        acc = np.empty(b, np.int64)
        steer = pure_pursuit(state.ego, state.route, self.sim.config.ego)
        for i in range(b):
            acc[i] = self._choose(state.take(i))
        return acc, steer

    def _choose(self, one: WorldState) -> int:
        sim = self.sim
        roll = one.repeat(len(self._first))
        crash = np.zeros(len(self._first), bool)
        near = np.zeros(len(self._first), bool)
        for t in range(self.config.horizon_decisions):
            if roll.done.all():
                break
            a = self._first if t == 0 else self._cont
            res = sim.step(
                roll, a, pure_pursuit(roll.ego, roll.route, sim.config.ego), validate=False
            )
            crash |= res.events["crash"] | res.events["off_road"]
            near |= res.events["near_miss"]
            roll = res.state
        safe = (~crash & ~near).reshape(3, 3).any(axis=1)
        no_crash = (~crash).reshape(3, 3).any(axis=1)
        for ok in (safe, no_crash):
            if ok.any():
                return int(self._first[3 * int(np.argmax(ok))])
        return int(Action.DECELERATE)
