"""Trained vs untrained learners on the calibration split (issue 4); from the repo root:

    .venv/bin/python docs/results/untrained-vs-trained/run.py 8 OUT.json

Untrained: NavPPO at its initialisation for torch seeds 0-4 (seed 0 is where the shipped
trainings started), evaluation mode like the shipped weights; greedy and sampled actions.
Trained: the shipped NavPPO and NavA2C checkpoints. ``hyplan.analysis.validate.validate_network``
drives the same 8 random calibration scenes per family (seed 0) for every network.
"""

import json
import sys
import time
from pathlib import Path

import torch

from hyplan.agents.learners import load_network
from hyplan.analysis.validate import validate_network
from hyplan.models.navppo import NavPPO


def main(per_family: int, out_path: Path) -> None:
    torch.set_num_threads(1)
    out: dict[str, dict[str, float]] = {}
    nets: list[tuple[str, str, NavPPO]] = []
    for seed in range(5):
        torch.manual_seed(seed)
        net = NavPPO()
        net.eval()
        net.set_mc_dropout(False)
        nets.append((f"untrained_seed{seed}", "navppo", net))
    nets += [(f"{m}_trained", m, load_network(m)) for m in ("navppo", "nava2c")]
    for name, method, net in nets:
        for sample in (False, True):
            t0 = time.time()
            r = validate_network(method, net, per_family=per_family, sample=sample)
            key = f"{name}_{'sampled' if sample else 'greedy'}"
            out[key] = r
            rounded = {k: round(v, 3) for k, v in r.items()}
            print(key, rounded, f"{time.time() - t0:.0f} s", flush=True)
    out_path.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(int(sys.argv[1]), Path(sys.argv[2]))
