"""Frozen configuration of the simulator: one place for every physical constant.

Numbers follow REFERENCE.md section 1-2 (CARLA-CTS2 and the reference POMDP): decisions
every 0.25 s integrated in 0.05 s substeps, a top speed of 13.89 m/s (50 km/h), a speed
change of about 1.39 m/s (5 km/h) per decision, a tyre grip of about 0.8 g, an episode
limit of 25 s, a goal radius of 3 m, the benchmark's visibility rules within a 50 m
perception range, and the reference's hybrid reward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from envs.actions import Action


@dataclass(frozen=True)
class EgoConfig:
    """Kinematic bicycle of the ego car (Kong et al. 2015)."""

    length_m: float = 4.5
    width_m: float = 1.8
    wheelbase_m: float = 2.7
    # Distance from the rear axle to the centre of gravity; the state's (x, y) is the
    # centre of gravity, which is also the footprint centre.
    rear_to_cg_m: float = 1.35
    max_steer_rad: float = math.radians(50.0)
    max_speed_mps: float = 13.89
    # Longitudinal acceleration for each discrete action, indexed by ``Action``.
    # 5.556 m/s^2 x 0.25 s = 1.389 m/s = 5 km/h per decision, as in the reference.
    accel_mps2: tuple[float, float, float] = (-5.556, 0.0, 5.556)
    # Tyre grip (REFERENCE.md 1, "Grip"): the path curvature the car achieves is capped so
    # that v^2 |kappa| <= this; a car too fast for its steering runs wide. 8 m/s^2 is about
    # 0.8 g (S9's 6 m corner at about 6.9 m/s at most); math.inf switches the limit off.
    max_lateral_accel_mps2: float = 8.0

    @property
    def front_to_cg_m(self) -> float:
        return self.wheelbase_m - self.rear_to_cg_m

    def accel_of(self, action: Action | int) -> float:
        return self.accel_mps2[int(action)]

    def __post_init__(self) -> None:
        _positive(self, "length_m", "width_m", "wheelbase_m", "rear_to_cg_m", "max_speed_mps")
        if not self.max_lateral_accel_mps2 > 0.0:  # (math.inf allowed: no grip limit)
            raise ValueError(
                f"EgoConfig.max_lateral_accel_mps2={self.max_lateral_accel_mps2} must be > 0"
            )
        if not 0.0 < self.rear_to_cg_m < self.wheelbase_m:
            raise ValueError(
                f"EgoConfig.rear_to_cg_m={self.rear_to_cg_m} must lie in (0, wheelbase_m="
                f"{self.wheelbase_m})"
            )
        if not 0.0 < self.max_steer_rad < math.pi / 2:
            raise ValueError(
                f"EgoConfig.max_steer_rad={self.max_steer_rad} must lie in (0, pi/2)"
            )
        if len(self.accel_mps2) != len(Action):
            raise ValueError(
                f"EgoConfig.accel_mps2 needs one value per action {[a.name for a in Action]}"
            )


@dataclass(frozen=True)
class TimingConfig:
    decision_dt_s: float = 0.25
    substep_dt_s: float = 0.05
    timeout_s: float = 25.0

    @property
    def substeps(self) -> int:
        return round(self.decision_dt_s / self.substep_dt_s)

    def __post_init__(self) -> None:
        _positive(self, "decision_dt_s", "substep_dt_s", "timeout_s")
        ratio = self.decision_dt_s / self.substep_dt_s
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"TimingConfig.decision_dt_s={self.decision_dt_s} must be a whole multiple of "
                f"substep_dt_s={self.substep_dt_s}"
            )

    @property
    def max_decisions(self) -> int:
        return round(self.timeout_s / self.decision_dt_s)


@dataclass(frozen=True)
class EventConfig:
    goal_radius_m: float = 3.0
    # Near-miss rectangle: the ego footprint grown by these margins (REFERENCE.md 1).
    near_miss_front_m: float = 1.5
    near_miss_side_m: float = 0.5
    near_miss_back_m: float = 0.5


Visibility = Literal["cts2", "geometric"]
VISIBILITY_RULES: tuple[Visibility, ...] = ("cts2", "geometric")


@dataclass(frozen=True)
class PerceptionConfig:
    """What the ego observes (REFERENCE.md 1).

    ``visibility`` picks the occlusion rule; both need the agent ahead and within
    ``range_m``. ``"cts2"`` (the benchmark's rule, the default): a pedestrian behind a parked
    car on its side of the road is hidden until it has walked past the car's lateral
    position towards the road (S3, S7, S8); nothing else is ever occluded (S9's corner
    building does not hide, the incoming car is seen within range). ``"geometric"``: a line
    of sight from the sensor to the agent's centre, blocked by obstacles and other cars.
    :func:`envs.sim.hidden_pedestrian_zone` tells where each rule can hide a pedestrian.
    """

    range_m: float = 50.0
    # Sensor position ahead of the centre of gravity (roof camera / lidar).
    sensor_offset_m: float = 0.0
    history_len: int = 8  # decisions of exo position history in the observation
    visibility: Visibility = "cts2"

    def __post_init__(self) -> None:
        if self.visibility not in VISIBILITY_RULES:
            raise ValueError(
                f"PerceptionConfig.visibility={self.visibility!r}; allowed: "
                + ", ".join(VISIBILITY_RULES)
            )


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the named reward components (DESIGN.md, "Rewards").

    The default is the reference's hybrid reward (REFERENCE.md 2), per decision:

    - ``goal``: +goal within the goal radius;
    - ``crash``: -crash x crash_penalty(v) at a crash, v the impact speed, with
      ``crash_penalty(v) = crash_base + (crash_offset + v / v_max) ** crash_exponent``;
    - ``near_miss``: in a decision without a crash, once an exo agent's box overlaps the ego
      footprint grown by ``near_miss_front_m`` / ``near_miss_back_m`` / ``near_miss_side_m``
      at a substep where the ego is faster than ``near_miss_min_speed_mps``:
      -near_miss x crash_penalty(v) (``near_miss_as_crash``; v the ego speed at the first
      such substep) or -near_miss (a flat cost). This box is the reward's, larger than the
      near-miss *event*'s (:class:`EventConfig`);
    - ``speed``: speed x (v - v_max) / v_max at the decision's end (v <= v_max, so this is
      the reference's -0.5 |v - v_max| / 10000 with speed = 0.5 v_max / 10000);
    - ``action_change``: -action_change for ACCELERATE (the reference charges an opened
      throttle only), also for DECELERATE with ``action_change_on_decelerate``;
    - ``off_road``: -off_road on leaving the road (no counterpart in the reference, which
      has no off-road end).

    :meth:`legacy` gives the weights used before the hybrid reward (flat 0.05 near-miss
    cost in the event's box, a cost for every speed change, a 0.5 / 100 speed weight).
    """

    goal: float = 1.0
    crash_base: float = 0.2
    crash_offset: float = 0.5
    crash_exponent: float = 1.4
    crash: float = 1.0
    near_miss: float = 1.0
    near_miss_as_crash: bool = True
    near_miss_front_m: float = 2.0
    near_miss_back_m: float = 0.5  # the reference's default back margin
    near_miss_side_m: float = 1.2
    near_miss_min_speed_mps: float = 0.3  # strictly faster than this; -inf: at any speed
    speed: float = 0.5 * EgoConfig.max_speed_mps / 10_000.0
    action_change: float = 0.01
    action_change_on_decelerate: bool = False
    off_road: float = 1.0

    def crash_penalty(self, speed_mps: Any, max_speed_mps: float) -> Any:
        """``crash_base + (crash_offset + v / v_max) ** crash_exponent`` (> 0; a float or an
        array like ``speed_mps``), before the ``crash`` / ``near_miss`` weight."""
        return self.crash_base + (self.crash_offset + speed_mps / max_speed_mps) ** (
            self.crash_exponent
        )

    def speed_term(self, speed_mps: Any, max_speed_mps: float) -> Any:
        """The ``speed`` component at speed ``v`` (<= 0): ``speed x (v - v_max) / v_max``."""
        return self.speed * (speed_mps - max_speed_mps) / max_speed_mps

    def action_cost(self, action: Action | int) -> float:
        """The cost (>= 0) the ``action_change`` component charges for ``action``."""
        if int(action) == Action.ACCELERATE:
            return self.action_change
        if int(action) == Action.DECELERATE and self.action_change_on_decelerate:
            return self.action_change
        return 0.0

    @classmethod
    def hybrid(cls) -> RewardConfig:
        """The reference's hybrid reward (the default)."""
        return cls()

    def as_reference(self) -> RewardConfig:
        """These weights with the reference's per-step reward (REFERENCE.md 2) in place of
        the hybrid's terms: no near-miss term, -0.01 for ACCELERATE and DECELERATE alike,
        the speed term 0.5 (v - v_max) / v_max / 100 (standing still costs 0.005 per
        decision, against 7e-4 in the hybrid reward); goal and crash unchanged."""
        return replace(self, near_miss=0.0, speed=0.5 / 100.0, action_change_on_decelerate=True)

    @classmethod
    def reference(cls) -> RewardConfig:
        """The reference's per-step reward (:meth:`as_reference` of the default)."""
        return cls().as_reference()

    @classmethod
    def named(cls, name: str) -> RewardConfig:
        """``"hybrid"`` (the default), ``"reference"`` or ``"legacy"``."""
        presets = {"hybrid": cls.hybrid, "reference": cls.reference, "legacy": cls.legacy}
        if name not in presets:
            raise ValueError(f"unknown reward {name!r}; choose from {sorted(presets)}")
        return presets[name]()

    @classmethod
    def legacy(cls) -> RewardConfig:
        """The weights before the hybrid reward, for comparisons: a flat 0.05 per decision
        with a near-miss event (the event's box, any speed), a 0.01 cost for every speed
        change, and a speed weight of 0.5 / 100."""
        ev = EventConfig()
        return cls(
            near_miss=0.05, near_miss_as_crash=False,
            near_miss_front_m=ev.near_miss_front_m, near_miss_back_m=ev.near_miss_back_m,
            near_miss_side_m=ev.near_miss_side_m, near_miss_min_speed_mps=-math.inf,
            speed=0.5 / 100.0, action_change_on_decelerate=True,
        )  # fmt: skip

    def __post_init__(self) -> None:
        for name in ("near_miss_front_m", "near_miss_back_m", "near_miss_side_m"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"RewardConfig.{name}={getattr(self, name)} must be >= 0")


@dataclass(frozen=True)
class SimConfig:
    ego: EgoConfig = field(default_factory=EgoConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    events: EventConfig = field(default_factory=EventConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    max_exo: int = 2  # exo-agent slots per scene (a pedestrian and an incoming car)
    max_obstacles: int = 2  # static obstacle slots per scene (parked cars)

    def __post_init__(self) -> None:
        if self.max_exo < 2 or self.max_obstacles < 1:
            raise ValueError(
                f"SimConfig needs max_exo >= 2 and max_obstacles >= 1 (the scenario families "
                f"use them), got {self.max_exo} and {self.max_obstacles}"
            )
        if self.perception.history_len < 2:
            raise ValueError("PerceptionConfig.history_len must be >= 2 (velocities need two)")


def _positive(cfg: object, *names: str) -> None:
    for name in names:
        value = getattr(cfg, name)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{type(cfg).__name__}.{name}={value} must be a positive number")


DEFAULT_CONFIG = SimConfig()

DISCOUNT = 0.98
"""gamma per decision (0.25 s) of the planner, its bounds and the learners (REFERENCE.md 3).
The one place it is written; every default elsewhere imports it."""
