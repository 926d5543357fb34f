"""LEADER: IS-DESPOTp whose root scenarios come from a learned attention (Danesh, Cai and
Hsu 2022; REFERENCE.md sections 3 and 7).

:class:`LeaderAgent` is the IS-DESPOT* driving agent (:class:`hyplan.agents.despot.DespotAgent`)
with IS-DESPOTp's hand-made bounds (``L_tr`` and the goal heuristic) and settings. Once per
decision, after the belief update and before the search, the attention generator
(:class:`hyplan.models.leader.LeaderGenerator`) reads the belief over each tracked
pedestrian's 182 intentions and its observed geometry and gives ``w``; the root scenarios'
intentions are drawn from ``w`` and weighted ``b / w``, normalised
(``DrivingModel.intention_proposal``). The network is not called inside the search;
Table II's NNET is that one call's time (0 when no pedestrian is tracked: nothing to attend).

LEADER is built on DESPOT with the attention as the root importance distribution; here the
in-tree IS-DESPOT proposals (pedestrian heading biased towards the car, failed speed
changes) are kept, so LEADER differs from the IS-DESPOTp baseline by the learned root
attention alone. ``--set model.use_proposals=false`` gives the plain-DESPOT variant.

:func:`make_leader` is the registry's factory: the shipped weights
``hyplan/checkpoints/leader.pt`` and ``--set`` overrides of the agent's config.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.config import DEFAULT_CONFIG, SimConfig
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, Decision
from hyplan.agents.despot import DecisionContext, DespotAgent, DespotAgentConfig, hand_made_bounds
from hyplan.agents.isdespotp import isdespotp_config
from hyplan.agents.overrides import apply_overrides
from hyplan.checkpoint import CheckpointError, config_from_dict, load_checkpoint
from hyplan.models.leader import LeaderInputs, LeaderNet, LeaderNetConfig, observation_features
from planners.driving.model import DrivingModel
from planners.model import BoundFn
from planners.path.prediction import TrajectoryPredictor

__all__ = [
    "LEADER_CHECKPOINT",
    "LEADER_KIND",
    "LeaderAgent",
    "LeaderSample",
    "leader_config",
    "load_leader_net",
    "make_leader",
]

LEADER_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "leader.pt"
"""The shipped LEADER weights."""
LEADER_KIND = "leader"
"""Checkpoint ``kind`` of LEADER's networks."""


@dataclass(frozen=True)
class LeaderSample:
    """One decision for LEADER's training: the inputs, the attention used and the value.

    Attributes:
        belief: ``[N, I]`` float32; slots ``[N, S]``; ego ``[E]`` (:func:`observation_features`).
        w: ``[N, I]`` float32, the attention the root scenarios were drawn from.
        value: the planner's returned root value ``L(root)`` of that search.
    """

    belief: np.ndarray
    slots: np.ndarray
    ego: np.ndarray
    w: np.ndarray
    value: float


def leader_config() -> DespotAgentConfig:
    """LEADER's planner settings: IS-DESPOTp's (:func:`isdespotp_config`)."""
    return isdespotp_config()


class LeaderAgent(DespotAgent):
    """IS-DESPOTp with LEADER's root attention (see the module docstring).

    Args:
        net: the trained networks (only the generator is called).
        config: planner settings (default :func:`leader_config`).
        sim_config: the simulator configuration.
        explore_sigma: training only: standard deviation of Gaussian noise added to the
            generator's logit shifts, so that the critic sees attentions around the
            generator's (0 in evaluation).
        collect: keep a :class:`LeaderSample` per searched decision with a tracked
            pedestrian in :attr:`samples` (training).
        predictor: exo path predictor of the pipeline.
        name: the method's name in the results.
    """

    def __init__(
        self,
        net: LeaderNet,
        config: DespotAgentConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        explore_sigma: float = 0.0,
        collect: bool = False,
        predictor: TrajectoryPredictor | None = None,
        name: str = "leader",
    ) -> None:
        if explore_sigma < 0.0:
            raise ValueError(f"LeaderAgent: explore_sigma must be >= 0, got {explore_sigma}")
        super().__init__(name, config or leader_config(), sim_config, self._bounds, predictor)
        self.net = net.eval()
        self.explore_sigma = float(explore_sigma)
        self.collect = bool(collect)
        self.samples: list[LeaderSample] = []
        self.noise_rng = np.random.default_rng(self.config.seed)
        self._nnet_ms: float | None = None
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.training_days: float | None = None  # set by make_leader from the checkpoint

    def reset(self, scene: Any = None, seed: int | None = None) -> None:
        """New episode: the planner's state and the exploration generator (same seed)."""
        super().reset(scene, seed)
        self.noise_rng = np.random.default_rng([self.config.seed if seed is None else seed, 0x1EAD])

    def network_ms(self) -> float | None:
        """This decision's attention forward time [ms] (NNET)."""
        return self._nnet_ms

    def attention(self, belief: np.ndarray, slots: np.ndarray, ego: np.ndarray) -> np.ndarray:
        """``w [N, I]`` float64 of one decision's features (with exploration noise when
        ``explore_sigma`` > 0), rows renormalised."""
        inputs = LeaderInputs.of(belief, slots, ego)
        noise = None
        if self.explore_sigma > 0.0:
            z = self.noise_rng.standard_normal(inputs.belief.shape) * self.explore_sigma
            noise = torch.as_tensor(z, dtype=torch.float32)
        with torch.no_grad():
            w = self.net.generator(inputs, noise)[0].double().numpy()
        return w / w.sum(axis=1, keepdims=True)

    def _bounds(self, model: DrivingModel, ctx: DecisionContext) -> tuple[BoundFn, BoundFn]:
        """The bound factory: sets the model's root intention proposal to the attention,
        then IS-DESPOTp's bounds."""
        belief = model.belief
        if belief is not None and belief.active_slots().any():
            obs = ctx.obs
            t0 = time.perf_counter()
            b, s, e = observation_features(
                belief, obs.ego, obs.exo_hist, obs.exo_hist_visible, obs.exo_visible
            )
            w = self.attention(b, s, e)
            self._nnet_ms = (time.perf_counter() - t0) * 1e3
            model.intention_proposal = w
            self._pending = (b, s, e, w.astype(np.float32))
        return hand_made_bounds(model, ctx)

    def act(self, obs: AgentObservation) -> Decision:
        """One decision (argmax of the root Q lower bounds); never raises."""
        self._pending, self._nnet_ms = None, 0.0
        acc, steer, rec = self.plan(obs)
        pending, self._pending = self._pending, None
        if pending is not None:
            b, s, e, w = pending
            active = s[:, 0] > 0.5
            kl = float((w[active] * np.log(w[active] / np.maximum(b[active], 1e-12))).sum())
            rec["leader_kl"] = kl
            value = rec.get("root_lower")
            if self.collect and value is not None and np.isfinite(value) and rec.get("tree"):
                self.samples.append(LeaderSample(b, s, e, w, float(value)))
        return self.decision(acc, steer, rec)


def load_leader_net(path: str | Path = LEADER_CHECKPOINT) -> tuple[LeaderNet, dict[str, Any]]:
    """LEADER's networks from a checkpoint (the shipped one by default) and its counters.

    Raises:
        CheckpointError: the file is missing (named in the message), not a checkpoint, or
            of another kind.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(
            f"LEADER checkpoint {path} is missing; train one with `hyplan train --method "
            f"leader` and copy its checkpoint.pt there"
        )
    ckpt = load_checkpoint(path, kind=LEADER_KIND, allow_version_mismatch=True)
    net = LeaderNet(config_from_dict(LeaderNetConfig, ckpt.config))
    net.load_state_dict(ckpt.model, strict=True)
    return net.eval(), dict(ckpt.counters)


def make_leader(sim: Simulator, overrides: Mapping[str, str] | None = None) -> LeaderAgent:
    """The registry's factory: the shipped weights (``hyplan/checkpoints/leader.pt``) and
    ``overrides`` of :func:`leader_config`'s fields (``{"search.max_trials": "50"}``,
    :func:`hyplan.agents.overrides.apply_overrides`)."""
    cfg = apply_overrides(leader_config(), overrides)
    net, counters = load_leader_net(LEADER_CHECKPOINT)
    agent = LeaderAgent(net, cfg, sim.config)
    agent.files["checkpoint"] = LEADER_CHECKPOINT
    # Table I's training time: the checkpoint's wall time (as the learners').
    agent.training_days = float(counters.get("wall_ms", 0)) / 86_400_000.0
    return agent
