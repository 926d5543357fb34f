"""Exo-agent path prediction for the path planner's costmap (paper Alg. 1, line "MABP").

HyPlan predicts the observed exo agents' paths with AutoBots (Girgis et al. 2021) and draws
them into the costmap. This module fixes the interface every predictor fills,
:class:`TrajectoryPredictor` (with the optional :class:`PredictionContext` of histories a
learned predictor reads), and gives the constant-velocity baseline: the pipeline's default
and the fallback of :class:`planners.path.autobots.AutobotsPredictor`.

Shapes: ``N`` agents, ``T`` predicted steps, ``H`` history steps (oldest first). Agents the
ego does not see get NaN paths, so a costmap draws nothing for them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "ConstantVelocityPredictor",
    "PredictionContext",
    "TrajectoryPredictor",
    "named_predictor",
    "register_predictor",
    "velocity_from_history",
]


@dataclass(frozen=True)
class PredictionContext:
    """What a learned predictor sees beyond the agents' current state (one decision).

    Attributes:
        history: ``[H, N, 2]`` m, the exo positions observed at the last ``H`` decisions,
            oldest first, last row = now (any value where not visible).
        history_visible: ``[H, N]`` bool, whether each history sample was observed.
        ego_history: ``[He, 2]`` m, the ego's positions at the last ``He >= 1`` decisions,
            oldest first, last row = now (shorter at the start of an episode).
        ego_yaw: rad, the ego's heading now.
        ego_speed: m/s, the ego's speed now.
        dt_s: s, time between history rows (the decision time).
    """

    history: np.ndarray
    history_visible: np.ndarray
    ego_history: np.ndarray
    ego_yaw: float
    ego_speed: float
    dt_s: float


@runtime_checkable
class TrajectoryPredictor(Protocol):
    """Predicts the paths of ``N`` exo agents from their current state (and, optionally,
    their history and the ego's: :class:`PredictionContext`)."""

    def predict(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        visible: np.ndarray,
        horizon_steps: int,
        dt_s: float,
        *,
        context: PredictionContext | None = None,
    ) -> np.ndarray:
        """Predicted positions.

        Args:
            positions: ``[N, 2]`` m, current positions.
            velocities: ``[N, 2]`` m/s, current velocities.
            visible: ``[N]`` bool, whether the ego observes each agent now.
            horizon_steps: ``T``, number of predicted steps.
            dt_s: time between predicted steps, s.
            context: the histories a learned predictor needs; predictors that do not use
                them (constant velocity) ignore it.
        Returns:
            ``[N, T, 2]`` m, the positions at times ``dt_s, 2 dt_s, ..., T dt_s``; NaN for
            agents that are not visible.
        """
        ...


def velocity_from_history(
    history: np.ndarray, history_valid: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity of each agent by a backward finite difference over its two latest valid samples.

    Using the two *latest valid* samples (not just the last two rows) keeps an estimate for
    an agent that was occluded for a step; the gap between them sets the time difference.

    Args:
        history: ``[H, N, 2]`` m, positions oldest first, one row every ``dt_s``.
        history_valid: ``[H, N]`` bool, whether each sample was observed.
        dt_s: time between history rows, s (> 0).
    Returns:
        ``(velocities [N, 2] m/s, known [N] bool)``; agents with fewer than two valid
        samples get zero velocity and ``known = False``.
    """
    history = np.asarray(history, dtype=np.float64)
    valid = np.asarray(history_valid, dtype=bool)
    if history.ndim != 3 or history.shape[-1] != 2 or history.shape[:2] != valid.shape:
        raise ValueError(f"history {history.shape} does not match history_valid {valid.shape}")
    if dt_s <= 0.0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    h_len, n = valid.shape
    steps = np.arange(h_len)[:, None]
    # Index of the latest valid row, then of the latest valid row before it (-1 if none).
    last = np.where(valid, steps, -1).max(axis=0)
    before = np.where(valid & (steps < last[None, :]), steps, -1).max(axis=0)
    known = before >= 0
    agents = np.arange(n)
    p_last = history[np.maximum(last, 0), agents]
    p_before = history[np.maximum(before, 0), agents]
    gap_s = np.maximum(last - before, 1)[:, None] * dt_s
    velocities = np.where(known[:, None], (p_last - p_before) / gap_s, 0.0)
    return velocities, known


@dataclass(frozen=True)
class ConstantVelocityPredictor:
    """``p(t) = p + v t``: the simplest predictor, exact for the benchmark's walking pedestrians
    between their phase changes."""

    def predict(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        visible: np.ndarray,
        horizon_steps: int,
        dt_s: float,
        *,
        context: PredictionContext | None = None,
    ) -> np.ndarray:
        """See :meth:`TrajectoryPredictor.predict`; ``[N, T, 2]`` m, NaN where not visible
        (``context`` is ignored)."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        velocities = np.asarray(velocities, dtype=np.float64).reshape(-1, 2)
        visible = np.asarray(visible, dtype=bool).reshape(-1)
        times = dt_s * np.arange(1, horizon_steps + 1, dtype=np.float64)
        paths = positions[:, None, :] + velocities[:, None, :] * times[None, :, None]
        paths[~visible] = np.nan
        return paths


_FACTORIES: dict[str, Callable[[], TrajectoryPredictor]] = {
    "cv": ConstantVelocityPredictor,
}


def register_predictor(name: str, factory: Callable[[], TrajectoryPredictor]) -> None:
    """Make ``PipelineConfig(predictor=name)`` build its predictor with ``factory()``.

    ``hyplan`` registers ``"autobots"`` (its shipped checkpoint) on import: the weights'
    file format lives there, and ``planners`` does not import ``hyplan``.
    """
    _FACTORIES[str(name)] = factory


def named_predictor(name: str) -> TrajectoryPredictor:
    """The predictor registered as ``name``; ValueError naming the registered ones."""
    try:
        factory = _FACTORIES[name]
    except KeyError:
        hint = " (import hyplan to register 'autobots')" if name == "autobots" else ""
        raise ValueError(f"unknown predictor {name!r}; registered: "
                         f"{', '.join(map(repr, _FACTORIES))}{hint}") from None  # fmt: skip
    return factory()
