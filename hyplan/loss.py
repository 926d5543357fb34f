"""HyPlan's planner-ratio PPO loss and the NavPPO / NavA2C baseline losses (paper Sect. III-B).

The paper trains NavPPO on each episode driven by IS-DESPOT* (Alg. 3) by minimising

    J(theta, psi) = -J_pi(psi) + c J_V(theta) + lambda_reg (||theta||^2 + ||psi||^2)
    J_pi = E_t[ min(rho_t A_t, C(rho_t, 1 - eps, 1 + eps) A_t) ]
    rho_t = pi_psi(acc_t | I_t, s_{t-1}, x_t) / pi_t^{IS-DESPOT*}(acc_t | b_t)
    J_V = E_t[ A_t^2 ]

with ``A_t`` the GAE of ``delta_t = r_t + gamma V(I_{t+1}, s_t, x_{t+1}) - V(I_t, s_{t-1}, x_t)``.
The ratio's denominator is the *planner's* probability of the executed action, read from
the key :data:`hyplan.keys.PLANNER_PI_KEY` the collector policy writes, not the learner's
own old probability: NavPPO imitates the planner within a trust region weighted by the advantage.

What :class:`PlannerRatioPPOLoss` computes for the critic term, and why it is the paper's
``c J_V``: GAE is evaluated once per episode with the critic's current weights and
without gradient, giving ``A_t`` and the lambda-return ``G_t = A_t + V_old(b_t)``
(``"value_target"``). The loss is ``loss_critic = c * mean_t (V_theta(b_t) - G_t)^2``.
At ``theta = theta_old`` (the first epoch) ``V_theta - G_t = -A_t``, so the value of the
term is exactly ``c E[A_t^2]``; its gradient is the semi-gradient that treats the target
as fixed, i.e. the standard TD(lambda) value regression. Differentiating ``A_t^2``
through the bootstrapped ``V(b_{t+1})`` as well (the residual gradient) is what the
formula would literally give, but that is known to learn slowly and to be biased under
stochastic transitions; PPO implementations, and the reference, use the fixed target.

The regulariser sums the squares of every parameter of the actor and the critic once:
the trunk (CNN + LSTM) is shared by theta and psi, and counting it twice would only
double its coefficient.

Recurrence: the loss and :func:`compute_advantage` run the LSTM over the time dimension
of whole episodes (``torchrl.modules.set_recurrent_mode``), so backpropagation flows
through time, and GAE calls the critic separately on the root and ``"next"`` sequences,
the latter starting from the stored state ``s_t`` (TorchRL's two-call path with vmap
off, ``GAE.for_recurrent``). Two reference bugs are thereby ruled out (REFERENCE.md
section 8): a TD residual built with ``r_{t+1}`` in place of ``V_{t+1}`` and an LSTM state
passed through numpy that cut BPTT to one step.

The baselines (REFERENCE.md section 7) use TorchRL's losses as they are on the same
network: NavPPO with ``ClipPPOLoss`` (its critic the value head on the actor pass's trunk
output, :class:`SharedTrunkClipPPOLoss`, so the CNN runs once per minibatch) and NavA2C
with ``A2CLoss`` (Monte-Carlo returns).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import A2CLoss, ClipPPOLoss, LossModule, ValueEstimators
from torchrl.objectives.value import GAE

from envs.config import DISCOUNT
from hyplan.keys import PLANNER_PI_KEY
from hyplan.models.navppo import (
    ACTION_KEY,
    LOG_PROB_KEY,
    LSTM_OUT_KEY,
    VALUE_KEY,
    NavPPOModules,
)

ADVANTAGE_KEY = "advantage"  # float32 [..., 1]
VALUE_TARGET_KEY = "value_target"  # float32 [..., 1]


@dataclass(frozen=True)
class HyPlanLossConfig:
    """Coefficients of HyPlan's planner-ratio PPO loss (paper Sect. III-B).

    Args:
        gamma: discount of the GAE (:data:`envs.config.DISCOUNT`).
        lmbda: GAE decay ``lambda`` (REFERENCE.md: about 0.9).
        clip_epsilon: the ratio is clipped to ``[1 - eps, 1 + eps]``.
        critic_coef: ``c``, weight of the critic term.
        l2_coef: ``lambda_reg``; the paper gives no value, 1e-5 keeps the term a small
            fraction of the loss for a network of this size (sum of squares ~ 1e2-1e3).
        entropy_coef: optional entropy bonus; 0 in the paper.
        average_advantage: standardise the advantages per batch; off in the paper.
    """

    gamma: float = DISCOUNT
    lmbda: float = 0.9
    clip_epsilon: float = 0.2
    critic_coef: float = 0.5
    l2_coef: float = 1e-5
    entropy_coef: float = 0.0
    average_advantage: bool = False

    def __post_init__(self) -> None:
        if not 0.0 < self.clip_epsilon < 1.0:
            raise ValueError(f"clip_epsilon must be in (0, 1), got {self.clip_epsilon}")
        if not (0.0 <= self.gamma <= 1.0 and 0.0 <= self.lmbda <= 1.0):
            raise ValueError("gamma and lmbda must be in [0, 1]")
        if min(self.critic_coef, self.l2_coef, self.entropy_coef) < 0.0:
            raise ValueError("loss coefficients must be >= 0")


@dataclass(frozen=True)
class BaselineLossConfig:
    """Coefficients of the NavPPO / NavA2C baselines as the reference coded them
    (REFERENCE.md section 7): entropy 0.01, value coefficient 0.5, clip 0.2, GAE lambda
    about 0.9 (PPO); A2C uses Monte-Carlo returns (lambda = 1)."""

    gamma: float = DISCOUNT
    lmbda: float = 0.9
    clip_epsilon: float = 0.2
    critic_coef: float = 0.5
    entropy_coef: float = 0.01
    normalize_advantage: bool = False


def make_gae(
    critic: TensorDictModuleBase, gamma: float, lmbda: float, average_gae: bool = False
) -> GAE:
    """GAE for the recurrent NavPPO critic: vmap off, root and next passes separate.

    ``GAE.for_recurrent`` checks that the data carries ``is_init`` and the LSTM state at
    the root and under ``"next"``; its ``average_gae`` default (True) is overridden so
    that the advantages are the paper's unless asked otherwise.
    """
    return GAE.for_recurrent(
        gamma=gamma, lmbda=lmbda, value_network=critic, average_gae=average_gae
    )


@torch.no_grad()
def compute_advantage(episodes: TensorDictBase, estimator: GAE) -> TensorDictBase:
    """Write ``"advantage"`` and ``"value_target"`` ``[..., T, 1]`` into ``episodes``.

    Args:
        episodes: ``[T]`` or ``[B, T]`` collected steps, time last, with the collector's
            ``is_init``, LSTM state and ``("next", ...)`` entries.
        estimator: from :func:`make_gae`.

    Values left in the data by the collector are dropped first, so that every ``V_t``
    and ``V_{t+1}`` comes from the recurrent pass of the current critic and the
    ``"next"`` value really is ``V(I_{t+1}, s_t, x_{t+1})``.
    """
    value_key = estimator.tensor_keys.value
    for key in (value_key, ("next", value_key)):
        if key in episodes.keys(include_nested=True):
            del episodes[key]
    with set_recurrent_mode(True):
        estimator(episodes)
    return episodes


def _unique_parameters(*modules: nn.Module) -> list[nn.Parameter]:
    seen: set[int] = set()
    out: list[nn.Parameter] = []
    for m in modules:
        for p in m.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                out.append(p)
    return out


class PlannerRatioPPOLoss(LossModule):
    """The planner-ratio PPO loss ``J(theta, psi)`` of HyPlan (paper Sect. III-B).

    Args:
        actor_network: a probabilistic actor (``get_dist``) writing ``"acc"``.
        critic_network: a value operator writing ``"state_value"`` ``[..., 1]``.
        config: the coefficients.

    Like every TorchRL loss, ``forward`` runs in ``set_recurrent_mode(True)``, so the LSTM
    runs over the time dimension: pass whole episodes, ``[T]`` or ``[B, T]`` with time
    last (as collected, with ``is_init``), never shuffled single steps.

    Input tensordict (batch ``[*B]``): the networks' inputs,
    ``"acc"`` ``[*B]``, ``"planner_pi"`` ``[*B, 3]``, and ``"advantage"`` and
    ``"value_target"`` ``[*B, 1]`` (computed by the value estimator, without gradient,
    if absent; compute them once per episode before the epochs instead, see
    :func:`compute_advantage`).

    Output: ``loss_objective = -J_pi``, ``loss_critic = c mean (V - G)^2``,
    ``loss_l2 = lambda_reg sum ||p||^2`` (and ``loss_entropy`` if its coefficient is
    positive); the total is the sum of the ``loss_*`` entries. Diagnostics (detached):
    ``clip_fraction``, ``ratio_mean``, ``ratio_max``, ``entropy``, ``kl_planner``
    (``KL(pi_psi || pi_planner)``, how far the actor is from imitating the planner) and
    ``advantage_mean``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``set_keys``)."""

        advantage: str = ADVANTAGE_KEY
        value_target: str = VALUE_TARGET_KEY
        value: str = VALUE_KEY
        action: str = ACTION_KEY
        planner_pi: str = PLANNER_PI_KEY
        reward: str = "reward"
        done: str = "done"
        terminated: str = "terminated"
        sample_log_prob: str = LOG_PROB_KEY

    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.GAE

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        critic_network: TensorDictModuleBase,
        config: HyPlanLossConfig | None = None,
    ) -> None:
        super().__init__()
        self.config = config if config is not None else HyPlanLossConfig()
        self.actor_network = actor_network
        self.critic_network = critic_network

    def _forward_value_estimator_keys(self, **kwargs: object) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                advantage=self.tensor_keys.advantage,
                value_target=self.tensor_keys.value_target,
                value=self.tensor_keys.value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )

    def make_value_estimator(
        self, value_type: ValueEstimators | None = None, **hyperparams: object
    ) -> PlannerRatioPPOLoss:
        """Only GAE is supported: the paper's ``A_t`` is a GAE (recurrent critic aware)."""
        if value_type not in (None, ValueEstimators.GAE):
            raise NotImplementedError(f"{value_type} is not the paper's estimator (GAE)")
        cfg = self.config
        self._value_estimator = make_gae(
            self.critic_network, cfg.gamma, cfg.lmbda, cfg.average_advantage
        )
        self._forward_value_estimator_keys()
        return self

    def l2_penalty(self) -> torch.Tensor:
        """``||theta||^2 + ||psi||^2`` with every parameter counted once (shared trunk)."""
        params = _unique_parameters(self.actor_network, self.critic_network)
        return torch.stack([p.pow(2).sum() for p in params]).sum()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        cfg = self.config
        td = tensordict.clone(False)
        if td.get(keys.advantage, None) is None:
            with torch.no_grad():
                self.value_estimator(td)
        action = td.get(keys.action)  # [*B]
        # [*B, 1] from GAE, or [*B]: one entry per step either way.
        advantage = td.get(keys.advantage).detach().reshape(action.shape)
        target = td.get(keys.value_target).detach().reshape(action.shape)
        planner_pi = td.get(keys.planner_pi)  # [*B, 3]
        if not bool((planner_pi > 0).all()):
            raise ValueError("planner_pi must be > 0 everywhere (IS-DESPOT* contract)")

        dist = self.actor_network.get_dist(td.copy())
        value = self.critic_network(td.copy()).get(keys.value).reshape(action.shape)
        log_prob = dist.log_prob(action)  # [*B]
        log_planner = planner_pi.gather(-1, action.long().unsqueeze(-1)).squeeze(-1).log()
        ratio = (log_prob - log_planner).exp()  # rho_t
        eps = cfg.clip_epsilon
        clipped = ratio.clamp(1.0 - eps, 1.0 + eps)
        j_pi = torch.minimum(ratio * advantage, clipped * advantage).mean()
        loss_critic = cfg.critic_coef * (value - target).pow(2).mean()
        loss_l2 = cfg.l2_coef * self.l2_penalty()
        entropy = dist.entropy()  # [*B]

        out = TensorDict(
            {
                "loss_objective": -j_pi,
                "loss_critic": loss_critic,
                "loss_l2": loss_l2,
            },
            batch_size=[],
        )
        if cfg.entropy_coef > 0.0:
            out.set("loss_entropy", -cfg.entropy_coef * entropy.mean())
        with torch.no_grad():
            probs = dist.probs  # [*B, 3]
            kl = (probs * (probs.clamp_min(1e-12).log() - planner_pi.log())).sum(-1)
            out.set("clip_fraction", ((ratio - 1.0).abs() > eps).float().mean())
            out.set("ratio_mean", ratio.mean())
            out.set("ratio_max", ratio.max())
            out.set("entropy", entropy.mean())
            out.set("kl_planner", kl.mean())
            out.set("advantage_mean", advantage.mean())
        return out


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of the ``loss_*`` entries of a loss module's output (the objective to minimise)."""
    return torch.stack([v for k, v in losses.items() if k.startswith("loss_")]).sum()


def make_hyplan_loss(
    modules: NavPPOModules, config: HyPlanLossConfig | None = None
) -> PlannerRatioPPOLoss:
    """HyPlan's loss on NavPPO, with its recurrent GAE as value estimator."""
    loss = PlannerRatioPPOLoss(modules.actor, modules.critic, config)
    loss.make_value_estimator()
    return loss


def _recurrent_gae_estimator(loss: LossModule, gamma: float, lmbda: float) -> None:
    # vmap cannot run an LSTM with resets: TorchRL's documented switch for RNN critics.
    loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda, deactivate_vmap=True)


class SharedTrunkClipPPOLoss(ClipPPOLoss):
    """``ClipPPOLoss`` whose critic is NavPPO's value head on the actor pass's LSTM output.

    ``ClipPPOLoss`` runs the actor, then the critic, on the same (shallowly cloned)
    tensordict, and the actor's ``get_dist`` writes its intermediate entries into it
    (documented for a non-composite ``ProbabilisticTensorDictSequential``); so a critic
    that is only the value head reads the trunk output ``"navppo_features"`` of the actor
    pass, with its graph, and the CNN + LSTM run once per loss call instead of twice.
    The loss equals the two-trunk one, gradients included (tested). The features left in
    the data by the collection policy are dropped first, so that a head without the
    actor pass's features fails instead of reading stale ones.

    Args:
        actor_network: NavPPO's actor (trunk + actor head).
        value_head: NavPPO's critic head (reads ``"navppo_features"``).
        critic_network: the whole critic (trunk + head), for the value estimator.
        **kwargs: ``ClipPPOLoss`` keywords.
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        value_head: TensorDictModuleBase,
        critic_network: TensorDictModuleBase,
        **kwargs: object,
    ) -> None:
        super().__init__(actor_network, value_head, **kwargs)  # type: ignore[arg-type]
        self.whole_critic = critic_network

    def make_value_estimator(
        self, value_type: ValueEstimators | None = None, **hyperparams: object
    ) -> SharedTrunkClipPPOLoss:
        """GAE only (``gamma``, ``lmbda``), over the whole critic: the loss's is the head."""
        if value_type not in (None, ValueEstimators.GAE):
            raise NotImplementedError(f"{value_type}: only GAE runs the whole critic here")
        gamma, lmbda = float(hyperparams["gamma"]), float(hyperparams["lmbda"])  # type: ignore[arg-type]
        self._value_estimator = make_gae(self.whole_critic, gamma, lmbda)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = tensordict.exclude(LSTM_OUT_KEY)
        if td.get(self.tensor_keys.advantage, None) is None:
            # ClipPPOLoss would run its estimator with the head's parameters: use ours.
            with torch.no_grad():
                self.value_estimator(td)
        return super().forward(td)


def make_navppo_baseline_loss(
    modules: NavPPOModules, config: BaselineLossConfig | None = None, shared_trunk: bool = True
) -> ClipPPOLoss:
    """NavPPO baseline: TorchRL's ``ClipPPOLoss`` on the same network (REFERENCE.md s. 7).

    Args:
        modules: NavPPO.
        config: the coefficients.
        shared_trunk: one trunk pass per loss call for actor and critic
            (:class:`SharedTrunkClipPPOLoss`); the value estimator runs the whole critic.

    Pass whole ``[T]`` / ``[B, T]`` episodes or slots; a direct call of its
    ``value_estimator`` (outside the loss) needs ``set_recurrent_mode(True)``, see
    :func:`compute_advantage`.
    """
    cfg = config if config is not None else BaselineLossConfig()
    kwargs = {
        "clip_epsilon": cfg.clip_epsilon,
        "entropy_coeff": cfg.entropy_coef,
        "critic_coeff": cfg.critic_coef,
        "loss_critic_type": "l2",
        "normalize_advantage": cfg.normalize_advantage,
    }
    if shared_trunk:
        loss: ClipPPOLoss = SharedTrunkClipPPOLoss(
            modules.actor, modules.net.critic_head, modules.critic, **kwargs
        )
    else:
        loss = ClipPPOLoss(modules.actor, modules.critic, **kwargs)
    loss.set_keys(action=ACTION_KEY, sample_log_prob=LOG_PROB_KEY, value=VALUE_KEY)
    _recurrent_gae_estimator(loss, cfg.gamma, cfg.lmbda)
    return loss


def make_nava2c_loss(modules: NavPPOModules, config: BaselineLossConfig | None = None) -> A2CLoss:
    """NavA2C baseline: TorchRL's ``A2CLoss`` with Monte-Carlo returns (GAE, lambda = 1).

    TorchRL's A2C gets the reference's two bugs right (REFERENCE.md section 8): the
    entropy term is ``-coef * H`` (a bonus) and the advantage is computed without
    gradient. Pass whole ``[T]`` / ``[B, T]`` episodes, as for the PPO baseline.
    """
    cfg = config if config is not None else BaselineLossConfig()
    loss = A2CLoss(
        modules.actor,
        modules.critic,
        entropy_coeff=cfg.entropy_coef,
        critic_coeff=cfg.critic_coef,
        loss_critic_type="l2",
    )
    loss.set_keys(action=ACTION_KEY, sample_log_prob=LOG_PROB_KEY, value=VALUE_KEY)
    _recurrent_gae_estimator(loss, cfg.gamma, 1.0)
    return loss
