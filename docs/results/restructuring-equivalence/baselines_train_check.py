"""The baselines' training recipes before and after their restructuring give the same runs.

HyLEAR's recipe was split by role and the three baseline recipes (HyLEAR, HyLEAP, LEADER)
now share their run plumbing (:mod:`hyplan.learning.baseline_run`). This check trains each
of them briefly, trial-capped on one torch thread, twice: two episodes straight, and one
episode then resumed to two (the resume path is part of the shared plumbing); a discarded
one-episode run of each method comes first, so that numba's compilation does not fall
inside a compared run's time-capped searches. It runs once
with the old code on ``PYTHONPATH`` and once with the new one; ``compare`` then holds every
saved tensor equal with ``torch.equal`` (weights, optimizer state, the torch RNG state, and
LEADER's replay buffer), the counters but ``wall_ms``, the checkpoint's ``extra`` but its
code version, and the episode logs without their timings (``wall_s`` and the planner's
``PT`` / ``NNET``).

Usage::

    PYTHONPATH=/tmp/hlbase .venv/bin/python baselines_train_check.py run /tmp/hl_old
    PYTHONPATH=. .venv/bin/python baselines_train_check.py run /tmp/hl_new
    .venv/bin/python baselines_train_check.py compare /tmp/hl_old /tmp/hl_new
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import torch

TIMED_PLANNER = ("PT", "NNET")


def _runs(out: Path) -> None:
    import hyplan
    from hyplan.learning.config import TrainConfig
    from hyplan.learning.hyleap import train_hyleap
    from hyplan.learning.hylear import HyLEARSettings, train_hylear
    from hyplan.learning.leader import LeaderSettings, train_leader

    print(f"hyplan from {Path(hyplan.__file__).parent}")
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    os.chdir(out)  # relative run folders: the checkpoints' train_config reads the same
    hylear = HyLEARSettings(warmup_steps=20, batch_size=8, buffer_size=400, update_every=4)
    leader = LeaderSettings(min_buffer=2, steps_per_episode=2, batch_size=16)

    def hylear_cfg(d: Path, n: int) -> TrainConfig:
        return TrainConfig(method="hylear", episodes=n, out_dir=str(d), reward="reference",
                           num_scenarios=30, max_trials=2, families=("S4",),
                           checkpoint_every=1, record=False)  # fmt: skip

    def hyleap_cfg(d: Path, n: int) -> TrainConfig:
        return TrainConfig(method="hyleap", episodes=n, lr=1e-4, families=("S1",),
                           num_scenarios=8, max_trials=2, out_dir=str(d), record=False,
                           checkpoint_every=1, seed=3)  # fmt: skip

    def leader_cfg(d: Path, n: int) -> TrainConfig:
        return TrainConfig(method="leader", episodes=n, out_dir=str(d), families=("S1",),
                           num_scenarios=30, max_trials=8, time_budget_s=5.0, max_depth=10,
                           checkpoint_every=1, lr=1e-3, record=False)  # fmt: skip

    for name, cfg, train in (
        ("hylear", hylear_cfg, lambda c, **kw: train_hylear(c, hylear, **kw)),
        ("hyleap", hyleap_cfg, lambda c, **kw: train_hyleap(c, max_steps=4, **kw)),
        ("leader", leader_cfg, lambda c, **kw: train_leader(c, leader, **kw)),
    ):
        # A first episode compiles the numba kernels (tens of seconds): inside a search
        # whose safety time cap then binds. A discarded run takes that cost.
        train(cfg(Path("warm-up", name), 1))
        train(cfg(Path(name, "straight"), 2))
        train(cfg(Path(name, "resumed"), 1))
        train(cfg(Path(name, "resumed"), 2), resume=True)
        print(f"{name}: trained")


def _same(a: Any, b: Any, where: str, diffs: list[str]) -> None:
    """Append to ``diffs`` every place where ``a`` and ``b`` differ (tensors bit for bit)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        ok = (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)
              and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b))  # fmt: skip
        if not ok:
            diffs.append(where)
    elif isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            diffs.append(f"{where}: keys {sorted(map(str, set(a) ^ set(b)))}")
        for k in set(a) & set(b):
            _same(a[k], b[k], f"{where}.{k}", diffs)
    elif isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            diffs.append(f"{where}: lengths {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            _same(x, y, f"{where}[{i}]", diffs)
    elif a != b and not (a != a and b != b):  # NaN equals NaN here
        diffs.append(f"{where}: {a!r} != {b!r}")


def _log(path: Path) -> list[dict[str, Any]]:
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    for r in rows:
        r.pop("wall_s")
        r["planner"] = {k: v for k, v in r["planner"].items() if k not in TIMED_PLANNER}
    return rows


def _compare(old: Path, new: Path) -> int:
    from hyplan.checkpoint import load_checkpoint

    failed = 0
    runs = sorted(p.relative_to(old) for p in old.glob("*/*") if p.is_dir())
    for run in [r for r in runs if r.parts[0] != "warm-up"]:
        diffs: list[str] = []
        a = load_checkpoint(old / run / "checkpoint.pt", allow_version_mismatch=True)
        b = load_checkpoint(new / run / "checkpoint.pt", allow_version_mismatch=True)
        _same(a.model, b.model, "model", diffs)
        _same(a.optimizer, b.optimizer, "optimizer", diffs)
        _same((a.kind, a.config, a.config_type), (b.kind, b.config, b.config_type), "kind",
              diffs)  # fmt: skip
        counters = {k: v for k, v in a.counters.items() if k != "wall_ms"}
        _same(counters, {k: v for k, v in b.counters.items() if k != "wall_ms"}, "counters",
              diffs)  # fmt: skip
        _same(a.extra, b.extra, "extra", diffs)
        replay = old / run / "replay.pt"
        if replay.exists():
            _same(torch.load(replay, weights_only=True),
                  torch.load(new / run / "replay.pt", weights_only=True), "replay",
                  diffs)  # fmt: skip
        rows = _log(old / run / "log.jsonl")
        _same(rows, _log(new / run / "log.jsonl"), "log", diffs)
        n = sum(v.numel() for v in a.model.values())
        print(f"{run!s:18s} {len(a.model):3d} weight tensors ({n} values), "
              f"{len(rows)} log lines, counters {counters}: "
              f"{'identical' if not diffs else 'DIFFERENT'}")  # fmt: skip
        for d in diffs[:20]:
            print(f"    {d}")
        failed += bool(diffs)
    print("all runs identical" if not failed else f"{failed} runs differ")
    return 1 if failed else 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["run"] and len(sys.argv) == 3:
        _runs(Path(sys.argv[2]))
    elif sys.argv[1:2] == ["compare"] and len(sys.argv) == 4:
        sys.exit(_compare(Path(sys.argv[2]), Path(sys.argv[3])))
    else:
        sys.exit(__doc__)
