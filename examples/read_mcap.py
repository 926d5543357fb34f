"""Read a run's MCAP files with the plain ``mcap`` reader and recompute one metric.

Every episode of ``hyplan simulate``, ``evaluate`` and ``demo`` is one MCAP file of JSON
messages (topics and fields: ``hyplan/recording/schemas.py``). Nothing of HyPlan is needed
to read them: this script uses only the ``mcap`` package and ``json``. It recomputes,
per method and scenario, the crash rate and the time to goal (TTG) from the ``/step``
messages alone, as ``hyplan metrics`` does from the same files: a crash is an episode
with a step whose ``events.crash`` is true; TTG is the end time of the step that reached
the goal, averaged over the goal episodes (one mean per scene first, then over scenes).

    hyplan evaluate --agent reactive --scenario S3 --limit 4 --out runs/mine
    python examples/read_mcap.py runs/mine
    hyplan metrics runs/mine        # the same crash % and TTG s, per scenario
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

from mcap.reader import make_reader


def read_episode(path: Path) -> dict:
    """The episode's identity (``/episode/meta``) and its outcome, from its ``/step`` messages."""
    meta, crash, goal_at = None, False, None
    with path.open("rb") as f:
        # iter_messages yields (schema, channel, message); message.data is the JSON bytes.
        for _, channel, message in make_reader(f).iter_messages(
                topics=["/episode/meta", "/step"]):
            record = json.loads(message.data)
            if channel.topic == "/episode/meta":
                meta = record
                continue
            events = record["events"]
            crash = crash or events["crash"]
            if events["goal"] and goal_at is None and not crash:
                goal_at = record["t_end_s"]  # the time the step that reached the goal ended
    if meta is None:
        raise ValueError(f"{path}: not a HyPlan episode (no /episode/meta)")
    return {"method": meta["method"], "scenario": meta["scenario"],
            "scene_id": meta["scene_id"], "crash": crash, "ttg_s": goal_at}


def recompute(run_dir: Path) -> dict[tuple[str, str], dict[str, float | int | None]]:
    """``{(method, scenario): {"episodes", "crash_pct", "ttg_s"}}`` over the run's files."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for path in sorted(run_dir.glob("*.mcap")):
        ep = read_episode(path)
        groups[ep["method"], ep["scenario"]].append(ep)
    out = {}
    for key, episodes in sorted(groups.items()):
        # Per scene first (a scene may hold several seeds), then over the scenes.
        by_scene: dict[str, list[dict]] = defaultdict(list)
        for ep in episodes:
            by_scene[ep["scene_id"]].append(ep)
        crash = [statistics.mean(e["crash"] for e in eps) for eps in by_scene.values()]
        ttg = [statistics.mean(t) for eps in by_scene.values()
               if (t := [e["ttg_s"] for e in eps if e["ttg_s"] is not None])]
        out[key] = {"episodes": len(episodes), "crash_pct": 100.0 * statistics.mean(crash),
                    "ttg_s": statistics.mean(ttg) if ttg else None}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Crash % and TTG per scenario from MCAP files.")
    p.add_argument("run_dir", type=Path, help="a run folder of episode .mcap files")
    args = p.parse_args(argv)
    rows = recompute(args.run_dir)
    if not rows:
        print(f"{args.run_dir}: no .mcap files")
        return 1
    print(f"{'method':12s} {'scenario':8s} {'episodes':>8s} {'crash %':>8s} {'TTG s':>6s}")
    for (method, scenario), r in rows.items():
        ttg = "-" if r["ttg_s"] is None else f"{r['ttg_s']:.2f}"
        print(f"{method:12s} {scenario:8s} {r['episodes']:8d} {r['crash_pct']:8.1f} {ttg:>6s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
