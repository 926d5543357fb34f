"""Drive a trained network's agent on a stratified sample and score its critic.

Used to check shipped weights (docs/training.md): the crash / near-miss / goal rates and
the mean return of the greedy agent, and how well the critic's value ``V(b_t)`` predicts
the realised discounted return from that decision on.
"""

from __future__ import annotations

import numpy as np

from envs.config import DISCOUNT
from envs.scenarios import FAMILIES, Scene, scenes
from envs.sim import Simulator
from hyplan.agents.base import Agent, Decision, StepRecord
from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
from hyplan.agents.learners import LearnerAgent
from hyplan.agents.loop import run_episode
from hyplan.analysis.acceptance import discounted_returns
from hyplan.models.navppo import NavPPO

__all__ = ["validate_network"]


def validate_network(
    method: str,
    net: NavPPO,
    split: str = "calibration",
    per_family: int = 5,
    gamma: float = DISCOUNT,
    hyplan_config: HyPlanConfig | None = None,
    sim: Simulator | None = None,
    sample: bool = False,
    seed: int = 0,
) -> dict[str, float]:
    """Drive ``per_family`` scenes of every family of ``split`` with ``method``'s agent.

    The scenes are drawn at random (``seed``) from each family's list, which is ordered
    along the scene grid (its first entries are all alike). The Pearson correlation is
    between the critic's value ``V(b_t)`` at each decision and the realised discounted
    return ``G_t = sum_k gamma^k r_{t+k}`` (the quantity the critic learns and IS-DESPOT*
    uses as its upper bound). ``sample`` makes the learners sample their actions (an
    untrained greedy actor may never move, so it cannot crash).

    Returns:
        ``episodes``, ``crash``, ``near_miss``, ``goal`` (fractions), ``ret``,
        ``decisions``, ``value_return_r`` (Pearson r), ``value_mean``, ``return_mean``.
    """
    sim = sim or Simulator()
    agent: Agent
    if method == "hyplan":
        cfg = hyplan_config or HyPlanConfig.for_training(
            num_scenarios=100, time_budget_s=0.1, sample_action=False
        )
        agent = HyPlanAgent(net, cfg, sim.config)
    else:
        agent = LearnerAgent(net, method, sim.config, sample=sample)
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
        ep_values: list[float] = []
        ep_rewards: list[float] = []

        def on_step(rec: StepRecord, dec: Decision, vals: list[float] = ep_values,
                    rews: list[float] = ep_rewards) -> None:  # fmt: skip
            vals.append(np.nan if dec.value is None else float(dec.value))
            rews.append(float(sum(rec.reward.values())))

        out = run_episode(sim, sc, agent, on_step=on_step)
        values += ep_values
        returns += discounted_returns(ep_rewards, gamma).tolist()
        flags["crash"] += int(out.crash)
        flags["near_miss"] += int(out.near_miss)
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
