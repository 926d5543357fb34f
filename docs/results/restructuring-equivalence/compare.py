"""Same actions and same recorded trees before and after a restructuring, every method.

The earlier check's script (``../agent-layer-equivalence/compare.py``, which works on the
old and the new layout), with every registered method as the default::

    python compare.py record OUT.json [--per-family 7] [--trials 3] [--methods a,b]
    python compare.py diff BEFORE.json AFTER.json
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_SPEC = importlib.util.spec_from_file_location(
    "agent_layer_compare", Path(__file__).resolve().parents[1] / "agent-layer-equivalence"
    / "compare.py")
base = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(base)

METHODS = ("hyplan", "hyplan_no_pruning", "hyplan_no_calibration", "hyplan_no_prediction",
           "hyplan_training_planner", "hyplan_settled", "hyplan_minmax", "isdespotp", "navppo",
           "nava2c", "hylear", "hyleap", "leader", "reactive", "oracle")

if __name__ == "__main__":
    import argparse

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
        base.record(args.out, args.per_family, args.trials, args.methods.split(","))
    else:
        sys.exit(base.diff(args.before, args.after))
