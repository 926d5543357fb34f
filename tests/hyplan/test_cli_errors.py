"""What a user gets wrong with ``hyplan evaluate`` / ``simulate`` / ``metrics`` / ``demo``:
each is refused with one line that names the thing and what to do, before anything is
written, and no finished episode is ever lost or relabelled."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hyplan.cli import main
from hyplan.evaluation import EvaluationSettings, episode_complete, run_evaluation
from hyplan.recording import RunLockedError, RunWriter, read_episode
from hyplan.recording.run import LOCK_FILE
from hyplan.recording.writer import part_path

SCENE = "S4/test/0001"
EVAL = ["evaluate", "--agent", "reactive", "--scene", SCENE]


def _err_line(capsys) -> str:
    """The one line of stderr (anything else, a traceback say, fails the test)."""
    err = capsys.readouterr().err.strip().splitlines()
    err = [e for e in err if not e.startswith("hyplan: compiling numba")]
    assert len(err) == 1, err
    return err[0]


def _files(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} if folder.exists() else {}


# -- run folders: one writer, nothing relabelled ------------------------------------------
def test_a_second_writer_is_refused_by_name_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*EVAL, "--out", str(out)]) == 0
    capsys.readouterr()
    before = _files(out)
    # Another process holds the folder (as a running `hyplan evaluate` does).
    with open(out / LOCK_FILE, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.seek(0)
        f.truncate()
        f.write("pid 4242 (hyplan evaluate ...)\n")
        f.flush()
        assert main([*EVAL, "--out", str(out), "--scene", "S4/test/0002"]) == 2
        line = _err_line(capsys)
        assert line == (f"hyplan evaluate: error: run folder {out} is in use by pid 4242 "
                        "(hyplan evaluate ...); wait for that run to finish, or write to "
                        "another --out")
        with pytest.raises(RunLockedError):
            RunWriter(out, {}, exist_ok=True)
    after = _files(out)
    assert {k: v for k, v in after.items() if k != LOCK_FILE} == {
        k: v for k, v in before.items() if k != LOCK_FILE}
    # the lock is gone with its holder: the same command goes on
    assert main([*EVAL, "--out", str(out), "--scene", "S4/test/0002"]) == 0
    assert len(list(out.glob("*.mcap"))) == 2


def test_two_runs_at_once_into_one_folder(tmp_path):
    """Two real processes started together: one runs, the other is refused; every file
    that is there reads as a complete episode."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "hyplan.cli", "evaluate", "--agent", "reactive",
           "--scenario", "S4", "--limit", "3", "--out", str(out)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], results
    refused = next(err for p, (_, err) in zip(procs, results, strict=True) if p.returncode)
    assert "is in use by pid" in refused and "Traceback" not in refused
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 3 and all(episode_complete(f) for f in files)


def test_a_dead_writers_part_file_is_recovered_and_rerun(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*EVAL, "--out", str(out)]) == 0
    (final,) = out.glob("*.mcap")
    # what a `kill -9` mid-episode leaves: a part file, cut short, no file under the name
    part = part_path(final).with_name(f".{final.name}.99999.part")
    data = final.read_bytes()
    final.unlink()
    part.write_bytes(data[: len(data) // 20])  # the steps and the summary gone
    capsys.readouterr()
    assert main([*EVAL, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "0 of 1 episodes already recorded" not in captured.err
    assert "1 episodes run" in captured.out
    assert read_episode(final).complete and not part.exists()


def test_agent_into_a_folder_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*EVAL, "--out", str(out)]) == 0
    capsys.readouterr()
    (ep,) = out.glob("*.mcap")
    stamp = ep.stat().st_mtime_ns
    manifest = (out / "manifest.json").read_text()
    assert main([*EVAL, "--out", str(out), "--seed", "5"]) == 2
    assert "seed: recorded 0, asked 5" in _err_line(capsys)
    assert main(["evaluate", "--agent", "reactive", "--scene", "S4/train/0001", "--out",
                 str(out)]) == 2  # fmt: skip
    assert "split: recorded 'test', asked 'train'" in _err_line(capsys)
    # the same settings resume: the finished episode is kept, not run again
    assert main([*EVAL, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "1 of 1 episodes already recorded" in captured.err
    assert "0 episodes run" in captured.out
    assert ep.stat().st_mtime_ns == stamp
    assert json.loads((out / "manifest.json").read_text())["split"] == json.loads(manifest)[
        "split"]


def test_a_trial_cap_differing_from_the_folders_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["evaluate", "--agent", "isdespotp", "--scene", SCENE, "--out", str(out)]
    assert main([*argv, "--max-trials", "2"]) == 0
    capsys.readouterr()
    assert main([*argv, "--max-trials", "3"]) == 2
    line = _err_line(capsys)
    assert "isdespotp options: recorded" in line and "'search.max_trials': '3'" in line


def test_a_scene_of_another_split_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["evaluate", "--agent", "reactive", "--scene", "S3/train/0001", "--split",
                 "test", "--out", str(out)]) == 2  # fmt: skip
    assert _err_line(capsys) == ("hyplan evaluate: error: --scene S3/train/0001 is not a test "
                                 "scene (--split test); drop --split or name test scenes")
    assert not out.exists()
    # without --split the scenes' own split labels the run
    assert main(["evaluate", "--agent", "reactive", "--scene", "S3/train/0001", "--out",
                 str(out)]) == 0  # fmt: skip
    assert json.loads((out / "manifest.json").read_text())["split"] == "train"


# -- settings: what was asked, or refused -----------------------------------------------
def test_a_misspelt_trial_cap_is_refused_with_the_allowed_names(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["evaluate", "--agent", "isdespotp", "--scene", SCENE, "--max-trials",
                 "isdespot=3", "--out", str(out)]) == 2  # fmt: skip
    assert _err_line(capsys) == ("hyplan evaluate: error: --max-trials isdespot=3: 'isdespot' "
                                 "is not among the methods run (allowed: isdespotp)")
    assert main([*EVAL, "--max-trials", "3", "--out", str(out)]) == 2
    assert _err_line(capsys) == ("hyplan evaluate: error: --max-trials reactive=3: reactive is "
                                 "not an IS-DESPOT* planner (it has no trials to cap)")
    assert not out.exists()


@pytest.mark.parametrize(("value", "why"), [("3.7", "not an integer: '3.7'"),
                                            ("abc", "not an integer: 'abc'"),
                                            ("0", "max_trials is None or >= 1")])
def test_an_integer_field_takes_integers_only(tmp_path, capsys, value, why):
    out = tmp_path / "run"
    assert main(["evaluate", "--agent", "isdespotp", "--scene", SCENE, "--set",
                 f"search.max_trials={value}", "--out", str(out)]) == 2  # fmt: skip
    line = _err_line(capsys)
    assert line.startswith("hyplan evaluate: error: isdespotp: --set search.max_trials=")
    assert why in line and not out.exists()


def test_the_trial_cap_is_set_one_way(tmp_path, capsys):
    assert main(["evaluate", "--agent", "isdespotp", "--scene", SCENE, "--set",
                 "search.max_trials=4", "--max-trials", "3", "--out",
                 str(tmp_path / "r")]) == 2  # fmt: skip
    assert "--max-trials and --set search.max_trials both set" in _err_line(capsys)


def test_the_refusing_agent_is_named(tmp_path, capsys):
    assert main(["evaluate", "--agents", "reactive,isdespotp", "--scene", SCENE, "--set",
                 "calibration=raw", "--out", str(tmp_path / "r")]) == 2  # fmt: skip
    assert _err_line(capsys).startswith(
        "hyplan evaluate: error: isdespotp: --set calibration: DespotAgentConfig has no field")


def test_no_record_is_honoured_for_one_agent_and_refused_for_many(tmp_path, capsys,
                                                                   monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*EVAL, "--no-record"]) == 0
    assert "not recorded: --no-record" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
    assert main(["evaluate", "--agents", "reactive,oracle", "--scene", SCENE,
                 "--no-record"]) == 2  # fmt: skip
    assert "--no-record runs one --agent" in _err_line(capsys)
    assert list(tmp_path.iterdir()) == []


# -- paths: checked before anything runs ---------------------------------------------------
def test_out_on_a_file_or_below_one_is_refused(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main([*EVAL, "--out", str(f)]) == 2
    assert _err_line(capsys) == (f"hyplan evaluate: error: --out {f} is a file, not a "
                                 "folder; name a folder")
    assert main([*EVAL, "--out", str(f / "sub")]) == 2
    assert "cannot write in" in _err_line(capsys)
    assert f.read_text() == "x"


def test_an_unwritable_out_is_refused_before_running(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if Path(p) == ro else real(p, m))
    assert main([*EVAL, "--out", str(ro / "run")]) == 2
    assert _err_line(capsys) == (f"hyplan evaluate: error: --out {ro / 'run'}: cannot write in "
                                 f"{ro} (permission denied); name a folder you can write")
    assert list(ro.iterdir()) == []


def test_json_into_a_missing_folder_is_refused_before_running(tmp_path, capsys):
    out = tmp_path / "run"
    target = tmp_path / "nope" / "r.json"
    assert main([*EVAL, "--out", str(out), "--json", str(target)]) == 2
    assert _err_line(capsys) == (f"hyplan evaluate: error: --json {target}: no folder "
                                 f"{target.parent}; create it or name another file")
    assert not out.exists()


def test_a_corrupt_manifest_is_named(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "manifest.json").write_text('{"split": "test",')
    assert main([*EVAL, "--out", str(out)]) == 2
    line = _err_line(capsys)
    assert line.startswith(f"hyplan evaluate: error: {out / 'manifest.json'} is not valid JSON")
    assert line.endswith("repair it or move it away")
    assert (out / "manifest.json").read_text() == '{"split": "test",'


def test_ray_without_ray_is_refused_before_the_folder_is_made(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "ray" else real(name, *a))
    out = tmp_path / "run"
    assert main([*EVAL, "--backend", "ray", "--out", str(out)]) == 2
    assert "--backend ray needs the optional Ray extra" in _err_line(capsys)
    assert not out.exists()


def test_metrics_on_a_read_only_run_says_where_to_write(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert main([*EVAL, "--out", str(out)]) == 0
    capsys.readouterr()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if Path(p) == out else real(p, m))
    assert main(["metrics", str(out)]) == 2
    line = _err_line(capsys)
    assert "give --out FOLDER to write elsewhere" in line and "permission denied" in line
    monkeypatch.setattr(os, "access", real)
    assert main(["metrics", str(out), "--out", str(tmp_path / "m")]) == 0
    assert (tmp_path / "m" / "metrics.md").is_file()


def test_run_evaluation_refuses_a_file_as_run_folder(tmp_path):
    f = tmp_path / "f"
    f.write_text("")
    with pytest.raises(ValueError, match="is a file, not a run folder"):
        run_evaluation(f, [], EvaluationSettings(("reactive",)))


# -- Ctrl-C -------------------------------------------------------------------------------
def _deliverable_sigint() -> None:
    """In the child before exec: SIGINT with its default action and not blocked, whatever
    this process inherited (a background job starts with SIGINT ignored; a thread of an
    earlier test may have left it blocked in the signal mask, which exec keeps)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@pytest.mark.slow
def test_ctrl_c_says_how_to_resume_and_the_rerun_goes_on(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "hyplan.cli", "evaluate", "--agent", "isdespotp",
           "--scenario", "S1", "--scenario", "S3", "--limit", "12", "--max-trials", "3",
           "--out", str(out)]  # 24 episodes: Ctrl-C comes long before the last one
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_deliverable_sigint)
    deadline = time.monotonic() + 240
    while not list(out.glob("*.mcap")) and time.monotonic() < deadline:
        time.sleep(0.2)
    # Ctrl-C; again after 8 s if the run goes on (as a user would: the first one was seen
    # to be lost now and then in this suite; a second one during the exit would kill it)
    for _ in range(5):
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(8)
            break
        except subprocess.TimeoutExpired:
            continue
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (
        f"hyplan evaluate: interrupted; the finished episodes in {out} are kept: run the "
        "same command again to resume")
    done = [f for f in out.glob("*.mcap") if episode_complete(f)]
    assert 1 <= len(done) < 24
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{len(done)} of 24 episodes already recorded" in rerun.stderr
    assert len([f for f in out.glob("*.mcap") if episode_complete(f)]) == 24
    assert not list(out.glob(".*.part"))
