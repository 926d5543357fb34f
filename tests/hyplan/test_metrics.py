"""Metrics against a hand-made run whose answers are worked out below (REFERENCE.md s. 1, 7).

Run layout (DT = 0.25 s per decision; "vis" = exec ms of the steps with a pedestrian seen,
every other step takes 1000 ms so that counting it would show):

method A (a planner; PT on even steps only, BNN = 2 PT):
  S1 (4 scenes): crash at 5 s, vis (8, 12), PT 100 | goal at 10 s, vis (20,), PT 200 |
                 goal at 12 s with a near miss, vis (25, 35), PT 300 | timeout at 25 s, no
                 visible step, PT 400
  S2 (2 scenes): goal at 8 s, vis (50,), PT 500 | goal at 9 s, vis (60, 80), PT 700
  S3 (1 scene):  written with mcap's low-level Writer: crash at 3 s whose summary also says
                 near_miss (must count as crash only), vis (90, 110), no planner
method B (no planner): S1: 4 goals at 5 s; S2: crash at 2 s, goal at 6 s; S3: goal at 7 s;
  vis (5,) everywhere.

Two-level answers (scenes, then scenarios) and the pooled ones they must differ from:
  A crash  = mean(25, 0, 100) = 41.67   (pooled 2/7 = 28.57)
  A near   = mean(25, 0, 0)   = 8.33    (pooled 1/7 = 14.29)
  A goal   = mean(50, 100, 0) = 50.00   A timeout = mean(25, 0, 0) = 8.33
  A TTG    = mean(11, 8.5)    = 9.75    (S3 has no goal; pooled 39/4 = 9.75 by chance, so
                                          B checks it: mean(5, 6, 7) = 6 vs pooled 33/6)
  A TTG(all) = mean((5+10+12+25)/4, 8.5, 3) = mean(13, 8.5, 3) = 8.1667
  A exec   = mean(mean(10, 20, 30), mean(50, 70), 100) = mean(20, 60, 100) = 60
  A PT     = over the visible steps that planned (even steps): S1 mean(100, 300) = 200 (its
             second and fourth scenes have none: no value, left out), S2 700 (its first scene
             has none) -> mean(200, 700) = 450; BNN = 900 (S3 has no planner and drops out)
  SI90: A = 1 (S2 only); B = 2 (S1 and S3; S2 fails 50 %)
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hyplan.metrics import (
    compute_metrics,
    mean_interval,
    metrics_from_run,
    wilson_interval,
)
from hyplan.recording import RunWriter, episode_filename, read_run
from hyplan.recording import schemas as sc

DT = 0.25


def _record(run: RunWriter, method: str, scenario: str, index: int, *, end_s: float,
            last: dict[str, bool], vis: tuple[float, ...], pt: float | None = None,
            near_miss_at: int | None = None) -> None:
    n = round(end_s / DT)
    meta = {"method": method, "scene_id": f"{scenario}/test/{index:04d}", "scenario": scenario,
            "split": "test", "seed": 0, "config": {}, "code_version": "test"}
    with run.episode(meta) as w:
        for i in range(n):
            j = i - (n - len(vis))  # the last len(vis) steps see the pedestrian
            visible = j >= 0
            events = dict(last) if i == n - 1 else {}
            if near_miss_at == i:
                events["near_miss"] = True
            step: dict[str, Any] = {
                "ego": {"x": 2.0 * i, "y": 0.0, "yaw": 0.0, "speed": 8.0, "steer": 0.0},
                "exo": {"x": [60.0], "y": [-4.0], "yaw": [1.57], "speed": [1.2], "kind": [0],
                        "present": [True], "visible": [visible]},
                "action": {"acc": 1, "steer": 0.0},
                "reward": {"speed": -0.01},
                "events": events,
                "exec_ms": vis[j] if visible else 1000.0,
            }
            if pt is not None and i % 2 == 0:
                step["planner"] = {"stats": {"PT": pt, "BNN": 2 * pt, "NNET": 1.0, "PTN": 1.0,
                                             "PTD": 1.0, "OBF": 1.0}, "pi": [0.2, 0.3, 0.5]}
            w.write_step(i * DT, step)


def _low_level_episode(path: Path) -> None:
    """A HyPlan episode written with mcap's own Writer, not ours: the reader must not
    merely mirror EpisodeWriter. No ped_visible flag (the reader falls back on exo.visible),
    no metadata record, no planner, and a summary that breaks the near-miss rule."""
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4)
        w.start()
        ids = {}
        for topic, name in ((sc.TOPIC_META, "hyplan.EpisodeMeta"), (sc.TOPIC_STEP, "hyplan.Step"),
                            (sc.TOPIC_SUMMARY, "hyplan.EpisodeSummary")):
            sid = w.register_schema(name, "jsonschema", b"{}")
            ids[topic] = w.register_channel(topic, "json", sid)
        meta = {"schema_version": "hyplan.recording/1", "method": "A", "scene_id": "S3/test/0000",
                "scenario": "S3", "split": "test", "seed": 0}
        w.add_message(ids[sc.TOPIC_META], 0, json.dumps(meta).encode(), 0)
        n = 12  # crash at 3 s
        for i in range(n):
            visible = i >= n - 2
            step = {"index": i, "t_s": i * DT, "t_end_s": (i + 1) * DT,
                    "ego": {"x": i, "y": 0, "yaw": 0, "speed": 5, "steer": 0},
                    "exo": {"x": [30.0], "y": [1.0], "yaw": [0.0], "speed": [1.0], "kind": [0],
                            "present": [True], "visible": [visible]},
                    "action": {"acc": 2, "steer": 0.0}, "reward": {"total": -0.01},
                    "events": {"crash": i == n - 1, "near_miss": i == n - 3},
                    "exec_ms": (90.0, 110.0)[i - (n - 2)] if visible else 1000.0}
            t_ns = round(i * DT * 1e9)
            w.add_message(ids[sc.TOPIC_STEP], t_ns, json.dumps(step).encode(), t_ns)
        summary = {"crash": True, "near_miss": True, "goal": False, "timeout": False,
                   "end_s": 3.0, "ttg_s": None, "steps": n}
        w.add_message(ids[sc.TOPIC_SUMMARY], 3_000_000_000, json.dumps(summary).encode(),
                      3_000_000_000)
        w.finish()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("run")
    run = RunWriter(root / "run", {"methods": ["A", "B"], "split": "test",
                                   "training_days": {"A": 1.5}, "config": {"k": 1},
                                   "code_version": "test"})
    crash, goal, timeout = {"crash": True}, {"goal": True}, {"timeout": True}
    _record(run, "A", "S1", 0, end_s=5, last=crash, vis=(8, 12), pt=100)
    _record(run, "A", "S1", 1, end_s=10, last=goal, vis=(20,), pt=200)
    _record(run, "A", "S1", 2, end_s=12, last=goal, vis=(25, 35), pt=300, near_miss_at=3)
    _record(run, "A", "S1", 3, end_s=25, last=timeout, vis=(), pt=400)
    _record(run, "A", "S2", 0, end_s=8, last=goal, vis=(50,), pt=500)
    _record(run, "A", "S2", 1, end_s=9, last=goal, vis=(60, 80), pt=700)
    _low_level_episode(run.run_dir / episode_filename("A", "S3/test/0000", 0))
    for i in range(4):
        _record(run, "B", "S1", i, end_s=5, last=goal, vis=(5,))
    _record(run, "B", "S2", 0, end_s=2, last=crash, vis=(5,))
    _record(run, "B", "S2", 1, end_s=6, last=goal, vis=(5,))
    _record(run, "B", "S3", 0, end_s=7, last=goal, vis=(5,))
    # Files that must be named and skipped, never counted.
    good = run.run_dir / episode_filename("B", "S3/test/0000", 0)
    with open(good, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]  # type: ignore[union-attr]
    cut = chunk.chunk_start_offset + chunk.chunk_length // 2  # inside the only chunk
    (run.run_dir / episode_filename("B", "S3/test/0001", 0)).write_bytes(good.read_bytes()[:cut])
    (run.run_dir / "noise.mcap").write_bytes(np.random.default_rng(1).bytes(3000))
    with open(run.run_dir / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("sensor_msgs/Imu", "jsonschema", b"{}")
        cid = w.register_channel("/imu", "json", sid)
        w.add_message(cid, 0, b'{"ax": 1}', 0)
        w.finish()
    return run.run_dir


@pytest.fixture(scope="module")
def report(run_dir: Path) -> Any:
    return metrics_from_run(run_dir)


def test_rates_two_level_and_no_crash_rule(report: Any) -> None:
    a, b = report.method("A"), report.method("B")
    assert a.crash_pct == pytest.approx(125 / 3)  # not the pooled 28.57
    assert a.near_miss_pct == pytest.approx(25 / 3)  # S3's near miss came with a crash
    assert a.goal_pct == pytest.approx(50.0)
    assert a.timeout_pct == pytest.approx(25 / 3)
    assert b.crash_pct == pytest.approx(50 / 3)
    assert b.goal_pct == pytest.approx(250 / 3)
    s1 = report.scenario("A", "S1")
    assert (s1.n_scenes, s1.n_episodes) == (4, 4)
    assert (s1.crash_pct, s1.near_miss_pct, s1.goal_pct, s1.fail_pct) == (25, 25, 50, 50)
    s3 = report.scenario("A", "S3")
    assert (s3.crash_pct, s3.near_miss_pct) == (100.0, 0.0)


def test_si90(report: Any) -> None:
    assert report.method("A").si90 == 1
    assert report.method("B").si90 == 2
    assert [r.si90_pass for r in report.scenarios if r.method == "B"] == [True, False, True]


def test_ttg_over_goal_episodes_and_over_all(report: Any) -> None:
    a, b = report.method("A"), report.method("B")
    assert a.ttg_s == pytest.approx(9.75)
    assert b.ttg_s == pytest.approx(6.0)  # pooled over goal episodes would be 33/6
    assert a.ttg_all_s == pytest.approx((13 + 8.5 + 3) / 3)
    assert b.ttg_all_s == pytest.approx((5 + 4 + 7) / 3)
    assert math.isnan(report.scenario("A", "S3").ttg_s)


def test_exec_ms_only_over_visible_steps(report: Any) -> None:
    assert report.scenario("A", "S1").exec_ms == pytest.approx(20.0)  # timeout ep drops out
    assert report.scenario("A", "S3").exec_ms == pytest.approx(100.0)  # low-level file
    assert report.method("A").exec_ms == pytest.approx(60.0)
    assert report.method("B").exec_ms == pytest.approx(5.0)


def test_table2_effort(report: Any) -> None:
    a = report.method("A")
    assert a.effort["PT"] == pytest.approx(450.0)
    assert a.effort["BNN"] == pytest.approx(900.0)
    assert a.effort["OBF"] == pytest.approx(1.0)
    assert report.scenario("A", "S1").effort["PT"] == pytest.approx(200.0)
    assert all(math.isnan(v) for v in report.method("B").effort.values())


def test_training_days_from_manifest(report: Any) -> None:
    assert report.method("A").training_days == 1.5
    assert report.method("B").training_days is None


def test_bad_files_reported_by_name_and_not_counted(report: Any) -> None:
    kinds = {p.file: p.kind for p in report.problems}
    assert kinds == {"B__S3-test-0001__seed0.mcap": "incomplete", "noise.mcap": "corrupt",
                     "foreign.mcap": "foreign"}
    assert report.method("B").n_episodes == 7 and report.method("A").n_episodes == 7
    assert "noise.mcap" in report.to_terminal() and "foreign.mcap" in report.to_markdown()


def test_wilson_against_hand_values(report: Any) -> None:
    # 1 of 4 and 0 of 2 at z = 1.96 (textbook values).
    lo, hi = wilson_interval(1, 4)
    assert (lo, hi) == pytest.approx((0.04559, 0.69936), abs=1e-4)
    assert wilson_interval(0, 2) == pytest.approx((0.0, 3.8415 / 5.8415), abs=1e-4)
    assert report.scenario("A", "S1").crash_ci == pytest.approx((4.559, 69.936), abs=1e-2)
    assert report.scenario("B", "S2").crash_ci == pytest.approx(
        (100 * wilson_interval(1, 2)[0], 100 * wilson_interval(1, 2)[1]))


def test_mean_interval_by_hand() -> None:
    m, (_lo, hi) = mean_interval([1.0, 2.0, 3.0])
    assert m == 2.0
    assert hi - m == pytest.approx(1.959964 * 1.0 / math.sqrt(3), rel=1e-5)
    assert math.isnan(mean_interval([4.0])[1][0])


def test_outputs(report: Any, tmp_path: Path) -> None:
    md = report.to_markdown()
    assert "| A | 1 | 41.67 | 8.33 | 50.00 | 8.33 | 9.75 |" in md
    term = report.to_terminal().splitlines()
    assert term[0].startswith("Table I")
    assert len({len(line) for line in term[2:5]}) == 1  # rule, A and B rows align
    report.to_csv(tmp_path / "m.csv")
    with open(tmp_path / "m.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 + 2
    all_a = next(r for r in rows if r["method"] == "A" and r["scenario"] == "ALL")
    assert float(all_a["crash_pct"]) == pytest.approx(125 / 3) and all_a["si90"] == "1"
    report.to_json(tmp_path / "m.json")
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["methods"][0]["method"] == "A" and len(data["problems"]) == 3
    report.plot(tmp_path / "m.png")
    img = cv2.imread(str(tmp_path / "m.png"))
    assert img is not None and img.shape[0] > 200 and (img < 250).any()


def test_compute_metrics_skips_incomplete(run_dir: Path) -> None:
    contents = read_run(run_dir, include_incomplete=True)
    rep = compute_metrics(contents.episodes, manifest=contents.manifest)
    assert [p.file for p in rep.problems] == ["B__S3-test-0001__seed0.mcap"]
    assert rep.method("B").n_episodes == 7


# --- incomplete runs and single files ---------------------------------------------------

def _small_run(root: Path, manifest: dict[str, Any], episodes: list[tuple[str, int]],
               aborted: tuple[str, int] | None = None) -> Path:
    """A run folder with one goal episode per (method, index) of S1 and an optional
    episode that a killed process left behind (aborted, no summary)."""
    run = RunWriter(root, {"split": "test", "code_version": "test", **manifest})
    for method, index in episodes:
        _record(run, method, "S1", index, end_s=1.0, last={"goal": True}, vis=(5,))
    if aborted is not None:
        method, index = aborted
        meta = {"method": method, "scene_id": f"S1/test/{index:04d}", "scenario": "S1",
                "split": "test", "seed": 0}
        w = run.episode(meta)
        w.write_step(0.0, {"ego": {"x": 0.0, "y": 0.0, "yaw": 0.0, "speed": 1.0, "steer": 0.0},
                           "action": {"acc": 1, "steer": 0.0}, "exec_ms": 1.0})
        w.abort("KeyboardInterrupt")
    return run.run_dir


def test_incomplete_run_warns_in_every_output(tmp_path: Path) -> None:
    run = _small_run(tmp_path / "run", {"methods": ["A"], "scenes": 5}, [("A", 0), ("A", 1)],
                     aborted=("A", 2))
    report = metrics_from_run(run)
    warning = "incomplete run: 2 of 5 scenes"
    assert report.warnings == [warning]
    assert report.method("A").n_episodes == 2
    assert report.to_terminal().splitlines()[0] == f"WARNING: {warning}"
    assert report.to_markdown().splitlines()[0] == f"> **Warning: {warning}**"
    report.to_csv(tmp_path / "m.csv")
    lines = (tmp_path / "m.csv").read_text().splitlines()
    assert lines[0] == f"# warning: {warning}" and lines[1].startswith("method,scenario")
    report.to_json(tmp_path / "m.json")
    assert json.loads((tmp_path / "m.json").read_text())["warnings"] == [warning]
    report.plot(tmp_path / "m.png")
    img = cv2.imread(str(tmp_path / "m.png"))
    top = img[:24]  # the title line: red text (BGR 0, 0, 200)
    assert ((top[..., 2] > 150) & (top[..., 0] < 80) & (top[..., 1] < 80)).sum() > 20
    assert img.shape[1] >= cv2.getTextSize(f"WARNING: {warning}", cv2.FONT_HERSHEY_SIMPLEX,
                                           0.45, 1)[0][0]


def test_completeness_counts_scenes_times_methods(tmp_path: Path) -> None:
    # The demo's folder: each method ran the manifest's scenes; B was killed after one.
    run = _small_run(tmp_path / "demo", {"methods": ["A", "B"], "scenes": 2},
                     [("A", 0), ("A", 1), ("B", 0)])
    assert metrics_from_run(run).warnings == [
        "incomplete run: 3 of 4 scenes (2 scenes x 2 methods)"]
    done = _small_run(tmp_path / "done", {"methods": ["A"], "scenes": 2}, [("A", 0), ("A", 1)])
    assert metrics_from_run(done).warnings == []
    both = metrics_from_run([done, run])
    assert both.warnings == [f"incomplete run: 3 of 4 scenes (2 scenes x 2 methods) in {run}"]


def test_metrics_of_one_episode_file(run_dir: Path) -> None:
    one = metrics_from_run(run_dir / episode_filename("A", "S1/test/0002", 0))
    s1 = one.scenario("A", "S1")
    assert (s1.n_episodes, s1.goal_pct, s1.near_miss_pct) == (1, 100.0, 100.0)
    assert one.warnings == [] and one.problems == []
    noise = metrics_from_run(run_dir / "noise.mcap")
    assert noise.methods == [] and [p.kind for p in noise.problems] == ["corrupt"]
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        metrics_from_run(run_dir / "missing")


def test_effort_names_are_the_planner_stats() -> None:
    from hyplan.keys import PLANNER_STATS
    from hyplan.metrics import EFFORT_NAMES, effort_unit

    assert sorted(EFFORT_NAMES) == sorted(PLANNER_STATS)
    assert [effort_unit(n) for n in EFFORT_NAMES] == [" ms", " ms", "", "", "", ""]


def test_table2_effort_over_decisions_with_a_pedestrian_visible(tmp_path: Path) -> None:
    # The reference plans only while a pedestrian is observable: Table II averages over those
    # decisions (as exec ms does); an episode where none had one has no value and drops out
    # (hyplan.recording.outcome). Method C has no network: no NNET in its records, so
    # Table II shows "-" for it.
    run = RunWriter(tmp_path / "run", {"methods": ["C"], "split": "test"})

    def episode(index: int, pts: list[float], vis: list[bool]) -> None:
        meta = {"method": "C", "scene_id": f"S1/test/{index:04d}", "scenario": "S1",
                "split": "test", "seed": 0, "config": {}, "code_version": "test"}
        with run.episode(meta) as w:
            for i, (pt, v) in enumerate(zip(pts, vis, strict=True)):
                w.write_step(i * DT, {
                    "ego": {"x": 2.0 * i, "y": 0.0, "yaw": 0.0, "speed": 8.0, "steer": 0.0},
                    "exo": {"x": [60.0], "y": [-4.0], "yaw": [1.57], "speed": [1.2],
                            "kind": [0], "present": [True], "visible": [v]},
                    "action": {"acc": 1, "steer": 0.0}, "reward": {"speed": -0.01},
                    "events": {"goal": True} if i == len(pts) - 1 else {},
                    "exec_ms": 5.0,
                    "planner": {"stats": {"PT": pt, "BNN": 2 * pt, "PTN": 1.0, "PTD": 1.0,
                                          "OBF": 1.0}},
                })  # fmt: skip

    # 1000 ms on the steps without a pedestrian would show; visible ones give mean(10, 30).
    episode(0, [1000.0, 10.0, 1000.0, 30.0], [False, True, False, True])
    episode(1, [40.0, 40.0, 80.0], [False, False, False])  # none visible: no value
    report = metrics_from_run(run.run_dir)
    s1 = report.scenario("C", "S1")
    assert s1.effort["PT"] == pytest.approx(20.0)
    assert s1.effort["BNN"] == pytest.approx(40.0)
    assert s1.exec_ms == pytest.approx(5.0)  # episode 1 has no value, not 5.0 either
    assert math.isnan(report.method("C").effort["NNET"])
    table2 = report.to_markdown().split("Table II")[1].splitlines()
    row = next(r for r in table2 if r.strip("| ").startswith("C"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    head = next(r for r in table2 if "NNET" in r)
    names = [c.strip() for c in head.strip("|").split("|")]
    assert cells[next(i for i, n in enumerate(names) if n.startswith("NNET"))] == "-"
    assert "-" in report.to_terminal().split("Table II")[1]


def test_paired_difference_by_hand() -> None:
    """Crash of a minus b on the shared (scene, seed) pairs: S1 (1, 0) - (0, 0), S2 1 - 0 ->
    per scenario 50 and 100 pp, mean 75; resampling S1's two differences gives 0 / 50 /
    100 (1/4, 1/2, 1/4), so the bootstrap means are 50 / 75 / 100 and the 95 % interval
    [50, 100]. Unshared episodes (another scene, another seed) are left out."""
    from hyplan.metrics import EpisodeOutcome, paired_difference

    def o(method: str, scene: str, crash: bool, seed: int = 0, bnn: float = 10.0):
        return EpisodeOutcome(file="", method=method, scenario=scene.split("/")[0],
                              scene_id=scene, seed=seed, crash=crash, near_miss=False,
                              goal=not crash, timeout=False, ttg_s=1.0, end_s=1.0,
                              exec_ms=1.0, effort={"BNN": bnn})  # fmt: skip

    a = [o("a", "S1/test/0000", True, bnn=14.0), o("a", "S1/test/0001", False),
         o("a", "S2/test/0000", True), o("a", "S2/test/0009", True),
         o("a", "S1/test/0002", True, seed=1)]  # fmt: skip
    b = [o("b", "S1/test/0000", False), o("b", "S1/test/0001", False),
         o("b", "S2/test/0000", False), o("b", "S1/test/0002", False)]  # fmt: skip
    d, (lo, hi), n = paired_difference(a, b, "crash")
    assert n == 3 and d == pytest.approx(75.0)
    assert (lo, hi) == (pytest.approx(50.0), pytest.approx(100.0))
    d, (lo, hi), n = paired_difference(a, b, "BNN")  # S1 (4, 0) -> 2, S2 0 -> mean 1
    assert d == pytest.approx(1.0) and lo == pytest.approx(0.0) and hi == pytest.approx(2.0)
    same, ci, _ = paired_difference(b, b, "goal")
    assert same == 0.0 and ci == (0.0, 0.0)
    none = paired_difference(a[:1], b[1:2], "crash")
    assert none[2] == 0 and math.isnan(none[0])
