"""HyLEAR at test: the trained SAC actor drives alone, greedily (Gupta and Klusch 2023;
REFERENCE.md 7).

IS-DESPOT only guides HyLEAR's training (:mod:`hyplan.learning.hylear`); at test the
actor's argmax picks the speed action and the shared perception pipeline gives the
intention image and the steering, exactly as for the NavPPO / NavA2C learners:
:class:`HyLEARAgent` is a :class:`~hyplan.agents.learners.LearnerAgent` over the actor
(:class:`hyplan.models.hylear.HyLEARActor` has the learner's evaluation entry point; no
recurrent state, no value: the shipped checkpoint holds the actor only), with sampling
off. ``r_{t-1}`` in ``x_in`` is rebuilt with the training reward's terms
(:func:`~hyplan.agents.learners.observed_prev_reward`).
"""

from __future__ import annotations

from pathlib import Path

from calibration.store import major_minor
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.sim import Simulator
from hyplan.agents.learners import LearnerAgent, checkpoint_path
from hyplan.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    code_version,
    load_checkpoint,
)
from hyplan.models.hylear import ACTOR_KIND, HyLEARActor, HyLEARNetConfig

__all__ = ["HyLEARAgent", "load_hylear_actor", "make_hylear"]


def load_hylear_actor(
    path: str | Path | None = None, config: HyLEARNetConfig | None = None
) -> HyLEARActor:
    """The trained HyLEAR actor in evaluation mode.

    Args:
        path: the checkpoint (default: the shipped ``hyplan/checkpoints/hylear.pt``), kind
            ``"hylear/actor"`` (written by :func:`hyplan.learning.hylear.export_checkpoint`).
        config: the expected network sizes (default: ``HyLEARNetConfig()``).

    Raises:
        CheckpointError: no file at ``path`` (the message names it and how to make one).
        CheckpointMismatchError: another kind, network config or code major.minor version.
    """
    path = Path(path) if path is not None else checkpoint_path("hylear")
    if not path.exists():
        raise CheckpointError(
            f"no HyLEAR checkpoint {path}; train one with `hyplan train --method hylear` "
            "and export it with hyplan.learning.hylear.export_checkpoint"
        )
    cfg = config or HyLEARNetConfig()
    ckpt = load_checkpoint(path, config=cfg, kind=ACTOR_KIND, allow_version_mismatch=True)
    running = code_version()
    if major_minor(ckpt.code_version) != major_minor(running):
        raise CheckpointMismatchError(
            path, [("code_version (major.minor)", ckpt.code_version, running)]
        )
    actor = HyLEARActor(cfg)
    actor.load_state_dict(ckpt.model, strict=True)
    actor.eval()
    # Table I's "training days": the wall time the training took.
    actor.training_days = float(ckpt.counters.get("wall_ms", 0)) / 86_400_000.0
    actor.train_reward = str(ckpt.extra.get("train_config", {}).get("reward", "hybrid"))
    return actor


class HyLEARAgent(LearnerAgent):
    """The greedy HyLEAR actor with pipeline steering (``name = "hylear"``).

    Args:
        actor: the trained actor (:func:`load_hylear_actor`).
        sim_config: the simulator's configuration (ego geometry, reward terms).
    """

    def __init__(self, actor: HyLEARActor, sim_config: SimConfig = DEFAULT_CONFIG) -> None:
        super().__init__(actor, "hylear", sim_config, sample=False)  # type: ignore[arg-type]


def make_hylear(sim: Simulator) -> HyLEARAgent:
    """The registry's factory: :class:`HyLEARAgent` with the shipped weights."""
    agent = HyLEARAgent(load_hylear_actor(), sim.config)
    agent.files["checkpoint"] = checkpoint_path("hylear")
    return agent
