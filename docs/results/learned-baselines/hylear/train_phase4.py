"""HyLEAR's fourth training phase (docs/baselines/hylear.md), from the repository root:

    nohup nice -n 5 .venv/bin/python docs/results/learned-baselines/hylear/train_phase4.py \
        > logs/hylear_phase4.log 2>&1 &

Phases 2 and 3 ended with the actor saturated on one action (phase 2 MAINTAIN, phase 3
ACCELERATE everywhere: entropy 2e-4 nats): with a fixed small temperature the softmax
saturates within a few hundred updates and then gets almost no gradient from the critic.
This phase starts again from phase 2's twin Q networks (its critic's greedy action reached
16 of 27 calibration goals) with a fresh actor (``reinit_actor``), and *learns* the
temperature towards a target entropy of 0.3 log 3 = 0.33 nats with its own learning rate
(``alpha_lr`` 3e-3, ten times the network's, so that alpha can rise within a few hundred
updates when the policy collapses); 10-step returns, the learner's own action in the
unguided 20 %, the planner's guidance everywhere (as phase 2).
Export: ``export_checkpoint(runs/train/hylear_phase4/checkpoint.pt,
runs/train/hylear_phase4/actor.pt, earlier=[phase 1, phase 2])``.
"""

from hyplan.learning.config import TrainConfig
from hyplan.learning.hylear import HyLEARSettings, train_hylear
from hyplan.learning.loop import EpisodeLog

config = TrainConfig(
    method="hylear", episodes=100_000, max_wall_s=1500, reward="reference",
    num_scenarios=100, max_trials=8, checkpoint_every=25, record=False, threads=1,
    seed=3, out_dir="runs/train/hylear_phase4",
    init_from="runs/train/hylear_phase2/checkpoint.pt",
)  # fmt: skip
settings = HyLEARSettings(
    otherwise="learner", warmup_steps=0, n_step=10, alpha_init=0.01,
    target_entropy_ratio=0.3, alpha_lr=3e-3, reinit_actor=True,
)  # fmt: skip


def progress(log: EpisodeLog) -> None:
    if log.episode % 10 == 0:
        print(f"episode {log.episode}: ret {log.ret:.2f} crash {log.crash} goal {log.goal} "
              f"{log.planner} {log.losses}", flush=True)  # fmt: skip


if __name__ == "__main__":
    res = train_hylear(config, settings, progress=progress)
    print(res.counters)
