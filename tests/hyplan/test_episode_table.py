"""The per-episode table (hyplan.metrics.table) and ``hyplan report TABLE``: the report made
from run folders and the one made from their written table are the same files, byte for
byte; aggregates of hand-made rows against values worked out by hand; a truncated or
aborted episode counts for no scene (issue 22, row 8).

Hand-made rows (``_hand_rows``), method "a" on two scenarios, one seed per scene unless said:
  S1: 4 scenes, crashes in 0001 only; TTG 10, 12, 14 s on the three goals; exec 10, 20,
      30, 40 ms; PT 100 on every scene.
  S2: 2 scenes, scene 0000 twice (seeds 0 and 1: crash, goal at 8 s), scene 0001 goal at
      6 s; exec 50 (both seeds) and 70 ms; PT 200 and 400 (seeds of 0000), 600.
  Per scene first (seeds averaged), then per scenario, then over scenarios:
  crash S1 = 25 %, S2 = mean(50, 0) = 25 % -> 25 %; Wilson intervals on the episodes:
      S1 1 of 4, S2 1 of 3 (three episodes: the seeds count as episodes there);
  TTG S1 = mean(12 [0000], 10, 14) ... the goals: 0000 10 s, 0002 12 s, 0003 14 s -> 12;
      S2 = mean(8 [0000, only the goal seed], 6) = 7 -> 9.5 over scenarios;
  exec S1 = 25, S2 = mean(50, 70) = 60 -> 42.5;
  PT S1 = 100, S2 = mean(mean(200, 400), 600) = 450 -> 275.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from hyplan.cli import main
from hyplan.metrics import (
    EpisodeOutcome,
    EpisodeTable,
    metrics_from_run,
    metrics_from_table,
    read_table,
    table_from_runs,
    wilson_interval,
    write_table,
)
from hyplan.metrics.table import SETTING_NAMES, EpisodeTableError, RunInfo, method_settings
from hyplan.recording import RunWriter, episode_filename, read_episode

DT = 0.25
OUTPUTS = ("README.md", "metrics.csv", "metrics.json", "episodes.csv.gz", "rates.png",
           "pt_vs_bnn.png")


def _episode(run: RunWriter, method: str, scene: str, *, crash: bool, pt: float | None,
             steps: int = 6, seed: int = 0) -> None:
    meta = {"method": method, "scene_id": scene, "scenario": scene.split("/")[0],
            "split": "test", "seed": seed, "config": {}, "code_version": "0.1.0+gtest"}
    with run.episode(meta) as w:
        for i in range(steps):
            last = i == steps - 1
            step = {
                "ego": {"x": 2.0 * i, "y": 0.0, "yaw": 0.0, "speed": 8.0, "steer": 0.0},
                "exo": {"x": [60.0], "y": [-4.0], "yaw": [1.57], "speed": [1.2], "kind": [0],
                        "present": [True], "visible": [i % 2 == 0]},
                "action": {"acc": 1, "steer": 0.0}, "reward": {"speed": -0.01 * (i + 1)},
                "events": ({"crash": True} if crash else {"goal": True}) if last else {},
                "exec_ms": 3.0 + i / 7 if pt is None else pt / 3 + i,
            }
            if pt is not None:
                step["planner"] = {"stats": {"PT": pt + i / 3, "BNN": 4 * pt, "PTN": 2.5,
                                             "PTD": 3.0 + i, "OBF": 1.1, "NNET": pt / 7},
                                   "pi": [0.2, 0.3, 0.5]}
            w.write_step(i * DT, step)


_AGENT_CONFIGS = {
    "isdespotp": {"search": {"num_scenarios": 500, "max_depth": 20, "time_budget_s": 10.0,
                             "max_trials": 50}},
    "hyplan": {"agent": {"search": {"num_scenarios": 100, "max_depth": 20,
                                    "time_budget_s": 10.0, "max_trials": 3}},
               "sample_action": True},
}
_AGENT_SETTINGS = {
    "hyplan": {"action": "sampled from pi",
               "files": {"checkpoint": {"file": "hyplan.pt", "sha256": "0123456789ab"},
                         "calibration": {"file": "hyplan.crude.json",
                                         "sha256": "ba9876543210"}}},
}


@pytest.fixture()
def run_dir(tmp_path: Path) -> Path:
    """hyplan, isdespotp, navppo and two HyPlan variants on S1 and S2; a truncated file,
    an aborted one, a foreign name; a manifest that promises one scene more than ran."""
    root = tmp_path / "bench"
    methods = ["isdespotp", "navppo", "hyplan", "hyplan_no_pruning", "hyplan_minmax"]
    run = RunWriter(root, {"methods": methods, "split": "test", "seed": 0, "scenes": 7,
                           "code_version": "0.1.0+gtest", "config": {},
                           "training_days": {"hyplan": 0.038, "navppo": 0.027},
                           "agent_configs": _AGENT_CONFIGS,
                           "agent_settings": _AGENT_SETTINGS})  # fmt: skip
    pts = {"isdespotp": 80.0, "navppo": None, "hyplan": 50.0, "hyplan_no_pruning": 60.0,
           "hyplan_minmax": 40.0}
    for m_index, method in enumerate(methods):
        for k in range(6):
            fam = "S1" if k < 4 else "S2"
            crash = (k + m_index) % 4 == 0
            _episode(run, method, f"{fam}/test/{k:04d}", crash=crash, pt=pts[method],
                     steps=5 + (k + m_index) % 3)
    w = run.episode({"method": "navppo", "scene_id": "S2/test/0009", "scenario": "S2",
                     "split": "test", "seed": 0})
    w.write_step(0.0, {"ego": {"x": 0.0, "y": 0.0, "yaw": 0.0, "speed": 1.0, "steer": 0.0},
                       "action": {"acc": 1, "steer": 0.0}, "exec_ms": 1.0})
    w.abort("KeyboardInterrupt")
    (root / "junk.mcap").write_bytes(np.random.default_rng(3).bytes(500))
    return root


def _same_outputs(a: Path, b: Path) -> None:
    for name in OUTPUTS:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
        if name.endswith(".png"):  # and the pixels, said plainly
            assert np.array_equal(cv2.imread(str(a / name)), cv2.imread(str(b / name)))


def test_report_of_the_table_is_the_report_of_the_runs(run_dir: Path, tmp_path: Path,
                                                       capsys) -> None:
    first, again = tmp_path / "from_runs", tmp_path / "from_table"
    notes = tmp_path / "discussion.md"
    notes.write_text("## Why\n\nbecause\n")
    assert main(["report", str(run_dir), "--out", str(first), "--discussion", str(notes)]) == 0
    table = first / "episodes.csv.gz"
    assert main(["report", str(table), "--out", str(again), "--discussion", str(notes)]) == 0
    _same_outputs(first, again)
    # and once more from the second table: a fixed point
    assert main(["report", str(again / "episodes.csv.gz"), "--out", str(again)]) == 0
    assert (again / "episodes.csv.gz").read_bytes() == table.read_bytes()
    text = (first / "README.md").read_text()
    for part in ("## HyPlan's ablation", "## Table II", "Files not counted (2)",
                 "navppo__S2-test-0009__seed0.mcap: incomplete", "junk.mcap: corrupt",
                 "incomplete run"):
        assert part in text, part
    capsys.readouterr()


def test_table_rows_hold_every_episode_and_its_settings(run_dir: Path, tmp_path: Path) -> None:
    table = table_from_runs([run_dir])
    assert len(table.outcomes) == 30  # 5 methods x 6 scenes; the aborted one is a problem
    assert sorted(p.kind for p in table.problems) == ["corrupt", "incomplete"]
    path = write_table(table, tmp_path / "t.csv.gz")
    back = read_table(path)
    assert back.runs == table.runs and back.problems == table.problems
    for a, b in zip(table.outcomes, back.outcomes, strict=True):
        for name in ("ttg_s", "end_s", "exec_ms", "ret"):  # floats come back bit for bit
            x, y = getattr(a, name), getattr(b, name)
            assert (math.isnan(x) and math.isnan(y)) or x == y
        assert {k: v for k, v in a.effort.items() if math.isfinite(v)} == {
            k: v for k, v in b.effort.items() if math.isfinite(v)}
        assert (a.method, a.scene_id, a.crash, a.settings, a.variant) == (
            b.method, b.scene_id, b.crash, b.settings, b.variant)
    hy = next(o for o in back.outcomes if o.method == "hyplan")
    assert hy.settings == {**dict.fromkeys(SETTING_NAMES, ""), "code_version": "0.1.0+gtest",
                           "K": "100", "depth": "20", "time_budget_s": "10.0",
                           "max_trials": "3", "action": "sampled from pi",
                           "checkpoint": "hyplan.pt", "checkpoint_sha256": "0123456789ab",
                           "calibration": "hyplan.crude.json",
                           "calibration_sha256": "ba9876543210"}
    assert hy.variant == "full"
    assert next(o for o in back.outcomes if o.method == "hyplan_minmax").variant == (
        "minmax-confidence")
    isd = next(o for o in back.outcomes if o.method == "isdespotp")
    assert (isd.settings["K"], isd.settings["max_trials"], isd.settings["action"]) == (
        "500", "50", "argmax")  # an IS-DESPOT* agent without a recorded rule: argmax
    assert next(o for o in back.outcomes if o.method == "navppo").settings["K"] == ""
    # the episode's own figures: hyplan (method 2) on S1/0000 ran 5 + (0 + 2) % 3 steps and
    # reached the goal; its return is the summary's
    first = back.outcomes[0]
    assert (first.method, first.scene_id, first.steps, first.goal) == (
        "hyplan", "S1/test/0000", 7, True)
    summary = read_episode(run_dir / first.file).summary
    assert summary is not None and first.ret == summary["return"]
    # the file is CSV after its comment lines
    lines = gzip.decompress(path.read_bytes()).decode().splitlines()
    assert lines[0] == "# hyplan episode table 1" and lines[1].startswith("# run: {")
    head = next(line for line in lines if not line.startswith("#"))
    assert head.split(",")[:8] == ["run", "file", "method", "variant", "scene_id",
                                   "scenario", "split", "seed"]


def test_the_settings_table_states_every_methods_settings(run_dir: Path, tmp_path: Path,
                                                         capsys) -> None:
    out = tmp_path / "rep"
    assert main(["report", str(run_dir), "--out", str(out)]) == 0
    capsys.readouterr()
    text = (out / "README.md").read_text()
    section = text.split("### Each method's settings", 1)[1].split("## Table I", 1)[0]
    row = next(r for r in section.splitlines() if r.startswith("| HyPlan |"))
    assert row == ("| HyPlan | 100 | 20 | 10.0 | 3 | sampled from pi | hyplan.pt (0123456789ab) "
                   "| hyplan.crude.json (ba9876543210) | - | 0.1.0+gtest | 6 |")
    row = next(r for r in section.splitlines() if r.startswith("| IS-DESPOTp |"))
    assert row.startswith("| IS-DESPOTp | 500 | 20 | 10.0 | 50 | argmax | - | - | - |")
    assert any(r.startswith("| hyplan_no_pruning |") for r in section.splitlines())


def _hand_rows() -> EpisodeTable:
    def o(scene: str, crash: bool, ttg: float, exec_ms: float, pt: float,
          seed: int = 0) -> EpisodeOutcome:
        return EpisodeOutcome(file=f"{scene}-{seed}", method="a", scenario=scene[:2],
                              scene_id=scene, seed=seed, crash=crash, near_miss=False,
                              goal=not crash, timeout=False,
                              ttg_s=math.nan if crash else ttg, end_s=ttg, exec_ms=exec_ms,
                              effort={"PT": pt}, split="test", run="hand")  # fmt: skip

    rows = [o("S1/test/0000", False, 10.0, 10.0, 100.0),
            o("S1/test/0001", True, 3.0, 20.0, 100.0),
            o("S1/test/0002", False, 12.0, 30.0, 100.0),
            o("S1/test/0003", False, 14.0, 40.0, 100.0),
            o("S2/test/0000", True, 2.0, 50.0, 200.0),
            o("S2/test/0000", False, 8.0, 50.0, 400.0, seed=1),
            o("S2/test/0001", False, 6.0, 70.0, 600.0)]  # fmt: skip
    return EpisodeTable(rows, [RunInfo(run="hand", split="test", seed=0, methods=("a",))])


def test_aggregates_of_hand_made_rows_by_hand(tmp_path: Path, capsys) -> None:
    path = write_table(_hand_rows(), tmp_path / "hand.csv")
    rep = metrics_from_table(read_table(path))
    s1, s2, a = rep.scenario("a", "S1"), rep.scenario("a", "S2"), rep.method("a")
    assert (s1.crash_pct, s2.crash_pct, a.crash_pct) == (25.0, 25.0, 25.0)
    assert (s2.n_scenes, s2.n_episodes) == (2, 3)
    z = 1.959963984540054
    # Wilson by hand: p = 1/4, n = 4 and p = 1/3, n = 3
    for r, (k, n) in ((s1, (1, 4)), (s2, (1, 3))):
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        assert r.crash_ci == pytest.approx((100 * (centre - half), 100 * (centre + half)))
    assert wilson_interval(1, 4)[0] == pytest.approx(0.04559, abs=1e-5)
    # The method's interval: Agresti-Coull variances of the two scenarios, combined
    var = sum(((k + z * z / 2) / (n + z * z)) * (1 - (k + z * z / 2) / (n + z * z))
              / (n + z * z) for k, n in ((1, 4), (1, 3)))
    half = 100 * z * math.sqrt(var) / 2
    assert a.crash_ci == pytest.approx((max(0.0, 25 - half), 25 + half))
    assert (s1.ttg_s, s2.ttg_s, a.ttg_s) == (pytest.approx(12.0), pytest.approx(7.0),
                                             pytest.approx(9.5))
    # TTG's interval over S1's three goal scenes: 12 +- z sd / sqrt(3), sd = 2
    assert s1.ttg_ci == pytest.approx((12 - z * 2 / math.sqrt(3), 12 + z * 2 / math.sqrt(3)))
    assert (s1.exec_ms, s2.exec_ms, a.exec_ms) == (25.0, 60.0, 42.5)
    assert (s1.effort["PT"], s2.effort["PT"], a.effort["PT"]) == (100.0, 450.0, 275.0)
    assert math.isnan(a.effort["BNN"])
    # the CLI on the same table: these numbers in the report's tables
    out = tmp_path / "rep"
    assert main(["report", str(path), "--out", str(out)]) == 0
    capsys.readouterr()
    text = (out / "README.md").read_text()
    assert "| a | 0 | 25.00 [" in text and "| 9.50 [" in text
    csv_all = next(line for line in (out / "metrics.csv").read_text().splitlines()
                   if line.startswith("a,ALL,"))
    assert csv_all.split(",")[5] == "25.0"


def test_a_truncated_or_aborted_episode_counts_for_no_scene(tmp_path: Path, capsys) -> None:
    """Issue 22, row 8: method b's second file cut short; the common scenes are 1."""
    root = tmp_path / "run"
    run = RunWriter(root, {"methods": ["a", "b"], "split": "test", "scenes": 2})
    for m in ("a", "b"):
        for k in range(2):
            _episode(run, m, f"S1/test/{k:04d}", crash=False, pt=None, steps=40)
    cut = root / episode_filename("b", "S1/test/0001", 0)
    with open(cut, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[-1]  # type: ignore[union-attr]
    cut.write_bytes(cut.read_bytes()[:chunk.chunk_start_offset + chunk.chunk_length // 2])
    out = tmp_path / "rep"
    assert main(["report", str(root), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "b__S1-test-0001__seed0.mcap" in err
    text = (out / "README.md").read_text()
    assert "scenes (common to every method): 1: S1 1" in text
    assert "scenes per method (complete episodes read): a 2, b 1" in text
    assert "- b__S1-test-0001__seed0.mcap: " in text  # listed as not counted
    assert "incomplete run: 3 of 4 scenes" in text
    assert metrics_from_run(root).method("b").n_episodes == 1


def test_bad_tables_are_one_line_errors(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("method,crash\nx,1\n")
    assert main(["report", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not an episode table" in err[0] and "bad.csv" in err[0]
    good = write_table(_hand_rows(), tmp_path / "t.csv")
    broken = tmp_path / "broken.csv"
    broken.write_text(good.read_text().replace(",test,0,0,0,1,", ",test,0,0,x,1,", 1))
    assert main(["report", str(broken), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "broken.csv, line " in err and "not an episode table row" in err
    with pytest.raises(EpisodeTableError):
        read_table(broken)
    assert main(["report", str(tmp_path / "none.csv.gz"), "--out", str(tmp_path / "o")]) == 2
    assert "no such run folder or episode table" in capsys.readouterr().err


def test_settings_of_a_manifest_without_them_are_empty() -> None:
    assert method_settings({}, "x") == dict.fromkeys(SETTING_NAMES, "")
    got = method_settings({"agent_configs": {"h": {"sample_action": False, "agent": {
        "search": {"num_scenarios": 100, "max_depth": 20, "time_budget_s": 0.1,
                   "max_trials": None}}}}, "code_version": "v"}, "h")
    assert (got["K"], got["time_budget_s"], got["max_trials"], got["action"],
            got["code_version"]) == ("100", "0.1", "", "argmax", "v")
    assert json.dumps(got)  # plain strings


@pytest.mark.slow
def test_a_real_small_run_reports_the_same_from_its_table(tmp_path: Path, capsys) -> None:
    """Cheap agents on one scene of S1 (IS-DESPOTp with 2 trials): the report of the run
    folder and the report of its table are the same files."""
    run = tmp_path / "run"
    assert main(["evaluate", "--agents", "reactive,oracle,isdespotp", "--scenario", "S1",
                 "--limit", "1", "--split", "test", "--max-trials", "2",
                 "--out", str(run)]) == 0
    assert main(["report", str(run), "--out", str(tmp_path / "a")]) == 0
    assert main(["report", str(tmp_path / "a" / "episodes.csv.gz"),
                 "--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    _same_outputs(tmp_path / "a", tmp_path / "b")
    rows = read_table(tmp_path / "a" / "episodes.csv.gz").outcomes
    assert sorted(o.method for o in rows) == ["isdespotp", "oracle", "reactive"]
    isd = next(o for o in rows if o.method == "isdespotp")
    assert isd.settings["max_trials"] in ("2", "2.0") and isd.settings["K"] == "500"
    assert math.isfinite(isd.effort["PT"]) and isd.effort["PTN"] <= 2.0


def test_open_run_records_the_action_rule_and_the_files_with_their_sha256(
        tmp_path: Path) -> None:
    from envs.sim import Simulator
    from hyplan.agents.loop import open_run
    from hyplan.recording import load_manifest

    weights = tmp_path / "w.pt"
    weights.write_bytes(b"abc")  # sha256 ba7816bf8f01cfea... (FIPS 180-2's example)

    class Fake:
        name = "fake"
        action_rule = "argmax"

        def __init__(self) -> None:
            self.files = {"checkpoint": weights, "calibration": tmp_path / "missing.json"}

    class Bare:
        name = "bare"

    open_run(tmp_path / "run", [Fake(), Bare()], Simulator(), "test", 0, 1)
    m = load_manifest(tmp_path / "run")
    assert m is not None
    assert m["agent_settings"] == {
        "fake": {"action": "argmax",
                 "files": {"checkpoint": {"file": "w.pt", "sha256": "ba7816bf8f01"},
                           "calibration": {"file": "missing.json", "sha256": None}}},
        "bare": {}}
    got = method_settings(m, "fake")
    assert (got["action"], got["checkpoint"], got["checkpoint_sha256"],
            got["calibration_sha256"]) == ("argmax", "w.pt", "ba7816bf8f01", "")


RESULTS = Path(__file__).resolve().parents[2] / "results"
RELIABILITY = (RESULTS.parent / "docs" / "results" / "hyplan-deployment" / "calibration"
               / "hyplan" / "reliability.png")


@pytest.mark.skipif(not (RESULTS / "episodes.csv.gz").is_file(),
                    reason="results/episodes.csv.gz is not committed yet: the next full "
                           "benchmark run (results/commands.txt) writes it")
def test_the_committed_report_regenerates_from_the_committed_table(tmp_path: Path,
                                                                  capsys) -> None:
    """``hyplan report results/episodes.csv.gz`` (the report command of
    results/commands.txt with the table in place of the run folder) makes results/ again."""
    out = tmp_path / "results"
    assert main(["report", str(RESULTS / "episodes.csv.gz"), "--out", str(out),
                 "--commands", str(RESULTS / "commands.txt"),
                 "--discussion", str(RESULTS / "discussion.md"),
                 "--reliability", str(RELIABILITY)]) == 0
    capsys.readouterr()
    _same_outputs(RESULTS, out)
    assert (RESULTS / "reliability.png").read_bytes() == (out / "reliability.png").read_bytes()
