"""The hyplan command end to end on tiny runs, and the rollout's fallback on agent failure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from envs import Action, Simulator, parse_scene_id
from hyplan.cli import main
from hyplan.recording import read_episode
from hyplan.rollout import Decision, ReactiveDriver, run_episode, run_scenes


def test_scenes_lists_counts(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert "23148 scenes" in out and "test 11592 (50.1 %)" in out
    assert main(["scenes", "--scenario", "S9"]) == 0
    assert "building" in capsys.readouterr().out


def test_simulate_records_and_metrics_reads(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    assert main(["simulate", "--agent", "reactive", "--scenario", "S4", "--scenario", "S9",
                 "--limit", "2", "--out", str(run)]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "S4" in out and "S9" in out and "crash %" in out
    files = sorted(run.glob("*.mcap"))
    assert len(files) == 4
    ep = read_episode(files[0])
    assert ep.summary is not None and ep.meta["method"] == "reactive"
    assert main(["metrics", str(run)]) == 0
    assert (run / "metrics.md").exists() and (run / "metrics.png").exists()
    assert "SI90" in capsys.readouterr().out


def test_unknown_scenario_is_a_clear_error(capsys) -> None:
    assert main(["simulate", "--scenario", "S42", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'S42'" in err and "allowed: S1" in err


class _Broken:
    """Fails every other decision, and once returns a NaN steering angle."""

    name = "broken"

    def __init__(self, sim: Simulator) -> None:
        self.inner = ReactiveDriver(sim)
        self.calls = 0

    def reset(self, scene) -> None:
        self.inner.reset(scene)

    def act(self, state, obs, hist) -> Decision:
        self.calls += 1
        if self.calls == 3:
            return Decision(int(Action.MAINTAIN), float("nan"))
        if self.calls % 2 == 0:
            raise RuntimeError("planner exploded")
        return self.inner.act(state, obs, hist)


def test_a_failing_agent_never_crashes_the_run(tmp_path: Path) -> None:
    sim = Simulator()
    agent = _Broken(sim)
    [res] = run_scenes([parse_scene_id("S1/test/0000")], agent, sim, tmp_path / "r")
    assert res.steps > 10 and res.fallbacks >= res.steps // 2
    ep = read_episode(res.path)
    assert ep.summary["extra"]["fallbacks"] == res.fallbacks
    # fallback decisions decelerate
    acc = np.asarray(ep.steps.acc)
    assert (acc[1::2] == Action.DECELERATE).all()
    assert ep.steps.fallback[1] == "RuntimeError: planner exploded"
    assert ep.steps.fallback[2].startswith("ValueError: invalid action")
    assert ep.steps.fallback[0] is None


def test_episode_result_matches_the_recorded_summary(tmp_path: Path) -> None:
    sim = Simulator()
    [res] = run_scenes([parse_scene_id("S3/test/0594")], ReactiveDriver(sim), sim, tmp_path)
    ep = read_episode(res.path)
    assert res.crash and ep.summary["crash"] and ep.summary["outcome"] == "crash"
    assert ep.summary["steps"] == res.steps
    assert ep.summary["return"] == pytest.approx(res.ret)
    direct = run_episode(sim, parse_scene_id("S3/test/0594"), ReactiveDriver(sim))
    assert direct.steps == res.steps and direct.ret == pytest.approx(res.ret)


def test_demo_runs(tmp_path: Path, capsys) -> None:
    assert (
        main(["demo", "--agents", "reactive,navppo", "--limit", "1", "--out", str(tmp_path)]) == 0
    )
    out = capsys.readouterr().out
    assert "hyplan view" in out and "Table I" in out
    assert len(list(tmp_path.glob("*.mcap"))) == 18
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["methods"] == ["reactive", "navppo"]
    assert set(manifest["training_days"]) == {"navppo"}


def test_metrics_compares_runs_on_their_common_scenes(tmp_path: Path, capsys) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "--agent", "reactive", "--scene", "S4/test/0000",
                 "--scene", "S4/test/0005", "--out", str(a)]) == 0  # fmt: skip
    assert main(["simulate", "--agent", "oracle", "--scene", "S4/test/0005",
                 "--out", str(b)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["metrics", str(a), str(b), "--same-scenes", "--out", str(tmp_path / "m")]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith(("reactive", "oracle"))]
    # Table I rows: both methods, one scene each (the common one).
    table1 = [r for r in rows if len(r) == 12]
    assert {r[0] for r in table1} == {"reactive", "oracle"}
    assert all(r[-1] == "1" for r in table1)
