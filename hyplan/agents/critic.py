"""The NavPPO critic as IS-DESPOT*'s bound callbacks (HyPlan, paper Alg. 2-4).

How the critic bounds the nodes (HyLEAP's recipe, REFERENCE.md section 7): the search
hands *all* new belief nodes of one expansion to the bound callbacks at once
(:class:`planners.model.BoundQuery`), and :meth:`NodeCritic.upper` evaluates them in one
:meth:`hyplan.models.navppo.NavPPO.evaluate_nodes_with_state` call (the lower bound is
the model's ``L_tr``, which the search hands to the upper bound). Each node gets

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

Deployment (paper Alg. 4): with ``value_stats`` (``calNavPPO`` + ``getConfidence``: raw
MC-dropout ``(mean, var)`` of ``F`` passes -> ``(mu~, sigma~^2, phi)``, from
:class:`calibration.Calibration`) the upper bound is ``U = max(mu~, L_tr)`` and, with
``prune``, it comes with its confidence phi (:class:`planners.model.UpperBound`): the
search then blends the lower bound, ``L(b) = (1 - phi_b) L_tr(b) + phi_b U(b)``
(vertical pruning, :mod:`planners.search.loop`); without ``prune`` it stays ``L_tr``.
Without ``value_stats`` (default) the bounds are the training ones. Every evaluated
node's ``L_tr``, ``phi``, ``mu~`` and ``sigma~`` are kept by node id for the recorded tree
(:meth:`NodeCritic.node_arrays`).

The MC-dropout masks come from the critic's own ``generator`` (one ``[m, F, H]`` draw per
network call while MC dropout is on), which the agent seeds per episode (:meth:`NodeCritic.seed`):
an episode's values do not depend on what ran before it in the process.

With ``visible_only`` a belief node's image shows only the exo agents the ego could observe
from that node (the simulator's visibility rule applied to the node's first scenario): the
critic learned from root images of visible agents and is not asked about hypothetical
hidden pedestrians drawn in.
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
from hyplan.models.navppo import NavPPO, NodeEvaluation, build_x_in
from planners.driving.model import DrivingModel
from planners.model import BoundQuery, UpperBound
from planners.pipeline import PipelineConfig

__all__ = ["CriticContext", "NodeCritic", "ValueStats"]

ValueStats = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""``(raw mean [m], raw var [m]) -> (mu [m], var [m], phi [m])``: the values the bounds use
(``calNavPPO`` and ``getConfidence`` of Alg. 4)."""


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
        mc_passes: ``F`` passes when ``value_stats`` is given (MC dropout switched on).
        value_stats: deployment statistics (module docstring); None gives the training
            bounds (one deterministic pass, ``L = L_tr``).
        prune: with ``value_stats``, the upper bound brings its confidence, so that the
            search blends the lower bound (vertical pruning); else ``L = L_tr``.
        visible_only: node images show only the agents observable from the node.
        frozen: evaluate with :meth:`NavPPO.frozen_evaluator` (less overhead per call; the
            same outputs to float rounding).
        evaluator: the network call to use instead (a
            :class:`~hyplan.agents.lockstep.LockstepEvaluator` shared by several scenes'
            searches; it switches MC dropout itself, by the number of passes, and draws
            each search's masks from the generator its call brings). A decision's
            ``net_ms`` then includes the wait for the other searches' calls.
        seed: the first seed of :attr:`generator` (:meth:`seed` sets another).

    Attributes:
        generator: the source of the MC-dropout masks.
        calls: network evaluations so far (one per bound query, i.e. per expansion + root).
        nodes: belief nodes evaluated so far.
        net_ms: this decision's time inside the network's forward calls [ms] (Table II's
            NNET; node rendering, ``x_in`` and ``L_tr`` excluded); zeroed by ``begin`` and
            ``forget``.
        render_ms, inputs_ms: this decision's time drawing node images, and preparing the
            other node inputs (``x_in``, LSTM states, visibility) [ms]; ``rendered``: node
            images drawn in this decision.
    """

    def __init__(
        self,
        net: NavPPO,
        sim_config: SimConfig = DEFAULT_CONFIG,
        mc_passes: int = 10,
        value_stats: ValueStats | None = None,
        prune: bool = True,
        visible_only: bool = False,
        frozen: bool = False,
        evaluator: Callable[..., tuple[NodeEvaluation, tuple[torch.Tensor, torch.Tensor]]]
        | None = None,
        seed: int = 0,
    ) -> None:
        self.net = net
        self.generator = torch.Generator().manual_seed(int(seed))
        self._evaluator = evaluator
        # the network call: eager, or the frozen fast path for fixed weights (deployment)
        self._frozen = net.frozen_evaluator() if frozen else None
        self.sim_config = sim_config
        self.mc_passes = int(mc_passes)
        self.value_stats = value_stats
        self.prune = bool(prune)
        self.visible_only = bool(visible_only)
        self.renderer = IntentionRenderer()
        self._dropouts = net.mc_dropout_layers()
        self.calls = 0
        self.nodes = 0
        self.net_ms = 0.0
        self.render_ms = 0.0
        self.inputs_ms = 0.0
        self.rendered = 0
        self._model: DrivingModel | None = None
        self._ctx: CriticContext | None = None
        hid = net.config.lstm_hidden
        self._h = torch.zeros(256, hid)
        self._c = torch.zeros(256, hid)
        self._evaluated = np.zeros(256, bool)
        # per node id, for the recorded tree: L_tr, phi, calibrated mean and deviation
        self._node_vals = np.full((256, 4), np.nan)
        self.root_value: float | None = None

    def seed(self, seed: int) -> None:
        """Restart the MC-dropout masks' generator (an episode's start)."""
        self.generator.manual_seed(int(seed))

    def __getstate__(self) -> dict:
        # A torch.Generator does not survive torch.multiprocessing's pickler (its state
        # tensor goes through shared memory, which fails: "unable to resize file"), so a
        # critic sent to a collector's worker process carries its generator's state as
        # bytes (the worker's episodes re-seed it anyway, at every reset).
        state = dict(self.__dict__)
        state["generator"] = bytes(self.generator.get_state().numpy())
        return state

    def __setstate__(self, state: dict) -> None:
        gen_state = state.pop("generator")
        self.__dict__.update(state)
        self.generator = torch.Generator()
        self.generator.set_state(torch.frombuffer(bytearray(gen_state), dtype=torch.uint8))

    # -- per decision ------------------------------------------------------------------
    def begin(self, ctx: CriticContext) -> None:
        """Start a decision: forget the node states of the previous search."""
        self._ctx = ctx
        self._zero_times()
        self._evaluated[:] = False
        self._node_vals[:] = np.nan
        self.root_value = None

    def forget(self) -> None:
        """Before a decision: no root state or value until this decision's root is evaluated."""
        self._evaluated[0] = False
        self.root_value = None
        self._zero_times()

    def _zero_times(self) -> None:
        self.net_ms = self.render_ms = self.inputs_ms = 0.0
        self.rendered = 0

    def bind(self, model: DrivingModel) -> None:
        """Use ``model`` (this decision's driving POMDP): its ``L_tr`` is the lower bound,
        and the node images and inputs read its layout."""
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
        self._node_vals = np.concatenate([self._node_vals, np.full((pad, 4), np.nan)])

    def node_arrays(self, n: int) -> dict[str, np.ndarray]:
        """``{"L_tr", "phi", "mu_cal", "sd_cal"}`` ``[n]`` of this decision's nodes 0..n-1
        (NaN where the critic did not evaluate the node; phi / mu / sd only at deployment)."""
        self._reserve(n)
        v = self._node_vals[:n]
        return {"L_tr": v[:, 0].copy(), "phi": v[:, 1].copy(), "mu_cal": v[:, 2].copy(),
                "sd_cal": v[:, 3].copy()}  # fmt: skip

    def _node_image(
        self, row: np.ndarray, model: DrivingModel, visible: np.ndarray | None = None
    ) -> np.ndarray:
        """Intention image of a scenario row: its ego pose, its exo agents (those in
        ``visible [N]`` when given), the plan. The per-node reference of
        :meth:`_node_images` (the search uses that one; a test holds them equal)."""
        ctx = self._ctx
        assert ctx is not None
        lay = model.layout
        ego = row[lay.ego]
        exo = row[lay.exo].reshape(lay.num_exo, len(Exo))
        present = exo[:, Exo.PRESENT] > 0.5
        if visible is not None:
            present &= visible
        ex = exo[present]
        boxes = np.zeros((ex.shape[0], 5))
        boxes[:, 0] = ex[:, Exo.X]
        boxes[:, 1] = ex[:, Exo.Y]
        boxes[:, 2] = ex[:, Exo.YAW]
        boxes[:, 3] = boxes[:, 4] = PEDESTRIAN_SIZE_M
        horizon = PipelineConfig.horizon_steps  # the exo paths the pipeline predicts
        steps = np.arange(1, horizon + 1)[None, :, None] * self.sim_config.timing.decision_dt_s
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

    def _node_images(
        self, rows: np.ndarray, model: DrivingModel, visible: np.ndarray | None = None
    ) -> np.ndarray:
        """``[k, 84, 84, 3]`` the images of ``_node_image`` for scenario rows ``[k, C]`` in
        one :meth:`envs.render.IntentionRenderer.render_batch` call (pixel-identical)."""
        ctx = self._ctx
        assert ctx is not None
        lay = model.layout
        k = rows.shape[0]
        ego = rows[:, lay.ego]
        exo = rows[:, lay.exo].reshape(k, lay.num_exo, len(Exo))
        mask = exo[..., Exo.PRESENT] > 0.5
        if visible is not None:
            mask &= visible
        boxes = np.zeros((k, lay.num_exo, 5))
        boxes[..., :3] = exo[..., [Exo.X, Exo.Y, Exo.YAW]]
        boxes[..., 3:] = PEDESTRIAN_SIZE_M
        horizon = PipelineConfig.horizon_steps  # the exo paths the pipeline predicts
        steps = np.arange(1, horizon + 1)[:, None] * self.sim_config.timing.decision_dt_s
        yaw = exo[..., Exo.YAW]
        vel = np.stack([np.cos(yaw), np.sin(yaw)], -1) * exo[..., [Exo.SPEED]]
        paths = exo[..., None, [Exo.X, Exo.Y]] + steps * vel[..., None, :]
        ec = self.sim_config.ego
        return self.renderer.render_batch(
            ctx.family, ego[:, [Ego.X, Ego.Y, Ego.YAW]], (ec.length_m, ec.width_m),
            exo_boxes=boxes, exo_mask=mask, exo_paths=paths, ego_past=ctx.ego_past,
            ego_now=ego[:, [Ego.X, Ego.Y]], ego_plan=ctx.plan,
        )  # fmt: skip

    def node_inputs(
        self, query: BoundQuery, model: DrivingModel
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """``(images [m, 84, 84, 3] uint8, x_in [m, 5], (h [m, H], c [m, H]))`` of the nodes."""
        ctx = self._ctx
        assert ctx is not None
        t_start = time.perf_counter()
        render_s = 0.0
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
        root = parents < 0
        kids = np.flatnonzero(~root)
        if root.any():
            images[root] = ctx.root_image
            x_in[torch.from_numpy(root)] = torch.as_tensor(ctx.root_x_in, dtype=torch.float32)
            h[torch.from_numpy(root)], c[torch.from_numpy(root)] = ctx.root_hidden
        if kids.size:
            p = parents[kids]
            if not self._evaluated[p].all():
                raise RuntimeError(f"parent nodes {p[~self._evaluated[p]]} have no LSTM state")
            idx = torch.from_numpy(kids)
            h[idx], c[idx] = self._h[torch.from_numpy(p)], self._c[torch.from_numpy(p)]
            vis = None
            if self.visible_only:
                vis = model.sim.observe(model.unpack(rows[kids])).visible  # [k, N]
            t0 = time.perf_counter()
            images[kids] = self._node_images(rows[kids], model, vis)
            render_s = time.perf_counter() - t0
            self.rendered += int(kids.size)
        self.render_ms += 1e3 * render_s
        self.inputs_ms += 1e3 * (time.perf_counter() - t_start - render_s)
        return torch.from_numpy(images), x_in, (h, c)

    def _evaluate_own(
        self, images: torch.Tensor, x_in: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor], passes: int, use_mc: bool,
    ) -> tuple[NodeEvaluation, tuple[torch.Tensor, torch.Tensor]]:  # fmt: skip
        """This critic's network call (eager or frozen), MC dropout on only for the
        deployment confidence (``use_mc``, the masks from :attr:`generator`) and restored
        after."""
        before = [d.active for d in self._dropouts]
        for d in self._dropouts:
            d.active = use_mc
        try:
            evaluate = self._frozen or self.net.evaluate_nodes_with_state
            if not use_mc:  # no masks to draw
                return evaluate(images, x_in, hidden, passes)
            return evaluate(images, x_in, hidden, passes, self.generator)
        finally:
            for d, a in zip(self._dropouts, before):
                d.active = a

    # -- the bound callback -------------------------------------------------------------
    def upper(self, query: BoundQuery) -> np.ndarray | UpperBound:
        """``U(b) = max(V_theta(b), L_tr(b))`` for all new nodes, one network call
        (``V`` = the calibrated mean ``mu~`` at deployment; ``L_tr`` = ``query.lower``, the
        search's lower bound, or the model's when the query has none). With ``prune`` and
        ``value_stats``, an :class:`~planners.model.UpperBound` of U and phi: the search
        blends the lower bound (vertical pruning)."""
        model = self._model
        assert model is not None, "bind(model) first"
        images, x_in, hidden = self.node_inputs(query, model)
        use_mc = self.value_stats is not None
        passes = self.mc_passes if use_mc else 1
        t0 = time.perf_counter()
        try:
            if self._evaluator is not None:  # shared by several searches; sets MC dropout
                ev, (h1, c1) = self._evaluator(images, x_in, hidden, passes, self.generator)
            else:
                ev, (h1, c1) = self._evaluate_own(images, x_in, hidden, passes, use_mc)
        finally:
            self.net_ms += 1e3 * (time.perf_counter() - t0)
        self.calls += 1
        self.nodes += query.num_nodes
        ids = np.asarray(query.node_ids, np.int64)
        self._reserve(int(ids.max()) + 1)
        self._h[ids] = h1
        self._c[ids] = c1
        self._evaluated[ids] = True
        mean = ev.value_mean.double().numpy()
        var = ev.value_var.double().numpy()
        ltr = np.asarray(model.lower_tr(query) if query.lower is None else query.lower,
                         np.float64)  # fmt: skip
        phi = None
        if self.value_stats is not None:
            mean, var, phi = (np.asarray(a, np.float64) for a in self.value_stats(mean, var))
            if not np.isfinite(phi).all():  # no confidence where the statistics are broken
                phi = np.where(np.isfinite(phi), phi, 0.0)
        upper = np.maximum(np.where(np.isfinite(mean), mean, ltr), ltr)
        if int(ids.min()) == 0:
            self.root_value = float(mean[int(np.argmin(ids))])
        self._node_vals[ids, 0] = ltr
        if phi is None:
            return upper
        self._node_vals[ids, 1] = phi
        self._node_vals[ids, 2] = mean
        self._node_vals[ids, 3] = np.sqrt(np.maximum(var, 0.0))
        return UpperBound(upper, phi) if self.prune else upper
