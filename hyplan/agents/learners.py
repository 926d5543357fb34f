"""The NavPPO and NavA2C learners at evaluation, and the shipped weights (paper Sect. IV).

:class:`LearnerAgent` (REFERENCE.md section 7): the shared perception pipeline gives the
intention image and the steering angle; the NavPPO actor, run step by step with its LSTM
state carried between decisions, picks the speed action greedily (argmax of the logits).
It is observation-only: it reads the visible exo positions and their history, the ego's
state and the scene's layout, never an exo agent's hidden fields.

``x_in``'s previous reward: see :func:`observed_prev_reward`; at the start of an episode it
is 0, as in the env.

Shipped weights (``hyplan/checkpoints/<method>.pt``) are loaded by :func:`load_network`:
the NavPPO config must equal the running one field by field, and the code version is
compared by major.minor only (a patch release keeps the weights usable); either mismatch
raises :class:`hyplan.checkpoint.CheckpointMismatchError` naming the difference.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from calibration.store import major_minor
from envs.actions import Action
from envs.config import DEFAULT_CONFIG, RewardConfig, SimConfig
from envs.scenarios import Scene
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, Decision, scene_seed
from hyplan.checkpoint import CheckpointMismatchError, code_version, load_checkpoint
from hyplan.models.navppo import NavPPO, NavPPOConfig, build_x_in
from planners.pipeline import PerceptionPipeline, PipelineConfig

__all__ = [
    "CHECKPOINT_DIR",
    "LearnerAgent",
    "calibration_path",
    "checkpoint_path",
    "load_network",
    "make_learner",
    "observed_prev_reward",
    "trained_reward_config",
]

CHECKPOINT_DIR = Path(__file__).resolve().parents[1] / "checkpoints"


def checkpoint_path(method: str) -> Path:
    """The shipped checkpoint of ``method`` ("navppo", "nava2c", "hyplan")."""
    return CHECKPOINT_DIR / f"{method}.pt"


def calibration_path(critic: str, mapping: str = "relative") -> Path:
    """The CRUDE calibration file of a shipped critic (written by ``hyplan calibrate``, read
    by HyPlan's deployment planner): ``<critic>.crude.json`` for getConfidence's default
    ``"relative"`` mapping, ``<critic>.<mapping>.crude.json`` for another
    (:data:`calibration.confidence.MAPPINGS`)."""
    return CHECKPOINT_DIR / (f"{critic}.crude.json" if mapping == "relative"
                             else f"{critic}.{mapping}.crude.json")  # fmt: skip


def load_network(
    method: str, path: str | Path | None = None, config: NavPPOConfig | None = None
) -> NavPPO:
    """The trained NavPPO of ``method`` in evaluation mode (MC dropout off).

    Args:
        method: which training produced the weights (the checkpoint ``kind`` is
            ``"navppo/<method>"``).
        path: the checkpoint (default: the shipped one).
        config: the expected network config (default: ``NavPPOConfig()``).

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        CheckpointMismatchError: another config, kind or code major.minor version.
    """
    path = Path(path) if path is not None else checkpoint_path(method)
    if not path.exists():
        raise FileNotFoundError(
            f"no checkpoint {path}; train one with `hyplan train --method {method}`"
        )
    cfg = config or NavPPOConfig()
    net = NavPPO(cfg)
    ckpt = load_checkpoint(
        path, config=cfg, kind=f"navppo/{method}", allow_version_mismatch=True
    )
    running = code_version()
    if major_minor(ckpt.code_version) != major_minor(running):
        raise CheckpointMismatchError(
            path, [("code_version (major.minor)", ckpt.code_version, running)]
        )
    net.load_state_dict(ckpt.model, strict=True)
    net.eval()
    net.set_mc_dropout(False)
    # Table I's "training days": the wall time the checkpoint's training took.
    net.training_days = float(ckpt.counters.get("wall_ms", 0)) / 86_400_000.0
    # The reward it learned from (TrainConfig.reward): its r_{t-1} input's terms.
    net.train_reward = str(ckpt.extra.get("train_config", {}).get("reward", "hybrid"))
    return net


def trained_reward_config(net: NavPPO, sim_config: SimConfig) -> SimConfig:
    """``sim_config`` with the reward ``net`` was trained on (``net.train_reward``, set by
    :func:`load_network` from the checkpoint's training config and by the training; a
    network without one: the hybrid default). A network's ``r_{t-1}`` input is rebuilt
    with these terms, as it saw them in training."""
    return replace(sim_config, reward=RewardConfig.named(getattr(net, "train_reward", "hybrid")))


def observed_prev_reward(sim_config: SimConfig, speed_mps: float, prev_acc: int) -> float:
    """``r_{t-1}`` as far as the ego can observe it: speed term and action cost.

    The episode loop does not hand the reward to an agent, so a learned agent rebuilds the
    part it can observe from the current speed and its previous action, with the env's own
    terms (``envs.config.RewardConfig.speed_term`` and ``action_cost``: in the hybrid
    reward a cost for ACCELERATE only); the near-miss, crash and goal terms are left out.
    """
    rw, v_max = sim_config.reward, sim_config.ego.max_speed_mps
    return float(rw.speed_term(speed_mps, v_max) - rw.action_cost(prev_acc))


class LearnerAgent:
    """NavPPO / NavA2C at evaluation: the speed action sampled from the actor, steering
    from the pipeline.

    Args:
        net: the trained network (see :func:`load_network`).
        name: the method's name in the results.
        sim_config: the simulator's configuration (ego geometry, reward weights).
        sample: sample the action from the actor's policy, seeded per episode (the
            default: the reference evaluates its learners so, ``Categorical(prob).sample()``
            in Carla-CTS02's ``eval_a2c.py``, and the trained policies are stochastic: the
            greedy NavPPO of issue 10 waits at the start of every calibration S9 scene);
            False takes the argmax.
        seed: seed of the sampling.
    """

    warm_up_act = True  # the episode loop's warm_up runs one untimed act first

    def __init__(
        self, net: NavPPO, name: str, sim_config: SimConfig = DEFAULT_CONFIG,
        sample: bool = True, seed: int = 0,
    ) -> None:  # fmt: skip
        self.name = name
        self.net = net
        self.sim_config = sim_config
        self.training_days: float | None = getattr(net, "training_days", None)
        self.sample = sample
        self.action_rule = "sampled from the actor" if sample else "argmax"
        self.files: dict[str, Path] = {}  # the files it loaded, by role (open_run records)
        self.seed = seed
        self._episode = 0
        self._gen = torch.Generator().manual_seed(seed)
        self.pipeline = PerceptionPipeline(PipelineConfig(render_image=True), sim_config)
        self.prev_reward_config = trained_reward_config(net, sim_config)
        self._start_episode()

    def _start_episode(self) -> None:
        self.steps = 0
        self.prev_acc = int(Action.MAINTAIN)
        self.hidden = self.net.initial_state(1)

    def reset(self, scene: Scene | None = None, seed: int | None = None) -> None:
        self.pipeline.reset()
        self._start_episode()
        base = self.seed if seed is None else seed
        # With a scene: the scene's own seed (order-free, so parallel runs agree); without
        # one (a TorchRL policy's slot): a new seed per episode.
        self._gen.manual_seed(scene_seed(base, scene) if scene is not None
                              else base + 1000003 * self._episode)  # fmt: skip
        self._episode += 1

    @torch.no_grad()
    def act(self, obs: AgentObservation) -> Decision:
        p = self.pipeline.perceive(
            obs.family, obs.ego, obs.exo_pos, obs.exo_visible, obs.exo_hist,
            obs.exo_hist_visible,
        )  # fmt: skip
        assert p.image is not None
        speed = obs.speed_mps
        if obs.prev_reward is not None:
            prev_reward = float(obs.prev_reward)
        elif self.steps == 0:
            prev_reward = 0.0
        else:
            prev_reward = observed_prev_reward(self.prev_reward_config, speed, self.prev_acc)
        prev_acc = int(self.prev_acc if obs.prev_acc is None else obs.prev_acc)
        hidden = self.hidden
        if obs.recurrent is not None:
            hidden = (obs.recurrent[0][None], obs.recurrent[1][None])
        x_in = build_x_in(
            torch.tensor([prev_reward]), torch.tensor([prev_acc]), torch.tensor([speed])
        )
        ev, self.hidden = self.net.evaluate_nodes_with_state(
            torch.from_numpy(np.ascontiguousarray(p.image))[None], x_in, hidden, 1
        )
        probs = torch.softmax(ev.logits[0], -1)
        if self.sample:
            acc = int(torch.multinomial(probs, 1, generator=self._gen))
        else:
            acc = int(torch.argmax(ev.logits[0]))
        self.prev_acc = acc
        self.steps += 1
        return Decision(
            acc, float(p.steer), image=p.image,
            paths={"exo": np.nan_to_num(np.asarray(p.exo_paths, float)),
                   "ego": np.asarray(p.planned_path, float)[:, :2]},
            value=float(ev.value_mean[0]), pi=probs.numpy(),
            fallback="; ".join(p.fallbacks) if p.fallbacks else None,
        )  # fmt: skip


def make_learner(method: str):
    """The registry's factory of a learner with its shipped weights ("navppo", "nava2c")."""

    def factory(sim: Simulator) -> LearnerAgent:
        agent = LearnerAgent(load_network(method), method, sim.config)
        agent.files["checkpoint"] = checkpoint_path(method)
        return agent

    factory.__name__ = f"make_{method}"
    return factory


make_navppo = make_learner("navppo")
make_nava2c = make_learner("nava2c")
