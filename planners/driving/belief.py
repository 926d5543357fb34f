"""Belief over the exo pedestrians' intentions and speeds (REFERENCE.md section 2; paper Sec. II).

The driving POMDP's hidden state is each pedestrian's *intention*: a goal heading (one of
180 headings in 2 degree steps) or "stop", and its walking speed. The ego observes
positions only (no sensing noise, paper Sec. II), so each decision the displacement of a
pedestrian since it was last seen gives an observed heading and speed:

* intentions are a weighted particle set over the 182 hypotheses ``[N, 182]`` (one row per
  exo slot): 180 goal headings, "stop" and "trigger"; the update multiplies each hypothesis
  by a Gaussian likelihood of the observed heading plus a floor of 0.001, normalises, and
  mixes in 5 % of the prior (smoothing), so the belief can always recover when a
  pedestrian changes its mind;
* a standing pedestrian (observed speed below ``stop_speed_mps``) is evidence for "stop"
  and for "trigger", the benchmark's own pedestrian (REFERENCE.md 1): it waits, then
  crosses once the ego's route gap falls below an unknown crossing distance d. Each slot
  keeps a distribution over d ``[N, G]`` on the benchmark's grid distances; seeing it still
  waiting at gap g (:meth:`IntentionBelief.observe_gaps`) rules out every d > g (such a
  pedestrian would have started) and scales the hypothesis by the prior mass of d <= g.
  Once a track has been seen walking, the hypothesis has fired and gets the floor only;
* the speed is an exponential average ``v <- alpha v_obs + (1 - alpha) v`` with alpha 0.8;
* a row whose hypotheses all disagree with an observation (normaliser below
  ``reseed_below``, non-finite numbers, or an implausible jump) is re-seeded from the prior
  and the event counted in :attr:`IntentionBelief.reseeds` (never an exception).

Pedestrians the ego cannot see yet: :func:`hidden_spots` lists where the visibility rule in
force (``PerceptionConfig.visibility``, described by :func:`envs.hidden_pedestrian_zone`)
can hide one: under "cts2", the benchmark's rule, only laterally beyond a parked car on
the pedestrian's side (S3, S7, S8), nowhere else; under "geometric", just behind each
occluder where the line of sight from the sensor is blocked (:func:`occluded_spots`). The
driving model places a hypothetical pedestrian there with probability ``hidden_prob``,
waiting and then crossing as the trigger hypothesis does (DESIGN.md "What the system does":
pedestrians "some hidden behind parked cars").

Everything is vectorised over slots and hypotheses; one update costs a few tens of us.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from envs.geometry import segments_hit_boxes
from envs.scenarios import CAR_LENGTH_M, CAR_WIDTH_M, GRIDS, PEDESTRIAN_SIZE_M, layout
from envs.state import Box

if TYPE_CHECKING:
    from envs.sim import HiddenZone

__all__ = [
    "BENCHMARK_TRIGGER_DISTANCES_M",
    "BENCHMARK_TRIGGER_SPEEDS_MPS",
    "BeliefConfig",
    "IntentionBelief",
    "OccludedSpots",
    "hidden_spots",
    "intention_headings",
    "occluded_spots",
]

BENCHMARK_TRIGGER_DISTANCES_M: tuple[float, ...] = tuple(
    sorted({d for g in GRIDS.values() for d in g.distances_m})
)
"""Every crossing distance of the benchmark's scene grids (all splits; ``envs.GRIDS``): the
support of the trigger hypothesis's prior, the same for every scene (never its own)."""
BENCHMARK_TRIGGER_SPEEDS_MPS: tuple[float, ...] = tuple(
    sorted({v for g in GRIDS.values() for v in g.speeds_mps})
)
"""Every pedestrian speed of the benchmark's scene grids (all splits)."""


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
        prior_stop: prior probability of "stop".
        prior_trigger: prior probability of "trigger" (waits, then crosses when the ego
            comes within d). The rest is uniform over the headings. 0.2, as "stop": a
            pedestrian standing at the kerb is a priori as likely to wait for a gap as to
            stay; standing observations favour both alike, and the gaps it is seen waiting
            at then shift mass from "trigger" to "stop" (each g keeps the prior mass of
            d <= g), so the hypothesis fades as the ego comes close without a start.
        trigger_distances_m: support of the uniform prior of d (the benchmark's grids).
        trigger_speeds_mps: support of the uniform prior of the speed a triggered (or
            hidden) pedestrian crosses at (the benchmark's grids).
        prior_speed_mps: ``(low, high)`` uniform prior of the walking speed for walking
            hypotheses while the speed estimate is below ``min_walk_speed_mps``.
        min_walk_speed_mps: below this the speed estimate is not used for walking hypotheses.
        memory_s: a tracked pedestrian that has not been seen for longer is dropped.
        dt_s: time between updates (one decision).
        hidden_prob: probability that a scenario holds a pedestrian behind an occluder; it
            waits and steps out when the ego's route gap falls below its crossing distance,
            drawn as the trigger hypothesis's (as the benchmark's do).
        hidden_gap_m: distance of a hidden spot beyond the occluder (its far side under
            "geometric", its lateral position or far side under "cts2").
        hidden_ahead_m: under "cts2", spot positions along the route relative to the parked
            car's centre (the zone does not end along the road; these cover the car and
            the few metres past it where a pedestrian waiting to cross would stand).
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
    prior_trigger: float = 0.2
    trigger_distances_m: tuple[float, ...] = BENCHMARK_TRIGGER_DISTANCES_M
    trigger_speeds_mps: tuple[float, ...] = BENCHMARK_TRIGGER_SPEEDS_MPS
    prior_speed_mps: tuple[float, float] = (0.6, 2.0)
    min_walk_speed_mps: float = 0.3
    memory_s: float = 2.0
    dt_s: float = 0.25
    hidden_prob: float = 0.3
    hidden_gap_m: float = 0.6
    hidden_ahead_m: tuple[float, ...] = (-2.0, 0.0, 2.0, 4.0, 6.0)
    hidden_range_m: float = 50.0

    def __post_init__(self) -> None:
        if not (self.prior_stop >= 0 and self.prior_trigger >= 0) or (
            self.prior_stop + self.prior_trigger >= 1.0
        ):
            raise ValueError("BeliefConfig: prior_stop + prior_trigger must lie in [0, 1)")
        if not self.trigger_distances_m or not self.trigger_speeds_mps:
            raise ValueError("BeliefConfig: the trigger priors need at least one value")

    @property
    def num_intentions(self) -> int:
        """Headings plus "stop" plus "trigger" (182)."""
        return self.num_headings + 2

    @property
    def stop_index(self) -> int:
        """Index of the "stop" intention (after the headings)."""
        return self.num_headings

    @property
    def trigger_index(self) -> int:
        """Index of the "trigger" intention (the last one)."""
        return self.num_headings + 1

    def prior(self) -> np.ndarray:
        """``[num_intentions]`` prior over intentions."""
        walk = 1.0 - self.prior_stop - self.prior_trigger
        p = np.full(self.num_intentions, walk / self.num_headings)
        p[self.stop_index] = self.prior_stop
        p[self.trigger_index] = self.prior_trigger
        return p

    def trigger_prior(self) -> np.ndarray:
        """``[G]`` uniform prior over :attr:`trigger_distances_m`."""
        g = len(self.trigger_distances_m)
        return np.full(g, 1.0 / g)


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
        trigger_probs: ``[N, G]`` distribution of the trigger distance d over
            ``config.trigger_distances_m`` (given the "trigger" intention).
        standing: ``[N]`` bool, the latest update saw the slot standing.
        walked: ``[N]`` bool, the track has been seen walking (a trigger has fired).
        waiting_gap_m: ``[N]`` m, the smallest route gap the track was seen waiting at.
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
        self._trigger_prior = self.config.trigger_prior()
        self.trigger_probs = np.tile(self._trigger_prior, (n, 1))
        self.standing = np.zeros(n, dtype=bool)
        self.walked = np.zeros(n, dtype=bool)
        self.waiting_gap_m = np.full(n, np.inf)
        self.reseeds = 0
        self.reseeded = np.zeros(n, dtype=bool)
        self.reseed_reasons: list[str] = []
        self.step = 0
        self.update_ms = 0.0
        assert self.probs.shape == (n, i)

    # ------------------------------------------------------------------ update
    def _likelihood(
        self, heading: np.ndarray, standing: np.ndarray, walked: np.ndarray
    ) -> np.ndarray:
        """``[n, I]`` likelihood of each intention for n observations (``walked``: the
        track was seen walking before, so its trigger has fired)."""
        cfg = self.config
        d = _wrap(heading[:, None] - self.headings[None, :])
        walk = np.exp(-0.5 * (d / cfg.heading_sigma_rad) ** 2)
        walk = np.where(standing[:, None], cfg.standing_walk_likelihood, walk)
        stop = np.where(standing, 1.0, 0.0)[:, None]
        trigger = np.where(standing & ~walked, 1.0, 0.0)[:, None]
        return np.concatenate([walk, stop, trigger], axis=1) + cfg.likelihood_floor

    def _reseed(self, rows: np.ndarray, reason: str) -> None:
        if rows.size == 0:
            return
        self.probs[rows] = self._prior
        self.trigger_probs[rows] = self._trigger_prior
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
        self.trigger_probs[new] = self._trigger_prior
        self.walked[new] = False
        self.waiting_gap_m[new] = np.inf
        self.standing[:] = False

        self._repair()
        upd = np.flatnonzero(vis & self.tracked)
        if upd.size:
            elapsed = (self.step - self.last_seen[upd]) * cfg.dt_s
            disp = pos[upd] - self.last_pos[upd]
            v_obs = np.hypot(disp[:, 0], disp[:, 1]) / elapsed
            heading = np.arctan2(disp[:, 1], disp[:, 0])
            jump = ~np.isfinite(v_obs) | (v_obs > cfg.max_speed_mps)
            standing = v_obs < cfg.stop_speed_mps
            lik = self._likelihood(np.nan_to_num(heading), standing, self.walked[upd])
            post = self.probs[upd] * lik
            z = post.sum(axis=1)
            bad = ~np.isfinite(z) | (z < cfg.reseed_below) | jump
            ok = ~bad
            post[ok] /= z[ok, None]
            post[ok] = (1.0 - cfg.smoothing) * post[ok] + cfg.smoothing * self._prior
            self.probs[upd[ok]] = post[ok]
            self.walked[upd[bad & jump]] = False
            self.waiting_gap_m[upd[bad & jump]] = np.inf
            self.walked[upd] |= ~standing & ~jump
            self.standing[upd] = standing & ~jump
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

    def observe_gaps(self, gaps_m: np.ndarray) -> None:
        """Fold in the ego's route gap to each slot's pedestrian at the latest update.

        A slot seen standing by the latest update, still waiting at gap g, rules out every
        trigger distance d > g (a pedestrian with such a d would have started): d keeps
        the distribution restricted to d <= g, and "trigger" is scaled by the mass kept
        (the likelihood of still waiting), then the row is normalised. Idempotent for one
        update (a second call with the same gaps keeps everything).

        Args:
            gaps_m: ``[N]`` m, ALONG of each slot's pedestrian minus the ego's, along the
                ego's route (NaN: unknown, skipped).
        """
        cfg = self.config
        gaps = np.asarray(gaps_m, dtype=np.float64).reshape(self.num_slots)
        now = self.tracked & self.standing & (self.last_seen == self.step)
        rows = np.flatnonzero(now & np.isfinite(gaps))
        if rows.size == 0:
            return
        keep = np.asarray(cfg.trigger_distances_m)[None, :] <= gaps[rows, None]
        w = self.trigger_probs[rows] * keep
        f = w.sum(axis=1)
        ok = f > 0.0
        self.trigger_probs[rows[ok]] = w[ok] / f[ok, None]
        self.probs[rows, cfg.trigger_index] *= f
        self.probs[rows] /= self.probs[rows].sum(axis=1, keepdims=True)
        self.waiting_gap_m[rows] = np.minimum(self.waiting_gap_m[rows], gaps[rows])
        self._repair()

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
        self, num_scenarios: int, rng: np.random.Generator, proposal: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample intentions and speeds of every slot for K scenarios.

        ``proposal`` (``[N, I]``, rows summing to 1; LEADER's attention) replaces
        :attr:`probs` as the distribution the intentions are drawn from (the same random
        numbers are used); the caller weights each scenario by :meth:`importance_weights`.
        None draws from the belief itself.

        Returns:
            ``(intention [K, N] int, heading [K, N] rad, speed [K, N] m/s)``; heading is NaN
            for "stop" and "trigger" (its crossing depends on the road: the driving model's).
            Walking speeds come from the estimate when it is at least
            ``min_walk_speed_mps``, else from the uniform prior (a pedestrian seen standing
            still walks at an unknown speed once it goes); a "trigger" draw crosses at a
            speed of ``trigger_speeds_mps``. Trigger distances:
            :meth:`sample_trigger_distances`.
        """
        cfg = self.config
        self._repair()
        k, n = int(num_scenarios), self.num_slots
        cdf = np.cumsum(self.probs if proposal is None else self._check_proposal(proposal), axis=1)
        cdf /= cdf[:, -1:]
        u = rng.random((k, n))
        intent = np.empty((k, n), dtype=np.int64)
        for j in range(n):  # a loop over the (at most a few) slots, not over particles
            intent[:, j] = np.minimum(
                np.searchsorted(cdf[j], u[:, j], side="right"), cdf.shape[1] - 1
            )
        stop = intent == cfg.stop_index
        trigger = intent == cfg.trigger_index
        heading = np.where(
            stop | trigger, np.nan, self.headings[np.minimum(intent, cfg.num_headings - 1)]
        )
        est = self.speed_mps
        use_est = np.isfinite(est) & (est >= cfg.min_walk_speed_mps)
        lo, hi = cfg.prior_speed_mps
        prior_v = rng.uniform(lo, hi, size=(k, n))
        speed = np.where(use_est[None, :], np.nan_to_num(est)[None, :], prior_v)
        grid_v = rng.choice(np.asarray(cfg.trigger_speeds_mps), size=(k, n))
        speed = np.where(trigger, grid_v, speed)
        return intent, heading, np.where(stop, 0.0, speed)

    def _check_proposal(self, proposal: np.ndarray) -> np.ndarray:
        """``proposal`` as ``[N, I]`` float; ValueError unless every row is a distribution."""
        q = np.asarray(proposal, dtype=np.float64)
        if q.shape != self.probs.shape:
            raise ValueError(f"intention proposal has shape {q.shape}, expected {self.probs.shape}")
        if not np.isfinite(q).all() or (q < 0.0).any() or not (q.sum(axis=1) > 0.0).all():
            raise ValueError("intention proposal rows must be finite, >= 0 and not all zero")
        return q

    def importance_weights(
        self, intent: np.ndarray, proposal: np.ndarray, slots: np.ndarray | None = None
    ) -> np.ndarray:
        """``[K]`` importance weights ``prod_j b_j(i_kj) / q_j(i_kj)`` of intentions
        ``intent [K, N]`` drawn from ``proposal [N, I]`` (each row normalised), over the
        slots ``slots`` (``[N]`` bool; default: all). ValueError where the proposal
        gives a drawn intention no mass (its weight would be infinite)."""
        q = self._check_proposal(proposal)
        q = q / q.sum(axis=1, keepdims=True)
        b = self.probs / self.probs.sum(axis=1, keepdims=True)
        use = np.ones(self.num_slots, bool) if slots is None else np.asarray(slots, bool)
        w = np.ones(intent.shape[0])
        for j in np.flatnonzero(use):  # a loop over the few slots
            qj, bj = q[j, intent[:, j]], b[j, intent[:, j]]
            if (qj <= 0.0).any():
                raise ValueError(f"intention proposal of slot {int(j)} misses a drawn intention")
            w *= bj / qj
        return w

    def sample_trigger_distances(self, intent: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``[K, N]`` m trigger distances of the "trigger" draws of ``intent [K, N]`` (from
        each slot's :attr:`trigger_probs`; NaN where the intention is another)."""
        cfg = self.config
        d = np.asarray(cfg.trigger_distances_m)
        out = np.full(intent.shape, np.nan)
        for j in range(intent.shape[1]):  # a loop over the few slots
            rows = np.flatnonzero(intent[:, j] == cfg.trigger_index)
            if rows.size:
                cdf = np.cumsum(self.trigger_probs[j])
                u = rng.random(rows.size) * cdf[-1]
                out[rows, j] = d[np.minimum(np.searchsorted(cdf, u, side="right"), d.size - 1)]
        return out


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


def hidden_spots(
    zone: HiddenZone,
    sensor_xy: np.ndarray,
    ego_yaw: float,
    obstacles: np.ndarray,
    route: np.ndarray,
    route_yaw: np.ndarray,
    config: BeliefConfig | None = None,
) -> OccludedSpots:
    """Spots ahead of the sensor and within range where the visibility rule in force can
    hide a pedestrian (``zone``: :func:`envs.hidden_pedestrian_zone` of the scene's family).

    Under "cts2" (the benchmark's rule): for each parked car on the pedestrian's side, spots
    ``hidden_ahead_m`` along the route from the car's centre, laterally beyond the car's
    lateral position by ``hidden_gap_m`` (beyond its far side where the spot is beside the
    car, so that a pedestrian there does not overlap it); each one hidden by the rule from
    every ego position. Nothing in families without such a car (S1, S2, S4-S6, S9).
    Under "geometric": :func:`occluded_spots` (blocked lines of sight from the sensor).

    Args:
        sensor_xy: ``[2]`` m sensor position. ego_yaw: rad.
        obstacles: ``[M, len(Box)]`` present static obstacles (the geometric rule's).
        route: ``[P, 2]`` m ego route; route_yaw ``[P]`` rad.
    """
    cfg = config or BeliefConfig()
    if zone.rule != "cts2":
        return occluded_spots(sensor_xy, ego_yaw, obstacles, route, route_yaw, cfg)
    lay = layout(zone.family)
    pts, dirs, lateral = [], [], []
    beside = 0.5 * (CAR_LENGTH_M + PEDESTRIAN_SIZE_M)
    for t, a in zip(zone.lateral_threshold_m, zone.along_m, strict=True):
        side = math.copysign(1.0, float(t))  # lateral > 0: right of the ego lane
        for off in cfg.hidden_ahead_m:
            extra = 0.5 * CAR_WIDTH_M if abs(off) < beside else 0.0
            lat = abs(float(t)) + extra + cfg.hidden_gap_m
            xy, yaw = lay.to_world(float(a) + off, side * lat)
            left = np.array([-math.sin(yaw), math.cos(yaw)])
            pts.append(xy)
            dirs.append(side * left)  # towards the lane and across it
            lateral.append(lat)
    if not pts:
        empty = np.zeros((0, 2))
        return OccludedSpots(empty, empty, np.zeros(0), np.zeros(0))
    spots, walk, lat_m = np.asarray(pts), np.asarray(dirs), np.asarray(lateral)
    rel = spots - np.asarray(sensor_xy, dtype=np.float64)[None, :]
    ahead = rel @ np.array([math.cos(ego_yaw), math.sin(ego_yaw)])
    in_range = (ahead > 0.0) & (np.hypot(rel[:, 0], rel[:, 1]) <= cfg.hidden_range_m)
    keep = in_range & zone.hides(spots)
    return OccludedSpots(spots[keep], walk[keep], lat_m[keep], ahead[keep])
