"""AutoBots, the exo-agent trajectory predictor of HyPlan's MABP step (paper Sec. III-A, Alg. 1;
Girgis et al. 2021, "Latent variable sequential set transformers"; REFERENCE.md 5).

A small AutoBots in torch:

* **inputs**: every agent's last ``H`` positions in the ego's frame *now* (origin at the
  ego, x along its heading), its per-step velocity, a validity flag and an is-ego flag;
  the ego is one of the agents, so the model sees how fast and how close it comes;
* **encoder**: ``enc_layers`` blocks of temporal self-attention (each agent over its own
  valid history steps) then social self-attention (the agents at each history step);
* **decoder**: learned queries per mode ``[K, T, d]``, ``dec_layers`` blocks of causal
  self-attention over the future steps (step ``t`` sees the queries ``<= t`` only), then
  cross-attention to the agent's encoded history; a head gives each step's bivariate
  Gaussian ``(mu_x, mu_y, sigma_x, sigma_y, rho)`` (``mu`` is an offset from the agent's
  constant-velocity path, so the network learns what constant velocity misses);
* **mode probabilities**: learned queries ``[K, d]`` attend to the agent's encoded history.

Modes are per agent (marginal predictions, as AutoBot-Ego for each agent). The loss,
:func:`autobots_loss`: mode-posterior-weighted Gaussian NLL, the KL of the posterior to the
mode probabilities (what trains them), an entropy term on the mode probabilities and
``ade_weight`` x min-over-modes (ADE + FDE). :class:`AutobotsPredictor` fills
:class:`planners.path.prediction.TrajectoryPredictor` with the most probable mode's mean.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from planners.path.prediction import ConstantVelocityPredictor, PredictionContext

__all__ = [
    "AUTOBOTS_KIND",
    "AutobotsConfig",
    "AutobotsModel",
    "AutobotsOutput",
    "AutobotsPredictor",
    "LossWeights",
    "agent_inputs",
    "autobots_loss",
    "bivariate_nll",
    "min_ade_fde",
    "scene_inputs",
    "to_ego_frame",
    "to_world",
]

AUTOBOTS_KIND = "autobots"
"""The checkpoint ``kind`` of AutoBots weights."""


_RHO_MAX = 0.9  # |rho| bound: keeps 1 - rho^2 away from 0
_FEATURES = 6  # x, y, vx, vy (scaled), valid, is_ego


@dataclass(frozen=True)
class AutobotsConfig:
    """Sizes and input scaling of :class:`AutobotsModel` (stored in, and checked against, its
    checkpoint).

    Attributes:
        version: bumped when the model's inputs or layers change (old checkpoints then fail
            to load with an error naming this field).
        history_len: ``H``, observed decisions per agent (last = now).
        horizon_steps: ``T``, predicted steps.
        dt_s: s between history rows and between predicted steps.
        d_model: width of every token.
        num_heads: attention heads.
        ff_dim: hidden width of the feed-forward layers.
        enc_layers: encoder blocks (temporal then social attention each).
        dec_layers: decoder blocks (causal self-attention then cross-attention each).
        num_modes: ``K``, predicted modes per agent.
        dropout: dropout of the attention and feed-forward layers.
        position_scale_m: positions are divided by this before the embedding and the
            predicted offsets multiplied by it.
        velocity_scale_mps: velocities are divided by this before the embedding.
        min_sigma_m: lower bound of the predicted standard deviations.
    """

    version: int = 1
    history_len: int = 8
    horizon_steps: int = 12
    dt_s: float = 0.25
    d_model: int = 64
    num_heads: int = 4
    ff_dim: int = 128
    enc_layers: int = 1
    dec_layers: int = 1
    num_modes: int = 1
    dropout: float = 0.0
    position_scale_m: float = 10.0
    velocity_scale_mps: float = 5.0
    min_sigma_m: float = 0.02

    def __post_init__(self) -> None:
        if min(self.history_len, self.horizon_steps, self.num_modes, self.enc_layers,
               self.dec_layers) < 1:  # fmt: skip
            raise ValueError("history_len, horizon_steps, num_modes and layer counts must be >= 1")
        if self.d_model % self.num_heads:
            raise ValueError(
                f"d_model {self.d_model} must be divisible by num_heads {self.num_heads}"
            )


@dataclass(frozen=True)
class AutobotsOutput:
    """The model's per-agent mixture of per-step bivariate Gaussians (ego frame, m).

    Attributes:
        mu: ``[B, A, K, T, 2]`` m, means (absolute positions in the ego frame).
        sigma: ``[B, A, K, T, 2]`` m, standard deviations (> 0).
        rho: ``[B, A, K, T]``, correlations in (-0.9, 0.9).
        log_probs: ``[B, A, K]``, log mode probabilities (log-softmax over ``K``).
    """

    mu: torch.Tensor
    sigma: torch.Tensor
    rho: torch.Tensor
    log_probs: torch.Tensor


def _safe_key_mask(valid: torch.Tensor) -> torch.Tensor:
    """Attention mask ``[R, 1, 1, L]`` (True = attend) of the keys ``valid [R, L]``; a row
    without any valid key attends to all keys (its output is unused, and an all-masked row
    would give NaN)."""
    empty = ~valid.any(dim=-1, keepdim=True)
    return (valid | empty)[:, None, None, :]


class _Attention(nn.Module):
    """Multi-head attention written out: on this project's CPUs torch's fused softmax and
    ``scaled_dot_product_attention`` cost ~170 us on a ``[36, 12, 12]`` score tensor, the
    same steps written out (mask, shift by the maximum, ``exp``, normalise) a fraction."""

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.scale = 1.0 / math.sqrt(d // heads)
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor | None
    ) -> torch.Tensor:
        """``x [R, Lq, d]`` attends to ``memory [R, Lk, d]``; ``mask`` broadcasts to
        ``[R, heads, Lq, Lk]`` (True = attend; every query keeps at least one key)."""
        r, lq, d = x.shape
        h = self.heads
        q = self.q(x).reshape(r, lq, h, d // h).transpose(1, 2)
        k, v = self.kv(memory).reshape(r, -1, 2, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
        scores = q @ k.transpose(-1, -2) * self.scale
        if mask is not None:
            scores = scores.masked_fill(~mask, -math.inf)
        w = torch.exp(scores - scores.amax(dim=-1, keepdim=True).detach())
        w = self.drop(w / w.sum(dim=-1, keepdim=True))
        return self.out((w @ v).transpose(1, 2).reshape(r, lq, d))


class _Block(nn.Module):
    """Pre-norm self-attention (optionally followed by a cross-attention) and a feed-forward
    layer, each residual."""

    def __init__(self, cfg: AutobotsConfig, cross: bool = False) -> None:
        super().__init__()
        d, h, p = cfg.d_model, cfg.num_heads, cfg.dropout
        self.norm1 = nn.LayerNorm(d)
        self.attn = _Attention(d, h, p)
        self.cross = _Attention(d, h, p) if cross else None
        self.norm_c = nn.LayerNorm(d) if cross else None
        self.norm2 = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, cfg.ff_dim), nn.ReLU(), nn.Dropout(p),
                                nn.Linear(cfg.ff_dim, d))  # fmt: skip
        self.drop = nn.Dropout(p)

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
        memory_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        y = self.norm1(x)
        x = x + self.drop(self.attn(y, y, mask))
        if self.cross is not None and self.norm_c is not None and memory is not None:
            x = x + self.drop(self.cross(self.norm_c(x), memory, memory_mask))
        return x + self.drop(self.ff(self.norm2(x)))


class AutobotsModel(nn.Module):
    """The AutoBots network (see the module docstring).

    ``forward(features [B, A, H, 6], valid [B, A, H] bool, anchor [B, A, T, 2] m, select)``:
    :func:`agent_inputs`'s features, validity and constant-velocity anchor paths (the
    means are learned offsets from them, so an untrained head starts near constant
    velocity) and, optionally, the agents to decode (``[B, A]`` bool); returns
    :class:`AutobotsOutput`.
    Agents are a set: permuting them permutes the outputs.
    """

    def __init__(self, config: AutobotsConfig | None = None) -> None:
        super().__init__()
        cfg = self.config = config or AutobotsConfig()
        d = cfg.d_model
        self.embed = nn.Sequential(nn.Linear(_FEATURES, d), nn.ReLU(), nn.Linear(d, d))
        self.time_embed = nn.Parameter(0.02 * torch.randn(cfg.history_len, d))
        self.temporal = nn.ModuleList(_Block(cfg) for _ in range(cfg.enc_layers))
        self.social = nn.ModuleList(_Block(cfg) for _ in range(cfg.enc_layers))
        self.queries = nn.Parameter(0.02 * torch.randn(cfg.num_modes, cfg.horizon_steps, d))
        self.decoder = nn.ModuleList(_Block(cfg, cross=True) for _ in range(cfg.dec_layers))
        self.out_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 5)
        with torch.no_grad():  # start near the anchor (constant velocity), sigma ~0.7 m
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
        self.mode_queries = nn.Parameter(0.02 * torch.randn(cfg.num_modes, d))
        self.mode_attn = _Attention(d, cfg.num_heads, 0.0)
        self.mode_head = nn.Linear(d, 1)
        causal = torch.tril(torch.ones(cfg.horizon_steps, cfg.horizon_steps, dtype=torch.bool))
        self.register_buffer("causal_mask", causal, persistent=False)

    def encode(self, features: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``[B, A, H, d]`` encoded history of every agent and step."""
        b, a, h, _ = features.shape
        d = self.config.d_model
        x = self.embed(features) + self.time_embed[-h:]
        t_mask = _safe_key_mask(valid.reshape(b * a, h))
        s_mask = _safe_key_mask(valid.permute(0, 2, 1).reshape(b * h, a))
        for temporal, social in zip(self.temporal, self.social, strict=True):
            x = temporal(x.reshape(b * a, h, d), mask=t_mask).reshape(b, a, h, d)
            x = x.permute(0, 2, 1, 3).reshape(b * h, a, d)
            x = social(x, mask=s_mask).reshape(b, h, a, d).permute(0, 2, 1, 3)
        return x

    def decode(
        self,
        memory: torch.Tensor,
        valid: torch.Tensor,
        anchor: torch.Tensor,
        select: torch.Tensor | None = None,
    ) -> AutobotsOutput:
        """The mixture from the encoded history ``memory [B, A, H, d]``; the means are
        offsets from ``anchor [B, A, T, 2]`` m.

        Only the agents of ``select [B, A]`` (default: all) are decoded; the others get
        placeholder outputs (``mu`` = their anchor, ``sigma`` = 1 m, ``rho`` = 0, uniform
        modes), which saves the decoder's work for the ego and absent agents.
        """
        cfg = self.config
        b, a, _, d = memory.shape
        k, t = cfg.num_modes, cfg.horizon_steps
        rows = torch.ones(b, a, dtype=torch.bool) if select is None else select
        mem = memory[rows]  # [R, H, d]
        r = mem.shape[0]
        mem_mask = _safe_key_mask(valid[rows])
        mem_k = mem.repeat_interleave(k, dim=0)  # [R K, H, d]
        mask_k = mem_mask.repeat_interleave(k, dim=0)
        x = self.queries.repeat(r, 1, 1)  # [R K, T, d], mode-major within each agent
        for block in self.decoder:
            x = block(x, mask=self.causal_mask, memory=mem_k, memory_mask=mask_k)
        raw = self.head(self.out_norm(x)).reshape(r, k, t, 5)
        m = self.mode_attn(self.mode_queries.expand(r, k, d), mem, mem_mask)
        logits = self.mode_head(m).reshape(r, k)
        mu = anchor[:, :, None].expand(b, a, k, t, 2).clone()
        mu[rows] = mu[rows] + cfg.position_scale_m * raw[..., 0:2]
        sigma = torch.ones(b, a, k, t, 2)
        sigma[rows] = F.softplus(raw[..., 2:4]) + cfg.min_sigma_m
        rho = torch.zeros(b, a, k, t)
        rho[rows] = _RHO_MAX * torch.tanh(raw[..., 4])
        log_probs = torch.full((b, a, k), -math.log(k))
        log_probs[rows] = F.log_softmax(logits, dim=-1)
        return AutobotsOutput(mu, sigma, rho, log_probs)

    def forward(
        self,
        features: torch.Tensor,
        valid: torch.Tensor,
        anchor: torch.Tensor,
        select: torch.Tensor | None = None,
    ) -> AutobotsOutput:
        return self.decode(self.encode(features, valid), valid, anchor, select)


def agent_inputs(
    rel: np.ndarray | torch.Tensor,
    valid: np.ndarray | torch.Tensor,
    is_ego: np.ndarray | torch.Tensor,
    config: AutobotsConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The model's inputs from ego-frame histories.

    Args:
        rel: ``[B, A, H, 2]`` m, positions in the ego's frame now (any value where invalid).
        valid: ``[B, A, H]`` bool.
        is_ego: ``[B, A]`` bool, which agent is the ego.
        config: the scaling and the horizon.
    Returns:
        ``(features [B, A, H, 6], valid [B, A, H] bool, anchor [B, A, T, 2] m)``: scaled
        position, velocity (finite difference of consecutive valid samples, else 0), the
        valid and is-ego flags; ``anchor`` is each agent's constant-velocity path from its
        last valid sample (velocity of its two latest valid samples, as
        :func:`planners.path.prediction.velocity_from_history`; zero with fewer), which the
        model's means are offsets from.
    """
    rel_t = torch.as_tensor(rel, dtype=torch.float32)
    valid_t = torch.as_tensor(valid, dtype=torch.bool)
    ego_t = torch.as_tensor(is_ego, dtype=torch.bool)
    rel_t = torch.where(valid_t[..., None], rel_t, torch.zeros(()))
    vel = torch.zeros_like(rel_t)
    both = valid_t[..., 1:] & valid_t[..., :-1]
    vel[..., 1:, :] = torch.where(
        both[..., None], (rel_t[..., 1:, :] - rel_t[..., :-1, :]) / config.dt_s, torch.zeros(())
    )
    h = rel_t.shape[-2]
    flags = torch.stack([valid_t.float(), ego_t[..., None].expand_as(valid_t).float()], dim=-1)
    features = torch.cat(
        [rel_t / config.position_scale_m, vel / config.velocity_scale_mps, flags], dim=-1
    )
    steps = torch.arange(h)
    last = torch.where(valid_t, steps, -1).amax(dim=-1)  # [B, A]
    before = torch.where(valid_t & (steps < last[..., None]), steps, -1).amax(dim=-1)

    def at(index: torch.Tensor) -> torch.Tensor:
        i = index.clamp(min=0)[..., None, None].expand(*index.shape, 1, 2)
        return torch.gather(rel_t, -2, i).squeeze(-2)

    p_last = at(last)
    known = (before >= 0)[..., None]
    gap = (last - before).clamp(min=1)[..., None] * config.dt_s
    velocity = torch.where(known, (p_last - at(before)) / gap, torch.zeros(()))
    ahead = (h - 1 - last.clamp(min=0))[..., None] + torch.arange(1, config.horizon_steps + 1)
    anchor = p_last[..., None, :] + velocity[..., None, :] * (config.dt_s * ahead[..., None])
    return features, valid_t, anchor


# -- loss ------------------------------------------------------------------------------------


def bivariate_nll(
    mu: torch.Tensor, sigma: torch.Tensor, rho: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """``-log N(target; mu, Sigma)`` of bivariate Gaussians (nats), broadcast over leading dims.

    Args:
        mu, target: ``[..., 2]`` m; sigma ``[..., 2]`` m (> 0); rho ``[...]`` in (-1, 1).
    Returns:
        ``[...]``: ``log(2 pi sx sy sqrt(1 - rho^2)) + z / (2 (1 - rho^2))`` with
        ``z = dx^2/sx^2 + dy^2/sy^2 - 2 rho dx dy / (sx sy)``.
    """
    dx = (target[..., 0] - mu[..., 0]) / sigma[..., 0]
    dy = (target[..., 1] - mu[..., 1]) / sigma[..., 1]
    one_m = 1.0 - rho**2
    z = dx**2 + dy**2 - 2.0 * rho * dx * dy
    return (math.log(2.0 * math.pi) + torch.log(sigma[..., 0]) + torch.log(sigma[..., 1])
            + 0.5 * torch.log(one_m) + z / (2.0 * one_m))  # fmt: skip


def min_ade_fde(mu: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ADE and FDE (m) of the mode with the smallest ADE + FDE (AutoBots' auxiliary loss).

    Args:
        mu: ``[..., K, T, 2]`` m, the modes' mean paths; target ``[..., T, 2]`` m.
    Returns:
        ``(ade [...], fde [...])`` m of the best mode.
    """
    err = torch.linalg.vector_norm(mu - target[..., None, :, :], dim=-1)  # [..., K, T]
    ade, fde = err.mean(dim=-1), err[..., -1]
    best = (ade + fde).argmin(dim=-1, keepdim=True)
    return ade.gather(-1, best).squeeze(-1), fde.gather(-1, best).squeeze(-1)


@dataclass(frozen=True)
class LossWeights:
    """Weights of :func:`autobots_loss`'s terms (REFERENCE.md 5: ADE + FDE x 100)."""

    kl: float = 1.0
    entropy: float = 0.01
    ade_fde: float = 100.0


def autobots_loss(
    out: AutobotsOutput,
    target: torch.Tensor,
    mask: torch.Tensor,
    weights: LossWeights | None = None,
) -> dict[str, torch.Tensor]:
    """The AutoBots loss over the agents with a target.

    ``total = NLL + kl * KL(post || pi) - entropy * H(pi) + ade_fde * (minADE + minFDE)``,
    means over the masked agents: ``NLL = -sum_k post_k sum_t log N(y_t | mode k)`` with the
    mode posterior ``post_k ∝ pi_k prod_t N(y_t | mode k)`` held constant (no gradient), as
    in the authors' code; ``H(pi)`` is the entropy of the predicted mode probabilities (its
    small bonus keeps modes from dying early).

    Args:
        out: the model's output.
        target: ``[B, A, T, 2]`` m, true future positions in the ego frame.
        mask: ``[B, A]`` bool, the agents that count (at least one must be True).
    Returns:
        ``{"total", "nll", "kl", "entropy", "ade", "fde"}``, scalars.
    """
    w = weights or LossWeights()
    m = mask.float()
    n = m.sum().clamp(min=1.0)
    step_nll = bivariate_nll(out.mu, out.sigma, out.rho, target[:, :, None])  # [B, A, K, T]
    log_lik = -step_nll.sum(dim=-1)  # [B, A, K]
    post = torch.softmax(log_lik.detach() + out.log_probs.detach(), dim=-1)
    nll = (post * -log_lik).sum(dim=-1)
    kl = (post * (torch.log(post.clamp(min=1e-12)) - out.log_probs)).sum(dim=-1)
    entropy = -(out.log_probs.exp() * out.log_probs).sum(dim=-1)
    ade, fde = min_ade_fde(out.mu, target)

    def mean(v: torch.Tensor) -> torch.Tensor:
        return (v * m).sum() / n

    parts = {"nll": mean(nll), "kl": mean(kl), "entropy": mean(entropy), "ade": mean(ade),
             "fde": mean(fde)}  # fmt: skip
    parts["total"] = (parts["nll"] + w.kl * parts["kl"] - w.entropy * parts["entropy"]
                      + w.ade_fde * (parts["ade"] + parts["fde"]))  # fmt: skip
    return parts


# -- the predictor --------------------------------------------------------------------------


def to_ego_frame(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``points [..., 2]`` m in the frame of ``origin [..., 3]`` (x m, y m, yaw rad)."""
    c, s = np.cos(origin[..., 2]), np.sin(origin[..., 2])
    dx = points[..., 0] - origin[..., 0]
    dy = points[..., 1] - origin[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def to_world(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_ego_frame`."""
    c, s = np.cos(origin[..., 2]), np.sin(origin[..., 2])
    x, y = points[..., 0], points[..., 1]
    return np.stack([origin[..., 0] + c * x - s * y, origin[..., 1] + s * x + c * y], axis=-1)


def scene_inputs(
    history: np.ndarray,
    history_visible: np.ndarray,
    ego_history: np.ndarray,
    ego_yaw: float,
    history_len: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One decision's agents (the ego first, then the ``N`` exo agents) in the ego's frame.

    Args:
        history: ``[H', N, 2]`` m world; history_visible ``[H', N]``; ego_history ``[He, 2]``
            m world (last = now); ego_yaw rad; history_len ``H`` rows kept (the last ones;
            missing older rows are invalid).
    Returns:
        ``(rel [1 + N, H, 2] m, valid [1 + N, H], is_ego [1 + N], origin [3])``.
    """
    history = np.asarray(history, dtype=np.float64)
    vis = np.asarray(history_visible, dtype=bool)
    ego_history = np.asarray(ego_history, dtype=np.float64).reshape(-1, 2)
    n = vis.shape[1]
    pos = np.zeros((history_len, 1 + n, 2))
    valid = np.zeros((history_len, 1 + n), bool)
    he, hx = min(len(ego_history), history_len), min(len(history), history_len)
    pos[history_len - he :, 0] = ego_history[-he:]
    valid[history_len - he :, 0] = True
    pos[history_len - hx :, 1:] = history[-hx:]
    valid[history_len - hx :, 1:] = vis[-hx:]
    origin = np.array([ego_history[-1, 0], ego_history[-1, 1], ego_yaw])
    rel = to_ego_frame(pos, origin).transpose(1, 0, 2)
    is_ego = np.zeros(1 + n, bool)
    is_ego[0] = True
    return rel, valid.T.copy(), is_ego, origin


class AutobotsPredictor:
    """:class:`planners.path.prediction.TrajectoryPredictor` by AutoBots: each visible agent's most
    probable mode's mean path, in world metres.

    Without a :class:`PredictionContext`, and for agents with fewer than two valid history
    samples, it predicts constant velocity (what the caller estimated); invisible agents
    get NaN.

    A single decision's call runs the model traced and frozen (``torch.jit``), one trace per
    input shape and number of decoded agents, built on first use: on the project's CPUs
    that halves the model's time (its tensors are tiny, so the Python and dispatch overhead
    of ~150 eager operations is most of it). The weights must not change afterwards.

    Args:
        model: trained weights (put in evaluation mode here).
        traced: use the traced model for single decisions (the batched calls stay eager).
    """

    def __init__(self, model: AutobotsModel, traced: bool = True) -> None:
        self.model = model.eval()
        self.config = model.config
        self.traced = traced
        self._cv = ConstantVelocityPredictor()
        self._traces: dict[tuple[int, ...], Any] = {}

    def predict(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        visible: np.ndarray,
        horizon_steps: int,
        dt_s: float,
        *,
        context: PredictionContext | None = None,
    ) -> np.ndarray:
        """See :meth:`planners.path.prediction.TrajectoryPredictor.predict`: ``[N, T, 2]`` m.

        Raises:
            ValueError: ``dt_s`` is not the model's step or ``horizon_steps`` exceeds its
                horizon.
        """
        cfg = self.config
        if not math.isclose(dt_s, cfg.dt_s) or horizon_steps > cfg.horizon_steps:
            raise ValueError(f"AutoBots predicts {cfg.horizon_steps} steps of {cfg.dt_s} s, "
                             f"asked for {horizon_steps} of {dt_s} s")  # fmt: skip
        paths = self._cv.predict(positions, velocities, visible, horizon_steps, dt_s)
        if context is None:
            return paths
        visible = np.asarray(visible, dtype=bool).reshape(-1)
        rel, valid, is_ego, origin = scene_inputs(
            context.history, context.history_visible, context.ego_history, context.ego_yaw,
            cfg.history_len,
        )  # fmt: skip
        use = visible & (valid[1:].sum(axis=1) >= 2)
        if not use.any():
            return paths
        select = np.concatenate([[False], use])[None]
        mean = self.predict_batch(rel[None], valid[None], is_ego[None], select)
        mean = mean[0, 1:, :horizon_steps]
        world = to_world(mean, origin)
        paths[use] = world[use]
        return paths

    def predict_batch(
        self,
        rel: np.ndarray,
        valid: np.ndarray,
        is_ego: np.ndarray,
        select: np.ndarray | None = None,
    ) -> np.ndarray:
        """``[B, A, T, 2]`` m ego frame: the most probable mode's mean of every agent.

        Args:
            rel: ``[B, A, H, 2]`` m ego frame; valid ``[B, A, H]``; is_ego ``[B, A]``.
            select: ``[B, A]`` bool, the agents to decode (default: the non-ego agents with
                two valid samples); the others keep their constant-velocity anchor.
        """
        features, valid_t, anchor = agent_inputs(rel, valid, is_ego, self.config)
        if select is None:
            select = ~np.asarray(is_ego, bool) & (np.asarray(valid).sum(axis=-1) >= 2)
        sel = torch.as_tensor(select)
        with torch.inference_mode():
            if self.traced and features.shape[0] == 1:
                mu, log_probs = self._trace(features, valid_t, anchor, sel)(
                    features, valid_t, anchor, sel
                )
            else:
                out = self.model(features, valid_t, anchor, sel)
                mu, log_probs = out.mu, out.log_probs
            best = log_probs.argmax(dim=-1)  # [B, A]
            idx = best[..., None, None, None].expand(*best.shape, 1, *mu.shape[-2:])
            mean = mu.gather(2, idx).squeeze(2)
        return mean.numpy().astype(np.float64)

    def _trace(self, *inputs: torch.Tensor) -> Any:
        """The frozen trace of the model for inputs of this shape and selection count."""
        key = (*inputs[0].shape, int(inputs[3].sum()))
        found = self._traces.get(key)
        if found is None:
            with warnings.catch_warnings():  # shapes are constant per trace: keyed above
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                # torch 2.13 deprecates torch.jit (trace, trace_method, freeze) in favour of
                # torch.compile / torch.export; the frozen trace is the predictor's measured
                # fast path on the CPU (docs/deployment.md), kept until a replacement is timed.
                warnings.filterwarnings("ignore", r"`torch\.jit\.\w+` is deprecated",
                                        DeprecationWarning)
                found = torch.jit.freeze(
                    torch.jit.trace(_MeanAndModes(self.model).eval(), inputs, check_trace=False)
                )
            self._traces[key] = found
        return found


class _MeanAndModes(nn.Module):
    """The model's ``(mu, log_probs)`` as a tuple (what ``torch.jit.trace`` can return)."""

    def __init__(self, model: AutobotsModel) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        features: torch.Tensor,
        valid: torch.Tensor,
        anchor: torch.Tensor,
        select: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.model(features, valid, anchor, select)
        return out.mu, out.log_probs
