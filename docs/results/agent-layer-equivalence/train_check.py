"""HyPlan training before and after a restructuring: the same weights and episode log.

Trains HyPlan for 2 episodes with a trial cap (deterministic) and writes the final weights
and the log without its timings; run it at both commits and compare:

    PYTHONPATH=OLD_CHECKOUT .venv/bin/python train_check.py /tmp/old
    .venv/bin/python train_check.py /tmp/new
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

try:
    from hyplan.learning import TrainConfig, train
except ImportError:  # before the training layout moved to hyplan.learning
    from hyplan.train import TrainConfig, train  # type: ignore[no-redef]
from hyplan.checkpoint import load_checkpoint


def main(out: Path) -> None:
    torch.set_num_threads(1)
    cfg = TrainConfig(method="hyplan", episodes=2, out_dir=str(out), seed=0,
                      families=("S1", "S3"), num_scenarios=16, max_trials=2,
                      time_budget_s=30.0, max_depth=5, record=False)  # fmt: skip
    res = train(cfg)
    torch.save(load_checkpoint(out / "checkpoint.pt").model, out / "weights.pt")
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    for r in rows:  # timings are the one thing a faithful restructuring may change
        r.pop("wall_s", None)
        r.pop("time_s", None)
        for k in [k for k in r.get("planner", {}) if k.endswith("_ms")]:
            r["planner"].pop(k)
    (out / "log_clean.json").write_text(json.dumps(rows, sort_keys=True, default=str))
    print("done", res.counters)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
