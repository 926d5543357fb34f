"""``hyplan calibrate``: collect, fit, report and store a critic's CRUDE calibration.

    hyplan calibrate --critic hyplan --per-family 10 --out docs/results/.../hyplan

collects HyPlan episodes on the calibration split into ``OUT/episodes.jsonl`` (resumable:
scenes already there are skipped), adds the rows of any ``--rows`` files (earlier
collections of the same critic), fits on all of them, writes ``OUT/report.json``,
``OUT/reliability.png`` and the calibration file (default
``hyplan/checkpoints/<critic>.crude.json``, the one HyPlan's deployment loads).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "cmd_calibrate"]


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
    from calibration.calibrate import (
        CalibrationConfig,
        collect,
        fit_and_report,
        read_rows,
        samples_from_rows,
    )
    from calibration.store import save_calibration
    from hyplan.agents.learners import checkpoint_path, load_network

    critic_path = checkpoint_path(args.critic)
    net = load_network("hyplan", critic_path)
    tc: dict[str, Any] = {}
    from hyplan.checkpoint import load_checkpoint

    tc = load_checkpoint(critic_path, allow_version_mismatch=True).extra.get("train_config", {})
    cfg = CalibrationConfig(
        critic=args.critic, per_family=args.per_family, scene_seed=args.scene_seed,
        max_trials=args.max_trials, mapping=args.mapping,
        gae_lambda=float(tc.get("gae_lambda", 0.9)), gamma=float(tc.get("gamma", 0.98)),
    )  # fmt: skip
    del net
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / "episodes.jsonl"
    t0 = time.time()
    if args.per_family > 0:

        def progress(row: dict[str, Any]) -> None:
            print(f"{row['scene_id']}: {len(row['returns'])} decisions, "
                  f"{'crash' if row['crash'] else 'goal' if row['goal'] else 'other'} "
                  f"({time.time() - t0:.0f} s)", flush=True)  # fmt: skip

        collect(cfg, rows_path, progress)
    rows = read_rows(rows_path)
    for extra in args.rows:
        rows += read_rows(extra)
    seen: set[str] = set()
    unique = []
    for r in rows:  # one episode per scene (a scene in two files counts once)
        if r["scene_id"] not in seen:
            seen.add(r["scene_id"])
            unique.append(r)
    samples = samples_from_rows(unique, cfg.gamma, cfg.gae_lambda)
    cal, report = fit_and_report(samples, cfg, critic_path, out / "reliability.png")
    dest = Path(args.save) if args.save else critic_path.with_name(f"{args.critic}.crude.json")
    save_calibration(dest, cal)
    report["rows_files"] = [str(rows_path), *args.rows]
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"{args.critic}: {report['n_samples']} decisions of {report['n_scenes']} scenes; "
          f"held-out ECE {report['ece_before']:.3f} -> {report['ece_after']:.3f}; "
          f"mean(z) {report['z_mean']:.3f}, var(z) {report['z_var']:.3f}; "
          f"phi median {report['phi_quantiles_heldout']['q50']:.2f}; saved {dest}")  # fmt: skip
    return 0
