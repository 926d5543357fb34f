"""Run episodes of any agent on the simulator and record each one to MCAP.

An agent is anything with ``name``, ``reset(scene)`` and ``act(state, obs) -> Decision``
(:class:`Agent`). Observation-only agents read ``obs`` and the static fields of ``state``
(route, layout); the oracle is privileged by design. ``run_episode`` drives one scene,
writes every decision to an :class:`~hyplan.recording.EpisodeWriter` when given one, and
keeps going when the agent fails: the failure becomes a safe action (decelerate, steer along
the route) and its reason is recorded (DEVELOPERS.md: the planner never crashes a run).
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from envs import Action, Simulator, WorldState, layout, pure_pursuit
from envs.control import OracleAgent, ReactiveAgent
from envs.scenarios import Scene
from envs.sim import Observation
from envs.state import AgentKind, Ego, Exo
from hyplan.recording import EpisodeWriter, RunWriter
from hyplan.version import code_version


@dataclass
class Decision:
    """One decision of an agent: the action and what to record with it.

    ``record`` may hold ``image`` (uint8 [84,84,3]), ``paths`` ({exo, ego}) and ``planner``
    ({stats, pi, tree}) as :class:`~hyplan.recording.EpisodeWriter` expects.
    """

    acc: int
    steer: float
    record: dict[str, Any] = field(default_factory=dict)


class Agent(Protocol):
    name: str

    def reset(self, scene: Scene) -> None: ...

    def act(self, state: WorldState, obs: Observation) -> Decision: ...


class ReactiveDriver:
    """The reference controller (pure pursuit + reactive speed rule) as an :class:`Agent`."""

    name = "reactive"

    def __init__(self, sim: Simulator) -> None:
        self._agent = ReactiveAgent(sim)
        self._prev: np.ndarray | None = None

    def reset(self, scene: Scene) -> None:
        self._prev = None

    def act(self, state: WorldState, obs: Observation) -> Decision:
        acc, steer = self._agent.act(state, obs, self._prev)
        self._prev = np.where(obs.visible[..., None], obs.exo_pos, np.nan)
        return Decision(int(acc[0]), float(steer[0]))


class OracleDriver:
    """The privileged oracle (exact look-ahead) as an :class:`Agent`."""

    name = "oracle"

    def __init__(self, sim: Simulator) -> None:
        self._agent = OracleAgent(sim)

    def reset(self, scene: Scene) -> None:
        pass

    def act(self, state: WorldState, obs: Observation) -> Decision:
        acc, steer = self._agent.act(state)
        return Decision(int(acc[0]), float(steer[0]))


@dataclass
class EpisodeResult:
    scene_id: str
    family: str
    method: str
    crash: bool
    near_miss: bool  # only in episodes without a crash
    goal: bool
    timeout: bool
    off_road: bool
    ttg_s: float | None
    steps: int
    ret: float
    exec_ms: float  # mean per decision, over decisions with a pedestrian visible (else all)
    fallbacks: int
    path: str | None = None


def layout_record(family: str, sim: Simulator) -> dict[str, Any]:
    """The static scene as the recorder's ``write_scene`` expects it."""
    lay = layout(family)
    return {
        "rects": lay.rects,
        "kinds": [n.upper() for n in lay.names],
        "route": lay.route,
        "goal": lay.goal,
        "ego_size": (sim.config.ego.length_m, sim.config.ego.width_m),
        "family": family,
    }


def _step_record(
    state: WorldState, obs: Observation, dec: Decision, res: Any, exec_ms: float, t_s: float
) -> dict[str, Any]:
    ego, exo = state.ego[0], res.state.exo[0]
    new = res.state.ego[0]
    rec: dict[str, Any] = {
        "ego": {
            "x": new[Ego.X], "y": new[Ego.Y], "yaw": new[Ego.YAW],
            "speed": new[Ego.SPEED], "steer": new[Ego.STEER],
        },
        "exo": {
            "x": exo[:, Exo.X], "y": exo[:, Exo.Y], "yaw": exo[:, Exo.YAW],
            "speed": exo[:, Exo.SPEED], "kind": exo[:, Exo.KIND].astype(int),
            "present": exo[:, Exo.PRESENT] > 0.5, "visible": obs.visible[0],
        },
        "action": {"acc": dec.acc, "steer": dec.steer},
        "reward": {k: float(v[0]) for k, v in res.components.items()},
        "events": {k: bool(v[0]) for k, v in res.events.items()},
        "exec_ms": exec_ms,
        "t_end_s": float(res.state.time_s[0]),
        "ped_visible": bool(
            (obs.visible[0] & (state.exo[0, :, Exo.KIND] == AgentKind.PEDESTRIAN)).any()
        ),
    }  # fmt: skip
    del ego, t_s
    rec.update(dec.record)
    return rec


def safe_decision(state: WorldState, sim: Simulator, reason: str) -> Decision:
    """Decelerate and steer along the route: the fallback when an agent fails."""
    steer = pure_pursuit(state.ego, state.route, sim.config.ego)
    return Decision(int(Action.DECELERATE), float(steer[0]), {"fallback": reason})


def run_episode(
    sim: Simulator,
    scene: Scene,
    agent: Agent,
    writer: EpisodeWriter | None = None,
) -> EpisodeResult:
    """Drive ``scene`` with ``agent`` until it ends; record each decision to ``writer``."""
    state = sim.reset([scene])
    obs = sim.observe(state)
    agent.reset(scene)
    if writer is not None:
        writer.write_scene(layout_record(scene.family, sim))
    flags = dict.fromkeys(("crash", "near_miss", "goal", "timeout", "off_road"), False)
    ret, steps, fallbacks = 0.0, 0, 0
    exec_all: list[float] = []
    exec_vis: list[float] = []
    while not state.done[0]:
        t0 = time.perf_counter()
        try:
            dec = agent.act(state, obs)
            if not (np.isfinite(dec.steer) and int(dec.acc) in (0, 1, 2)):
                raise ValueError(
                    f"agent returned an invalid action acc={dec.acc} steer={dec.steer}"
                )
            dec.steer = float(np.clip(dec.steer, -sim.config.ego.max_steer_rad,
                                      sim.config.ego.max_steer_rad))  # fmt: skip
        except Exception as exc:
            dec = safe_decision(state, sim, f"{type(exc).__name__}: {exc}")
            dec.record["traceback"] = traceback.format_exc(limit=3)
        exec_ms = 1e3 * (time.perf_counter() - t0)
        if "fallback" in dec.record:
            fallbacks += 1
        res = sim.step(state, np.array([dec.acc]), np.array([dec.steer]))
        seen = bool((obs.visible[0] & (state.exo[0, :, Exo.KIND] == AgentKind.PEDESTRIAN)).any())
        exec_all.append(exec_ms)
        if seen:
            exec_vis.append(exec_ms)
        if writer is not None:
            writer.write_step(
                float(state.time_s[0]), _step_record(state, obs, dec, res, exec_ms, 0)
            )
        for k in flags:
            flags[k] |= bool(res.events[k][0])
        ret += float(res.reward[0])
        steps += 1
        state = res.state
        obs = sim.observe(state)
    flags["near_miss"] &= not flags["crash"]
    result = EpisodeResult(
        scene_id=scene.scene_id,
        family=scene.family,
        method=agent.name,
        ttg_s=float(state.time_s[0]) if flags["goal"] else None,
        steps=steps,
        ret=ret,
        exec_ms=float(np.mean(exec_vis or exec_all)),
        fallbacks=fallbacks,
        path=str(writer.path) if writer is not None else None,
        **flags,
    )
    if writer is not None:
        writer.close({"fallbacks": fallbacks})
    return result


def make_agent(name: str, sim: Simulator) -> Agent:
    """The agents this module knows; planners register theirs in :data:`AGENTS`."""
    try:
        factory = AGENTS[name]
    except KeyError:
        raise ValueError(f"unknown agent {name!r}; allowed: {', '.join(AGENTS)}") from None
    return factory(sim)


AGENTS: dict[str, Callable[[Simulator], Agent]] = {
    "reactive": ReactiveDriver,
    "oracle": OracleDriver,
}


def default_run_dir(prefix: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{prefix}-{stamp}"


def run_scenes(
    scenes: Iterable[Scene],
    agent: Agent,
    sim: Simulator,
    run_dir: Path | None = None,
    seed: int = 0,
    split: str = "test",
    progress: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Run and record every scene; a run folder gets a manifest with config and version."""
    scenes = list(scenes)
    run = None
    if run_dir is not None:
        run = RunWriter(
            run_dir,
            {
                "code_version": code_version(),
                "config": dataclasses.asdict(sim.config),
                "methods": [agent.name],
                "split": split,
                "seed": seed,
                "scenes": len(scenes),
            },
            exist_ok=True,
            pedestrian_kinds={int(AgentKind.PEDESTRIAN)},
        )
    out = []
    for sc in scenes:
        writer = None
        if run is not None:
            writer = run.episode(
                {"method": agent.name, "scene_id": sc.scene_id, "scenario": sc.family,
                 "split": sc.split, "seed": seed},
                overwrite=True,
            )  # fmt: skip
        try:
            r = run_episode(sim, sc, agent, writer)
        except BaseException:
            if writer is not None:
                writer.abort("run interrupted")
            raise
        out.append(r)
        if progress is not None:
            progress(r)
    return out
