"""LEADER's networks: the attention generator and its critic (Danesh, Cai and Hsu 2022;
REFERENCE.md section 7).

The generator reads, per pedestrian slot, the belief over the 182 intentions (180 goal
headings, "stop", "trigger"; :class:`planners.driving.belief.IntentionBelief`) and the slot's
observed geometry relative to the ego (:class:`SlotFeature`), and outputs the attention
``w [N, 182]``, the distribution the planner's root scenarios are drawn from (weighted
``b / w``, :class:`planners.driving.model.DrivingModel`). The critic reads the same inputs
and an attention ``w`` and predicts the planner's root value of the decision searched with
it; the generator is trained to make that value low (min-max, :mod:`hyplan.learning.leader`).

Both networks score every (slot, intention) pair with one small shared MLP over pair
features (:func:`pair_features`): the heading's direction in the ego's frame and relative
to the line from the pedestrian to the ego, the intention's kind, ``log b`` and the slot's
context. So an intention is judged by what it means geometrically ("walks towards the
car"), the same for every bin, which a few hundred training episodes can learn.

* generator: ``w = (1 - mix) softmax(log b + shift) + mix b``, ``shift = max_shift
  tanh(MLP(pair))``; an untrained (zero-shift) generator gives ``w = b`` (IS-DESPOTp's
  sampling), and ``mix`` > 0 keeps every intention the belief holds in ``w``'s support, so
  the weights ``b / w <= 1 / mix`` stay bounded;
* critic: ``phi = MLP(pair)`` per pair, a slot's embedding ``sum_i w_i phi_i`` (linear in
  ``w``, so the gradient reaches the generator through it), mean- and max-pooled over the
  tracked slots, with the ego's speed and the count of tracked slots, into an MLP to one value.

Simplified: the intention image and NavPPO's conv trunk are not read (the pedestrians'
geometry and the belief are what decide which intentions are critical, and a conv trunk
would not train in the CPU budget of the shipped run); no recurrence.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import torch
from torch import nn

from envs.config import DEFAULT_CONFIG
from envs.state import Ego
from planners.driving.belief import IntentionBelief, intention_headings

__all__ = [
    "EgoFeature",
    "LeaderCritic",
    "LeaderGenerator",
    "LeaderInputs",
    "LeaderNet",
    "LeaderNetConfig",
    "SlotFeature",
    "observation_features",
    "pair_features",
]


class SlotFeature(IntEnum):
    """Columns of the per-slot features ``[N, len(SlotFeature)]`` (ego frame, SI units)."""

    ACTIVE = 0  # 1: the belief tracks the slot (its pedestrian enters the scenarios)
    VISIBLE = 1  # 1: seen at this decision
    X_FWD = 2  # m, last seen position ahead of the ego
    Y_LEFT = 3  # m, to the ego's left
    VEL_FWD = 4  # m/s, observed velocity (last two sightings), ego frame
    VEL_LEFT = 5  # m/s
    SPEED = 6  # m/s, the belief's speed estimate (0 if none)
    SINCE_S = 7  # s since last seen
    STANDING = 8  # 1: the latest update saw it standing
    WALKED = 9  # 1: the track has been seen walking


class EgoFeature(IntEnum):
    """Columns of the ego features ``[len(EgoFeature)]``."""

    SPEED = 0  # m/s
    YAW = 1  # rad (turns the goal headings into the ego's frame; not a network input)


PAIR_FEATURES = 18
"""Width of :func:`pair_features`' last dimension."""


@dataclass(frozen=True)
class LeaderNetConfig:
    """Sizes and scales of LEADER's networks.

    Attributes:
        num_headings: goal headings of the belief (180; with "stop" and "trigger" 182).
        hidden: width of the pair MLPs and of the critic's value MLP.
        embed: width of the critic's per-intention embedding ``phi``.
        max_shift: largest change of an intention's logit by the generator (``tanh``).
        mix: share of the belief mixed into the attention, ``w = (1 - mix) g + mix b``:
            the root weights ``b / w`` stay at most ``1 / mix``.
        position_scale_m, velocity_scale_mps, time_scale_s: input scales.
        max_speed_mps: the ego's top speed (scales its speed).
    """

    num_headings: int = 180
    hidden: int = 64
    embed: int = 32
    max_shift: float = 4.0
    mix: float = 0.2
    position_scale_m: float = 10.0
    velocity_scale_mps: float = 2.0
    time_scale_s: float = 2.0
    max_speed_mps: float = DEFAULT_CONFIG.ego.max_speed_mps

    def __post_init__(self) -> None:
        if not 0.0 < self.mix <= 1.0:
            raise ValueError(f"LeaderNetConfig.mix={self.mix}: must lie in (0, 1]")
        if self.num_headings < 1 or self.hidden < 1 or self.embed < 1 or self.max_shift < 0:
            raise ValueError("LeaderNetConfig: sizes must be >= 1 and max_shift >= 0")

    @property
    def num_intentions(self) -> int:
        return self.num_headings + 2


@dataclass(frozen=True)
class LeaderInputs:
    """A batch of decisions as LEADER's networks read them.

    Attributes:
        belief: ``[B, N, I]`` intention probabilities per slot (rows sum to 1).
        slots: ``[B, N, len(SlotFeature)]`` per-slot features.
        ego: ``[B, len(EgoFeature)]`` ego features.
    """

    belief: torch.Tensor
    slots: torch.Tensor
    ego: torch.Tensor

    @property
    def active(self) -> torch.Tensor:
        """``[B, N]`` bool, the tracked slots."""
        return self.slots[..., SlotFeature.ACTIVE] > 0.5

    @classmethod
    def of(cls, belief: np.ndarray, slots: np.ndarray, ego: np.ndarray) -> LeaderInputs:
        """From numpy arrays (with or without the batch dimension)."""
        b = torch.as_tensor(np.asarray(belief), dtype=torch.float32)
        s = torch.as_tensor(np.asarray(slots), dtype=torch.float32)
        e = torch.as_tensor(np.asarray(ego), dtype=torch.float32)
        if b.dim() == 2:
            b, s, e = b[None], s[None], e[None]
        if b.dim() != 3 or s.shape[:2] != b.shape[:2] or s.shape[-1] != len(SlotFeature):
            raise ValueError(
                f"LeaderInputs: belief [B, N, I], slots [B, N, {len(SlotFeature)}] expected, "
                f"got {tuple(b.shape)} and {tuple(s.shape)}"
            )
        if e.shape != (b.shape[0], len(EgoFeature)):
            raise ValueError(f"LeaderInputs: ego [B, {len(EgoFeature)}], got {tuple(e.shape)}")
        return cls(b, s, e)


def observation_features(
    belief: IntentionBelief,
    ego: np.ndarray,
    exo_hist: np.ndarray,
    exo_hist_visible: np.ndarray,
    exo_visible: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One decision's ``(belief [N, I], slots [N, S], ego [E])`` float32 (see the enums).

    Args:
        belief: the agent's intention belief after this decision's update.
        ego: ``[len(Ego)]`` ego state.
        exo_hist: ``[H, N, 2]`` m observed positions, last row = now; exo_hist_visible
            ``[H, N]``; exo_visible ``[N]``.
    """
    n = belief.num_slots
    ego = np.asarray(ego, dtype=np.float64).reshape(len(Ego))
    yaw = float(ego[Ego.YAW])
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-fwd[1], fwd[0]])
    rel = belief.last_pos - ego[[Ego.X, Ego.Y]][None, :]
    hist = np.asarray(exo_hist, dtype=np.float64)
    hv = np.asarray(exo_hist_visible, dtype=bool)
    vel = np.zeros((n, 2))
    if hist.shape[0] >= 2:
        both = hv[-1, :n] & hv[-2, :n]
        v = (hist[-1, :n] - hist[-2, :n]) / belief.config.dt_s
        vel = np.where(both[:, None] & np.isfinite(v), v, 0.0)
    slots = np.zeros((n, len(SlotFeature)))
    slots[:, SlotFeature.ACTIVE] = belief.active_slots()
    slots[:, SlotFeature.VISIBLE] = np.asarray(exo_visible, dtype=bool)[:n]
    slots[:, SlotFeature.X_FWD] = rel @ fwd
    slots[:, SlotFeature.Y_LEFT] = rel @ left
    slots[:, SlotFeature.VEL_FWD] = vel @ fwd
    slots[:, SlotFeature.VEL_LEFT] = vel @ left
    slots[:, SlotFeature.SPEED] = np.nan_to_num(belief.speed_mps)
    slots[:, SlotFeature.SINCE_S] = belief.time_since_seen_s()
    slots[:, SlotFeature.STANDING] = belief.standing
    slots[:, SlotFeature.WALKED] = belief.walked
    inactive = slots[:, SlotFeature.ACTIVE] < 0.5
    slots[inactive, SlotFeature.VISIBLE :] = 0.0
    probs = belief.probs / belief.probs.sum(axis=1, keepdims=True)
    ego_f = np.array([ego[Ego.SPEED], yaw])
    return (
        probs.astype(np.float32),
        np.nan_to_num(slots).astype(np.float32),
        ego_f.astype(np.float32),
    )


def pair_features(inputs: LeaderInputs, config: LeaderNetConfig) -> torch.Tensor:
    """``[B, N, I, PAIR_FEATURES]``: one row per (slot, intention).

    Heading bins: cos / sin of the goal heading in the ego's frame and relative to the
    bearing from the pedestrian to the ego (0: walks straight at the car); "stop" and
    "trigger" have zeros there. Then the kind (walk, stop, trigger), ``log b / 10``, the
    slot's context (scaled) and the ego's speed.
    """
    c = config
    b, s, e = inputs.belief, inputs.slots, inputs.ego
    bsz, n, i = b.shape
    if i != c.num_intentions:
        raise ValueError(f"belief has {i} intentions, the network {c.num_intentions}")
    h = torch.as_tensor(intention_headings(c.num_headings), dtype=b.dtype)
    h_ego = h[None, None, :] - e[:, EgoFeature.YAW, None, None]  # [B, 1, H]
    bearing = torch.atan2(-s[..., SlotFeature.Y_LEFT], -s[..., SlotFeature.X_FWD])  # [B, N]
    h_rel = h_ego - bearing[..., None]  # [B, N, H]
    h_ego = h_ego.expand(bsz, n, c.num_headings)
    angles = torch.stack([h_ego.cos(), h_ego.sin(), h_rel.cos(), h_rel.sin()], dim=-1)
    angles = torch.cat([angles, angles.new_zeros(bsz, n, 2, 4)], dim=2)  # [B, N, I, 4]
    kind = torch.zeros(i, 3, dtype=b.dtype)
    kind[: c.num_headings, 0] = 1.0
    kind[c.num_headings, 1] = 1.0
    kind[c.num_headings + 1, 2] = 1.0
    kind = kind.expand(bsz, n, i, 3)
    logb = (b.clamp_min(1e-8).log() / 10.0)[..., None]
    ctx = torch.stack(
        [
            s[..., SlotFeature.VISIBLE],
            s[..., SlotFeature.X_FWD] / c.position_scale_m,
            s[..., SlotFeature.Y_LEFT] / c.position_scale_m,
            s[..., SlotFeature.VEL_FWD] / c.velocity_scale_mps,
            s[..., SlotFeature.VEL_LEFT] / c.velocity_scale_mps,
            s[..., SlotFeature.SPEED] / c.velocity_scale_mps,
            s[..., SlotFeature.SINCE_S] / c.time_scale_s,
            s[..., SlotFeature.STANDING],
            s[..., SlotFeature.WALKED],
        ],
        dim=-1,
    )  # [B, N, 9]
    v = (e[:, EgoFeature.SPEED] / c.max_speed_mps)[:, None, None, None].expand(bsz, n, i, 1)
    out = torch.cat([angles, kind, logb, ctx[:, :, None, :].expand(bsz, n, i, 9), v], dim=-1)
    assert out.shape[-1] == PAIR_FEATURES
    return out


def _mlp(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(widths[:-1]):
        layers += [nn.Linear(a, b), nn.Tanh()]
    layers.append(nn.Linear(widths[-2], widths[-1]))
    return nn.Sequential(*layers)


class LeaderGenerator(nn.Module):
    """The attention generator: ``inputs -> w [B, N, I]`` (see the module docstring)."""

    def __init__(self, config: LeaderNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or LeaderNetConfig()
        c = self.config
        self.score = _mlp([PAIR_FEATURES, c.hidden, c.hidden, 1])
        # Start at w = b: the last layer's output is zero until trained.
        last = self.score[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def shift(self, inputs: LeaderInputs) -> torch.Tensor:
        """``[B, N, I]`` bounded change of each intention's logit."""
        raw = self.score(pair_features(inputs, self.config))[..., 0]
        return self.config.max_shift * torch.tanh(raw)

    def attention(self, inputs: LeaderInputs, shift: torch.Tensor) -> torch.Tensor:
        """``w`` of a logit ``shift`` ``[B, N, I]``: mixed with the belief, and equal to
        the belief on slots that are not tracked."""
        b = inputs.belief
        g = torch.softmax(b.clamp_min(1e-12).log() + shift, dim=-1)
        w = (1.0 - self.config.mix) * g + self.config.mix * b
        return torch.where(inputs.active[..., None], w, b)

    def forward(self, inputs: LeaderInputs, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The attention ``[B, N, I]``; ``noise`` (same shape) is added to the logit shift
        (exploration in training)."""
        shift = self.shift(inputs)
        if noise is not None:
            shift = shift + noise
        return self.attention(inputs, shift)


class LeaderCritic(nn.Module):
    """``(inputs, w) -> [B]``: the planner's root value predicted for attention ``w``."""

    def __init__(self, config: LeaderNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or LeaderNetConfig()
        c = self.config
        self.phi = _mlp([PAIR_FEATURES, c.hidden, c.embed])
        self.value = _mlp([2 * c.embed + 2, c.hidden, c.hidden, 1])

    def forward(self, inputs: LeaderInputs, w: torch.Tensor) -> torch.Tensor:
        phi = torch.tanh(self.phi(pair_features(inputs, self.config)))  # [B, N, I, E]
        slot = torch.einsum("bni,bnie->bne", w, phi)  # linear in w
        active = inputs.active
        m = active[..., None].to(slot.dtype)
        count = m.sum(dim=1)  # [B, 1]
        mean = (slot * m).sum(dim=1) / count.clamp_min(1.0)
        mx = torch.where(active[..., None], slot, torch.full_like(slot, -1.0)).amax(dim=1)
        mx = torch.where(count > 0, mx, torch.zeros_like(mx))
        speed = (inputs.ego[:, EgoFeature.SPEED] / self.config.max_speed_mps)[:, None]
        x = torch.cat([mean, mx, speed, count / active.shape[1]], dim=-1)
        return self.value(x)[..., 0]


class LeaderNet(nn.Module):
    """Generator and critic in one module (one checkpoint, one optimizer)."""

    def __init__(self, config: LeaderNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or LeaderNetConfig()
        self.generator = LeaderGenerator(self.config)
        self.critic = LeaderCritic(self.config)
