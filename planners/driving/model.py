"""The driving POMDP of IS-DESPOT* (paper Sec. II; REFERENCE.md sections 2 and 3).

:class:`DrivingModel` implements :class:`planners.model.DespotModel` for the CTS2 scenes.
A scenario is one full world hypothesis packed into a float row ``[C]`` (see
:class:`StateLayout`): the ego state, every exo slot's ``envs.state.Exo`` columns, each
pedestrian's goal heading, and the clock. Static parts (parked cars, roads, goal) are
shared by all scenarios and kept in the model.

Transition: the numpy reference unpacks the n rows into an ``envs.WorldState`` and calls
``envs.Simulator.step`` with ``B = n`` (one source of truth for kinematics, collisions and
rewards, DESIGN.md), the ego steering by pure pursuit along the current planned path; the
compiled twin (``planners.driving._kernels.model_step_kernel``) does the same in one kernel
that calls the simulator's own. :meth:`DrivingModel.step`, the bounds and the observation
keys run the backend of the model's simulator (:attr:`envs.sim.Simulator.active_backend`:
the switch of :mod:`envs.backend` unless the simulator pins one). A
pedestrian's intention is expressed with the simulator's exo phases
(:mod:`planners.driving.state`): a walking hypothesis is phase CROSS along its heading,
"stop" is phase DONE; "trigger" (the benchmark's own pedestrian) and a hidden pedestrian
where the visibility rule in force can hide one (:func:`planners.driving.belief.hidden_spots`)
wait in phase PRE until the ego's route gap falls below their sampled crossing distance,
then cross the road. Each model folds the ego's current gap to the pedestrians seen
waiting into the belief's trigger hypothesis (:meth:`IntentionBelief.observe_gaps`).
Model noise (all from the search's per-scenario uniforms):

* the commanded speed change fails (the ego keeps its speed) with probability 0.05;
* a walking pedestrian's heading each step is its goal heading plus N(0, s), s = 0.05 pi.

IS-DESPOT proposals (Luo et al. 2018; REFERENCE.md section 3), returned as
``StepBatch.importance`` = p/q:

* within 3.5 m of the car, the pedestrian's heading is drawn around the goal heading biased
  toward the car by at most 7 pi / 64, weight N(theta; goal, s) / N(theta; biased, s);
* the failed speed change is proposed with probability 0.2 instead of 0.05.

Observation keys: ego speed in 1.389 m/s bins and pedestrian x/y in 1 m bins, hashed to
int64 (REFERENCE.md section 2).

Bounds (hand-made, IS-DESPOTp; :mod:`planners.driving.bounds`): :meth:`DrivingModel.lower_tr`
is L_tr: ``DrivingModelConfig.lower_bound = "paper"`` (the default) is the paper's, the
crash penalty discounted by the steps to a head-on collision with the nearest agent moving
towards the ego, never a goal reward; ``"crossing"`` is the former, optimistic variant.
As in the reference's planner model (REFERENCE.md 2), a scenario ends with the goal reward
once its ego has driven ``local_goal_m`` = 25 m from the decision's root: a goal within
the search's reach. Without it the paper's bound leaves nothing that pulls the car forward
but the hybrid reward's speed term (7e-4 per step) against an ACCELERATE's 0.01, and
IS-DESPOTp never left the start (0 goals in 33 stratified S1/S3/S5 episodes).
:meth:`DrivingModel.upper_heuristic` is the discounted goal reward at the minimum number of
steps to the goal (the route's or the local one, whichever is nearer). The model's step
reward is the reference planner's (:func:`planner_reward`; ``reward="env"`` takes the
simulator's) and forbids an ACCELERATE at top speed and a DECELERATE at standstill as
crashes, as the reference does (REFERENCE.md 2). Both bounds are per-scenario local
values averaged with the scenario weights, so every term has the same scale (REFERENCE.md
section 8). The discount is the search's, passed to the constructor (one value:
``envs.config.DISCOUNT``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from envs.actions import NUM_ACTIONS, Action
from envs.backend import Backend
from envs.config import RewardConfig, SimConfig
from envs.control import pure_pursuit
from envs.scenarios import FAMILIES
from envs.sim import Simulator, hidden_pedestrian_zone
from envs.state import Ego, Exo, Phase, WorldState
from planners.driving import _kernels as _k
from planners.driving._kernels import TransitionParams
from planners.driving.belief import IntentionBelief, OccludedSpots, hidden_spots
from planners.driving.bounds import (
    FORBID_EPS_MPS,
    HEAD_ON_CONTACT_M,
    HEAD_ON_MARGIN_MPS,
    BoundParams,
    grip_speed_profile,
    lower_tr_numpy,
    profile_speed,
    upper_heuristic_numpy,
)
from planners.driving.state import (
    DrivingWorld,
    StateLayout,
    crossing_of,
    obs_keys,
    obs_keys_numpy,
    route_frame,
    route_progress,
    waiting_rows,
    walking_rows,
)
from planners.model import BoundQuery, ScenarioBatch, StepBatch

FAMILY_NAMES: tuple[str, ...] = tuple(FAMILIES)
"""Family names by ``DrivingWorld.layout_id`` (the order of ``envs.LAYOUT_IDS``)."""

__all__ = [
    "FAMILY_NAMES",
    "LOWER_BOUNDS",
    "DrivingModel",
    "DrivingModelConfig",
    "DrivingWorld",
    "StateLayout",
    "TransitionParams",
    "obs_keys",
    "obs_keys_numpy",
    "route_progress",
]


LOWER_BOUNDS: tuple[str, ...] = ("paper", "crossing")
"""The L_tr variants of :attr:`DrivingModelConfig.lower_bound`."""

LOCAL_GOAL_VALUES: tuple[str, ...] = ("goal", "goal+lower")
"""The values of :attr:`DrivingModelConfig.local_goal_value`."""

MODEL_REWARDS: tuple[str, ...] = ("reference", "env")
"""The step rewards of :attr:`DrivingModelConfig.reward`."""


def planner_reward(env: RewardConfig) -> RewardConfig:
    """The reference planner model's step reward (REFERENCE.md 2) on the env's weights:
    goal and crash as the env's, -0.01 for ACCELERATE and DECELERATE alike, the speed term
    0.5 (v - v_max) / v_max / 100, and no near-miss term (the env's hybrid reward charges a
    near miss at speed as a crash, and its speed term is 0.5 |v - v_max| / 10000: standing
    still costs the model 7e-4 per step there, against 0.005 here)."""
    return env.as_reference()


def model_sim_config(sim_config: SimConfig, config: DrivingModelConfig) -> SimConfig:
    """The simulator config the model steps: the env's, with :func:`planner_reward` when
    ``config.reward == "reference"``."""
    if config.reward == "env":
        return sim_config
    return replace(sim_config, reward=planner_reward(sim_config.reward))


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
        lower_bound: L_tr: "paper" (default), the paper's pessimistic head-on bound
            (:func:`planners.driving.bounds.lower_paper_numpy`), or "crossing", a crash
            only where the constant-velocity paths meet, else keep speed to the goal
            (:func:`planners.driving.bounds.lower_crossing_numpy`).
        head_on_contact_m, head_on_margin_mps: the "paper" bound's contact distance and
            closing-speed margin (the reference's 3.25 m and 0.3 m/s).
        head_on_in_path: the "paper" bound also counts agents standing (or walking away
            more slowly) in the ego's path, where the reference's is optimistic.
        ltr_horizon_s: look-ahead of the "crossing" bound's collision test.
        local_goal_m: the reference's local goal: a scenario ends with the goal reward once
            its ego has driven this far along the route from the decision's root (25 m,
            within the search's reach); the heuristic upper bound (and the "crossing"
            bound's goal term) use the same goal. None: only the route's goal.
        local_goal_grip: the local goal pays the goal reward only if the ego can still slow
            down for the curves of its path ahead (its speed within
            :func:`planners.driving.bounds.grip_speed_profile`), else the scenario ends with
            the off-road penalty: a 25 m goal would otherwise reward arriving at S9's
            corner too fast to take it (the reference's CARLA car has no such end); L_tr
            is capped likewise (:meth:`DrivingModel.off_road_cap`).
        local_goal_value: what a scenario gets at its local goal: "goal" (the reference's
            goal reward, the default) or "goal+lower", the goal reward plus the discounted
            L_tr of the state reached (an option: the 25 m goal otherwise hides a collision
            with a pedestrian crossing just beyond it).
        forbid_idle_changes: the reference's forbidden actions: an ACCELERATE at top speed
            or a DECELERATE at standstill ends the scenario with the crash penalty (the
            command changes nothing, and the search need not spend trials on it).
        reward: the model's step reward: "reference" (default), the reference planner's
            own (:func:`planner_reward`: -0.01 for every speed change, a 0.5 / 100 speed
            weight, no near-miss term), or "env", the simulator's (the hybrid reward the
            networks are trained with). Either way crash, goal and their weights are the
            simulator's.

    The bounds' discount is the search's, given to :class:`DrivingModel` itself.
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
    lower_bound: str = "paper"
    head_on_contact_m: float = HEAD_ON_CONTACT_M
    head_on_margin_mps: float = HEAD_ON_MARGIN_MPS
    head_on_in_path: bool = True
    ltr_horizon_s: float = 10.0
    local_goal_m: float | None = 25.0
    local_goal_grip: bool = True
    local_goal_value: str = "goal"
    forbid_idle_changes: bool = True
    reward: str = "reference"

    def __post_init__(self) -> None:
        if self.local_goal_value not in LOCAL_GOAL_VALUES:
            raise ValueError(
                f"DrivingModelConfig.local_goal_value={self.local_goal_value!r}: one of "
                f"{LOCAL_GOAL_VALUES}"
            )
        if self.reward not in MODEL_REWARDS:
            raise ValueError(f"DrivingModelConfig.reward={self.reward!r}: one of {MODEL_REWARDS}")
        if self.local_goal_m is not None and not self.local_goal_m > 0.0:
            raise ValueError(
                f"DrivingModelConfig.local_goal_m={self.local_goal_m!r}: a positive distance "
                "[m] or None"
            )
        if self.lower_bound not in LOWER_BOUNDS:
            raise ValueError(
                f"DrivingModelConfig.lower_bound={self.lower_bound!r}: one of {LOWER_BOUNDS}"
            )
        if not 0.0 <= self.speed_fail_prob < 1.0 or not 0.0 < self.speed_fail_proposal < 1.0:
            raise ValueError("speed failure probabilities must lie in [0, 1)")
        if self.use_proposals and self.speed_fail_prob > 0 and self.speed_fail_proposal <= 0:
            raise ValueError("the proposal must cover the model's support")


def _normal_from_uniforms(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Standard normals by Box-Muller from uniforms in [0, 1)."""
    r = np.sqrt(-2.0 * np.log1p(-u1))  # 1 - u1 in (0, 1]: the log is finite
    return r * np.cos(2.0 * math.pi * u2)


class DrivingModel:
    """The CTS2 driving POMDP over K sampled world hypotheses (see the module docstring).

    Args:
        world: the shared part of this decision's scenarios.
        belief: intention belief of the observed pedestrians (None: no pedestrians).
        config: noise, proposal and bound parameters (None: the defaults).
        sim: the simulator whose ``step`` is the transition (shares its config; None: a
            default one). Its :attr:`~envs.sim.Simulator.active_backend` picks the numpy
            or compiled twin of the step, the bounds and the observation keys.
        discount: gamma in (0, 1) of the bounds and the fallback value: the search's
            (``DespotConfig.discount``).
        hidden: occluded spots for hypothetical hidden pedestrians; None computes them
            from the world (pass an empty :class:`OccludedSpots` to switch them off).
        intention_proposal: ``[N, I]`` distribution per belief slot that the root
            scenarios' intentions are drawn from instead of the belief (LEADER's
            attention); each scenario is then weighted by ``b / q`` over the tracked slots
            (:meth:`IntentionBelief.importance_weights`), normalised to mean 1. None (the
            default): drawn from the belief, all weights 1. Settable after construction
            (:attr:`intention_proposal`), before the search samples the scenarios.
    """

    def __init__(
        self,
        world: DrivingWorld,
        belief: IntentionBelief | None,
        config: DrivingModelConfig | None,
        sim: Simulator | None,
        discount: float,
        hidden: OccludedSpots | None = None,
        intention_proposal: np.ndarray | None = None,
    ) -> None:
        if not 0.0 < discount < 1.0:
            raise ValueError(f"DrivingModel: discount must lie in (0, 1), got {discount}")
        self.world = world
        self.belief = belief
        self.config = config or DrivingModelConfig()
        self.sim = sim or Simulator()
        self.discount = float(discount)
        self.intention_proposal = intention_proposal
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
            zone = hidden_pedestrian_zone(FAMILY_NAMES[world.layout_id], cfg)
            hidden = hidden_spots(zone, sensor, yaw, present, world.route, world.route_yaw, bcfg)
        self.hidden = hidden
        if belief is not None:
            # How close this decision's ego has come while a pedestrian still waits: the
            # trigger hypothesis's evidence (idempotent, so a model built twice is harmless).
            belief.observe_gaps(self._slot_crossings()[3])
        rw = cfg.reward
        worst_penalty = rw.crash_base + (rw.crash_offset + 1.0) ** rw.crash_exponent
        worst_crash = rw.crash * worst_penalty
        # A near miss costs near_miss, or near_miss x the crash penalty (the hybrid reward).
        worst_near = rw.near_miss * (worst_penalty if rw.near_miss_as_crash else 1.0)
        worst_step = rw.action_change + rw.speed + worst_near
        self._fallback = -(worst_crash + rw.off_road) - worst_step / (1.0 - self.discount)
        # The records and, for the kernels, their plain tuples (numba's fast dispatch).
        self._transition_for: DrivingModelConfig | None = None
        self._transition: TransitionParams | None = None
        self._transition_raw: tuple[object, ...] = ()
        self._static_for: DrivingWorld | None = None
        self._bounds_for: tuple[DrivingModelConfig, DrivingWorld, float] | None = None
        self._bounds: BoundParams | None = None
        self._bounds_raw: tuple[object, ...] = ()
        self._static_arrays: tuple[np.ndarray, ...] = ()
        self._grip_for: DrivingWorld | None = None
        self._grip: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))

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

    def grip_profile(self) -> tuple[np.ndarray, np.ndarray]:
        """The grip speed profile along the world's path (``(s, v)``, see
        :func:`planners.driving.bounds.grip_speed_profile`), empty without the local goal's
        grip check; computed once per world."""
        w = self.world
        if self._grip_for is not w:
            if self.config.local_goal_grip and self.config.local_goal_m is not None:
                self._grip = grip_speed_profile(
                    w.path_xy, w.ego[[Ego.X, Ego.Y]], float(w.ego[Ego.S]), self.sim_config
                )
            else:
                self._grip = (np.zeros(0), np.zeros(0))
            self._grip_for = w
        return self._grip

    def _kernel_local_goal_s(self) -> float:
        """The local goal the step itself closes (inf where :meth:`_close_local_goal` does)."""
        return self.local_goal_s if self.config.local_goal_value == "goal" else math.inf

    def _close_local_goal(self, out: StepBatch) -> StepBatch:
        """``local_goal_value="goal+lower"``: a scenario reaching its local goal ends with
        the goal reward plus the discounted L_tr of the state it reached (the off-road
        penalty where the grip check fails): the 25 m goal no longer hides a collision just
        beyond it."""
        lay = self.layout
        ego = out.next_states[:, lay.ego]
        local = ~out.terminal & (ego[:, Ego.S] >= self.local_goal_s)
        if not local.any():
            return out
        rw = self.sim_config.reward
        grip_s, grip_v = self.grip_profile()
        v_ok = ego[local, Ego.SPEED] <= profile_speed(grip_s, grip_v, ego[local, Ego.S])
        value = rw.goal + self.discount * self.lower_tr_states(out.next_states[local])
        rewards = out.rewards.copy()
        rewards[local] += np.where(v_ok, value, -rw.off_road)
        return StepBatch(
            next_states=out.next_states, rewards=rewards, terminal=out.terminal | local,
            obs_keys=out.obs_keys, importance=out.importance,
        )  # fmt: skip

    @property
    def local_goal_s(self) -> float:
        """The route coordinate S at which a scenario ends with the goal reward (the
        root's S plus :attr:`DrivingModelConfig.local_goal_m`; inf without a local goal)."""
        m = self.config.local_goal_m
        return math.inf if m is None else float(self.world.ego[Ego.S]) + float(m)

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
        intention and speed (walking, "stop", or waiting for its sampled trigger distance),
        and possibly a hidden pedestrian behind an occluder. With an
        :attr:`intention_proposal` the intentions come from it, weighted ``b / q``."""
        k = int(num_scenarios)
        lay = self.layout
        w = self.world
        states = np.zeros((k, lay.width))
        states[:, lay.ego] = w.ego
        states[:, lay.time] = w.time_s
        exo = np.zeros((k, lay.num_exo, len(Exo)))
        heading = np.zeros((k, lay.num_exo))
        used = np.zeros(lay.num_exo, dtype=bool)
        weights = np.ones(k)
        if self.belief is not None:
            b = self.belief
            active = b.active_slots()[: lay.num_exo]
            q = self.intention_proposal
            intent, hd, speed = b.sample(k, rng, q)
            if q is not None and active.any():
                slots = np.zeros(b.num_slots, bool)
                slots[np.flatnonzero(active)] = True
                weights = b.importance_weights(intent, q, slots)
                weights = weights * (k / weights.sum())
            trigger_m = b.sample_trigger_distances(intent, rng)
            since = b.time_since_seen_s()
            cross = self._slot_crossings()
            for j in np.flatnonzero(active):  # loop over the few slots; rows are vectorised
                walking = np.isfinite(hd[:, j])
                h = np.nan_to_num(hd[:, j])
                d = np.stack([np.cos(h), np.sin(h)], axis=1)
                # An agent out of sight for a while has walked on along its hypothesis.
                pos = b.last_pos[j] + d * (speed[:, j] * np.where(walking, since[j], 0.0))[:, None]
                exo[:, j] = walking_rows(pos, d, speed[:, j], walking, self.config.walk_distance_m)
                heading[:, j] = h
                waits = np.isfinite(trigger_m[:, j])
                if waits.any():
                    along, direction, walk_m = cross[0][j], cross[1][j], cross[2][j]
                    n_w = int(waits.sum())
                    exo[waits, j] = waiting_rows(
                        np.repeat(b.last_pos[j][None], n_w, axis=0), np.full(n_w, along),
                        np.repeat(direction[None], n_w, axis=0), np.full(n_w, walk_m),
                        speed[waits, j], trigger_m[waits, j],
                    )  # fmt: skip
                    heading[waits, j] = math.atan2(direction[1], direction[0])
                used[j] = True
        free = np.flatnonzero(~used)
        if free.size and self.hidden.count and self.belief is not None:
            j = int(free[0])
            rows, has = self._hidden_rows(k, rng)
            exo[has, j] = rows[has]
            heading[has, j] = rows[has, Exo.YAW]
        states[:, lay.exo] = exo.reshape(k, -1)
        states[:, lay.goal_heading] = heading
        return ScenarioBatch(states=states, weights=weights)

    def _slot_crossings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per belief slot at its last sighting ``[N]``: ALONG in the ego's S frame, the
        benchmark's crossing direction ``[N, 2]`` and walk length, and the route gap from
        the ego (the trigger's gap)."""
        assert self.belief is not None
        w = self.world
        along, left_m, left = route_frame(w.route, w.route_yaw, self.belief.last_pos)
        ego_along = route_frame(w.route, w.route_yaw, w.ego[[Ego.X, Ego.Y]])[0]
        gap = along - ego_along
        direction, walk_m = crossing_of(left_m, left)
        return w.ego[Ego.S] + gap, direction, walk_m, gap

    def _hidden_rows(self, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Rows ``[k, len(Exo)]`` of hidden pedestrians waiting at the hidden spots (trigger
        distance and speed from the trigger hypothesis's priors) and which exist ``[k]``."""
        assert self.belief is not None
        bc = self.belief.config
        spots, w = self.hidden, self.world
        has = rng.random(k) < bc.hidden_prob
        pick = rng.integers(0, spots.count, size=k)
        speed = rng.choice(np.asarray(bc.trigger_speeds_mps), size=k)
        trigger = rng.choice(np.asarray(bc.trigger_distances_m), size=k)
        along, left_m, left = route_frame(w.route, w.route_yaw, spots.positions)
        ego_along = route_frame(w.route, w.route_yaw, w.ego[[Ego.X, Ego.Y]])[0]
        direction, walk_m = crossing_of(left_m, left)
        rows = waiting_rows(
            spots.positions[pick], w.ego[Ego.S] + (along - ego_along)[pick], direction[pick],
            walk_m[pick], speed, trigger,
        )  # fmt: skip
        return rows, has

    @property
    def backend(self) -> Backend:
        """The twin the model runs now: its simulator's ``active_backend``."""
        return self.sim.active_backend

    def transition_params(self) -> TransitionParams:
        """The compiled transition's record of the current config (rebuilt when the config
        object changes)."""
        if self._transition is None or self._transition_for is not self.config:
            self._transition = TransitionParams.of(self.config, self.sim_config)
            self._transition_raw = tuple(self._transition)
            self._transition_for = self.config
        return self._transition

    def _transition_tuple(self) -> tuple[object, ...]:
        self.transition_params()
        return self._transition_raw

    def bound_params(self) -> BoundParams:
        """The bounds' record of the current config, world and discount."""
        key = self._bounds_for
        if (
            self._bounds is None
            or key is None
            or key[0] is not self.config
            or key[1] is not self.world
            or key[2] != self.discount
        ):
            w, c = self.world, self.config
            self._bounds = BoundParams.of(
                self.sim_config, self.discount, c.ltr_horizon_s, w.remaining_m, w.ego[Ego.S],
                paper_lower=c.lower_bound == "paper", contact_m=c.head_on_contact_m,
                closing_margin_mps=c.head_on_margin_mps, in_path=c.head_on_in_path,
                local_goal_m=c.local_goal_m,
            )  # fmt: skip
            self._bounds_raw = tuple(self._bounds)
            self._bounds_for = (self.config, w, self.discount)
        return self._bounds

    def _bounds_tuple(self) -> tuple[object, ...]:
        self.bound_params()
        return self._bounds_raw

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

        Args:
            states: ``[n, C]`` packed rows; actions: ``[n]`` int; uniforms: ``[n, R]``.
            depth: the node's depth (unused: the model is stationary).

        The compiled twin (``planners.driving._kernels.model_step_kernel``, which calls the
        simulator's own kernel) or, on the numpy backend (:attr:`backend`), the reference
        that unpacks the rows and calls ``Simulator.step``.
        """
        sim = self.sim
        if sim.active_backend == "numpy":
            out = self._step_numpy(states, actions, uniforms)
        else:
            out = self._step_compiled(states, actions, uniforms)
        if self.config.local_goal_value == "goal+lower":
            out = self._close_local_goal(out)
        return out

    def _step_compiled(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray
    ) -> StepBatch:
        sim = self.sim
        path, obstacles, obstacle_present, roads, road_present, goal = self._static()
        step_params, reward_params = sim.kernel_params
        nxt, reward, terminal, keys, ratio = _k.model_step_kernel(
            np.ascontiguousarray(states, dtype=np.float64),
            np.ascontiguousarray(actions, dtype=np.int64),
            np.ascontiguousarray(uniforms, dtype=np.float64),
            self.layout.num_exo, self._transition_tuple(), sim.accel_table, path, obstacles,
            obstacle_present, roads, road_present, goal, step_params, reward_params,
            self._kernel_local_goal_s(), *self.grip_profile(),
        )  # fmt: skip
        self.steps_taken += states.shape[0]
        return StepBatch(
            next_states=nxt, rewards=reward, terminal=terminal, obs_keys=keys, importance=ratio
        )

    def _step_numpy(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray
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
        # The action cost (the simulator's, per action) is paid for the command, also when
        # the change fails.
        cost = self.sim.reward_params.action_cost(actions)
        reward = res.reward - res.components["action_change"] - cost
        terminal = res.terminated | res.truncated
        if cfg.forbid_idle_changes:
            rw, v0 = self.sim_config.reward, states[:, lay.ego][:, Ego.SPEED]
            v_max = self.sim_config.ego.max_speed_mps
            forbidden = ~terminal & (
                ((actions == Action.ACCELERATE) & (v0 >= v_max - FORBID_EPS_MPS))
                | ((actions == Action.DECELERATE) & (v0 <= FORBID_EPS_MPS))
            )
            crash = -rw.crash * rw.crash_penalty(v0, v_max)
            reward = np.where(forbidden, crash, reward)
            terminal = terminal | forbidden
        local = ~terminal & (res.state.ego[:, Ego.S] >= self._kernel_local_goal_s())
        grip_s, grip_v = self.grip_profile()
        v_ok = res.state.ego[:, Ego.SPEED] <= profile_speed(grip_s, grip_v, res.state.ego[:, Ego.S])
        rw_sim = self.sim_config.reward
        reward = reward + np.where(local, np.where(v_ok, rw_sim.goal, -rw_sim.off_road), 0.0)
        terminal = terminal | local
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
            backend=self.backend,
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
    def lower_tr_states(self, states: np.ndarray) -> np.ndarray:
        """L_tr of each scenario ``[n]`` of packed rows ``[n, C]`` (local value):
        :func:`planners.driving.bounds.lower_tr_numpy` or its compiled twin, capped by
        :meth:`off_road_cap` where the ego is too fast for a curve ahead."""
        lay = self.layout
        if self.sim.active_backend == "numpy":
            values = lower_tr_numpy(
                states[:, lay.ego], lay.exo_view(states), states[:, lay.goal_heading],
                states[:, lay.time], self.bound_params(),
            )  # fmt: skip
        else:
            values = _k.lower_tr_kernel(
                np.ascontiguousarray(states, dtype=np.float64), self.layout.num_exo,
                self._bounds_tuple(),
            )  # fmt: skip
        return self.off_road_cap(values, states[:, lay.ego])

    def off_road_cap(self, values: np.ndarray, ego: np.ndarray) -> np.ndarray:
        """``values`` ``[n]`` where the ego ``[n, len(Ego)]`` can still slow down for the
        curves of its path ahead (:meth:`grip_profile`); elsewhere at most one decision's
        speed term and then the off-road penalty, ``r(v) - gamma off_road``: the car will
        leave the road whatever it does, and the head-on L_tr (which knows no curves)
        would call it safe. Unchanged without the local goal's grip check."""
        grip_s, grip_v = self.grip_profile()
        if grip_s.size == 0:
            return values
        v = ego[:, Ego.SPEED]
        doomed = v > profile_speed(grip_s, grip_v, ego[:, Ego.S])
        if not doomed.any():
            return values
        rw, v_max = self.sim_config.reward, self.sim_config.ego.max_speed_mps
        cap = rw.speed_term(v, v_max) - self.discount * rw.off_road
        return np.where(doomed, np.minimum(values, cap), values)

    def upper_heuristic_states(self, states: np.ndarray) -> np.ndarray:
        """Upper bound ``[n]`` of packed rows ``[n, C]``: gamma**(k_min - 1) R_goal
        (:func:`planners.driving.bounds.upper_heuristic_numpy` or its compiled twin)."""
        if self.sim.active_backend == "numpy":
            lay = self.layout
            return upper_heuristic_numpy(
                states[:, lay.ego], states[:, lay.time], self.bound_params()
            )
        return _k.upper_heuristic_kernel(
            np.ascontiguousarray(states, dtype=np.float64), self.layout.num_exo,
            self._bounds_tuple(),
        )  # fmt: skip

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


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi
