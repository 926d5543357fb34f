"""``hyplan calibrate``: collect, fit, report and store a critic's CRUDE calibration.

The calibration part of Alg. 3 (paper Sec. III-B, end)::

    hyplan calibrate --critic hyplan --per-family 10 --out docs/results/.../hyplan

1. :func:`collect` drives HyPlan (the training planner, ``L = L_tr``: there is no
   confidence yet; the argmax action; a trial cap so that the load of the machine does not
   change the episodes) over stratified calibration scenes and records per decision the
   critic's value and the mean / deviation of ``F`` MC-dropout passes at the root
   (:func:`hyplan.agents.acceptance.root_mc_probe`) and the realised discounted returns
   under the critic's training reward, one JSONL row per episode as it ends (resumable:
   scenes already in the file are skipped).
2. :func:`calibration.fit.fit_and_report` on those rows (and those of ``--rows`` files of
   earlier collections of the same critic): held-out ECE before / after CRUDE, then the
   fit on all samples, stored as ``hyplan/checkpoints/<critic>.crude.json`` (the file the
   deployment planner loads), with ``OUT/report.json`` and ``OUT/reliability.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

__all__ = ["CollectConfig", "add_parser", "cmd_calibrate", "collect", "read_rows"]


@dataclass(frozen=True)
class CollectConfig:
    """How the calibration episodes are collected.

    Attributes:
        critic: the shipped critic's name (``hyplan``, ``hyplan_dropout``, ...).
        per_family: calibration scenes per family (stratified, ``envs.scenarios.scenes``).
        scene_seed: the scene sample's seed.
        max_trials: the planner's trial cap (with a 1 s budget that does not bind); None:
            the 0.1 s wall-clock budget.
        num_scenarios: K.
        mc_passes: F.
    """

    critic: str = "hyplan"
    per_family: int = 10
    scene_seed: int = 0
    max_trials: int | None = 2
    num_scenarios: int = 100
    mc_passes: int = 10


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The episode rows of a collection JSONL file, none if it does not exist yet (a torn
    last line is dropped: :func:`hyplan.learning.plots.read_log`)."""
    from hyplan.learning.plots import read_log

    return read_log(path) if Path(path).exists() else []


def collect(
    config: CollectConfig, out_jsonl: str | Path,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """Drive HyPlan over the calibration scenes; append one row per episode (resumable)."""
    import torch

    from envs.config import RewardConfig
    from envs.scenarios import scenes
    from envs.sim import Simulator
    from hyplan.agents.acceptance import measure_episodes, root_mc_probe
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
    from hyplan.agents.learners import checkpoint_path, load_network

    torch.set_num_threads(1)
    out = Path(out_jsonl)
    out.parent.mkdir(parents=True, exist_ok=True)
    kept = read_rows(out)
    out.write_text("".join(json.dumps(r) + "\n" for r in kept))  # drops a torn last line
    done = {r["scene_id"] for r in kept}
    pool = [s for s in scenes(None, "calibration", limit=config.per_family,
                              seed=config.scene_seed) if s.scene_id not in done]  # fmt: skip
    sim = Simulator()
    net = load_network("hyplan", checkpoint_path(config.critic))
    budget = 0.1 if config.max_trials is None else 1.0
    cfg = HyPlanConfig.for_training(num_scenarios=config.num_scenarios, time_budget_s=budget,
                                    max_trials=config.max_trials, sample_action=False)  # fmt: skip
    agent = HyPlanAgent(net, cfg, sim.config)
    with out.open("a") as fh:

        def write(m: Any) -> None:
            row = m.row()
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            if progress is not None:
                progress(row)

        measure_episodes(agent, pool, sim, mc_probe=root_mc_probe(config.mc_passes),
                         g_reward=RewardConfig.named(net.train_reward), progress=write)  # fmt: skip
    return read_rows(out)


def add_parser(sub: Any) -> None:
    """Register ``calibrate`` on the CLI's subparsers."""
    s = sub.add_parser("calibrate", help="fit CRUDE and the confidence of a shipped critic")
    s.add_argument("--critic", default="hyplan",
                   help="shipped critic: hyplan/checkpoints/<critic>.pt")  # fmt: skip
    s.add_argument("--per-family", type=int, default=10,
                   help="calibration scenes per family (stratified sample; 0: collect none)")
    s.add_argument("--scene-seed", type=int, default=0, help="seed of the scene sample")
    s.add_argument("--max-trials", type=int, default=2,
                   help="the planner's trial cap (its budget then does not bind)")
    s.add_argument("--mapping", default="relative", choices=["relative", "minmax"],
                   help="getConfidence's mapping (calibration.confidence)")
    s.add_argument("--rows", action="append", default=[],
                   help="more episode rows (JSONL of an earlier collection), repeatable")
    s.add_argument("--out", required=True, help="folder for episodes.jsonl, report, PNG")
    s.add_argument("--save", help="calibration file (default: beside the critic)")
    s.set_defaults(fn=cmd_calibrate)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from calibration.fit import CriticIdentity, FitConfig, fit_and_report, samples_from_rows
    from calibration.store import file_sha256, save_calibration
    from hyplan.agents.learners import calibration_path, checkpoint_path
    from hyplan.checkpoint import code_version, load_checkpoint

    critic_path = checkpoint_path(args.critic)
    tc = load_checkpoint(critic_path, allow_version_mismatch=True).extra.get("train_config", {})
    gamma, lam = float(tc.get("gamma", 0.98)), float(tc.get("gae_lambda", 0.9))
    ccfg = CollectConfig(critic=args.critic, per_family=args.per_family,
                         scene_seed=args.scene_seed, max_trials=args.max_trials)  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / "episodes.jsonl"
    t0 = time.time()
    if args.per_family > 0:

        def progress(row: dict[str, Any]) -> None:
            end = "crash" if row["crash"] else "goal" if row["goal"] else "other"
            print(f"{row['scene_id']}: {len(row['returns'])} decisions, {end} "
                  f"({time.time() - t0:.0f} s)", flush=True)  # fmt: skip

        collect(ccfg, rows_path, progress)
    seen: set[str] = set()
    rows = []
    for r in [*read_rows(rows_path), *(x for f in args.rows for x in read_rows(f))]:
        if r["scene_id"] not in seen:  # a scene in two files counts once
            seen.add(r["scene_id"])
            rows.append(r)
    samples = samples_from_rows(rows, gamma, lam)
    ident = CriticIdentity(args.critic, file_sha256(critic_path), ccfg.mc_passes,
                           {**asdict(ccfg), "gamma": gamma, "gae_lambda": lam,
                            "rows_files": [str(rows_path), *args.rows]})  # fmt: skip
    cal, report = fit_and_report(samples, FitConfig(mapping=args.mapping), ident,
                                 out / "reliability.png")  # fmt: skip
    dest = Path(args.save) if args.save else calibration_path(args.critic, args.mapping)
    save_calibration(dest, cal, code_version())
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"{args.critic}: {report['n_samples']} decisions of {report['n_scenes']} scenes; "
          f"held-out ECE {report['ece_before']:.3f} -> {report['ece_after']:.3f}; "
          f"mean(z) {report['z_mean']:.3f}, var(z) {report['z_var']:.3f}; "
          f"phi median {report['phi_quantiles_heldout']['q50']:.2f}; saved {dest}")  # fmt: skip
    return 0
