"""The one episode loop: every method, every caller (evaluation, demo, validation, benches).

``run_episode`` steps the simulator with an :class:`~hyplan.agents.base.Agent`'s decisions
until the episode ends, keeps the exo observation history exactly as :class:`envs.CTS2Env`
does, turns a failing or invalid decision into the safe action (decelerate, steer along the
route) with the reason recorded, and writes every decision to an MCAP
:class:`~hyplan.recording.EpisodeWriter` when given one. ``run_scenes`` does that for a list
of scenes into a run folder with its manifest (config, code version, methods, split).
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from envs.actions import NUM_ACTIONS, Action
from envs.control import safe_steer
from envs.scenarios import CAR_LENGTH_M, CAR_WIDTH_M, PEDESTRIAN_SIZE_M, Scene, layout
from envs.sim import EVENT_NAMES, Simulator
from envs.state import AgentKind, Exo, WorldState
from hyplan.agents.base import (
    Agent,
    AgentObservation,
    Decision,
    EpisodeOutcome,
    ObservationHistory,
    StepRecord,
)
from hyplan.keys import PLANNER_STATS
from hyplan.recording import EpisodeWriter, RunWriter, load_manifest, scene_parameters
from hyplan.recording.outcome import roll_up_events, visible_mean
from hyplan.version import code_version

__all__ = [
    "default_run_dir",
    "layout_record",
    "open_run",
    "record_episode",
    "run_episode",
    "run_scenes",
    "safe_action",
    "warm_up",
]

StepCallback = Callable[[StepRecord, Decision], None]


def safe_action(state: WorldState, sim: Simulator) -> tuple[int, float]:
    """Decelerate and steer along the route: the fallback when a decision fails."""
    return int(Action.DECELERATE), safe_steer(state.ego[0], state.route[0], sim.config.ego)


_EXO_SIZE_M: dict[AgentKind, tuple[float, float]] = {
    AgentKind.PEDESTRIAN: (PEDESTRIAN_SIZE_M, PEDESTRIAN_SIZE_M),
    AgentKind.CAR: (CAR_LENGTH_M, CAR_WIDTH_M),
}
"""(length, width) [m] of the simulator's agents of each kind (``Simulator.reset``'s rows)."""


def layout_record(scene: Scene, sim: Simulator) -> dict[str, Any]:
    """The static scene as the recorder's ``write_scene`` takes it, with the scene's
    parameters (what the file holds), the ego's size and the exo kinds (the name of each
    ``exo.kind`` int and its agents' size), so a replay needs nothing of ``envs``."""
    lay = layout(scene.family)
    return {
        "rects": lay.rects,
        "kinds": [n.upper() for n in lay.names],
        "route": lay.route,
        "goal": lay.goal,
        "ego_size": (sim.config.ego.length_m, sim.config.ego.width_m),
        "exo_kinds": [(k.name, *_EXO_SIZE_M[k]) for k in AgentKind],
        "family": scene.family,
        "scene": scene_parameters(scene),
    }


def _decide(agent: Agent, obs: AgentObservation, state: WorldState, sim: Simulator) -> Decision:
    """The agent's decision, or the safe action with the reason when it fails."""
    max_steer = sim.config.ego.max_steer_rad
    try:
        dec = agent.act(obs)
        acc, steer = int(dec.acc), float(dec.steer)
        if not 0 <= acc < NUM_ACTIONS or not np.isfinite(steer):
            raise ValueError(f"invalid action acc={acc} steer={steer}")
        dec.acc, dec.steer = acc, float(np.clip(steer, -max_steer, max_steer))
        return dec
    except Exception as exc:
        acc, steer = safe_action(state, sim)
        return Decision(
            acc, steer, fallback=f"{type(exc).__name__}: {exc}",
            info={"traceback": traceback.format_exc(limit=3)},
        )  # fmt: skip


def run_episode(
    sim: Simulator,
    scene: Scene,
    agent: Agent,
    writer: EpisodeWriter | None = None,
    on_step: StepCallback | None = None,
    max_steps: int | None = None,
    seed: int | None = None,
) -> EpisodeOutcome:
    """Drive one episode of ``scene`` with ``agent``; see the module docstring.

    Args:
        writer: records the scene and every decision, and is closed at the end.
        on_step: called with each decision's record and the agent's decision.
        max_steps: stop after this many decisions (default: the 25 s timeout's count).
        seed: the agent's seed for this episode (default: its own).
    """
    cfg = sim.config
    agent.reset(scene, seed)
    state = sim.reset([scene])
    obs = sim.observe(state)
    hist = ObservationHistory(cfg.perception.history_len, cfg.max_exo)
    hist.push(obs)
    if writer is not None:
        writer.write_scene(layout_record(scene, sim))
    flags = dict.fromkeys(EVENT_NAMES, False)
    # Table II's per-episode means, like exec ms: over the decisions with a pedestrian
    # visible (hyplan.recording.outcome.visible_mean).
    effort: dict[str, list[float]] = {name: [] for name in PLANNER_STATS}
    ret, steps, fallbacks = 0.0, 0, 0
    exec_ms_all: list[float] = []
    seen_all: list[bool] = []
    limit = cfg.timing.max_decisions if max_steps is None else max_steps
    while not state.done[0] and steps < limit:
        t0 = time.perf_counter()
        view = AgentObservation.from_history(scene.family, state, obs, hist)
        dec = _decide(agent, view, state, sim)
        exec_ms = 1e3 * (time.perf_counter() - t0)
        fallbacks += bool(dec.fallback)
        seen = bool((obs.visible[0] & (state.exo[0, :, Exo.KIND] == AgentKind.PEDESTRIAN)).any())
        stats = dec.planner.stats if dec.planner is not None else {}
        for name in effort:
            effort[name].append(float(stats.get(name, np.nan)))
        exec_ms_all.append(exec_ms)
        seen_all.append(seen)
        res = sim.step(state, np.array([dec.acc], np.int64), np.array([dec.steer]))
        if writer is not None or on_step is not None:
            rec = StepRecord.from_step(
                float(state.time_s[0]), dec, res.state, obs.visible[0], res.components,
                res.events, exec_ms, seen,
            )  # fmt: skip
            if writer is not None:
                writer.write_step(rec.t_s, rec.as_mapping())
            if on_step is not None:
                on_step(rec, dec)
        for k in flags:
            flags[k] |= bool(res.events[k][0])
        ret += float(res.reward[0])
        steps += 1
        state = res.state
        obs = sim.observe(state)
        hist.push(obs)
    outcome = roll_up_events(flags)
    planned = {k: v for k, v in effort.items() if np.isfinite(v).any()}
    out = EpisodeOutcome(
        scene_id=scene.scene_id,
        family=scene.family,
        ttg_s=float(state.time_s[0]) if outcome.goal else None,
        steps=steps,
        ret=ret,
        exec_ms=visible_mean(exec_ms_all, seen_all),
        fallbacks=fallbacks,
        method=agent.name,
        effort={k: visible_mean(v, seen_all) for k, v in planned.items()},
        **outcome.as_dict(),
    )
    if writer is not None:
        out.path = str(writer.path)
        writer.close({"fallbacks": out.fallbacks})
    return out


def warm_up(agent: Agent, scene: Scene, sim: Simulator) -> None:
    """One untimed, unrecorded decision on ``scene``'s first observation, so that the first
    timed decision of a run does not include numba compilation (PT 669 ms otherwise).

    Only for agents that compile something: a planner's ``plan`` (IS-DESPOT* agents:
    perception, belief, search kernels), an agent's own ``warm_up(scene)``, or ``act`` of
    an agent that sets ``warm_up_act`` (the learners: torch's first calls). It uses the
    agent's hand-made search bounds, not HyPlan's per-act critic state, and is followed by
    ``agent.reset()``, so the real episodes (each starts with its own ``reset``, which
    re-seeds the generator and clears belief, path and counters) see the same state and RNG
    as without it. Never raises: a failing warm-up only leaves the compilation to the run.
    """
    own = getattr(agent, "warm_up", None)
    plan = getattr(agent, "plan", None)
    if plan is None and getattr(agent, "warm_up_act", False):
        plan = agent.act  # a network agent: its first forward pass is slow
    if own is None and plan is None:
        return
    try:
        if own is not None:
            own(scene)
        else:
            cfg = sim.config
            agent.reset(scene, None)
            state = sim.reset([scene])
            obs = sim.observe(state)
            hist = ObservationHistory(cfg.perception.history_len, cfg.max_exo)
            hist.push(obs)
            plan(AgentObservation.from_history(scene.family, state, obs, hist))
            # and once with a pedestrian in view (other code paths): drive on until one is
            for _ in range(cfg.timing.max_decisions):
                ped = state.exo[0, :, Exo.KIND] == AgentKind.PEDESTRIAN
                if state.done[0] or (obs.visible[0] & ped).any():
                    break
                acc, steer = int(Action.ACCELERATE), safe_action(state, sim)[1]
                state = sim.step(state, np.array([acc], np.int64), np.array([steer])).state
                obs = sim.observe(state)
                hist.push(obs)
            if not state.done[0]:
                plan(AgentObservation.from_history(scene.family, state, obs, hist))
    except Exception:
        pass
    finally:
        agent.reset(None, None)


def default_run_dir(prefix: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{prefix}-{stamp}"


RUN_WRITER_OPTIONS: dict[str, Any] = {"pedestrian_kinds": {int(AgentKind.PEDESTRIAN)}}
"""The episode writers' options of every run folder."""


def agent_settings(agent: Agent) -> dict[str, Any]:
    """What a table of the methods states beside an agent's config (the manifest's
    ``agent_settings``): how it chooses its action (``agent.action_rule``) and the files it
    loaded (``agent.files``: role -> path, e.g. checkpoint, calibration, predictor), each by
    name with the first 12 hex digits of its sha256. Empty for an agent without them."""
    import hashlib

    out: dict[str, Any] = {}
    rule = getattr(agent, "action_rule", None)
    if rule is not None:
        out["action"] = str(rule)
    files = {}
    for role, path in (getattr(agent, "files", None) or {}).items():
        p = Path(path)
        digest = hashlib.sha256(p.read_bytes()).hexdigest()[:12] if p.is_file() else None
        files[role] = {"file": p.name, "sha256": digest}
    if files:
        out["files"] = files
    return out


def open_run(
    run_dir: Path,
    agents: Iterable[Agent],
    sim: Simulator,
    split: str,
    seed: int,
    num_scenes: int,
    extra: dict[str, Any] | None = None,
) -> RunWriter:
    """The run folder's writer, its manifest updated for ``agents`` (config, code version,
    methods, split, seed, each method's settings and training days; ``extra`` keys added).

    Several methods may share a run folder (the demo, ``hyplan evaluate --all``): the other
    methods' entries are kept.
    """
    agents = list(agents)
    names = [a.name for a in agents]
    old = load_manifest(run_dir) or {}
    methods = [m for m in old.get("methods", []) if m not in names] + names
    days = dict(old.get("training_days") or {})
    settings = dict(old.get("agent_configs") or {})
    recorded = dict(old.get("agent_settings") or {})
    for agent in agents:
        recorded[agent.name] = agent_settings(agent)  # action rule, files and their sha256
        if getattr(agent, "training_days", None) is not None:
            days[agent.name] = agent.training_days  # type: ignore[attr-defined]
        # Each method's own settings (as built, --set options included), for reproduction.
        agent_cfg = getattr(agent, "config", None)
        if dataclasses.is_dataclass(agent_cfg) and not isinstance(agent_cfg, type):
            settings[agent.name] = dataclasses.asdict(agent_cfg)
    return RunWriter(
        run_dir,
        {
            "code_version": code_version(),
            "config": dataclasses.asdict(sim.config),
            "methods": methods,
            "split": split,
            **({"training_days": days} if days else {}),
            **({"agent_configs": settings} if settings else {}),
            "agent_settings": recorded,
            "seed": seed,
            "scenes": num_scenes,
            **(extra or {}),
        },
        exist_ok=True,
        **RUN_WRITER_OPTIONS,
    )


def record_episode(
    run: RunWriter | None, scene: Scene, agent: Agent, sim: Simulator, seed: int = 0
) -> EpisodeOutcome:
    """One episode of ``scene`` into ``run`` (replacing an earlier file of the same method,
    scene and seed); an interrupted episode leaves a file marked aborted, never a result."""
    writer = None
    if run is not None:
        writer = run.episode(
            {"method": agent.name, "scene_id": scene.scene_id, "scenario": scene.family,
             "split": scene.split, "seed": seed},
            overwrite=True,
        )  # fmt: skip
    try:
        return run_episode(sim, scene, agent, writer, seed=seed)
    except BaseException:
        if writer is not None:
            writer.abort("run interrupted")
        raise


def run_scenes(
    scenes: Iterable[Scene],
    agent: Agent,
    sim: Simulator,
    run_dir: Path | None = None,
    seed: int = 0,
    split: str = "test",
    progress: Callable[[EpisodeOutcome], None] | None = None,
) -> list[EpisodeOutcome]:
    """Run and record every scene; a run folder gets a manifest with config and version."""
    scenes = list(scenes)
    run = None
    if run_dir is not None:
        run = open_run(run_dir, [agent], sim, split, seed, len(scenes))
    out = []
    try:
        if scenes:
            warm_up(agent, scenes[0], sim)
        for sc in scenes:
            r = record_episode(run, sc, agent, sim, seed)
            out.append(r)
            if progress is not None:
                progress(r)
    finally:
        if run is not None:
            run.close()  # the folder's lock
    return out
