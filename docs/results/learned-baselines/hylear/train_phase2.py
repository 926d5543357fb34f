"""HyLEAR's second training phase (docs/baselines/hylear.md), from the repository root:

    nohup nice -n 10 .venv/bin/python docs/results/learned-baselines/hylear/train_phase2.py \
        > logs/hylear_phase2.log 2>&1 &

It starts from the phase-1 run (train.py: runs/train/hylear/checkpoint.pt; actor, twin Q,
targets) with the same guidance probability (the planner's action 0.8 of the time; no
warm-up), the same trial-capped planner and reward, and three named deviations from the
default HyLEARSettings: the other 20 % are the learner's own sampled actions
(``otherwise="learner"``, so that it sees what standing still costs), 10-step returns
(``n_step=10``: the goal's value reaches the start in a few updates instead of ~50), and a
fixed temperature of 0.002 (``fixed_alpha``: phase 1's alpha 0.03 paid an entropy bonus per
decision larger than the step costs, which made long episodes worth more than the goal).
Its export (``runs/train/hylear_phase2/actor.pt``, measured; not shipped: greedy it reached
no goal, see the doc) is ``export_checkpoint(runs/train/hylear_phase2/checkpoint.pt,
runs/train/hylear_phase2/actor.pt, earlier=[runs/train/hylear/checkpoint.pt])``.
"""

from hyplan.learning.config import TrainConfig
from hyplan.learning.hylear import HyLEARSettings, train_hylear
from hyplan.learning.loop import EpisodeLog

config = TrainConfig(
    method="hylear", episodes=100_000, max_wall_s=1260, reward="reference",
    num_scenarios=100, max_trials=8, checkpoint_every=25, record=False, threads=1,
    seed=1, out_dir="runs/train/hylear_phase2", init_from="runs/train/hylear/checkpoint.pt",
)  # fmt: skip
settings = HyLEARSettings(
    otherwise="learner", warmup_steps=0, n_step=10, fixed_alpha=True, alpha_init=0.002,
    target_entropy_ratio=0.5,
)  # fmt: skip


def progress(log: EpisodeLog) -> None:
    if log.episode % 10 == 0:
        print(f"episode {log.episode}: ret {log.ret:.2f} crash {log.crash} goal {log.goal} "
              f"{log.planner} {log.losses}", flush=True)  # fmt: skip


if __name__ == "__main__":
    res = train_hylear(config, settings, progress=progress)
    print(res.counters)
