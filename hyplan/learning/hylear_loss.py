"""HyLEAR's update: TorchRL's discrete SAC over the actor and twin Q networks (Christodoulou
2019; Gupta and Klusch 2023, REFERENCE.md 7).

The loss is TorchRL's ``DiscreteSACLoss``: target
``r + gamma (1 - terminated) sum_a pi(a|s') (min_j Q'_j(s', a) - alpha log pi(a|s'))``,
squared error on each Q net, actor ``sum_a pi (alpha log pi - min_j Q_j)``, temperature
tuned to the target entropy ``ratio * log 3``; Polyak target updates (``SoftUpdate``); one
Adam over all parameters (the losses touch disjoint parameters: the targets are computed
without gradient and the actor loss reads detached Q parameters). With n-step transitions
(:mod:`hyplan.learning.hylear_collect`) the TD(0) estimator discounts the bootstrap by
``gamma ** steps_to_next_obs``.

Simplified against the reference, and why: Polyak targets (``tau``) instead of its hard
copy every few thousand steps (the TorchRL way); separate trunks for the actor and each Q
net instead of a convolution shared with Q1 (``DiscreteSACLoss`` makes independent Q
copies).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import DiscreteSACLoss, SoftUpdate

from envs.actions import NUM_ACTIONS
from hyplan.learning.hylear_settings import HyLEARSettings
from hyplan.models.hylear import ACTION_VALUE_KEY, make_actor, make_qvalue
from hyplan.models.navppo import ACTION_KEY

__all__ = ["make_loss", "sac_update"]


def make_loss(
    settings: HyLEARSettings,
    gamma: float,
    actor: ProbabilisticActor | None = None,
    qvalue: TensorDictModule | None = None,
) -> DiscreteSACLoss:
    """TorchRL's ``DiscreteSACLoss`` over the actor and twin Q networks (default: fresh
    :func:`~hyplan.models.hylear.make_actor` and :func:`~hyplan.models.hylear.make_qvalue`
    of ``settings.net``; the loss makes two independently initialised Q copies of
    ``qvalue`` and their targets).

    Squared-error Q loss (the reference's), TD(0) targets with discount ``gamma``, target
    Q networks for the targets (updated by ``SoftUpdate``), the temperature learned
    towards ``target_entropy_ratio * log 3``. The Q copies are run in a loop instead of
    ``vmap`` (the trunk's GroupNorm does not run under ``vmap``).
    """
    loss = DiscreteSACLoss(
        actor if actor is not None else make_actor(settings.net),
        qvalue if qvalue is not None else make_qvalue(settings.net), action_space="categorical",
        num_actions=NUM_ACTIONS, num_qvalue_nets=2, loss_function="l2",
        alpha_init=settings.alpha_init, target_entropy_weight=settings.target_entropy_ratio,
        fixed_alpha=settings.fixed_alpha,
        delay_qvalue=True, deactivate_vmap=True,
    )  # fmt: skip
    loss.set_keys(action=ACTION_KEY, action_value=ACTION_VALUE_KEY)
    loss.make_value_estimator(gamma=gamma)
    return loss


def sac_update(
    loss: DiscreteSACLoss,
    optimizer: torch.optim.Optimizer,
    target_updater: SoftUpdate,
    batch: TensorDict,
    max_grad_norm: float,
) -> dict[str, float]:
    """One gradient step on ``batch`` (actor, twin Q and temperature losses summed; each
    depends on its own parameters only) and one Polyak step of the targets."""
    out = loss(batch)
    total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    torch.nn.utils.clip_grad_norm_(list(loss.parameters()), max_grad_norm)
    optimizer.step()
    target_updater.step()
    return {k: float(v.detach()) for k, v in out.items()}
