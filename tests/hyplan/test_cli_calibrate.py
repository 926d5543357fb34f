"""`hyplan calibrate` refuses what would overwrite or mislabel a calibration (issue 22, row
3): the shipped file and any existing file need --overwrite; rows are stamped with the
critic that made them and another critic's rows are refused by name; bad rows files are
one-line errors; every check runs before anything is written. The fit itself is checked
against the normalised errors computed from the rows by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibration.crude import normalised_errors
from calibration.fit import samples_from_rows
from calibration.store import file_sha256
from hyplan.agents.learners import calibration_path, checkpoint_path
from hyplan.calibrate import RowsError, check_rows, critic_stamp, read_rows
from hyplan.cli import main

GAMMA, LAM = 0.98, 0.9  # the shipped critics' train_config


def _stamp(critic: str = "hyplan", sha: str | None = None) -> dict:
    return critic_stamp(critic, sha or file_sha256(checkpoint_path(critic)), 10)


def _rows(stamp: dict | None, n_scenes: int = 4) -> list[dict]:
    rng = np.random.default_rng(3)
    rows = []
    for fam in ("S1", "S2"):
        for i in range(n_scenes):
            g = np.cumsum(rng.uniform(0, 0.2, 5))[::-1].copy()
            row = {"scene_id": f"{fam}/calibration/{i:04d}", "family": fam, "crash": i == 0,
                   "goal": i != 0, "returns": g.tolist(),
                   "mc_mean": (g + rng.normal(0, 0.1, 5)).tolist(),
                   "mc_std": rng.uniform(0.02, 0.05, 5).tolist()}  # fmt: skip
            if stamp is not None:
                row["critic"] = stamp
            rows.append(row)
    return rows


def _write(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def _calibrate(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    code = main(["calibrate", "--per-family", "0", *args])
    err = capsys.readouterr().err.strip()
    return code, err


def _one_line_error(err: str, *needles: str) -> None:
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("hyplan calibrate: error: "), err
    for n in needles:
        assert n in err, (n, err)


def test_the_shipped_calibration_is_not_replaced_without_overwrite(tmp_path, capsys) -> None:
    shipped = calibration_path("hyplan")
    before = file_sha256(shipped)
    rows = _write(tmp_path / "rows.jsonl", _rows(_stamp()))
    out = tmp_path / "out"
    code, err = _calibrate(capsys, "--rows", str(rows), "--out", str(out))
    assert code == 2
    _one_line_error(err, str(shipped), "--overwrite", "--save")
    assert file_sha256(shipped) == before
    assert not out.exists()  # refused before anything was written


def test_an_existing_save_file_needs_overwrite_and_the_fit_is_the_rows(tmp_path, capsys) -> None:
    rows = _rows(_stamp())
    rows_file = _write(tmp_path / "rows.jsonl", rows)
    dest = tmp_path / "mine.crude.json"
    dest.write_text("old")
    out = tmp_path / "out"
    code, err = _calibrate(capsys, "--rows", str(rows_file), "--out", str(out),
                           "--save", str(dest))  # fmt: skip
    assert code == 2
    _one_line_error(err, str(dest), "--overwrite")
    assert dest.read_text() == "old" and not out.exists()
    code = main(["calibrate", "--per-family", "0", "--rows", str(rows_file), "--out", str(out),
                 "--save", str(dest), "--overwrite"])  # fmt: skip
    assert code == 0
    doc = json.loads(dest.read_text())
    assert doc["critic"] == {"name": "hyplan", "sha256": _stamp()["sha256"]}
    assert "unstamped_rows_files" not in doc["config"]
    s = samples_from_rows(rows, GAMMA, LAM)  # 8 scenes x 5 decisions
    np.testing.assert_allclose(doc["crude"]["z"], np.sort(normalised_errors(s.mu, s.sd, s.y)))
    report = json.loads((out / "report.json").read_text())
    assert (report["n_samples"], report["n_scenes"]) == (40, 8)
    # A second fit into the same --out: its report.json is not replaced silently either.
    code, err = _calibrate(capsys, "--rows", str(rows_file), "--out", str(out),
                           "--save", str(tmp_path / "other.json"))  # fmt: skip
    assert code == 2
    _one_line_error(err, "report.json", "--overwrite")


def test_rows_of_another_critic_are_refused_by_name(tmp_path, capsys) -> None:
    rows = _write(tmp_path / "hyplan_rows.jsonl", _rows(_stamp("hyplan")))
    dest = tmp_path / "c.json"
    code, err = _calibrate(capsys, "--critic", "hyplan_dropout", "--rows", str(rows),
                           "--out", str(tmp_path / "out"), "--save", str(dest))  # fmt: skip
    assert code == 2
    _one_line_error(err, str(rows), "'hyplan'", "'hyplan_dropout'", "--critic hyplan")
    assert not dest.exists() and not (tmp_path / "out").exists()


def test_rows_of_other_weights_of_the_same_critic_are_refused(tmp_path, capsys) -> None:
    rows = _write(tmp_path / "rows.jsonl", _rows(_stamp("hyplan", sha="ab" * 32)))
    code, err = _calibrate(capsys, "--rows", str(rows), "--out", str(tmp_path / "out"),
                           "--save", str(tmp_path / "c.json"))  # fmt: skip
    assert code == 2
    _one_line_error(err, "abababababab", "other weights", "collect them again")


def test_unstamped_rows_need_the_users_word_and_are_recorded(tmp_path, capsys) -> None:
    """Rows written before the stamp: refused, unless --unstamped-rows says they are the
    critic's; the calibration file then lists them as taken on the user's word."""
    rows = _write(tmp_path / "old.jsonl", _rows(None))
    dest = tmp_path / "c.json"
    args = ["--rows", str(rows), "--out", str(tmp_path / "out"), "--save", str(dest)]
    code, err = _calibrate(capsys, *args)
    assert code == 2
    _one_line_error(err, str(rows), "no critic stamp", "--unstamped-rows")
    assert not dest.exists()
    code, _ = _calibrate(capsys, *args, "--unstamped-rows")
    assert code == 0
    assert json.loads(dest.read_text())["config"]["unstamped_rows_files"] == [str(rows)]


@pytest.mark.parametrize(
    ("content", "needles"),
    [
        (None, ("no rows file", "episodes.jsonl")),
        ("", ("holds no episode rows",)),
        ("\n\n", ("holds no episode rows",)),
        (b"\x89PNG\r\n\x1a\n\x00\xff", ("not a text file",)),
        ('{"a": 1}\n', (":1: not a calibration row", "scene_id")),
        ("not json\n{}\n", (":1: not a JSON row",)),
        ("[1, 2]\n", (":1: not a calibration row",)),
    ],
)
def test_bad_rows_files_are_one_line(tmp_path, capsys, content, needles) -> None:
    path = tmp_path / "rows.jsonl"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    code, err = _calibrate(capsys, "--rows", str(path), "--out", str(tmp_path / "out"),
                           "--save", str(tmp_path / "c.json"))  # fmt: skip
    assert code == 2
    _one_line_error(err, *needles)
    assert not (tmp_path / "out").exists()


def test_a_torn_last_row_is_dropped(tmp_path) -> None:
    rows = _rows(_stamp())
    path = _write(tmp_path / "rows.jsonl", rows)
    path.write_text(path.read_text() + '{"scene_id": "S3/calibration/0001", "fam')
    assert read_rows(path) == rows
    assert read_rows(tmp_path / "missing.jsonl") == []


def test_too_few_scenes_to_hold_out(tmp_path, capsys) -> None:
    rows = _write(tmp_path / "rows.jsonl", _rows(_stamp(), n_scenes=1))  # 1 scene a family
    code, err = _calibrate(capsys, "--rows", str(rows), "--out", str(tmp_path / "out"),
                           "--save", str(tmp_path / "c.json"))  # fmt: skip
    assert code == 2
    _one_line_error(err, "too few decisions", "2 scene(s): 10 to fit, 0 held out")


def test_nothing_to_fit(tmp_path, capsys) -> None:
    code, err = _calibrate(capsys, "--out", str(tmp_path / "out"), "--save",
                           str(tmp_path / "c.json"))  # fmt: skip
    assert code == 2
    _one_line_error(err, "nothing to fit", "--per-family", "--rows")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--critic", "hyplna"], ("no shipped critic 'hyplna'", "hyplan_dropout")),
        (["--save", "{tmp}/c.txt"], ("ends in .json",)),
        (["--save", "{tmp}"], ("is a folder",)),
        (["--out", "{tmp}/afile"], ("is a file; give a folder",)),
        (["--out", "{tmp}/afile/sub"], ("is a file, not a folder",)),
    ],
)
def test_bad_settings_are_one_line(tmp_path, capsys, args, needles) -> None:
    (tmp_path / "afile").write_text("x")
    rows = _write(tmp_path / "rows.jsonl", _rows(_stamp()))
    base = {"--out": str(tmp_path / "out"), "--save": str(tmp_path / "c.json")}
    given = dict(zip(args[::2], [a.format(tmp=tmp_path) for a in args[1::2]], strict=True))
    flat = [x for k, v in {**base, **given}.items() for x in (k, v)]
    code, err = _calibrate(capsys, "--rows", str(rows), *flat)
    assert code == 2
    _one_line_error(err, *needles)
    assert not (tmp_path / "out").exists() and not (tmp_path / "c.json").exists()


@pytest.mark.parametrize(("flag", "value"), [("--per-family", "-1"), ("--max-trials", "0"),
                                             ("--max-trials", "2.5")])  # fmt: skip
def test_bad_numbers_are_refused_by_argparse(tmp_path, capsys, flag, value) -> None:
    with pytest.raises(SystemExit) as e:
        main(["calibrate", flag, value, "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_a_resumed_collection_of_another_critic_is_refused_before_driving(
    tmp_path, capsys
) -> None:
    """OUT/episodes.jsonl collected by hyplan, resumed with --critic hyplan_dropout."""
    out = tmp_path / "out"
    out.mkdir()
    own = _write(out / "episodes.jsonl", _rows(_stamp("hyplan")))
    before = own.read_text()
    code, err = main(["calibrate", "--critic", "hyplan_dropout", "--per-family", "1",
                      "--out", str(out), "--save", str(tmp_path / "c.json")]), ""  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2
    _one_line_error(err, str(own), "'hyplan'", "'hyplan_dropout'")
    assert own.read_text() == before


def test_check_rows_refuses_other_collection_settings_and_f(tmp_path) -> None:
    stamp = _stamp()
    rows = [{**r, "collect": {"max_trials": 3, "num_scenarios": 100}} for r in _rows(stamp)]
    assert check_rows(rows, "f", stamp, collect={"max_trials": 3, "num_scenarios": 100}) == 0
    with pytest.raises(RowsError, match=r"max_trials 3 \(now 2\)"):
        check_rows(rows, "f", stamp, collect={"max_trials": 2, "num_scenarios": 100})
    with pytest.raises(RowsError, match="F = 10 MC-dropout passes, this calibration uses F = 5"):
        check_rows(rows, "f", {**stamp, "mc_passes": 5})
    assert check_rows(_rows(None), "f", stamp, accept_unstamped=True) == 8


def test_one_scene_per_family_is_refused_before_collecting(tmp_path, capsys) -> None:
    code = main(["calibrate", "--per-family", "1", "--out", str(tmp_path / "out"),
                 "--save", str(tmp_path / "c.json")])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2
    _one_line_error(err, "--per-family 1", "2 or more")
    assert not (tmp_path / "out").exists()


class _Measure:
    def __init__(self, row: dict) -> None:
        self._row = row

    def row(self) -> dict:
        return self._row


def test_collect_stamps_every_row_and_refuses_another_critics_file(
    tmp_path, monkeypatch
) -> None:
    """collect() with the episodes faked: each row it appends carries the critic's name,
    checkpoint SHA-256 and F, and the trial cap and K; a file of another critic is
    refused before any episode is driven."""
    import hyplan.analysis.acceptance as acceptance
    from hyplan.calibrate import CollectConfig, collect

    driven: list[str] = []

    def fake_measure(agent, pool, sim, mc_probe=None, g_reward=None, progress=None):
        for sc in pool[:2]:
            driven.append(sc.scene_id)
            progress(_Measure({**_rows(None)[0], "scene_id": sc.scene_id}))

    monkeypatch.setattr(acceptance, "measure_episodes", fake_measure)
    path = tmp_path / "episodes.jsonl"
    rows = collect(CollectConfig(critic="hyplan", per_family=1, max_trials=3), path)
    assert [r["scene_id"] for r in rows] == driven and len(driven) == 2
    for r in rows:
        assert r["critic"] == _stamp("hyplan")
        assert r["collect"] == {"max_trials": 3, "num_scenarios": 100}
    driven.clear()
    with pytest.raises(RowsError, match="'hyplan', not 'hyplan_dropout'"):
        collect(CollectConfig(critic="hyplan_dropout", per_family=1, max_trials=3), path)
    with pytest.raises(RowsError, match=r"max_trials 3 \(now 2\)"):
        collect(CollectConfig(critic="hyplan", per_family=1, max_trials=2), path)
    assert driven == []
