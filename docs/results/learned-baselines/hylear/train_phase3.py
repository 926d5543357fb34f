"""HyLEAR's third training phase (docs/baselines/hylear.md), from the repository root:

    nohup nice -n 5 .venv/bin/python docs/results/learned-baselines/hylear/train_phase3.py \
        > logs/hylear_phase3.log 2>&1 &

Phase 2 (train_phase2.py) left a critic whose greedy action drives (argmax of the smaller
twin Q: 5 of 9 calibration goals, diagnose in the doc) and an actor collapsed onto MAINTAIN
(a saturated softmax gets almost no gradient towards the other actions). This phase starts
from phase 2's twin Q networks and targets with a *fresh* actor (``reinit_actor``), keeps
the 10-step returns and the learner's own action in the unguided 20 %, fixes the
temperature at 0.005 (the softmax of Q / alpha stays far from saturation at the Q
differences of about 0.02 seen at 0 m/s, and the entropy bonus stays below the step
costs), and guides the way the reference trained HyLEAR: the planner's action while an exo
agent is visible, ACCELERATE otherwise (``unobserved="accelerate"``).
Export: ``export_checkpoint(runs/train/hylear_phase3/checkpoint.pt,
runs/train/hylear_phase3/actor.pt, earlier=[phase 2, phase 1])``.
"""

from hyplan.learning.config import TrainConfig
from hyplan.learning.hylear import HyLEARSettings, train_hylear
from hyplan.learning.loop import EpisodeLog

config = TrainConfig(
    method="hylear", episodes=100_000, max_wall_s=1500, reward="reference",
    num_scenarios=100, max_trials=8, checkpoint_every=25, record=False, threads=1,
    seed=2, out_dir="runs/train/hylear_phase3",
    init_from="runs/train/hylear_phase2/checkpoint.pt",
)  # fmt: skip
settings = HyLEARSettings(
    otherwise="learner", warmup_steps=0, n_step=10, fixed_alpha=True, alpha_init=0.005,
    target_entropy_ratio=0.5, unobserved="accelerate", reinit_actor=True,
)  # fmt: skip


def progress(log: EpisodeLog) -> None:
    if log.episode % 10 == 0:
        print(f"episode {log.episode}: ret {log.ret:.2f} crash {log.crash} goal {log.goal} "
              f"{log.planner} {log.losses}", flush=True)  # fmt: skip


if __name__ == "__main__":
    res = train_hylear(config, settings, progress=progress)
    print(res.counters)
