"""The batched CTS2 simulator: reset scenes, step decisions, detect events, perceive.

One :class:`Simulator` steps ``B`` scenes at once. A decision (0.25 s) is integrated in
substeps (0.05 s); kinematics (with the grip limit), collision and near-miss checks run for
all substeps in one vectorised pass, and the decision is cut at the first terminal substep
(crash, off-road or goal). Events follow REFERENCE.md section 1, the reward components the
reference's hybrid reward (section 2; :class:`envs.config.RewardConfig`), the observation
the benchmark's visibility rule (:func:`hidden_pedestrian_zone`).
The planner's scenario model reuses :meth:`Simulator.step` with ``B = K`` particles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cache
from typing import Any

import numpy as np

from envs.actions import NUM_ACTIONS, Action
from envs.backend import Backend, check_backend, get_backend, resolve_backend
from envs.config import DEFAULT_CONFIG, SimConfig, Visibility
from envs.geometry import boxes_overlap_pruned, grown_boxes, points_in_boxes, segments_hit_boxes
from envs.kinematics import bicycle_substeps, exo_substeps
from envs.params import RewardParams, StepParams
from envs.scenarios import (
    CAR_LENGTH_M,
    CAR_WIDTH_M,
    FAMILIES,
    FAR_SIDEWALK_LATERAL_M,
    LAYOUT_IDS,
    PEDESTRIAN_SIZE_M,
    Scene,
    get_family,
    layout,
)
from envs.state import AgentKind, Box, Ego, Exo, Phase, WorldState

EVENT_NAMES: tuple[str, ...] = ("crash", "near_miss", "goal", "timeout", "off_road")
REWARD_NAMES: tuple[str, ...] = ("goal", "crash", "near_miss", "speed", "action_change", "off_road")


def counted_near_miss(crash: Any, near_miss: Any) -> Any:
    """The outcome rule of the benchmark (REFERENCE.md 1): a near miss counts only in an
    episode (or step) without a crash. Works on bools and on bool arrays alike; the one
    place the rule is written."""
    if isinstance(crash, np.ndarray) or isinstance(near_miss, np.ndarray):
        return np.logical_and(near_miss, np.logical_not(crash))
    return bool(near_miss) and not bool(crash)


class InvalidActionError(ValueError):
    """An action of the wrong shape, dtype or range; raised before the state changes."""


@dataclass
class StepResult:
    """Outcome of one decision for ``B`` scenes (all arrays ``[B]``)."""

    state: WorldState
    reward: np.ndarray
    components: dict[str, np.ndarray]
    events: dict[str, np.ndarray]
    terminated: np.ndarray  # crash, off-road or goal
    truncated: np.ndarray  # timeout
    ego_substeps: np.ndarray | None  # [B, S, len(Ego)] states after each substep
    exo_substeps: np.ndarray | None  # [B, N, S, len(Exo)]; None with keep_substeps=False


@dataclass
class Observation:
    """What the ego perceives at the end of a decision.

    Attributes:
        visible: ``[B, N]`` bool: present, ahead, within range and not hidden by the
            visibility rule in force (``PerceptionConfig.visibility``).
        exo_pos: ``[B, N, 2]`` m, zero where not visible.
        exo_kind: ``[B, N]`` :class:`AgentKind` of the visible agents, -1 elsewhere.
        exo_size: ``[B, N, 2]`` m length and width of the visible agents, 0 elsewhere.
    """

    visible: np.ndarray
    exo_pos: np.ndarray
    exo_kind: np.ndarray | None = None  # [B, N] AgentKind (what a detector would classify)
    exo_size: np.ndarray | None = None  # [B, N, 2] m (length, width) of the boxes


def validate_action(acc: np.ndarray, steer: np.ndarray, batch: int, max_steer: float) -> None:
    """Raise :class:`InvalidActionError` naming the field unless the action is well-formed."""
    acc = np.asarray(acc)
    steer = np.asarray(steer)
    if acc.shape != (batch,):
        raise InvalidActionError(f"acc must have shape ({batch},), got {acc.shape}")
    if steer.shape != (batch,):
        raise InvalidActionError(f"steer must have shape ({batch},), got {steer.shape}")
    if acc.dtype.kind not in "iub":
        raise InvalidActionError(
            f"acc must be an integer action index, got dtype {acc.dtype}; allowed: "
            + ", ".join(f"{a.value}={a.name}" for a in Action)
        )
    if ((acc < 0) | (acc >= NUM_ACTIONS)).any():
        raise InvalidActionError(
            f"acc out of range: {acc.tolist()}; allowed: "
            + ", ".join(f"{a.value}={a.name}" for a in Action)
        )
    if steer.dtype.kind not in "fiu":
        raise InvalidActionError(f"steer must be a float in rad, got dtype {steer.dtype}")
    if not np.isfinite(steer).all():
        raise InvalidActionError(f"steer must be finite, got {steer.tolist()}")
    if (np.abs(steer) > max_steer + 1e-6).any():
        raise InvalidActionError(
            f"steer out of range: {steer.tolist()} rad; "
            f"allowed: [-{max_steer:.4f}, {max_steer:.4f}]"
        )


class Simulator:
    """Batched, deterministic 2D rebuild of the CARLA-CTS2 scenes.

    Args:
        config: the physical constants.
        backend: ``"numba"`` or ``"numpy"`` to pin this simulator's step to one twin;
            None (default) follows the switch of :mod:`envs.backend` at every step.

    The kernel inputs (:attr:`accel_table`, :attr:`step_params`, :attr:`reward_params`,
    :attr:`kernel_params`) are public so that a model stepping packed scenarios in its own
    kernel (the planner's driving model) calls ``envs._kernels.step_kernel`` with the
    simulator's constants.
    """

    def __init__(self, config: SimConfig = DEFAULT_CONFIG, backend: str | None = None) -> None:
        self.config = config
        self.backend: Backend | None = None if backend is None else check_backend(backend)
        self._accel = np.asarray(config.ego.accel_mps2, dtype=np.float64)
        self._accel_view = self._accel.view()
        self._accel_view.flags.writeable = False
        self._step_params = StepParams.of(config)
        self._reward_params = RewardParams.of(config)
        self._kernel_params = (tuple(self._step_params), tuple(self._reward_params))

    @property
    def active_backend(self) -> Backend:
        """The backend a step runs now: this simulator's override, else the switch."""
        return self.backend if self.backend is not None else get_backend()

    @property
    def accel_table(self) -> np.ndarray:
        """``[A]`` m/s^2 longitudinal acceleration of each :class:`Action` (read-only)."""
        return self._accel_view

    @property
    def step_params(self) -> StepParams:
        """Decision constants of the step kernel."""
        return self._step_params

    @property
    def reward_params(self) -> RewardParams:
        """Timeout and reward weights of the step kernel."""
        return self._reward_params

    @property
    def kernel_params(self) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
        """``(tuple(step_params), tuple(reward_params))``: the records as the step kernel
        takes them."""
        return self._kernel_params

    # -- reset -------------------------------------------------------------------------
    def reset(self, scenes: list[Scene]) -> WorldState:
        """Initial world state ``[B = len(scenes)]`` of the given scenes."""
        if not scenes:
            raise ValueError("reset needs at least one scene")
        cfg = self.config
        b, n, m = len(scenes), cfg.max_exo, cfg.max_obstacles
        lays = [layout(s.family) for s in scenes]
        # Pad to the largest layout of all families, so that states of different scenes
        # can be mixed slot by slot (partial resets of a batched env).
        r_max, p_max = _max_roads_and_route()
        ego = np.zeros((b, len(Ego)))
        exo = np.zeros((b, n, len(Exo)))
        obstacles = np.zeros((b, m, len(Box)))
        obstacle_present = np.zeros((b, m), bool)
        roads = np.zeros((b, r_max, len(Box)))
        road_present = np.zeros((b, r_max), bool)
        route = np.zeros((b, p_max, 2))
        goal = np.zeros((b, 2))
        for i, (sc, lay) in enumerate(zip(scenes, lays, strict=True)):
            fam = get_family(sc.family)
            ego[i, Ego.YAW] = lay.route_yaw[0]
            ego[i, [Ego.X, Ego.Y]] = lay.route[0]
            obs = lay.obstacles
            if len(obs) > m:
                raise ValueError(f"{sc.family} has {len(obs)} obstacles; config allows {m}")
            obstacles[i, : len(obs)] = obs
            obstacle_present[i, : len(obs)] = True
            roads[i, : len(lay.roads)] = lay.roads
            road_present[i, : len(lay.roads)] = True
            route[i, : len(lay.route)] = lay.route
            route[i, len(lay.route) :] = lay.route[-1]
            goal[i] = lay.goal
            exo[i, 0] = self._pedestrian(fam.name, sc)
            if fam.oncoming_speed_mps is not None:
                exo[i, 1] = self._oncoming_car(fam.name, fam.oncoming_speed_mps)
        return WorldState(
            ego=ego,
            exo=exo,
            obstacles=obstacles,
            obstacle_present=obstacle_present,
            roads=roads,
            road_present=road_present,
            goal=goal,
            route=route,
            time_s=np.zeros(b),
            done=np.zeros(b, bool),
            layout_id=np.array([LAYOUT_IDS[s.family] for s in scenes]),
        )

    @staticmethod
    def _pedestrian(family: str, sc: Scene) -> np.ndarray:
        fam = get_family(family)
        lay = layout(family)
        pos, yaw = lay.to_world(fam.ped_along_m, fam.ped_lateral_m)
        left = np.array([-math.sin(yaw), math.cos(yaw)])
        # Cross towards the far side: a pedestrian on the right (lateral > 0) walks left.
        cross = left if fam.ped_lateral_m > 0 else -left
        row = np.zeros(len(Exo))
        row[[Exo.X, Exo.Y]] = pos
        row[Exo.LENGTH] = row[Exo.WIDTH] = PEDESTRIAN_SIZE_M
        row[Exo.KIND] = AgentKind.PEDESTRIAN
        row[Exo.PRESENT] = 1.0
        row[Exo.PHASE] = Phase.PRE
        row[Exo.ALONG] = fam.ped_along_m
        row[Exo.TRIGGER_GAP] = sc.crossing_distance_m
        row[[Exo.CROSS_DX, Exo.CROSS_DY]] = cross
        row[Exo.CROSS_SPEED] = sc.ped_speed_mps
        row[Exo.CROSS_LEFT] = abs(fam.ped_lateral_m) + FAR_SIDEWALK_LATERAL_M
        if abs(fam.ped_lateral_m) > FAR_SIDEWALK_LATERAL_M:  # on the curb: stop at the far sidewalk
            row[Exo.CROSS_LEFT] = 2 * FAR_SIDEWALK_LATERAL_M
        if fam.ped_walks_towards_ego:
            row[[Exo.PRE_DX, Exo.PRE_DY]] = [-math.cos(yaw), -math.sin(yaw)]
            row[Exo.PRE_SPEED] = sc.ped_speed_mps
            row[Exo.YAW] = yaw + math.pi
        else:
            row[Exo.YAW] = math.atan2(cross[1], cross[0])
        return row

    @staticmethod
    def _oncoming_car(family: str, speed_mps: float) -> np.ndarray:
        lay = layout(family)
        fam = get_family(family)
        pos, yaw = lay.to_world(fam.route_length_m, -3.5)
        row = np.zeros(len(Exo))
        row[[Exo.X, Exo.Y]] = pos
        row[Exo.YAW] = yaw + math.pi
        row[Exo.LENGTH], row[Exo.WIDTH] = CAR_LENGTH_M, CAR_WIDTH_M
        row[Exo.KIND] = AgentKind.CAR
        row[Exo.PRESENT] = 1.0
        row[Exo.PHASE] = Phase.PRE
        row[Exo.ALONG] = fam.route_length_m
        row[Exo.TRIGGER_GAP] = -np.inf  # drives on, never crosses
        row[[Exo.PRE_DX, Exo.PRE_DY]] = [-math.cos(yaw), -math.sin(yaw)]
        row[Exo.PRE_SPEED] = row[Exo.SPEED] = speed_mps
        row[[Exo.VX, Exo.VY]] = speed_mps * row[[Exo.PRE_DX, Exo.PRE_DY]]
        return row

    # -- step --------------------------------------------------------------------------
    def ego_boxes(self, ego: np.ndarray) -> np.ndarray:
        """Footprints ``[..., len(Box)]`` of ego states ``[..., len(Ego)]``."""
        e = self.config.ego
        out = np.empty((*ego.shape[:-1], len(Box)))
        out[..., Box.X] = ego[..., Ego.X]
        out[..., Box.Y] = ego[..., Ego.Y]
        out[..., Box.YAW] = ego[..., Ego.YAW]
        out[..., Box.LENGTH] = e.length_m
        out[..., Box.WIDTH] = e.width_m
        return out

    def step(
        self,
        state: WorldState,
        acc: np.ndarray,
        steer: np.ndarray,
        validate: bool = True,
        backend: str | None = None,
        keep_substeps: bool = True,
    ) -> StepResult:
        """Advance every scene by one decision. Scenes already done stay as they are.

        Args:
            acc: ``[B]`` int :class:`Action` indices.
            steer: ``[B]`` rad within the steering bound.
            validate: check the action first (the planner's own calls skip it).
            backend: "numba" (compiled kernel) or "numpy" (the vectorised reference);
                default: :attr:`active_backend` (the simulator's, else the switch).
            keep_substeps: return the substep states (``ego_substeps``, ``exo_substeps``);
                the planner's many particle steps skip them (numba backend only).
        """
        cfg = self.config
        b = state.batch_size
        if validate:
            validate_action(acc, steer, b, cfg.ego.max_steer_rad)
        acc = np.asarray(acc, dtype=np.int64)
        steer = np.asarray(steer, dtype=np.float64)
        dt = cfg.timing.substep_dt_s
        accel = self._accel[acc]
        if resolve_backend(backend if backend is not None else self.backend) == "numba":
            return self._kernel_step(state, acc, accel, steer, keep_substeps)
        ego_k, exo_k, last, crash, near_miss, goal, off_road, impact, r_near, r_speed = (
            self._numpy_events(state, accel, steer)
        )
        rows = np.arange(b)
        active = ~state.done
        new = state.advance()
        new.ego[active] = ego_k[rows, last][active]
        new.exo[active] = exo_k[rows, :, last][active]
        new.time_s[active] = state.time_s[active] + (last[active] + 1) * dt
        terminated = (crash | off_road | goal) & active
        truncated = ~terminated & active & (new.time_s >= cfg.timing.timeout_s - 1e-9)
        new.done = state.done | terminated | truncated

        rw = cfg.reward
        v_max = cfg.ego.max_speed_mps
        near_cost = rw.crash_penalty(r_speed, v_max) if rw.near_miss_as_crash else 1.0
        components = {
            "goal": rw.goal * goal,
            "crash": -rw.crash * crash * rw.crash_penalty(impact, v_max),
            "near_miss": -rw.near_miss * (r_near & ~crash) * near_cost,
            "speed": rw.speed_term(new.ego[:, Ego.SPEED], v_max),
            "action_change": -self._reward_params.action_cost(acc),
            "off_road": -rw.off_road * off_road,
        }
        components = {k: np.where(active, v, 0.0).astype(np.float64) for k, v in components.items()}
        reward = sum(components.values())
        events = {
            "crash": crash & active,
            "near_miss": near_miss & active,
            "goal": goal & active,
            "timeout": truncated,
            "off_road": off_road & active,
        }
        return StepResult(new, reward, components, events, terminated, truncated, ego_k, exo_k)

    def _kernel_step(
        self,
        state: WorldState,
        acc: np.ndarray,
        accel: np.ndarray,
        steer: np.ndarray,
        keep_substeps: bool = True,
    ) -> StepResult:
        from envs._kernels import step_kernel

        b, n, x = state.exo.shape
        ns = self.config.timing.substeps
        rows = b if keep_substeps else 1
        ego_k = np.empty((rows, ns, len(Ego)))
        exo_k = np.empty((rows, n, ns, x))
        last = np.empty(b, np.int64)
        crash, near, goal, off, term, trunc, done = (np.empty(b, bool) for _ in range(7))
        impact, time_s, reward = np.empty(b), np.empty(b), np.empty(b)
        ego, exo = np.empty_like(state.ego), np.empty_like(state.exo)
        comps = np.empty((b, len(REWARD_NAMES)))
        step_kernel(
            state.ego, state.exo, state.obstacles, state.obstacle_present, state.roads,
            state.road_present, state.goal, state.done, accel, steer, self._kernel_params[0],
            ego_k, exo_k, last, crash, near, goal, off, impact,
            state.time_s, acc, self._kernel_params[1], ego, exo, time_s, done, term, trunc, comps,
        )  # fmt: skip
        new = replace(state, ego=ego, exo=exo, time_s=time_s, done=done)
        np.sum(comps, axis=1, out=reward)
        components = {name: comps[:, i] for i, name in enumerate(REWARD_NAMES)}
        events = {
            "crash": crash,
            "near_miss": near,
            "goal": goal,
            "timeout": trunc,
            "off_road": off,
        }
        if not keep_substeps:
            ego_k, exo_k = None, None
        return StepResult(new, reward, components, events, term, trunc, ego_k, exo_k)

    def _numpy_events(
        self, state: WorldState, accel: np.ndarray, steer: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        cfg = self.config
        b = state.batch_size
        ns, dt = cfg.timing.substeps, cfg.timing.substep_dt_s
        ego_k = bicycle_substeps(state.ego, accel, steer, dt, ns, cfg.ego)  # [B, S, E]
        s_start = np.concatenate([state.ego[:, None, Ego.S], ego_k[:, :-1, Ego.S]], axis=1)
        exo_k = exo_substeps(state.exo, s_start, dt, ns)  # [B, N, S, X]

        # Events at every substep.
        ebox = self.ego_boxes(ego_k)  # [B, S, 5]
        xbox = _exo_boxes(np.moveaxis(exo_k, 1, 2))  # [B, S, N, 5]
        present = np.moveaxis(exo_k[..., Exo.PRESENT] > 0.5, 1, 2)  # [B, S, N]
        hit_exo = boxes_overlap_pruned(ebox[:, :, None, :], xbox, present)
        hit_obs = boxes_overlap_pruned(
            ebox[:, :, None, :], state.obstacles[:, None], state.obstacle_present[:, None, :]
        )
        crash_k = hit_exo.any(-1) | hit_obs.any(-1)  # [B, S]
        ev, rw = cfg.events, cfg.reward
        grown = grown_boxes(ebox, ev.near_miss_front_m, ev.near_miss_back_m, ev.near_miss_side_m)
        near_k = boxes_overlap_pruned(grown[:, :, None, :], xbox, present).any(-1)
        # The reward's near-miss box (RewardConfig), above its minimum speed.
        r_box = grown_boxes(ebox, rw.near_miss_front_m, rw.near_miss_back_m, rw.near_miss_side_m)
        r_near_k = boxes_overlap_pruned(r_box[:, :, None, :], xbox, present).any(-1)
        r_near_k &= ego_k[..., Ego.SPEED] > rw.near_miss_min_speed_mps
        on_road = (
            points_in_boxes(ego_k[:, :, None, [Ego.X, Ego.Y]], state.roads[:, None])
            & state.road_present[:, None, :]
        )
        off_k = ~on_road.any(-1)
        goal_k = (
            np.hypot(
                ego_k[..., Ego.X] - state.goal[:, None, 0],
                ego_k[..., Ego.Y] - state.goal[:, None, 1],
            )
            <= ev.goal_radius_m
        )
        term_k = crash_k | off_k | goal_k
        any_term = term_k.any(axis=1)
        last = np.where(any_term, term_k.argmax(axis=1), ns - 1)  # last substep that runs
        ran = np.arange(ns)[None, :] <= last[:, None]  # [B, S]
        rows = np.arange(b)
        crash = crash_k[rows, last]
        off_road = off_k[rows, last] & ~crash
        goal = goal_k[rows, last] & ~crash & ~off_road
        near_miss = counted_near_miss(crash, (near_k & ran).any(axis=1))
        impact = ego_k[rows, last, Ego.SPEED]
        r_near_ran = r_near_k & ran
        r_near = r_near_ran.any(axis=1)
        r_speed = np.where(r_near, ego_k[rows, r_near_ran.argmax(axis=1), Ego.SPEED], 0.0)
        return ego_k, exo_k, last, crash, near_miss, goal, off_road, impact, r_near, r_speed

    # -- perception ----------------------------------------------------------------------
    def observe(self, state: WorldState) -> Observation:
        """Exo agents the ego sees: present, ahead of the sensor, within range, not hidden.

        Hidden by the rule of ``config.perception.visibility`` (REFERENCE.md 1):
        ``"cts2"``, the benchmark's: a pedestrian behind a parked car on its side of the road
        while it is laterally beyond the car's centre (the layout's ``occluder_planes``,
        looked up by ``state.layout_id``), nothing else; ``"geometric"``: the line of sight
        from the sensor to the agent's centre crosses a static obstacle or another car.
        :func:`hidden_pedestrian_zone` describes the same rules for the planners.
        """
        pc = self.config.perception
        ego = state.ego
        c, s = np.cos(ego[:, Ego.YAW]), np.sin(ego[:, Ego.YAW])
        sensor = ego[:, [Ego.X, Ego.Y]] + pc.sensor_offset_m * np.stack([c, s], axis=1)
        pos = state.exo[..., [Exo.X, Exo.Y]]  # [B, N, 2]
        rel = pos - sensor[:, None, :]
        ahead = rel[..., 0] * c[:, None] + rel[..., 1] * s[:, None] > 0.0
        near = np.hypot(rel[..., 0], rel[..., 1]) <= pc.range_m
        present = state.exo[..., Exo.PRESENT] > 0.5
        if pc.visibility == "cts2":
            hidden = _cts2_hidden(state, pos)
        else:
            hidden = _line_of_sight_blocked(state, sensor, pos, present)
        visible = present & ahead & near & ~hidden
        kind = np.where(visible, state.exo[..., Exo.KIND], -1).astype(np.int64)
        size = np.where(visible[..., None], state.exo[..., [Exo.LENGTH, Exo.WIDTH]], 0.0)
        return Observation(
            visible=visible,
            exo_pos=np.where(visible[..., None], pos, 0.0),
            exo_kind=kind,
            exo_size=size,
        )


@dataclass(frozen=True)
class HiddenZone:
    """Where the visibility rule in force can hide a pedestrian in one scenario family.

    The contract with the planners' hidden-pedestrian prior: :meth:`hides` is exactly the
    occlusion part of :meth:`Simulator.observe` for a pedestrian (the range and "ahead"
    tests come on top).

    Attributes:
        family: the scenario family.
        rule: the ``PerceptionConfig.visibility`` in force.
        planes: ``[Z, 3]`` ``(n_x, n_y, c)`` world frame. Under ``"cts2"``: a pedestrian at
            ``p`` is hidden, at every distance and from every ego position, iff
            ``n . p >= c`` for some row: behind a parked car on the pedestrian's side of the
            road, laterally beyond the car's centre (S3, S7, S8: one row each); no rows,
            so nowhere hidden, in the other families (S9's corner building does not
            hide). Empty under ``"geometric"``.
        lateral_threshold_m: ``[Z]`` the rows in the route frame: the parked car's lateral
            position (negative = left of the ego lane centre); hidden iff
            ``sign(t) * lateral >= |t|``. ``along_m``: ``[Z]`` the car's position along
            the route (for information; the rule does not depend on it).
        occluders: ``[M, len(Box)]`` under ``"geometric"``: the static obstacles (parked cars,
            the S9 building) that block a line of sight; empty under ``"cts2"``. The
            incoming car (S1C) also blocks, as a moving occluder not listed here.
    """

    family: str
    rule: Visibility
    planes: np.ndarray
    lateral_threshold_m: np.ndarray
    along_m: np.ndarray
    occluders: np.ndarray

    @property
    def empty(self) -> bool:
        """No pedestrian can ever be hidden in this family under this rule."""
        return len(self.planes) == 0 and len(self.occluders) == 0

    def hides(self, points: np.ndarray, sensor_xy: np.ndarray | None = None) -> np.ndarray:
        """Whether a pedestrian at ``points [..., 2]`` m is hidden: under ``"cts2"`` from any
        ego position; under ``"geometric"`` from the sensor at ``sensor_xy [..., 2]`` m
        (broadcast against ``points``; required there) by the static occluders."""
        points = np.asarray(points, dtype=np.float64)
        if self.rule == "cts2":
            return _in_planes(points, self.planes)
        if sensor_xy is None:
            raise ValueError("HiddenZone.hides: the geometric rule needs sensor_xy")
        sensor = np.broadcast_to(np.asarray(sensor_xy, dtype=np.float64), points.shape)
        if len(self.occluders) == 0:
            return np.zeros(points.shape[:-1], bool)
        return segments_hit_boxes(sensor[..., None, :], points[..., None, :], self.occluders).any(
            -1
        )


def hidden_pedestrian_zone(family: str, config: SimConfig = DEFAULT_CONFIG) -> HiddenZone:
    """Where ``config.perception.visibility`` can hide a pedestrian in ``family`` (see
    :class:`HiddenZone`): under ``"cts2"`` only behind a parked car on the pedestrian's
    side, laterally beyond the car (S3, S7, S8), nowhere else; under ``"geometric"``
    wherever the line of sight from the sensor is blocked by an obstacle or another car."""
    lay = layout(family)
    rule = config.perception.visibility
    if rule == "cts2":
        return HiddenZone(
            family, rule, lay.occluder_planes, lay.occluder_lateral_m, lay.occluder_along_m,
            np.zeros((0, len(Box))),
        )  # fmt: skip
    return HiddenZone(family, rule, np.zeros((0, 3)), np.zeros(0), np.zeros(0), lay.obstacles)


def _in_planes(points: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """``[...]`` whether ``points [..., 2]`` lie in one of the half-planes ``[..., Z, 3]``
    (``n . p >= c``; ``planes`` broadcast against ``points[..., None, :]``)."""
    if planes.shape[-2] == 0:
        return np.zeros(np.broadcast_shapes(points.shape[:-1], planes.shape[:-2]), bool)
    side = points[..., None, 0] * planes[..., 0] + points[..., None, 1] * planes[..., 1]
    return (side >= planes[..., 2]).any(-1)


def _cts2_hidden(state: WorldState, pos: np.ndarray) -> np.ndarray:
    """``[B, N]`` the benchmark's occlusion rule: pedestrians inside their scene layout's
    occluder half-planes."""
    planes = _occluder_plane_table()[state.layout_id]  # [B or 1, Z, 3]
    is_ped = state.exo[..., Exo.KIND] == AgentKind.PEDESTRIAN
    return is_ped & _in_planes(pos, planes[:, None])


def _line_of_sight_blocked(
    state: WorldState, sensor: np.ndarray, pos: np.ndarray, present: np.ndarray
) -> np.ndarray:
    """``[B, N]`` the geometric rule: the sensor-to-agent segment crosses a static obstacle
    or another present car (never the agent itself)."""
    blocked_obs = (
        segments_hit_boxes(sensor[:, None, None, :], pos[:, :, None, :], state.obstacles[:, None])
        & state.obstacle_present[:, None, :]
    ).any(-1)
    n = pos.shape[1]
    is_car = present & (state.exo[..., Exo.KIND] == AgentKind.CAR)
    cars = _exo_boxes(state.exo)
    blocked_car = (
        segments_hit_boxes(sensor[:, None, None, :], pos[:, :, None, :], cars[:, None])
        & is_car[:, None, :]
        & ~np.eye(n, dtype=bool)[None]
    ).any(-1)
    return blocked_obs | blocked_car


@cache
def _occluder_plane_table() -> np.ndarray:
    """``[L, Z, 3]`` every layout's occluder half-planes (by ``LAYOUT_IDS``), padded with
    rows no point lies in."""
    lays = [layout(name) for name in FAMILIES]
    z = max(1, max(len(lay.occluder_planes) for lay in lays))
    table = np.zeros((len(lays), z, 3))
    table[..., 2] = np.inf
    for i, lay in enumerate(lays):
        table[i, : len(lay.occluder_planes)] = lay.occluder_planes
    table.setflags(write=False)
    return table


@cache
def _max_roads_and_route() -> tuple[int, int]:
    lays = [layout(name) for name in FAMILIES]
    return max(len(lay.roads) for lay in lays), max(len(lay.route) for lay in lays)


def _exo_boxes(exo: np.ndarray) -> np.ndarray:
    """Boxes ``[..., len(Box)]`` of exo states ``[..., len(Exo)]``."""
    return exo[..., [Exo.X, Exo.Y, Exo.YAW, Exo.LENGTH, Exo.WIDTH]]
