"""HyLEAP: IS-DESPOT with a learned upper bound (Pusse and Klusch 2019; REFERENCE.md 3, 7).

HyLEAP is IS-DESPOT whose *upper* bound of every new belief node is the value of a
NavPPO-architecture network (:mod:`hyplan.models.navppo`), all new nodes of one expansion
evaluated in one batch, each with its parent's LSTM state and an input drawn from the
node's first scenario; the *lower* bound stays the hand-made ``L_tr`` and ``U = max(V, L_tr)``
enforces ``U >= L``. That is exactly HyPlan's training planner (Alg. 2) with its own
network, so :class:`HyLEAPAgent` is :class:`hyplan.agents.hyplan.HyPlanAgent` configured
so (its critic :class:`hyplan.agents.critic.NodeCritic` does the batching): no MC dropout,
no calibration, no pruning, constant-velocity prediction (as IS-DESPOTp), and the action
the argmax of the root Q lower bounds. The search stops after the 0.1 s budget or after
:data:`ROOT_TRIALS` consecutive trials that expand nothing below the root
(:attr:`planners.search.DespotConfig.stop_after_root_trials`), HyLEAP's two rules.

K = 100 scenarios (HyPlan's deployment value: every expansion costs a network call, as in
HyPlan). The weights are ``hyplan/checkpoints/hyleap.pt`` (kind ``navppo/hyleap``),
trained by :mod:`hyplan.learning.hyleap`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from envs.config import DEFAULT_CONFIG, DISCOUNT, SimConfig
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, Decision
from hyplan.agents.despot import DecisionContext
from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig, apply_hyplan_overrides
from hyplan.agents.learners import checkpoint_path, load_network
from hyplan.checkpoint import CheckpointError
from hyplan.models.navppo import NavPPO
from planners.driving.model import DrivingModel
from planners.model import BoundFn, UpperBoundFn

__all__ = ["NAME", "ROOT_TRIALS", "ROOT_X_IN_KEY", "HyLEAPAgent", "hyleap_config", "make_hyleap"]

NAME = "hyleap"
"""The method's name: its agent, its checkpoint (``hyleap.pt``) and its training method."""

ROOT_TRIALS = 5
"""HyLEAP's second stopping rule: this many consecutive trials ending at the root."""

ROOT_X_IN_KEY = "root_x_in"
"""``Decision.info`` key of the root's network input ``x_in [5]`` (training reads it)."""


def hyleap_config(
    num_scenarios: int = 100,
    time_budget_s: float = 0.1,
    max_trials: int | None = None,
    max_depth: int = 20,
    discount: float = DISCOUNT,
    seed: int = 0,
    frozen_critic: bool = True,
) -> HyPlanConfig:
    """HyLEAP's settings as a :class:`HyPlanConfig`: the critic ``hyleap``, L = L_tr,
    one deterministic pass, the argmax action, and HyLEAP's root-trial stopping rule.

    Args:
        num_scenarios, time_budget_s, max_trials, max_depth, discount: the search's K,
            budget [s], trial cap, D and gamma (training caps the trials so that the
            machine's load does not change what is learned).
        seed: the search seed of the agent.
        frozen_critic: the critic's fast path for fixed weights (deployment); training,
            whose weights change between episodes, passes False.
    """
    base = HyPlanConfig.for_training(
        num_scenarios=num_scenarios, time_budget_s=time_budget_s, max_trials=max_trials,
        max_depth=max_depth, discount=discount, seed=seed, sample_action=False,
    )  # fmt: skip
    search = dataclasses.replace(base.agent.search, stop_after_root_trials=ROOT_TRIALS)
    return dataclasses.replace(
        base, agent=dataclasses.replace(base.agent, search=search), critic=NAME,
        frozen_critic=frozen_critic,
    )  # fmt: skip


class HyLEAPAgent(HyPlanAgent):
    """HyLEAP: :class:`HyPlanAgent` with HyLEAP's settings (:func:`hyleap_config`).

    Each decision's ``Decision.info`` also holds the root's network input under
    :data:`ROOT_X_IN_KEY` (the training replays the episode's roots through the network).

    Args:
        net: the network (NavPPO's architecture; its weights may change between episodes).
        config: the settings (default :func:`hyleap_config`); the action must be the argmax.
        sim_config: the simulator's configuration.
        name: the method's name in the results.

    Raises:
        ValueError: a config that samples the action or uses MC dropout statistics.
    """

    def __init__(
        self,
        net: NavPPO,
        config: HyPlanConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        name: str = NAME,
    ) -> None:
        cfg = config or hyleap_config()
        if cfg.sample_action or cfg.calibration != "none" or cfg.prune:
            raise ValueError("HyLEAP takes the argmax of the root Q lower bounds with L = L_tr "
                             "and one deterministic pass: sample_action=False, "
                             "calibration='none', prune=False")  # fmt: skip
        super().__init__(net, cfg, sim_config, name=name)
        self._root_x_in: np.ndarray | None = None

    def _critic_bounds(
        self, x_in: np.ndarray, hidden: tuple[torch.Tensor, torch.Tensor],
        model: DrivingModel, ctx: DecisionContext,
    ) -> tuple[BoundFn, UpperBoundFn]:  # fmt: skip
        self._root_x_in = np.array(x_in, np.float32)
        return super()._critic_bounds(x_in, hidden, model, ctx)

    def _root_state_directly(
        self, image: np.ndarray | None, x_in: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        # a decision whose search never bounded the root (perception failed) still has one
        self._root_x_in = np.array(x_in[0], np.float32)
        return super()._root_state_directly(image, x_in, hidden)

    def act(self, obs: AgentObservation) -> Decision:
        """One decision (HyPlan's, argmax); the root's ``x_in`` kept in ``info``."""
        self._root_x_in = None
        dec = super().act(obs)
        if dec.info is not None:
            dec.info[ROOT_X_IN_KEY] = self._root_x_in
        return dec


def make_hyleap(
    sim: Simulator, overrides: Mapping[str, str] | None = None, path: str | Path | None = None
) -> HyLEAPAgent:
    """The registry's ``hyleap``: the shipped weights (``hyplan/checkpoints/hyleap.pt``).

    ``overrides``: fields of :class:`HyPlanConfig` (``frozen_critic=false``) or of its
    agent settings, with or without the ``agent.`` prefix (``search.num_scenarios=500``);
    ``path`` another checkpoint of kind ``navppo/hyleap``.

    Raises:
        CheckpointError: the checkpoint is missing (naming the file) or unusable.
        OverrideError: an override that names no field or a bad value.
    """
    cfg = apply_hyplan_overrides(hyleap_config(), overrides)
    file = Path(path) if path is not None else checkpoint_path(cfg.critic)
    if not file.exists():
        raise CheckpointError(
            f"no HyLEAP checkpoint {file}; train one with `hyplan train --method hyleap` "
            "and copy (export) its checkpoint there"
        )
    net = load_network(NAME, file)
    agent = HyLEAPAgent(net, cfg, sim.config)
    agent.files["checkpoint"] = file
    return agent
