"""The learners' ``[B, T]`` batches: episode bookkeeping, slot minibatches and the update.

NavPPO and NavA2C collect batches of ``B = num_envs`` scene slots by ``T = rollout_len``
steps (:mod:`hyplan.learning.factories`). An episode may start in one batch and end in a
later one, and a slot may hold the end of one episode and the start of the next:

* :class:`EpisodeTracker` follows each slot across batches (``is_init`` opens an episode,
  ``("next", "done")`` closes it) and returns the finished episodes with their return,
  length, events and scene; it also counts the scenes each collector has started, which
  is what a resumed run needs to take the scene order up where it stopped;
* :func:`update_batch` computes the advantages once over the whole batch with the
  recurrent GAE (TorchRL's two-call path: root and ``"next"`` sequences, each row started
  from its stored LSTM state and split at ``is_init``), optionally standardises them over
  the batch, then runs the epochs over minibatches of whole slots
  (:func:`slot_minibatches`), since the LSTM needs each slot's steps contiguous in time.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np
import torch
from tensordict import TensorDictBase

from hyplan.learning.config import TrainConfig
from hyplan.learning.factories import TRAIN_SCENE_KEY
from hyplan.loss import ADVANTAGE_KEY, compute_advantage, total_loss
from hyplan.models.navppo import NavPPO
from hyplan.recording.outcome import roll_up

__all__ = ["EpisodeTracker", "FinishedEpisode", "slot_minibatches", "update_batch"]


@dataclass
class FinishedEpisode:
    """One episode that ended in a batch.

    Attributes:
        scene: its index into the run's scene order (``"train_scene"``).
        ret: undiscounted return (sum of the step rewards).
        length: decisions.
        crash, near_miss, goal: the episode's outcome (:func:`hyplan.recording.outcome.roll_up`:
            a near miss and a goal count only without a crash).
        steps: the episode's steps ``[length]`` when the tracker keeps them (recording).
    """

    scene: int
    ret: float
    length: int
    crash: bool
    near_miss: bool
    goal: bool
    steps: TensorDictBase | None = None


@dataclass
class _Open:
    """An episode in progress in one slot."""

    scene: int
    ret: float = 0.0
    length: int = 0
    crash: bool = False
    near_miss: bool = False
    goal: bool = False
    pieces: list[TensorDictBase] = field(default_factory=list)


class EpisodeTracker:
    """Follows the episodes of every slot through consecutive ``[B, T]`` batches.

    Args:
        num_collectors: collectors feeding the batches; collector ``w`` walks the scenes
            ``order[w::n]``, so a slot's collector is its ``"train_scene" % n``.
        keep_steps: keep each episode's steps (for recording); costs their memory until
            the episode ends.

    Attributes:
        scene_starts: ``[n]`` scenes each collector has started so far (its ``is_init``
            steps), including ``starts`` given at construction (a resumed run's).
    """

    def __init__(
        self, num_collectors: int = 1, keep_steps: bool = False, starts: list[int] | None = None
    ) -> None:
        self.n = int(num_collectors)
        self.keep_steps = keep_steps
        self.scene_starts = list(starts) if starts is not None else [0] * self.n
        if len(self.scene_starts) != self.n:
            raise ValueError(f"starts has {len(self.scene_starts)} entries for {self.n} collectors")
        self._open: dict[tuple[int, int], _Open] = {}

    def add(self, batch: TensorDictBase) -> list[FinishedEpisode]:
        """Account for one ``[B, T]`` batch; return the episodes that ended in it.

        The episodes come in the order of their last step (then slot). A row must either
        start with ``is_init`` or continue an episode this tracker has seen.
        """
        if batch.batch_dims != 2:
            raise ValueError(f"expected a [B, T] batch, got batch size {tuple(batch.batch_size)}")
        b_size, t_size = batch.batch_size

        def arr(key: str | tuple[str, ...]) -> np.ndarray:
            return batch.get(key).reshape(b_size, t_size).cpu().numpy()

        is_init, done = arr("is_init"), arr(("next", "done"))
        reward, scene = arr(("next", "reward")).astype(np.float64), arr(TRAIN_SCENE_KEY)
        events = {k: arr(("next", "events", k)) for k in ("crash", "near_miss", "goal")}
        ended: list[tuple[int, int, FinishedEpisode]] = []
        for b in range(b_size):
            worker = int(scene[b, 0]) % self.n
            starts = np.flatnonzero(is_init[b, 1:]) + 1  # episodes starting inside the row
            cuts = [0, *starts.tolist(), t_size]
            for s, e in pairwise(cuts):
                ep = self._segment(worker, b, s, is_init[b, s], int(scene[b, s]))
                ep.ret += float(reward[b, s:e].sum())
                ep.length += e - s
                ep.crash |= bool(events["crash"][b, s:e].any())
                ep.near_miss |= bool(events["near_miss"][b, s:e].any())
                ep.goal |= bool(events["goal"][b, s:e].any())
                if self.keep_steps:
                    ep.pieces.append(batch[b, s:e].clone())
                if done[b, e - 1]:
                    del self._open[(worker, b)]
                    ended.append((e - 1, b, self._finish(ep)))
        ended.sort(key=lambda x: (x[0], x[1]))
        return [ep for _, _, ep in ended]

    def _segment(self, worker: int, b: int, s: int, opens: bool, scene: int) -> _Open:
        key = (worker, b)
        if opens:
            self.scene_starts[worker] += 1
            self._open[key] = _Open(scene)
        elif key not in self._open:
            raise ValueError(f"slot {b} of collector {worker} continues an episode never started")
        return self._open[key]

    def _finish(self, ep: _Open) -> FinishedEpisode:
        steps = torch.cat(ep.pieces, 0) if ep.pieces else None
        out = roll_up(crash=ep.crash, near_miss=ep.near_miss, goal=ep.goal)
        return FinishedEpisode(
            scene=ep.scene, ret=ep.ret, length=ep.length, crash=out.crash,
            near_miss=out.near_miss, goal=out.goal, steps=steps,
        )  # fmt: skip


def slot_minibatches(
    num_slots: int, minibatches: int, generator: torch.Generator | None = None
) -> list[torch.Tensor]:
    """A random partition of the slots ``0..num_slots-1`` into ``minibatches`` groups.

    Each group indexes whole rows of a ``[B, T]`` batch (``batch[idx]`` is ``[b, T]``);
    sizes differ by at most one. Uses the global torch RNG unless a generator is given.
    """
    if not 1 <= minibatches <= num_slots:
        raise ValueError(f"minibatches must be in 1..{num_slots}, got {minibatches}")
    perm = torch.randperm(num_slots, generator=generator)
    return [idx.sort().values for idx in perm.tensor_split(minibatches)]


def _set_entropy_coef(loss_module: torch.nn.Module, coef: float) -> None:
    buf = getattr(loss_module, "entropy_coeff", None)
    if isinstance(buf, torch.Tensor):
        buf.fill_(coef)


def update_batch(
    config: TrainConfig,
    loss_module: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    batch: TensorDictBase,
    entropy_coef: float | None = None,
    dropout_net: NavPPO | None = None,
) -> dict[str, float]:
    """One update of NavPPO / NavA2C on a ``[B, T]`` batch (written to in place).

    Advantages and value targets are computed once, before the first epoch, with the
    loss's recurrent GAE over the whole batch (``"advantage"``, ``"value_target"``
    ``[B, T, 1]``); with ``config.normalize_advantage`` the advantages are standardised
    over all ``B * T`` steps. Then ``config.epochs`` epochs, each over
    ``config.update_minibatches`` minibatches of whole slots in a fresh random order, one
    gradient step (norm clipped to ``config.max_grad_norm``) per minibatch.

    Args:
        entropy_coef: the entropy bonus of this update (the annealed value); None keeps
            the loss module's.
        dropout_net: switch this network's MC dropout on for the gradient steps (the
            advantages are computed before, with the network as it is).

    Returns:
        The loss module's scalar outputs averaged over the gradient steps, with
        ``entropy_coef`` when given.
    """
    if entropy_coef is not None:
        _set_entropy_coef(loss_module, entropy_coef)
    compute_advantage(batch, loss_module.value_estimator)
    if config.normalize_advantage:
        adv = batch.get(ADVANTAGE_KEY)
        batch.set(ADVANTAGE_KEY, (adv - adv.mean()) / adv.std().clamp_min(1e-8))
    sums: dict[str, float] = {}
    steps = 0
    with training_dropout(dropout_net):
        steps = _minibatch_steps(config, loss_module, optimizer, params, batch, sums)
    means = {k: v / steps for k, v in sums.items()}
    if entropy_coef is not None:
        means["entropy_coef"] = float(entropy_coef)
    return means


def training_dropout(net: NavPPO | None) -> contextlib.AbstractContextManager[None]:
    """MC dropout switched on in ``net`` inside (restored after); nothing for None."""
    return net.mc_dropout(True) if net is not None else contextlib.nullcontext()


def _minibatch_steps(
    config: TrainConfig,
    loss_module: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    batch: TensorDictBase,
    sums: dict[str, float],
) -> int:
    """The epochs of minibatch gradient steps of :func:`update_batch`; their count."""
    steps = 0
    for _ in range(config.epochs):
        for idx in slot_minibatches(batch.shape[0], config.update_minibatches):
            out = loss_module(batch[idx])
            optimizer.zero_grad(set_to_none=True)
            total_loss(out).backward()
            torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
            optimizer.step()
            steps += 1
            for k, v in out.items():
                if isinstance(k, str):
                    sums[k] = sums.get(k, 0.0) + float(v.detach().float().mean())
    return steps
