"""The agent protocol and the typed records every method and the episode loop share (leaf).

An agent drives one episode at a time: ``reset(scene, seed)``, then ``act(obs)`` once per
decision (0.25 s), returning a :class:`Decision`. What it may read is an
:class:`AgentObservation`, the same fields the TorchRL env's tensordict holds (ego state,
visible exo positions with their history, the scene's layout and route); only a privileged
agent (the oracle) reads ``obs.world``, the simulator's full state, which the episode loop
hands over and a TorchRL policy cannot. One :class:`StepRecord` per decision is what the
recorder writes, for evaluation and training alike; :class:`EpisodeOutcome` is how an
episode ended (REFERENCE.md 1).

This module imports nothing of the agents, the loop or the registry (no import circle).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from envs.scenarios import Scene
from envs.sim import Observation
from envs.state import Ego, Exo, WorldState

__all__ = [
    "Agent",
    "AgentObservation",
    "Decision",
    "EpisodeOutcome",
    "ObservationHistory",
    "PlannerRecord",
    "StepRecord",
    "scene_seed",
]


def scene_seed(seed: int, scene: Scene) -> int:
    """An episode's sampling seed from the run's ``seed`` and the scene's id alone.

    Agents that sample (the learners' actions, HyPlan's action from pi) seed their episode's
    generator with it, so an episode's result does not depend on which episodes the same
    agent ran before: a parallel or resumed evaluation gives the sequential one's results.
    """
    import zlib

    return (int(seed) * 1_000_003 + zlib.crc32(scene.scene_id.encode())) % 2**63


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


@dataclass(frozen=True)
class AgentObservation:
    """What an agent sees at one decision (the env tensordict's observation keys).

    Attributes:
        family: scenario family (layout) name.
        ego: ``[len(Ego)]`` ego state.
        exo_pos: ``[N, 2]`` m; exo_visible ``[N]`` bool.
        exo_hist: ``[H, N, 2]`` m, oldest first, last row = now; exo_hist_visible ``[H, N]``.
        time_s: episode time.
        route: ``[P, 2]`` m, the ego's reference line (padded with its last point).
        world: the simulator's full state (privileged: set by the episode loop only).
        prev_reward, prev_acc: ``r_{t-1}``, ``acc_{t-1}`` when the caller knows them (the
            TorchRL env's ``prev_reward`` / ``prev_acc``); None: the agent keeps its own.
        recurrent: the learner's LSTM state ``(h [H], c [H])`` from the caller (TorchRL's
            recurrent-state keys); None: the agent carries its own between decisions.
    """

    family: str
    ego: np.ndarray
    exo_pos: np.ndarray
    exo_visible: np.ndarray
    exo_hist: np.ndarray
    exo_hist_visible: np.ndarray
    time_s: float
    route: np.ndarray | None = None
    world: WorldState | None = None
    prev_reward: float | None = None
    prev_acc: int | None = None
    recurrent: tuple[Any, Any] | None = None

    @classmethod
    def from_history(
        cls, family: str, state: WorldState, obs: Observation, hist: ObservationHistory
    ) -> AgentObservation:
        """Scene 0 of a simulator step as the agent sees it (the episode loop's history)."""
        return cls(
            family, state.ego[0], obs.exo_pos[0], obs.visible[0],
            hist.pos.copy(), hist.visible.copy(), float(state.time_s[0]),
            route=state.route[0], world=state,
        )  # fmt: skip

    @property
    def speed_mps(self) -> float:
        return float(np.asarray(self.ego).reshape(len(Ego))[Ego.SPEED])

    def previous_positions(self) -> np.ndarray:
        """``[N, 2]`` positions one decision ago, NaN where not seen then."""
        return np.where(self.exo_hist_visible[-2, :, None], self.exo_hist[-2], np.nan)


@dataclass
class PlannerRecord:
    """What a planner agent records per decision (``/planner/*`` topics; paper Table II).

    Attributes:
        stats: PT, PTN, PTD, BNN, OBF, NNET (``hyplan.keys.PLANNER_STATS`` names).
        pi: ``[3]`` the planner's policy over the actions (every entry > 0).
        tree: the belief tree as ``TREE_FIELDS`` arrays ``[n_nodes]``, or None.
    """

    stats: dict[str, float]
    pi: np.ndarray
    tree: dict[str, np.ndarray] | None = None

    def as_mapping(self) -> dict[str, Any]:
        out: dict[str, Any] = {"stats": self.stats, "pi": self.pi}
        if self.tree is not None:
            out["tree"] = self.tree
        return out


@dataclass
class Decision:
    """One decision of an agent: the action and what to record with it.

    Attributes:
        acc: 0 DECELERATE, 1 MAINTAIN, 2 ACCELERATE.
        steer: rad.
        image: uint8 ``[84, 84, 3]`` intention image, or None.
        paths: ``{"exo": [N, T, 2], "ego": [P, 2]}`` m, predicted and planned paths.
        planner: the search's record (planner agents only).
        value: the critic's value of the current belief (learned agents).
        pi: the agent's policy over the actions (``[3]``), if it has one.
        fallback: why a safe or fallback action was used (None: no fallback).
        info: the method's own diagnostics (timings, raw search record); not recorded.
    """

    acc: int
    steer: float
    image: np.ndarray | None = None
    paths: dict[str, np.ndarray] | None = None
    planner: PlannerRecord | None = None
    value: float | None = None
    pi: np.ndarray | None = None
    fallback: str | None = None
    info: dict[str, Any] = field(default_factory=dict)


class Agent(Protocol):
    """A driving method for the episode loop and (through ``AgentPolicy``) for TorchRL."""

    name: str

    def reset(self, scene: Scene | None = None, seed: int | None = None) -> None:
        """Start an episode (``scene`` may be None where only the observation is known)."""
        ...

    def act(self, obs: AgentObservation) -> Decision:
        """One decision; may raise (the loop then takes the safe action and records why)."""
        ...


@dataclass
class StepRecord:
    """One decision as recorded (``/step`` and its auxiliary topics), eval and training.

    ``ego`` fields x, y [m], yaw [rad], speed [m/s], steer [rad]; ``exo`` fields x, y, yaw,
    speed ``[N]`` float, kind ``[N]`` int, present, visible ``[N]`` bool.
    """

    t_s: float
    t_end_s: float
    ego: dict[str, float]
    exo: dict[str, np.ndarray]
    acc: int
    steer: float
    reward: dict[str, float]
    events: dict[str, bool]
    ped_visible: bool
    exec_ms: float | None = None
    image: np.ndarray | None = None
    paths: dict[str, np.ndarray] | None = None
    planner: PlannerRecord | None = None
    fallback: str | None = None

    @classmethod
    def from_step(
        cls, t_s: float, decision: Decision, new_state: WorldState, visible: np.ndarray,
        components: dict[str, np.ndarray], events: dict[str, np.ndarray], exec_ms: float,
        ped_visible: bool,
    ) -> StepRecord:
        """Scene 0 of a simulator step: ``new_state`` after the action, ``visible`` before."""
        new, exo = new_state.ego[0], new_state.exo[0]
        return cls(
            t_s=t_s,
            t_end_s=float(new_state.time_s[0]),
            ego={"x": new[Ego.X], "y": new[Ego.Y], "yaw": new[Ego.YAW],
                 "speed": new[Ego.SPEED], "steer": new[Ego.STEER]},
            exo={"x": exo[:, Exo.X], "y": exo[:, Exo.Y], "yaw": exo[:, Exo.YAW],
                 "speed": exo[:, Exo.SPEED], "kind": exo[:, Exo.KIND].astype(int),
                 "present": exo[:, Exo.PRESENT] > 0.5, "visible": visible},
            acc=int(decision.acc),
            steer=float(decision.steer),
            reward={k: float(v[0]) for k, v in components.items()},
            events={k: bool(v[0]) for k, v in events.items()},
            ped_visible=ped_visible,
            exec_ms=exec_ms,
            image=decision.image,
            paths=decision.paths,
            planner=decision.planner,
            fallback=decision.fallback,
        )  # fmt: skip

    def as_mapping(self) -> dict[str, Any]:
        """The mapping :meth:`hyplan.recording.EpisodeWriter.write_step` takes."""
        out: dict[str, Any] = {
            "ego": self.ego, "exo": self.exo,
            "action": {"acc": self.acc, "steer": self.steer},
            "reward": self.reward, "events": self.events,
            "t_end_s": self.t_end_s, "ped_visible": self.ped_visible,
        }  # fmt: skip
        if self.exec_ms is not None:
            out["exec_ms"] = self.exec_ms
        if self.image is not None:
            out["image"] = self.image
        if self.paths:
            out["paths"] = self.paths
        if self.planner is not None:
            out["planner"] = self.planner.as_mapping()
        if self.fallback:
            out["fallback"] = self.fallback
        return out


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
    exec_ms: float  # mean per decision with a pedestrian visible; NaN if none (outcome.py)
    fallbacks: int = 0
    method: str = ""
    path: str | None = None
    # Planning effort (paper Table II), mean over the decisions with a pedestrian visible
    # (NaN if none): PT, PTN, PTD, BNN, OBF, NNET; empty for agents without a planner.
    effort: dict[str, float] = field(default_factory=dict)
