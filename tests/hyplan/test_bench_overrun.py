"""`hyplan bench planner` reports how far searches overran their budget (issue 22: the
figure moved there from a wall-clock assertion of the test suite), on hand-made records."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

import hyplan.bench.simulation as bench


def _record(pt_ms: float, pedestrian: bool) -> dict[str, Any]:
    paths = np.zeros((1, 2, 2)) if pedestrian else np.full((1, 2, 2), np.nan)
    return {
        "stats": {"pt_ms": pt_ms, "bnn": 10, "ptn": 2, "ptd": 1.0, "obf": 1.0,
                  "bounds_ms": 1.0},
        "perception_ms": {"path": 0.5}, "replanned": False, "exo_paths": paths,
        "decision_ms": pt_ms + 2.0, "belief_ms": 0.3,
    }  # fmt: skip


def test_overrun_figures_over_every_search(monkeypatch: pytest.MonkeyPatch) -> None:
    """PT 90, 104, 106 (no pedestrian) and 112 ms against 0.1 s: the largest overrun is
    12 ms, and 2 of the 4 searches overran by more than 5 % (105 ms); the pedestrian
    decisions' figures use 3 of them."""
    records = [_record(90.0, True), _record(104.0, True), _record(106.0, False),
               _record(112.0, True)]  # fmt: skip

    def episodes(*args: Any) -> Iterator[list[dict[str, Any]]]:
        yield records

    monkeypatch.setattr(bench, "_episodes", episodes)
    r = bench.bench_planner(n_decisions=3, time_budget_s=0.1)
    assert r["searches"] == 4.0 and r["decisions"] == 3.0
    assert r["pt_ms_max"] == 112.0
    assert r["pt_overrun_ms_max"] == pytest.approx(12.0)
    assert r["pt_overrun_5pct_share"] == 0.5
    assert r["pt_ms_p50"] == 104.0


def test_overrun_is_negative_when_every_search_ends_early(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(bench, "_episodes", lambda *a: iter([[_record(40.0, True)]]))
    r = bench.bench_planner(n_decisions=1, time_budget_s=0.25)
    assert r["pt_overrun_ms_max"] == pytest.approx(-210.0)
    assert r["pt_overrun_5pct_share"] == 0.0
