"""Acceptance measurements of a trained network (the training issue's "done when").

Three kinds of figures, all on the same seeded stratified scenes for every method:

- **Driving.** Per episode the undiscounted return, the crash / near-miss / goal flags and
  the *lane-entry speed*: the ego's speed at the first decision after which a pedestrian
  that was outside the ego's lane is inside it and ahead of the ego (lateral offset from
  the route within ``LANE_WIDTH_M / 2``, along-route position beyond the ego's).
  A network that reacts to a pedestrian stepping into its lane arrives there slower than
  one that always accelerates (:class:`ConstantActionAgent`).
- **The critic.** Per decision the critic's value ``V(b_t)`` and the realised discounted
  return ``G_t = sum_k gamma^k r_{t+k}``; the Pearson r over all decisions.
- **The MC-dropout spread.** Per decision the mean ``mu`` and standard deviation ``sd`` of
  ``F`` value passes with the dropout layer active, on the root input of that decision
  (:func:`dropout_spread_stats` summarises how ``sd`` relates to ``mu`` and to the error
  ``|mu - G|``).

Used by ``docs/results/training-acceptance/accept.py``; the pure functions are tested
against hand-computed cases in ``tests/hyplan/test_acceptance.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from calibration.stats import quantile_bins, rank, spearman
from envs.actions import Action
from envs.config import DISCOUNT, RewardConfig
from envs.scenarios import LANE_WIDTH_M, Scene, layout
from envs.sim import Simulator
from envs.state import AgentKind
from hyplan.agents.base import Agent, AgentObservation, Decision, StepRecord
from hyplan.agents.loop import run_episode
from planners.pipeline import PerceptionPipeline, PipelineConfig

__all__ = [
    "ConstantActionAgent",
    "EpisodeMeasure",
    "dropout_spread_stats",
    "lane_entry_speed",
    "measure_episodes",
    "rank",
    "rescore_reward",
    "route_frame",
    "spearman",
    "value_return_by_outcome",
]

LANE_HALF_WIDTH_M = 0.5 * LANE_WIDTH_M


class ConstantActionAgent:
    """Always the same speed action (default ACCELERATE), steering from the pipeline's
    hybrid A* path like the learners: the "always accelerate" reference policy."""

    def __init__(self, sim: Simulator, action: int = int(Action.ACCELERATE),
                 name: str = "always_accelerate") -> None:  # fmt: skip
        self.name = name
        self.action = int(action)
        self.pipeline = PerceptionPipeline(PipelineConfig(render_image=False), sim.config)

    def reset(self, scene: Scene | None = None, seed: int | None = None) -> None:
        self.pipeline.reset()

    def act(self, obs: AgentObservation) -> Decision:
        p = self.pipeline.perceive(
            obs.family, obs.ego, obs.exo_pos, obs.exo_visible, obs.exo_hist,
            obs.exo_hist_visible,
        )  # fmt: skip
        return Decision(self.action, float(p.steer))


def route_frame(route: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Along-route position and signed lateral offset (left > 0) of ``points [..., 2]``
    on the polyline ``route [P, 2]``: the projection on the nearest segment."""
    pts = np.asarray(points, float)
    flat = pts.reshape(-1, 2)
    a, b = route[:-1], route[1:]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    rel = flat[:, None, :] - a[None]  # [M, S, 2]
    t = np.clip((rel * ab[None]).sum(-1) / np.maximum(seg_len**2, 1e-12)[None], 0.0, 1.0)
    foot = a[None] + t[..., None] * ab[None]
    d2 = ((flat[:, None, :] - foot) ** 2).sum(-1)
    k = np.argmin(d2, axis=1)
    m = np.arange(len(flat))
    along = cum[k] + t[m, k] * seg_len[k]
    cross = ab[k, 0] * rel[m, k, 1] - ab[k, 1] * rel[m, k, 0]
    lateral = np.sign(cross) * np.sqrt(d2[m, k])
    shape = pts.shape[:-1]
    return along.reshape(shape), lateral.reshape(shape)


def lane_entry_speed(
    route: np.ndarray,
    ego_xy: np.ndarray,
    ego_speed: np.ndarray,
    ped_xy: np.ndarray,
    ped_mask: np.ndarray,
    half_width_m: float = LANE_HALF_WIDTH_M,
) -> float | None:
    """The ego's speed at the first step where a pedestrian enters the ego's lane ahead.

    Args:
        route: ``[P, 2]`` the ego lane's centre line.
        ego_xy, ego_speed: ``[T, 2]``, ``[T]`` the ego after each decision.
        ped_xy, ped_mask: ``[T, N, 2]``, ``[T, N]`` the pedestrians (mask: present) at the
            same times.

    Returns:
        ``ego_speed[t]`` for the first ``t >= 1`` at which some pedestrian is in the lane
        (``|lateral| <= half_width_m``) and ahead of the ego (along-route position larger)
        while it was present and not in the lane at ``t - 1``; None if that never happens.
    """
    if len(ego_xy) < 2:
        return None
    ego_along, _ = route_frame(route, ego_xy)
    along, lat = route_frame(route, ped_xy)
    inside = ped_mask & (np.abs(lat) <= half_width_m) & (along > ego_along[:, None])
    entered = inside[1:] & ~inside[:-1] & ped_mask[:-1]
    hits = np.flatnonzero(entered.any(axis=1))
    return float(ego_speed[hits[0] + 1]) if hits.size else None


@dataclass
class EpisodeMeasure:
    """One episode's acceptance figures (see the module docstring)."""

    scene_id: str
    family: str
    ret: float
    crash: bool
    near_miss: bool
    goal: bool
    entry_speed: float | None
    values: np.ndarray  # [T] V(b_t) (NaN where the agent has no critic)
    returns: np.ndarray  # [T] G_t (under ``measure_episodes``'s ``g_reward``)
    mc_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [T] or empty
    mc_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ret_g: float = math.nan  # the undiscounted return under the reward of ``returns``

    def row(self) -> dict[str, Any]:
        return {"scene_id": self.scene_id, "family": self.family, "ret": self.ret,
                "ret_g": self.ret_g,
                "crash": self.crash, "near_miss": self.near_miss, "goal": self.goal,
                "entry_speed": self.entry_speed, "values": self.values.tolist(),
                "returns": self.returns.tolist(), "mc_mean": self.mc_mean.tolist(),
                "mc_std": self.mc_std.tolist()}  # fmt: skip


def discounted_returns(rewards: Sequence[float], gamma: float = DISCOUNT) -> np.ndarray:
    """``G_t = r_t + gamma G_{t+1}`` with ``G_T = 0``."""
    out = np.zeros(len(rewards))
    g = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = float(rewards[t]) + gamma * g
        out[t] = g
    return out


def rescore_reward(
    components: dict[str, float], acc: int, src: RewardConfig, dst: RewardConfig
) -> float:
    """One decision's reward under ``dst``, from its components under ``src``.

    The components are linear in their weights, so goal, crash, off-road, speed and
    near-miss terms are rescaled and the action cost recomputed from ``acc``. ``dst`` may
    differ from ``src`` in those weights (and in ``action_change_on_decelerate``) only;
    a near-miss term under other rules (box, speed threshold, crash-sized or flat) cannot
    be rebuilt and raises, unless ``dst`` drops it (``near_miss = 0``).
    """
    shape = ("crash_base", "crash_offset", "crash_exponent")
    if any(getattr(src, k) != getattr(dst, k) for k in shape):
        raise ValueError("the crash penalty's shape differs: cannot rescore")
    box = ("near_miss_as_crash", "near_miss_front_m", "near_miss_back_m", "near_miss_side_m",
           "near_miss_min_speed_mps")  # fmt: skip
    if dst.near_miss != 0.0 and any(getattr(src, k) != getattr(dst, k) for k in box):
        raise ValueError("the near-miss rule differs: cannot rescore")

    def scaled(name: str, w_src: float, w_dst: float) -> float:
        v = float(components.get(name, 0.0))
        if w_dst == w_src:
            return v
        if w_src == 0.0:
            if v != 0.0:
                raise ValueError(f"{name} is non-zero with a zero weight")
            return 0.0
        return v * w_dst / w_src

    return (
        scaled("goal", src.goal, dst.goal)
        + scaled("crash", src.crash, dst.crash)
        + scaled("off_road", src.off_road, dst.off_road)
        + scaled("speed", src.speed, dst.speed)
        + (scaled("near_miss", src.near_miss, dst.near_miss) if dst.near_miss != 0.0 else 0.0)
        - dst.action_cost(acc)
    )


MCProbe = Callable[[Agent, Decision], tuple[float, float]]
"""``(agent, decision) -> (mu, sd)`` of the F MC-dropout passes at that decision's root."""


class _Trace:
    """The per-decision record of one episode (the loop's ``on_step``)."""

    def __init__(self, agent: Agent, mc_probe: MCProbe | None,
                 rescore: tuple[RewardConfig, RewardConfig] | None = None) -> None:  # fmt: skip
        self.agent, self.mc_probe, self.rescore = agent, mc_probe, rescore
        self.values: list[float] = []
        self.rewards: list[float] = []
        self.g_rewards: list[float] = []
        self.ego_xy: list[tuple[float, float]] = []
        self.ego_v: list[float] = []
        self.ped_xy: list[np.ndarray] = []
        self.ped_m: list[np.ndarray] = []
        self.mc: list[tuple[float, float]] = []

    def __call__(self, rec: StepRecord, dec: Decision) -> None:
        self.values.append(math.nan if dec.value is None else float(dec.value))
        self.rewards.append(float(sum(rec.reward.values())))
        if self.rescore is not None:
            self.g_rewards.append(rescore_reward(rec.reward, rec.acc, *self.rescore))
        else:
            self.g_rewards.append(self.rewards[-1])
        self.ego_xy.append((rec.ego["x"], rec.ego["y"]))
        self.ego_v.append(rec.ego["speed"])
        self.ped_xy.append(np.stack([rec.exo["x"], rec.exo["y"]], -1))
        self.ped_m.append(rec.exo["present"] & (rec.exo["kind"] == AgentKind.PEDESTRIAN))
        if self.mc_probe is not None:
            self.mc.append(self.mc_probe(self.agent, dec))


def measure_episodes(
    agent: Agent,
    scene_list: Sequence[Scene],
    sim: Simulator | None = None,
    gamma: float = DISCOUNT,
    mc_probe: MCProbe | None = None,
    progress: Callable[[EpisodeMeasure], None] | None = None,
    g_reward: RewardConfig | None = None,
) -> list[EpisodeMeasure]:
    """Drive ``agent`` on every scene and measure each episode (module docstring).

    Args:
        g_reward: the reward of the returns ``G_t`` (and ``ret_g``): the one the critic
            learned (:func:`rescore_reward` from the simulator's); None: the simulator's.
    """
    sim = sim or Simulator()
    rescore = None if g_reward is None else (sim.config.reward, g_reward)
    out: list[EpisodeMeasure] = []
    for i, sc in enumerate(scene_list):
        tr = _Trace(agent, mc_probe, rescore)
        res = run_episode(sim, sc, agent, on_step=tr, seed=i)
        speed = lane_entry_speed(
            layout(sc.family).route, np.asarray(tr.ego_xy), np.asarray(tr.ego_v),
            np.asarray(tr.ped_xy), np.asarray(tr.ped_m),
        )  # fmt: skip
        mc_arr = np.asarray(tr.mc, float).reshape(-1, 2)
        m = EpisodeMeasure(
            sc.scene_id, sc.family, float(res.ret), bool(res.crash), bool(res.near_miss),
            bool(res.goal), speed, np.asarray(tr.values),
            discounted_returns(tr.g_rewards, gamma), mc_arr[:, 0], mc_arr[:, 1],
            float(sum(tr.g_rewards)),
        )  # fmt: skip
        out.append(m)
        if progress is not None:
            progress(m)
    return out


def root_mc_probe(passes: int = 10) -> MCProbe:
    """A probe for a :class:`~hyplan.agents.hyplan.HyPlanAgent`: ``passes`` value passes
    with MC dropout active on this decision's root input (image, ``x_in``, ``s_{t-1}``),
    as the deployment critic computes them."""

    @torch.no_grad()
    def probe(agent: Agent, dec: Decision) -> tuple[float, float]:
        critic = agent.critic  # type: ignore[attr-defined]
        ctx = critic._ctx
        net = critic.net
        h, c = ctx.root_hidden
        with net.mc_dropout(True):
            ev, _ = net.evaluate_nodes_with_state(
                torch.from_numpy(np.ascontiguousarray(ctx.root_image))[None],
                torch.as_tensor(ctx.root_x_in, dtype=torch.float32)[None],
                (h.reshape(1, -1), c.reshape(1, -1)), passes,
            )  # fmt: skip
        return float(ev.value_mean[0]), float(ev.value_var[0].clamp_min(0.0).sqrt())

    return probe


def dropout_spread_stats(
    mu: np.ndarray, sd: np.ndarray, target: np.ndarray, crash_episode: np.ndarray,
    bins: int = 10,
) -> dict[str, float]:  # fmt: skip
    """How the MC-dropout spread relates to the value level and to the errors.

    Args:
        mu, sd: ``[n]`` mean and standard deviation of the F passes per decision.
        target: ``[n]`` the realised return ``G_t``.
        crash_episode: ``[n]`` bool, the decision's episode ended in a crash.

    Returns:
        ``spearman_sd_mu``: rank correlation of sd with mu (does sd follow the level?);
        ``spearman_sd_err``: of sd with the error ``|mu - G|``;
        ``spearman_sd_err_within_mu_deciles``: the same after removing the level: within
        each of ``bins`` quantile bins of mu both are ranked and scaled to [0, 1], then the
        Pearson r of the pooled scaled ranks;
        ``err_over_sd``: mean error / mean sd (how much narrower the spread is);
        ``sd_crash``, ``sd_other``, ``err_crash``, ``err_other``: mean sd and error over
        the decisions of crash episodes and of the others; ``n``.
    """
    mu, sd, target = (np.asarray(a, float) for a in (mu, sd, target))
    crash = np.asarray(crash_episode, bool)
    ok = np.isfinite(mu) & np.isfinite(sd) & np.isfinite(target)
    mu, sd, target, crash = mu[ok], sd[ok], target[ok], crash[ok]
    err = np.abs(mu - target)
    which = quantile_bins(mu, bins)
    rs, re = [], []
    for b in range(bins):
        sel = which == b
        if sel.sum() < 3:
            continue
        rs.append(rank(sd[sel]) / (sel.sum() - 1))
        re.append(rank(err[sel]) / (sel.sum() - 1))
    within = (float(np.corrcoef(np.concatenate(rs), np.concatenate(re))[0, 1])
              if rs else math.nan)  # fmt: skip

    def mean(a: np.ndarray) -> float:
        return float(a.mean()) if a.size else math.nan

    return {
        "n": float(mu.size),
        "spearman_sd_mu": spearman(sd, mu),
        "spearman_sd_err": spearman(sd, err),
        "spearman_sd_err_within_mu_deciles": within,
        "err_over_sd": mean(err) / mean(sd) if mean(sd) > 0 else math.nan,
        "sd_mean": mean(sd),
        "err_mean": mean(err),
        "sd_crash": mean(sd[crash]),
        "sd_other": mean(sd[~crash]),
        "err_crash": mean(err[crash]),
        "err_other": mean(err[~crash]),
    }


def value_return_by_outcome(
    value: np.ndarray, target: np.ndarray, crash_episode: np.ndarray, goal_episode: np.ndarray
) -> dict[str, float]:
    """Where r(V, G) is lost: the decisions split by how their episode ended.

    Args:
        value, target: ``[n]`` the critic's value and the realised return ``G_t``.
        crash_episode, goal_episode: ``[n]`` bool, the decision's episode ended in a crash /
            at the goal (neither: the timeout).

    Returns:
        ``r_all`` (Pearson over every decision with a finite value), ``r_without_crash``
        (over the decisions of the episodes without a crash), ``r_goal`` (goal episodes
        only); for each outcome ``o`` of ``crash``, ``timeout`` and ``goal``: ``share_o``
        (its share of the decisions), ``value_o`` and ``return_o`` (their means).
    """
    v, g = np.asarray(value, float), np.asarray(target, float)
    crash, goal = np.asarray(crash_episode, bool), np.asarray(goal_episode, bool)
    ok = np.isfinite(v) & np.isfinite(g)
    v, g, crash = v[ok], g[ok], crash[ok]
    goal = goal[ok] & ~crash

    def r(sel: np.ndarray) -> float:
        if sel.sum() < 3 or np.std(v[sel]) == 0.0 or np.std(g[sel]) == 0.0:
            return math.nan
        return float(np.corrcoef(v[sel], g[sel])[0, 1])

    out = {"r_all": r(np.ones_like(crash)), "r_without_crash": r(~crash), "r_goal": r(goal)}
    for name, sel in (("crash", crash), ("timeout", ~crash & ~goal), ("goal", goal)):
        out[f"share_{name}"] = float(sel.mean()) if sel.size else math.nan
        out[f"value_{name}"] = float(v[sel].mean()) if sel.any() else math.nan
        out[f"return_{name}"] = float(g[sel].mean()) if sel.any() else math.nan
    return out
