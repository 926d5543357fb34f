"""Typed records of the simulator's constants for the compiled step kernel.

Built once per simulator from its :class:`~envs.config.SimConfig`; a leaf module so that
the kernels (``envs._kernels``, the planner's driving kernels) and the simulator import
them without importing each other.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from envs.actions import Action
from envs.config import SimConfig

__all__ = ["RewardParams", "StepParams"]


class StepParams(NamedTuple):
    """Constants of one decision for the step kernel (``envs._kernels.step_kernel``).

    A typed record built once per simulator from its :class:`~envs.config.SimConfig`. The
    kernel takes it as a plain tuple (``tuple(params)``) and rebuilds the record in its
    first line: numba dispatches a plain tuple through its C fast path, a namedtuple
    argument through a Python one (about 7 us a call, as much as a small step).
    """

    substep_dt_s: float  # [s]
    substeps: int  # substeps per decision
    max_speed_mps: float
    rear_to_cg_m: float
    wheelbase_m: float
    length_m: float  # ego footprint
    width_m: float
    goal_radius_m: float
    near_miss_front_m: float  # near-miss event margins around the ego footprint
    near_miss_back_m: float
    near_miss_side_m: float
    max_lateral_accel_mps2: float  # grip: v^2 |kappa| <= this (inf: no limit)

    @staticmethod
    def of(config: SimConfig) -> StepParams:
        e, ev, t = config.ego, config.events, config.timing
        return StepParams(
            float(t.substep_dt_s), int(t.substeps), float(e.max_speed_mps),
            float(e.rear_to_cg_m), float(e.wheelbase_m), float(e.length_m), float(e.width_m),
            float(ev.goal_radius_m), float(ev.near_miss_front_m), float(ev.near_miss_back_m),
            float(ev.near_miss_side_m), float(e.max_lateral_accel_mps2),
        )  # fmt: skip


class RewardParams(NamedTuple):
    """The timeout and reward weights for the step kernel (see :class:`~envs.config.RewardConfig`);
    passed as a plain tuple like :class:`StepParams`."""

    timeout_s: float
    goal: float
    crash: float
    crash_base: float
    crash_offset: float
    crash_exponent: float
    near_miss: float
    near_miss_as_crash: bool  # the near-miss cost is near_miss x the crash penalty
    near_miss_front_m: float  # the reward's near-miss box around the ego footprint
    near_miss_back_m: float
    near_miss_side_m: float
    near_miss_min_speed_mps: float  # paid only while the ego is faster than this
    speed: float
    accelerate_cost: float  # action cost of ACCELERATE
    decelerate_cost: float  # action cost of DECELERATE (0 in the hybrid reward)
    off_road: float
    accelerate: int  # the ACCELERATE and DECELERATE action indices
    decelerate: int

    @staticmethod
    def of(config: SimConfig) -> RewardParams:
        rw = config.reward
        return RewardParams(
            float(config.timing.timeout_s), float(rw.goal), float(rw.crash),
            float(rw.crash_base), float(rw.crash_offset), float(rw.crash_exponent),
            float(rw.near_miss), bool(rw.near_miss_as_crash), float(rw.near_miss_front_m),
            float(rw.near_miss_back_m), float(rw.near_miss_side_m),
            float(rw.near_miss_min_speed_mps), float(rw.speed),
            float(rw.action_cost(Action.ACCELERATE)), float(rw.action_cost(Action.DECELERATE)),
            float(rw.off_road), int(Action.ACCELERATE), int(Action.DECELERATE),
        )  # fmt: skip

    def action_cost(self, acc: Any) -> Any:
        """The action cost (>= 0) of actions ``acc`` (an int or an int array)."""
        return np.where(
            acc == self.accelerate, self.accelerate_cost,
            np.where(acc == self.decelerate, self.decelerate_cost, 0.0),
        )  # fmt: skip
