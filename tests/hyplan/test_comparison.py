"""The benchmark report (hyplan.metrics.comparison, ``hyplan report``) on a hand-made run
whose outcomes are known: the paper's orderings checked by hand, the tables beside the
paper's values, the figures written."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from hyplan.cli import main
from hyplan.metrics import metrics_from_run
from hyplan.metrics.comparison import check_claims, table_i, write_benchmark_report
from hyplan.metrics.paper import CLAIMS, PAPER_TABLE_I
from hyplan.recording import RunWriter, episode_filename

DT = 0.25


def _episode(run: RunWriter, method: str, scene: str, *, crash: bool, pt: float | None,
             steps: int = 8) -> None:
    meta = {"method": method, "scene_id": scene, "scenario": scene.split("/")[0],
            "split": "test", "seed": 0, "config": {}, "code_version": "test"}
    with run.episode(meta) as w:
        for i in range(steps):
            last = i == steps - 1
            step = {
                "ego": {"x": 2.0 * i, "y": 0.0, "yaw": 0.0, "speed": 8.0, "steer": 0.0},
                "exo": {"x": [60.0], "y": [-4.0], "yaw": [1.57], "speed": [1.2], "kind": [0],
                        "present": [True], "visible": [True]},
                "action": {"acc": 1, "steer": 0.0}, "reward": {"speed": -0.01},
                "events": ({"crash": True} if crash else {"goal": True}) if last else {},
                "exec_ms": 10.0 if pt is None else pt + 1.0,
            }
            if pt is not None:
                step["planner"] = {"stats": {"PT": pt, "BNN": 4 * pt, "PTN": 2.0, "PTD": 3.0,
                                             "OBF": 1.0}, "pi": [0.2, 0.3, 0.5]}
            w.write_step(i * DT, step)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bench") / "run"
    run = RunWriter(root, {"methods": ["hyplan", "isdespotp", "navppo"], "split": "test",
                           "code_version": "test", "config": {}})
    # crashes per 4 scenes of S1 and S2: hyplan 1, isdespotp 3, navppo 2 (of 8)
    plan = {"hyplan": (1, 50.0), "isdespotp": (3, 80.0), "navppo": (2, None)}
    for method, (n_crash, pt) in plan.items():
        for k in range(8):
            fam = "S1" if k < 4 else "S2"
            _episode(run, method, f"{fam}/test/{k:04d}", crash=k < n_crash, pt=pt)
    return root


def test_claims_checked_on_hand_made_outcomes(run_dir: Path) -> None:
    report = metrics_from_run(run_dir)
    checks = {c.claim.text: c for c in check_claims(report)}
    lowest = checks["HyPlan has the lowest crash rate"]
    # S1: hyplan 1/4, isdespotp 3/4, navppo 2/4; S2: 0 for all -> means 12.5 / 37.5 / 25
    assert lowest.ours == pytest.approx({"hyplan": 12.5, "isdespotp": 37.5, "navppo": 25.0})
    assert lowest.holds is True and lowest.holds_in_paper is True
    assert checks["IS-DESPOTp crashes most"].holds is True
    assert checks["HyPlan plans fastest (PT)"].holds is True  # 50 vs 80 ms
    assert checks["HyPlan evaluates the fewest belief nodes (BNN)"].holds is True
    # PTD ties at 3.0: a tie does not hold
    assert checks["HyPlan has the shallowest trials (PTD)"].holds is False
    # methods that are absent: not measured
    assert checks["LEADER plans slowest (PT)"].holds is None
    assert len(checks) == len(CLAIMS)


def test_table_i_sets_the_papers_values_beside_ours(run_dir: Path) -> None:
    rows = table_i(metrics_from_run(run_dir))
    hy = next(r for r in rows if r.startswith("| HyPlan |"))
    assert f"({PAPER_TABLE_I['hyplan']['crash']:.2f})" in hy and "12.50 [" in hy
    assert rows[2].startswith("| IS-DESPOTp |")  # the paper's order: IS-DESPOTp first


def test_report_files(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "results"
    readme = write_benchmark_report(metrics_from_run(run_dir), out, commands=["hyplan x"],
                                    discussion="## Why\n\nbecause")
    text = readme.read_text()
    for part in ("## Table I", "## Table II", "## The paper's orderings", "hyplan x",
                 "## Why", "rates.png", "pt_vs_bnn.png", "## Per scenario"):
        assert part in text
    assert "## HyPlan's ablation" not in text  # no variant in the run
    for png in ("rates.png", "pt_vs_bnn.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and (img < 250).any()


def test_cli_report_uses_the_scenes_common_to_every_method(run_dir: Path, tmp_path: Path,
                                                           capsys) -> None:
    extra = RunWriter(run_dir, {}, exist_ok=True)
    _episode(extra, "navppo", "S3/test/0000", crash=True, pt=None)  # only navppo has S3
    out = tmp_path / "rep"
    assert main(["report", str(run_dir), "--out", str(out)]) == 0
    text = (out / "README.md").read_text()
    assert "16: S1 8" not in text and "scenes (common to every method): 8: S1 4, S2 4" in text
    assert main(["report", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "no such run folder" in capsys.readouterr().err
    (run_dir / episode_filename("navppo", "S3/test/0000", 0)).unlink()


def test_method_rate_interval_is_agresti_coull_over_scenarios_and_clipped(run_dir: Path):
    # hyplan: S1 1 crash of 4, S2 0 of 4; per scenario (k + z^2/2) / (n + z^2)
    z = 1.959963984540054
    var = 0.0
    for k in (1, 0):
        p = (k + z * z / 2) / (4 + z * z)
        var += p * (1 - p) / (4 + z * z)
    half = 100 * z * var**0.5 / 2
    m = metrics_from_run(run_dir).method("hyplan")
    assert m.crash_pct == pytest.approx(12.5)
    assert m.crash_ci == pytest.approx((0.0, 12.5 + half))  # 12.5 - half < 0: clipped
    assert half == pytest.approx(22.65, abs=0.01)


def test_report_compares_the_ablation_on_its_own_common_scenes(run_dir: Path,
                                                               tmp_path: Path) -> None:
    only = metrics_from_run(run_dir, methods=["hyplan"])
    assert [m.method for m in only.methods] == ["hyplan"] and only.methods[0].n_episodes == 8
    extra = RunWriter(run_dir, {}, exist_ok=True)
    for k in range(2):  # a variant that ran 2 of the 8 scenes: crashes in both
        _episode(extra, "hyplan_no_pruning", f"S1/test/{k:04d}", crash=True, pt=60.0)
    out = tmp_path / "rep"
    try:
        assert main(["report", str(run_dir), "--out", str(out)]) == 0
    finally:
        for k in range(2):
            (run_dir / episode_filename("hyplan_no_pruning", f"S1/test/{k:04d}", 0)).unlink()
    text = (out / "README.md").read_text()
    # the methods keep their 8 common scenes; the ablation compares on the variant's 2
    assert "scenes (common to every method): 8: S1 4, S2 4" in text
    assert "ablation scenes (common to HyPlan's variants): 2: S1 2" in text
    abl = text.split("## HyPlan's ablation", 1)[1].split("##", 1)[0]
    # full HyPlan on S1/0000-0001: one crash (k < 1) of 2; the variant 2 of 2
    assert "| full (Alg. 4) | 50.00 [" in abl and "| no vertical pruning | 100.00 [" in abl
    # paired with the full planner on those 2 scenes: crash differences (0, 100) pp, mean
    # 50, resampled means 0 / 50 / 100 (1/4, 1/2, 1/4); BNN 4 x PT: 240 - 200 on both
    assert "| +50.00 [+0.00, +100.00] | +40.0 [+40.0, +40.0] | 2 |" in abl
