"""The hyplan command end to end on tiny runs: every bad input answered in one line, no data
lost, incomplete runs flagged, the viewer's port said, torch's threads, the compile notice."""

from __future__ import annotations

import importlib
import json
import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from envs import Action, Simulator, parse_scene_id
from hyplan import cli
from hyplan.agents import Decision, agent_names, run_episode, run_scenes
from hyplan.agents.reactive import ReactiveAgent
from hyplan.cli import main
from hyplan.recording import EpisodeWriter, RunWriter, episode_filename, read_episode

META = {"method": "reactive", "scenario": "S1", "split": "test", "seed": 0}


def _episode(path: Path, scene_id: str = "S1/test/0000", *, close: bool = True) -> Path:
    """A two-step goal episode written directly (no agent, no simulator)."""
    w = EpisodeWriter(path, {**META, "scene_id": scene_id})
    for i in range(2):
        w.write_step(0.25 * i, {
            "ego": {"x": float(i), "y": 0.0, "yaw": 0.0, "speed": 4.0, "steer": 0.0},
            "action": {"acc": 1, "steer": 0.0}, "reward": {"speed": -0.1},
            "events": {"goal": close and i == 1}, "exec_ms": 2.0})
    if close:
        w.close()
    else:
        w.abort("KeyboardInterrupt")
    return path


def _run(root: Path, scenes: int, complete: int, aborted: int = 0) -> Path:
    """A run folder whose manifest promises ``scenes`` and that holds fewer (a killed run)."""
    run = RunWriter(root, {"methods": ["reactive"], "split": "test", "scenes": scenes})
    for i in range(complete + aborted):
        sid = f"S1/test/{i:04d}"
        _episode(run.path_for("reactive", sid, 0), sid, close=i < complete)
    return root


def test_scenes_lists_counts(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert "23148 scenes" in out and "test 11592 (50.1 %)" in out
    assert main(["scenes", "--scenario", "S9"]) == 0
    assert "building" in capsys.readouterr().out


# --- metrics: bad inputs ----------------------------------------------------------------

def test_metrics_of_a_missing_folder_fails_and_creates_nothing(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "no" / "run"
    assert main(["metrics", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"hyplan metrics: error: no such run folder or episode file: {missing}"
    assert not (tmp_path / "no").exists()
    assert main(["metrics", str(missing), "--out", str(tmp_path / "m")]) == 2
    assert not (tmp_path / "m").exists()


def test_metrics_of_an_empty_folder_is_an_error(tmp_path: Path, capsys) -> None:
    assert main(["metrics", str(tmp_path)]) == 1
    assert capsys.readouterr().err.strip() == f"hyplan metrics: error: no episodes in {tmp_path}"
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "junk.mcap").write_bytes(b"\x00" * 10)  # only a bad file: named, then the error
    assert main(["metrics", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "junk.mcap: corrupt" in err and err.strip().endswith(f"no episodes in {tmp_path}")


def test_metrics_of_one_file_writes_next_to_it(tmp_path: Path, capsys) -> None:
    run = _run(tmp_path / "run", scenes=2, complete=2)
    f = run / episode_filename("reactive", "S1/test/0001", 0)
    assert main(["metrics", str(f)]) == 0
    out = capsys.readouterr().out
    assert "Table I" in out and "WARNING" not in out  # a file is not an incomplete run
    stem = f.name.removesuffix(".mcap")
    for ext in ("md", "csv", "json", "png"):
        assert (run / f"{stem}.metrics.{ext}").exists()
    assert not (run / "metrics.md").exists()  # the run's own report is never overwritten
    assert main(["metrics", str(f), "--out", str(tmp_path / "m")]) == 0
    assert (tmp_path / "m" / "metrics.md").exists()
    (tmp_path / "a-file").write_text("x")
    assert main(["metrics", str(f), "--out", str(tmp_path / "a-file")]) == 2


def test_metrics_of_a_killed_run_warns_everywhere(tmp_path: Path, capsys) -> None:
    run = _run(tmp_path / "run", scenes=5, complete=2, aborted=1)
    assert main(["metrics", str(run)]) == 0
    cap = capsys.readouterr()
    warning = "incomplete run: 2 of 5 scenes"
    assert cap.out.splitlines()[0] == f"WARNING: {warning}"  # above the tables
    assert cap.out.index(warning) < cap.out.index("Table I")
    assert f"hyplan metrics: warning: {warning}" in cap.err
    assert "incomplete: aborted (KeyboardInterrupt)" in cap.err  # the killed episode, named
    assert warning in (run / "metrics.md").read_text().splitlines()[0]
    assert (run / "metrics.csv").read_text().startswith(f"# warning: {warning}\n")
    assert json.loads((run / "metrics.json").read_text())["warnings"] == [warning]


# --- argument errors --------------------------------------------------------------------

@pytest.mark.parametrize("command", ["simulate", "evaluate", "demo"])
@pytest.mark.parametrize("limit", ["0", "-1", "two"])
def test_limit_must_be_a_positive_integer(command: str, limit: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--limit", limit])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --limit" in err and ("positive integer" in err or "not an integer" in err)


def test_threads_must_be_a_positive_integer(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["simulate", "--threads", "0"])
    assert "argument --threads" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["simulate", "--agent", "nosuch"],
                                  ["evaluate", "--agent", "nosuch"],
                                  ["demo", "--agents", "reactive,nosuch"]])
def test_an_unknown_agent_is_one_line_with_the_allowed_names(argv: list[str], tmp_path: Path,
                                                             capsys) -> None:
    assert main([*argv, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown agent 'nosuch'" in err
    assert f"allowed: {', '.join(agent_names())}" in err
    assert not (tmp_path / "run").exists()


def test_unknown_scenario_is_a_clear_error(capsys) -> None:
    assert main(["simulate", "--scenario", "S42", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'S42'" in err and "allowed: S1" in err


def test_torch_threads_are_set_before_the_command_runs(monkeypatch) -> None:
    import torch

    seen: list[int] = []
    monkeypatch.setattr(cli, "cmd_simulate", lambda args: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    try:
        assert main(["simulate"]) == 0  # default: one thread
        assert main(["evaluate", "--threads", "2"]) == 0
    finally:
        torch.set_num_threads(before)
    assert seen == [cli.DEFAULT_THREADS, 2] and cli.DEFAULT_THREADS == 1


# --- view ---------------------------------------------------------------------------------

def test_view_says_which_port_it_took_when_the_asked_one_is_taken(tmp_path: Path, capsys,
                                                                  monkeypatch) -> None:
    import viewer

    f = _episode(tmp_path / episode_filename("reactive", "S1/test/0000", 0))
    served: list[Any] = []
    monkeypatch.setattr(viewer, "serve_forever", lambda app: (served.append(app), app.stop()))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["view", str(f), "--port", str(port)]) == 0
    (app,) = served
    cap = capsys.readouterr()
    assert app.port != port
    assert f"hyplan view: port {port} in use; serving on port {app.port} instead" in cap.err
    assert f"HyPlan viewer on http://127.0.0.1:{app.port}/" in cap.out
    assert main(["view", str(tmp_path / "missing.mcap")]) == 2


# --- first run: numba compiles --------------------------------------------------------------

def test_cold_kernel_modules_tells_a_first_run(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "hyplan_cold_kernels.py").write_text(
        "from numba import njit\n\n\n"
        "@njit(cache=True, inline='always')\ndef _helper(x):\n    return x + 1\n\n\n"
        "@njit(cache=True)\ndef kernel(x):\n    return _helper(x) * 2\n\n\n"
        "@njit(cache=True)\ndef unused(x):\n    return x\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    mod = importlib.import_module("hyplan_cold_kernels")
    try:
        assert cli.cold_kernel_modules([mod]) == ["hyplan_cold_kernels"]
        assert mod.kernel(1) == 4  # compiles and writes the cache next to the module
        assert cli.cold_kernel_modules([mod]) == []  # warm, though `unused` never compiled
        assert list((tmp_path / "__pycache__").glob("hyplan_cold_kernels.kernel-*.nbi"))
    finally:
        sys.modules.pop("hyplan_cold_kernels", None)


def test_the_compile_notice_goes_to_stderr(monkeypatch, capsys) -> None:
    monkeypatch.setattr(cli, "cold_kernel_modules", lambda: ["envs._kernels"])
    cli._warn_if_compiling()
    err = capsys.readouterr().err
    assert "compiling numba kernels (envs._kernels); first run only" in err
    monkeypatch.setattr(cli, "cold_kernel_modules", lambda: [])
    cli._warn_if_compiling()
    assert capsys.readouterr().err == ""


# --- whole runs (a couple of short reactive episodes) -----------------------------------

def test_simulate_records_and_metrics_reads(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    assert main(["simulate", "--agent", "reactive", "--scenario", "S4", "--scenario", "S9",
                 "--limit", "1", "--out", str(run)]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "S4" in out and "S9" in out and "crash %" in out
    files = sorted(run.glob("*.mcap"))
    assert len(files) == 2
    ep = read_episode(files[0])
    assert ep.summary is not None and ep.meta["method"] == "reactive"
    assert ep.scene_params is not None and ep.scene_params["scene_id"] == ep.scene_id
    assert main(["metrics", str(run)]) == 0
    assert (run / "metrics.md").exists() and (run / "metrics.png").exists()
    out = capsys.readouterr().out
    assert "SI90" in out and "WARNING" not in out  # complete: 2 of 2 scenes


class _Broken:
    """Fails every other decision, and once returns a NaN steering angle."""

    name = "broken"

    def __init__(self, sim: Simulator) -> None:
        self.inner = ReactiveAgent(sim)
        self.calls = 0

    def reset(self, scene=None, seed=None) -> None:
        self.inner.reset(scene, seed)

    def act(self, obs) -> Decision:
        self.calls += 1
        if self.calls == 3:
            return Decision(int(Action.MAINTAIN), float("nan"))
        if self.calls % 2 == 0:
            raise RuntimeError("planner exploded")
        return self.inner.act(obs)


def test_a_failing_agent_never_crashes_the_recorded_run(tmp_path: Path) -> None:
    sim = Simulator()
    [res] = run_scenes([parse_scene_id("S1/test/0000")], _Broken(sim), sim, tmp_path / "r")
    assert res.steps > 10 and res.fallbacks >= res.steps // 2
    ep = read_episode(res.path)
    assert ep.summary["extra"]["fallbacks"] == res.fallbacks
    acc = np.asarray(ep.steps.acc)
    assert (acc[1::2] == Action.DECELERATE).all()  # fallback decisions decelerate
    assert "RuntimeError: planner exploded" in ep.steps.fallback[1]
    assert "invalid action" in ep.steps.fallback[2]
    assert ep.steps.fallback[0] is None


def test_episode_outcome_matches_the_recorded_summary(tmp_path: Path) -> None:
    sim = Simulator()
    [res] = run_scenes([parse_scene_id("S3/test/0904")], ReactiveAgent(sim), sim, tmp_path)
    ep = read_episode(res.path)
    assert res.crash and ep.summary["crash"] and ep.summary["outcome"] == "crash"
    assert ep.summary["steps"] == res.steps
    assert ep.summary["return"] == pytest.approx(res.ret)
    direct = run_episode(sim, parse_scene_id("S3/test/0904"), ReactiveAgent(sim))
    assert direct.steps == res.steps and direct.ret == pytest.approx(res.ret)


def _missing_checkpoint(sim: Simulator) -> None:
    raise FileNotFoundError("no checkpoint broken.pt")


def test_demo_makes_every_agent_before_running_any(tmp_path: Path, capsys,
                                                   monkeypatch) -> None:
    from hyplan.agents import registry

    monkeypatch.setitem(registry.AGENTS, "broken", f"{__name__}:_missing_checkpoint")
    out = tmp_path / "demo"
    assert main(["demo", "--agents", "reactive,broken", "--limit", "1", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == "hyplan demo: error: no checkpoint broken.pt"
    assert not out.exists()  # reactive did not run first only to be left half done


def test_demo_runs(tmp_path: Path, capsys) -> None:
    assert main(["demo", "--agents", "reactive,navppo", "--limit", "1", "--out",
                 str(tmp_path)]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "hyplan view" in out and "Table I" in out and "WARNING" not in out
    # 9 families x (1 sampled + 1 crossing scene, once where they coincide) x 2 methods
    from hyplan.cli import demo_scenes

    n = len(demo_scenes(1))
    assert 9 < n <= 18 and len(list(tmp_path.glob("*.mcap"))) == 2 * n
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


def test_demo_scenes_are_the_sample_plus_a_crossing_scene_per_family() -> None:
    from envs import BENCHMARK_FAMILIES, scenes
    from hyplan.cli import DEMO_CROSSING_SCENES, demo_scenes

    chosen = [s.scene_id for s in demo_scenes(3)]
    assert chosen == [s.scene_id for s in demo_scenes(3)]  # reproducible
    sample = {s.scene_id for s in scenes(list(BENCHMARK_FAMILIES), "test", 3)}
    assert set(chosen) == sample | set(DEMO_CROSSING_SCENES) and len(set(chosen)) == len(chosen)
    assert sorted(c.split("/")[0] for c in DEMO_CROSSING_SCENES) == sorted(BENCHMARK_FAMILIES)


@pytest.mark.parametrize("sid", __import__("hyplan.cli").cli.DEMO_CROSSING_SCENES)
def test_demo_crossing_scenes_put_the_pedestrian_in_front_of_the_ego(sid: str) -> None:
    from envs import Simulator, parse_scene_id
    from hyplan.agents import make_agent, run_episode

    sim = Simulator()
    ahead: list[float] = []

    def look(rec, dec) -> None:  # a pedestrian in the ego's lane, 0-25 m ahead of it
        e, x = rec.ego, rec.exo
        c, s = np.cos(e["yaw"]), np.sin(e["yaw"])
        for i in range(len(x["x"])):
            if x["present"][i] and x["kind"][i] == 0:
                dx, dy = x["x"][i] - e["x"], x["y"][i] - e["y"]
                fwd, lat = c * dx + s * dy, -s * dx + c * dy
                if 0.0 < fwd < 25.0 and abs(lat) < 1.5:
                    ahead.append(fwd)

    run_episode(sim, parse_scene_id(sid), make_agent("reactive", sim), on_step=look)
    assert ahead


def test_bench_hyplan_refuses_an_unknown_agent_by_name(capsys) -> None:
    assert main(["bench", "hyplan", "--agents", "isdespotp,hyplan_typo"]) == 2
    err = capsys.readouterr().err
    assert "hyplan_typo" in err and "hyplan_minmax" in err  # the allowed names are listed


def test_bench_hyplan_times_the_named_agents_with_ratios_to_the_first() -> None:
    from hyplan.bench.decisions import bench_hyplan

    out = bench_hyplan(scenes=("S6/test/0100",), agents=("isdespotp", "hyplan_minmax"),
                       max_decisions=3)  # fmt: skip
    assert out["isdespotp_decisions"] >= 1 and out["hyplan_minmax_decisions"] >= 1
    assert out["hyplan_minmax_ratio_p50"] == pytest.approx(
        out["hyplan_minmax_decision_ms_p50"] / out["isdespotp_decision_ms_p50"])
    assert out["isdespotp_network_ms"] == 0.0 and out["hyplan_minmax_network_ms"] > 0.0
    assert "ratio_p50" not in out  # the paper's claim is HyPlan's ratio; hyplan not timed
