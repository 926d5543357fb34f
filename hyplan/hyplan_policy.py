"""HyPlan's velocity planner: IS-DESPOT* bounded by the NavPPO critic (paper Alg. 2, 3, 4).

Training (paper Alg. 2, "HyPlan modules during training"): IS-DESPOT* searches a belief
tree with the hand-made lower bound ``L(b) = L_tr(b)`` and the upper bound
``U(b) = V_theta(I_b)``, the NavPPO critic on the belief node's intention image; the
executed speed action is *sampled* from the planner's policy ``pi^{IS-DESPOT*}`` (a
tempered softmax of the root Q lower bounds), which is also the denominator of the
planner-ratio PPO loss.

How the critic bounds the nodes (HyLEAP's recipe, REFERENCE.md section 7): the search
hands *all* new belief nodes of one expansion to the bound callbacks at once
(:class:`planners.model.BoundQuery`), and :class:`NodeCritic` evaluates them in one
:meth:`hyplan.models.navppo.NavPPO.evaluate_nodes_with_state` call. Each node gets

* its parent's LSTM state ``s`` (the root: the agent's state ``s_{t-1}`` carried between
  decisions; a child: the state its parent's evaluation produced), so the critic reads
  the node as the next step of the episode;
* an intention image and ``x_in`` drawn from the node's *first scenario*: the root uses
  the perception pipeline's image of the real observation; a deeper node is rendered
  from that scenario's ego pose and exo agents (boxes plus constant-velocity paths), with
  the ego's past path and the decision's planned path; ``x_in = (r, one-hot a, v)`` with
  ``a`` the action into the node, ``v`` the scenario's ego speed and ``r`` the step's
  speed and action-change reward (the near-miss term is not known per node and left out).

Value scale: the search stores *local* node values (the discounted return from the
node's depth on; :mod:`planners.despot` applies the ``gamma**depth`` and weight factors of
DESPOT's global values itself, in WEU and the backups), so the critic's value is passed
as it is; multiplying it by ``gamma**depth`` here, as HyLEAP's C++ search with global
values needed, would discount deep nodes twice. ``U >= L`` is enforced per node
(``U = max(V, L_tr)``) before the search sees it.

Deployment hook: with a confidence function ``phi(value_mean, value_var) -> [m]`` in
``[0, 1]`` (CRUDE calibration, a later issue) the lower bound becomes
``L(b) = (1 - phi_b) L_tr(b) + phi_b U(b)`` (:func:`planners.despot.vertical_pruning_lower`),
the value statistics coming from ``F`` MC-dropout passes; ``phi = None`` (default) gives
``L = L_tr``, the training bound.

:class:`HyPlanPlanner` is the per-episode planner (wrapping
:class:`planners.isdespotp.IsDespotPAgent` with the two bound factories);
:class:`HyPlanTrainingPolicy` is the TorchRL collector policy of ``hyplan train``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch.nn import functional as F

from envs.actions import NUM_ACTIONS, Action
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.render import IntentionRenderer
from envs.scenarios import PEDESTRIAN_SIZE_M
from envs.state import Ego, Exo
from hyplan.models.navppo import (
    CELL_KEY,
    HIDDEN_KEY,
    LOG_PROB_KEY,
    LOGITS_KEY,
    NavPPO,
    build_x_in,
)
from hyplan.perception import PLANNED_STEER_KEY, family_of
from planners.despot import DespotConfig, vertical_pruning_lower
from planners.driving_model import DrivingModel, DrivingModelConfig
from planners.isdespotp import STATS_KEYS, AgentObservation, IsDespotPAgent, IsDespotPConfig
from planners.model import BoundQuery
from planners.pipeline import Perception, PerceptionPipeline, PipelineConfig

__all__ = [
    "ConfidenceFn",
    "HyPlanPlanner",
    "HyPlanPolicyConfig",
    "HyPlanTrainingPolicy",
    "NodeCritic",
    "PlannerDecision",
]

ConfidenceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``phi(value_mean [m], value_var [m]) -> [m]`` confidence in ``[0, 1]`` per node."""

PLANNER_PI_KEY = "planner_pi"


@dataclass(frozen=True)
class HyPlanPolicyConfig:
    """The planner of HyPlan: IS-DESPOT* settings plus how the action is chosen.

    Attributes:
        agent: search (K, D, gamma, budget), driving model, belief and pipeline settings;
            the pipeline must render the intention image (the root node's input).
        sample_action: sample acc from pi (training, Alg. 2) or take the search's argmax
            of the root Q lower bounds (deployment).
        mc_passes: ``F`` MC-dropout passes when a confidence function is used.
        seed: seed of the action sampling and of the per-episode search seeds.
    """

    agent: IsDespotPConfig = field(
        default_factory=lambda: IsDespotPConfig(pipeline=PipelineConfig(render_image=True))
    )
    sample_action: bool = True
    mc_passes: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.agent.pipeline.render_image:
            raise ValueError("HyPlan's pipeline must render the intention image")

    @staticmethod
    def for_training(
        num_scenarios: int = 100,
        time_budget_s: float = 0.075,
        max_trials: int | None = None,
        max_depth: int = 20,
        discount: float = 0.98,
        seed: int = 0,
        sample_action: bool = True,
    ) -> HyPlanPolicyConfig:
        """Training settings: small K and budget (CPU), pruning off (L = L_tr)."""
        search = DespotConfig(
            num_scenarios=num_scenarios,
            max_depth=max_depth,
            discount=discount,
            time_budget_s=time_budget_s,
            max_trials=max_trials,
        )
        agent = IsDespotPConfig(
            search=search,
            model=DrivingModelConfig(discount=discount),
            pipeline=PipelineConfig(render_image=True),
            seed=seed,
        )
        return HyPlanPolicyConfig(agent=agent, sample_action=sample_action, seed=seed)


class _StashingPipeline(PerceptionPipeline):
    """The shared pipeline, keeping its last result and the ego's past path for the critic."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.last: Perception | None = None
        self.past: list[np.ndarray] = []

    def reset(self) -> None:
        super().reset()
        self.last = None
        self.past = []

    def perceive(self, family: str, ego: np.ndarray, *args: Any, **kwargs: Any) -> Perception:
        if self.family is not None and family != self.family:
            self.past = []
        self.last = None
        self.past.append(np.asarray(ego, np.float64).reshape(len(Ego))[[Ego.X, Ego.Y]].copy())
        self.past = self.past[-self.config.past_len :]
        self.last = super().perceive(family, ego, *args, **kwargs)
        return self.last


@dataclass
class _DecisionContext:
    """What every node evaluation of one decision shares."""

    family: str
    root_image: np.ndarray  # uint8 [84, 84, 3]
    root_x_in: np.ndarray  # [5]
    root_hidden: tuple[torch.Tensor, torch.Tensor]  # ([H], [H]) = s_{t-1}
    ego_past: np.ndarray  # [P, 2]
    plan: np.ndarray  # [Q, 2]


class NodeCritic:
    """The NavPPO critic as IS-DESPOT*'s bound callbacks for one decision at a time.

    Args:
        net: the NavPPO network.
        sim_config: ego geometry and reward weights (for the node images and ``x_in``).
        confidence: ``phi`` for the deployment lower bound; None gives ``L = L_tr``.
        mc_passes: ``F`` passes when ``confidence`` is given (MC dropout switched on).

    Attributes:
        calls: network evaluations so far (one per bound query, i.e. per expansion + root).
        nodes: belief nodes evaluated so far.
    """

    def __init__(
        self,
        net: NavPPO,
        sim_config: SimConfig = DEFAULT_CONFIG,
        confidence: ConfidenceFn | None = None,
        mc_passes: int = 10,
    ) -> None:
        self.net = net
        self.sim_config = sim_config
        self.confidence = confidence
        self.mc_passes = int(mc_passes)
        self.renderer = IntentionRenderer()
        self._dropouts = net.mc_dropout_layers()
        self.calls = 0
        self.nodes = 0
        self._model: DrivingModel | None = None
        self._ctx: _DecisionContext | None = None
        hid = net.config.lstm_hidden
        self._h = torch.zeros(256, hid)
        self._c = torch.zeros(256, hid)
        self._evaluated = np.zeros(256, bool)
        self._cache_ids: np.ndarray | None = None
        self._cache_ltr: np.ndarray | None = None
        self._cache_upper: np.ndarray | None = None
        self._cache_mean: np.ndarray | None = None
        self._cache_var: np.ndarray | None = None
        self.root_value: float | None = None

    # -- per decision ------------------------------------------------------------------
    def begin(self, ctx: _DecisionContext) -> None:
        """Start a decision: forget the node states of the previous search."""
        self._ctx = ctx
        self._evaluated[:] = False
        self._cache_ids = None
        self.root_value = None

    def bind(self, model: DrivingModel) -> None:
        """Use ``model`` (this decision's driving POMDP) for ``L_tr``."""
        self._model = model

    def root_state(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``s_t``: the root's LSTM state after its evaluation (None if not evaluated)."""
        if not self._evaluated[0]:
            return None
        return self._h[0].clone(), self._c[0].clone()

    # -- node inputs -------------------------------------------------------------------
    def _reserve(self, n: int) -> None:
        cap = self._h.shape[0]
        if n <= cap:
            return
        new = max(n, 2 * cap)
        pad = new - cap
        self._h = torch.cat([self._h, torch.zeros(pad, self._h.shape[1])])
        self._c = torch.cat([self._c, torch.zeros(pad, self._c.shape[1])])
        self._evaluated = np.concatenate([self._evaluated, np.zeros(pad, bool)])

    def _node_image(self, row: np.ndarray, model: DrivingModel) -> np.ndarray:
        """Intention image of a scenario row: its ego pose, its exo agents, the plan."""
        ctx = self._ctx
        assert ctx is not None
        lay = model.layout
        ego = row[lay.ego]
        exo = row[lay.exo].reshape(lay.num_exo, len(Exo))
        present = exo[:, Exo.PRESENT] > 0.5
        ex = exo[present]
        boxes = np.zeros((ex.shape[0], 5))
        boxes[:, 0] = ex[:, Exo.X]
        boxes[:, 1] = ex[:, Exo.Y]
        boxes[:, 2] = ex[:, Exo.YAW]
        boxes[:, 3] = boxes[:, 4] = PEDESTRIAN_SIZE_M
        steps = np.arange(1, 13)[None, :, None] * self.sim_config.timing.decision_dt_s
        vel = np.stack([np.cos(ex[:, Exo.YAW]), np.sin(ex[:, Exo.YAW])], -1) * ex[:, [Exo.SPEED]]
        paths = ex[:, None, [Exo.X, Exo.Y]] + steps * vel[:, None, :]
        past = np.concatenate([ctx.ego_past, ego[None, [Ego.X, Ego.Y]]])
        ec = self.sim_config.ego
        return self.renderer.render(
            ctx.family,
            ego[[Ego.X, Ego.Y, Ego.YAW]],
            (ec.length_m, ec.width_m),
            exo_boxes=boxes,
            exo_paths=paths,
            ego_past=past,
            ego_plan=ctx.plan,
        )

    def node_inputs(
        self, query: BoundQuery, model: DrivingModel
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """``(images [m, 84, 84, 3] uint8, x_in [m, 5], (h [m, H], c [m, H]))`` of the nodes."""
        ctx = self._ctx
        assert ctx is not None
        m = query.num_nodes
        first = query.scenario_offsets[:-1]
        rows = np.asarray(query.states)[first]  # [m, C], each node's first scenario
        lay = model.layout
        images = np.empty((m, *ctx.root_image.shape), np.uint8)
        speed = rows[:, lay.ego][:, Ego.SPEED]
        rw, v_max = self.sim_config.reward, self.sim_config.ego.max_speed_mps
        acts = np.asarray(query.actions, np.int64)
        reward = rw.speed * (speed - v_max) / v_max - rw.action_change * (
            acts != int(Action.MAINTAIN)
        )
        x_in = build_x_in(
            torch.as_tensor(reward, dtype=torch.float32),
            torch.as_tensor(np.where(acts < 0, 0, acts)),
            torch.as_tensor(speed, dtype=torch.float32),
        )
        parents = np.asarray(query.parent_ids, np.int64)
        h = torch.empty(m, self._h.shape[1])
        c = torch.empty(m, self._c.shape[1])
        for j in range(m):
            if parents[j] < 0:
                images[j] = ctx.root_image
                x_in[j] = torch.as_tensor(ctx.root_x_in, dtype=torch.float32)
                h[j], c[j] = ctx.root_hidden
            else:
                images[j] = self._node_image(rows[j], model)
                p = int(parents[j])
                if not self._evaluated[p]:
                    raise RuntimeError(f"parent node {p} has no LSTM state")
                h[j], c[j] = self._h[p], self._c[p]
        return torch.from_numpy(images), x_in, (h, c)

    # -- the bound callbacks -------------------------------------------------------------
    def upper(self, query: BoundQuery) -> np.ndarray:
        """``U(b) = max(V_theta(b), L_tr(b))`` for all new nodes, one network call."""
        model = self._model
        assert model is not None, "bind(model) first"
        images, x_in, hidden = self.node_inputs(query, model)
        use_mc = self.confidence is not None
        before = [d.active for d in self._dropouts]
        for d in self._dropouts:  # MC dropout only for the deployment confidence
            d.active = use_mc
        try:
            ev, (h1, c1) = self.net.evaluate_nodes_with_state(
                images, x_in, hidden, self.mc_passes if use_mc else 1
            )
        finally:
            for d, a in zip(self._dropouts, before):
                d.active = a
        self.calls += 1
        self.nodes += query.num_nodes
        ids = np.asarray(query.node_ids, np.int64)
        self._reserve(int(ids.max()) + 1)
        self._h[ids] = h1
        self._c[ids] = c1
        self._evaluated[ids] = True
        mean = ev.value_mean.double().numpy()
        var = ev.value_var.double().numpy()
        ltr = np.asarray(model.lower_tr(query), np.float64)
        upper = np.maximum(np.where(np.isfinite(mean), mean, ltr), ltr)
        if int(ids.min()) == 0:
            self.root_value = float(mean[int(np.argmin(ids))])
        self._cache_ids, self._cache_ltr, self._cache_upper = ids.copy(), ltr, upper
        self._cache_mean, self._cache_var = mean, var
        return upper

    def lower(self, query: BoundQuery) -> np.ndarray:
        """``L_tr(b)`` (training), or ``(1 - phi) L_tr + phi U`` with a confidence function."""
        ids = np.asarray(query.node_ids, np.int64)
        if self._cache_ids is not None and np.array_equal(ids, self._cache_ids):
            ltr = self._cache_ltr
        else:  # the upper bound was not this critic's: compute L_tr afresh
            assert self._model is not None, "bind(model) first"
            ltr = np.asarray(self._model.lower_tr(query), np.float64)
            self._cache_ids = None
        assert ltr is not None
        if self.confidence is None or self._cache_ids is None:
            return ltr
        assert self._cache_mean is not None and self._cache_var is not None
        phi = np.asarray(self.confidence(self._cache_mean, self._cache_var), np.float64)
        upper = self._cache_upper if query.upper is None else np.asarray(query.upper)
        return vertical_pruning_lower(ltr, upper, phi)


@dataclass
class PlannerDecision:
    """One decision of :class:`HyPlanPlanner`.

    Attributes:
        acc: the executed action (sampled from pi in training, the argmax otherwise).
        greedy_acc: argmax of the root Q lower bounds.
        steer: rad, the pipeline's steering.
        pi: ``[3]`` planner policy (every entry > 0, sums to 1).
        stats: PT, PTN, PTD, BNN, OBF, NNET (``planners.isdespotp.STATS_KEYS`` names).
        state: ``s_t = (h [H], c [H])``, the LSTM state after the root.
        root_value: the critic's value of the root (None if the search failed).
        record: the IS-DESPOT agent's record (tree, paths, image, timings, fallbacks).
    """

    acc: int
    greedy_acc: int
    steer: float
    pi: np.ndarray
    stats: dict[str, float]
    state: tuple[torch.Tensor, torch.Tensor]
    root_value: float | None
    record: dict[str, Any]


class HyPlanPlanner:
    """IS-DESPOT* with ``L = L_tr`` (or the confidence blend) and ``U`` = NavPPO critic.

    Args:
        net: the NavPPO network (its weights may change between decisions).
        config: planner settings.
        sim_config: the simulator's configuration.
        confidence: deployment confidence ``phi``; None (training) gives ``L = L_tr``.
    """

    def __init__(
        self,
        net: NavPPO,
        config: HyPlanPolicyConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        confidence: ConfidenceFn | None = None,
    ) -> None:
        self.config = config or HyPlanPolicyConfig()
        self.net = net
        self.critic = NodeCritic(net, sim_config, confidence, self.config.mc_passes)
        self.agent = IsDespotPAgent(
            self.config.agent,
            sim_config,
            lower_bound=self._lower_factory,
            upper_bound=self._upper_factory,
        )
        self.pipeline = _StashingPipeline(self.config.agent.pipeline, sim_config)
        self.agent.pipeline = self.pipeline
        self.rng = np.random.default_rng(self.config.seed)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (belief, kept path, past; the search seed for this episode)."""
        self.agent.reset(seed)

    def _lower_factory(self, model: DrivingModel) -> Callable[[BoundQuery], np.ndarray]:
        self.critic.bind(model)
        return self.critic.lower

    def _upper_factory(self, model: DrivingModel) -> Callable[[BoundQuery], np.ndarray]:
        self.critic.bind(model)
        self._begin_decision()
        return self.critic.upper

    def _begin_decision(self) -> None:
        p = self.pipeline.last
        if p is None or p.image is None:
            raise RuntimeError("no perception result for this decision")
        prev_reward, prev_acc, hidden = self._pending
        x_in = build_x_in(
            torch.tensor([prev_reward], dtype=torch.float32),
            torch.tensor([prev_acc]),
            torch.tensor([self._speed], dtype=torch.float32),
        )[0].numpy()
        self.critic.begin(
            _DecisionContext(
                family=self.pipeline.family or "",
                root_image=p.image,
                root_x_in=x_in,
                root_hidden=hidden,
                ego_past=np.asarray(self.pipeline.past, np.float64).reshape(-1, 2),
                plan=p.planned_path[:, :2],
            )
        )

    def decide(
        self,
        obs: AgentObservation,
        prev_reward: float,
        prev_acc: int,
        hidden: tuple[torch.Tensor, torch.Tensor],
        sample: bool | None = None,
    ) -> PlannerDecision:
        """Plan one decision; never raises (a failed search gives the safe action).

        Args:
            obs: the observation (as IS-DESPOTp reads it).
            prev_reward, prev_acc: ``r_{t-1}`` and ``acc_{t-1}`` of ``x_in``.
            hidden: ``s_{t-1} = (h [H], c [H])`` (zeros at the start of an episode).
            sample: sample from pi (default: ``config.sample_action``).
        """
        self._pending = (float(prev_reward), int(prev_acc), hidden)
        self._speed = float(np.asarray(obs.ego).reshape(len(Ego))[Ego.SPEED])
        self.critic.root_value = None
        self.critic._evaluated[0] = False
        greedy, steer, rec = self.agent.act(obs)
        pi = np.asarray(rec.get("pi"), np.float64)
        stats_raw = rec.get("stats")
        stats = (
            {k: float(stats_raw[k]) for k in STATS_KEYS}
            if isinstance(stats_raw, dict)
            else dict.fromkeys(STATS_KEYS, 0.0)
        )
        state = self.critic.root_state()
        if state is None:  # the search failed before the root's evaluation
            state = self._root_state_directly(obs, hidden)
        do_sample = self.config.sample_action if sample is None else sample
        acc = int(self.rng.choice(NUM_ACTIONS, p=pi / pi.sum())) if do_sample else int(greedy)
        return PlannerDecision(
            acc=acc,
            greedy_acc=int(greedy),
            steer=float(steer),
            pi=pi,
            stats=stats,
            state=state,
            root_value=self.critic.root_value,
            record=rec,
        )

    def _root_state_directly(
        self, obs: AgentObservation, hidden: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.pipeline.last
        image = p.image if p is not None and p.image is not None else None
        if image is None:
            image = np.zeros((84, 84, 3), np.uint8)
        prev_reward, prev_acc, _ = self._pending
        x_in = build_x_in(
            torch.tensor([prev_reward]), torch.tensor([prev_acc]), torch.tensor([self._speed])
        )
        _, (h1, c1) = self.net.evaluate_nodes_with_state(
            torch.from_numpy(np.ascontiguousarray(image))[None], x_in,
            (hidden[0][None], hidden[1][None]), 1,
        )  # fmt: skip
        return h1[0], c1[0]


class HyPlanTrainingPolicy(TensorDictModuleBase):
    """HyPlan as the collector policy of ``hyplan train`` (paper Alg. 2 and 3).

    Per env step: runs the NavPPO actor (trunk + actor head; writes ``"logits"`` and the
    next LSTM state ``("next", "recurrent_state_*")``), then one IS-DESPOT* search per
    batch slot with :class:`HyPlanPlanner`, and writes

    * ``"acc"`` (int64) sampled from ``pi^{IS-DESPOT*}`` and ``"acc_log_prob"``, the
      actor's log-probability of that action;
    * ``"steer"`` ``[1]`` from the perception transform (``"planned_steer"``);
    * ``"planner_pi"`` ``[3]`` and ``"planner_<stat>"`` ``[1]`` for PT, PTN, PTD, BNN,
      OBF, NNET (``planners.isdespotp.STATS_KEYS`` names), and ``"planner_value"`` ``[1]``
      (the critic's root value).

    Args:
        net: the NavPPO network (shared with ``actor``; updated in place by the learner).
        actor: NavPPO's TorchRL actor (``make_navppo(...).actor``).
        config: planner settings.
        confidence: optional deployment ``phi`` (default: training bounds, ``L = L_tr``).
    """

    def __init__(
        self,
        net: NavPPO,
        actor: TensorDictModuleBase,
        config: HyPlanPolicyConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        confidence: ConfidenceFn | None = None,
    ) -> None:
        super().__init__()
        self.config = config or HyPlanPolicyConfig()
        self.net = net
        self.actor = actor
        self.sim_config = sim_config
        self.confidence = confidence
        self.in_keys = list(dict.fromkeys([*actor.in_keys, "exo_pos", "exo_visible",
                                           "exo_hist", "exo_hist_visible", "layout_id",
                                           "time_s", PLANNED_STEER_KEY]))  # fmt: skip
        self.out_keys = list(dict.fromkeys([*actor.out_keys, "acc", "steer", PLANNER_PI_KEY,
                                            *(f"planner_{k}" for k in STATS_KEYS),
                                            "planner_value"]))  # fmt: skip
        self.planners: list[HyPlanPlanner] = []
        self.rng = np.random.default_rng(self.config.seed)
        self.last_decisions: list[PlannerDecision] = []

    def rng_state(self) -> dict[str, Any]:
        """The sampling generators' states (saved with a training checkpoint)."""
        return {
            "policy": self.rng.bit_generator.state,
            "planners": [p.rng.bit_generator.state for p in self.planners],
        }

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`rng_state`'s output."""
        self.rng.bit_generator.state = state["policy"]
        for i, s in enumerate(state.get("planners", [])):
            self._ensure(i + 1)
            self.planners[i].rng.bit_generator.state = s

    def _ensure(self, b: int) -> None:
        while len(self.planners) < b:
            i = len(self.planners)
            cfg = replace(self.config, seed=self.config.seed + 7919 * (i + 1))
            self.planners.append(HyPlanPlanner(self.net, cfg, self.sim_config, self.confidence))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = self.actor(tensordict)
        bs = td.batch_size
        b = int(math.prod(bs)) if len(bs) else 1
        self._ensure(b)
        n_e = td["ego"].shape[-1]
        ego = td["ego"].reshape(b, n_e).double().numpy()
        n = td["exo_pos"].shape[-2]
        h_len = td["exo_hist"].shape[-3]
        pos = td["exo_pos"].reshape(b, n, 2).double().numpy()
        vis = td["exo_visible"].reshape(b, n).numpy().astype(bool)
        hist = td["exo_hist"].reshape(b, h_len, n, 2).double().numpy()
        hvis = td["exo_hist_visible"].reshape(b, h_len, n).numpy().astype(bool)
        lid = td["layout_id"].reshape(b).numpy()
        t_s = td["time_s"].reshape(b).double().numpy()
        prev_r = td["prev_reward"].reshape(b).double().numpy()
        prev_a = td["prev_acc"].reshape(b).numpy()
        is_init = td["is_init"].reshape(b).numpy().astype(bool)
        hid = td[HIDDEN_KEY].reshape(b, -1)
        cel = td[CELL_KEY].reshape(b, -1)
        acc = np.zeros(b, np.int64)
        pi = np.zeros((b, NUM_ACTIONS), np.float32)
        stats = np.zeros((b, len(STATS_KEYS)), np.float32)
        values = np.full(b, np.nan, np.float32)
        self.last_decisions = []
        for i in range(b):
            planner = self.planners[i]
            hidden = (hid[i].clone(), cel[i].clone())
            if is_init[i]:
                planner.reset(int(self.rng.integers(2**31)))
                hidden = (torch.zeros_like(hidden[0]), torch.zeros_like(hidden[1]))
            obs = AgentObservation(
                family_of(lid[i]), ego[i], pos[i], vis[i], hist[i], hvis[i], float(t_s[i])
            )
            dec = planner.decide(obs, float(prev_r[i]), int(prev_a[i]), hidden)
            acc[i] = dec.acc
            pi[i] = dec.pi
            stats[i] = [dec.stats[k] for k in STATS_KEYS]
            if dec.root_value is not None:
                values[i] = dec.root_value
            self.last_decisions.append(dec)
        acc_t = torch.as_tensor(acc).reshape(bs)
        logp = F.log_softmax(td[LOGITS_KEY], -1).gather(-1, acc_t.unsqueeze(-1)).squeeze(-1)
        td.set("acc", acc_t)
        td.set(LOG_PROB_KEY, logp)
        if PLANNED_STEER_KEY in td:
            td.set("steer", td[PLANNED_STEER_KEY].reshape(*bs, 1).clone())
        else:
            steer = np.array([d.steer for d in self.last_decisions], np.float32)
            td.set("steer", torch.as_tensor(steer).reshape(*bs, 1))
        td.set(PLANNER_PI_KEY, torch.as_tensor(pi).reshape(*bs, NUM_ACTIONS))
        for j, k in enumerate(STATS_KEYS):
            td.set(f"planner_{k}", torch.as_tensor(stats[:, j].copy()).reshape(*bs, 1))
        td.set("planner_value", torch.as_tensor(values).reshape(*bs, 1))
        return td
