"""Any agent as a TorchRL policy over ``envs.CTS2Env`` tensordicts.

:class:`AgentPolicy` holds one agent per batch slot, made by the same factory that the
registry gives the episode loop, so that a collector's policy and the evaluation driver are
the same object per scene and cannot differ. It reads the env's observation keys, hands each
slot's :class:`~hyplan.agents.base.AgentObservation` to that slot's agent (resetting it when
its episode starts) and writes ``acc`` (int64), ``steer`` ``[1]`` float32 and, for planner
agents, ``planner_pi`` ``[3]`` and one ``planner_<stat>`` ``[1]`` per Table II statistic
(:mod:`hyplan.keys`). A privileged agent (the oracle) cannot be a policy: the tensordict
holds no world state, and its ``act`` says so.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.actions import NUM_ACTIONS, Action
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.control import safe_steer
from envs.scenarios import FAMILIES, layout
from hyplan.agents.base import Agent, AgentObservation, Decision
from hyplan.agents.lockstep import LockstepRunner
from hyplan.keys import PLANNER_PI_KEY, PLANNER_STAT_KEYS, PLANNER_STATS, planner_stat_key
from hyplan.perception import EnvObservation, family_of

__all__ = ["OBSERVATION_KEYS", "AgentPolicy"]

OBSERVATION_KEYS: tuple[str, ...] = (
    "ego", "exo_pos", "exo_visible", "exo_hist", "exo_hist_visible", "layout_id", "time_s",
)  # fmt: skip
"""The env keys an agent's observation is built from."""

def _padded_routes() -> np.ndarray:
    """``[F, P, 2]`` every family's route, padded with its last point (as the simulator)."""
    routes = [layout(n).route for n in FAMILIES]
    p = max(len(r) for r in routes)
    return np.stack([np.concatenate([r, np.repeat(r[-1:], p - len(r), 0)]) for r in routes])


class AgentPolicy(TensorDictModuleBase):
    """One agent per batch slot as a TorchRL policy (see the module docstring).

    Args:
        make_agent: ``slot index -> agent`` (called when a slot is first seen).
        planner: write the planner keys (default: the first agent's ``is_planner``).
        sim_config: ego geometry for the safe action's steering.
    """

    def __init__(
        self,
        make_agent: Callable[[int], Agent],
        planner: bool | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
    ) -> None:
        super().__init__()
        self._make = make_agent
        self.agents: list[Agent] = []
        self._ensure(1)
        if planner is None:
            planner = bool(getattr(self.agents[0], "is_planner", False))
        self.planner = planner
        self.sim_config = sim_config
        self.in_keys = list(OBSERVATION_KEYS)
        self.out_keys = ["acc", "steer"]
        if planner:
            self.out_keys += [PLANNER_PI_KEY, *PLANNER_STAT_KEYS]
        self.last_decisions: list[Decision] = []
        self._routes = _padded_routes()
        # slots planned in threads with batched critic calls (hyplan.agents.lockstep)
        self.lockstep: LockstepRunner | None = None

    def _ensure(self, b: int) -> None:
        while len(self.agents) < b:
            self.agents.append(self._make(len(self.agents)))

    def observations(self, td: TensorDictBase) -> list[AgentObservation]:
        """Each slot's observation (flattened batch order)."""
        ego, pos, vis, hist, hvis, lid = EnvObservation.of(td)
        b = ego.shape[0]
        t_s = td["time_s"].reshape(b).double().cpu().numpy()
        return [
            AgentObservation(
                family_of(lid[i]), ego[i], pos[i], vis[i], hist[i], hvis[i],
                float(t_s[i]), route=self._routes[int(lid[i])],
            )
            for i in range(b)
        ]

    def episode_starts(self, td: TensorDictBase, b: int) -> np.ndarray:
        """``[b]`` bool: slots whose episode starts at this step."""
        if "is_init" in td.keys():  # noqa: SIM118 (a TensorDict's top-level keys)
            return td["is_init"].reshape(b).cpu().numpy().astype(bool)
        return td["time_s"].reshape(b).cpu().numpy() <= 1e-6

    def episode_seed(self, slot: int) -> int | None:
        """The seed an agent gets at an episode start (None: its own)."""
        return None

    def decide(self, slot: int, obs: AgentObservation) -> Decision:
        """The slot's decision; the safe action with the reason when the agent fails."""
        try:
            return self.agents[slot].act(obs)
        except Exception as exc:
            steer = safe_steer(obs.ego, obs.route, self.sim_config.ego)
            return Decision(int(Action.DECELERATE), steer,
                            fallback=f"{type(exc).__name__}: {exc}")  # fmt: skip

    def act_all(self, td: TensorDictBase, obs: list[AgentObservation]) -> list[Decision]:
        """Reset the slots whose episode starts, then one decision per slot."""
        b = len(obs)
        self._ensure(b)
        starts = self.episode_starts(td, b)
        for i in range(b):  # one agent per scene; each plans over its own K scenarios
            if starts[i]:
                self.agents[i].reset(None, self.episode_seed(i))
        if self.lockstep is not None:
            decisions = self.lockstep.map(self.decide, obs)
        else:
            decisions = [self.decide(i, o) for i, o in enumerate(obs)]
        self.last_decisions = decisions
        return decisions

    def write(self, td: TensorDictBase, decisions: list[Decision]) -> TensorDictBase:
        """Write ``acc``, ``steer`` and (planner agents) the planner keys."""
        bs = td.batch_size
        b = len(decisions)
        td.set("acc", torch.as_tensor(np.array([d.acc for d in decisions], np.int64)).reshape(bs))
        steer = np.array([d.steer for d in decisions], np.float32)
        td.set("steer", torch.as_tensor(steer).reshape(*bs, 1))
        if self.planner:
            pi = np.zeros((b, NUM_ACTIONS), np.float32)
            stats = np.zeros((b, len(PLANNER_STATS)), np.float32)
            for i, d in enumerate(decisions):
                if d.pi is not None:
                    pi[i] = np.asarray(d.pi, dtype=np.float32)
                if d.planner is not None:
                    stats[i] = [float(d.planner.stats.get(n, 0.0)) for n in PLANNER_STATS]
            td.set(PLANNER_PI_KEY, torch.as_tensor(pi).reshape(*bs, NUM_ACTIONS))
            for j, f in enumerate(PLANNER_STATS.values()):
                td.set(planner_stat_key(f), torch.as_tensor(stats[:, j].copy()).reshape(*bs, 1))
        return td

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return self.write(td, self.act_all(td, self.observations(td)))
