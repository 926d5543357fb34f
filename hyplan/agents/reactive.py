"""The reactive reference agent: pure pursuit on the route plus a reactive braking rule.

The worked example of ``docs/adding-an-agent.md``: one module, one registry line. It reads
only the observation (visible pedestrians, their last two positions for a lateral
velocity) and brakes when a visible pedestrian is in, or heading into, its corridor within
the stopping distance. It slows down for the curvature of its route ahead (the grip limit,
REFERENCE.md 1: :func:`curve_action`). It fails where a method must anticipate (occlusion,
the pedestrian behind the S9 corner): the benchmark's lower reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.actions import Action
from envs.control import curve_speed_limit, pure_pursuit
from envs.scenarios import Scene
from envs.sim import Simulator
from envs.state import Ego
from hyplan.agents.base import AgentObservation, Decision

__all__ = ["ReactiveAgent", "ReactiveConfig", "curve_action", "reactive_action"]


@dataclass(frozen=True)
class ReactiveConfig:
    corridor_half_width_m: float = 2.4  # a pedestrian this close to the ego's line is in the way
    brake_mps2: float = 5.556
    margin_m: float = 4.0  # keep this gap in front of the bumper when stopped
    target_speed_mps: float = 13.89
    # Share of the grip limit to take corners with (pure pursuit overshoots a little).
    grip_fraction: float = 0.8


def curve_action(
    sim: Simulator, ego: np.ndarray, route: np.ndarray, brake_mps2: float, grip_fraction: float
) -> np.ndarray:
    """``[B]`` the fastest :class:`Action` the route's curvature ahead allows: ACCELERATE
    or MAINTAIN if, after this decision's speed and travel, the car can still brake at
    ``brake_mps2`` to every route point's grip speed (:func:`envs.control.curve_speed_limit`),
    else DECELERATE."""
    cfg = sim.config
    dt = cfg.timing.decision_dt_s
    v = ego[:, Ego.SPEED]
    out = np.full(len(v), int(Action.DECELERATE), np.int64)
    for action in (Action.MAINTAIN, Action.ACCELERATE):
        v1 = np.clip(v + cfg.ego.accel_of(action) * dt, 0.0, cfg.ego.max_speed_mps)
        lead = 0.5 * (v + v1) * dt
        limit = curve_speed_limit(ego, route, cfg.ego, brake_mps2, grip_fraction, lead)
        out = np.where(v1 <= limit, int(action), out)
    return out


def reactive_action(
    sim: Simulator,
    cfg: ReactiveConfig,
    ego: np.ndarray,
    route: np.ndarray,
    exo_pos: np.ndarray,
    visible: np.ndarray,
    prev_pos: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(acc [B] int, steer [B] rad)`` from observations only, vectorised over scenes.

    Args:
        ego: ``[B, len(Ego)]``; route ``[B, P, 2]``; exo_pos ``[B, N, 2]``; visible ``[B, N]``.
        prev_pos: ``[B, N, 2]`` observed positions one decision ago (NaN if unseen), to
            estimate the pedestrians' lateral velocity.
    """
    ego_cfg = sim.config.ego
    steer = pure_pursuit(ego, route, ego_cfg)
    yaw = ego[:, Ego.YAW]
    c, s = np.cos(yaw), np.sin(yaw)
    rel = exo_pos - ego[:, None, [Ego.X, Ego.Y]]
    fwd = rel[..., 0] * c[:, None] + rel[..., 1] * s[:, None]
    lat = -rel[..., 0] * s[:, None] + rel[..., 1] * c[:, None]
    v = ego[:, Ego.SPEED]
    in_way = np.abs(lat) < cfg.corridor_half_width_m
    if prev_pos is not None:
        dt = sim.config.timing.decision_dt_s
        vel = (exo_pos - prev_pos) / dt
        v_lat = -vel[..., 0] * s[:, None] + vel[..., 1] * c[:, None]
        towards = -np.sign(lat) * v_lat  # > 0 when closing in on the ego's line
        t_reach = (fwd - 0.5 * ego_cfg.length_m) / np.maximum(v[:, None], 1.0)
        closing = np.nan_to_num(towards) > 0.2
        in_way |= closing & (np.abs(lat) - cfg.corridor_half_width_m < towards * t_reach)
    danger = visible & in_way & (fwd > 0.0)
    gap = np.where(danger, fwd - 0.5 * ego_cfg.length_m, np.inf).min(axis=1)
    stop = v**2 / (2.0 * cfg.brake_mps2) + v * sim.config.timing.decision_dt_s
    acc = np.where(
        gap < stop + cfg.margin_m,
        Action.DECELERATE,
        np.where(v < cfg.target_speed_mps - 1e-6, Action.ACCELERATE, Action.MAINTAIN),
    ).astype(np.int64)
    # Actions are ordered by speed (DECELERATE < MAINTAIN < ACCELERATE): the slower wins.
    acc = np.minimum(acc, curve_action(sim, ego, route, cfg.brake_mps2, cfg.grip_fraction))
    return acc, steer


class ReactiveAgent:
    """Follows the route; brakes for visible pedestrians in or heading into its corridor."""

    name = "reactive"
    action_rule = "rule (no search)"

    def __init__(self, sim: Simulator, config: ReactiveConfig | None = None) -> None:
        self.sim = sim
        self.config = config or ReactiveConfig()

    def reset(self, scene: Scene | None = None, seed: int | None = None) -> None:
        pass  # no state between decisions

    def act(self, obs: AgentObservation) -> Decision:
        if obs.route is None:
            raise ValueError("the reactive agent needs the route in the observation")
        acc, steer = reactive_action(
            self.sim, self.config, obs.ego[None], obs.route[None], obs.exo_pos[None],
            obs.exo_visible[None], obs.previous_positions()[None],
        )  # fmt: skip
        return Decision(int(acc[0]), float(steer[0]))
