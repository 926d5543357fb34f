"""phi over the belief nodes of HyPlan's deployment runs, read from their MCAP files alone.

    .venv/bin/python docs/results/hyplan-deployment/ablation/phi_nodes.py runs/ablation/full \
        [runs/ablation/no-calibration ...] > docs/results/hyplan-deployment/ablation/phi_nodes.json

Per run: the number of evaluated belief nodes, phi's quantiles and mean over them, the share
of phi's variance that the deciles of the node's calibrated mean explain, the fraction of
nodes closed by confidence, and phi's mean in crash episodes against the others.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from calibration.stats import share_explained_by_bins
from hyplan.recording import iter_run


def summarise(run: str) -> dict[str, float]:
    phis, mus, crash_flags, closed, nodes = [], [], [], 0, 0
    for ep in iter_run(run, []):
        crash = bool(ep.summary.get("crash"))
        for i in ep.tree_indices:
            t = ep.tree(i)
            if t is None or "phi" not in t:
                continue
            ok = np.isfinite(t["phi"])
            phis.append(t["phi"][ok])
            mus.append(t["mu_cal"][ok])
            crash_flags.append(np.full(int(ok.sum()), crash))
            closed += int(np.asarray(t["closed_by_confidence"], bool).sum())
            nodes += len(t["phi"])
    if not phis:
        return {"evaluated_nodes": 0}
    phi, mu, cr = np.concatenate(phis), np.concatenate(mus), np.concatenate(crash_flags)
    q = np.quantile(phi, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {
        "evaluated_nodes": int(phi.size), "tree_nodes": nodes,
        "phi_mean": float(phi.mean()), **{f"phi_q{int(p * 100):02d}": float(v)
                                          for p, v in zip([.05, .25, .5, .75, .95], q)},
        "phi_var_explained_by_mu_deciles": share_explained_by_bins(phi, mu),
        "closed_by_confidence_share": closed / max(nodes, 1),
        "phi_mean_crash_episodes": float(phi[cr].mean()) if cr.any() else float("nan"),
        "phi_mean_other_episodes": float(phi[~cr].mean()),
    }  # fmt: skip


if __name__ == "__main__":
    print(json.dumps({r: summarise(r) for r in sys.argv[1:]}, indent=1))
