"""The NavPPO critic as IS-DESPOT*'s bound callbacks (HyPlan, paper Alg. 2-4).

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
node's depth on; :mod:`planners.search` applies the ``gamma**depth`` and weight factors of
DESPOT's global values itself, in WEU and the backups), so the critic's value is passed
as it is; multiplying it by ``gamma**depth`` here, as HyLEAP's C++ search with global
values needed, would discount deep nodes twice. ``U >= L`` is enforced per node
(``U = max(V, L_tr)``) before the search sees it.

Deployment hook: with a confidence function ``phi(value_mean, value_var) -> [m]`` in
``[0, 1]`` (CRUDE calibration, a later issue) the lower bound becomes
``L(b) = (1 - phi_b) L_tr(b) + phi_b U(b)`` (:func:`planners.search.vertical_pruning_lower`),
the value statistics coming from ``F`` MC-dropout passes; ``phi = None`` (default) gives
``L = L_tr``, the training bound.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from envs.actions import NUM_ACTIONS
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.render import IntentionRenderer
from envs.scenarios import PEDESTRIAN_SIZE_M
from envs.state import Ego, Exo
from hyplan.models.navppo import NavPPO, build_x_in
from planners.driving_model import DrivingModel
from planners.model import BoundQuery
from planners.search import vertical_pruning_lower

__all__ = ["ConfidenceFn", "CriticContext", "NodeCritic"]

ConfidenceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``phi(value_mean [m], value_var [m]) -> [m]`` confidence in ``[0, 1]`` per node."""


@dataclass
class CriticContext:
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
        net_ms: this decision's time inside the network's forward calls [ms] (Table II's
            NNET; node rendering, ``x_in`` and ``L_tr`` excluded); zeroed by ``begin`` and
            ``forget``.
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
        self.net_ms = 0.0
        self._model: DrivingModel | None = None
        self._ctx: CriticContext | None = None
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
    def begin(self, ctx: CriticContext) -> None:
        """Start a decision: forget the node states of the previous search."""
        self._ctx = ctx
        self.net_ms = 0.0
        self._evaluated[:] = False
        self._cache_ids = None
        self.root_value = None

    def forget(self) -> None:
        """Before a decision: no root state or value until this decision's root is evaluated."""
        self._evaluated[0] = False
        self.root_value = None
        self.net_ms = 0.0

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
        cost = np.array([rw.action_cost(a) for a in range(NUM_ACTIONS)])
        reward = rw.speed_term(speed, v_max) - np.where(acts >= 0, cost[np.maximum(acts, 0)], 0.0)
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
        t0 = time.perf_counter()
        try:
            ev, (h1, c1) = self.net.evaluate_nodes_with_state(
                images, x_in, hidden, self.mc_passes if use_mc else 1
            )
        finally:
            self.net_ms += 1e3 * (time.perf_counter() - t0)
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


