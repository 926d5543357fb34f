"""The per-episode table: every counted episode of a report as one row, with the settings
that made it, so that the report can be made again without the MCAP files.

A table is built from run folders (:func:`table_from_runs`: every file read once; the files
that cannot count are kept as problems) or read from its file (:func:`read_table`);
:func:`hyplan.metrics.compute.metrics_from_table` aggregates it. The file
(:func:`write_table`, ``episodes.csv.gz``) is CSV, gzip-compressed when its name ends in
``.gz`` (with a fixed header time, so the same rows give the same bytes). Comment lines
come first (``pandas.read_csv(path, comment="#")`` skips them):

- ``# hyplan episode table <version>``;
- ``# run: {json}`` per run folder: what its manifest says (split, seed, code version,
  methods in table order, the scenes each method should have, training days);
- ``# problem: {json}`` per file that was not counted (corrupt, foreign, incomplete,
  duplicate), with its run folder.

Then one row per episode, columns :data:`COLUMNS`: the outcome flags (``near_miss``
counts only without a crash, the CTS02 rule), TTG, return, exec ms and Table II's
statistics (NaN is an empty cell), then :data:`SETTING_NAMES`. Floats are written with
``repr``, so a value read back is the value written, bit for bit.

Settings come from the run's manifest: ``agent_configs`` (K, depth, budget and trial cap
of the search), ``agent_settings`` (the action rule and the files an agent loaded, each
with its sha256's first 12 hex digits; written by :func:`hyplan.agents.loop.open_run`),
and each episode's own ``code_version``. A setting a manifest does not hold is empty.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from hyplan.agents.registry import HYPLAN_VARIANT_AGENTS
from hyplan.metrics.aggregate import EFFORT_NAMES, EpisodeOutcome, episode_outcome
from hyplan.recording.names import parse_episode_filename
from hyplan.recording.reader import (
    Episode,
    Problem,
    RecordingError,
    iter_run,
    load_manifest,
    read_episode,
)

__all__ = ["COLUMNS", "FORMAT_VERSION", "SETTING_NAMES", "EpisodeTable", "EpisodeTableError",
           "RunInfo", "method_settings", "read_table", "table_from_episodes",
           "table_from_runs", "write_table"]

FORMAT_VERSION = 1
_MAGIC = "# hyplan episode table"

FILE_ROLES: tuple[str, ...] = ("checkpoint", "calibration", "predictor")
"""The files an agent may load, as ``open_run`` records them (``agent_settings``)."""

SETTING_NAMES: tuple[str, ...] = (
    "code_version", "K", "depth", "time_budget_s", "max_trials", "action",
    *(f"{r}{s}" for r in FILE_ROLES for s in ("", "_sha256")),
)
"""The settings of each row: the code version of the episode; the search's K (scenarios),
depth D, time budget [s] and trial cap (empty: none, or no search); how the action is
chosen; the checkpoint, calibration and predictor files with their sha256 (12 hex digits)."""

_VARIANT_OF = {agent: variant for variant, agent in HYPLAN_VARIANT_AGENTS.items()}

COLUMNS: tuple[str, ...] = (
    "run", "file", "method", "variant", "scene_id", "scenario", "split", "seed",
    "crash", "near_miss", "goal", "timeout", "off_road", "ttg_s", "end_s", "return", "steps",
    "exec_ms", *EFFORT_NAMES, *SETTING_NAMES, "notes",
)


class EpisodeTableError(ValueError):
    """A file that is not a readable episode table; the message names it."""


@dataclass(frozen=True)
class RunInfo:
    """What a run folder's manifest says (None where it does not say)."""

    run: str  # the folder (or episode file) as given
    split: str | None = None
    seed: int | None = None
    code_version: str | None = None
    methods: tuple[str, ...] = ()
    scenes: int | None = None  # the scenes each of ``methods`` should have
    training_days: dict[str, float] = field(default_factory=dict)
    # Complete episodes per method in the folder (distinct scene and seed), duplicates of
    # another folder's included: what its completeness is judged by.
    complete: dict[str, int] = field(default_factory=dict)

    @staticmethod
    def from_manifest(run: str, manifest: dict[str, Any] | None) -> RunInfo:
        m = manifest or {}
        days = m.get("training_days")
        return RunInfo(
            run=run, split=m.get("split"), seed=m.get("seed"),
            code_version=m.get("code_version"),
            methods=tuple(str(x) for x in m.get("methods") or []),
            scenes=m["scenes"] if isinstance(m.get("scenes"), int) else None,
            training_days={str(k): float(v) for k, v in days.items() if v is not None}
            if isinstance(days, dict) else {})  # fmt: skip


@dataclass
class EpisodeTable:
    """The counted episodes (in reading order), the runs they came from and the files
    that were not counted (``runs`` and ``problems`` in the same order as read)."""

    outcomes: list[EpisodeOutcome]
    runs: list[RunInfo]
    problems: list[Problem] = field(default_factory=list)
    problem_runs: list[str] = field(default_factory=list)  # the run of each problem


# --- settings from a manifest ----------------------------------------------------------

def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def method_settings(manifest: dict[str, Any] | None, method: str) -> dict[str, str]:
    """The settings of ``method`` recorded in a run's manifest (:data:`SETTING_NAMES`,
    ``""`` where it says nothing). ``code_version`` is the manifest's; an episode's own
    replaces it in :func:`table_from_episodes`."""
    m = manifest or {}
    cfg = (m.get("agent_configs") or {}).get(method) or {}
    rec = (m.get("agent_settings") or {}).get(method) or {}
    search = cfg.get("search") or (cfg.get("agent") or {}).get("search") or {}
    out = dict.fromkeys(SETTING_NAMES, "")
    out["code_version"] = _cell(m.get("code_version"))
    for name, key in (("K", "num_scenarios"), ("depth", "max_depth"),
                      ("time_budget_s", "time_budget_s"), ("max_trials", "max_trials")):
        out[name] = _cell(search.get(key))
    action = rec.get("action")
    if action is None and "sample_action" in cfg:  # HyPlanConfig: recorded before 'action'
        action = "sampled from pi" if cfg["sample_action"] else "argmax"
    elif action is None and search:  # an IS-DESPOT* agent without a rule takes the argmax
        action = "argmax"
    out["action"] = _cell(action)
    for role in FILE_ROLES:
        f = (rec.get("files") or {}).get(role) or {}
        out[role] = _cell(f.get("file"))
        out[f"{role}_sha256"] = _cell(f.get("sha256"))
    return out


# --- from episodes and run folders ------------------------------------------------------

def table_from_episodes(
    episodes: Iterable[Episode],
    run: RunInfo,
    manifest: dict[str, Any] | None = None,
    *,
    seen: set[tuple[str, str, int]] | None = None,
) -> EpisodeTable:
    """The rows of ``episodes`` (of one run): complete ones counted once per (method,
    scene, seed), the others listed as problems ("incomplete", "duplicate")."""
    seen = set() if seen is None else seen
    outcomes: list[EpisodeOutcome] = []
    problems: list[Problem] = []
    settings: dict[str, dict[str, str]] = {}
    for ep in episodes:
        if not ep.complete:
            problems.append(Problem(ep.path.name, "incomplete", ep.recovery.reason))
            continue
        key = (ep.method, ep.scene_id, ep.seed)
        if key in seen:
            problems.append(Problem(ep.path.name, "duplicate",
                                    f"second episode of {key}; not counted"))
            continue
        seen.add(key)
        if ep.method not in settings:
            settings[ep.method] = method_settings(manifest, ep.method)
        own = dict(settings[ep.method])
        if ep.meta.get("code_version") is not None:
            own["code_version"] = str(ep.meta["code_version"])
        outcomes.append(replace(episode_outcome(ep), run=run.run, settings=own,
                                variant=_VARIANT_OF.get(ep.method, "")))
    return EpisodeTable(outcomes, [run], problems, [run.run] * len(problems))


def _method_filter(methods: Iterable[str] | None) -> Callable[[str], bool] | None:
    if methods is None:
        return None
    wanted = set(methods)

    def select(name: str) -> bool:
        try:
            return parse_episode_filename(name)[0] in wanted
        except ValueError:
            return True  # read, so that a bad file is reported

    return select


def table_from_runs(
    paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    methods: Iterable[str] | None = None,
) -> EpisodeTable:
    """Read every episode file of the run folders (or single episode files) once.

    ``methods``: only those methods' files (chosen by file name, the others not read).
    Raises ``FileNotFoundError`` for a path that does not exist.
    """
    items = [paths] if isinstance(paths, str | os.PathLike) else list(paths)
    select = _method_filter(methods)
    table = EpisodeTable([], [])
    seen: set[tuple[str, str, int]] = set()
    for d in items:
        path = Path(d)
        if not path.exists():
            raise FileNotFoundError(f"no such run folder or episode file: {d}")
        problems: list[Problem] = []
        if path.is_dir():
            manifest = load_manifest(path)
            eps = list(iter_run(path, problems, include_incomplete=True, select=select))
            problems = [p for p in problems if p.kind != "incomplete"]  # listed again below
        else:
            manifest = None
            try:
                eps = [read_episode(path)]
            except RecordingError as err:
                problems.append(Problem(path.name, err.kind, err.reason))
                eps = []
        keys = {(e.method, e.scene_id, e.seed) for e in eps if e.complete}
        info = RunInfo.from_manifest(str(d), manifest)
        info = replace(info, complete={m: sum(k[0] == m for k in keys)
                                       for m in sorted({k[0] for k in keys})})
        if methods is not None:
            info = replace(info, methods=tuple(m for m in info.methods if m in set(methods)))
        part = table_from_episodes(eps, info, manifest, seen=seen)
        table.outcomes += part.outcomes
        table.runs += part.runs
        table.problems += problems + part.problems
        table.problem_runs += [str(d)] * len(problems) + part.problem_runs
    return table


# --- the file -----------------------------------------------------------------------------

def _num(v: float) -> str:
    return "" if not math.isfinite(v) else repr(float(v))


def _row(o: EpisodeOutcome) -> list[str]:
    flags = [str(int(x)) for x in (o.crash, o.near_miss, o.goal, o.timeout, o.off_road)]
    return [o.run, o.file, o.method, o.variant, o.scene_id, o.scenario, o.split, str(o.seed),
            *flags, _num(o.ttg_s), _num(o.end_s), _num(o.ret), str(o.steps), _num(o.exec_ms),
            *(_num(o.effort.get(n, math.nan)) for n in EFFORT_NAMES),
            *(o.settings.get(n, "") for n in SETTING_NAMES),
            json.dumps(list(o.notes)) if o.notes else ""]


def write_table(table: EpisodeTable, path: str | os.PathLike[str]) -> Path:
    """Write ``table`` to ``path`` (gzip-compressed when it ends in ``.gz``)."""
    buf = io.StringIO()
    buf.write(f"{_MAGIC} {FORMAT_VERSION}\n")
    for r in table.runs:
        d = {"run": r.run, "split": r.split, "seed": r.seed, "code_version": r.code_version,
             "methods": list(r.methods), "scenes": r.scenes, "training_days": r.training_days,
             "complete": r.complete}
        buf.write(f"# run: {json.dumps(d)}\n")
    for p, run in zip(table.problems, table.problem_runs, strict=True):
        d = {"run": run, "file": p.file, "kind": p.kind, "reason": p.reason}
        buf.write(f"# problem: {json.dumps(d)}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for o in table.outcomes:
        w.writerow(_row(o))
    data = buf.getvalue().encode()
    out = Path(path)
    if out.suffix == ".gz":
        with open(out, "wb") as f, gzip.GzipFile(filename="", mode="wb", fileobj=f,
                                                mtime=0) as gz:  # fmt: skip
            gz.write(data)
    else:
        out.write_bytes(data)
    return out


def _float(text: str) -> float:
    return float(text) if text != "" else math.nan


def _outcome(row: dict[str, str]) -> EpisodeOutcome:
    def flag(name: str) -> bool:
        if row[name] not in ("0", "1"):
            raise ValueError(f"{name} is {row[name]!r}, not 0 or 1")
        return row[name] == "1"

    return EpisodeOutcome(
        file=row["file"], method=row["method"], scenario=row["scenario"],
        scene_id=row["scene_id"], seed=int(row["seed"]), crash=flag("crash"),
        near_miss=flag("near_miss"), goal=flag("goal"), timeout=flag("timeout"),
        ttg_s=_float(row["ttg_s"]), end_s=_float(row["end_s"]), exec_ms=_float(row["exec_ms"]),
        effort={n: _float(row[n]) for n in EFFORT_NAMES}, split=row["split"],
        off_road=flag("off_road"), ret=_float(row["return"]), steps=int(row["steps"]),
        run=row["run"], variant=row["variant"],
        settings={n: row[n] for n in SETTING_NAMES},
        notes=tuple(json.loads(row["notes"])) if row["notes"] else ())  # fmt: skip


def read_table(path: str | os.PathLike[str]) -> EpisodeTable:
    """Read a table written by :func:`write_table`.

    Raises ``FileNotFoundError`` for a missing file and :class:`EpisodeTableError`
    (naming the file and the line) for anything else that is not such a table.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such episode table: {p}")
    try:
        raw = p.read_bytes()
        text = (gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw).decode()
    except UnicodeDecodeError:
        raise EpisodeTableError(f"{p} is not an episode table (binary, not CSV); give run "
                                "folders or an episodes.csv.gz") from None
    except (OSError, EOFError) as err:
        raise EpisodeTableError(f"{p} is not an episode table ({err})") from None
    lines = text.splitlines()
    if not lines or not lines[0].startswith(_MAGIC):
        raise EpisodeTableError(f"{p} is not an episode table (it does not start with "
                                f"{_MAGIC!r}); write one with `hyplan report RUN_DIR`")
    version = lines[0][len(_MAGIC):].strip()
    if version != str(FORMAT_VERSION):
        raise EpisodeTableError(f"{p}: episode table format {version!r}; this code reads "
                                f"{FORMAT_VERSION}")
    table = EpisodeTable([], [])
    k = 1
    reader = None
    try:
        while k < len(lines) and lines[k].startswith("#"):
            kind, _, body = lines[k][1:].strip().partition(": ")
            d = json.loads(body)
            if kind == "run":
                table.runs.append(RunInfo(
                    run=d["run"], split=d["split"], seed=d["seed"],
                    code_version=d["code_version"], methods=tuple(d["methods"]),
                    scenes=d["scenes"], training_days=dict(d["training_days"]),
                    complete=dict(d["complete"])))
            elif kind == "problem":
                table.problems.append(Problem(d["file"], d["kind"], d["reason"]))
                table.problem_runs.append(d["run"])
            k += 1
        reader = csv.DictReader(lines[k:])
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"no column {', '.join(missing)}")
        for row in reader:
            table.outcomes.append(_outcome(row))
    except (ValueError, KeyError, TypeError) as err:
        line = k + 1 if reader is None else k + reader.line_num
        raise EpisodeTableError(f"{p}, line {line}: not an episode table row ({err})") from None
    return table
