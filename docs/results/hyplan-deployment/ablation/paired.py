"""Paired comparisons of the ablation variants on their common scenes (95 % intervals).

    .venv/bin/python docs/results/hyplan-deployment/ablation/paired.py runs/ablation \
        > docs/results/hyplan-deployment/ablation/paired.json

Reads the per-episode JSON files that ``hyplan evaluate --json`` wrote beside each run.
For each variant against the full planner: the difference of the crash, near-miss and goal
rates, of the mean execution time per decision and of the planning effort (BNN, PTN, PTD),
each with a 95 % bootstrap interval over scenes (2,000 resamples, stratified by scenario,
the same resampled scenes for both methods).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

REFERENCE = "full"
FIELDS = ("crash", "near_miss", "goal", "exec_ms", "BNN", "PTN", "PTD", "PT")


def _value(row: dict, field: str) -> float:
    if field in ("crash", "near_miss", "goal"):
        return 100.0 * float(row[field])
    if field == "exec_ms":
        return float(row["exec_ms"])
    return float(row["effort"][field])


def main(folder: str) -> dict:
    runs = {p.stem: {r["scene_id"]: r for r in json.loads(p.read_text())}
            for p in sorted(Path(folder).glob("*.json"))}  # fmt: skip
    common = sorted(set.intersection(*(set(r) for r in runs.values())))
    fam = np.array([s.split("/")[0] for s in common])
    rng = np.random.default_rng(0)
    groups = [np.flatnonzero(fam == f) for f in np.unique(fam)]
    boots = [np.concatenate([rng.choice(g, g.size) for g in groups]) for _ in range(2000)]
    out: dict = {"scenes": len(common), "means": {}, "vs_full": {}}
    vals = {m: {f: np.array([_value(runs[m][s], f) for s in common]) for f in FIELDS}
            for m in runs}  # fmt: skip
    for m in runs:
        # the tables' averaging: per scenario, then over scenarios (equal scene counts here)
        out["means"][m] = {f: float(vals[m][f].mean()) for f in FIELDS}
    for m in runs:
        if m == REFERENCE or REFERENCE not in runs:
            continue
        res = {}
        for f in FIELDS:
            d = vals[m][f] - vals[REFERENCE][f]
            bs = np.array([d[b].mean() for b in boots])
            res[f] = [float(d.mean()), float(np.quantile(bs, 0.025)), float(np.quantile(bs, 0.975))]
        out["vs_full"][m] = res
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1] if len(sys.argv) > 1 else "runs/ablation"), indent=1))
