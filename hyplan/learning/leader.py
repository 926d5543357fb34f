"""LEADER's training: the attention generator against its critic, the planner as judge
(Danesh, Cai and Hsu 2022; REFERENCE.md section 7).

Each episode, :class:`hyplan.agents.leader.LeaderAgent` with the current generator (plus
Gaussian exploration noise on its logit shifts, ``LeaderSettings.explore_sigma``) drives
one training scene with a trial-capped search, and records per searched decision with a
tracked pedestrian the features, the attention ``w`` used and the planner's returned root
value ``L(root)`` (:class:`~hyplan.agents.leader.LeaderSample`) into a replay buffer. After
the episode, ``LeaderSettings.steps_per_episode`` minibatch steps of the min-max game:

* critic: :func:`critic_loss`, squared error of ``C(x, w)`` to the root value;
* generator: :func:`generator_loss`, ``mean C(x, G(x)) + kl_coef KL(G(x) || b)`` over the
  tracked slots: the gradient runs through the critic into the generator (the reference's
  generator loss was detached, so its generator never learned); only the generator's
  parameters are stepped by it. The KL term keeps ``w`` near the belief (with the
  network's mixing ``w = (1 - mix) g + mix b``, which bounds the root weights ``b / w``) so
  that the generator cannot collapse on one intention; LEADER's paper text at hand did not
  give its regulariser, so this one is ours.

The buffer is valid off-policy: the critic's target depends on the attention only through
its input ``w``. The root value is the target (not the realised return): it is what the
generator plays against, and it has one value per decision.

TrainConfig fields read: ``episodes``, ``lr`` (Adam, both networks), ``gamma`` (the
search's discount), ``max_grad_norm``, ``seed`` (scene order, planner and exploration
seeds: episode ``e`` is seeded ``seed + e``), ``split``, ``families``, ``num_scenarios``,
``time_budget_s``, ``max_trials`` (cap the trials so that the machine's load does not
change what is learned), ``max_depth``, ``checkpoint_every``, ``max_wall_s``, ``out_dir``,
``threads``, ``num_collectors`` and ``backend`` (``process``: that many episodes per round
in worker processes with the round's weights, :mod:`hyplan.learning.episode_pool`; their
samples enter the buffer and the updates follow in episode order). Not read: the NavPPO /
PPO fields, ``reward`` (the planner's model reward is its own), ``record`` (training
episodes are not written to MCAP).

The run folder follows :mod:`hyplan.learning.loop` (the plumbing shared with the other
baselines: :mod:`hyplan.learning.baseline_run`): ``checkpoint.pt`` (both networks, the
optimizer, counters, the identity of the config), ``log.jsonl`` (one
:class:`~hyplan.learning.loop.EpisodeLog` per episode), ``curves.png`` and
``replay.pt`` (the buffer, so a resumed run keeps its data). Resuming continues at episode
``episodes_done``: the scene and seeds are functions of the episode index, so no episode
is repeated.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.sim import Simulator
from hyplan.agents.despot import DespotAgentConfig
from hyplan.agents.leader import LEADER_KIND, LeaderAgent, LeaderSample, leader_config
from hyplan.agents.loop import EpisodeOutcome, run_episode
from hyplan.checkpoint import config_to_dict
from hyplan.learning.baseline_run import (
    BaselineRun,
    finish_run,
    open_run,
    print_lines,
    run_baseline_cli,
)
from hyplan.learning.config import TrainConfig
from hyplan.learning.episode_pool import EpisodePool, checkpoint_due
from hyplan.learning.factories import scene_order, torch_threads
from hyplan.learning.loop import EpisodeLog, TrainResult
from hyplan.models.leader import LeaderInputs, LeaderNet, LeaderNetConfig

__all__ = [
    "REPLAY_NAME",
    "LeaderResult",
    "LeaderSettings",
    "ReplayBuffer",
    "attention_kl",
    "critic_loss",
    "generator_loss",
    "planner_config",
    "run_from_cli",
    "train_leader",
    "update_step",
]

REPLAY_NAME = "replay.pt"


@dataclass(frozen=True)
class LeaderSettings:
    """LEADER's own training settings (not TrainConfig fields; recorded in the checkpoint).

    Attributes:
        net: network sizes.
        explore_sigma: std of the Gaussian noise on the generator's logit shifts while
            collecting (the critic must see other attentions than the generator's).
        kl_coef: weight of ``KL(w || b)`` in the generator's loss.
        batch_size: decisions per minibatch.
        steps_per_episode: min-max steps (one critic and one generator step each) after
            every episode.
        buffer_size: decisions kept in the replay buffer (oldest dropped).
        min_buffer: no update before the buffer holds this many decisions.
    """

    net: LeaderNetConfig = dataclasses.field(default_factory=LeaderNetConfig)
    explore_sigma: float = 0.5
    kl_coef: float = 0.05
    batch_size: int = 128
    steps_per_episode: int = 8
    buffer_size: int = 6000
    min_buffer: int = 32

    def __post_init__(self) -> None:
        if self.explore_sigma < 0 or self.kl_coef < 0:
            raise ValueError("LeaderSettings: explore_sigma and kl_coef must be >= 0")
        if min(self.batch_size, self.steps_per_episode, self.buffer_size, self.min_buffer) < 1:
            raise ValueError("LeaderSettings: sizes must be >= 1")


LeaderResult = TrainResult
"""What :func:`train_leader` returns (the run folder, checkpoint, log, counters and this
call's episodes)."""


# ---------------------------------------------------------------------------- losses
def critic_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``mean (C - V)^2`` of the critic's predictions ``[B]`` against root values ``[B]``."""
    if predicted.shape != target.shape:
        raise ValueError(f"critic_loss: shapes {tuple(predicted.shape)} != {tuple(target.shape)}")
    return ((predicted - target) ** 2).mean()


def attention_kl(w: torch.Tensor, belief: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """``[B]`` sum over the tracked slots of ``KL(w || b) = sum_i w_i log(w_i / b_i)``."""
    kl = (w * (w.clamp_min(1e-12).log() - belief.clamp_min(1e-12).log())).sum(dim=-1)
    return (kl * active.to(kl.dtype)).sum(dim=-1)


def generator_loss(
    values: torch.Tensor,
    w: torch.Tensor,
    belief: torch.Tensor,
    active: torch.Tensor,
    kl_coef: float,
) -> torch.Tensor:
    """``mean_B [C(x, w) + kl_coef KL(w || b)]``: the generator seeks the attention that
    the critic values lowest, kept near the belief.

    Args:
        values: ``[B]`` the critic's values of ``w`` (computed *with* the graph from the
            generator's ``w``: a detached ``w`` gives the generator no gradient).
        w: ``[B, N, I]`` the generator's attention; belief ``[B, N, I]``; active ``[B, N]``.
    """
    return (values + kl_coef * attention_kl(w, belief, active)).mean()


def update_step(
    net: LeaderNet,
    optimizer: torch.optim.Optimizer,
    inputs: LeaderInputs,
    w_used: torch.Tensor,
    target: torch.Tensor,
    kl_coef: float,
    max_grad_norm: float,
) -> dict[str, float]:
    """One min-max step: the critic on ``(inputs, w_used) -> target``, then the generator
    against the updated critic (the critic's parameters are not stepped by its loss)."""
    gen_params = list(net.generator.parameters())
    critic_params = list(net.critic.parameters())
    optimizer.zero_grad(set_to_none=True)
    pred = net.critic(inputs, w_used)
    lc = critic_loss(pred, target)
    lc.backward()
    torch.nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
    optimizer.step()  # generator grads are None: Adam leaves those parameters alone

    optimizer.zero_grad(set_to_none=True)
    w = net.generator(inputs)
    values = net.critic(inputs, w)
    lg = generator_loss(values, w, inputs.belief, inputs.active, kl_coef)
    lg.backward()
    for p in critic_params:
        p.grad = None  # the min player's loss does not train the critic
    gnorm = torch.nn.utils.clip_grad_norm_(gen_params, max_grad_norm)
    optimizer.step()
    kl = attention_kl(w.detach(), inputs.belief, inputs.active)
    return {
        "loss_critic": float(lc.detach()),
        "loss_generator": float(lg.detach()),
        "critic_value_of_generator": float(values.detach().mean()),
        "critic_value_of_used": float(pred.detach().mean()),
        "kl_attention": float(kl.mean()),
        "generator_grad_norm": float(gnorm),
    }


# ---------------------------------------------------------------------------- buffer
class ReplayBuffer:
    """The last ``capacity`` decisions' features, attentions and root values (arrays)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self.data: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return 0 if not self.data else int(self.data["value"].shape[0])

    def add(self, samples: list[LeaderSample]) -> None:
        if not samples:
            return
        new = {
            "belief": np.stack([s.belief for s in samples]).astype(np.float32),
            "slots": np.stack([s.slots for s in samples]).astype(np.float32),
            "ego": np.stack([s.ego for s in samples]).astype(np.float32),
            "w": np.stack([s.w for s in samples]).astype(np.float32),
            "value": np.array([s.value for s in samples], dtype=np.float32),
        }
        if self.data:
            new = {k: np.concatenate([self.data[k], v]) for k, v in new.items()}
        self.data = {k: v[-self.capacity :] for k, v in new.items()}

    def batch(self, idx: np.ndarray) -> tuple[LeaderInputs, torch.Tensor, torch.Tensor]:
        d = self.data
        inputs = LeaderInputs.of(d["belief"][idx], d["slots"][idx], d["ego"][idx])
        return inputs, torch.as_tensor(d["w"][idx]), torch.as_tensor(d["value"][idx])

    def state(self) -> dict[str, torch.Tensor]:
        return {k: torch.as_tensor(v) for k, v in self.data.items()}

    def load(self, state: dict[str, torch.Tensor]) -> None:
        self.data = {k: v.numpy() for k, v in state.items()}


# ---------------------------------------------------------------------------- loop
def planner_config(config: TrainConfig) -> DespotAgentConfig:
    """LEADER's planner settings with the run's K, D, discount, budget and trial cap."""
    base = leader_config()
    search = dataclasses.replace(
        base.search, num_scenarios=config.num_scenarios, max_depth=config.max_depth,
        discount=config.gamma, time_budget_s=config.time_budget_s, max_trials=config.max_trials,
    )  # fmt: skip
    return dataclasses.replace(base, search=search, seed=config.seed)


def _identity(config: TrainConfig, settings: LeaderSettings) -> dict[str, Any]:
    return {"train": config.identity(), "leader": config_to_dict(settings)}


def train_leader(
    config: TrainConfig,
    settings: LeaderSettings | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: Callable[[EpisodeLog], None] | None = None,
    processes: bool = True,
) -> LeaderResult:
    """Train LEADER's generator and critic for ``config.episodes`` episodes (see the
    module docstring). ``processes=False`` drives the rounds of ``num_collectors > 1``
    in this process (the same run; tests).

    Raises:
        RunExistsError: the folder holds a run and neither ``resume`` nor ``overwrite``.
        FileNotFoundError: ``resume`` without a checkpoint.
        CheckpointMismatchError: resuming a run of another config or settings.
        ValueError: ``config.method`` is not ``"leader"``; both ``resume`` and ``overwrite``;
            Ray, or ``direct`` with several collectors.
    """
    run_dir, workers = open_run(config, "leader", resume, overwrite, extra_files=(REPLAY_NAME,))
    settings = settings or LeaderSettings()
    with torch_threads(config.threads):
        return _train(config, settings, run_dir, resume, progress, workers, processes)


class LeaderEpisodes:
    """An :class:`~hyplan.learning.episode_pool.EpisodeJob`: LEADER's agent (the given
    generator weights, exploration noise) drives episode ``e`` (scene ``order[e % len]``,
    seed ``seed + e``); returns ``(scene_id, outcome, samples)``."""

    def __init__(self, config: TrainConfig, settings: LeaderSettings) -> None:
        self.config, self.settings = config, settings

    def setup(self) -> None:
        self.net = LeaderNet(self.settings.net).eval()
        self.sim = Simulator(self.config.sim_config())
        self.agent = LeaderAgent(
            self.net, planner_config(self.config), self.sim.config,
            explore_sigma=self.settings.explore_sigma, collect=True,
        )  # fmt: skip
        self.order = scene_order(self.config)

    def __call__(self, weights: Mapping[str, torch.Tensor], e: int
                 ) -> tuple[str, EpisodeOutcome, list[LeaderSample]]:  # fmt: skip
        self.net.load_state_dict(weights)
        self.net.eval()
        scene = self.order[e % len(self.order)]
        self.agent.samples = []
        out = run_episode(self.sim, scene, self.agent, seed=self.config.seed + e)
        return scene.scene_id, out, self.agent.samples


def _train(
    config: TrainConfig,
    settings: LeaderSettings,
    run_dir: Path,
    resume: bool,
    progress: Callable[[EpisodeLog], None] | None,
    workers: int = 1,
    processes: bool = True,
) -> LeaderResult:
    torch.manual_seed(config.seed)
    net = LeaderNet(settings.net)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    counters = {"episodes": 0, "decisions": 0, "samples": 0, "updates": 0, "wall_ms": 0}
    buffer = ReplayBuffer(settings.buffer_size)
    run = BaselineRun(config, run_dir, net, settings.net, LEADER_KIND, optimizer, counters,
                      "identity", _identity(config, settings), "leader_settings", settings,
                      progress)  # fmt: skip
    if resume:
        run.resume()
        if (run_dir / REPLAY_NAME).exists():
            buffer.load(torch.load(run_dir / REPLAY_NAME, weights_only=True))

    def save() -> None:
        torch.save(buffer.state(), run_dir / (REPLAY_NAME + ".tmp"))
        (run_dir / (REPLAY_NAME + ".tmp")).replace(run_dir / REPLAY_NAME)
        run.save()

    done = counters["episodes"] >= config.episodes
    with EpisodePool(LeaderEpisodes(config, settings), workers, processes and not done,
                     config.threads) as pool:  # fmt: skip
        while not done:
            e0 = counters["episodes"]
            todo, results, share = pool.next_round(net.state_dict(), e0, config.episodes)
            for e, (scene_id, out, samples) in zip(todo, results, strict=True):
                t_up = time.perf_counter()
                buffer.add(samples)
                losses = _update(net, optimizer, buffer, config, settings, e)
                counters["episodes"] += 1
                counters["decisions"] += out.steps
                counters["samples"] += len(samples)
                counters["updates"] += settings.steps_per_episode if losses else 0
                values = [smp.value for smp in samples]
                run.log(EpisodeLog(
                    episode=counters["episodes"], scene_id=scene_id, ret=out.ret,
                    length=out.steps, crash=out.crash, near_miss=out.near_miss, goal=out.goal,
                    wall_s=share + time.perf_counter() - t_up, losses=losses,
                    planner={**out.effort, "fallbacks": float(out.fallbacks)},
                    value_mean=float(np.mean(values)) if values else None,
                ))  # fmt: skip
            done = counters["episodes"] >= config.episodes or run.out_of_time()
            if done or checkpoint_due(e0, counters["episodes"], config.checkpoint_every):
                save()
    if not run.checkpoint.exists():  # episodes == 0: still leave a loadable checkpoint
        save()
    return finish_run(run_dir, counters, run.logs)


def _update(
    net: LeaderNet,
    optimizer: torch.optim.Optimizer,
    buffer: ReplayBuffer,
    config: TrainConfig,
    settings: LeaderSettings,
    episode: int,
) -> dict[str, float]:
    """``steps_per_episode`` min-max steps on minibatches drawn with a generator seeded by
    the episode (a resumed run draws the same ones); the steps' mean losses."""
    n = len(buffer)
    if n < settings.min_buffer:
        return {}
    rng = np.random.default_rng([config.seed, episode, 0x1EAD])
    net.train()
    sums: dict[str, float] = {}
    for _ in range(settings.steps_per_episode):
        idx = rng.integers(0, n, size=min(settings.batch_size, n))
        inputs, w_used, target = buffer.batch(idx)
        out = update_step(
            net, optimizer, inputs, w_used, target, settings.kl_coef, config.max_grad_norm
        )
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + v / settings.steps_per_episode
    net.eval()
    return sums


def run_from_cli(
    config: TrainConfig,
    resume: bool = False,
    overwrite: bool = False,
    overrides: Mapping[str, str] | None = None,
) -> int:
    """``hyplan train --method leader [--set FIELD=VALUE ...]``: train with
    :class:`LeaderSettings` (the defaults, ``overrides`` applied), print a summary; 0, or 2
    with a message (:func:`~hyplan.learning.baseline_run.run_baseline_cli`)."""

    def line(log: EpisodeLog) -> str:
        loss = log.losses.get("loss_critic")
        return (f"leader episode {log.episode}/{config.episodes} {log.scene_id}: ret "
                f"{log.ret:.2f} crash {int(log.crash)} goal {int(log.goal)} critic loss "
                f"{'-' if loss is None else f'{loss:.4f}'} ({log.wall_s:.1f} s)")  # fmt: skip

    def summary(res: TrainResult) -> int:
        eps = res.episodes
        n = max(len(eps), 1)
        print(
            f"leader: {res.counters['episodes']} episodes in total ({len(eps)} this call), "
            f"{res.counters['samples']} recorded decisions, {res.counters['updates']} min-max "
            f"steps; this call: crash {100 * sum(e.crash for e in eps) / n:.0f} %, goal "
            f"{100 * sum(e.goal for e in eps) / n:.0f} %, {sum(e.wall_s for e in eps):.0f} s\n"
            f"checkpoint {res.checkpoint}\nlog {res.log}"
        )
        return 0

    return run_baseline_cli(
        config, resume, overwrite, overrides, LeaderSettings,
        lambda settings, show: train_leader(config, settings, resume=resume,
                                            overwrite=overwrite, progress=show),
        print_lines(line), summary,
    )  # fmt: skip
