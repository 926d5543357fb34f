"""IS-DESPOTp: the IS-DESPOT baseline with hand-made bounds (paper Sec. IV; REFERENCE.md 1, 3, 7).

Per decision (paper Alg. 1 with the velocity planner replaced by plain IS-DESPOT):

1. the shared perception pipeline (:mod:`planners.pipeline`) predicts the exo paths, plans
   the ego path with hybrid A* and gives the steering angle;
2. the intention belief (:mod:`planners.belief`) folds in the observed positions;
3. a :class:`planners.driving_model.DrivingModel` over K scenarios sampled from the belief
   is searched by :func:`planners.despot.search` with L_tr as lower bound and the goal
   heuristic as upper bound (no network);
4. the chosen acceleration and the pipeline's steering are returned with a record of
   everything the recorder needs (pi, PT/PTN/PTD/BNN/OBF/NNET, the tree, the path,
   timings, fallbacks).

A decision never raises: any exception in perception or planning gives the safe action
(DECELERATE, steering along the route) and the reason in the record.

Also here: :class:`IsDespotPPolicy`, the agent as a TorchRL policy over ``envs.CTS2Env``
tensordicts, and :func:`run_episode`, an episode driven on ``envs.Simulator`` directly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.actions import NUM_ACTIONS, Action
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.control import pure_pursuit
from envs.runner import EpisodeOutcome, ObservationHistory, StepInfo
from envs.runner import run_episode as run_loop
from envs.scenarios import FAMILIES, Scene, layout
from envs.sim import Observation, Simulator
from envs.state import Ego, WorldState
from planners.belief import BeliefConfig, IntentionBelief
from planners.despot import DespotConfig, SearchResult, search
from planners.driving_model import DrivingModel, DrivingModelConfig, DrivingWorld
from planners.model import BoundFn, BoundQuery
from planners.pipeline import Perception, PerceptionPipeline, PipelineConfig
from planners.prediction import TrajectoryPredictor

__all__ = [
    "AgentObservation",
    "BoundFactory",
    "EpisodeRun",
    "IsDespotPAgent",
    "IsDespotPConfig",
    "IsDespotPPolicy",
    "STATS_KEYS",
    "run_episode",
]

# Stats written by the TorchRL policy, as ``planner_<name>`` float32 [1] entries.
STATS_KEYS: tuple[str, ...] = ("pt_ms", "ptn", "ptd", "bnn", "obf", "nnet_ms")
# pi of a decision without a search: almost surely DECELERATE, every entry > 0.
_SAFE_PI = np.array([0.98, 0.01, 0.01])

BoundFactory = Callable[[DrivingModel], BoundFn]
"""Builds a bound callback for this decision's model (e.g. ``lambda m: m.lower_tr``)."""


@dataclass(frozen=True)
class IsDespotPConfig:
    """Configuration of the IS-DESPOTp agent.

    Attributes:
        search: IS-DESPOT* parameters (K, D, gamma, budget; REFERENCE.md section 3).
        model: noise, proposals and bound parameters of the driving POMDP.
        belief: intention belief parameters.
        pipeline: perception pipeline parameters.
        lower: ``"ltr"`` (analytic L_tr) or ``"rollout"`` (simulated default policy).
        rollout_horizon: decisions of the rollout lower bound.
        seed: seed of the agent's generator (reset per episode).
    """

    search: DespotConfig = field(default_factory=lambda: DespotConfig(time_budget_s=0.1))
    model: DrivingModelConfig = field(default_factory=DrivingModelConfig)
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    pipeline: PipelineConfig = field(default_factory=lambda: PipelineConfig(render_image=False))
    lower: str = "ltr"
    rollout_horizon: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        if self.lower not in ("ltr", "rollout"):
            raise ValueError(f"lower must be 'ltr' or 'rollout', got {self.lower!r}")
        if abs(self.model.discount - self.search.discount) > 1e-12:
            raise ValueError("the bounds' discount must equal the search's discount")


@dataclass(frozen=True)
class AgentObservation:
    """What the agent sees at one decision (the env tensordict's observation keys).

    Attributes:
        family: scenario family (layout) name.
        ego: ``[len(Ego)]`` ego state.
        exo_pos: ``[N, 2]`` m; exo_visible ``[N]`` bool.
        exo_hist: ``[H, N, 2]`` m, oldest first, last row = now; exo_hist_visible ``[H, N]``.
        time_s: episode time.
    """

    family: str
    ego: np.ndarray
    exo_pos: np.ndarray
    exo_visible: np.ndarray
    exo_hist: np.ndarray
    exo_hist_visible: np.ndarray
    time_s: float

    @classmethod
    def from_history(
        cls, family: str, state: WorldState, obs: Observation, hist: ObservationHistory
    ) -> AgentObservation:
        """Scene 0 of a simulator step as the agent sees it (the episode loop's history)."""
        return cls(
            family, state.ego[0], obs.exo_pos[0], obs.visible[0],
            hist.pos.copy(), hist.visible.copy(), float(state.time_s[0]),
        )  # fmt: skip


class IsDespotPAgent:
    """IS-DESPOT with hand-made bounds over the shared perception pipeline.

    Args:
        config: agent configuration.
        sim_config: the simulator configuration (the model steps the same simulator).
        predictor: exo path predictor of the pipeline (default: constant velocity).
        lower_bound, upper_bound: optional factories replacing the hand-made bounds
            (HyLEAP and HyPlan pass network bounds; tests pass broken ones).
    """

    def __init__(
        self,
        config: IsDespotPConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        predictor: TrajectoryPredictor | None = None,
        lower_bound: BoundFactory | None = None,
        upper_bound: BoundFactory | None = None,
    ) -> None:
        self.config = config or IsDespotPConfig()
        self.sim = Simulator(sim_config)
        self.pipeline = PerceptionPipeline(self.config.pipeline, sim_config, predictor)
        self.belief = IntentionBelief(sim_config.max_exo, self.config.belief)
        self._lower_factory = lower_bound
        self._upper_factory = upper_bound
        self.rng = np.random.default_rng(self.config.seed)
        self.decisions = 0

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (belief, kept path, ego past, generator)."""
        self.pipeline.reset()
        self.belief.reset()
        self.rng = np.random.default_rng(self.config.seed if seed is None else seed)
        self.decisions = 0

    def _bounds(self, model: DrivingModel) -> tuple[BoundFn, BoundFn]:
        cfg = self.config
        if self._lower_factory is not None:
            lower = self._lower_factory(model)
        elif cfg.lower == "rollout":
            horizon = cfg.rollout_horizon

            def lower(query: BoundQuery) -> np.ndarray:
                return model.rollout_lower(query, horizon)

        else:
            lower = model.lower_tr
        upper = model.upper_heuristic if self._upper_factory is None else self._upper_factory(model)
        return lower, upper

    def act(self, obs: AgentObservation) -> tuple[int, float, dict[str, object]]:
        """One decision: ``(acc, steer, record)``; never raises."""
        t_start = time.perf_counter()
        self.decisions += 1
        fallbacks: list[str] = []
        record: dict[str, object] = {"decision": self.decisions, "time_s": float(obs.time_s)}
        ego = np.asarray(obs.ego, dtype=np.float64).reshape(len(Ego))
        perception: Perception | None = None
        try:
            perception = self.pipeline.perceive(
                obs.family, ego, obs.exo_pos, obs.exo_visible, obs.exo_hist, obs.exo_hist_visible
            )
            fallbacks.extend(perception.fallbacks)
            steer = perception.steer
        except Exception as exc:  # a decision must never end the run
            fallbacks.append(f"perception raised {type(exc).__name__}: {exc}")
            steer = self._route_steer(obs.family, ego)

        t0 = time.perf_counter()
        try:
            self.belief.update(obs.exo_pos, obs.exo_visible)
            fallbacks.extend(f"belief re-seeded: {r}" for r in self.belief.reseed_reasons)
        except Exception as exc:
            fallbacks.append(f"belief update raised {type(exc).__name__}: {exc}; reset")
            self.belief.reset()
        belief_ms = (time.perf_counter() - t0) * 1e3

        result: SearchResult | None = None
        model: DrivingModel | None = None
        t0 = time.perf_counter()
        try:
            if perception is None:
                raise RuntimeError("no perception result")
            path_xy = perception.planned_path[:, :2]
            world = DrivingWorld.from_layout(obs.family, ego, float(obs.time_s), path_xy)
            model = DrivingModel(world, self.belief, self.config.model, self.sim)
            lower, upper = self._bounds(model)
            result = search(model, lower, upper, self.config.search, self.rng)
            acc = int(result.action)
        except Exception as exc:
            fallbacks.append(f"planning raised {type(exc).__name__}: {exc}; safe action")
            acc = int(Action.DECELERATE)
            steer = self._route_steer(obs.family, ego)
        planning_ms = (time.perf_counter() - t0) * 1e3
        if not math.isfinite(steer):
            fallbacks.append("non-finite steering; route steering")
            steer = self._route_steer(obs.family, ego)

        record.update(
            acc=acc,
            steer=float(steer),
            belief_ms=belief_ms,
            planning_ms=planning_ms,
            decision_ms=(time.perf_counter() - t_start) * 1e3,
            belief_reseeds=int(self.belief.reseeds),
            fallbacks=fallbacks,
        )
        _record_search(record, result, model)
        _record_perception(record, perception)
        return acc, float(steer), record

    def _route_steer(self, family: str, ego: np.ndarray) -> float:
        try:
            route = layout(family).route
            steer = float(pure_pursuit(ego[None], route, self.sim.config.ego)[0])
        except Exception:  # an unknown layout: hold the wheel straight
            return 0.0
        return steer if math.isfinite(steer) else 0.0


_PRUNE_GAP = 1e-9  # a leaf whose bound gap is this small was closed by vertical pruning


def _record_search(
    record: dict[str, object], result: SearchResult | None, model: DrivingModel | None
) -> None:
    if result is None:
        record.update(pi=_SAFE_PI.copy(), q_lower=None, q_upper=None, stats=None, tree=None)
        return
    stats = asdict(result.stats)
    stats["stop_reason"] = str(result.stats.stop_reason)
    tree = {f.name: getattr(result.tree, f.name) for f in fields(result.tree)}
    record.update(
        pi=result.pi,
        q_lower=result.q_lower,
        q_upper=result.q_upper,
        root_lower=result.root_lower,
        root_upper=result.root_upper,
        path_actions=result.path_actions,
        path_nodes=result.path_nodes,
        prune_gap=_PRUNE_GAP,
        stats=stats,
        tree=tree,
        hidden_spots=None if model is None else model.hidden.positions,
    )
    if stats["lower_fallbacks"] or stats["upper_fallbacks"]:
        fb = record["fallbacks"]
        assert isinstance(fb, list)
        fb.append(
            f"non-finite bounds replaced: lower {stats['lower_fallbacks']}, "
            f"upper {stats['upper_fallbacks']}"
        )


def _record_perception(record: dict[str, object], p: Perception | None) -> None:
    if p is None:
        return
    record.update(
        planned_path=p.planned_path,
        path_source=p.path_source,
        replanned=p.replanned,
        plan_status=p.plan_status,
        path_goal=p.goal,
        exo_paths=p.exo_paths,
        exo_velocities=p.exo_velocities,
        perception_ms=dict(p.timings_ms),
        image=p.image,
    )


# --------------------------------------------------------------------------- TorchRL policy


class IsDespotPPolicy(TensorDictModuleBase):
    """:class:`IsDespotPAgent` as a TorchRL policy over ``envs.CTS2Env`` tensordicts.

    Reads ``ego``, ``exo_pos``, ``exo_visible``, ``exo_hist``, ``exo_hist_visible``,
    ``layout_id`` (index into ``list(envs.FAMILIES)``) and ``time_s``; writes ``acc``
    (int64), ``steer`` ``[1]`` float32, ``planner_pi`` ``[3]`` float32 and
    ``planner_<stat>`` ``[1]`` float32 for each of :data:`STATS_KEYS`. One agent per batch
    element; an agent is reset when its episode restarts (``time_s == 0``). The latest
    records are kept in :attr:`last_records` for a recorder.
    """

    def __init__(
        self,
        config: IsDespotPConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        agent_factory: Callable[[], IsDespotPAgent] | None = None,
    ) -> None:
        super().__init__()
        self.in_keys = [
            "ego",
            "exo_pos",
            "exo_visible",
            "exo_hist",
            "exo_hist_visible",
            "layout_id",
            "time_s",
        ]
        self.out_keys = ["acc", "steer", "planner_pi", *(f"planner_{k}" for k in STATS_KEYS)]
        self._factory = agent_factory or (lambda: IsDespotPAgent(config, sim_config))
        self.agents: list[IsDespotPAgent] = []
        self.last_records: list[dict[str, object]] = []
        self._families = list(FAMILIES)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        bs = td.batch_size
        n_e = td["ego"].shape[-1]
        ego = td["ego"].reshape(-1, n_e).double().cpu().numpy()
        b = ego.shape[0]
        n = td["exo_pos"].shape[-2]
        pos = td["exo_pos"].reshape(b, n, 2).double().cpu().numpy()
        vis = td["exo_visible"].reshape(b, n).cpu().numpy().astype(bool)
        h = td["exo_hist"].shape[-3]
        hist = td["exo_hist"].reshape(b, h, n, 2).double().cpu().numpy()
        hvis = td["exo_hist_visible"].reshape(b, h, n).cpu().numpy().astype(bool)
        lid = td["layout_id"].reshape(b).cpu().numpy()
        t_s = td["time_s"].reshape(b).double().cpu().numpy()
        while len(self.agents) < b:
            self.agents.append(self._factory())
        acc = np.zeros(b, np.int64)
        steer = np.zeros(b, np.float32)
        pi = np.zeros((b, NUM_ACTIONS), np.float32)
        stats = np.zeros((b, len(STATS_KEYS)), np.float32)
        self.last_records = []
        for i in range(b):  # one planner per scene; each plans over its own K scenarios
            agent = self.agents[i]
            if t_s[i] <= 1e-6:
                agent.reset()
            obs = AgentObservation(
                self._families[int(lid[i])], ego[i], pos[i], vis[i], hist[i], hvis[i], t_s[i]
            )
            a, s, rec = agent.act(obs)
            acc[i], steer[i] = a, s
            pi[i] = np.asarray(rec["pi"], dtype=np.float32)
            st = rec.get("stats")
            if isinstance(st, dict):
                stats[i] = [float(st[k]) for k in STATS_KEYS]
            self.last_records.append(rec)
        td.set("acc", torch.as_tensor(acc).reshape(bs))
        td.set("steer", torch.as_tensor(steer).reshape(*bs, 1))
        td.set("planner_pi", torch.as_tensor(pi).reshape(*bs, NUM_ACTIONS))
        for j, k in enumerate(STATS_KEYS):
            td.set(f"planner_{k}", torch.as_tensor(stats[:, j].copy()).reshape(*bs, 1))
        return td


# --------------------------------------------------------------------------- episodes


@dataclass
class EpisodeRun:
    """An episode's outcome (``envs.runner.EpisodeOutcome``) and its per-decision records
    (the agent's record plus the step's ``reward``, ``reward_components`` and ``events``)."""

    outcome: EpisodeOutcome
    records: list[dict[str, object]]


def run_episode(
    scene: Scene,
    agent: IsDespotPAgent,
    sim: Simulator | None = None,
    max_steps: int | None = None,
    seed: int | None = None,
) -> EpisodeRun:
    """Drive one episode of ``scene`` with ``agent`` (``envs.runner``'s episode loop).

    The exo history is kept exactly as ``envs.CTS2Env`` keeps it (``history_len`` rows,
    the last one = the current observation). No printing; the caller presents results.

    Args:
        max_steps: stop after this many decisions (the outcome then counts as unfinished).
        seed: the agent's seed for this episode (default: its config's).
    """
    sim = sim or Simulator(agent.sim.config)
    agent.reset(seed)
    records: list[dict[str, object]] = []

    def act(state: WorldState, obs: Observation, hist: ObservationHistory):
        return agent.act(AgentObservation.from_history(scene.family, state, obs, hist))

    def on_step(info: StepInfo) -> None:
        rec = info.record
        res = info.result
        rec["reward"] = float(res.reward[0])
        rec["reward_components"] = {k: float(v[0]) for k, v in res.components.items()}
        rec["events"] = {k: bool(v[0]) for k, v in res.events.items()}
        records.append(rec)

    outcome = run_loop(sim, scene, act, on_step, max_steps=max_steps)
    outcome.method = "isdespotp"
    return EpisodeRun(outcome=outcome, records=records)
