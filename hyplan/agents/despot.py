"""The IS-DESPOT* driving agent: perception, intention belief and search (paper Alg. 1).

Per decision:

1. the shared perception pipeline (:mod:`planners.pipeline`) predicts the exo paths, plans
   the ego path with hybrid A* and gives the steering angle;
2. the intention belief (:mod:`planners.driving.belief`) folds in the observed positions;
3. a :class:`planners.driving.model.DrivingModel` over K scenarios sampled from the belief
   is searched by :func:`planners.search.search` with the bounds that the agent's
   :data:`BoundFactory` builds for this decision;
4. the chosen acceleration and the pipeline's steering are returned with the search's
   record (pi, PT/PTN/PTD/BNN/OBF/NNET, the tree, the path, timings, fallbacks).

The methods of the paper that plan with IS-DESPOT* are this agent with different bound
factories and settings: IS-DESPOTp (:mod:`hyplan.agents.isdespotp`, hand-made bounds),
HyPlan (:mod:`hyplan.agents.hyplan`, the NavPPO critic). A decision never raises: any
exception in perception or planning gives the safe action (DECELERATE, steering along the
route) and the reason in the record.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from envs.actions import Action
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.control import safe_steer
from envs.scenarios import Scene, layout
from envs.sim import Simulator
from envs.state import Ego
from hyplan.agents.base import AgentObservation, Decision, PlannerRecord
from hyplan.keys import PI_ENTROPY_KEY, PLANNER_STATS
from planners.driving.belief import BeliefConfig, IntentionBelief
from planners.driving.model import (
    DrivingModel,
    DrivingModelConfig,
    DrivingWorld,
    model_sim_config,
)
from planners.model import BoundFn, UpperBoundFn
from planners.path.prediction import TrajectoryPredictor
from planners.pipeline import Perception, PerceptionPipeline, PipelineConfig
from planners.search import DespotConfig, SearchResult, TreeStorage, search

__all__ = [
    "PI_ENTROPY_KEY",
    "SAFE_PI",
    "BoundFactory",
    "DecisionContext",
    "DespotAgent",
    "DespotAgentConfig",
    "hand_made_bounds",
    "planner_record",
]

SAFE_PI = np.array([0.98, 0.01, 0.01])
"""pi of a decision without a search: almost surely DECELERATE, every entry > 0."""


@dataclass(frozen=True)
class DecisionContext:
    """What a bound factory may read about the decision being planned.

    Attributes:
        obs: the observation.
        perception: this decision's perception (image, planned path, predicted paths).
        ego_past: ``[P, 2]`` m, the ego's past positions the pipeline keeps (last = now).
    """

    obs: AgentObservation
    perception: Perception
    ego_past: np.ndarray


BoundFactory = Callable[[DrivingModel, DecisionContext], tuple[BoundFn, UpperBoundFn]]
"""Builds ``(lower, upper)`` bound callbacks for one decision's model (an upper bound that
returns a confidence switches the search's vertical pruning on)."""


def hand_made_bounds(model: DrivingModel, ctx: DecisionContext) -> tuple[BoundFn, BoundFn]:
    """IS-DESPOTp's bounds: ``L_tr`` and the goal heuristic (no network)."""
    return model.lower_tr, model.upper_heuristic


@dataclass(frozen=True)
class DespotAgentConfig:
    """Configuration of an IS-DESPOT* driving agent.

    Attributes:
        search: IS-DESPOT* parameters (K, D, gamma, budget; REFERENCE.md section 3).
        model: noise, proposals and bound parameters of the driving POMDP.
        belief: intention belief parameters.
        pipeline: perception pipeline parameters.
        seed: seed of the agent's generator (reset per episode).
    """

    search: DespotConfig = field(default_factory=lambda: DespotConfig(time_budget_s=0.1))
    model: DrivingModelConfig = field(default_factory=DrivingModelConfig)
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    pipeline: PipelineConfig = field(default_factory=lambda: PipelineConfig(render_image=False))
    seed: int = 0


class DespotAgent:
    """IS-DESPOT* over the shared perception pipeline, with the bounds of ``bounds``.

    Args:
        name: the method's name in the results.
        config: agent configuration.
        sim_config: the simulator configuration (the model steps the same simulator).
        bounds: the bound factory (default: IS-DESPOTp's hand-made bounds).
        predictor: exo path predictor of the pipeline (default: constant velocity).
    """

    is_planner = True
    action_rule = "argmax"  # of the root Q lower bounds (the manifest's agent_settings)

    def __init__(
        self,
        name: str = "isdespotp",
        config: DespotAgentConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        bounds: BoundFactory = hand_made_bounds,
        predictor: TrajectoryPredictor | None = None,
    ) -> None:
        self.name = name
        self.config = config or DespotAgentConfig()
        self.sim = Simulator(sim_config)
        # The simulator the planner's model steps: the env's, with the model's own step
        # reward (DrivingModelConfig.reward).
        self.model_sim = Simulator(model_sim_config(sim_config, self.config.model))
        # The files the agent loaded, by role (recorded with their sha256 by open_run).
        self.files: dict[str, Any] = {}
        if predictor is None and self.config.pipeline.predictor == "autobots":
            from hyplan.models.autobots import SHIPPED_CHECKPOINT, register_shipped_predictor

            register_shipped_predictor()
            self.files["predictor"] = SHIPPED_CHECKPOINT
        self.pipeline = PerceptionPipeline(self.config.pipeline, sim_config, predictor)
        self.belief = IntentionBelief(sim_config.max_exo, self.config.belief)
        self.bounds = bounds
        self.rng = np.random.default_rng(self.config.seed)
        self.decisions = 0
        self._storage: TreeStorage | None = None
        self._storage_for: DespotConfig | None = None

    def tree_storage(self, num_actions: int) -> TreeStorage:
        """The agent's tree storage, allocated once (sized by ``config.search``) and reused
        by every search; a new one only if the search config changes."""
        cfg = self.config.search
        st = self._storage
        if st is None or st.num_actions != num_actions or self._storage_for is not cfg:
            self._storage = st = TreeStorage.for_config(cfg, num_actions)
            self._storage_for = cfg
        return st

    def reset(self, scene: Scene | None = None, seed: int | None = None) -> None:
        """Start a new episode (belief, kept path, ego past, generator)."""
        self.pipeline.reset()
        self.belief.reset()
        self.rng = np.random.default_rng(self.config.seed if seed is None else seed)
        self.decisions = 0

    def network_ms(self) -> float | None:
        """Time of this decision's network forward calls [ms] (Table II's NNET), or None for
        an agent without a network (IS-DESPOTp: NNET is N/A, absent from the record)."""
        return None

    def act(self, obs: AgentObservation) -> Decision:
        """One decision with the argmax of the root Q lower bounds; never raises."""
        acc, steer, rec = self.plan(obs)
        return self.decision(acc, steer, rec)

    def decision(self, acc: int, steer: float, rec: dict[str, Any]) -> Decision:
        """The :class:`Decision` of a planned step (``plan``'s record) with action ``acc``."""
        dec = planner_record(rec)
        dec.acc, dec.steer = int(acc), float(steer)
        return dec

    def plan(
        self, obs: AgentObservation, bounds: BoundFactory | None = None
    ) -> tuple[int, float, dict[str, Any]]:
        """Perceive, update the belief and search: ``(greedy acc, steer, record)``.

        ``bounds`` replaces the agent's bound factory for this decision. Never raises.
        """
        t_start = time.perf_counter()
        self.decisions += 1
        fallbacks: list[str] = []
        record: dict[str, Any] = {"decision": self.decisions, "time_s": float(obs.time_s)}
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
            model = DrivingModel(
                world, self.belief, self.config.model, self.model_sim,
                discount=self.config.search.discount,
            )  # fmt: skip
            ctx = DecisionContext(obs, perception, self.pipeline.ego_past)
            lower, upper = (bounds or self.bounds)(model, ctx)
            storage = self.tree_storage(model.num_actions)
            result = search(model, lower, upper, self.config.search, self.rng, storage)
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
            depth_cap=int(self.config.search.max_depth),
            belief_reseeds=int(self.belief.reseeds),
            fallbacks=fallbacks,
        )
        _record_search(record, result, model, self.network_ms())
        _record_perception(record, perception)
        return acc, float(steer), record

    def _route_steer(self, family: str, ego: np.ndarray) -> float:
        try:
            route = layout(family).route
        except Exception:  # an unknown layout: hold the wheel straight
            return 0.0
        return safe_steer(ego, route, self.sim.config.ego)


def _record_search(
    record: dict[str, Any], result: SearchResult | None, model: DrivingModel | None,
    network_ms: float | None = None,
) -> None:
    if result is None:
        record.update(pi=SAFE_PI.copy(), q_lower=None, q_upper=None, stats=None, tree=None)
        return
    stats = asdict(result.stats)
    stats["stop_reason"] = str(result.stats.stop_reason)
    # The search's time inside the bound callbacks (network, node rendering, L_tr) stays
    # available as "bounds_ms" (benches); NNET is the network's forward time alone, absent
    # for an agent without a network (Table II shows "-").
    stats["bounds_ms"] = stats.pop("nnet_ms")
    if network_ms is not None:
        stats["nnet_ms"] = float(network_ms)
    tree = {f.name: getattr(result.tree, f.name) for f in fields(result.tree)}
    record.update(
        pi=result.pi,
        q_lower=result.q_lower,
        q_std_error=result.q_std_error,
        q_upper=result.q_upper,
        root_lower=result.root_lower,
        root_upper=result.root_upper,
        path_actions=result.path_actions,
        path_nodes=result.path_nodes,
        stats=stats,
        tree=tree,
        hidden_spots=None if model is None else model.hidden.positions,
    )
    if stats["lower_fallbacks"] or stats["upper_fallbacks"]:
        record["fallbacks"].append(
            f"non-finite bounds replaced: lower {stats['lower_fallbacks']}, "
            f"upper {stats['upper_fallbacks']}"
        )


def _record_perception(record: dict[str, Any], p: Perception | None) -> None:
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


def planner_record(rec: dict[str, Any]) -> Decision:
    """A planned step's record (:meth:`DespotAgent.plan`) as a :class:`Decision`.

    The belief tree becomes the recorder's fields (``TREE_FIELDS``): ``pruned`` is the
    search's (:attr:`planners.search.TreeArrays.pruned`: the unexpanded nodes below the
    root and above the depth cap whose bound gap closed, by ``DespotConfig.prune_gap``),
    and ``on_chosen_path`` marks the nodes of the search's greedy path. ``stats`` holds
    the Table II statistics (``PLANNER_STATS``) and pi's entropy under
    :data:`PI_ENTROPY_KEY`. ``info`` keeps the record.
    """
    paths: dict[str, np.ndarray] = {}
    if rec.get("exo_paths") is not None:
        paths["exo"] = np.nan_to_num(np.asarray(rec["exo_paths"], dtype=float))
    if rec.get("planned_path") is not None:
        paths["ego"] = np.asarray(rec["planned_path"], dtype=float)[:, :2]
    planner = None
    stats = rec.get("stats")
    if isinstance(stats, dict):
        tree_rec = None
        tree = rec.get("tree")
        if isinstance(tree, dict) and len(tree.get("parent", ())):
            n = len(tree["parent"])
            chosen = np.zeros(n, bool)
            path_nodes = np.asarray(rec.get("path_nodes", []), dtype=np.int64)
            chosen[path_nodes[(path_nodes >= 0) & (path_nodes < n)]] = True
            pruned = np.asarray(tree["pruned"], bool)
            tree_rec = {
                "parent": tree["parent"], "action": tree["action"], "obs": tree["obs_key"],
                "depth": tree["depth"], "L": tree["lower"], "U": tree["upper"],
                "weight": tree["weight"], "n_scenarios": tree["num_scenarios"],
                "blocked": tree["blocked"], "pruned": pruned, "on_chosen_path": chosen,
            }  # fmt: skip
            # a critic's per-node values (HyPlan: L_tr, phi, mu_cal, sd_cal, closed_by_confidence)
            for k, v in (rec.get("node_values") or {}).items():
                if np.size(v) == n:
                    tree_rec[k] = np.asarray(v)
        table = {k: float(stats[v]) for k, v in PLANNER_STATS.items() if v in stats}
        if "pi_entropy" in stats:
            table[PI_ENTROPY_KEY] = float(stats["pi_entropy"])
        planner = PlannerRecord(
            stats=table,
            pi=np.asarray(rec.get("pi"), dtype=float),
            tree=tree_rec,
        )
    fallbacks = rec.get("fallbacks")
    return Decision(
        acc=int(rec.get("acc", Action.DECELERATE)),
        steer=float(rec.get("steer", 0.0)),
        image=rec.get("image"),
        paths=paths or None,
        planner=planner,
        pi=np.asarray(rec.get("pi"), dtype=float) if rec.get("pi") is not None else None,
        fallback="; ".join(str(f) for f in fallbacks) if fallbacks else None,
        info=rec,
    )
