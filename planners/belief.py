"""Belief over the exo pedestrians' intentions and speeds (REFERENCE.md section 2; paper Sec. II).

The driving POMDP's hidden state is each pedestrian's *intention*: a goal heading (one of
180 headings in 2 degree steps) or "stop", and its walking speed. The ego observes
positions only (no sensing noise, paper Sec. II), so each decision the displacement of a
pedestrian since it was last seen gives an observed heading and speed:

* intentions are a weighted particle set over the 181 hypotheses ``[N, 181]`` (one row per
  exo slot); the update multiplies each hypothesis by a Gaussian likelihood of the observed
  heading plus a floor of 0.001, normalises, and mixes in 5 % of the uniform prior
  (smoothing), so the belief can always recover when a pedestrian changes its mind;
* a standing pedestrian (observed speed below ``stop_speed_mps``) is evidence for "stop";
* the speed is an exponential average ``v <- alpha v_obs + (1 - alpha) v`` with alpha 0.8;
* a row whose hypotheses all disagree with an observation (normaliser below
  ``reseed_below``, non-finite numbers, or an implausible jump) is re-seeded from the prior
  and the event counted in :attr:`IntentionBelief.reseeds` (never an exception).

Pedestrians the ego cannot see yet: a parked car or building may hide one. :func:`occluded_spots`
lists candidate spots just behind each occluder (seen from the ego sensor, tested with
:func:`envs.geometry.segments_hit_boxes`); the driving model places a hypothetical pedestrian
there with probability ``hidden_prob``, walking out towards the road (DESIGN.md "What the
system does": pedestrians "some hidden behind parked cars").

Everything is vectorised over slots and hypotheses; one update costs a few tens of us.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from envs.geometry import segments_hit_boxes
from envs.state import Box

__all__ = [
    "BeliefConfig",
    "IntentionBelief",
    "OccludedSpots",
    "intention_headings",
    "occluded_spots",
]


@dataclass(frozen=True)
class BeliefConfig:
    """Parameters of the intention belief (REFERENCE.md section 2 where it gives a number).

    Attributes:
        num_headings: goal headings, evenly spaced over the circle (180 = 2 degrees).
        heading_sigma_rad: standard deviation of the heading likelihood.
        likelihood_floor: added to every likelihood (the reference's 0.001).
        smoothing: share of the uniform prior mixed in after each update (0.05).
        speed_alpha: weight of the new observation in the speed average (0.8).
        stop_speed_mps: an observed speed below this counts as standing.
        standing_walk_likelihood: likelihood (relative to the Gaussian's peak of 1) of any
            walking intention when the pedestrian is seen standing: waiting pedestrians do
            start to cross, so standing is weak evidence against walking.
        max_speed_mps: an observed speed above this is a new agent in the slot (a jump):
            the row is re-seeded.
        reseed_below: a normaliser sum_i p_i L_i below this means every hypothesis with mass
            disagrees with the observation (all at the floor): re-seed from the prior.
        prior_stop: prior probability of "stop" (the rest is uniform over the headings).
        prior_speed_mps: ``(low, high)`` uniform prior of the walking speed for walking
            hypotheses while the speed estimate is below ``min_walk_speed_mps``.
        min_walk_speed_mps: below this the speed estimate is not used for walking hypotheses.
        memory_s: a tracked pedestrian that has not been seen for longer is dropped.
        dt_s: time between updates (one decision).
        hidden_prob: probability that a scenario holds a pedestrian behind an occluder.
        hidden_speed_mps: ``(low, high)`` uniform speed of a hidden pedestrian.
        hidden_trigger_m: ``(low, high)`` uniform crossing distance of a hidden pedestrian
            (it steps out when the ego's route gap falls below it, as the benchmark's do).
        hidden_gap_m: distance of a hidden spot beyond the occluder's far side.
        hidden_range_m: occluders farther ahead than this are ignored (perception range).
    """

    num_headings: int = 180
    heading_sigma_rad: float = 0.25
    likelihood_floor: float = 0.001
    smoothing: float = 0.05
    speed_alpha: float = 0.8
    stop_speed_mps: float = 0.2
    standing_walk_likelihood: float = 0.1
    max_speed_mps: float = 4.0
    reseed_below: float = 0.002
    prior_stop: float = 0.2
    prior_speed_mps: tuple[float, float] = (0.6, 2.0)
    min_walk_speed_mps: float = 0.3
    memory_s: float = 2.0
    dt_s: float = 0.25
    hidden_prob: float = 0.3
    hidden_speed_mps: tuple[float, float] = (0.6, 2.0)
    hidden_trigger_m: tuple[float, float] = (5.0, 40.0)
    hidden_gap_m: float = 0.6
    hidden_range_m: float = 50.0

    @property
    def num_intentions(self) -> int:
        """Headings plus "stop" (181)."""
        return self.num_headings + 1

    @property
    def stop_index(self) -> int:
        """Index of the "stop" intention (the last one)."""
        return self.num_headings

    def prior(self) -> np.ndarray:
        """``[num_intentions]`` prior over intentions."""
        p = np.full(self.num_intentions, (1.0 - self.prior_stop) / self.num_headings)
        p[self.stop_index] = self.prior_stop
        return p


def intention_headings(num_headings: int = 180) -> np.ndarray:
    """``[num_headings]`` rad, the goal headings ``-pi + i * 2 pi / num_headings``.

    With 180 headings index 45 is exactly -90 degrees and index 90 is 0.
    """
    return -math.pi + np.arange(num_headings) * (2.0 * math.pi / num_headings)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class IntentionBelief:
    """Intention and speed belief of ``N`` exo slots (the observation's agent slots).

    Attributes (all per slot unless said otherwise):
        probs: ``[N, I]`` intention probabilities (rows sum to 1), I = headings + stop.
        speed_mps: ``[N]`` speed estimate (NaN until two sightings).
        last_pos: ``[N, 2]`` m, position when last seen.
        last_seen: ``[N]`` int, update index of the last sighting (-1: never).
        tracked: ``[N]`` bool, the slot holds a pedestrian seen within ``memory_s``.
        reseeds: total number of re-seeding events (all slots, whole episode).
        reseeded: ``[N]`` bool, re-seeded by the latest update.
        reseed_reasons: reasons of the latest update's re-seeds (for the recorder).
        step: number of updates so far.
        update_ms: wall time of the latest update.
    """

    def __init__(self, num_slots: int, config: BeliefConfig | None = None) -> None:
        self.config = config or BeliefConfig()
        self.num_slots = int(num_slots)
        self.headings = intention_headings(self.config.num_headings)
        self._prior = self.config.prior()
        self.reset()

    def reset(self) -> None:
        """Forget every track (new episode)."""
        n, i = self.num_slots, self.config.num_intentions
        self.probs = np.tile(self._prior, (n, 1))
        self.speed_mps = np.full(n, np.nan)
        self.last_pos = np.zeros((n, 2))
        self.last_seen = np.full(n, -1, dtype=np.int64)
        self.tracked = np.zeros(n, dtype=bool)
        self.reseeds = 0
        self.reseeded = np.zeros(n, dtype=bool)
        self.reseed_reasons: list[str] = []
        self.step = 0
        self.update_ms = 0.0
        assert self.probs.shape == (n, i)

    # ------------------------------------------------------------------ update
    def _likelihood(self, heading: np.ndarray, standing: np.ndarray) -> np.ndarray:
        """``[n, I]`` likelihood of each intention for n observations."""
        cfg = self.config
        d = _wrap(heading[:, None] - self.headings[None, :])
        walk = np.exp(-0.5 * (d / cfg.heading_sigma_rad) ** 2)
        walk = np.where(standing[:, None], cfg.standing_walk_likelihood, walk)
        stop = np.where(standing, 1.0, 0.0)[:, None]
        return np.concatenate([walk, stop], axis=1) + cfg.likelihood_floor

    def _reseed(self, rows: np.ndarray, reason: str) -> None:
        if rows.size == 0:
            return
        self.probs[rows] = self._prior
        self.reseeded[rows] = True
        self.reseeds += int(rows.size)
        self.reseed_reasons.extend(f"slot {int(r)}: {reason}" for r in rows)

    def _repair(self) -> None:
        # Rows broken from outside (NaN, negative or zero mass) are re-seeded, never used.
        row_sum = self.probs.sum(axis=1)
        broken = ~np.isfinite(row_sum) | (row_sum <= 0.0) | (self.probs < 0.0).any(axis=1)
        self._reseed(np.flatnonzero(broken), "degenerate belief (non-finite or zero mass)")

    def update(self, positions: np.ndarray, visible: np.ndarray) -> None:
        """Fold in one decision's observation.

        Args:
            positions: ``[N, 2]`` m observed positions (ignored where not visible).
            visible: ``[N]`` bool.
        """
        t0 = time.perf_counter()
        cfg = self.config
        pos = np.asarray(positions, dtype=np.float64).reshape(self.num_slots, 2)
        vis = np.asarray(visible, dtype=bool).reshape(self.num_slots)
        vis = vis & np.isfinite(pos).all(axis=1)
        self.step += 1
        self.reseeded[:] = False
        self.reseed_reasons = []

        # Tracks not seen for too long are forgotten; a re-sighting starts a new track.
        age_s = (self.step - self.last_seen) * cfg.dt_s
        stale = self.tracked & (age_s > cfg.memory_s + 1e-9)
        self.tracked &= ~stale
        new = vis & ~self.tracked
        self.probs[new] = self._prior
        self.speed_mps[new] = np.nan

        self._repair()
        upd = np.flatnonzero(vis & self.tracked)
        if upd.size:
            elapsed = (self.step - self.last_seen[upd]) * cfg.dt_s
            disp = pos[upd] - self.last_pos[upd]
            v_obs = np.hypot(disp[:, 0], disp[:, 1]) / elapsed
            heading = np.arctan2(disp[:, 1], disp[:, 0])
            jump = ~np.isfinite(v_obs) | (v_obs > cfg.max_speed_mps)
            standing = v_obs < cfg.stop_speed_mps
            lik = self._likelihood(np.nan_to_num(heading), standing)
            post = self.probs[upd] * lik
            z = post.sum(axis=1)
            bad = ~np.isfinite(z) | (z < cfg.reseed_below) | jump
            ok = ~bad
            post[ok] /= z[ok, None]
            post[ok] = (1.0 - cfg.smoothing) * post[ok] + cfg.smoothing * self._prior
            self.probs[upd[ok]] = post[ok]
            self._reseed(upd[bad & jump], "observed jump (new agent in the slot)")
            self._reseed(upd[bad & ~jump], "every intention disagrees with the observation")
            v_ok = np.where(jump, np.nan, v_obs)
            prev = self.speed_mps[upd]
            self.speed_mps[upd] = np.where(
                np.isnan(prev), v_ok, cfg.speed_alpha * v_ok + (1.0 - cfg.speed_alpha) * prev
            )
        self._repair()
        self.tracked |= vis
        self.last_pos[vis] = pos[vis]
        self.last_seen[vis] = self.step
        self.update_ms = (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ queries
    def active_slots(self) -> np.ndarray:
        """``[N]`` bool: slots whose pedestrian enters the planner's scenarios."""
        return self.tracked.copy()

    def time_since_seen_s(self) -> np.ndarray:
        """``[N]`` s since each slot was last seen (0 if seen by the latest update)."""
        return np.where(self.last_seen >= 0, (self.step - self.last_seen) * self.config.dt_s, 0.0)

    def mass_near(self, slot: int, heading_rad: float, tolerance_rad: float) -> float:
        """Mass of the walking intentions of ``slot`` within ``tolerance_rad`` of a heading."""
        near = np.abs(_wrap(self.headings - heading_rad)) <= tolerance_rad + 1e-12
        return float(self.probs[slot, : self.config.num_headings][near].sum())

    def sample(
        self, num_scenarios: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample intentions and speeds of every slot for K scenarios.

        Returns:
            ``(intention [K, N] int, heading [K, N] rad, speed [K, N] m/s)``; heading is NaN
            for "stop". Walking speeds come from the estimate when it is at least
            ``min_walk_speed_mps``, else from the uniform prior (a pedestrian seen standing
            still walks at an unknown speed once it goes).
        """
        cfg = self.config
        self._repair()
        k, n = int(num_scenarios), self.num_slots
        cdf = np.cumsum(self.probs, axis=1)
        cdf /= cdf[:, -1:]
        u = rng.random((k, n))
        intent = np.empty((k, n), dtype=np.int64)
        for j in range(n):  # a loop over the (at most a few) slots, not over particles
            intent[:, j] = np.minimum(
                np.searchsorted(cdf[j], u[:, j], side="right"), cdf.shape[1] - 1
            )
        stop = intent == cfg.stop_index
        heading = np.where(stop, np.nan, self.headings[np.minimum(intent, cfg.num_headings - 1)])
        est = self.speed_mps
        use_est = np.isfinite(est) & (est >= cfg.min_walk_speed_mps)
        lo, hi = cfg.prior_speed_mps
        prior_v = rng.uniform(lo, hi, size=(k, n))
        speed = np.where(use_est[None, :], np.nan_to_num(est)[None, :], prior_v)
        return intent, heading, np.where(stop, 0.0, speed)


@dataclass(frozen=True)
class OccludedSpots:
    """Candidate positions of pedestrians hidden behind occluders.

    Attributes:
        positions: ``[S, 2]`` m.
        walk_dirs: ``[S, 2]`` unit vectors from the spot towards the ego's route line.
        lateral_m: ``[S]`` m, distance of each spot from the route line.
        ahead_m: ``[S]`` m, distance of each spot ahead of the ego along its heading.
    """

    positions: np.ndarray
    walk_dirs: np.ndarray
    lateral_m: np.ndarray
    ahead_m: np.ndarray

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])


def occluded_spots(
    sensor_xy: np.ndarray,
    ego_yaw: float,
    obstacles: np.ndarray,
    route: np.ndarray,
    route_yaw: np.ndarray,
    config: BeliefConfig | None = None,
) -> OccludedSpots:
    """Spots just behind each occluder (far side from the route) that the sensor cannot see.

    Three spots per obstacle (both ends and the middle of its far side, ``hidden_gap_m``
    beyond it) are tested; only the ones ahead of the ego, within range and with the line
    of sight blocked by some obstacle are returned.

    Args:
        sensor_xy: ``[2]`` m sensor position. ego_yaw: rad.
        obstacles: ``[M, len(Box)]`` occluders (present ones only).
        route: ``[P, 2]`` m ego route; route_yaw ``[P]`` rad.
    """
    cfg = config or BeliefConfig()
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, len(Box))
    if obstacles.shape[0] == 0:
        empty = np.zeros((0, 2))
        return OccludedSpots(empty, empty, np.zeros(0), np.zeros(0))
    centre = obstacles[:, [Box.X, Box.Y]]
    # Side of the route each obstacle is on, at the route point nearest its centre.
    d = np.hypot(route[None, :, 0] - centre[:, None, 0], route[None, :, 1] - centre[:, None, 1])
    near = d.argmin(axis=1)
    r_pt, r_yaw = route[near], route_yaw[near]
    tangent = np.stack([np.cos(r_yaw), np.sin(r_yaw)], axis=1)
    left = np.stack([-np.sin(r_yaw), np.cos(r_yaw)], axis=1)
    side = np.sign(((centre - r_pt) * left).sum(axis=1))
    side = np.where(side == 0, 1.0, side)
    away = left * side[:, None]  # from the route towards the obstacle and beyond
    # Extent of each box across the route: half of its projection on the normal.
    u = np.stack([np.cos(obstacles[:, Box.YAW]), np.sin(obstacles[:, Box.YAW])], axis=1)
    nrm = np.stack([-u[:, 1], u[:, 0]], axis=1)
    half_across = 0.5 * (
        obstacles[:, Box.LENGTH] * np.abs((u * away).sum(1))
        + obstacles[:, Box.WIDTH] * np.abs((nrm * away).sum(1))
    )
    half_along = 0.5 * (
        obstacles[:, Box.LENGTH] * np.abs((u * tangent).sum(1))
        + obstacles[:, Box.WIDTH] * np.abs((nrm * tangent).sum(1))
    )
    offs = np.array([-1.0, 0.0, 1.0])  # back end, middle, front end of the far side
    along = (half_along[:, None] - 0.3) * offs[None, :]
    spots = (
        centre[:, None, :]
        + tangent[:, None, :] * along[..., None]
        + away[:, None, :] * (half_across + cfg.hidden_gap_m)[:, None, None]
    ).reshape(-1, 2)
    walk = np.repeat(-away, 3, axis=0)
    lateral = np.abs(((spots - np.repeat(r_pt, 3, axis=0)) * np.repeat(left, 3, axis=0)).sum(1))
    rel = spots - np.asarray(sensor_xy)[None, :]
    heading = np.array([math.cos(ego_yaw), math.sin(ego_yaw)])
    ahead = rel @ heading
    in_range = (ahead > 0.0) & (np.hypot(rel[:, 0], rel[:, 1]) <= cfg.hidden_range_m)
    blocked = segments_hit_boxes(
        np.asarray(sensor_xy)[None, None, :], spots[:, None, :], obstacles[None, :, :]
    ).any(axis=1)
    keep = in_range & blocked
    return OccludedSpots(spots[keep], walk[keep], lateral[keep], ahead[keep])
