"""Same actions and same recorded trees before and after a restructuring (issue 8).

Records every method on the same stratified test scenes in deterministic mode (every
IS-DESPOT* search stops at a trial cap, under a wall-clock budget that never binds; hybrid
A* runs to its expansion cap, not its wall-clock cap; one torch thread), through the
public command line (``hyplan evaluate``), and reduces each MCAP file to what must not
change: the action sequence, the steering angles, the planner policy pi, the deterministic
search statistics (BNN, PTN, PTD, OBF) and every recorded belief tree (structure, bounds,
weights). Timings are left out: they are the only part of a recording that a faithful
restructuring may change.

    python compare.py record OUT.json [--per-family 7] [--trials 3] [--methods a,b]
    python compare.py diff BEFORE.json AFTER.json

``record`` run at the commit before the change and at the commit after it, then ``diff``,
gives the figures in the closing note. Works on both sides: it only needs
``hyplan.cli.main``, ``hyplan.recording.read_episode`` and a ``DespotConfig`` class.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

METHODS = ("reactive", "oracle", "isdespotp", "navppo", "nava2c", "hyplan")
TREE_FIELDS = ("parent", "action", "obs", "depth", "L", "U", "weight", "n_scenarios",
               "blocked", "pruned", "on_chosen_path")  # fmt: skip
STATS = ("BNN", "PTN", "PTD", "OBF")


def _force_no_wall_clock(cls: type, **fields: object) -> None:
    """Every instance of the frozen dataclass ``cls`` made from now on has ``fields``."""
    if getattr(cls, "_fields_forced", False):
        return
    orig = cls.__init__

    def init(self, *args, _orig=orig, **kwargs) -> None:
        _orig(self, *args, **kwargs)
        for k, v in fields.items():
            object.__setattr__(self, k, v)

    cls.__init__ = init
    cls._fields_forced = True


def _force_trial_cap(trials: int) -> None:
    """Every ``DespotConfig`` made from now on stops at ``trials`` trials, never on time,
    and every hybrid A* search runs to its expansion cap, not to its wall-clock cap."""
    try:
        from planners.path.hybrid_astar import HybridAStarConfig
    except ImportError:  # the layout before planners/path/
        from planners.hybrid_astar import HybridAStarConfig

    _force_no_wall_clock(HybridAStarConfig, max_time_ms=1e7)
    for mod in ("planners.search", "planners.search.config", "planners.despot"):
        try:
            cls = importlib.import_module(mod).DespotConfig
        except (ImportError, AttributeError):
            continue
        if getattr(cls, "_trial_cap_forced", False):
            continue
        orig = cls.__post_init__

        def post_init(self, _orig=orig) -> None:
            object.__setattr__(self, "max_trials", trials)
            object.__setattr__(self, "time_budget_s", 600.0)
            _orig(self)

        cls.__post_init__ = post_init
        cls._trial_cap_forced = True


def _digest(arr: np.ndarray) -> str:
    a = np.ascontiguousarray(np.asarray(arr))
    if a.dtype.kind == "f":
        a = np.round(a.astype(np.float64), 9)
    elif a.dtype.kind == "b":
        a = a.astype(np.uint8)
    else:
        a = a.astype(np.int64)
    return hashlib.sha1(a.tobytes() + str(a.shape).encode()).hexdigest()[:16]


def _episode_record(path: Path) -> dict:
    from hyplan.recording import read_episode

    ep = read_episode(path)
    st = ep.steps
    rec = {
        "steps": len(st),
        "acc": [int(a) for a in st.acc],
        "steer": _digest(st.steer),
        "pi": _digest(np.nan_to_num(st.pi, nan=-1.0)),
        "stats": {k: _digest(np.nan_to_num(st.planner[k], nan=-1.0))
                  for k in STATS if k in st.planner},
        "events": {k: bool(np.any(v)) for k, v in sorted(st.events.items())},
        "trees": [],
    }
    for i in ep.tree_indices:
        tree = ep.tree(i) or {}
        rec["trees"].append(
            [i, hashlib.sha1("".join(_digest(tree[f]) for f in TREE_FIELDS if f in tree)
                             .encode()).hexdigest()[:16]]
        )
    return rec


def record(out: Path, per_family: int, trials: int, methods: list[str]) -> None:
    import torch

    torch.set_num_threads(1)
    _force_trial_cap(trials)
    from hyplan.cli import main

    result: dict = {"per_family": per_family, "trials": trials, "methods": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for m in methods:
            run = Path(tmp) / m
            rc = main(["evaluate", "--agent", m, "--split", "test", "--limit",
                       str(per_family), "--out", str(run)])  # fmt: skip
            if rc:
                raise SystemExit(f"evaluate --agent {m} failed with rc {rc}")
            eps = {}
            for f in sorted(run.glob("*.mcap")):
                r = _episode_record(f)
                from hyplan.recording import read_episode

                eps[read_episode(f).scene_id] = r
            result["methods"][m] = eps
            print(f"{m}: {len(eps)} episodes", file=sys.stderr, flush=True)
    out.write_text(json.dumps(result, indent=0, sort_keys=True))


def diff(before: Path, after: Path) -> int:
    a, b = json.loads(before.read_text()), json.loads(after.read_text())
    bad = 0
    for m in sorted(set(a["methods"]) | set(b["methods"])):
        ea, eb = a["methods"].get(m, {}), b["methods"].get(m, {})
        scenes = sorted(set(ea) | set(eb))
        same_acts = same_trees = 0
        n_trees = 0
        diffs = []
        for s in scenes:
            ra, rb = ea.get(s), eb.get(s)
            if ra is None or rb is None:
                diffs.append(f"{s}: only in {'after' if ra is None else 'before'}")
                continue
            acts_ok = all(ra[k] == rb[k] for k in ("acc", "steer", "pi", "stats", "events"))
            trees_ok = ra["trees"] == rb["trees"]
            same_acts += acts_ok
            same_trees += trees_ok
            n_trees += len(ra["trees"])
            if not (acts_ok and trees_ok):
                what = [k for k in ("acc", "steer", "pi", "stats", "events", "trees")
                        if ra[k] != rb[k]]  # fmt: skip
                diffs.append(f"{s}: differs in {', '.join(what)}")
        bad += len(diffs)
        print(f"{m:10s} {len(scenes):3d} scenes: same actions {same_acts}, same trees "
              f"{same_trees} ({n_trees} trees)")  # fmt: skip
        for d in diffs[:10]:
            print(f"    {d}")
    print("IDENTICAL" if bad == 0 else f"{bad} episode(s) differ")
    return int(bad > 0)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--per-family", type=int, default=7)
    r.add_argument("--trials", type=int, default=3)
    r.add_argument("--methods", default=",".join(METHODS))
    d = sub.add_parser("diff")
    d.add_argument("before", type=Path)
    d.add_argument("after", type=Path)
    args = p.parse_args()
    if args.cmd == "record":
        record(args.out, args.per_family, args.trials, args.methods.split(","))
    else:
        raise SystemExit(diff(args.before, args.after))
