"""Run episodes of any agent on the simulator and record each one to MCAP.

An agent is anything with ``name``, ``reset(scene)`` and ``act(state, obs) -> Decision``
(:class:`Agent`). Observation-only agents read ``obs`` and the static fields of ``state``
(route, layout); the oracle is privileged by design. ``run_episode`` drives one scene with
the one episode loop of :mod:`envs.runner` (which turns a failing agent's decision into a
safe action and records why), writing every decision to an
:class:`~hyplan.recording.EpisodeWriter` when given one.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from envs import Simulator, WorldState, layout
from envs.control import OracleAgent, ReactiveAgent
from envs.runner import EpisodeOutcome, ObservationHistory, StepInfo
from envs.runner import run_episode as run_loop
from envs.scenarios import Scene
from envs.sim import Observation
from envs.state import AgentKind, Ego, Exo
from hyplan.recording import EpisodeWriter, RunWriter, load_manifest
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

    def act(self, state: WorldState, obs: Observation, hist: ObservationHistory) -> Decision:
        """``hist``: the episode loop's exo observation history (as CTS2Env keeps it)."""
        ...


class ReactiveDriver:
    """The reference controller (pure pursuit + reactive speed rule) as an :class:`Agent`."""

    name = "reactive"

    def __init__(self, sim: Simulator) -> None:
        self._agent = ReactiveAgent(sim)

    def reset(self, scene: Scene) -> None:
        pass

    def act(self, state: WorldState, obs: Observation, hist: ObservationHistory) -> Decision:
        acc, steer = self._agent.act(state, obs, hist.previous())
        return Decision(int(acc[0]), float(steer[0]))


class OracleDriver:
    """The privileged oracle (exact look-ahead) as an :class:`Agent`."""

    name = "oracle"

    def __init__(self, sim: Simulator) -> None:
        self._agent = OracleAgent(sim)

    def reset(self, scene: Scene) -> None:
        pass

    def act(self, state: WorldState, obs: Observation, hist: ObservationHistory) -> Decision:
        acc, steer = self._agent.act(state)
        return Decision(int(acc[0]), float(steer[0]))


EpisodeResult = EpisodeOutcome  # the one outcome record lives in envs.runner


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


def _step_record(info: StepInfo) -> dict[str, Any]:
    """One decision as the recorder's ``write_step`` expects it."""
    res = info.result
    new, exo = res.state.ego[0], res.state.exo[0]
    rec: dict[str, Any] = {
        "ego": {
            "x": new[Ego.X], "y": new[Ego.Y], "yaw": new[Ego.YAW],
            "speed": new[Ego.SPEED], "steer": new[Ego.STEER],
        },
        "exo": {
            "x": exo[:, Exo.X], "y": exo[:, Exo.Y], "yaw": exo[:, Exo.YAW],
            "speed": exo[:, Exo.SPEED], "kind": exo[:, Exo.KIND].astype(int),
            "present": exo[:, Exo.PRESENT] > 0.5, "visible": info.obs.visible[0],
        },
        "action": {"acc": info.acc, "steer": info.steer},
        "reward": {k: float(v[0]) for k, v in res.components.items()},
        "events": {k: bool(v[0]) for k, v in res.events.items()},
        "exec_ms": info.exec_ms,
        "t_end_s": float(res.state.time_s[0]),
        "ped_visible": info.ped_visible,
    }  # fmt: skip
    rec.update({k: v for k, v in info.record.items() if k != "traceback"})
    return rec


def run_episode(
    sim: Simulator,
    scene: Scene,
    agent: Agent,
    writer: EpisodeWriter | None = None,
) -> EpisodeOutcome:
    """Drive ``scene`` with ``agent`` (``envs.runner``'s loop); record each decision."""
    agent.reset(scene)
    effort: dict[str, list[float]] = {name: [] for name in _STAT_NAMES}

    def act(state: WorldState, obs: Observation, hist: ObservationHistory):
        dec = agent.act(state, obs, hist)
        planner = dec.record.get("planner") if isinstance(dec.record, dict) else None
        stats = planner.get("stats") if isinstance(planner, dict) else None
        if isinstance(stats, dict):  # planner_record's form: Table II names
            for name in effort:
                if name in stats:
                    effort[name].append(float(stats[name]))
        return dec.acc, dec.steer, dec.record

    on_step = None
    if writer is not None:
        writer.write_scene(layout_record(scene.family, sim))

        def on_step(info: StepInfo) -> None:
            writer.write_step(float(info.state.time_s[0]), _step_record(info))

    out = run_loop(sim, scene, act, on_step)
    out.method = agent.name
    out.effort = {k: float(np.mean(v)) for k, v in effort.items() if v}
    if writer is not None:
        out.path = str(writer.path)
        writer.close({"fallbacks": out.fallbacks})
    return out


_STAT_NAMES = {"PT": "pt_ms", "PTN": "ptn", "PTD": "ptd", "BNN": "bnn", "OBF": "obf",
               "NNET": "nnet_ms"}  # fmt: skip


def planner_record(rec: dict[str, Any]) -> dict[str, Any]:
    """A planner agent's record (``planners.isdespotp``) in the recorder's step format.

    The belief tree becomes the recorder's fields (``TREE_FIELDS``): ``pruned`` marks the
    unexpanded nodes below the root whose bound gap had closed (vertical pruning), and
    ``on_chosen_path`` the nodes of the search's greedy path.
    """
    out: dict[str, Any] = {}
    if rec.get("image") is not None:
        out["image"] = rec["image"]
    paths: dict[str, Any] = {}
    if rec.get("exo_paths") is not None:
        paths["exo"] = np.nan_to_num(np.asarray(rec["exo_paths"], dtype=float))
    if rec.get("planned_path") is not None:
        paths["ego"] = np.asarray(rec["planned_path"], dtype=float)[:, :2]
    if paths:
        out["paths"] = paths
    stats = rec.get("stats")
    if isinstance(stats, dict):
        planner: dict[str, Any] = {
            "stats": {k: float(stats[v]) for k, v in _STAT_NAMES.items() if v in stats},
            "pi": np.asarray(rec.get("pi"), dtype=float),
        }
        tree = rec.get("tree")
        if isinstance(tree, dict) and len(tree.get("parent", ())):
            n = len(tree["parent"])
            chosen = np.zeros(n, bool)
            path_nodes = np.asarray(rec.get("path_nodes", []), dtype=np.int64)
            chosen[path_nodes[(path_nodes >= 0) & (path_nodes < n)]] = True
            gap = np.asarray(tree["upper"]) - np.asarray(tree["lower"])
            pruned = (~np.asarray(tree["expanded"], bool)) & (gap <= rec.get("prune_gap", 1e-9))
            pruned &= np.asarray(tree["depth"]) > 0
            planner["tree"] = {
                "parent": tree["parent"], "action": tree["action"], "obs": tree["obs_key"],
                "depth": tree["depth"], "L": tree["lower"], "U": tree["upper"],
                "weight": tree["weight"], "n_scenarios": tree["num_scenarios"],
                "blocked": tree["blocked"], "pruned": pruned, "on_chosen_path": chosen,
            }  # fmt: skip
        out["planner"] = planner
    fallbacks = rec.get("fallbacks")
    if fallbacks:
        out["fallback"] = "; ".join(str(f) for f in fallbacks)
    return out


class IsDespotPDriver:
    """The IS-DESPOTp baseline (``planners.isdespotp``) as an :class:`Agent`."""

    name = "isdespotp"

    def __init__(self, sim: Simulator) -> None:
        from planners.isdespotp import IsDespotPAgent, IsDespotPConfig
        from planners.pipeline import PipelineConfig

        # The method does not need the intention image; it is drawn (~0.2 ms) for the replay.
        cfg = IsDespotPConfig(pipeline=PipelineConfig(render_image=True))
        self._agent = IsDespotPAgent(cfg, sim_config=sim.config)
        self._family = ""

    def reset(self, scene: Scene) -> None:
        self._agent.reset(None)
        self._family = scene.family

    def act(self, state: WorldState, obs: Observation, hist: ObservationHistory) -> Decision:
        from planners.isdespotp import AgentObservation

        view = AgentObservation.from_history(self._family, state, obs, hist)
        acc, steer, rec = self._agent.act(view)
        return Decision(int(acc), float(steer), planner_record(rec))


def make_agent(name: str, sim: Simulator) -> Agent:
    """An agent by name: the reference agents and IS-DESPOTp here, the learned ones
    (NavPPO, NavA2C, HyPlan with the shipped checkpoints) from :mod:`hyplan.agents`."""
    known = all_agents()
    try:
        factory = known[name]
    except KeyError:
        raise ValueError(f"unknown agent {name!r}; allowed: {', '.join(known)}") from None
    return factory(sim)


def all_agents() -> dict[str, Callable[[Simulator], Agent]]:
    """Every agent factory; the learned ones need torch, so they are imported here, late."""
    from hyplan.agents import LEARNED_AGENTS

    return {**AGENTS, **{k: v for k, v in LEARNED_AGENTS.items() if k not in AGENTS}}


AGENTS: dict[str, Callable[[Simulator], Agent]] = {
    "reactive": ReactiveDriver,
    "oracle": OracleDriver,
    "isdespotp": IsDespotPDriver,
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
        # Several methods may share a run folder (the demo): keep the others' entries.
        old = load_manifest(run_dir) or {}
        methods = [m for m in old.get("methods", []) if m != agent.name] + [agent.name]
        days = dict(old.get("training_days") or {})
        if getattr(agent, "training_days", None) is not None:
            days[agent.name] = agent.training_days
        run = RunWriter(
            run_dir,
            {
                "code_version": code_version(),
                "config": dataclasses.asdict(sim.config),
                "methods": methods,
                "split": split,
                **({"training_days": days} if days else {}),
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
