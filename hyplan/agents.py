"""Evaluation agents around the trained networks, for ``hyplan.rollout`` (paper Sect. IV).

Each agent follows the rollout runner's protocol (:class:`hyplan.rollout.Agent`): ``name``,
``reset(scene)`` and ``act(state, obs) -> Decision``. They are observation-only: they read
``obs.visible`` / ``obs.exo_pos``, the ego's state and the scene's static layout, never an
exo agent's hidden fields, and keep their own observation history (``H = 8`` decisions,
as ``envs.CTS2Env``) for the exo velocities.

* ``"navppo"``, ``"nava2c"`` (REFERENCE.md section 7): the shared perception pipeline
  gives the intention image and the steering angle; the NavPPO actor, run step by step
  with its LSTM state carried between decisions, picks the speed action greedily
  (argmax of the logits).
* ``"hyplan"``: IS-DESPOT* with ``L = L_tr`` and the trained critic as ``U``
  (:class:`hyplan.hyplan_policy.HyPlanPlanner`, argmax of the root Q lower bounds); the
  confidence-blended deployment lower bound arrives with the CRUDE calibration.
* ``"isdespotp"``: the IS-DESPOT baseline with hand-made bounds
  (:class:`hyplan.rollout.IsDespotPDriver` around ``planners.isdespotp.IsDespotPAgent``).

``x_in``'s previous reward: the runner does not hand the reward to an agent, so the agent
rebuilds the part it can observe, the speed term of the current speed and the
action-change cost of its previous action (``envs.config.RewardConfig``); the near-miss
term (a few hundredths) is left out. At the start of an episode it is 0, as in the env.

Shipped weights (``hyplan/checkpoints/<method>.pt``) are loaded by :func:`load_network`:
the NavPPO config must equal the running one field by field, and the code version is
compared by major.minor only (a patch release keeps the weights usable); either mismatch
raises :class:`hyplan.checkpoint.CheckpointMismatchError` naming the difference.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.actions import Action
from envs.runner import ObservationHistory, StepInfo
from envs.runner import run_episode as run_loop
from envs.scenarios import FAMILIES, Scene, scenes
from envs.sim import Observation, Simulator
from envs.state import Ego, WorldState
from hyplan.checkpoint import CheckpointMismatchError, code_version, load_checkpoint
from hyplan.hyplan_policy import HyPlanPlanner, HyPlanPolicyConfig
from hyplan.models.navppo import NavPPO, NavPPOConfig, build_x_in
from hyplan.rollout import Agent, Decision, IsDespotPDriver, planner_record
from planners.isdespotp import AgentObservation
from planners.pipeline import PerceptionPipeline, PipelineConfig

__all__ = [
    "CHECKPOINT_DIR",
    "HyPlanDriver",
    "LEARNED_AGENTS",
    "NavLearnerDriver",
    "checkpoint_path",
    "load_network",
    "observed_prev_reward",
    "validate_network",
]

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def checkpoint_path(method: str) -> Path:
    """The shipped checkpoint of ``method`` ("navppo", "nava2c", "hyplan")."""
    return CHECKPOINT_DIR / f"{method}.pt"


def _major_minor(version: str) -> tuple[str, ...]:
    return tuple(version.split("+")[0].split(".")[:2])


def load_network(
    method: str, path: str | Path | None = None, config: NavPPOConfig | None = None
) -> NavPPO:
    """The trained NavPPO of ``method`` in evaluation mode (MC dropout off).

    Args:
        method: which training produced the weights (the checkpoint ``kind`` is
            ``"navppo/<method>"``).
        path: the checkpoint (default: the shipped one).
        config: the expected network config (default: ``NavPPOConfig()``).

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        CheckpointMismatchError: another config, kind or code major.minor version.
    """
    path = Path(path) if path is not None else checkpoint_path(method)
    if not path.exists():
        raise FileNotFoundError(
            f"no checkpoint {path}; train one with `hyplan train --method {method}`"
        )
    cfg = config or NavPPOConfig()
    net = NavPPO(cfg)
    ckpt = load_checkpoint(
        path, config=cfg, kind=f"navppo/{method}", allow_version_mismatch=True
    )
    running = code_version()
    if _major_minor(ckpt.code_version) != _major_minor(running):
        raise CheckpointMismatchError(
            path, [("code_version (major.minor)", ckpt.code_version, running)]
        )
    net.load_state_dict(ckpt.model, strict=True)
    net.eval()
    net.set_mc_dropout(False)
    # Table I's "training days": the wall time the checkpoint's training took.
    net.training_days = float(ckpt.counters.get("wall_ms", 0)) / 86_400_000.0
    return net


def observed_prev_reward(sim: Simulator, speed_mps: float, prev_acc: int) -> float:
    """``r_{t-1}`` as far as the ego can observe it: speed term and action-change cost."""
    rw, v_max = sim.config.reward, sim.config.ego.max_speed_mps
    r = rw.speed * (speed_mps - v_max) / v_max
    if int(prev_acc) != int(Action.MAINTAIN):
        r -= rw.action_change
    return float(r)


class _Observed:
    """Per-episode bookkeeping shared by the learned agents (history, x_in, LSTM state)."""

    def __init__(self, sim: Simulator, net: NavPPO) -> None:
        self.sim = sim
        self.net = net
        self.family = ""
        self.steps = 0
        self.prev_acc = int(Action.MAINTAIN)
        self.hidden = net.initial_state(1)

    def start(self, scene: Scene) -> None:
        self.family = scene.family
        self.steps = 0
        self.prev_acc = int(Action.MAINTAIN)
        self.hidden = self.net.initial_state(1)

    def prev_reward(self, speed: float) -> float:
        return 0.0 if self.steps == 0 else observed_prev_reward(self.sim, speed, self.prev_acc)

    def view(
        self, state: WorldState, obs: Observation, hist: ObservationHistory
    ) -> AgentObservation:
        return AgentObservation.from_history(self.family, state, obs, hist)


class NavLearnerDriver:
    """NavPPO / NavA2C at evaluation: greedy speed action, steering from the pipeline.

    Args:
        sim: the simulator (its config gives the ego geometry and reward weights).
        net: the trained network (see :func:`load_network`).
        name: the method's name in the results.
        sample: sample the action from the actor (seeded per episode) instead of the
            argmax; the evaluation protocol is greedy, sampling is for diagnostics.
        seed: seed of the sampling.
    """

    def __init__(
        self, sim: Simulator, net: NavPPO, name: str, sample: bool = False, seed: int = 0
    ) -> None:
        self.name = name
        self.net = net
        self.training_days: float | None = getattr(net, "training_days", None)
        self.sample = sample
        self.seed = seed
        self._episode = 0
        self._gen = torch.Generator().manual_seed(seed)
        self.pipeline = PerceptionPipeline(PipelineConfig(render_image=True), sim.config)
        self._obs = _Observed(sim, net)

    def reset(self, scene: Scene) -> None:
        self.pipeline.reset()
        self._obs.start(scene)
        self._gen.manual_seed(self.seed + 1000003 * self._episode)
        self._episode += 1

    @torch.no_grad()
    def act(self, state: WorldState, obs: Observation, hist: ObservationHistory) -> Decision:
        o = self._obs
        view = o.view(state, obs, hist)
        p = self.pipeline.perceive(
            view.family, view.ego, view.exo_pos, view.exo_visible, view.exo_hist,
            view.exo_hist_visible,
        )  # fmt: skip
        assert p.image is not None
        speed = float(state.ego[0, Ego.SPEED])
        x_in = build_x_in(
            torch.tensor([o.prev_reward(speed)]), torch.tensor([o.prev_acc]),
            torch.tensor([speed]),
        )  # fmt: skip
        ev, o.hidden = self.net.evaluate_nodes_with_state(
            torch.from_numpy(np.ascontiguousarray(p.image))[None], x_in, o.hidden, 1
        )
        probs = torch.softmax(ev.logits[0], -1)
        if self.sample:
            acc = int(torch.multinomial(probs, 1, generator=self._gen))
        else:
            acc = int(torch.argmax(ev.logits[0]))
        o.prev_acc = acc
        o.steps += 1
        record: dict[str, Any] = {
            "image": p.image,
            "paths": {
                "exo": np.nan_to_num(np.asarray(p.exo_paths, float)),
                "ego": np.asarray(p.planned_path, float)[:, :2],
            },
            "value": float(ev.value_mean[0]),
            "pi": probs.numpy(),
        }
        if p.fallbacks:
            record["fallback"] = "; ".join(p.fallbacks)
        return Decision(acc, float(p.steer), record)


class HyPlanDriver:
    """HyPlan at evaluation: IS-DESPOT* with the trained critic as U, argmax action.

    Args:
        sim: the simulator.
        net: the trained HyPlan critic (see :func:`load_network`).
        config: planner settings (default: K = 100, 100 ms, pruning off).
        name: the method's name in the results.
    """

    def __init__(
        self,
        sim: Simulator,
        net: NavPPO,
        config: HyPlanPolicyConfig | None = None,
        name: str = "hyplan",
    ) -> None:
        self.name = name
        cfg = config or HyPlanPolicyConfig.for_training(
            num_scenarios=100, time_budget_s=0.1, sample_action=False
        )
        self.planner = HyPlanPlanner(net, cfg, sim.config)
        self._obs = _Observed(sim, net)
        self.training_days: float | None = getattr(net, "training_days", None)

    def reset(self, scene: Scene) -> None:
        self.planner.reset(None)
        self._obs.start(scene)

    @torch.no_grad()
    def act(self, state: WorldState, obs: Observation, hist: ObservationHistory) -> Decision:
        o = self._obs
        view = o.view(state, obs, hist)
        speed = float(state.ego[0, Ego.SPEED])
        h, c = o.hidden
        dec = self.planner.decide(
            view, o.prev_reward(speed), o.prev_acc, (h[0], c[0]), sample=False
        )
        o.hidden = (dec.state[0][None], dec.state[1][None])
        o.prev_acc = dec.acc
        o.steps += 1
        record = planner_record(dec.record)
        if dec.root_value is not None:
            record["value"] = dec.root_value
        return Decision(dec.acc, dec.steer, record)


def _learner(method: str) -> Callable[[Simulator], Agent]:
    def factory(sim: Simulator) -> Agent:
        return NavLearnerDriver(sim, load_network(method), method)

    factory.__name__ = f"make_{method}"
    return factory


def _hyplan(sim: Simulator) -> Agent:
    return HyPlanDriver(sim, load_network("hyplan"))


LEARNED_AGENTS: dict[str, Callable[[Simulator], Agent]] = {
    "navppo": _learner("navppo"),
    "nava2c": _learner("nava2c"),
    "hyplan": _hyplan,
    "isdespotp": IsDespotPDriver,
}
"""Factories of the learned agents (and IS-DESPOTp); merge into ``hyplan.rollout.AGENTS``."""


def validate_network(
    method: str,
    net: NavPPO,
    split: str = "calibration",
    per_family: int = 5,
    gamma: float = 0.98,
    hyplan_config: HyPlanPolicyConfig | None = None,
    sim: Simulator | None = None,
    sample: bool = False,
    seed: int = 0,
) -> dict[str, float]:
    """Drive ``per_family`` scenes of every family of ``split`` with ``method``'s agent.

    The scenes are drawn at random (``seed``) from each family's list, which is ordered
    along the scene grid (its first entries are all alike).

    Used to check shipped weights (docs/training.md): the crash / near-miss / goal rates
    and the mean return of the greedy agent, and the Pearson correlation between the
    critic's value ``V(b_t)`` at each decision and the realised discounted return
    ``G_t = sum_k gamma^k r_{t+k}`` from that decision on (the quantity the critic learns
    and IS-DESPOT* uses as its upper bound). ``sample`` makes the learners sample their
    actions (an untrained greedy actor may never move, so it cannot crash).

    Returns:
        ``episodes``, ``crash``, ``near_miss``, ``goal`` (fractions), ``ret``,
        ``decisions``, ``value_return_r`` (Pearson r), ``value_mean``, ``return_mean``.
    """
    sim = sim or Simulator()
    agent: Any
    if method == "hyplan":
        agent = HyPlanDriver(sim, net, hyplan_config)
    else:
        agent = NavLearnerDriver(sim, net, method, sample=sample)
    values: list[float] = []
    returns: list[float] = []
    flags = {"crash": 0, "near_miss": 0, "goal": 0}
    total_ret = 0.0
    rng = np.random.default_rng(seed)
    pool: list[Scene] = []
    for fam in FAMILIES:
        fam_scenes = scenes([fam], split)
        pick = rng.choice(len(fam_scenes), size=min(per_family, len(fam_scenes)), replace=False)
        pool += [fam_scenes[int(i)] for i in sorted(pick)]
    for sc in pool:
        agent.reset(sc)
        ep_values: list[float] = []
        ep_rewards: list[float] = []

        def act(state: WorldState, obs: Observation, hist: ObservationHistory) -> tuple:
            dec = agent.act(state, obs, hist)
            return dec.acc, dec.steer, dec.record

        def on_step(info: StepInfo, vals: list[float] = ep_values,
                    rews: list[float] = ep_rewards) -> None:  # fmt: skip
            vals.append(float(info.record.get("value", np.nan)))
            rews.append(float(info.result.reward[0]))

        out = run_loop(sim, sc, act, on_step)
        g, ep_returns = 0.0, []
        for r in reversed(ep_rewards):
            g = r + gamma * g
            ep_returns.append(g)
        values += ep_values
        returns += ep_returns[::-1]
        flags["crash"] += int(out.crash)
        flags["near_miss"] += int(out.near_miss and not out.crash)
        flags["goal"] += int(out.goal)
        total_ret += out.ret
    v, g_arr = np.asarray(values), np.asarray(returns)
    ok = np.isfinite(v)
    r = float(np.corrcoef(v[ok], g_arr[ok])[0, 1]) if ok.sum() > 2 else float("nan")
    n = max(len(pool), 1)
    return {
        "episodes": float(len(pool)),
        **{k: c / n for k, c in flags.items()},
        "ret": total_ret / n,
        "decisions": float(len(values)),
        "value_return_r": r,
        "value_mean": float(v[ok].mean()) if ok.any() else float("nan"),
        "return_mean": float(g_arr.mean()) if g_arr.size else float("nan"),
    }
