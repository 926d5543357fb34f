"""Frozen configuration of the simulator: one place for every physical constant.

Numbers follow REFERENCE.md section 1-2 (CARLA-CTS2 and the reference POMDP): decisions
every 0.25 s integrated in 0.05 s substeps, a top speed of 13.89 m/s (50 km/h), a speed
change of about 1.39 m/s (5 km/h) per decision, an episode limit of 25 s, a goal radius of
3 m, and a 50 m perception range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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

    @property
    def front_to_cg_m(self) -> float:
        return self.wheelbase_m - self.rear_to_cg_m

    def accel_of(self, action: Action | int) -> float:
        return self.accel_mps2[int(action)]

    def __post_init__(self) -> None:
        _positive(self, "length_m", "width_m", "wheelbase_m", "rear_to_cg_m", "max_speed_mps")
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


@dataclass(frozen=True)
class PerceptionConfig:
    range_m: float = 50.0
    # Sensor position ahead of the centre of gravity (roof camera / lidar).
    sensor_offset_m: float = 0.0
    history_len: int = 8  # decisions of exo position history in the observation


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the named reward components (DESIGN.md, "Rewards").

    The component values are computed in :mod:`envs.rewards`; here only their scales.
    """

    goal: float = 1.0
    # crash = -(crash_base + (crash_offset + v / v_max) ** crash_exponent): grows with impact speed.
    crash_base: float = 0.2
    crash_offset: float = 0.5
    crash_exponent: float = 1.4
    crash: float = 1.0
    near_miss: float = 0.05  # per decision spent in a near miss
    speed: float = 0.5 / 100.0  # x (v - v_max) / v_max, a small push to drive fast
    action_change: float = 0.01  # cost of any speed change (accelerate or decelerate)
    off_road: float = 1.0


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
