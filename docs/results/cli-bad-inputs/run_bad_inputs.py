"""Bad inputs and faults against the ``hyplan`` command, as a demanding new user tries them.

Run from the repository root with the project's venv::

    .venv/bin/python docs/results/cli-bad-inputs/run_bad_inputs.py \
        > docs/results/cli-bad-inputs/output.md

(words after the script's name run only the cases whose name holds one of them).

Each case runs one command line in a scratch folder (after its set-up, if any), records
the exit code and what was printed, and judges it:

* **clear**: the command refused (non-zero exit) with a message that names the thing, or
  (for the cases marked ``ok``) did what was asked; nothing but that message is printed;
* **traceback**: a Python traceback reached the user;
* **data lost**: a check of the files that were there before failed.

The last lines print the counts. Nothing here is timed: the figures are counts.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
HYPLAN = [sys.executable, "-m", "hyplan.cli"]
TIMEOUT_S = 600


@dataclass
class Case:
    """One bad input: ``cmd`` (after ``hyplan``), a set-up and a check of what it left."""

    name: str
    cmd: list[str]
    setup: Callable[[Path], None] | None = None
    check: Callable[[Path, subprocess.CompletedProcess], str | None] | None = None
    expect_ok: bool = False  # the right behaviour is to run (with a warning, say)
    env: dict[str, str] = field(default_factory=dict)
    interrupt_after: str | None = None  # glob: send SIGINT once a file matches
    stop_after_s: float | None = None  # a server: stop it after this long (SIGINT)


def _run(case: Case, work: Path) -> tuple[subprocess.CompletedProcess, bool]:
    """The finished process, and whether it had to be stopped (a server or a hang)."""
    env = {**os.environ, **case.env}
    cmd = [*HYPLAN, *case.cmd]
    t0 = time.monotonic()
    if case.interrupt_after is None and case.stop_after_s is None:
        proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True,
                              timeout=TIMEOUT_S)
        return proc, False
    # Ctrl-C's default action in the child, even where this script runs in the background
    # (a shell starts background jobs with SIGINT ignored, and Python keeps that).
    p = subprocess.Popen(cmd, cwd=work, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
    deadline = time.monotonic() + TIMEOUT_S
    while p.poll() is None and time.monotonic() < deadline:
        if case.interrupt_after and list(work.glob(case.interrupt_after)):
            break
        if case.stop_after_s and time.monotonic() - t0 > case.stop_after_s:
            break
        time.sleep(0.2)
    stopped = p.poll() is None
    if stopped:
        p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
    return subprocess.CompletedProcess(cmd, p.returncode, out, err), stopped


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _hyplan(work: Path, *args: str) -> None:
    subprocess.run([*HYPLAN, *args], cwd=work, check=True, capture_output=True, text=True)


def _one_run(work: Path) -> None:
    _hyplan(work, "evaluate", "--agent", "reactive", "--scene", "S4/test/0001", "--out", "run")


def _stamps(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in sorted(folder.glob("*.mcap"))}


def _unchanged(before_key: str) -> Callable[[Path, subprocess.CompletedProcess], str | None]:
    def check(work: Path, _: subprocess.CompletedProcess) -> str | None:
        before = json.loads((work / before_key).read_text())
        now = _stamps(work / "run")
        return None if now == before else f"episode files changed: {before} -> {now}"
    return check


def _snapshot(work: Path) -> None:
    _one_run(work)
    (work / "before.json").write_text(json.dumps(_stamps(work / "run")))


def _nothing_made(path: str) -> Callable[[Path, subprocess.CompletedProcess], str | None]:
    def check(work: Path, _: subprocess.CompletedProcess) -> str | None:
        return f"{path} was created" if (work / path).exists() else None
    return check


def _corrupt_manifest(work: Path) -> None:
    (work / "run").mkdir()
    (work / "run" / "manifest.json").write_text('{"split": "test",')


def _truncate_one(work: Path) -> None:
    _hyplan(work, "evaluate", "--agents", "reactive,oracle", "--scenario", "S4", "--limit",
            "2", "--out", "run")
    victim = sorted((work / "run").glob("oracle__*.mcap"))[0]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 20])


def _file(work: Path) -> None:
    (work / "afile").write_text("keep me\n")


def _junk(work: Path) -> None:
    (work / "junk").mkdir()
    (work / "junk" / "x.mcap").write_bytes(b"not an mcap file" * 10)


def _empty(work: Path) -> None:
    (work / "empty").mkdir()


def _junk_ckpt(work: Path) -> None:
    (work / "junk.pt").write_bytes(b"\x80\x02garbage" * 50)
    (work / "junk.crude.json").write_text("{not json")


LEGACY_ROWS = sorted(ROOT.glob("docs/results/hyplan-deployment/calibration/*/episodes.jsonl"))


def _rows_files(work: Path) -> None:
    _file(work)
    (work / "empty.jsonl").write_text("")
    (work / "junk.jsonl").write_bytes(b"\x00\x01 not rows \xff" * 20)
    shutil.copy(LEGACY_ROWS[0], work / "legacy.jsonl")


def _file_kept(work: Path, _: subprocess.CompletedProcess) -> str | None:
    return None if (work / "afile").read_text() == "keep me\n" else "afile was overwritten"


SHIPPED = ROOT / "hyplan" / "checkpoints" / "hyplan.crude.json"
SHIPPED_BYTES = SHIPPED.read_bytes()


def _shipped_unchanged(work: Path, _: subprocess.CompletedProcess) -> str | None:
    return None if SHIPPED.read_bytes() == SHIPPED_BYTES else f"{SHIPPED} was replaced"


_BACKGROUND: dict[Path, subprocess.Popen] = {}


def _both_at_once(work: Path) -> None:
    """Starts a first evaluation in the background; the case's command is the second."""
    log = open(work / "first.log", "w")  # noqa: SIM115 - the child keeps it
    p = subprocess.Popen([*HYPLAN, "evaluate", "--agent", "isdespotp", "--scenario", "S1",
                          "--limit", "3", "--max-trials", "3", "--out", "run"],
                         cwd=work, stdout=log, stderr=subprocess.STDOUT)
    _BACKGROUND[work] = p
    deadline = time.monotonic() + 120
    while not (work / "run" / ".lock").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)


def _first_finishes(work: Path, proc: subprocess.CompletedProcess) -> str | None:
    first = _BACKGROUND.pop(work)
    first.wait(timeout=TIMEOUT_S)
    if first.returncode != 0:
        return f"the first run failed: {(work / 'first.log').read_text()[-300:]}"
    sys.path.insert(0, str(ROOT))
    from hyplan.evaluation import episode_complete

    files = sorted((work / "run").glob("*.mcap"))
    bad = [f.name for f in files if not episode_complete(f)]
    if len(files) != 3 or bad:
        return f"first run left {len(files)} files, incomplete: {bad}"
    return None


def _resumes(work: Path, proc: subprocess.CompletedProcess) -> str | None:
    rerun = subprocess.run([*HYPLAN, *CTRL_C], cwd=work, capture_output=True, text=True,
                           timeout=TIMEOUT_S)
    if rerun.returncode != 0 or "already recorded" not in rerun.stderr:
        return f"rerun did not resume: {rerun.returncode} {rerun.stderr[-300:]}"
    return None


CTRL_C = ["evaluate", "--agent", "isdespotp", "--scenario", "S1", "--limit", "4",
          "--max-trials", "3", "--out", "run"]
CASES: list[Case] = [
    # -- data lost, overwritten or mislabelled
    Case("two runs into one folder at once", [*CTRL_C[:6], "--limit", "3", "--max-trials",
         "3", "--out", "run"], _both_at_once, _first_finishes),
    Case("--agent into a folder with another --seed", ["evaluate", "--agent", "reactive",
         "--scene", "S4/test/0001", "--out", "run", "--seed", "5"], _snapshot,
         _unchanged("before.json")),
    Case("--agent into a folder with another split", ["evaluate", "--agent", "reactive",
         "--scene", "S4/train/0001", "--out", "run"], _snapshot, _unchanged("before.json")),
    Case("--agent into a folder with a trial cap it lacks", ["evaluate", "--agent",
         "reactive", "--scene", "S4/test/0001", "--out", "run", "--max-trials", "3"],
         _snapshot, _unchanged("before.json")),
    Case("the same --agent again resumes (keeps the episode)", ["evaluate", "--agent",
         "reactive", "--scene", "S4/test/0001", "--out", "run"], _snapshot,
         _unchanged("before.json"), expect_ok=True),
    Case("--scene of the train split with --split test", ["evaluate", "--agent", "reactive",
         "--scene", "S3/train/0001", "--split", "test", "--out", "run"],
         check=_nothing_made("run")),
    # -- silently different from what was asked
    Case("misspelt method in --max-trials", ["evaluate", "--agent", "hyplan", "--scene",
         "S1/test/0001", "--max-trials", "hyplna=3", "--out", "run"],
         check=_nothing_made("run")),
    Case("--max-trials for an agent without trials", ["evaluate", "--agent", "reactive",
         "--scene", "S1/test/0001", "--max-trials", "3", "--out", "run"],
         check=_nothing_made("run")),
    Case("--set an integer field to 3.7", ["evaluate", "--agent", "isdespotp", "--scene",
         "S1/test/0001", "--set", "search.max_trials=3.7", "--out", "run"],
         check=_nothing_made("run")),
    Case("--set an integer field to abc", ["evaluate", "--agent", "isdespotp", "--scene",
         "S1/test/0001", "--set", "search.max_trials=abc", "--out", "run"],
         check=_nothing_made("run")),
    Case("--set and --max-trials both set the cap", ["evaluate", "--agent", "isdespotp",
         "--scene", "S1/test/0001", "--set", "search.max_trials=4", "--max-trials", "3",
         "--out", "run"], check=_nothing_made("run")),
    Case("--no-record with --agents", ["evaluate", "--agents", "reactive,oracle", "--scene",
         "S4/test/0001", "--no-record"], check=_nothing_made("runs")),
    Case("--no-record with --all", ["evaluate", "--all", "--scene", "S4/test/0001",
         "--no-record"], check=_nothing_made("runs")),
    Case("--no-record with one --agent (honoured)", ["evaluate", "--agent", "reactive",
         "--scene", "S4/test/0001", "--no-record"], check=_nothing_made("runs"),
         expect_ok=True),
    Case("report after one method's file was truncated", ["report", "run", "--out", "rep"],
         _truncate_one, expect_ok=True),
    # -- hangs and tracebacks
    Case("Ctrl-C during evaluate", CTRL_C, interrupt_after="run/*.mcap", check=_resumes),
    Case("--out on a file", ["evaluate", "--agent", "reactive", "--scene", "S4/test/0001",
         "--out", "afile"], _file),
    Case("--out below a file", ["evaluate", "--agent", "reactive", "--scene",
         "S4/test/0001", "--out", "afile/run"], _file),
    Case("a corrupt manifest.json", ["evaluate", "--agent", "reactive", "--scene",
         "S4/test/0001", "--out", "run"], _corrupt_manifest),
    Case("--json into a missing folder", ["evaluate", "--agent", "reactive", "--scene",
         "S4/test/0001", "--out", "run", "--json", "nope/r.json"],
         check=_nothing_made("run")),
    Case("--backend ray without ray", ["evaluate", "--agents", "reactive,oracle", "--scene",
         "S4/test/0001", "--backend", "ray", "--workers", "2", "--out", "run"],
         check=_nothing_made("run"), env={"HYPLAN_HIDE_MODULES": "ray"}),
    Case("--set a field one of the agents lacks", ["evaluate", "--agents",
         "hyplan,isdespotp", "--scene", "S1/test/0001", "--set", "calibration=raw",
         "--out", "run"], check=_nothing_made("run")),
    Case("a corrupt critic checkpoint", ["evaluate", "--agent", "hyplan", "--scene",
         "S1/test/0001", "--set", "critic=junk.pt", "--max-trials", "2", "--out", "run"],
         _junk_ckpt, _nothing_made("run")),
    Case("metrics on a folder with no episodes", ["metrics", "empty"], _empty),
    Case("metrics on a folder of junk", ["metrics", "junk"], _junk),
    Case("view a folder with no episodes", ["view", "empty"], _empty, stop_after_s=30),
    Case("view a folder of junk", ["view", "junk"], _junk, stop_after_s=30),
    Case("view --port 99999", ["view", "run", "--port", "99999"], _one_run, stop_after_s=30),
    Case("view --port -1", ["view", "run", "--port", "-1"], _one_run, stop_after_s=30),
    Case("view --host nosuch.invalid", ["view", "run", "--host", "nosuch.invalid"],
         _one_run, stop_after_s=30),
    Case("view --host 0.0.0.0 (warns)", ["view", "run", "--host", "0.0.0.0", "--port",
         "18431"], _one_run, stop_after_s=25, expect_ok=True),
    # -- other inputs a user plausibly gets wrong
    Case("unknown agent", ["evaluate", "--agent", "hyplna", "--scene", "S1/test/0001"]),
    Case("unknown scenario", ["evaluate", "--agent", "reactive", "--scenario", "S10"]),
    Case("scene index out of range", ["evaluate", "--agent", "reactive", "--scene",
         "S3/test/99999"]),
    Case("malformed scene id", ["evaluate", "--agent", "reactive", "--scene", "foo"]),
    Case("--limit 0", ["evaluate", "--agent", "reactive", "--limit", "0"]),
    Case("--workers 64", ["evaluate", "--agents", "reactive,oracle", "--limit", "1",
         "--workers", "64", "--out", "run"], check=_nothing_made("run")),
    Case("--threads 0", ["evaluate", "--agent", "reactive", "--threads", "0"]),
    Case("unknown --variant", ["evaluate", "--agent", "hyplan", "--variant", "fulll"]),
    Case("--variant with a non-HyPlan agent", ["evaluate", "--agent", "reactive",
         "--variant", "full"]),
    Case("--set a field that does not exist", ["evaluate", "--agent", "isdespotp",
         "--scene", "S1/test/0001", "--set", "search.nosuch=1", "--out", "run"],
         check=_nothing_made("run")),
    Case("--set a group", ["evaluate", "--agent", "isdespotp", "--scene", "S1/test/0001",
         "--set", "search=1", "--out", "run"], check=_nothing_made("run")),
    Case("--set without =", ["evaluate", "--agent", "isdespotp", "--scene", "S1/test/0001",
         "--set", "search.max_trials", "--out", "run"], check=_nothing_made("run")),
    Case("--set for an agent that takes none", ["evaluate", "--agent", "reactive",
         "--scene", "S1/test/0001", "--set", "search.max_trials=3", "--out", "run"],
         check=_nothing_made("run")),
    Case("--agents with no name", ["evaluate", "--agents", ",", "--scene", "S1/test/0001"]),
    Case("--scene with --scenario", ["evaluate", "--agent", "reactive", "--scene",
         "S1/test/0001", "--scenario", "S2"]),
    Case("scenes --scenario S99", ["scenes", "--scenario", "S99"]),
    Case("metrics on a missing folder", ["metrics", "nope"]),
    Case("report on a missing folder", ["report", "nope"]),
    Case("view a missing path", ["view", "nope"]),
    Case("demo with an unknown agent", ["demo", "--agents", "nosuch"]),
    Case("demo --limit 0", ["demo", "--limit", "0"]),
    Case("bench an unknown group", ["bench", "nosuch"]),
    Case("train an unknown method", ["train", "--method", "nosuch", "--episodes", "1",
         "--out", "tr"], check=_nothing_made("tr")),
    Case("train --episodes 0", ["train", "--method", "navppo", "--episodes", "0", "--out",
         "tr"], check=_nothing_made("tr")),
    Case("train --init-from a missing file", ["train", "--method", "navppo", "--episodes",
         "1", "--init-from", "nope.pt", "--out", "tr"], check=_nothing_made("tr")),
    Case("train --init-from a corrupt file", ["train", "--method", "navppo", "--episodes",
         "1", "--init-from", "junk.pt", "--out", "tr"], _junk_ckpt, _nothing_made("tr")),
    Case("train --out on a file", ["train", "--method", "navppo", "--episodes", "1",
         "--out", "afile"], _file),
    Case("train --resume a folder with no run", ["train", "--method", "navppo",
         "--episodes", "1", "--resume", "--out", "empty"], _empty),
    Case("calibrate --rows a missing file", ["calibrate", "--critic", "hyplan", "--rows",
         "nope.jsonl", "--out", "cal", "--save", "cal.json"], check=_nothing_made("cal.json")),
    Case("calibrate --rows an empty file", ["calibrate", "--critic", "hyplan", "--rows",
         "empty.jsonl", "--out", "cal", "--save", "cal.json"], _rows_files,
         _nothing_made("cal.json")),
    Case("calibrate --rows a junk file", ["calibrate", "--critic", "hyplan", "--rows",
         "junk.jsonl", "--out", "cal", "--save", "cal.json"], _rows_files,
         _nothing_made("cal.json")),
    Case("calibrate rows that say nothing of their critic", ["calibrate", "--critic",
         "hyplan_dropout", "--rows", "legacy.jsonl", "--out", "cal", "--save", "cal.json"],
         _rows_files, _nothing_made("cal.json")),
    Case("calibrate onto the shipped file without --overwrite", ["calibrate", "--critic",
         "hyplan", "--rows", "legacy.jsonl", "--unstamped-rows", "--out", "cal"],
         _rows_files, _shipped_unchanged),
    Case("calibrate --save onto an existing file", ["calibrate", "--critic", "hyplan",
         "--rows", "legacy.jsonl", "--unstamped-rows", "--out", "cal", "--save", "afile"],
         _rows_files, _file_kept),
    Case("calibrate an unknown critic", ["calibrate", "--critic", "hyplna", "--out", "cal"]),
    Case("calibrate --per-family -1", ["calibrate", "--per-family", "-1", "--out", "cal"]),
    Case("calibrate --max-trials 0", ["calibrate", "--max-trials", "0", "--out", "cal"]),
    Case("calibrate --out on a file", ["calibrate", "--critic", "hyplan", "--rows",
         "legacy.jsonl", "--unstamped-rows", "--out", "afile", "--save", "x.json"],
         _rows_files, _file_kept),
]


SITE = """
# Make the modules named in HYPLAN_HIDE_MODULES look uninstalled (a package's absence).
import importlib.util, os, sys
_hidden = set(filter(None, os.environ.get("HYPLAN_HIDE_MODULES", "").split(",")))
_real = importlib.util.find_spec
def _find_spec(name, *a, **k):
    return None if name.split(".")[0] in _hidden else _real(name, *a, **k)
importlib.util.find_spec = _find_spec
"""


def judge(case: Case, proc: subprocess.CompletedProcess, problem: str | None,
          stopped: bool) -> str:
    text = proc.stdout + proc.stderr
    if stopped and not case.expect_ok and not case.interrupt_after:
        return "hang (stopped by Ctrl-C)"
    if "Traceback (most recent call last)" in text:
        return "traceback"
    if problem:
        return "data lost"
    if case.expect_ok:
        return "clear" if proc.returncode in (0, 130) else "unclear"
    if proc.returncode == 0:
        return "unclear (exit 0)"
    err = [ln for ln in proc.stderr.strip().splitlines()
           if ln.strip() and not ln.startswith("hyplan: compiling numba")]
    if case.interrupt_after:
        return "clear" if err and "resume" in err[-1] else "unclear"
    is_usage = err and err[0].startswith("usage:")
    lines = [ln for ln in err if not ln.startswith(("usage:", " "))] if is_usage else err
    # a list of the files a command skipped, each named with why, is part of its message
    lines = [ln for ln in lines if not ln.endswith("file(s) skipped:")
             and not ln.startswith("  ")]
    return "clear" if len(lines) == 1 else f"unclear ({len(lines)} lines)"


def main(argv: list[str]) -> int:
    """``argv``: optional words; only the cases whose name holds one of them run."""
    counts: dict[str, int] = {}
    site = Path(tempfile.mkdtemp(prefix="hyplan-site-"))
    (site / "sitecustomize.py").write_text(SITE)
    print("# `hyplan` against bad inputs and faults\n")
    print("Made by `.venv/bin/python docs/results/cli-bad-inputs/run_bad_inputs.py` "
          f"(code {_code_version()}). Each case runs in a fresh scratch folder.\n")
    for i, case in enumerate(CASES, 1):
        if argv and not any(w in case.name for w in argv):
            continue
        work = Path(tempfile.mkdtemp(prefix="hyplan-bad-"))
        try:
            if case.setup is not None:
                case.setup(work)
            case.env = {**case.env, "PYTHONPATH": f"{site}:{ROOT}",
                        "PYTHONWARNINGS": os.environ.get("PYTHONWARNINGS", "")}
            proc, stopped = _run(case, work)
            problem = case.check(work, proc) if case.check is not None else None
            verdict = judge(case, proc, problem, stopped)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        counts[verdict.split(" ")[0]] = counts.get(verdict.split(" ")[0], 0) + 1
        shown = "\n".join((proc.stdout.strip().splitlines()[-3:] if case.expect_ok else [])
                          + proc.stderr.strip().splitlines()[-6:])
        print(f"## {i}. {case.name}: {verdict}\n")
        print(f"```\n$ hyplan {' '.join(case.cmd)}\n{shown}\n[exit {proc.returncode}]\n```")
        if problem:
            print(f"\n{problem}")
        print(flush=True)
    total = sum(counts.values())
    print(f"**{total} cases: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
          + "**")
    return 0 if counts.get("clear", 0) == total else 1


def _code_version() -> str:
    sys.path.insert(0, str(ROOT))
    from hyplan.version import code_version

    return code_version()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
