"""``hyplan train``'s refusals (issue 22) and the messages of a corrupt critic or calibration
file: one line that names the input and what to do, exit status 2, no traceback, and
nothing written (the run folder is not even made) before every setting is checked."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import pytest
import torch

from hyplan.checkpoint import config_to_dict, load_checkpoint, save_checkpoint
from hyplan.cli import main
from hyplan.learning import CHECKPOINT_NAME, LOG_NAME, TrainConfig
from hyplan.learning.loop import RunDirError, prepare_run_dir, trim_log
from hyplan.models.navppo import NavPPOConfig, make_navppo

torch.set_num_threads(1)
SHIPPED = Path(__file__).resolve().parents[2] / "hyplan" / "checkpoints"
SMALL = NavPPOConfig(conv_channels=(4, 8, 8), fc_size=16, lstm_hidden=8)
# The learners' tiny batches (2 scene slots x 16 steps) on the short S1 scenes.
TINY = ["--method", "navppo", "--families", "S1", "--num-envs", "2", "--rollout-len", "16",
        "--minibatches", "2", "--checkpoint-every", "1", "--no-record"]  # fmt: skip


def _one_line(capsys: pytest.CaptureFixture[str], *parts: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for part in parts:
        assert part in err, f"{part!r} not in {err!r}"
    return err


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], *parts: str) -> str:
    assert main(["train", *argv]) == 2
    return _one_line(capsys, *parts)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _save(path: Path, kind: str = "navppo/navppo", config: NavPPOConfig = SMALL,
          nan: bool = False, **kw) -> Path:  # fmt: skip
    net = make_navppo(config).net
    if nan:
        with torch.no_grad():
            next(net.parameters()).view(-1)[0] = math.nan
    return save_checkpoint(path, net, config, kind=kind, **kw)


@pytest.mark.parametrize(
    ("option", "value", "field"),
    [("--episodes", "0", "episodes"), ("--episodes", "-3", "episodes"), ("--lr", "-1", "lr"),
     ("--lr", "nan", "lr"), ("--time-budget", "-1", "time_budget_s"),
     ("--time-budget", "0", "time_budget_s"), ("--max-trials", "0", "max_trials"),
     ("--num-scenarios", "0", "num_scenarios"), ("--max-depth", "0", "max_depth"),
     ("--max-wall-s", "-5", "max_wall_s"), ("--max-grad-norm", "0", "max_grad_norm"),
     ("--seed", "-1", "seed"), ("--checkpoint-every", "0", "checkpoint_every"),
     ("--threads", "0", "threads"), ("--num-envs", "0", "num_envs"),
     ("--rollout-len", "0", "rollout_len"), ("--planner-envs", "0", "planner_envs"),
     ("--gamma", "1.5", "gamma"), ("--gae-lambda", "-0.1", "gae_lambda"),
     ("--entropy-coef", "-0.01", "entropy_coef")],
)  # fmt: skip
def test_a_bad_number_is_refused_by_name_before_the_folder_is_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, field: str
) -> None:
    out = tmp_path / "run"
    err = _refused(capsys, [option, value, "--out", str(out)], field)
    assert str(float(value)) in err or value in err  # the value given, as parsed
    assert not out.exists()


def test_every_count_is_checked_by_the_config_too() -> None:
    with pytest.raises(ValueError, match="episodes must be >= 1, got 0"):
        TrainConfig(episodes=0)
    with pytest.raises(ValueError, match="max_trials must be >= 1, got 0"):
        TrainConfig(max_trials=0)
    assert TrainConfig(max_trials=None, max_wall_s=None).max_trials is None  # None passes


def test_a_misspelt_method_names_the_allowed_ones_in_two_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--method", "hyplna", "--out", str(tmp_path / "run")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("usage: hyplan train")  # a short usage line
    assert "'hyplna'" in err[1] and "'hyplan'" in err[1] and "'hylear'" in err[1]
    assert not (tmp_path / "run").exists()


def test_out_on_a_file_under_a_file_or_unwritable_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    file = tmp_path / "notes.txt"
    file.write_text("mine")
    _refused(capsys, ["--out", str(file)], str(file), "is a file", "--out")
    _refused(capsys, ["--out", str(file / "run")], str(file / "run"), "is a file", "--out")
    assert file.read_text() == "mine"
    import hyplan.learning.loop as loop

    monkeypatch.setattr(loop.os, "access", lambda *_: False)  # root writes anywhere
    _refused(capsys, ["--out", str(tmp_path / "a" / "run")], f"{tmp_path} is not writable")
    assert not (tmp_path / "a").exists()


def test_a_folder_that_cannot_be_made_is_a_run_dir_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """As on /proc, where access() lets root write but mkdir fails: one line, made before
    the progress bar is shown."""

    def refuse(self: Path, *a: object, **k: object) -> None:
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", refuse)
    with pytest.raises(RunDirError, match=f"cannot make the run folder {tmp_path / 'run'}: "
                                          "Permission denied; give --out"):  # fmt: skip
        prepare_run_dir(tmp_path / "run", resume=False, overwrite=False)
    _refused(capsys, [*TINY, "--out", str(tmp_path / "run")],
             f"cannot make the run folder {tmp_path / 'run'}: Permission denied")  # fmt: skip


def test_init_from_a_missing_or_unusable_checkpoint_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    base = ["--episodes", "1", "--out", str(out)]
    missing = tmp_path / "nosuch.pt"
    _refused(capsys, [*base, "--init-from", str(missing)], str(missing), "no such file")
    _refused(capsys, [*base, "--init-from", str(tmp_path)], str(tmp_path), "a folder")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(bytes(range(256)) * 8)
    _refused(capsys, [*base, "--init-from", str(junk)], str(junk), "not a readable HyPlan",
             "hyplan train")  # fmt: skip
    nan = _save(tmp_path / "nan.pt", config=NavPPOConfig(), nan=True)
    _refused(capsys, [*base, "--init-from", str(nan)], str(nan), "NaN/inf")
    leader = _save(tmp_path / "leader.pt", kind="leader", config=NavPPOConfig())
    _refused(capsys, [*base, "--init-from", str(leader)], str(leader), "'leader' weights",
             "'navppo/*'")  # fmt: skip
    small = _save(tmp_path / "small.pt")  # SMALL: 8 LSTM units, 16 fc, 4 8 8 channels
    _refused(capsys, [*base, "--init-from", str(small)], str(small), "--net-lstm-hidden 8",
             "--net-fc-size 16", "--net-conv-channels 4 8 8")  # fmt: skip
    _refused(capsys, [*base, "--method", "leader", "--init-from", str(small)],
             "leader always starts from a fresh", "drop --init-from")  # fmt: skip
    assert not out.exists()


def _fake_run(run: Path, episodes: int, **config: object) -> TrainConfig:
    """A run folder as a run of ``config`` leaves it after ``episodes`` episodes."""
    cfg = TrainConfig(out_dir=str(run), net=SMALL, **config)  # type: ignore[arg-type]
    _save(run / CHECKPOINT_NAME, kind=f"navppo/{cfg.method}", counters={"episodes": episodes},
          extra={"train_identity": cfg.identity(), "train_config": config_to_dict(cfg)})
    rows = [{"episode": e, "ret": 0.0} for e in range(1, episodes + 1)]
    (run / LOG_NAME).write_text("".join(json.dumps(r) + "\n" for r in rows))
    return cfg


def test_resume_refuses_an_empty_folder_junk_and_another_runs_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"
    _refused(capsys, ["--resume", "--out", str(empty)], f"no checkpoint {empty / CHECKPOINT_NAME}",
             "without --resume")  # fmt: skip
    assert not empty.exists()
    run = tmp_path / "run"
    _fake_run(run, 2, method="navppo", lr=1e-3, families=("S1",))
    before = _snapshot(run)
    err = _refused(capsys, ["--resume", "--out", str(run), "--method", "hyplan", "--lr", "3e-4",
                            "--episodes", "9"], str(run))  # fmt: skip
    assert "--method navppo, not hyplan" in err and "--lr 0.001, not 0.0003" in err
    assert "--episodes" not in err  # may change on resume
    _refused(capsys, ["--resume", "--out", str(run), "--families", "S1", "S2"],
             "--families S1, not S1 S2")  # fmt: skip
    _refused(capsys, ["--resume", "--out", str(run), "--episodes", "2"],
             f"the run in {run} has 2 episodes of --episodes 2: pass a larger --episodes")
    assert _snapshot(run) == before
    (run / CHECKPOINT_NAME).write_bytes(b"\x80\x02junk")
    _refused(capsys, ["--resume", "--out", str(run)], str(run / CHECKPOINT_NAME),
             "not a readable HyPlan checkpoint")  # fmt: skip


def test_resume_continues_with_the_runs_own_settings(tmp_path: Path) -> None:
    import argparse

    from hyplan.learning.cli import add_train_arguments, check_train_start

    p = argparse.ArgumentParser()
    add_train_arguments(p)
    run = tmp_path / "run"
    cfg = _fake_run(tmp_path / "before", 3, method="hyplan", lr=1e-3, max_trials=2,
                    families=("S1",))  # fmt: skip
    (tmp_path / "before").rename(run)  # the folder moved since
    cfg = dataclasses.replace(cfg, out_dir=str(run))
    start = check_train_start(p.parse_args(["--resume", "--out", str(run), "--episodes", "7",
                                            "--lr", "0.001"]))  # fmt: skip
    assert start.done == 3 and start.resume
    assert start.config == dataclasses.replace(cfg, episodes=7)
    assert start.config.identity() == cfg.identity()  # what the loop's own check compares


def test_backends_are_checked_before_the_folder_is_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import hyplan.learning.cli as cli

    out = tmp_path / "run"
    monkeypatch.setattr(cli.importlib.util, "find_spec", lambda name, *a: None)  # no Ray
    _refused(capsys, ["--backend", "ray", "--num-collectors", "2", "--out", str(out)],
             "--backend ray needs Ray", "--backend process")  # fmt: skip
    _refused(capsys, ["--method", "hyleap", "--backend", "ray", "--out", str(out)],
             "hyleap", "not 'ray'")  # fmt: skip
    _refused(capsys, ["--method", "leader", "--backend", "process", "--num-collectors", "2",
                      "--out", str(out)], "--no-record")  # fmt: skip
    assert not out.exists()


def test_autobots_refuses_what_it_does_not_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    base = ["--method", "autobots", "--out", str(out)]
    _refused(capsys, [*base, "--ppo-epochs", "3", "--init-from", "x.pt"],
             "does not read --ppo-epochs, --init-from", "--seed")  # fmt: skip
    _refused(capsys, [*base, "--resume"], "autobots does not resume")
    _refused(capsys, [*base, "--set", "a=1"], "--set", "hylear, leader")
    out.mkdir()
    (out / "autobots.pt").write_bytes(b"weights")
    _refused(capsys, base, str(out / "autobots.pt"), "--overwrite")
    assert _snapshot(out) == {"autobots.pt": b"weights"}


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        main(["train", "--episodes", "0", "--out", str(tmp_path / "run"), "--debug"])


def test_trim_log_keeps_the_checkpoints_episodes(tmp_path: Path) -> None:
    lines = [json.dumps({"episode": e, "ret": float(e)}) for e in range(1, 6)]
    (tmp_path / LOG_NAME).write_text("\n".join(lines) + '\n{"episode": 6, "re')  # torn
    assert trim_log(tmp_path, 3) == 3  # episodes 4, 5 and the torn line
    assert (tmp_path / LOG_NAME).read_text() == "\n".join(lines[:3]) + "\n"
    assert trim_log(tmp_path, 3) == 0 and trim_log(tmp_path / "none", 3) == 0


def test_an_error_raised_while_ctrl_c_was_handled_counts_as_the_interrupt() -> None:
    from hyplan.learning.cli import _interrupted

    def torchrl_like() -> None:
        try:
            raise KeyboardInterrupt
        except BaseException:
            raise RuntimeError("Converting a tensordict to boolean value") from None

    with pytest.raises(RuntimeError) as err:
        torchrl_like()
    assert _interrupted(err.value) and _interrupted(KeyboardInterrupt())
    assert not _interrupted(RuntimeError("a bug"))


def test_ctrl_c_says_how_to_resume_and_the_resumed_log_has_each_episode_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import hyplan.learning.cli as cli

    run = tmp_path / "run"
    real_train = cli.train

    def interrupted_train(config, progress, resume, overwrite):
        def stop_after_a_checkpoint(log) -> None:
            progress(log)
            if (run / CHECKPOINT_NAME).exists():  # this episode is logged, not saved
                raise KeyboardInterrupt

        return real_train(config, stop_after_a_checkpoint, resume, overwrite)

    monkeypatch.setattr(cli, "train", interrupted_train)
    assert main(["train", *TINY, "--episodes", "8", "--out", str(run)]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    saved = load_checkpoint(run / CHECKPOINT_NAME).counters["episodes"]
    assert err == (f"hyplan train: interrupted; {run / CHECKPOINT_NAME} holds {saved} "
                   f"episodes: `hyplan train --resume --out {run}` continues the run from there")
    logged = [json.loads(x)["episode"] for x in (run / LOG_NAME).read_text().splitlines()]
    assert logged[-1] > saved  # the interrupted call logged an episode the checkpoint lacks

    monkeypatch.setattr(cli, "train", real_train)
    assert main(["train", "--resume", "--out", str(run), "--episodes", str(saved + 1)]) == 0
    total = load_checkpoint(run / CHECKPOINT_NAME).counters["episodes"]
    logged = [json.loads(x)["episode"] for x in (run / LOG_NAME).read_text().splitlines()]
    assert logged == list(range(1, total + 1))  # each once, the ones after the checkpoint rerun


def test_ctrl_c_before_any_episode_says_to_run_again(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import hyplan.learning.cli as cli

    def ctrl_c(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "train", ctrl_c)
    run = tmp_path / "run"
    assert main(["train", *TINY, "--episodes", "2", "--out", str(run)]) == 130
    err = capsys.readouterr().err.strip().splitlines()  # the progress bar, then the line
    assert err[-1] == f"hyplan train: interrupted; no episode ended in {run}: run the command again"
    assert "Traceback" not in "".join(err)


# --- a corrupt critic or calibration file, as `hyplan evaluate` meets it -----------------


def _critic_files(tmp: Path) -> dict[str, tuple[str, str]]:
    """name -> (the critic= value, the file the message must name)."""
    good = (SHIPPED / "hyplan.pt").read_bytes()
    raw = torch.load(SHIPPED / "hyplan.pt", weights_only=True)
    (tmp / "junk.pt").write_bytes(bytes(range(256)) * 8)
    (tmp / "truncated.pt").write_bytes(good[: len(good) // 2])
    torch.save({**raw, "schema_version": 99}, tmp / "future.pt")
    torch.save({**raw, "code_version": "0.0.1"}, tmp / "old.pt")
    torch.save({"weights": torch.zeros(3)}, tmp / "plain.pt")
    model = dict(raw["model"])
    name = next(k for k, v in model.items() if v.is_floating_point() and v.ndim > 1)
    model[name] = model[name].clone()
    model[name].view(-1)[0] = math.nan
    torch.save({**raw, "model": model}, tmp / "nan.pt")
    out = {n: (str(tmp / n), str(tmp / f"{n}.pt"))
           for n in ("junk", "truncated", "future", "old", "plain", "nan")}  # fmt: skip
    cal = (SHIPPED / "hyplan.crude.json").read_text()
    bad = {"caljunk": "not json{", "caltrunc": cal[: len(cal) // 3], "calempty": ""}
    for n, text in bad.items():
        shutil.copy(SHIPPED / "hyplan.pt", tmp / f"{n}.pt")  # the critic is fine
        (tmp / f"{n}.crude.json").write_text(text)
        out[n] = (str(tmp / n), str(tmp / f"{n}.crude.json"))
    return out


def test_a_corrupt_critic_or_calibration_file_is_one_line_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    expected = {  # what is wrong, and what to do
        "junk": ("not a readable HyPlan checkpoint", "written by `hyplan train`"),
        "truncated": ("not a readable HyPlan checkpoint", "written by `hyplan train`"),
        "future": ("schema_version: checkpoint has 99", "train it again"),
        "old": ("checkpoint has '0.0.1'", "train it again"),
        "plain": ("not a HyPlan checkpoint", "written by `hyplan train`"),
        "nan": ("NaN/inf weights", "use an earlier checkpoint or train again"),
        "caljunk": ("not a readable calibration file", "fit it again with `hyplan calibrate`"),
        "caltrunc": ("not a readable calibration file", "fit it again with `hyplan calibrate`"),
        "calempty": ("not a readable calibration file", "fit it again with `hyplan calibrate`"),
    }
    for name, (critic, file) in _critic_files(tmp_path).items():
        out = tmp_path / f"eval_{name}"
        argv = ["evaluate", "--agent", "hyplan", "--set", f"critic={critic}", "--scenario",
                "S1", "--limit", "1", "--split", "test", "--max-trials", "3", "--out", str(out)]
        assert main(argv) == 2, name
        _one_line(capsys, "hyplan evaluate: error:", file, *expected[name])
        assert not out.exists(), name
