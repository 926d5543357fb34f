"""HyPlan's agent: IS-DESPOT* bounded by the NavPPO critic (paper Alg. 2, 3, 4).

:class:`HyPlanAgent` is the IS-DESPOT* driving agent (:class:`hyplan.agents.despot.DespotAgent`)
with the critic's bounds (:class:`hyplan.agents.critic.NodeCritic`) and HyPlan's choice of
the action: *sampled* from the planner's policy ``pi^{IS-DESPOT*}`` (Alg. 2 in training,
also the denominator of the planner-ratio PPO loss; Alg. 4 at deployment), or the argmax of
the root Q lower bounds (``sample_action=False``).

Training (Alg. 2): ``L = L_tr``, ``U = max(V_theta, L_tr)``, one deterministic pass.
Deployment (Alg. 4, ``calibration="crude"``): ``F`` MC-dropout passes per node, CRUDE's
calibrated mean ``mu~`` as ``U`` and, with ``prune``, ``L = (1 - phi) L_tr + phi U`` with
``phi = getConfidence(sigma~^2)`` (:mod:`calibration`): the critic's upper bound brings
phi with U and the search blends the lower bound (:class:`planners.model.UpperBound`). The
predictor and the node images' visibility come from the config too. :data:`VARIANTS` names
the paper's ablations, each a :class:`HyPlanConfig` and a registered agent built by
:func:`make_variant` (``hyplan`` = the full deployment planner).

The critic's root input is ``x_in = (r_{t-1}, acc_{t-1}, v_t)`` and the LSTM state
``s_{t-1}``. In the TorchRL collector (:class:`HyPlanTrainingPolicy`) they come from the
env's tensordict (``prev_reward``, ``prev_acc``, NavPPO's recurrent-state keys); in the
episode loop the agent carries them itself: the state after the root's evaluation, and
``r_{t-1}`` as far as the ego observes it (:func:`hyplan.agents.learners.observed_prev_reward`,
the speed term and the action-change cost; 0 at an episode's start, as in the env).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch.nn import functional as F

from calibration.confidence import MAPPINGS
from calibration.store import Calibration, load_calibration
from envs.actions import NUM_ACTIONS, Action
from envs.config import DEFAULT_CONFIG, DISCOUNT, SimConfig
from envs.scenarios import Scene
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, Decision, scene_seed
from hyplan.agents.critic import CriticContext, NodeCritic
from hyplan.agents.despot import DecisionContext, DespotAgent, DespotAgentConfig
from hyplan.agents.learners import (
    calibration_path,
    checkpoint_path,
    load_network,
    observed_prev_reward,
    trained_reward_config,
)
from hyplan.agents.lockstep import LockstepEvaluator, LockstepRunner
from hyplan.agents.overrides import apply_overrides
from hyplan.agents.policy import AgentPolicy
from hyplan.agents.registry import HYPLAN_VARIANT_AGENTS
from hyplan.checkpoint import code_version
from hyplan.keys import PLANNER_VALUE_KEY
from hyplan.models.navppo import CELL_KEY, HIDDEN_KEY, LOG_PROB_KEY, LOGITS_KEY, NavPPO, build_x_in
from hyplan.perception import PLANNED_STEER_KEY
from planners.driving.model import DrivingModel
from planners.model import BoundFn, UpperBoundFn
from planners.pipeline import PipelineConfig
from planners.search import DespotConfig

__all__ = ["VARIANTS", "HyPlanAgent", "HyPlanConfig", "HyPlanTrainingPolicy",
           "apply_hyplan_overrides", "make_variant"]  # fmt: skip

CALIBRATIONS = ("none", "crude", "raw")


@dataclass(frozen=True)
class HyPlanConfig:
    """HyPlan's agent: IS-DESPOT* settings plus how the action is chosen.

    Attributes:
        agent: search (K, D, gamma, budget), driving model, belief and pipeline settings;
            the pipeline must render the intention image (the root node's input).
        sample_action: sample acc from pi (training, Alg. 2) or take the search's argmax
            of the root Q lower bounds (deployment).
        mc_passes: ``F`` MC-dropout passes when a confidence function is used.
        seed: seed of the action sampling and of the per-episode search seeds.
        critic: the shipped critic (``hyplan/checkpoints/<critic>.pt``, calibration in
            ``<critic>.crude.json``) the registry's factories load.
        calibration: the node values: ``"none"`` (training: one deterministic pass, no
            confidence), ``"crude"`` (deployment: F passes calibrated by CRUDE, phi from
            the calibrated variance), ``"raw"`` (F passes, raw mean and variance drive U
            and phi: the no-calibration ablation).
        prune: vertical pruning (the confidence-blended L) where node values have a phi.
        confidence: getConfidence's mapping, which picks the calibration file
            (:func:`~hyplan.agents.learners.calibration_path`): ``"relative"``
            (``phi = 1 - sigma~^2 / Var(y)``, default) or ``"minmax"`` (the reference's).
        visible_only_nodes: belief-node images show only the agents observable there.
        frozen_critic: the critic's fast path for fixed weights (:meth:`NavPPO.frozen_evaluator`:
            a traced encoder, the LSTM step's equations; equal outputs to float rounding).
    """

    agent: DespotAgentConfig = field(
        default_factory=lambda: DespotAgentConfig(pipeline=PipelineConfig(render_image=True))
    )
    sample_action: bool = True
    mc_passes: int = 10
    seed: int = 0
    critic: str = "hyplan"
    calibration: str = "none"
    prune: bool = False
    confidence: str = "relative"
    visible_only_nodes: bool = False
    frozen_critic: bool = False

    def __post_init__(self) -> None:
        if not self.agent.pipeline.render_image:
            raise ValueError("HyPlan's pipeline must render the intention image")
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"unknown calibration {self.calibration!r}; "
                             f"allowed: {', '.join(CALIBRATIONS)}")  # fmt: skip
        if self.confidence not in MAPPINGS:
            raise ValueError(f"unknown confidence mapping {self.confidence!r}; "
                             f"allowed: {', '.join(MAPPINGS)}")  # fmt: skip

    @staticmethod
    def for_training(
        num_scenarios: int = 100,
        time_budget_s: float = 0.075,
        max_trials: int | None = None,
        max_depth: int = 20,
        discount: float = DISCOUNT,
        seed: int = 0,
        sample_action: bool = True,
    ) -> HyPlanConfig:
        """Training settings: small K and budget (CPU), pruning off (L = L_tr)."""
        search = DespotConfig(
            num_scenarios=num_scenarios,
            max_depth=max_depth,
            discount=discount,
            time_budget_s=time_budget_s,
            max_trials=max_trials,
        )
        agent = DespotAgentConfig(
            search=search, pipeline=PipelineConfig(render_image=True), seed=seed
        )
        return HyPlanConfig(agent=agent, sample_action=sample_action, seed=seed)


def _variant_configs() -> dict[str, HyPlanConfig]:
    """The configs of :data:`VARIANTS`, each a ``dataclasses.replace`` of ``full`` or of
    the registry's base (K = 100, 0.1 s, the training bounds, argmax)."""
    base = HyPlanConfig.for_training(num_scenarios=100, time_budget_s=0.1, sample_action=False)
    deployed = replace(base, visible_only_nodes=True, sample_action=True, frozen_critic=True,
                       calibration="crude", prune=True)  # fmt: skip
    full = _with_agent(deployed, pipeline=replace(deployed.agent.pipeline, predictor="autobots"))
    return {
        "full": full,
        "no-pruning": replace(full, prune=False),
        "no-calibration": replace(full, calibration="raw"),
        "no-prediction": _with_agent(full, pipeline=replace(full.agent.pipeline, predictor="cv")),
        "training-planner": replace(base, frozen_critic=True),
        "settled": _with_agent(full, search=replace(full.agent.search, stop_when_settled=True)),
        "minmax-confidence": replace(full, confidence="minmax"),
    }


def _with_agent(cfg: HyPlanConfig, **fields: Any) -> HyPlanConfig:
    return replace(cfg, agent=replace(cfg.agent, **fields))


VARIANTS: Mapping[str, HyPlanConfig] = MappingProxyType(_variant_configs())
"""The paper's ablations as named :class:`HyPlanConfig` s (``--variant``; their agents:
:data:`hyplan.agents.registry.HYPLAN_VARIANT_AGENTS`, built by :func:`make_variant`):
``full`` (Alg. 4: CRUDE-calibrated U, pruning, AutoBots, the sampled action, node images of
observable agents); ``no-pruning`` (calibrated U, L = L_tr); ``no-calibration`` (the raw
MC-dropout mean and variance drive U and phi); ``no-prediction`` (constant-velocity
prediction); ``training-planner`` (Alg. 2's planner as trained: L = L_tr, one deterministic
pass, all node agents drawn, argmax); and ours, ``settled`` (``full`` whose search stops
once the root's choice cannot change, :attr:`planners.search.DespotConfig.stop_when_settled`:
the paper's description of how pruning ends the planning, kept as an option measured
against ``full``); and ``minmax-confidence``, ``full`` with the reference code's
getConfidence (the calibrated variance min-max scaled over the calibration data,
REFERENCE.md 3) instead of our ``relative`` mapping: a far higher phi (median 0.88 against
0.54 on held-out calibration decisions), so more pruning. Every one uses the frozen critic
(the evaluated weights are fixed); K = 100 and a 0.1 s budget."""


class HyPlanAgent(DespotAgent):
    """IS-DESPOT* with the NavPPO critic's bounds and HyPlan's action choice.

    Args:
        net: the NavPPO network (its weights may change between decisions).
        config: agent settings.
        sim_config: the simulator's configuration.
        name: the method's name in the results.
        calibration: CRUDE and getConfidence (:func:`calibration.load_calibration`); needed
            when ``config.calibration`` is not ``"none"``: the critic's statistics and phi
            (the one pruning hook, with ``config.prune``).
        evaluator: a :class:`~hyplan.agents.lockstep.LockstepEvaluator` shared with other
            agents planning at the same time in other threads (their critic calls batched).

    Attributes:
        action_rng: the generator the executed action is sampled with (not reset per
            episode; saved with a training checkpoint).
        training_days: the wall time of the network's training (Table I), if known.
    """

    def __init__(
        self,
        net: NavPPO,
        config: HyPlanConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        name: str = "hyplan",
        calibration: Calibration | None = None,
        evaluator: LockstepEvaluator | None = None,
    ) -> None:
        self.hyplan_config = config or HyPlanConfig()
        super().__init__(name, self.hyplan_config.agent, sim_config)
        self.net = net
        # the critic's inputs (r_{t-1} of the root and the nodes) in its training reward
        self.critic_config = trained_reward_config(net, sim_config)
        hc = self.hyplan_config
        self.calibration = calibration
        stats = None
        if hc.calibration != "none":
            if calibration is None:
                raise ValueError(f"calibration={hc.calibration!r} needs a Calibration "
                                 "(calibration.load_calibration)")  # fmt: skip
            crude = hc.calibration == "crude"
            stats = calibration.calibrated if crude else calibration.uncalibrated
        self.critic = NodeCritic(net, self.critic_config, hc.mc_passes,
                                 value_stats=stats, prune=hc.prune,
                                 visible_only=hc.visible_only_nodes,
                                 frozen=hc.frozen_critic, evaluator=evaluator,
                                 seed=hc.seed)  # fmt: skip
        self.action_rng = np.random.default_rng(self.hyplan_config.seed)
        self.training_days: float | None = getattr(net, "training_days", None)
        self._start_episode()

    def _start_episode(self) -> None:
        self.steps = 0
        self.prev_acc = int(Action.MAINTAIN)
        h, c = self.net.initial_state(1)
        self.hidden: tuple[torch.Tensor, torch.Tensor] = (h[0], c[0])

    @property
    def action_rule(self) -> str:  # type: ignore[override]
        """How the action is chosen (recorded in the manifest's agent_settings)."""
        return "sampled from pi" if self.hyplan_config.sample_action else "argmax"

    def reset(self, scene: Scene | None = None, seed: int | None = None) -> None:
        """Start an episode (belief, kept path, past, LSTM state; the search seed).

        The MC-dropout masks' generator restarts from the episode's seed as the search's
        does: with a scene, from :func:`scene_seed` (the run's seed and the scene id, as
        the action's sampling), else from ``seed`` (a collector slot's episode seed) or
        the config's. An episode is then the same whatever ran before it in the process
        (a parallel or resumed evaluation equals the sequential one)."""
        super().reset(scene, seed)
        base = self.hyplan_config.seed if seed is None else seed
        if scene is not None:  # order-free sampling of the action (parallel runs agree)
            episode = scene_seed(base, scene)
            self.action_rng = np.random.default_rng(episode)
            self.critic.seed(episode)
        else:
            self.critic.seed(base)
        self._start_episode()

    def _critic_bounds(
        self, x_in: np.ndarray, hidden: tuple[torch.Tensor, torch.Tensor],
        model: DrivingModel, ctx: DecisionContext,
    ) -> tuple[BoundFn, UpperBoundFn]:  # fmt: skip
        """This decision's bounds: the model's ``L_tr`` and the critic's upper bound (with
        its confidence at deployment, so that the search blends L)."""
        p = ctx.perception
        if p.image is None:
            raise RuntimeError("no intention image for this decision")
        self.critic.bind(model)
        self.critic.begin(
            CriticContext(
                family=ctx.obs.family,
                root_image=p.image,
                root_x_in=x_in,
                root_hidden=hidden,
                ego_past=ctx.ego_past,
                plan=p.planned_path[:, :2],
            )
        )
        return model.lower_tr, self.critic.upper

    def network_ms(self) -> float | None:
        """NNET: the critic's network forward time in this decision [ms]."""
        return float(self.critic.net_ms)

    @torch.no_grad()
    def act(self, obs: AgentObservation) -> Decision:
        """Plan one decision; never raises (a failed search gives the safe action).

        ``obs.prev_reward``, ``obs.prev_acc`` and ``obs.recurrent`` (``s_{t-1}``) are used
        where given; otherwise the agent's own (see the module docstring).
        """
        speed = obs.speed_mps
        if obs.prev_reward is not None:
            prev_reward = float(obs.prev_reward)
        elif self.steps == 0:
            prev_reward = 0.0
        else:
            prev_reward = observed_prev_reward(self.critic_config, speed, self.prev_acc)
        prev_acc = int(self.prev_acc if obs.prev_acc is None else obs.prev_acc)
        hidden = self.hidden if obs.recurrent is None else obs.recurrent
        x_in = build_x_in(
            torch.tensor([prev_reward], dtype=torch.float32),
            torch.tensor([prev_acc]),
            torch.tensor([speed], dtype=torch.float32),
        )
        self.critic.forget()
        greedy, steer, rec = self.plan(
            obs, lambda model, ctx: self._critic_bounds(x_in[0].numpy(), hidden, model, ctx)
        )
        pi = np.asarray(rec.get("pi"), np.float64)
        state = self.critic.root_state()
        if state is None:  # the search failed before the root's evaluation
            state = self._root_state_directly(rec.get("image"), x_in, hidden)
        if self.hyplan_config.sample_action:
            acc = int(self.action_rng.choice(NUM_ACTIONS, p=pi / pi.sum()))
        else:
            acc = int(greedy)
        self.hidden = state
        self.prev_acc = acc
        self.steps += 1
        tree = rec.get("tree")
        if isinstance(tree, dict) and len(tree.get("parent", ())):
            rec["node_values"] = self._node_values(tree)
        c = self.critic
        rec["critic_ms"] = {"network": c.net_ms, "render": c.render_ms, "inputs": c.inputs_ms,
                            "rendered": float(c.rendered)}  # fmt: skip
        dec = self.decision(acc, steer, rec)
        dec.value = self.critic.root_value
        dec.info["greedy_acc"] = int(greedy)
        return dec

    def _node_values(self, tree: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The critic's per-node values for the recorded tree, and the search's
        ``closed_by_confidence`` (:attr:`planners.search.TreeArrays.closed_by_confidence`)."""
        vals = self.critic.node_arrays(len(tree["parent"]))
        vals["closed_by_confidence"] = np.asarray(tree["closed_by_confidence"], bool)
        return vals

    def _root_state_directly(
        self, image: np.ndarray | None, x_in: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """``s_t`` from the root's input alone (the image, zeros if perception failed)."""
        if image is None:
            image = np.zeros((84, 84, 3), np.uint8)
        _, (h1, c1) = self.net.evaluate_nodes_with_state(
            torch.from_numpy(np.ascontiguousarray(image))[None], x_in,
            (hidden[0][None], hidden[1][None]), 1,
        )  # fmt: skip
        return h1[0], c1[0]


def apply_hyplan_overrides(cfg: HyPlanConfig, overrides: Mapping[str, str] | None) -> HyPlanConfig:
    """``cfg`` with ``--set`` overrides: fields of :class:`HyPlanConfig` (``sample_action=false``)
    or of its agent settings, with or without the ``agent.`` prefix (``model.lower_bound=
    crossing``), each parsed against its field's declared type
    (:func:`hyplan.agents.overrides.apply_overrides`)."""
    own = {f.name for f in dataclasses.fields(HyPlanConfig)}
    paths = {(k if k.split(".")[0] in own else f"agent.{k}"): v
             for k, v in (overrides or {}).items()}  # fmt: skip
    return apply_overrides(cfg, paths)


def make_variant(
    variant: str, sim: Simulator, overrides: Mapping[str, str] | None = None
) -> HyPlanAgent:
    """The registry's factory of every HyPlan agent: the ablation ``variant``
    (:data:`VARIANTS`, its agent's name :data:`~hyplan.agents.registry.HYPLAN_VARIANT_AGENTS`)
    with the shipped critic and its calibration (``critic=...`` picks another shipped one)
    and ``overrides`` applied on top (:func:`apply_hyplan_overrides`)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown HyPlan variant {variant!r}; allowed: {', '.join(VARIANTS)}")
    cfg = apply_hyplan_overrides(VARIANTS[variant], overrides)
    path = checkpoint_path(cfg.critic)
    net = load_network("hyplan", path)
    cal = None
    if cfg.calibration != "none":
        cal = load_calibration(calibration_path(cfg.critic, cfg.confidence), critic_path=path,
                               mc_passes=cfg.mc_passes, code_version=code_version(),
                               mapping=cfg.confidence)  # fmt: skip
    agent = HyPlanAgent(net, cfg, sim.config, name=HYPLAN_VARIANT_AGENTS[variant], calibration=cal)
    agent.files["checkpoint"] = path
    if cal is not None:
        agent.files["calibration"] = calibration_path(cfg.critic, cfg.confidence)
    return agent


class _SlotAgents:
    """Slot ``i``'s :class:`HyPlanAgent` (seed ``config.seed + 7919 (i + 1)``), sharing
    ``net`` and ``calibration`` (and ``evaluator``, when the slots plan in lockstep). A
    class rather than a closure, so that the policy pickles into a collector's worker
    process."""

    def __init__(self, net: NavPPO, config: HyPlanConfig, sim_config: SimConfig,
                 calibration: Calibration | None,
                 evaluator: LockstepEvaluator | None = None) -> None:  # fmt: skip
        self.net, self.config = net, config
        self.sim_config, self.calibration = sim_config, calibration
        self.evaluator = evaluator

    def __call__(self, i: int) -> HyPlanAgent:
        cfg = replace(self.config, seed=self.config.seed + 7919 * (i + 1))
        return HyPlanAgent(self.net, cfg, self.sim_config, calibration=self.calibration,
                           evaluator=self.evaluator)  # fmt: skip


class HyPlanTrainingPolicy(AgentPolicy):
    """HyPlan as the collector policy of ``hyplan train`` (paper Alg. 2 and 3).

    Per env step: runs the NavPPO actor (trunk + actor head; writes ``"logits"`` and the
    next LSTM state ``("next", "recurrent_state_*")``), then one :class:`HyPlanAgent`
    decision per batch slot (the slot's ``s_{t-1}``, ``r_{t-1}`` and ``acc_{t-1}`` read
    from the tensordict), and writes

    * ``"acc"`` (int64) sampled from ``pi^{IS-DESPOT*}`` and ``"acc_log_prob"``, the
      actor's log-probability of that action;
    * ``"steer"`` ``[1]`` from the perception transform (``"planned_steer"``);
    * ``"planner_pi"`` ``[3]``, ``"planner_<stat>"`` ``[1]`` (:mod:`hyplan.keys`) and
      ``"planner_value"`` ``[1]`` (the critic's root value).

    Args:
        net: the NavPPO network (shared with ``actor``; updated in place by the learner).
        actor: NavPPO's TorchRL actor (``make_navppo(...).actor``).
        config: agent settings (slot ``i`` gets seed ``config.seed + 7919 (i + 1)``).
        calibration: the deployment statistics when ``config.calibration`` is not
            ``"none"`` (default: training bounds, ``L = L_tr``).
        lockstep: with a batched env, plan the slots' decisions in threads whose critic
            calls share forward passes (:mod:`hyplan.agents.lockstep`); else one after
            the other. The searches' budgets then count each other's time: use a trial cap.
    """

    def __init__(
        self,
        net: NavPPO,
        actor: Any,
        config: HyPlanConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        calibration: Calibration | None = None,
        lockstep: bool = False,
    ) -> None:
        cfg = config or HyPlanConfig()
        evaluator = LockstepEvaluator(net) if lockstep else None
        make = _SlotAgents(net, cfg, sim_config, calibration, evaluator)
        super().__init__(make, planner=True, sim_config=sim_config)
        self.lockstep = LockstepRunner(evaluator) if evaluator is not None else None
        self.config = cfg
        self.net = net
        self.actor = actor
        self.calibration = calibration
        self.rng = np.random.default_rng(cfg.seed)
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *self.in_keys, PLANNED_STEER_KEY]))
        self.out_keys = list(dict.fromkeys([*actor.out_keys, *self.out_keys, LOG_PROB_KEY,
                                            PLANNER_VALUE_KEY]))  # fmt: skip

    def rng_state(self) -> dict[str, Any]:
        """The sampling generators' states (saved with a training checkpoint)."""
        return {
            "policy": self.rng.bit_generator.state,
            "planners": [a.action_rng.bit_generator.state for a in self.agents],
        }

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`rng_state`'s output."""
        self.rng.bit_generator.state = state["policy"]
        for i, s in enumerate(state.get("planners", [])):
            self._ensure(i + 1)
            self.agents[i].action_rng.bit_generator.state = s  # type: ignore[attr-defined]

    def episode_seed(self, slot: int) -> int | None:
        return int(self.rng.integers(2**31))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = self.actor(tensordict)
        bs = td.batch_size
        b = int(math.prod(bs)) if len(bs) else 1
        prev_r = td["prev_reward"].reshape(b).double().numpy()
        prev_a = td["prev_acc"].reshape(b).numpy()
        starts = self.episode_starts(td, b)
        hid = td[HIDDEN_KEY].reshape(b, -1)
        cel = td[CELL_KEY].reshape(b, -1)
        obs = []
        for i, o in enumerate(self.observations(td)):
            hidden = (hid[i].clone(), cel[i].clone())
            if starts[i]:
                hidden = (torch.zeros_like(hidden[0]), torch.zeros_like(hidden[1]))
            obs.append(replace(o, prev_reward=float(prev_r[i]), prev_acc=int(prev_a[i]),
                               recurrent=hidden))  # fmt: skip
        decisions = self.act_all(td, obs)
        self.write(td, decisions)
        acc_t = td["acc"]
        logp = F.log_softmax(td[LOGITS_KEY], -1).gather(-1, acc_t.unsqueeze(-1)).squeeze(-1)
        td.set(LOG_PROB_KEY, logp)
        if PLANNED_STEER_KEY in td:
            td.set("steer", td[PLANNED_STEER_KEY].reshape(*bs, 1).clone())
        values = np.array([np.nan if d.value is None else d.value for d in decisions], np.float32)
        td.set(PLANNER_VALUE_KEY, torch.as_tensor(values).reshape(*bs, 1))
        return td
