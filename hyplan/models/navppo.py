"""NavPPO: the recurrent actor-critic network of HyPlan (paper Sect. III-B, Fig. 2).

Inputs per decision step: the intention image ``I_t`` (84x84x3, uint8 HWC under the
``"intention_image"`` key) and ``x_in = (r_{t-1}, one-hot acc_{t-1}, v_t)`` in R^5, built
from the env keys ``"prev_reward"``, ``"prev_acc"`` and ``"ego"``. The image goes through
three convolutions, each followed by a normalisation and ReLU, and a fully connected layer
with layer norm; the result is concatenated with ``x_in`` and fed to an LSTM of 128 units
whose state ``s_{t-1} = (h, c)`` is carried through the env by a tensordict primer. The
LSTM output branches into an actor head (3 logits) and a critic head (1 value).

An MC-dropout layer sits in front of the heads (paper Sect. III-C). It is controlled by its
own flag, not by ``module.train()`` / ``module.eval()``: it is off while NavPPO trains and
is switched on at calibration and deployment, where ``F`` stochastic passes give the mean
and variance of ``V(b)``. The trunk (CNN + LSTM) before the first dropout layer is
deterministic, so the ``F`` passes run the trunk once and repeat only what follows the
dropout, the critic's one linear layer: ``F`` masks per node, stacked, in one batched
matmul (exact, not an approximation: :meth:`NavPPO.mc_passes_reference` runs the whole
network ``F`` times and a test holds the two equal). The reference used p = 0.5 in the
critic head only; here ``p`` and the heads it applies to are configuration.

The planner's masks come from a ``torch.Generator`` the caller owns (HyPlan's agent seeds
one per episode, so its episodes do not depend on episode order, worker count or
resumes); :func:`dropout_masks` draws them. Without one, torch's global generator is used.

Two ways in:

* TensorDict modules (``make_navppo``) for the TorchRL collector, GAE and the losses;
* :meth:`NavPPO.evaluate_nodes`, plain tensors in and out, for the planner's bound
  callbacks: all new belief nodes of an expansion, each with its own image and LSTM state,
  in one forward pass (DESIGN.md, "Networks").
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torch.nn import functional as F
from torchrl.data import Categorical
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.modules import (
    ActorValueOperator,
    LSTMModule,
    ProbabilisticActor,
    SafeProbabilisticTensorDictSequential,
)

from envs.actions import NUM_ACTIONS
from envs.config import DEFAULT_CONFIG
from envs.state import Ego

# TensorDict keys read from the env / perception pipeline.
IMAGE_KEY = "intention_image"  # uint8 [..., 84, 84, 3] HWC
PREV_REWARD_KEY = "prev_reward"  # float32 [..., 1]
PREV_ACC_KEY = "prev_acc"  # int64 [...], an envs.actions.Action
EGO_KEY = "ego"  # float32 [..., len(Ego)]
ACTION_KEY = "acc"  # int64 [...], the speed action
# Keys written by the network.
X_IN_KEY = "x_in"  # float32 [..., 5], raw units
EMBED_KEY = "navppo_embed"  # float32 [..., fc_size + 5], LSTM input
LSTM_OUT_KEY = "navppo_features"  # float32 [..., lstm_hidden], h_t
LOGITS_KEY = "logits"  # float32 [..., 3]
VALUE_KEY = "state_value"  # float32 [..., 1]
LOG_PROB_KEY = "acc_log_prob"  # float32 [...], log pi(acc | .) at collection time
# The LSTM state (h, c); "next" copies are the state after the step (TorchRL convention).
HIDDEN_KEY = "recurrent_state_h"  # float32 [..., 1, lstm_hidden]
CELL_KEY = "recurrent_state_c"  # float32 [..., 1, lstm_hidden]

_HEADS = ("actor", "critic")


@dataclass(frozen=True)
class NavPPOConfig:
    """All sizes of the NavPPO network (paper Fig. 2; REFERENCE.md sections 4 and 7).

    Args:
        image_size: side of the square intention image, pixels.
        image_channels: channels of the intention image (RGB).
        conv_channels, conv_kernels, conv_strides: the three convolutions; the first two
            are the reference's (16 8x8/4, 32 4x4/2), the third is the paper's third layer.
        norm_groups: groups of the GroupNorm after each convolution; 1 normalises over
            (C, H, W), i.e. a layer norm with per-channel affine parameters.
        fc_size: width of the fully connected image embedding (with layer norm).
        lstm_hidden: LSTM units.
        mc_dropout_p: MC-dropout probability in front of the heads.
        mc_dropout_heads: which heads have MC dropout, a subset of ("actor", "critic").
        mc_passes: default number ``F`` of stochastic passes.
        speed_scale_mps: the speed in ``x_in`` is divided by this before the LSTM.
        reward_scale: the previous reward in ``x_in`` is divided by this before the LSTM.
    """

    image_size: int = 84
    image_channels: int = 3
    conv_channels: tuple[int, ...] = (16, 32, 32)
    conv_kernels: tuple[int, ...] = (8, 4, 3)
    conv_strides: tuple[int, ...] = (4, 2, 1)
    norm_groups: int = 1
    fc_size: int = 256
    lstm_hidden: int = 128
    mc_dropout_p: float = 0.5
    mc_dropout_heads: tuple[str, ...] = ("critic",)
    mc_passes: int = 10
    speed_scale_mps: float = DEFAULT_CONFIG.ego.max_speed_mps
    reward_scale: float = 1.0

    def __post_init__(self) -> None:
        n = len(self.conv_channels)
        if not (len(self.conv_kernels) == len(self.conv_strides) == n) or n == 0:
            raise ValueError("conv_channels, conv_kernels and conv_strides need equal length")
        if any(c % self.norm_groups for c in self.conv_channels):
            raise ValueError(f"norm_groups={self.norm_groups} must divide every conv width")
        if not 0.0 <= self.mc_dropout_p < 1.0:
            raise ValueError(f"mc_dropout_p must be in [0, 1), got {self.mc_dropout_p}")
        unknown = set(self.mc_dropout_heads) - set(_HEADS)
        if unknown:
            raise ValueError(f"unknown mc_dropout_heads {sorted(unknown)}; use {_HEADS}")
        if self.mc_passes < 1:
            raise ValueError("mc_passes must be >= 1")
        if self.conv_out_hw < 1:
            raise ValueError("the convolutions leave no pixels of the image")
        if self.speed_scale_mps <= 0 or self.reward_scale <= 0:
            raise ValueError("speed_scale_mps and reward_scale must be positive")

    @property
    def num_actions(self) -> int:
        """Logits of the actor head: one per ``envs.actions.Action``."""
        return NUM_ACTIONS

    @property
    def x_in_size(self) -> int:
        """``x_in = (r_{t-1}, one-hot acc_{t-1}, v_t)``: 1 + 3 + 1 = 5."""
        return 2 + NUM_ACTIONS

    @property
    def conv_out_hw(self) -> int:
        """Side of the last feature map (7 for the defaults: 84 -> 20 -> 9 -> 7)."""
        hw = self.image_size
        for k, s in zip(self.conv_kernels, self.conv_strides):
            hw = (hw - k) // s + 1
        return hw

    @property
    def embed_size(self) -> int:
        """LSTM input: the image embedding concatenated with ``x_in``."""
        return self.fc_size + self.x_in_size

    def dropout_p(self, head: str) -> float:
        """MC-dropout probability of ``head`` ("actor" or "critic"); 0 where it has none."""
        return self.mc_dropout_p if head in self.mc_dropout_heads else 0.0


def build_x_in(
    prev_reward: torch.Tensor, prev_acc: torch.Tensor, speed_mps: torch.Tensor
) -> torch.Tensor:
    """The non-visual input ``x_in = (r_{t-1}, one-hot acc_{t-1}, v_t)`` in raw units.

    Args:
        prev_reward: ``[..., 1]`` or ``[...]`` previous reward.
        prev_acc: ``[...]`` int64 previous action (an ``envs.actions.Action``).
        speed_mps: ``[..., 1]`` or ``[...]`` current ego speed, m/s.

    Returns:
        ``[..., 5]`` float32. The planner builds its node inputs with this same function,
        so the env path and the planner path cannot disagree on the layout.
    """
    batch = prev_acc.shape
    r = prev_reward.reshape(*batch, 1).to(torch.float32)
    v = speed_mps.reshape(*batch, 1).to(torch.float32)
    onehot = F.one_hot(prev_acc.long(), NUM_ACTIONS).to(torch.float32)
    return torch.cat([r, onehot, v], dim=-1)


class _XIn(nn.Module):
    """TensorDict adapter: (prev_reward, prev_acc, ego) -> x_in ``[..., 5]``."""

    def forward(
        self, prev_reward: torch.Tensor, prev_acc: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        return build_x_in(prev_reward, prev_acc, ego[..., Ego.SPEED])


class IntentionEncoder(nn.Module):
    """CNN + FC image embedding concatenated with the scaled ``x_in``.

    ``forward(image [..., H, W, 3] uint8, x_in [..., 5]) -> [..., fc_size + 5]``; any
    number of leading batch dims (e.g. ``[B, T]`` in the loss).
    """

    def __init__(self, config: NavPPOConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = config.image_channels
        for c, k, s in zip(config.conv_channels, config.conv_kernels, config.conv_strides):
            layers += [nn.Conv2d(c_in, c, k, s), nn.GroupNorm(config.norm_groups, c), nn.ReLU()]
            c_in = c
        self.cnn = nn.Sequential(*layers)
        flat = c_in * config.conv_out_hw**2
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(flat, config.fc_size), nn.LayerNorm(config.fc_size), nn.ReLU()
        )
        # Bring reward and speed to O(1) so that they do not saturate the LSTM gates.
        scale = torch.ones(config.x_in_size)
        scale[0] = 1.0 / config.reward_scale
        scale[-1] = 1.0 / config.speed_scale_mps
        self.register_buffer("x_scale", scale)
        self.image_shape = (config.image_size, config.image_size, config.image_channels)

    def forward(self, image: torch.Tensor, x_in: torch.Tensor) -> torch.Tensor:
        if image.dtype != torch.uint8:
            # A float image would silently be off by a factor 255: refuse it.
            raise TypeError(f"intention image must be uint8 HWC, got {image.dtype}")
        if tuple(image.shape[-3:]) != self.image_shape:
            raise ValueError(
                f"intention image must be [..., {self.image_shape}], got {tuple(image.shape)}"
            )
        batch = image.shape[:-3]
        x = image.reshape(-1, *self.image_shape).permute(0, 3, 1, 2).float().div_(255.0)
        feats = self.fc(self.cnn(x)).reshape(*batch, -1)
        return torch.cat([feats, x_in * self.x_scale], dim=-1)


class MCDropout(nn.Module):
    """Dropout with its own switch, independent of ``train()`` / ``eval()``.

    NavPPO trains with MC dropout off (paper Sect. III-B) yet must keep it on in
    evaluation mode at deployment, so ``nn.Dropout``'s coupling to ``module.training``
    is the wrong control; ``active`` is set by :meth:`NavPPO.set_mc_dropout`.
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = float(p)
        self.active = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.active or self.p == 0.0:
            return x
        return F.dropout(x, self.p, training=True)

    def draws(self, passes: int) -> bool:
        """Whether ``passes`` passes through this layer differ (on, ``p > 0``, ``F > 1``)."""
        return self.active and self.p > 0.0 and passes > 1

    def extra_repr(self) -> str:
        return f"p={self.p}, active={self.active}"


class Head(nn.Module):
    """MC dropout followed by one linear layer: ``[..., lstm_hidden] -> [..., out]``."""

    def __init__(self, in_features: int, out_features: int, p: float) -> None:
        super().__init__()
        self.dropout = MCDropout(p)
        self.linear = nn.Linear(in_features, out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(self.dropout(x))


_MASK_WORD_BITS = 32
_MASK_SHIFTS = torch.arange(_MASK_WORD_BITS, dtype=torch.int64)


def dropout_masks(
    n: int, passes: int, features: int, p: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``[n, passes, features]`` inverted-dropout masks drawn from ``generator``.

    Each entry is independently 0 with probability ``p`` and ``1 / (1 - p)`` otherwise, so
    ``mask * x`` is what ``F.dropout(x, p, training=True)`` returns (the same layers, rate
    and scaling, the expectation of the output is ``x``). For ``p = 1/2`` (the paper's rate)
    each entry is one bit of uniform 32-bit words, an exact Bernoulli(1/2) at a fraction of
    the cost of a uniform float per entry; other rates compare a uniform float with ``p``.
    ``generator=None`` draws from torch's global generator.

    The draws depend only on ``(n, passes, features)`` and the generator's state: masks
    drawn for several callers one after the other and concatenated are the masks each
    would draw alone (the lockstep evaluator relies on it).
    """
    if p == 0.0:
        return torch.ones(n, passes, features)
    if p == 0.5:
        words = -(-features // _MASK_WORD_BITS)
        raw = torch.randint(0, 2**_MASK_WORD_BITS, (n, passes, words, 1), generator=generator,
                            dtype=torch.int64)  # fmt: skip
        bits = ((raw >> _MASK_SHIFTS) & 1).reshape(n, passes, words * _MASK_WORD_BITS)
        return bits[..., :features].to(torch.float32).mul_(2.0)
    keep = torch.rand(n, passes, features, generator=generator) >= p
    return keep.to(torch.float32).mul_(1.0 / (1.0 - p))


def masked_linear_passes(
    feats: torch.Tensor, masks: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
) -> torch.Tensor:
    """``[n, F]`` values of a one-output linear layer (``weight [H]``, ``bias [1]``) on the
    ``F`` dropout copies ``feats [n, H] * masks [n, F, H]``, as one batched matmul:
    ``sum_h mask[n, f, h] * w[h] * feats[n, h] + b``."""
    return torch.bmm(masks, (feats * weight).unsqueeze(-1)).squeeze(-1) + bias


class NodeEvaluation(NamedTuple):
    """NavPPO's evaluation of ``n`` belief nodes (one forward pass)."""

    value_mean: torch.Tensor  # [n], mean of the F value passes
    value_var: torch.Tensor  # [n], their unbiased variance (0 when dropout is off or F = 1)
    logits: torch.Tensor  # [n, 3], the dropout-free actor logits


class NavPPO(nn.Module):
    """The NavPPO network: its TensorDict modules and the planner's batched entry point.

    Attributes:
        config: the sizes.
        x_in_module, encoder, lstm: the trunk (TensorDict modules), run in this order.
        actor_head, critic_head: ``TensorDictModule``s on the LSTM output.
        trunk: ``TensorDictSequential(x_in_module, encoder, lstm)``.
    """

    def __init__(self, config: NavPPOConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else NavPPOConfig()
        self.config = cfg
        self.x_in_module = TensorDictModule(
            _XIn(), in_keys=[PREV_REWARD_KEY, PREV_ACC_KEY, EGO_KEY], out_keys=[X_IN_KEY]
        )
        self.encoder = TensorDictModule(
            IntentionEncoder(cfg), in_keys=[IMAGE_KEY, X_IN_KEY], out_keys=[EMBED_KEY]
        )
        self.lstm = LSTMModule(
            input_size=cfg.embed_size,
            hidden_size=cfg.lstm_hidden,
            in_keys=[EMBED_KEY, HIDDEN_KEY, CELL_KEY, "is_init"],
            out_keys=[LSTM_OUT_KEY, ("next", HIDDEN_KEY), ("next", CELL_KEY)],
        )
        self.actor_head = TensorDictModule(
            Head(cfg.lstm_hidden, cfg.num_actions, cfg.dropout_p("actor")),
            in_keys=[LSTM_OUT_KEY],
            out_keys=[LOGITS_KEY],
        )
        self.critic_head = TensorDictModule(
            Head(cfg.lstm_hidden, 1, cfg.dropout_p("critic")),
            in_keys=[LSTM_OUT_KEY],
            out_keys=[VALUE_KEY],
        )
        self.trunk = TensorDictSequential(self.x_in_module, self.encoder, self.lstm)

    # -- MC dropout -------------------------------------------------------------------

    def mc_dropout_layers(self) -> list[MCDropout]:
        """The MC-dropout layers of the heads."""
        return [m for m in self.modules() if isinstance(m, MCDropout)]

    @property
    def mc_dropout_active(self) -> bool:
        """True when any MC-dropout layer is switched on."""
        return any(m.active for m in self.mc_dropout_layers())

    def set_mc_dropout(self, active: bool) -> None:
        """Switch the MC-dropout layers on (calibration, deployment) or off (training)."""
        for m in self.mc_dropout_layers():
            m.active = bool(active)

    @contextlib.contextmanager
    def mc_dropout(self, active: bool = True) -> Iterator[None]:
        """Context manager: MC dropout set to ``active`` inside, restored afterwards."""
        before = [m.active for m in self.mc_dropout_layers()]
        self.set_mc_dropout(active)
        try:
            yield
        finally:
            for m, a in zip(self.mc_dropout_layers(), before):
                m.active = a

    def mc_dropout_values(
        self, td: TensorDictBase, passes: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """``F`` values of the critic, the trunk run once and the head's ``F`` passes batched
        (:meth:`critic_passes`; the masks from ``generator``).

        Args:
            td: a single-step tensordict of batch ``[B]`` (or ``[]``) with the trunk's
                inputs (image, prev_reward, prev_acc, ego, LSTM state, is_init). It is not
                modified.
            passes: ``F``; ``config.mc_passes`` by default.

        Returns:
            ``[*B, F]`` values. Identical across ``F`` when MC dropout is off.
        """
        f = self.config.mc_passes if passes is None else int(passes)
        out = self.trunk(td.select(*self.trunk.in_keys, strict=False).copy())
        feats = out.get(LSTM_OUT_KEY)  # [*B, H]
        flat = feats.reshape(-1, feats.shape[-1])
        return self.critic_passes(flat, f, generator).reshape(*feats.shape[:-1], f)

    # -- planner entry point ----------------------------------------------------------

    @torch.no_grad()
    def evaluate_nodes_with_state(
        self,
        images: torch.Tensor,
        x_in: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor],
        passes: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[NodeEvaluation, tuple[torch.Tensor, torch.Tensor]]:
        """Evaluate ``n`` belief nodes in one forward pass; also return their new LSTM state.

        Args:
            images: ``[n, 84, 84, 3]`` uint8 intention images, one per node.
            x_in: ``[n, 5]`` raw ``(r_{t-1}, one-hot acc_{t-1}, v_t)`` (see
                :func:`build_x_in`).
            hidden: ``(h [n, H], c [n, H])``, each node's LSTM state ``s_{t-1}`` (its
                parent's state; zeros at the start of an episode).
            passes: ``F`` dropout passes; ``config.mc_passes`` by default.
            generator: the source of the MC-dropout masks (:func:`dropout_masks`; one
                draw of ``[n, F, H]`` per call while MC dropout is on, none otherwise).

        Returns:
            ``(NodeEvaluation(value_mean [n], value_var [n], logits [n, 3]), (h' [n, H],
            c' [n, H]))``; ``(h', c')`` is ``s_t``, the state a child node starts from.
        """
        f = self.config.mc_passes if passes is None else int(passes)
        h, c = hidden
        emb = self.encoder.module(images, x_in)  # [n, E]
        out, (h1, c1) = self.lstm.lstm(emb.unsqueeze(1), (h.unsqueeze(0), c.unsqueeze(0)))
        return self.node_heads(out[:, 0], f, generator), (h1[0], c1[0])

    @torch.no_grad()
    def mc_passes_reference(
        self, images: torch.Tensor, x_in: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor], masks: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        """``[n, F]`` critic values of ``F`` whole forward passes, pass ``f`` with the
        critic's dropout replaced by ``masks[:, f]`` (``[n, F, H]``, as
        :func:`dropout_masks` draws them): the slow reference of :meth:`node_heads`'
        batched passes (a test holds them equal)."""
        h, c = hidden
        lin = self.critic_head.module.linear
        out = []
        for f in range(masks.shape[1]):
            emb = self.encoder.module(images, x_in)
            feats, _ = self.lstm.lstm(emb.unsqueeze(1), (h.unsqueeze(0), c.unsqueeze(0)))
            out.append(lin(feats[:, 0] * masks[:, f]).squeeze(-1))
        return torch.stack(out, -1)

    def lstm_step(
        self, emb: torch.Tensor, hidden: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One LSTM step as its four gate equations (PyTorch's i, f, g, o order): the
        same as the module's to float rounding, at a fraction of its per-call cost for a
        few rows (``emb [n, E]``, ``(h, c) [n, H]`` -> ``(h', c')``)."""
        lstm = self.lstm.lstm
        h, c = hidden
        gates = F.linear(emb, lstm.weight_ih_l0, lstm.bias_ih_l0) + F.linear(
            h, lstm.weight_hh_l0, lstm.bias_hh_l0
        )
        i, fg, g, o = gates.chunk(4, dim=-1)
        c1 = torch.sigmoid(fg) * c + torch.sigmoid(i) * torch.tanh(g)
        h1 = torch.sigmoid(o) * torch.tanh(c1)
        return h1, c1

    def mc_active(self, passes: int) -> bool:
        """Whether ``passes`` critic passes draw dropout masks (MC dropout on, p > 0, F > 1)."""
        return self.critic_head.module.dropout.draws(passes)

    def dropout_masks(self, n: int, passes: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:  # fmt: skip
        """``[n, passes, H]`` masks of the critic's dropout (:func:`dropout_masks`)."""
        drop = self.critic_head.module.dropout
        return dropout_masks(n, passes, self.config.lstm_hidden, drop.p, generator)

    def critic_passes(
        self, feats: torch.Tensor, passes: int, generator: torch.Generator | None = None,
        masks: torch.Tensor | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """``[n, F]`` critic values on the LSTM output ``feats [n, H]``: with MC dropout on,
        ``F`` passes of the head's linear layer on ``feats * mask`` as one batched matmul
        (``masks [n, F, H]``, drawn from ``generator`` unless given); otherwise the one
        dropout-free value repeated."""
        lin = self.critic_head.module.linear
        if not self.mc_active(passes):
            return lin(feats).expand(-1, passes)
        if masks is None:
            masks = self.dropout_masks(feats.shape[0], passes, generator)
        return masked_linear_passes(feats, masks, lin.weight[0], lin.bias)

    def node_heads(
        self, feats: torch.Tensor, passes: int, generator: torch.Generator | None = None,
        masks: torch.Tensor | None = None,
    ) -> NodeEvaluation:  # fmt: skip
        """The heads on the LSTM output ``feats [n, H]``: the dropout-free actor logits and
        the mean / variance of ``passes`` critic passes (:meth:`critic_passes`; one pass
        and zero variance when dropout is off)."""
        actor: Head = self.actor_head.module
        # Inverted dropout keeps the expectation, so the dropout-free pass is the mean logit.
        logits = actor.linear(feats)
        return NodeEvaluation(*self._value_stats(feats, passes, generator, masks), logits)

    def _value_stats(
        self, feats: torch.Tensor, passes: int, generator: torch.Generator | None,
        masks: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        if not self.mc_active(passes):  # the F passes are equal: one pass, zero variance
            mean = self.critic_head.module.linear(feats).squeeze(-1)
            return mean, torch.zeros_like(mean)
        values = self.critic_passes(feats, passes, generator, masks)
        return values.mean(-1), values.var(-1, correction=1)

    def frozen_evaluator(self) -> FrozenNodeEvaluator:
        """:meth:`evaluate_nodes_with_state` for fixed weights, with less overhead
        (:class:`FrozenNodeEvaluator`; the search's deployment hot path)."""
        return FrozenNodeEvaluator(self)

    def evaluate_nodes(
        self,
        images: torch.Tensor,
        x_in: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor],
        passes: int | None = None,
    ) -> NodeEvaluation:
        """Value mean ``[n]``, value variance ``[n]`` and logits ``[n, 3]`` of ``n`` nodes.

        See :meth:`evaluate_nodes_with_state` for the arguments; this drops the new state.
        """
        return self.evaluate_nodes_with_state(images, x_in, hidden, passes)[0]

    def initial_state(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero LSTM state ``(h [n, H], c [n, H])`` for ``n`` episode-start nodes."""
        z = torch.zeros(n, self.config.lstm_hidden, device=self.encoder.module.x_scale.device)
        return z, z.clone()

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer that adds the LSTM state to the env's specs (env needs ``InitTracker``)."""
        return self.lstm.make_tensordict_primer()


class NavPPOModules(NamedTuple):
    """What :func:`make_navppo` returns."""

    net: NavPPO  # owns every parameter; the planner's entry point
    actor: SafeProbabilisticTensorDictSequential  # trunk + actor head -> "acc", "acc_log_prob"
    critic: TensorDictSequential  # trunk + critic head -> "state_value"
    primer: TensorDictPrimer  # append to the env, after an InitTracker


def make_navppo(config: NavPPOConfig | None = None) -> NavPPOModules:
    """Build NavPPO and its TorchRL actor and critic (style of TorchRL's ppo ``utils``).

    The actor and the critic share the trunk through an ``ActorValueOperator``; the
    actor samples ``"acc"`` from a categorical distribution over the logits and writes
    its log-probability under ``"acc_log_prob"``. The LSTM runs step by step by default;
    wrap calls on ``[B, T]`` episodes in ``torchrl.modules.set_recurrent_mode(True)``.
    """
    net = NavPPO(config)
    policy = ProbabilisticActor(
        net.actor_head,
        in_keys=[LOGITS_KEY],
        out_keys=[ACTION_KEY],
        spec=Categorical(net.config.num_actions),
        distribution_class=CategoricalDist,
        return_log_prob=True,
        log_prob_key=LOG_PROB_KEY,
    )
    avo = ActorValueOperator(net.trunk, policy, net.critic_head)
    actor = avo.get_policy_operator()
    critic = avo.get_value_operator()
    return NavPPOModules(net, actor, critic, net.make_tensordict_primer())


class _FrozenTrunk(nn.Module):
    """Everything before the first dropout layer, for fixed weights: the image encoder, the
    LSTM step, the (dropout-free) actor logits and the dropout-free value, as one graph to
    trace. The same arithmetic as the eager modules with fewer operations: the image's 1/255
    is folded into the first convolution's weights and ``x_in``'s scale into the LSTM's
    input weights, the convolutions run channels-last on the uint8 HWC image as it comes
    (no layout copy), the fully connected layer's columns are reordered to read the last
    feature map in that layout, the LSTM's two products are one (``[emb, h]`` times
    ``[W_ih, W_hh]``) and the actor and critic layers one."""

    def __init__(self, net: NavPPO) -> None:
        super().__init__()
        enc = net.encoder.module
        convs = [m for m in enc.cnn if isinstance(m, nn.Conv2d)]
        norms = [m for m in enc.cnn if isinstance(m, nn.GroupNorm)]
        # channels-last weights, as the convolutions want them for channels-last inputs
        # (else each call copies them)
        self.conv_w = [(c.weight.detach() / (255.0 if i == 0 else 1.0)).contiguous(
            memory_format=torch.channels_last) for i, c in enumerate(convs)]  # fmt: skip
        self.conv_b = [c.bias.detach().clone() for c in convs]
        self.strides = [c.stride for c in convs]
        self.norms = [(g.num_groups, g.weight.detach().clone(), g.bias.detach().clone(), g.eps)
                      for g in norms]  # fmt: skip
        fc: nn.Linear = enc.fc[1]
        ln: nn.LayerNorm = enc.fc[2]
        ch, hw = convs[-1].out_channels, net.config.conv_out_hw
        w = fc.weight.detach().reshape(-1, ch, hw, hw).permute(0, 2, 3, 1)  # columns (h, w, c)
        self.fc_w, self.fc_b = w.reshape(fc.out_features, -1).contiguous(), fc.bias.detach().clone()
        self.ln = (ln.normalized_shape, ln.weight.detach().clone(), ln.bias.detach().clone(),
                   ln.eps)  # fmt: skip
        lstm = net.lstm.lstm
        w_ih = lstm.weight_ih_l0.detach().clone()
        w_ih[:, net.config.fc_size:] *= enc.x_scale.detach()  # x_in's scale folded in
        self.w_gates = torch.cat([w_ih, lstm.weight_hh_l0.detach()], dim=1).contiguous()
        self.b_gates = (lstm.bias_ih_l0 + lstm.bias_hh_l0).detach().clone()
        actor, critic = net.actor_head.module.linear, net.critic_head.module.linear
        self.num_actions = actor.out_features
        self.w_heads = torch.cat([actor.weight, critic.weight]).detach().clone()
        self.b_heads = torch.cat([actor.bias, critic.bias]).detach().clone()
        self.critic_w = critic.weight[0].detach().clone()
        self.critic_b = critic.bias.detach().clone()

    def body(
        self, images: torch.Tensor, x_in: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(h' [n, H], c' [n, H], [logits | value] [n, 4])``."""
        x = images.permute(0, 3, 1, 2).float()  # a channels-last view of the HWC image
        for w, b, s, (groups, gw, gb, eps) in zip(self.conv_w, self.conv_b, self.strides,
                                                  self.norms):  # fmt: skip
            x = F.relu(F.group_norm(F.conv2d(x, w, b, s), groups, gw, gb, eps))
        flat = x.permute(0, 2, 3, 1).reshape(x.shape[0], -1)
        shape, lw, lb, eps = self.ln
        feats = F.relu(F.layer_norm(F.linear(flat, self.fc_w, self.fc_b), shape, lw, lb, eps))
        gates = F.linear(torch.cat([feats, x_in, h], dim=-1), self.w_gates, self.b_gates)
        i, fg, g, o = gates.chunk(4, dim=-1)
        c1 = torch.sigmoid(fg) * c + torch.sigmoid(i) * torch.tanh(g)
        h1 = torch.sigmoid(o) * torch.tanh(c1)
        return h1, c1, F.linear(h1, self.w_heads, self.b_heads)

    def forward(
        self, images: torch.Tensor, x_in: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(h', c', logits [n, 3], value [n])``, no dropout."""
        h1, c1, heads = self.body(images, x_in, h, c)
        return h1, c1, heads[:, : self.num_actions], heads[:, self.num_actions]


class _FrozenPasses(_FrozenTrunk):
    """:class:`_FrozenTrunk`, then the critic's ``F`` dropout passes on the masks given
    (:func:`masked_linear_passes`) and their mean and unbiased variance, in the same graph."""

    def forward(  # type: ignore[override]
        self, images: torch.Tensor, x_in: torch.Tensor, h: torch.Tensor, c: torch.Tensor,
        masks: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
        """``(h', c', logits [n, 3], value mean [n], value var [n])``."""
        h1, c1, heads = self.body(images, x_in, h, c)
        values = masked_linear_passes(h1, masks, self.critic_w, self.critic_b)
        return (h1, c1, heads[:, : self.num_actions], values.mean(-1),
                values.var(-1, correction=1))  # fmt: skip


class FrozenNodeEvaluator:
    """:meth:`NavPPO.evaluate_nodes_with_state` with the per-call overhead cut (deployment).

    The search calls the critic once per expansion with a handful of nodes, so the Python
    and dispatch overhead of the eager modules weighs as much as the arithmetic. Here
    everything before the first dropout layer (:class:`_FrozenTrunk`: encoder, LSTM step,
    logits, the dropout-free value) and, with MC dropout on, the critic's ``F`` passes as
    one batched matmul on masks drawn from the caller's generator (the eager call's masks,
    :meth:`NavPPO.dropout_masks`) run as one frozen ``torch.jit`` trace per batch size and
    mode (made on first use). Outputs equal the eager ones to float rounding (tested).

    The traces hold a copy of the weights: if any weight changes in place (an optimiser
    step) the traces are dropped and remade, so a training net stays correct.
    """

    def __init__(self, net: NavPPO) -> None:
        self.net = net
        self._traces: dict[tuple[int, bool], torch.jit.ScriptModule] = {}
        self._params = [*net.parameters(), *net.buffers()]
        self._stamp = self._versions()
        self._dropout: MCDropout = net.critic_head.module.dropout  # read once: the
        self._hidden = net.config.lstm_hidden  # TensorDictModule lookups cost per call

    def _versions(self) -> tuple[int, ...]:
        return tuple(p._version for p in self._params)

    def _trace(self, mc: bool, example: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule:
        stamp = self._versions()
        if stamp != self._stamp:
            self._traces.clear()
            self._stamp = stamp
        key = (int(example[0].shape[0]), mc)
        fn = self._traces.get(key)
        if fn is None:
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # tracer and deprecation notices
                module = (_FrozenPasses if mc else _FrozenTrunk)(self.net).eval()
                fn = torch.jit.freeze(torch.jit.trace(module, example, check_trace=False))
            self._traces[key] = fn
        return fn

    @torch.no_grad()
    def __call__(
        self, images: torch.Tensor, x_in: torch.Tensor,
        hidden: tuple[torch.Tensor, torch.Tensor], passes: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[NodeEvaluation, tuple[torch.Tensor, torch.Tensor]]:  # fmt: skip
        """See :meth:`NavPPO.evaluate_nodes_with_state`."""
        f = self.net.config.mc_passes if passes is None else int(passes)
        h, c = hidden
        drop = self._dropout
        if drop.draws(f):
            masks = dropout_masks(int(images.shape[0]), f, self._hidden, drop.p, generator)
            args = (images, x_in, h, c, masks)
            h1, c1, logits, mean, var = self._trace(True, args)(*args)
        else:
            args = (images, x_in, h, c)
            h1, c1, logits, mean = self._trace(False, args)(*args)
            var = torch.zeros_like(mean)
        return NodeEvaluation(mean, var, logits), (h1, c1)
