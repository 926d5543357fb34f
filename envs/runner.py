"""The one episode loop: drive a scene with any decision function, never crash the run.

``run_episode`` steps the simulator with the actions of ``act(state, obs, history)`` until
the episode ends, keeps the exo observation history exactly as :class:`envs.CTS2Env` does,
turns a failing or invalid decision into a safe one (decelerate, steer along the route) with
the reason recorded, and hands every step to an optional ``on_step`` callback (recording).
The reference agents, the planners' baselines and hyplan's recorded rollouts all use it.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from envs.actions import Action
from envs.control import OracleAgent, ReactiveAgent, pure_pursuit
from envs.scenarios import Scene
from envs.sim import EVENT_NAMES, Observation, Simulator, StepResult
from envs.state import AgentKind, Exo, WorldState


@dataclass
class EpisodeOutcome:
    """How an episode ended (REFERENCE.md 1: near miss only in episodes without a crash)."""

    scene_id: str
    family: str
    crash: bool
    near_miss: bool
    goal: bool
    timeout: bool
    off_road: bool
    ttg_s: float | None
    steps: int
    ret: float
    exec_ms: float  # mean per decision over decisions with a pedestrian visible (else all)
    fallbacks: int = 0
    method: str = ""
    path: str | None = None
    # Planning effort (paper Table II), mean over the decisions a planner made: PT, PTN, PTD,
    # BNN, OBF, NNET; empty for agents without a planner (filled by hyplan.rollout).
    effort: dict[str, float] = field(default_factory=dict)


class ObservationHistory:
    """The last ``H`` observed exo positions and visibilities, oldest first (as CTS2Env)."""

    def __init__(self, history_len: int, max_exo: int) -> None:
        self.pos = np.zeros((history_len, max_exo, 2))
        self.visible = np.zeros((history_len, max_exo), bool)

    def push(self, obs: Observation) -> None:
        self.pos = np.roll(self.pos, -1, axis=0)
        self.visible = np.roll(self.visible, -1, axis=0)
        self.pos[-1] = obs.exo_pos[0]
        self.visible[-1] = obs.visible[0]

    def previous(self) -> np.ndarray:
        """``[1, N, 2]`` positions one decision ago, NaN where not seen then."""
        return np.where(self.visible[-2, :, None], self.pos[-2], np.nan)[None]


@dataclass
class StepInfo:
    """What happened in one decision (handed to ``on_step``)."""

    index: int
    state: WorldState  # before the step
    obs: Observation  # what the agent saw
    acc: int
    steer: float
    record: dict[str, Any]  # the agent's record (plus "fallback" when one was used)
    result: StepResult
    exec_ms: float
    ped_visible: bool


ActFn = Callable[[WorldState, Observation, ObservationHistory], tuple[int, float, dict[str, Any]]]


def safe_action(state: WorldState, sim: Simulator) -> tuple[int, float]:
    """Decelerate and steer along the route: the fallback when a decision fails."""
    steer = pure_pursuit(state.ego, state.route, sim.config.ego)
    return int(Action.DECELERATE), float(steer[0])


def run_episode(
    sim: Simulator,
    scene: Scene,
    act: ActFn,
    on_step: Callable[[StepInfo], None] | None = None,
    max_steps: int | None = None,
) -> EpisodeOutcome:
    """Drive one episode of ``scene``; see the module docstring."""
    cfg = sim.config
    state = sim.reset([scene])
    obs = sim.observe(state)
    hist = ObservationHistory(cfg.perception.history_len, cfg.max_exo)
    hist.push(obs)
    flags = dict.fromkeys(EVENT_NAMES, False)
    ret, steps, fallbacks = 0.0, 0, 0
    exec_all: list[float] = []
    exec_seen: list[float] = []
    limit = cfg.timing.max_decisions if max_steps is None else max_steps
    max_steer = cfg.ego.max_steer_rad
    while not state.done[0] and steps < limit:
        t0 = time.perf_counter()
        try:
            acc, steer, record = act(state, obs, hist)
            acc, steer = int(acc), float(steer)
            if acc not in (0, 1, 2) or not np.isfinite(steer):
                raise ValueError(f"invalid action acc={acc} steer={steer}")
            steer = float(np.clip(steer, -max_steer, max_steer))
        except Exception as exc:
            acc, steer = safe_action(state, sim)
            record = {
                "fallback": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=3),
            }
        exec_ms = 1e3 * (time.perf_counter() - t0)
        fallbacks += "fallback" in record
        seen = bool((obs.visible[0] & (state.exo[0, :, Exo.KIND] == AgentKind.PEDESTRIAN)).any())
        exec_all.append(exec_ms)
        if seen:
            exec_seen.append(exec_ms)
        res = sim.step(state, np.array([acc], np.int64), np.array([steer]))
        if on_step is not None:
            on_step(StepInfo(steps, state, obs, acc, steer, record, res, exec_ms, seen))
        for k in flags:
            flags[k] |= bool(res.events[k][0])
        ret += float(res.reward[0])
        steps += 1
        state = res.state
        obs = sim.observe(state)
        hist.push(obs)
    flags["near_miss"] &= not flags["crash"]
    return EpisodeOutcome(
        scene_id=scene.scene_id,
        family=scene.family,
        ttg_s=float(state.time_s[0]) if flags["goal"] else None,
        steps=steps,
        ret=ret,
        exec_ms=float(np.mean(exec_seen or exec_all or [0.0])),
        fallbacks=fallbacks,
        **flags,
    )


def reference_act(sim: Simulator, agent: str) -> ActFn:
    """The decision function of a reference agent: 'reactive' or 'oracle' (privileged)."""
    if agent == "reactive":
        reactive = ReactiveAgent(sim)

        def act_reactive(state: WorldState, obs: Observation, hist: ObservationHistory):
            a, s = reactive.act(state, obs, hist.previous())
            return int(a[0]), float(s[0]), {}

        return act_reactive
    if agent == "oracle":
        oracle = OracleAgent(sim)

        def act_oracle(state: WorldState, obs: Observation, hist: ObservationHistory):
            a, s = oracle.act(state)
            return int(a[0]), float(s[0]), {}

        return act_oracle
    raise ValueError(f"unknown agent {agent!r}; allowed: reactive, oracle")
