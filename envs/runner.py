"""Run whole episodes of the reference agents on the batched simulator.

Used by ``hyplan simulate`` and the tests; the planners bring their own runners.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from envs.control import OracleAgent, ReactiveAgent
from envs.scenarios import Scene
from envs.sim import Simulator
from envs.state import Ego


@dataclass
class EpisodeOutcome:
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
    exec_ms: float
    trajectory: list[np.ndarray] = field(default_factory=list, repr=False)


def run_episode(
    sim: Simulator, scene: Scene, agent: str, keep_trajectory: bool = False
) -> EpisodeOutcome:
    """One episode of ``agent`` ('reactive' or 'oracle') on ``scene``."""
    state = sim.reset([scene])
    reactive = ReactiveAgent(sim) if agent == "reactive" else None
    oracle = OracleAgent(sim) if agent == "oracle" else None
    if reactive is None and oracle is None:
        raise ValueError(f"unknown agent {agent!r}; allowed: reactive, oracle")
    obs = sim.observe(state)
    prev = np.where(obs.visible[..., None], obs.exo_pos, np.nan)
    flags = dict(crash=False, near_miss=False, goal=False, timeout=False, off_road=False)
    ret, steps, exec_s = 0.0, 0, 0.0
    traj = [state.ego[0].copy()] if keep_trajectory else []
    while not state.done[0]:
        t0 = time.perf_counter()
        if reactive is not None:
            acc, steer = reactive.act(state, obs, prev)
        else:
            assert oracle is not None
            acc, steer = oracle.act(state)
        exec_s += time.perf_counter() - t0
        res = sim.step(state, acc, steer)
        for k in flags:
            flags[k] |= bool(res.events[k][0])
        ret += float(res.reward[0])
        steps += 1
        state = res.state
        prev = np.where(obs.visible[..., None], obs.exo_pos, np.nan)
        obs = sim.observe(state)
        if keep_trajectory:
            traj.append(state.ego[0].copy())
    flags["near_miss"] &= not flags["crash"]
    return EpisodeOutcome(
        scene_id=scene.scene_id,
        family=scene.family,
        ttg_s=float(state.time_s[0]) if flags["goal"] else None,
        steps=steps,
        ret=ret,
        exec_ms=1e3 * exec_s / max(steps, 1),
        trajectory=traj,
        **flags,
    )


@dataclass
class ScenarioSummary:
    family: str
    episodes: int
    crash_pct: float
    near_miss_pct: float
    goal_pct: float
    ttg_s: float | None


def summarise(outcomes: Iterable[EpisodeOutcome]) -> list[ScenarioSummary]:
    """Per-family crash %, near-miss % (no-crash episodes), goal % and TTG over goal episodes."""
    by: dict[str, list[EpisodeOutcome]] = {}
    for o in outcomes:
        by.setdefault(o.family, []).append(o)
    out = []
    for fam, eps in by.items():
        ttg = [o.ttg_s for o in eps if o.ttg_s is not None]
        out.append(
            ScenarioSummary(
                fam,
                len(eps),
                100.0 * np.mean([o.crash for o in eps]),
                100.0 * np.mean([o.near_miss for o in eps]),
                100.0 * np.mean([o.goal for o in eps]),
                float(np.mean(ttg)) if ttg else None,
            )
        )
    return out


def run_many(
    scenes: list[Scene],
    agent: str,
    sim: Simulator | None = None,
    progress: Callable[[EpisodeOutcome], None] | None = None,
) -> list[EpisodeOutcome]:
    sim = sim or Simulator()
    out = []
    for sc in scenes:
        o = run_episode(sim, sc, agent)
        out.append(o)
        if progress is not None:
            progress(o)
    return out


_ = Ego
