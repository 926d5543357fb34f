"""Why the greedy HyLEAR actor stays put (docs/baselines/hylear.md), from the repository root:

    .venv/bin/python docs/results/learned-baselines/hylear/diagnose.py [RUN_CHECKPOINT]

For the first decision of one calibration scene per family (0 m/s), the run's actor
probabilities and both Q networks' values of (DECELERATE, MAINTAIN, ACCELERATE), with the
x_in of a fresh start (r = 0, previous MAINTAIN) and of a car that has stood one decision
(r = -0.005, previous MAINTAIN), and with the previous action ACCELERATE. Default: the
phase-1 run, runs/train/hylear/checkpoint.pt.
"""

import sys

import numpy as np
import torch

from envs.actions import Action
from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents.base import AgentObservation, ObservationHistory
from hyplan.checkpoint import config_from_dict, load_checkpoint
from hyplan.learning.config import TrainConfig
from hyplan.learning.hylear import HyLEARSettings, _make_planner, make_loss
from hyplan.models.hylear import RUN_KIND
from hyplan.models.navppo import build_x_in


def main() -> None:
    torch.set_num_threads(1)
    path = sys.argv[1] if len(sys.argv) > 1 else "runs/train/hylear/checkpoint.pt"
    ckpt = load_checkpoint(path, kind=RUN_KIND, allow_version_mismatch=True)
    settings = config_from_dict(HyLEARSettings, ckpt.extra["hylear"])
    loss = make_loss(settings, 0.98)
    loss.load_state_dict(ckpt.model, strict=True)
    actor = loss.actor_network.module[0].module
    q_params = loss.qvalue_network_params
    print(f"{path}: alpha {float(loss.log_alpha.exp()):.4f}, counters {ckpt.counters}")
    sim = Simulator(TrainConfig(method="hylear", reward="reference").sim_config())
    planner = _make_planner(TrainConfig(method="hylear", num_scenarios=30, max_trials=2),
                            settings)  # fmt: skip
    cases = {"start (r 0, prev M)": (0.0, Action.MAINTAIN),
             "stood (r -0.005, prev M)": (-0.005, Action.MAINTAIN),
             "prev A (r -0.01)": (-0.01, Action.ACCELERATE)}  # fmt: skip
    rows: dict[str, list[np.ndarray]] = {}
    for sc in scenes(None, "calibration", 1):
        planner.reset(sc, 0)
        state = sim.reset([sc])
        obs = sim.observe(state)
        hist = ObservationHistory(sim.config.perception.history_len, sim.config.max_exo)
        hist.push(obs)
        acc, _, rec = planner.plan(AgentObservation.from_history(sc.family, state, obs, hist))
        image = torch.from_numpy(np.ascontiguousarray(rec["image"]))[None]
        for name, (r, prev) in cases.items():
            x = build_x_in(torch.tensor([r]), torch.tensor([int(prev)]), torch.tensor([0.0]))
            with torch.no_grad():
                pi = torch.softmax(actor(image, x), -1)[0]
                qs = []
                for j in range(q_params.shape[0]):
                    with q_params[j].to_module(loss.qvalue_network):
                        qs.append(loss.qvalue_network.module(image, x)[0])
            rows.setdefault(name, []).append(
                np.concatenate([pi.numpy(), torch.stack(qs).min(0).values.numpy()])
            )
        print(f"{sc.scene_id}: planner {Action(acc).name}", flush=True)
    print("| x_in | pi(D) | pi(M) | pi(A) | min Q(D) | min Q(M) | min Q(A) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, vals in rows.items():
        m = np.mean(vals, 0)
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in m) + " |")


if __name__ == "__main__":
    main()
