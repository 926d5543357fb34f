"""A diagnostic (docs/baselines/hylear.md): drive greedily on a HyLEAR run's *critic*, the
argmax of the smaller of the twin Q values, instead of its actor. From the repository root:

    .venv/bin/python docs/results/learned-baselines/hylear/critic_greedy.py RUN_CHECKPOINT [LIMIT]

``LIMIT`` stratified calibration scenes per family (default 3: 27 scenes), one torch thread,
the evaluation reward. Prints one line per episode and the goal and crash rates. HyLEAR
itself drives with its actor; this tells whether a collapsed actor hides a critic whose
greedy policy drives.
"""

import sys

import numpy as np
import torch

from envs.config import RewardConfig
from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents.hylear import HyLEARAgent
from hyplan.analysis.acceptance import measure_episodes
from hyplan.checkpoint import config_from_dict, load_checkpoint
from hyplan.learning.hylear import HyLEARSettings, make_loss
from hyplan.models.hylear import RUN_KIND, HyLEARActor


def main() -> None:
    torch.set_num_threads(1)
    ckpt = load_checkpoint(sys.argv[1], kind=RUN_KIND, allow_version_mismatch=True)
    settings = config_from_dict(HyLEARSettings, ckpt.extra["hylear"])
    loss = make_loss(settings, 0.98)
    loss.load_state_dict(ckpt.model, strict=True)
    params = loss.qvalue_network_params

    class MinQ(HyLEARActor):
        """Logits = min_j Q_j(s, .): the greedy action is the critic's."""

        def forward(self, image: torch.Tensor, x_in: torch.Tensor) -> torch.Tensor:
            qs = []
            for j in range(params.shape[0]):
                with params[j].to_module(loss.qvalue_network):
                    qs.append(loss.qvalue_network.module(image, x_in))
            return torch.stack(qs).min(0).values

    actor = MinQ(settings.net).eval()
    actor.train_reward = "reference"
    sim = Simulator()
    pool = scenes(None, "calibration", int(sys.argv[2]) if len(sys.argv) > 2 else 3)
    ms = measure_episodes(HyLEARAgent(actor, sim.config), pool, sim,
                          g_reward=RewardConfig.reference())  # fmt: skip
    for m in ms:
        print(m.scene_id, "crash", m.crash, "goal", m.goal, "decisions", len(m.returns))
    print(f"{len(ms)} scenes: goal {100 * np.mean([m.goal for m in ms]):.1f} %, "
          f"crash {100 * np.mean([m.crash for m in ms]):.1f} %")


if __name__ == "__main__":
    main()
