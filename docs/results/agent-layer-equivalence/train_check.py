"""Train HyPlan 2 episodes (trial cap) and dump the weights + log, old or new code."""
import sys, json, torch
torch.set_num_threads(1)
out = sys.argv[1]
try:
    from hyplan.learning import TrainConfig, train
except ImportError:
    from hyplan.train import TrainConfig, train
cfg = TrainConfig(method="hyplan", episodes=2, out_dir=out, seed=0, families=("S1", "S3"),
                  num_scenarios=16, max_trials=2, time_budget_s=30.0, max_depth=5, record=False)
res = train(cfg)
from hyplan.checkpoint import load_checkpoint
ck = load_checkpoint(f"{out}/checkpoint.pt")
torch.save(ck.model, f"{out}/weights.pt")
rows = [json.loads(l) for l in open(f"{out}/log.jsonl")]
for r in rows:
    r.pop("wall_s", None)
    for k in list(r.get("planner", {})):
        if k.endswith("_ms"):
            r["planner"].pop(k)
    r.pop("time_s", None)
json.dump(rows, open(f"{out}/log_clean.json", "w"), sort_keys=True, default=str)
print("done", res.counters)
