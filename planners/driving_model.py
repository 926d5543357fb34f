"""The driving POMDP of IS-DESPOT* (paper Sec. II; REFERENCE.md sections 2 and 3).

:class:`DrivingModel` implements :class:`planners.model.DespotModel` for the CTS2 scenes.
A scenario is one full world hypothesis packed into a float row ``[C]`` (see
:class:`StateLayout`): the ego state, every exo slot's ``envs.state.Exo`` columns, each
pedestrian's goal heading, and the clock. Static parts (parked cars, roads, goal) are
shared by all scenarios and kept in the model.

Transition: :meth:`DrivingModel.step_numpy` unpacks the n rows into an ``envs.WorldState``
and calls ``envs.Simulator.step`` with ``B = n`` (one source of truth for kinematics,
collisions and rewards, DESIGN.md), the ego steering by pure pursuit along the current
planned path; :meth:`DrivingModel.step` does the same in one compiled kernel
(``planners._kernels.model_step_kernel``) that calls the simulator's own kernel. A
pedestrian's intention is expressed with the simulator's exo phases: a walking hypothesis
is phase CROSS along its heading, "stop" is phase DONE, a hidden pedestrian behind an
occluder waits in phase PRE until the ego is within its crossing distance. Model noise
(all from the search's per-scenario uniforms):

* the commanded speed change fails (the ego keeps its speed) with probability 0.05;
* a walking pedestrian's heading each step is its goal heading plus N(0, s), s = 0.05 pi.

IS-DESPOT proposals (Luo et al. 2018; REFERENCE.md section 3), returned as
``StepBatch.importance`` = p/q:

* within 3.5 m of the car, the pedestrian's heading is drawn around the goal heading biased
  toward the car by at most 7 pi / 64, weight N(theta; goal, s) / N(theta; biased, s);
* the failed speed change is proposed with probability 0.2 instead of 0.05.

Observation keys: ego speed in 1.389 m/s bins and pedestrian x/y in 1 m bins, hashed to
int64 (REFERENCE.md section 2).

Bounds (hand-made, IS-DESPOTp): :meth:`DrivingModel.lower_tr` is L_tr, the crash penalty
discounted by the steps to the first collision of an ego and a pedestrian moving towards
each other (constant velocities), else the value of keeping the speed to the goal;
:meth:`DrivingModel.upper_heuristic` is the discounted goal reward at the minimum number of
steps to the goal. Both are per-scenario local values averaged with the scenario weights,
so every term has the same scale (REFERENCE.md section 8). :meth:`default_actions` is the
reference's rollout policy, and :meth:`rollout_lower` its simulated value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from envs.actions import NUM_ACTIONS, Action
from envs.config import SimConfig
from envs.control import PurePursuitConfig, pure_pursuit
from envs.scenarios import FAR_SIDEWALK_LATERAL_M, LAYOUT_IDS, PEDESTRIAN_SIZE_M, layout
from envs.sim import Simulator
from envs.state import AgentKind, Ego, Exo, Phase, WorldState
from planners.belief import IntentionBelief, OccludedSpots, occluded_spots
from planners.model import BoundQuery, ScenarioBatch, StepBatch

__all__ = [
    "DrivingModel",
    "DrivingModelConfig",
    "DrivingWorld",
    "StateLayout",
    "obs_keys",
    "route_progress",
]

_U64_MIX = np.uint64(0x9E3779B97F4A7C15)


@dataclass(frozen=True)
class DrivingModelConfig:
    """Noise, proposals, observation bins and bound parameters of the driving POMDP.

    Attributes:
        speed_fail_prob: p, the model's chance that a commanded speed change fails.
        speed_fail_proposal: q, the proposal's chance of a failed speed change (IS-DESPOT).
        heading_noise_rad: s, standard deviation of a walking pedestrian's heading per step.
        proposal_radius_m: the heading proposal applies to pedestrians this close to the car.
        proposal_max_bias_rad: largest bias of the proposal towards the car.
        use_proposals: sample from q and return p/q (IS-DESPOT); False samples from p.
        speed_bin_mps: observation bin of the ego speed.
        position_bin_m: observation bin of the pedestrian positions.
        walk_distance_m: how far a walking hypothesis walks (longer than any scene).
        ltr_horizon_s: look-ahead of L_tr's collision test.
        discount: gamma of the bounds (the search's discount).
    """

    speed_fail_prob: float = 0.05
    speed_fail_proposal: float = 0.2
    heading_noise_rad: float = 0.05 * math.pi
    proposal_radius_m: float = 3.5
    proposal_max_bias_rad: float = 7.0 * math.pi / 64.0
    use_proposals: bool = True
    speed_bin_mps: float = 1.389
    position_bin_m: float = 1.0
    walk_distance_m: float = 200.0
    ltr_horizon_s: float = 10.0
    discount: float = 0.98

    def __post_init__(self) -> None:
        if not 0.0 <= self.speed_fail_prob < 1.0 or not 0.0 < self.speed_fail_proposal < 1.0:
            raise ValueError("speed failure probabilities must lie in [0, 1)")
        if self.use_proposals and self.speed_fail_prob > 0 and self.speed_fail_proposal <= 0:
            raise ValueError("the proposal must cover the model's support")


@dataclass(frozen=True)
class StateLayout:
    """Column offsets of a packed scenario row ``[C]`` for ``num_exo`` exo slots.

    ``[ego (len(Ego)) | exo (num_exo * len(Exo)) | goal heading (num_exo) | time_s (1)]``
    """

    num_exo: int

    @property
    def ego(self) -> slice:
        return slice(0, len(Ego))

    @property
    def exo(self) -> slice:
        return slice(len(Ego), len(Ego) + self.num_exo * len(Exo))

    @property
    def goal_heading(self) -> slice:
        s = self.exo.stop
        return slice(s, s + self.num_exo)

    @property
    def time(self) -> int:
        return self.goal_heading.stop

    @property
    def width(self) -> int:
        return self.time + 1

    def exo_view(self, states: np.ndarray) -> np.ndarray:
        """``[n, N, len(Exo)]`` view of the exo columns."""
        return states[:, self.exo].reshape(states.shape[0], self.num_exo, len(Exo))


@dataclass(frozen=True)
class DrivingWorld:
    """What every scenario of one decision shares (static scene, path, clock at the root).

    Attributes:
        ego: ``[len(Ego)]`` ego state at the root.
        time_s: episode time at the root.
        obstacles: ``[M, 5]`` static occluding obstacles; obstacle_present ``[M]``.
        roads: ``[R, 5]`` drivable rectangles; road_present ``[R]``.
        goal: ``[2]`` m.
        path_xy: ``[P, 2]`` m path the ego steers along (hybrid A* or the route).
        remaining_m: route distance from the ego to the goal at the root.
        layout_id: index of the family in ``envs.FAMILIES``.
        route: ``[Q, 2]`` route, route_yaw ``[Q]`` (for the hidden-pedestrian spots).
    """

    ego: np.ndarray
    time_s: float
    obstacles: np.ndarray
    obstacle_present: np.ndarray
    roads: np.ndarray
    road_present: np.ndarray
    goal: np.ndarray
    path_xy: np.ndarray
    remaining_m: float
    layout_id: int
    route: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))
    route_yaw: np.ndarray = field(default_factory=lambda: np.zeros(1))

    @staticmethod
    def from_layout(
        family: str, ego: np.ndarray, time_s: float, path_xy: np.ndarray | None = None
    ) -> DrivingWorld:
        """The shared world of family ``family`` with the ego at ``ego`` (path: the route)."""
        lay = layout(family)
        obs = lay.obstacles
        roads = lay.roads
        ego = np.asarray(ego, dtype=np.float64).reshape(len(Ego))
        return DrivingWorld(
            ego=ego.copy(),
            time_s=float(time_s),
            obstacles=obs.copy(),
            obstacle_present=np.ones(len(obs), bool),
            roads=roads.copy(),
            road_present=np.ones(len(roads), bool),
            goal=lay.goal.copy(),
            path_xy=np.asarray(lay.route if path_xy is None else path_xy, dtype=np.float64),
            remaining_m=route_progress(lay.route, ego[[Ego.X, Ego.Y]])[1],
            layout_id=LAYOUT_IDS[family],
            route=lay.route,
            route_yaw=lay.route_yaw,
        )


def route_progress(route: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """``(along, remaining)`` m: arc length of the route point nearest ``xy`` and what is left."""
    seg = np.hypot(*np.diff(route, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    i = int(np.argmin(np.hypot(route[:, 0] - xy[0], route[:, 1] - xy[1])))
    return float(arc[i]), float(arc[-1] - arc[i])


def obs_keys(
    ego_speed: np.ndarray,
    exo_xy: np.ndarray,
    exo_present: np.ndarray,
    speed_bin_mps: float = 1.389,
    position_bin_m: float = 1.0,
) -> np.ndarray:
    """Observation keys ``[n]`` int64: hash of the binned ego speed and exo positions.

    Args:
        ego_speed: ``[n]`` m/s.
        exo_xy: ``[n, N, 2]`` m.
        exo_present: ``[n, N]`` bool; absent slots hash to a fixed value.
    Runs the compiled twin (``planners._kernels``); :func:`obs_keys_numpy` is the reference.
    """
    from planners._kernels import obs_keys_kernel

    return obs_keys_kernel(
        np.ascontiguousarray(ego_speed, dtype=np.float64),
        np.ascontiguousarray(exo_xy, dtype=np.float64),
        np.ascontiguousarray(exo_present, dtype=np.bool_),
        speed_bin_mps,
        position_bin_m,
    )


def obs_keys_numpy(
    ego_speed: np.ndarray,
    exo_xy: np.ndarray,
    exo_present: np.ndarray,
    speed_bin_mps: float = 1.389,
    position_bin_m: float = 1.0,
) -> np.ndarray:
    """The vectorised reference of :func:`obs_keys`."""
    bins = [np.floor(ego_speed / speed_bin_mps).astype(np.int64)]
    cells = np.floor(exo_xy / position_bin_m).astype(np.int64)
    absent = np.iinfo(np.int64).min // 2
    cells = np.where(exo_present[..., None], cells, absent)
    bins.extend(cells.reshape(cells.shape[0], -1).T)
    h = np.zeros(ego_speed.shape[0], dtype=np.uint64)
    with np.errstate(over="ignore"):
        for b in bins:  # a loop over the few key fields, vectorised over scenarios
            h = (h ^ b.astype(np.uint64)) * _U64_MIX
            h ^= h >> np.uint64(29)
    return h.view(np.int64)


def _normal_from_uniforms(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Standard normals by Box-Muller from uniforms in [0, 1)."""
    r = np.sqrt(-2.0 * np.log1p(-u1))  # 1 - u1 in (0, 1]: the log is finite
    return r * np.cos(2.0 * math.pi * u2)


class DrivingModel:
    """The CTS2 driving POMDP over K sampled world hypotheses (see the module docstring).

    Args:
        world: the shared part of this decision's scenarios.
        belief: intention belief of the observed pedestrians (None: no pedestrians).
        config: noise, proposal and bound parameters.
        sim: the simulator whose ``step`` is the transition (shares its config).
        hidden: occluded spots for hypothetical hidden pedestrians; None computes them
            from the world (pass an empty :class:`OccludedSpots` to switch them off).
    """

    def __init__(
        self,
        world: DrivingWorld,
        belief: IntentionBelief | None = None,
        config: DrivingModelConfig | None = None,
        sim: Simulator | None = None,
        hidden: OccludedSpots | None = None,
    ) -> None:
        self.world = world
        self.belief = belief
        self.config = config or DrivingModelConfig()
        self.sim = sim or Simulator()
        cfg: SimConfig = self.sim.config
        self.sim_config = cfg
        self.layout = StateLayout(cfg.max_exo)
        self.steps_taken = 0
        if hidden is None:
            present = world.obstacles[np.asarray(world.obstacle_present, bool)]
            yaw = float(world.ego[Ego.YAW])
            off = cfg.perception.sensor_offset_m
            sensor = world.ego[[Ego.X, Ego.Y]] + off * np.array([math.cos(yaw), math.sin(yaw)])
            bcfg = belief.config if belief is not None else None
            hidden = occluded_spots(sensor, yaw, present, world.route, world.route_yaw, bcfg)
        self.hidden = hidden
        rw, v_max = cfg.reward, cfg.ego.max_speed_mps
        worst_crash = rw.crash * (rw.crash_base + (rw.crash_offset + 1.0) ** rw.crash_exponent)
        worst_step = rw.action_change + rw.speed + rw.near_miss
        self._fallback = -(worst_crash + rw.off_road) - worst_step / (1.0 - self.config.discount)
        self._v_max = v_max
        self._mparams_for: DrivingModelConfig | None = None
        self._mparams = np.zeros(0)
        self._static_for: DrivingWorld | None = None
        self._bparams_for: tuple[DrivingModelConfig, DrivingWorld] | None = None
        self._bparams = np.zeros(0)
        self._static_arrays: tuple[np.ndarray, ...] = ()

    # ------------------------------------------------------------------ protocol
    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    @property
    def num_random(self) -> int:
        # One for the speed-change failure, two (Box-Muller) per exo slot's heading noise.
        return 1 + 2 * self.layout.num_exo

    @property
    def fallback_lower(self) -> float:
        return float(self._fallback)

    def pack(self, world_state: WorldState, goal_heading: np.ndarray | None = None) -> np.ndarray:
        """Packed rows ``[B, C]`` of a simulator state (goal heading: the exo's current one)."""
        lay = self.layout
        b = world_state.batch_size
        out = np.zeros((b, lay.width))
        out[:, lay.ego] = world_state.ego
        out[:, lay.exo] = world_state.exo.reshape(b, -1)
        if goal_heading is None:
            ex = world_state.exo
            goal_heading = np.arctan2(ex[..., Exo.CROSS_DY], ex[..., Exo.CROSS_DX])
        out[:, lay.goal_heading] = goal_heading
        out[:, lay.time] = world_state.time_s
        return out

    def unpack(self, states: np.ndarray) -> WorldState:
        """The simulator state ``[n]`` of packed rows; the static parts are the world's,
        shared with batch dimension 1 (``WorldState`` allows it, the kernels broadcast)."""
        w, lay = self.world, self.layout
        n = states.shape[0]
        return WorldState(
            ego=states[:, lay.ego].copy(),
            exo=lay.exo_view(states).copy(),
            obstacles=w.obstacles[None],
            obstacle_present=w.obstacle_present[None],
            roads=w.roads[None],
            road_present=w.road_present[None],
            goal=w.goal[None],
            route=w.goal[None, None],  # the step never reads the route
            time_s=states[:, lay.time].copy(),
            done=np.zeros(n, dtype=bool),
            layout_id=np.full(n, w.layout_id, dtype=np.int64),
        )

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        """K world hypotheses: the ego's state, each tracked pedestrian with a sampled
        intention and speed, and possibly a hidden pedestrian behind an occluder."""
        k = int(num_scenarios)
        lay = self.layout
        w = self.world
        states = np.zeros((k, lay.width))
        states[:, lay.ego] = w.ego
        states[:, lay.time] = w.time_s
        exo = np.zeros((k, lay.num_exo, len(Exo)))
        heading = np.zeros((k, lay.num_exo))
        used = np.zeros(lay.num_exo, dtype=bool)
        if self.belief is not None:
            b = self.belief
            active = b.active_slots()[: lay.num_exo]
            _, hd, speed = b.sample(k, rng)
            since = b.time_since_seen_s()
            for j in np.flatnonzero(active):  # loop over the few slots; rows are vectorised
                walking = np.isfinite(hd[:, j])
                h = np.nan_to_num(hd[:, j])
                d = np.stack([np.cos(h), np.sin(h)], axis=1)
                # An agent out of sight for a while has walked on along its hypothesis.
                pos = b.last_pos[j] + d * (speed[:, j] * since[j])[:, None]
                exo[:, j] = _pedestrian_rows(pos, d, speed[:, j], walking, self.config)
                heading[:, j] = h
                used[j] = True
        free = np.flatnonzero(~used)
        if free.size and self.hidden.count and self.belief is not None:
            j = int(free[0])
            rows, hd_hidden, has = self._hidden_rows(k, rng)
            exo[has, j] = rows[has]
            heading[has, j] = hd_hidden[has]
        states[:, lay.exo] = exo.reshape(k, -1)
        states[:, lay.goal_heading] = heading
        return ScenarioBatch(states=states, weights=np.ones(k))

    def _hidden_rows(
        self, k: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows ``[k, len(Exo)]`` of hidden pedestrians, their headings and which exist."""
        assert self.belief is not None
        bc = self.belief.config
        spots = self.hidden
        has = rng.random(k) < bc.hidden_prob
        pick = rng.integers(0, spots.count, size=k)
        speed = rng.uniform(*bc.hidden_speed_mps, size=k)
        trigger = rng.uniform(*bc.hidden_trigger_m, size=k)
        rows = np.zeros((k, len(Exo)))
        rows[:, [Exo.X, Exo.Y]] = spots.positions[pick]
        d = spots.walk_dirs[pick]
        rows[:, Exo.YAW] = np.arctan2(d[:, 1], d[:, 0])
        rows[:, Exo.LENGTH] = rows[:, Exo.WIDTH] = PEDESTRIAN_SIZE_M
        rows[:, Exo.KIND] = AgentKind.PEDESTRIAN
        rows[:, Exo.PRESENT] = 1.0
        rows[:, Exo.PHASE] = Phase.PRE
        rows[:, Exo.ALONG] = self.world.ego[Ego.S] + spots.ahead_m[pick]
        rows[:, Exo.TRIGGER_GAP] = trigger
        rows[:, [Exo.CROSS_DX, Exo.CROSS_DY]] = d
        rows[:, Exo.CROSS_SPEED] = speed
        rows[:, Exo.CROSS_LEFT] = spots.lateral_m[pick] + FAR_SIDEWALK_LATERAL_M
        return rows, rows[:, Exo.YAW].copy(), has

    def _step_params(self) -> np.ndarray:
        """The transition kernel's ``mparams`` of the current config (``_kernels.MP_*``)."""
        if self._mparams_for is self.config:
            return self._mparams
        from planners import _kernels as k

        cfg, ec = self.config, self.sim_config.ego
        pp = PurePursuitConfig()
        p_fail = cfg.speed_fail_prob
        q_fail = cfg.speed_fail_proposal if cfg.use_proposals else p_fail
        mp = np.zeros(k.NUM_MPARAMS)
        mp[k.MP_SPEED_RATIO] = float(cfg.use_proposals and p_fail != q_fail)
        mp[k.MP_Q_FAIL] = q_fail
        mp[k.MP_W_FAIL] = p_fail / q_fail if q_fail > 0 else 1.0
        mp[k.MP_W_OK] = (1.0 - p_fail) / (1.0 - q_fail)
        mp[k.MP_HEADING_NOISE] = cfg.heading_noise_rad
        mp[k.MP_USE_PROPOSALS] = float(cfg.use_proposals)
        mp[k.MP_RADIUS] = cfg.proposal_radius_m
        mp[k.MP_MAX_BIAS] = cfg.proposal_max_bias_rad
        mp[k.MP_ACTION_CHANGE] = self.sim_config.reward.action_change
        mp[k.MP_SPEED_BIN] = cfg.speed_bin_mps
        mp[k.MP_POSITION_BIN] = cfg.position_bin_m
        mp[k.MP_REAR_TO_CG] = ec.rear_to_cg_m
        mp[k.MP_WHEELBASE] = ec.wheelbase_m
        mp[k.MP_MAX_STEER] = ec.max_steer_rad
        mp[k.MP_MIN_LOOKAHEAD] = pp.min_lookahead_m
        mp[k.MP_LOOKAHEAD_PER_MPS] = pp.lookahead_per_mps
        mp[k.MP_MAINTAIN] = int(Action.MAINTAIN)
        self._mparams, self._mparams_for = mp, self.config
        return mp

    def _static(self) -> tuple[np.ndarray, ...]:
        """The world's static arrays with batch dimension 1 and the path ``[1, P, 2]``."""
        w = self.world
        if self._static_for is not w:
            self._static_arrays = tuple(
                np.ascontiguousarray(a[None], dtype=dt)
                for a, dt in (
                    (w.path_xy, np.float64),
                    (w.obstacles, np.float64),
                    (w.obstacle_present, np.bool_),
                    (w.roads, np.float64),
                    (w.road_present, np.bool_),
                    (w.goal, np.float64),
                )
            )
            self._static_for = w
        return self._static_arrays

    def step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        """One decision for n scenarios (see the module docstring for noise and proposals).

        Runs the compiled twin (``planners._kernels.model_step_kernel``, which calls the
        simulator's own kernel); :meth:`step_numpy` is the reference. A simulator with the
        numpy backend takes the reference path.
        """
        if self.sim.backend != "numba":
            return self.step_numpy(states, actions, uniforms, depth)
        from planners._kernels import model_step_kernel

        sim = self.sim
        path, obstacles, obstacle_present, roads, road_present, goal = self._static()
        nxt, reward, terminal, keys, ratio = model_step_kernel(
            np.ascontiguousarray(states, dtype=np.float64),
            np.ascontiguousarray(actions, dtype=np.int64),
            np.ascontiguousarray(uniforms, dtype=np.float64),
            self.layout.num_exo, self._step_params(), sim._accel, path, obstacles,
            obstacle_present, roads, road_present, goal, sim._params, sim._rparams,
        )  # fmt: skip
        self.steps_taken += states.shape[0]
        return StepBatch(
            next_states=nxt, rewards=reward, terminal=terminal, obs_keys=keys, importance=ratio
        )

    def step_numpy(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        """The numpy reference of :meth:`step`: unpacks the rows and calls
        ``Simulator.step`` (see the module docstring for noise and proposals)."""
        cfg = self.config
        lay = self.layout
        n = states.shape[0]
        actions = np.asarray(actions, dtype=np.int64)
        ratio = np.ones(n)

        # Speed-change failure: sampled from q (proposal) or p, weighted p/q.
        p_fail = cfg.speed_fail_prob
        q_fail = cfg.speed_fail_proposal if cfg.use_proposals else p_fail
        changes = actions != Action.MAINTAIN
        failed = changes & (uniforms[:, 0] < q_fail)
        if cfg.use_proposals and p_fail != q_fail:
            ratio = np.where(
                changes, np.where(failed, p_fail / q_fail, (1.0 - p_fail) / (1.0 - q_fail)), 1.0
            )
        executed = np.where(failed, int(Action.MAINTAIN), actions)

        world = self.unpack(states)
        exo = world.exo
        ratio = ratio * self._walk_headings(world.ego, exo, states[:, lay.goal_heading], uniforms)

        steer = self._steer(world.ego)
        res = self.sim.step(world, executed, steer, validate=False, keep_substeps=False)
        # The action cost is paid for the command, also when the change fails.
        rw = self.sim_config.reward
        reward = (
            res.reward
            - res.components["action_change"]
            - rw.action_change * changes.astype(np.float64)
        )
        terminal = res.terminated | res.truncated
        nxt = states.copy()
        nxt[:, lay.ego] = res.state.ego
        nxt[:, lay.exo] = res.state.exo.reshape(n, -1)
        nxt[:, lay.time] = res.state.time_s
        new_exo = res.state.exo
        keys = obs_keys(
            res.state.ego[:, Ego.SPEED],
            new_exo[..., [Exo.X, Exo.Y]],
            new_exo[..., Exo.PRESENT] > 0.5,
            cfg.speed_bin_mps,
            cfg.position_bin_m,
        )
        self.steps_taken += n
        return StepBatch(
            next_states=nxt, rewards=reward, terminal=terminal, obs_keys=keys, importance=ratio
        )

    def _steer(self, ego: np.ndarray) -> np.ndarray:
        """Pure-pursuit steering ``[n]`` along the planned path, computed once per distinct
        ego state: the scenarios of a node mostly share the ego's state, and pure pursuit
        over a long path is the dearest part of a step otherwise."""
        if ego.shape[0] == 0:
            return np.zeros(0)
        pose = np.ascontiguousarray(ego)
        if (pose == pose[0]).all():
            one = pure_pursuit(pose[:1], self.world.path_xy, self.sim_config.ego)
            return np.repeat(one, ego.shape[0])
        rows = pose.view(np.dtype((np.void, pose.dtype.itemsize * pose.shape[1]))).ravel()
        _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
        uniq = pure_pursuit(pose[first], self.world.path_xy, self.sim_config.ego)
        return uniq[inverse.ravel()]

    def _walk_headings(
        self, ego: np.ndarray, exo: np.ndarray, goal_heading: np.ndarray, uniforms: np.ndarray
    ) -> np.ndarray:
        """Draw this step's heading of every walking pedestrian into ``exo`` (in place).

        Returns the ``[n]`` product of the heading proposals' p/q factors.
        """
        cfg = self.config
        s = cfg.heading_noise_rad
        walking = (exo[..., Exo.PRESENT] > 0.5) & (exo[..., Exo.PHASE] == Phase.CROSS)
        if s <= 0.0 or not walking.any():
            return np.ones(exo.shape[0])
        nn = exo.shape[1]
        z = _normal_from_uniforms(uniforms[:, 1 : 1 + nn], uniforms[:, 1 + nn : 1 + 2 * nn])
        mean = goal_heading.copy()
        biased = np.zeros_like(walking)
        if cfg.use_proposals:
            rel = ego[:, None, [Ego.X, Ego.Y]] - exo[..., [Exo.X, Exo.Y]]
            near = walking & (np.hypot(rel[..., 0], rel[..., 1]) < cfg.proposal_radius_m)
            to_car = np.arctan2(rel[..., 1], rel[..., 0])
            bias = np.clip(
                _wrap(to_car - goal_heading), -cfg.proposal_max_bias_rad, cfg.proposal_max_bias_rad
            )
            mean = np.where(near, goal_heading + bias, goal_heading)
            biased = near
        theta = mean + s * z
        # log N(theta; goal, s) - log N(theta; mean, s); 1 where not biased.
        log_w = (-0.5 * ((theta - goal_heading) / s) ** 2) + 0.5 * z**2
        ratio = np.exp(np.where(biased, log_w, 0.0)).prod(axis=1)
        exo[..., Exo.CROSS_DX] = np.where(walking, np.cos(theta), exo[..., Exo.CROSS_DX])
        exo[..., Exo.CROSS_DY] = np.where(walking, np.sin(theta), exo[..., Exo.CROSS_DY])
        return ratio

    # ------------------------------------------------------------------ bounds
    def _remaining(self, ego: np.ndarray) -> np.ndarray:
        """``[n]`` m of route left, from the root's value and the distance driven since."""
        return np.maximum(self.world.remaining_m - (ego[:, Ego.S] - self.world.ego[Ego.S]), 0.0)

    def _steps_left(self, time_s: np.ndarray) -> np.ndarray:
        t = self.sim_config.timing
        return np.maximum(np.ceil((t.timeout_s - time_s) / t.decision_dt_s - 1e-9), 0.0)

    def _bound_params(self) -> np.ndarray:
        """The bound kernels' ``bparams`` of the current config (``_kernels.BP_*``)."""
        key = self._bparams_for
        if key is not None and key[0] is self.config and key[1] is self.world:
            return self._bparams
        from planners import _kernels as k

        cfg, sc = self.config, self.sim_config
        rw = sc.reward
        bp = np.zeros(k.NUM_BPARAMS)
        bp[k.BP_DISCOUNT] = cfg.discount
        bp[k.BP_DECISION_DT] = sc.timing.decision_dt_s
        bp[k.BP_TIMEOUT] = sc.timing.timeout_s
        bp[k.BP_V_MAX] = self._v_max
        bp[k.BP_ROOT_REMAINING] = self.world.remaining_m
        bp[k.BP_ROOT_S] = self.world.ego[Ego.S]
        bp[k.BP_GOAL_RADIUS] = sc.events.goal_radius_m
        bp[k.BP_GOAL] = rw.goal
        bp[k.BP_SPEED] = rw.speed
        bp[k.BP_CRASH] = rw.crash
        bp[k.BP_CRASH_BASE] = rw.crash_base
        bp[k.BP_CRASH_OFFSET] = rw.crash_offset
        bp[k.BP_CRASH_EXPONENT] = rw.crash_exponent
        bp[k.BP_EGO_LENGTH] = sc.ego.length_m
        bp[k.BP_EGO_WIDTH] = sc.ego.width_m
        bp[k.BP_LTR_HORIZON] = cfg.ltr_horizon_s
        bp[k.BP_ACCEL] = sc.ego.accel_mps2[int(Action.ACCELERATE)]
        self._bparams, self._bparams_for = bp, (self.config, self.world)
        return bp

    def lower_tr_states(self, states: np.ndarray) -> np.ndarray:
        """L_tr of each scenario ``[n]`` (local value, see the module docstring).

        With constant velocities (ego along its heading at its speed, pedestrians at their
        current velocity), the first collision of an ego and a pedestrian that move towards
        each other happens at decision k_c; the value is then the speed terms of the k_c - 1
        steps before plus gamma**(k_c - 1) times the crash penalty at the current speed.
        Without a collision the ego keeps its speed to the goal: the speed terms until then
        plus the discounted goal reward, if it gets there before the timeout.
        Runs the compiled twin (``planners._kernels.lower_tr_kernel``);
        :meth:`lower_tr_states_numpy` is the reference.
        """
        from planners._kernels import lower_tr_kernel

        return lower_tr_kernel(
            np.ascontiguousarray(states, dtype=np.float64), self.layout.num_exo,
            self._bound_params(),
        )  # fmt: skip

    def lower_tr_states_numpy(self, states: np.ndarray) -> np.ndarray:
        """The vectorised reference of :meth:`lower_tr_states`."""
        cfg, sc = self.config, self.sim_config
        lay = self.layout
        gamma = cfg.discount
        dt = sc.timing.decision_dt_s
        rw = sc.reward
        ego = states[:, lay.ego]
        exo = lay.exo_view(states)
        v = ego[:, Ego.SPEED]
        steps_left = self._steps_left(states[:, lay.time])
        k_col = self._collision_step(ego, exo)
        remaining = np.maximum(self._remaining(ego) - sc.events.goal_radius_m, 0.0)
        with np.errstate(divide="ignore"):
            k_goal = np.where(v > 1e-3, np.maximum(np.ceil(remaining / (v * dt)), 1.0), np.inf)
        r_speed = rw.speed * (v - self._v_max) / self._v_max

        def geo(m: np.ndarray) -> np.ndarray:
            return (1.0 - gamma**m) / (1.0 - gamma)

        crash = -rw.crash * (
            rw.crash_base + (rw.crash_offset + v / self._v_max) ** rw.crash_exponent
        )
        crash_first = k_col <= np.minimum(k_goal, steps_left)
        goal_first = ~crash_first & (k_goal <= steps_left)
        k_c = np.where(np.isfinite(k_col), k_col, 1.0)
        k_g = np.where(np.isfinite(k_goal), k_goal, 1.0)
        return np.where(
            crash_first,
            r_speed * geo(k_c - 1.0) + gamma ** (k_c - 1.0) * crash,
            np.where(
                goal_first,
                r_speed * geo(k_g) + gamma ** (k_g - 1.0) * rw.goal,
                r_speed * geo(steps_left),
            ),
        )

    def _collision_step(self, ego: np.ndarray, exo: np.ndarray) -> np.ndarray:
        """``[n]`` first decision (1-based) at which the ego footprint meets a pedestrian
        moving towards it under constant velocities, inf if none within the horizon.

        Runs the compiled twin (``planners._kernels``); :meth:`_collision_step_numpy` is the
        reference it is tested against.
        """
        from planners._kernels import collision_step_kernel

        ec = self.sim_config.ego
        return collision_step_kernel(
            np.ascontiguousarray(ego), np.ascontiguousarray(exo), ec.length_m, ec.width_m,
            self.config.ltr_horizon_s, self.sim_config.timing.decision_dt_s,
        )  # fmt: skip

    def _collision_step_numpy(self, ego: np.ndarray, exo: np.ndarray) -> np.ndarray:
        """The vectorised reference of :meth:`_collision_step`."""
        cfg, ec = self.config, self.sim_config.ego
        dt = self.sim_config.timing.decision_dt_s
        yaw = ego[:, Ego.YAW]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        v = ego[:, Ego.SPEED][:, None]
        dx = exo[..., Exo.X] - ego[:, None, Ego.X]
        dy = exo[..., Exo.Y] - ego[:, None, Ego.Y]
        px, py = dx * c + dy * s, -dx * s + dy * c  # pedestrian in the ego frame
        vx = exo[..., Exo.VX] * c + exo[..., Exo.VY] * s - v
        vy = -exo[..., Exo.VX] * s + exo[..., Exo.VY] * c
        present = exo[..., Exo.PRESENT] > 0.5
        closing = present & (px * vx + py * vy < 0.0)
        half_l = 0.5 * (ec.length_m + exo[..., Exo.LENGTH])
        half_w = 0.5 * (ec.width_m + exo[..., Exo.WIDTH])
        horizon = cfg.ltr_horizon_s
        t_lo = np.zeros_like(px)
        t_hi = np.full_like(px, horizon)
        for p, vel, half in ((px, vx, half_l), (py, vy, half_w)):
            still = np.abs(vel) < 1e-9
            safe = np.where(still, 1.0, vel)
            t1, t2 = (-half - p) / safe, (half - p) / safe
            inside = np.abs(p) <= half
            lo = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
            hi = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
            t_lo = np.maximum(t_lo, lo)
            t_hi = np.minimum(t_hi, hi)
        hit = closing & (t_lo <= t_hi)
        k = np.where(hit, np.maximum(np.ceil(t_lo / dt - 1e-9), 1.0), np.inf)
        return k.min(axis=1) if k.shape[1] else np.full(ego.shape[0], np.inf)

    def upper_heuristic_states(self, states: np.ndarray) -> np.ndarray:
        """Upper bound ``[n]``: gamma**(k_min - 1) R_goal, k_min the fewest decisions to the
        goal at full acceleration (0 if the goal cannot be reached before the timeout).

        Every other reward component is <= 0, so this bounds the value from above.
        Runs the compiled twin (``planners._kernels.upper_heuristic_kernel``);
        :meth:`upper_heuristic_states_numpy` is the reference.
        """
        from planners._kernels import upper_heuristic_kernel

        return upper_heuristic_kernel(
            np.ascontiguousarray(states, dtype=np.float64), self.layout.num_exo,
            self._bound_params(),
        )  # fmt: skip

    def upper_heuristic_states_numpy(self, states: np.ndarray) -> np.ndarray:
        """The vectorised reference of :meth:`upper_heuristic_states`."""
        sc, lay = self.sim_config, self.layout
        dt = sc.timing.decision_dt_s
        a = sc.ego.accel_mps2[int(Action.ACCELERATE)]
        ego = states[:, lay.ego]
        v = np.minimum(ego[:, Ego.SPEED], self._v_max)
        rem = np.maximum(self._remaining(ego) - sc.events.goal_radius_m, 0.0)
        t1 = (self._v_max - v) / a
        d1 = v * t1 + 0.5 * a * t1**2
        t_ramp = (-v + np.sqrt(v**2 + 2.0 * a * rem)) / a
        t_goal = np.where(rem <= d1, t_ramp, t1 + (rem - d1) / self._v_max)
        k_min = np.maximum(np.ceil(t_goal / dt - 1e-9), 1.0)
        reach = k_min <= self._steps_left(states[:, lay.time])
        return np.where(reach, self.config.discount ** (k_min - 1.0) * sc.reward.goal, 0.0)

    @staticmethod
    def _node_mean(query: BoundQuery, values: np.ndarray) -> np.ndarray:
        sums = np.add.reduceat(query.weights * values, query.scenario_offsets[:-1])
        return sums / np.maximum(query.node_weights, 1e-300)

    def lower_tr(self, query: BoundQuery) -> np.ndarray:
        """L_tr of the query's nodes ``[m]``: weighted mean of :meth:`lower_tr_states`."""
        return self._node_mean(query, self.lower_tr_states(query.states))

    def upper_heuristic(self, query: BoundQuery) -> np.ndarray:
        """Heuristic upper bound of the query's nodes ``[m]``."""
        return self._node_mean(query, self.upper_heuristic_states(query.states))

    # ------------------------------------------------------------------ default policy
    def default_actions(self, states: np.ndarray, close_m: float = 2.0) -> np.ndarray:
        """The reference rollout policy ``[n]``: brake if the stopping distance exceeds the
        gap to the nearest pedestrian ahead in the ego's corridor, or if a pedestrian is
        within ``close_m`` of the footprint; otherwise keep the speed."""
        sc, lay = self.sim_config, self.layout
        ego = states[:, lay.ego]
        exo = lay.exo_view(states)
        yaw = ego[:, Ego.YAW]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        dx = exo[..., Exo.X] - ego[:, None, Ego.X]
        dy = exo[..., Exo.Y] - ego[:, None, Ego.Y]
        fwd, lat = dx * c + dy * s, -dx * s + dy * c
        present = exo[..., Exo.PRESENT] > 0.5
        half_l, half_w = 0.5 * sc.ego.length_m, 0.5 * sc.ego.width_m
        gap_x = np.maximum(np.abs(fwd) - half_l, 0.0)
        gap_y = np.maximum(np.abs(lat) - half_w, 0.0)
        close = present & (np.hypot(gap_x, gap_y) < close_m)
        corridor = present & (fwd > 0.0) & (np.abs(lat) < half_w + 1.0)
        gap = np.where(corridor, fwd - half_l, np.inf).min(axis=1, initial=np.inf)
        v = ego[:, Ego.SPEED]
        brake = -sc.ego.accel_mps2[int(Action.DECELERATE)]
        stopping = v**2 / (2.0 * brake) + v * sc.timing.decision_dt_s
        danger = (stopping > gap) | close.any(axis=1)
        return np.where(danger, int(Action.DECELERATE), int(Action.MAINTAIN)).astype(np.int64)

    def rollout_lower_states(self, states: np.ndarray, horizon: int) -> np.ndarray:
        """``[n]`` discounted return of ``horizon`` default-policy steps (noise-free), then
        L_tr at the end: the default value of DESPOT, simulated."""
        gamma = self.config.discount
        n = states.shape[0]
        total = np.zeros(n)
        alive = np.ones(n, dtype=bool)
        cur = states
        zeros = np.zeros((n, self.num_random))
        zeros[:, 0] = 1.0  # no speed-change failure
        noise_free = DrivingModel(
            self.world,
            None,
            replace(self.config, heading_noise_rad=0.0, use_proposals=False),
            self.sim,
            self.hidden,
        )
        for t in range(horizon):
            out = noise_free.step(cur, self.default_actions(cur), zeros, t)
            total += np.where(alive, gamma**t * out.rewards, 0.0)
            alive &= ~out.terminal
            cur = out.next_states
            if not alive.any():
                break
        total += np.where(alive, gamma**horizon * self.lower_tr_states(cur), 0.0)
        return total

    def rollout_lower(self, query: BoundQuery, horizon: int = 10) -> np.ndarray:
        """Default-policy lower bound of the query's nodes ``[m]``."""
        return self._node_mean(query, self.rollout_lower_states(query.states, horizon))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _pedestrian_rows(
    pos: np.ndarray,
    direction: np.ndarray,
    speed: np.ndarray,
    walking: np.ndarray,
    cfg: DrivingModelConfig,
) -> np.ndarray:
    """Exo rows ``[k, len(Exo)]`` of an observed pedestrian under k intention hypotheses.

    A walking hypothesis is phase CROSS along ``direction`` at ``speed``; "stop" is DONE.
    """
    k = pos.shape[0]
    rows = np.zeros((k, len(Exo)))
    rows[:, [Exo.X, Exo.Y]] = pos
    rows[:, Exo.YAW] = np.arctan2(direction[:, 1], direction[:, 0])
    rows[:, Exo.LENGTH] = rows[:, Exo.WIDTH] = PEDESTRIAN_SIZE_M
    rows[:, Exo.KIND] = AgentKind.PEDESTRIAN
    rows[:, Exo.PRESENT] = 1.0
    rows[:, Exo.PHASE] = np.where(walking, Phase.CROSS, Phase.DONE)
    rows[:, Exo.TRIGGER_GAP] = -np.inf
    rows[:, [Exo.CROSS_DX, Exo.CROSS_DY]] = direction
    rows[:, Exo.CROSS_SPEED] = np.where(walking, speed, 0.0)
    rows[:, Exo.CROSS_LEFT] = np.where(walking, cfg.walk_distance_m, 0.0)
    rows[:, Exo.SPEED] = rows[:, Exo.CROSS_SPEED]
    rows[:, Exo.VX] = rows[:, Exo.SPEED] * direction[:, 0]
    rows[:, Exo.VY] = rows[:, Exo.SPEED] * direction[:, 1]
    return rows
