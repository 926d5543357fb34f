"""The shipped HyLEAR training run (docs/baselines/hylear.md), from the repository root:

    nohup nice -n 5 .venv/bin/python docs/results/learned-baselines/hylear/train.py \
        > logs/hylear_train.log 2>&1 &

``hyplan train --method hylear`` runs the same recipe with the default HyLEARSettings; this
script differs only in the temperature's start and target (alpha_init 0.1, target entropy
0.5 log 3 instead of 1 and 0.98 log 3), which a half-hour run needs (see the doc). The
shipped checkpoint is then ``export_checkpoint(runs/train/hylear/checkpoint.pt,
hyplan/checkpoints/hylear.pt)``.
"""

from hyplan.learning.config import TrainConfig
from hyplan.learning.hylear import HyLEARSettings, train_hylear
from hyplan.learning.loop import EpisodeLog

config = TrainConfig(
    method="hylear", episodes=100_000, max_wall_s=2000, reward="reference",
    num_scenarios=100, max_trials=8, checkpoint_every=25, record=False, threads=1,
    out_dir="runs/train/hylear",
)  # fmt: skip
settings = HyLEARSettings(alpha_init=0.1, target_entropy_ratio=0.5)


def progress(log: EpisodeLog) -> None:
    if log.episode % 25 == 0:
        print(f"episode {log.episode}: ret {log.ret:.2f} crash {log.crash} goal {log.goal} "
              f"{log.planner} {log.losses}", flush=True)  # fmt: skip


if __name__ == "__main__":
    res = train_hylear(config, settings, progress=progress)
    print(res.counters)
