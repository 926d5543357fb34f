"""Train your own policy on ``envs.CTS2Env`` with TorchRL's stock PPO, then evaluate it with
``hyplan evaluate`` as an agent registered from outside the package.

The pieces are TorchRL's own: ``Collector`` steps a batch of scenes with the policy,
``GAE`` computes the advantages, ``ClipPPOLoss`` is the PPO objective. The policy is a small
MLP over five hand-made features (the ego's speed and the nearest visible road user in the
ego's frame) that picks the speed action (DECELERATE, MAINTAIN, ACCELERATE); the steering
follows the route with pure pursuit, as the project's learners do.

After training, ``PPOAgent`` wraps the same actor in the agent protocol
(``hyplan.agents.base.Agent``: ``reset`` and ``act``), one line puts its factory in the
registry (``hyplan.agents.registry.AGENTS``), and ``hyplan evaluate`` runs it on benchmark
scenes: one MCAP file per episode, the table printed, ``hyplan metrics`` / ``hyplan view``
on the run folder as for every built-in method.

    python examples/train_ppo.py --out runs/my_ppo                 # about ten minutes
    python examples/train_ppo.py --out runs/my_ppo --iterations 2 --num-scenes 4 \\
        --rollout-len 16 --eval-scenario S4 --eval-limit 1         # seconds (the tests)
    python examples/train_ppo.py --out runs/my_ppo --weights runs/my_ppo/policy.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from envs import DEFAULT_CONFIG, FAMILIES, CTS2Env, Ego, layout, pure_pursuit
from envs.config import RewardConfig
from hyplan.agents.base import AgentObservation, Decision, scene_seed

OBS_KEYS = ["ego", "exo_pos", "exo_visible"]  # the CTS2Env keys the networks read
NUM_FEATURES = 4
V_MAX = DEFAULT_CONFIG.ego.max_speed_mps


def features(ego: torch.Tensor, exo_pos: torch.Tensor, exo_visible: torch.Tensor) -> torch.Tensor:
    """``[*, 4]``: speed / v_max, whether a road user is seen, and the nearest one's position
    along and across the ego's heading (scaled to about [-1, 1]).

    ``ego``: ``[*, len(Ego)]``; ``exo_pos``: ``[*, N, 2]`` m; ``exo_visible``: ``[*, N]``.
    One function for the env's tensordicts (training) and the agent's observation (evaluation).
    """
    rel = exo_pos - ego[..., None, Ego.X:Ego.Y + 1]
    yaw = ego[..., Ego.YAW, None]
    along = torch.cos(yaw) * rel[..., 0] + torch.sin(yaw) * rel[..., 1]
    across = -torch.sin(yaw) * rel[..., 0] + torch.cos(yaw) * rel[..., 1]
    dist = torch.where(exo_visible, rel.norm(dim=-1), torch.full_like(along, math.inf))
    nearest = dist.argmin(dim=-1, keepdim=True)
    seen = torch.isfinite(dist.min(dim=-1).values)
    return torch.stack([
        ego[..., Ego.SPEED] / V_MAX,
        seen.float(),
        torch.where(seen, along.gather(-1, nearest)[..., 0] / 50.0, 1.0),
        torch.where(seen, across.gather(-1, nearest)[..., 0] / 10.0, 0.0),
    ], dim=-1)


class PolicyNet(nn.Module):
    """Observation keys -> logits ``[*, 3]`` of the speed action."""

    def __init__(self, hidden: int = 64) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(NUM_FEATURES, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 3))

    def forward(self, ego, exo_pos, exo_visible):
        return self.mlp(features(ego, exo_pos, exo_visible))


class ValueNet(nn.Module):
    """Observation keys -> the state value ``[*, 1]`` (the critic of GAE and PPO)."""

    def __init__(self, hidden: int = 64) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(NUM_FEATURES, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 1))

    def forward(self, ego, exo_pos, exo_visible):
        return self.mlp(features(ego, exo_pos, exo_visible))


# Every family's route, padded with its last point, indexed by the env's layout_id.
_ROUTES = [layout(name).route for name in FAMILIES]
ROUTES = np.stack([np.concatenate([r, np.repeat(r[-1:], max(map(len, _ROUTES)) - len(r), 0)])
                   for r in _ROUTES])


class SteerAlongRoute(nn.Module):
    """``(ego [*, 6], layout_id [*]) -> steer [*, 1]``: pure pursuit along the route."""

    def forward(self, ego, layout_id):
        flat = ego.reshape(-1, ego.shape[-1]).double().numpy()
        routes = ROUTES[layout_id.reshape(-1).numpy()]
        steer = pure_pursuit(flat, routes, DEFAULT_CONFIG.ego)
        return torch.as_tensor(steer, dtype=torch.float32).reshape(*ego.shape[:-1], 1)


def make_modules(net: PolicyNet) -> tuple[ProbabilisticActor, ValueOperator]:
    """The actor over ``net`` (samples ``acc``, writes ``acc_log_prob``) and a critic."""
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=OBS_KEYS, out_keys=["logits"]),
        in_keys=["logits"], out_keys=["acc"],
        distribution_class=torch.distributions.Categorical, return_log_prob=True,
    )
    critic = ValueOperator(ValueNet(), in_keys=OBS_KEYS)  # writes "state_value"
    return actor, critic


def train(out: Path, iterations: int, num_scenes: int, rollout_len: int, epochs: int = 4,
          minibatch: int = 256, lr: float = 3e-4, seed: int = 0) -> Path:
    """PPO on the train split of every benchmark family; saves the policy's weights."""
    torch.manual_seed(seed)
    # The reference's per-step reward, which the project's learners train with: under the
    # benchmark's hybrid reward a policy learns sooner to stand still than to drive.
    config = dataclasses.replace(DEFAULT_CONFIG, reward=RewardConfig.reference())
    env = CTS2Env(split="train", num_scenes=num_scenes, shuffle=True, seed=seed, config=config)
    net = PolicyNet()
    actor, critic = make_modules(net)
    # What the collector runs: the actor picks acc, pure pursuit adds steer.
    policy = TensorDictSequential(
        actor, TensorDictModule(SteerAlongRoute(), in_keys=["ego", "layout_id"],
                                out_keys=["steer"]))
    frames = num_scenes * rollout_len
    # The policy keeps no recurrent state, so the env needs no InitTracker or primer
    # transforms: say so (TorchRL 0.15 warns that v0.16 will add them when not told).
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * iterations,
                          auto_register_policy_transforms=False)
    advantage = GAE(gamma=0.98, lmbda=0.95, value_network=critic)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01)
    # The env's action is a composite (acc, steer): PPO's ratio is over acc alone.
    loss.set_keys(action="acc", sample_log_prob="acc_log_prob")
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    for it, batch in enumerate(collector):  # batch: [num_scenes, rollout_len]
        with torch.no_grad():
            advantage(batch)  # writes "advantage" and "value_target"
        flat = batch.reshape(-1)
        for _ in range(epochs):
            for idx in torch.randperm(flat.numel()).split(minibatch):
                terms = loss(flat[idx])
                total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optim.step()
        done = batch["next", "done"]
        crashes = batch["next", "events", "crash"][done].float()
        print(f"iteration {it + 1}/{iterations}: mean reward "
              f"{batch['next', 'reward'].mean():.3f}, {int(done.sum())} episodes ended, "
              f"crash {100 * crashes.mean().nan_to_num():.0f} % of them")
    collector.shutdown()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "policy.pt"
    torch.save(net.state_dict(), path)
    return path


class PPOAgent:
    """The trained policy as an agent (``hyplan.agents.base.Agent``), for the episode loop."""

    name = "my_ppo"

    def __init__(self, weights: Path) -> None:
        self.net = PolicyNet()
        self.net.load_state_dict(torch.load(weights, weights_only=True))
        self.rng = np.random.default_rng(0)

    def reset(self, scene=None, seed=None) -> None:
        # One generator per episode from the run's seed and the scene, as the project's
        # learners do: an episode's actions do not depend on the episodes run before it
        # (a parallel or resumed evaluation gives the same results).
        self.rng = np.random.default_rng(scene_seed(seed or 0, scene) if scene else seed)

    @torch.no_grad()
    def act(self, obs: AgentObservation) -> Decision:
        logits = self.net(torch.as_tensor(obs.ego, dtype=torch.float32),
                          torch.as_tensor(obs.exo_pos, dtype=torch.float32),
                          torch.as_tensor(obs.exo_visible, dtype=torch.bool))
        pi = torch.softmax(logits, -1).double().numpy()
        acc = int(self.rng.choice(len(pi), p=pi / pi.sum()))  # sampled, as in training
        steer = pure_pursuit(obs.ego[None].astype(np.float64), obs.route[None],
                             DEFAULT_CONFIG.ego)
        return Decision(acc, float(steer[0]), pi=pi)


WEIGHTS: Path | None = None
"""Where :func:`make_agent` loads the policy from (set by :func:`main`)."""


def make_agent(sim) -> PPOAgent:
    """The registry's factory: ``Simulator -> Agent``."""
    if WEIGHTS is None:
        raise RuntimeError("no weights: train first, or pass --weights")
    return PPOAgent(WEIGHTS)


def register() -> None:
    """Put ``my_ppo`` in the registry: a ``"module:function"`` string, imported on first use.

    ``__name__`` is ``"__main__"`` when this file runs as a script and
    ``"examples.train_ppo"`` when it is imported; either names this very module. The
    registry is a dict in this process: an agent registered here is known to the commands
    run here (``hyplan.cli.main``), evaluation workers of ``--workers N`` included only if
    they can import the same module (run from the repository root).
    """
    from hyplan.agents.registry import AGENTS

    AGENTS[PPOAgent.name] = f"{__name__}:make_agent"


def main(argv: list[str] | None = None) -> int:
    global WEIGHTS
    p = argparse.ArgumentParser(description="PPO on CTS2Env, then `hyplan evaluate`.")
    p.add_argument("--out", type=Path, default=Path("runs/my_ppo"))
    p.add_argument("--iterations", type=int, default=30, help="collector batches")
    p.add_argument("--num-scenes", type=int, default=16, help="scenes stepped together")
    p.add_argument("--rollout-len", type=int, default=64, help="steps per scene per batch")
    p.add_argument("--weights", type=Path, help="skip training: evaluate these weights")
    p.add_argument("--eval-scenario", action="append",
                   help="family to evaluate on, repeatable (default: all nine)")
    p.add_argument("--eval-limit", type=int, default=4, help="test scenes per family")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    WEIGHTS = args.weights or train(args.out, args.iterations, args.num_scenes,
                                    args.rollout_len, seed=args.seed)
    print(f"policy weights: {WEIGHTS}")
    register()
    # `hyplan evaluate`, run in this process, where the registry now holds my_ppo.
    from hyplan.cli import main as hyplan

    scenarios = [a for s in args.eval_scenario or [] for a in ("--scenario", s)]
    return hyplan(["evaluate", "--agent", PPOAgent.name, *scenarios, "--split", "test",
                   "--limit", str(args.eval_limit), "--seed", str(args.seed),
                   "--out", str(args.out / "eval")])


if __name__ == "__main__":
    raise SystemExit(main())
