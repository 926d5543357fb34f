"""Offline evaluation metrics from MCAP episode files alone (paper Tables I and II).

Definitions follow REFERENCE.md section 1 ("Events and metrics") and section 7
("Log processing"):

- crash %, goal %, timeout %: 100 x the mean of the per-episode flags.
- near-miss %: episodes *without a crash* that had a near miss, as a % of all episodes
  (the CTS02 rule; applied here again even if a file's summary did not).
- TTG [s]: mean time to goal over the episodes that reach the goal (HyPlan's log
  processing); ``ttg_all_s`` also counts the other episodes at their end time (CTS02).
- execution time [ms]: per episode, the mean decision time over steps in which a
  pedestrian is observed; then the mean over episodes (episodes with no such step drop out).
- planning effort (Table II: PT, NNET, BNN, PTN, PTD, OBF): per episode the mean over the
  decisions that report it, then the mean over episodes.
- averaging: every number is first averaged over the scenes of a scenario (the seeds of one
  scene first, when a scene ran several times), then over scenarios, each scenario weighing
  the same; a pooled mean over all episodes would let big scenarios dominate.
- SI90: number of scenarios in which the method fails (crash or near miss) in at most 10 %
  of the scenes.

Confidence intervals (95 % by default): Wilson score intervals for the rates of one
scenario (counted over its episodes); normal intervals for means (mean +- z sd / sqrt(n)
over scenes) and for the across-scenario averages (z sqrt(sum_s var_s / n_s) / S). They are
closed-form, so reports are deterministic without a seed.

Files that are corrupt, foreign, of another schema version or truncated (no summary) are
never counted: they are listed, by file name, in ``MetricsReport.problems``. A run folder
whose manifest promises more episodes than it holds (a killed run) gets a warning
("incomplete run: 174 of 360 scenes") in ``MetricsReport.warnings``, which every output
format shows first.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from collections import defaultdict
from collections.abc import Collection, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from envs.sim import counted_near_miss
from hyplan.keys import PLANNER_STATS
from hyplan.recording.reader import (
    Episode,
    Problem,
    RecordingError,
    iter_run,
    load_manifest,
    read_episode,
)

Z95 = 1.959963984540054
SI90_MAX_FAIL = 0.10  # a scenario counts for SI90 when at most 10 % of its scenes fail
EFFORT_NAMES: tuple[str, ...] = ("PT", "NNET", "BNN", "PTN", "PTD", "OBF")
"""Table II's column order of the planner statistics (``hyplan.keys.PLANNER_STATS``)."""
assert set(EFFORT_NAMES) == set(PLANNER_STATS)


def effort_unit(name: str) -> str:
    """``" ms"`` for the statistics that are times (PT, NNET), else ``""``."""
    return " ms" if PLANNER_STATS[name].endswith("_ms") else ""

Interval = tuple[float, float]
_NAN_CI: Interval = (math.nan, math.nan)


def wilson_interval(k: int, n: int, z: float = Z95) -> Interval:
    """Wilson score interval for k successes in n trials, as fractions in [0, 1]."""
    if n <= 0:
        return _NAN_CI
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def mean_interval(values: Sequence[float], z: float = Z95) -> tuple[float, Interval]:
    """Mean and normal interval (sample sd, n - 1) of the finite values; NaN if none."""
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, _NAN_CI
    m = float(v.mean())
    if v.size < 2:
        return m, _NAN_CI
    half = z * float(v.std(ddof=1)) / math.sqrt(v.size)
    return m, (m - half, m + half)


# --- one episode ---

@dataclass(frozen=True)
class EpisodeOutcome:
    """What one episode contributes; NaN where it has no value (no visible step, no planner)."""

    file: str
    method: str
    scenario: str
    scene_id: str
    seed: int
    crash: bool
    near_miss: bool  # already without crash
    goal: bool
    timeout: bool
    ttg_s: float  # NaN unless goal
    end_s: float
    exec_ms: float
    effort: dict[str, float]

    @property
    def fail(self) -> bool:
        return self.crash or self.near_miss


def episode_outcome(ep: Episode) -> EpisodeOutcome:
    """Outcome flags from the summary; exec ms and planning effort from the step columns."""
    if ep.summary is None:
        raise ValueError(f"{ep.path.name}: no summary (incomplete episode)")
    s = ep.summary
    st = ep.steps
    crash = bool(s.get("crash", False))
    goal = bool(s.get("goal", False)) and not crash
    near_miss = counted_near_miss(crash, bool(s.get("near_miss", False)))
    timeout = bool(s.get("timeout", False)) and not crash and not goal
    end_s = s.get("end_s")
    if end_s is None:
        end_s = float(st.t_end_s[-1]) if len(st) else 0.0
    ttg = s.get("ttg_s")
    if goal and ttg is None and len(st) and st.events["goal"].any():
        ttg = float(st.t_end_s[int(np.argmax(st.events["goal"]))])
    visible = st.exec_ms[st.ped_visible & np.isfinite(st.exec_ms)]
    effort = {}
    for name in EFFORT_NAMES:
        col = st.planner.get(name)
        vals = col[np.isfinite(col)] if col is not None else np.empty(0)
        effort[name] = float(vals.mean()) if vals.size else math.nan
    return EpisodeOutcome(
        file=ep.path.name, method=ep.method, scenario=ep.scenario, scene_id=ep.scene_id,
        seed=ep.seed, crash=crash, near_miss=near_miss, goal=goal, timeout=timeout,
        ttg_s=float(ttg) if goal and ttg is not None else math.nan, end_s=float(end_s),
        exec_ms=float(visible.mean()) if visible.size else math.nan, effort=effort)


# --- per scenario and per method ---

@dataclass(frozen=True)
class ScenarioMetrics:
    """One method on one scenario. Rates in %, their ``*_ci`` Wilson intervals in %."""

    method: str
    scenario: str
    n_episodes: int
    n_scenes: int
    crash_pct: float
    crash_ci: Interval
    near_miss_pct: float
    near_miss_ci: Interval
    goal_pct: float
    goal_ci: Interval
    timeout_pct: float
    timeout_ci: Interval
    fail_pct: float
    fail_ci: Interval
    si90_pass: bool
    ttg_s: float
    ttg_ci: Interval
    ttg_all_s: float
    ttg_all_ci: Interval
    exec_ms: float
    exec_ci: Interval
    effort: dict[str, float]
    # Per-scene values kept for the across-scenario intervals (not printed).
    _var: dict[str, float] = field(default_factory=dict, repr=False)


_RATES = ("crash", "near_miss", "goal", "timeout", "fail")
_MEANS = ("ttg_s", "ttg_all_s", "exec_ms")


def _attr(o: EpisodeOutcome, name: str) -> Any:
    return getattr(o, name)


def _scene_means(outcomes: list[EpisodeOutcome], value: Any) -> list[float]:
    """Mean over the episodes (seeds) of each scene, for the finite values; scene order."""
    by_scene: dict[str, list[float]] = defaultdict(list)
    for o in outcomes:
        v = float(value(o))
        if math.isfinite(v):
            by_scene[o.scene_id].append(v)
    return [float(np.mean(v)) for _, v in sorted(by_scene.items())]


def _scenario_metrics(method: str, scenario: str, outcomes: list[EpisodeOutcome],
                      z: float) -> ScenarioMetrics:
    n = len(outcomes)
    n_scenes = len({o.scene_id for o in outcomes})
    rates: dict[str, Any] = {}
    var: dict[str, float] = {}
    for name in _RATES:
        flag = partial(_attr, name=name)
        p = float(np.mean(_scene_means(outcomes, flag)))
        k = sum(bool(flag(o)) for o in outcomes)
        lo, hi = wilson_interval(k, n, z)
        rates[f"{name}_pct"] = 100.0 * p
        rates[f"{name}_ci"] = (100.0 * lo, 100.0 * hi)
        var[f"{name}_pct"] = (100.0 ** 2) * p * (1 - p) / n  # variance of the rate estimate
    means: dict[str, Any] = {}
    getters = {
        "ttg_s": lambda o: o.ttg_s,
        "ttg_all_s": lambda o: o.ttg_s if o.goal else o.end_s,
        "exec_ms": lambda o: o.exec_ms,
    }
    ci_names = {"ttg_s": "ttg_ci", "ttg_all_s": "ttg_all_ci", "exec_ms": "exec_ci"}
    for name, get in getters.items():
        per_scene = _scene_means(outcomes, get)
        m, ci = mean_interval(per_scene, z)
        means[name] = m
        means[ci_names[name]] = ci
        var[name] = (float(np.var(per_scene, ddof=1)) / len(per_scene)
                     if len(per_scene) >= 2 else math.nan)
    effort = {}
    for e in EFFORT_NAMES:
        per_scene = _scene_means(outcomes, lambda o, e=e: o.effort[e])
        effort[e] = float(np.mean(per_scene)) if per_scene else math.nan
    return ScenarioMetrics(
        method=method, scenario=scenario, n_episodes=n, n_scenes=n_scenes,
        si90_pass=rates["fail_pct"] <= 100.0 * SI90_MAX_FAIL + 1e-9,
        effort=effort, _var=var, **rates, **means)


@dataclass(frozen=True)
class MethodMetrics:
    """One method over all its scenarios (each scenario weighs the same)."""

    method: str
    n_scenarios: int
    n_episodes: int
    si90: int
    crash_pct: float
    crash_ci: Interval
    near_miss_pct: float
    near_miss_ci: Interval
    goal_pct: float
    goal_ci: Interval
    timeout_pct: float
    timeout_ci: Interval
    fail_pct: float
    fail_ci: Interval
    ttg_s: float
    ttg_ci: Interval
    ttg_all_s: float
    ttg_all_ci: Interval
    exec_ms: float
    exec_ci: Interval
    effort: dict[str, float]
    training_days: float | None


def _across(rows: list[ScenarioMetrics], name: str, z: float) -> tuple[float, Interval]:
    """Mean over scenarios of a per-scenario number, with its normal interval."""
    vals = [(getattr(r, name), r._var.get(name, math.nan)) for r in rows]
    vals = [(v, s2) for v, s2 in vals if math.isfinite(v)]
    if not vals:
        return math.nan, _NAN_CI
    m = float(np.mean([v for v, _ in vals]))
    s2 = [s for _, s in vals]
    if not all(math.isfinite(s) for s in s2):
        return m, _NAN_CI
    half = z * math.sqrt(sum(s2)) / len(vals)
    return m, (m - half, m + half)


def _method_metrics(method: str, rows: list[ScenarioMetrics], training_days: float | None,
                    z: float) -> MethodMetrics:
    fields_: dict[str, Any] = {}
    for name in _RATES:
        m, ci = _across(rows, f"{name}_pct", z)
        fields_[f"{name}_pct"] = m
        fields_[f"{name}_ci"] = ci
    for name, ci_name in (("ttg_s", "ttg_ci"), ("ttg_all_s", "ttg_all_ci"),
                          ("exec_ms", "exec_ci")):
        m, ci = _across(rows, name, z)
        fields_[name] = m
        fields_[ci_name] = ci
    effort = {}
    for e in EFFORT_NAMES:
        vals = [r.effort[e] for r in rows if math.isfinite(r.effort[e])]
        effort[e] = float(np.mean(vals)) if vals else math.nan
    return MethodMetrics(
        method=method, n_scenarios=len(rows), n_episodes=sum(r.n_episodes for r in rows),
        si90=sum(r.si90_pass for r in rows), effort=effort, training_days=training_days,
        **fields_)


def _natural_key(s: str) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def compute_metrics(
    episodes: Iterable[Episode],
    *,
    manifest: dict[str, Any] | None = None,
    problems: Iterable[Problem] = (),
    z: float = Z95,
    run_dir: str | os.PathLike[str] | None = None,
    warnings: Iterable[str] = (),
) -> MetricsReport:
    """Metrics of complete episodes; incomplete ones are listed as problems, not counted.

    ``warnings`` (e.g. an incomplete run) are passed through to the report.
    """
    problem_list = list(problems)
    notes: list[str] = []
    groups: dict[tuple[str, str], list[EpisodeOutcome]] = defaultdict(list)
    seen: set[tuple[str, str, int]] = set()
    for ep in episodes:
        if not ep.complete:
            problem_list.append(Problem(ep.path.name, "incomplete", ep.recovery.reason))
            continue
        key = (ep.method, ep.scene_id, ep.seed)
        if key in seen:
            problem_list.append(Problem(ep.path.name, "duplicate",
                                        f"second episode of {key}; not counted"))
            continue
        seen.add(key)
        notes.extend(f"{ep.path.name}: {w}" for w in ep.warnings)
        o = episode_outcome(ep)
        groups[(o.method, o.scenario)].append(o)

    listed = [str(m) for m in (manifest or {}).get("methods", [])]
    found = {m for m, _ in groups}
    methods = [m for m in listed if m in found] + sorted(found - set(listed), key=_natural_key)
    days = (manifest or {}).get("training_days") or {}
    scen_rows: list[ScenarioMetrics] = []
    method_rows: list[MethodMetrics] = []
    for method in methods:
        rows = [_scenario_metrics(method, scen, groups[(method, scen)], z)
                for scen in sorted({s for m, s in groups if m == method}, key=_natural_key)]
        scen_rows.extend(rows)
        d = days.get(method) if isinstance(days, dict) else None
        method_rows.append(_method_metrics(method, rows, None if d is None else float(d), z))
    return MetricsReport(methods=method_rows, scenarios=scen_rows, problems=problem_list,
                         notes=notes, run_dir=None if run_dir is None else str(run_dir),
                         warnings=list(warnings))


def run_completeness(episodes: Iterable[Episode], manifest: dict[str, Any] | None) -> str | None:
    """A warning when a run folder holds fewer complete episodes than its manifest says.

    The manifest's ``scenes`` is the number of scenes each of its ``methods`` ran, so a
    complete run has ``scenes x methods`` complete episodes. None when complete, or when
    the manifest does not say (folders written by hand).
    """
    if not manifest or not isinstance(manifest.get("scenes"), int):
        return None
    methods = [str(m) for m in manifest.get("methods") or []]
    expected = manifest["scenes"] * max(len(methods), 1)
    keys = {(e.method, e.scene_id, e.seed) for e in episodes
            if e.complete and (not methods or e.method in methods)}
    if len(keys) >= expected:
        return None
    per = (f" ({manifest['scenes']} scenes x {len(methods)} methods)"
           if len(methods) > 1 else "")
    return f"incomplete run: {len(keys)} of {expected} scenes{per}"


def metrics_from_run(
    run_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    z: float = Z95,
    scenes: Collection[str] | None = None,
) -> MetricsReport:
    """Read every episode file of one or more run folders (or single episode files) and
    compute their report.

    Several folders (one per method, say) make one comparison; their manifests are merged
    (methods in folder order, training days joined). ``scenes`` keeps only those scene ids
    (e.g. to compare methods on the same subsample). A folder whose manifest promises more
    episodes than it holds adds a warning (:func:`run_completeness`). Raises
    ``FileNotFoundError`` for a path that does not exist.
    """
    paths = [run_dir] if isinstance(run_dir, str | os.PathLike) else list(run_dir)
    problems: list[Problem] = []
    episodes: list[Episode] = []
    warnings: list[str] = []
    manifest: dict[str, Any] = {"methods": [], "training_days": {}}
    for d in paths:
        if not Path(d).exists():
            raise FileNotFoundError(f"no such run folder or episode file: {d}")
        if not Path(d).is_dir():
            try:
                eps = [read_episode(d)]
            except RecordingError as err:
                problems.append(Problem(Path(d).name, err.kind, err.reason))
                eps = []
            episodes.extend(e for e in eps if scenes is None or e.scene_id in scenes)
            continue
        # include_incomplete so that compute_metrics lists them (iter_run would list them too).
        eps = list(iter_run(d, problems, include_incomplete=True))
        episodes.extend(e for e in eps if scenes is None or e.scene_id in scenes)
        m = load_manifest(d) or {}
        warning = run_completeness(eps, m)
        if warning is not None:
            warnings.append(warning + (f" in {d}" if len(paths) > 1 else ""))
        manifest["methods"] += [x for x in m.get("methods", []) if x not in manifest["methods"]]
        if isinstance(m.get("training_days"), dict):
            manifest["training_days"].update(m["training_days"])
    problems = [p for p in problems if p.kind != "incomplete"]
    return compute_metrics(episodes, manifest=manifest, problems=problems, z=z,
                           run_dir=paths[0] if len(paths) == 1 else None, warnings=warnings)


# --- presentation ---

def _f(v: float | None, digits: int = 2) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _ci(ci: Interval, digits: int = 1) -> str:
    if not all(math.isfinite(c) for c in ci):
        return "-"
    return f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


@dataclass
class MetricsReport:
    """Tables I and II per method, the per-scenario rows, and the files not counted."""

    methods: list[MethodMetrics]
    scenarios: list[ScenarioMetrics]
    problems: list[Problem]
    notes: list[str] = field(default_factory=list)
    run_dir: str | None = None
    warnings: list[str] = field(default_factory=list)  # shown first in every output

    def method(self, name: str) -> MethodMetrics:
        for m in self.methods:
            if m.method == name:
                return m
        raise KeyError(name)

    def scenario(self, method: str, scenario: str) -> ScenarioMetrics:
        for r in self.scenarios:
            if r.method == method and r.scenario == scenario:
                return r
        raise KeyError((method, scenario))

    # Tables as header + rows of strings; markdown and terminal share them.
    def _tables(self) -> list[tuple[str, list[str], list[list[str]]]]:
        t1 = [[m.method, str(m.si90), _f(m.crash_pct), _f(m.near_miss_pct), _f(m.goal_pct),
               _f(m.timeout_pct), _f(m.ttg_s), _f(m.ttg_all_s), _f(m.exec_ms),
               _f(m.training_days, 3), str(m.n_scenarios), str(m.n_episodes)]
              for m in self.methods]
        t2 = [[m.method, *(_f(m.effort[e], 2) for e in EFFORT_NAMES)] for m in self.methods]
        t3 = [[r.method, r.scenario, str(r.n_scenes), str(r.n_episodes),
               f"{_f(r.crash_pct, 1)} {_ci(r.crash_ci)}",
               f"{_f(r.near_miss_pct, 1)} {_ci(r.near_miss_ci)}",
               f"{_f(r.goal_pct, 1)} {_ci(r.goal_ci)}", _f(r.timeout_pct, 1),
               "yes" if r.si90_pass else "no", _f(r.ttg_s), _f(r.exec_ms)]
              for r in self.scenarios]
        return [
            ("Table I: safety and efficiency (mean over scenarios)",
             ["method", "SI90", "crash %", "near-miss %", "goal %", "timeout %", "TTG s",
              "TTG(all) s", "exec ms", "train days", "scenarios", "episodes"], t1),
            ("Table II: planning effort (mean over decisions, episodes, scenes, scenarios)",
             ["method", *(f"{e}{effort_unit(e)}" for e in EFFORT_NAMES)], t2),
            ("Per scenario (95% Wilson intervals)",
             ["method", "scenario", "scenes", "episodes", "crash %", "near-miss %", "goal %",
              "timeout %", "SI90", "TTG s", "exec ms"], t3),
        ]

    def _problem_lines(self) -> list[str]:
        return [f"{p.file}: {p.kind}: {p.reason}" for p in self.problems]

    def to_markdown(self) -> str:
        out: list[str] = [f"> **Warning: {w}**" for w in self.warnings]
        if out:
            out.append("")
        for title, head, rows in self._tables():
            out += [f"### {title}", "", "| " + " | ".join(head) + " |",
                    "|" + "|".join("---" for _ in head) + "|"]
            out += ["| " + " | ".join(r) + " |" for r in rows]
            out.append("")
        if self.problems:
            out += [f"### Files not counted ({len(self.problems)})", ""]
            out += [f"- {line}" for line in self._problem_lines()]
        return "\n".join(out).rstrip() + "\n"

    def to_terminal(self) -> str:
        out: list[str] = [f"WARNING: {w}" for w in self.warnings]
        if out:
            out.append("")
        for title, head, rows in self._tables():
            widths = [max(len(c) for c in col) for col in zip(head, *rows)]
            out.append(title)
            out.append("  ".join(h.ljust(w) for h, w in zip(head, widths)))
            out.append("  ".join("-" * w for w in widths))
            # Names left, numbers right: columns of numbers line up on their digits.
            names = [h in ("method", "scenario") for h in head]
            out += ["  ".join(c.ljust(w) if is_name else c.rjust(w)
                              for c, w, is_name in zip(r, widths, names)) for r in rows]
            out.append("")
        if self.problems:
            out.append(f"Files not counted ({len(self.problems)}):")
            out += [f"  {line}" for line in self._problem_lines()]
        return "\n".join(out).rstrip() + "\n"

    def to_dict(self) -> dict[str, Any]:
        def clean(obj: Any) -> Any:
            if isinstance(obj, dict):
                return {k: clean(v) for k, v in obj.items() if not k.startswith("_")}
            if isinstance(obj, list | tuple):
                return [clean(v) for v in obj]
            if isinstance(obj, float) and not math.isfinite(obj):
                return None
            return obj

        return clean({"run_dir": self.run_dir,
                      "warnings": list(self.warnings),
                      "methods": [asdict(m) for m in self.methods],
                      "scenarios": [asdict(r) for r in self.scenarios],
                      "problems": [asdict(p) for p in self.problems],
                      "notes": list(self.notes)})

    def to_json(self, path: str | os.PathLike[str]) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    def to_csv(self, path: str | os.PathLike[str]) -> None:
        """One row per (method, scenario) plus one per method with scenario ``ALL``.

        Warnings come first as ``# warning: ...`` lines (``pandas.read_csv(comment="#")``
        skips them); a complete run's file has none.
        """
        cols = ["method", "scenario", "n_scenes", "n_episodes", "si90"]
        for r in _RATES:
            cols += [f"{r}_pct", f"{r}_ci_low", f"{r}_ci_high"]
        cols += ["ttg_s", "ttg_all_s", "exec_ms", *EFFORT_NAMES, "training_days"]

        def row(obj: ScenarioMetrics | MethodMetrics, scenario: str) -> dict[str, Any]:
            d: dict[str, Any] = {"method": obj.method, "scenario": scenario}
            if isinstance(obj, ScenarioMetrics):
                d.update(n_scenes=obj.n_scenes, n_episodes=obj.n_episodes,
                         si90=int(obj.si90_pass))
            else:
                d.update(n_scenes="", n_episodes=obj.n_episodes, si90=obj.si90,
                         training_days="" if obj.training_days is None else obj.training_days)
            for r in _RATES:
                ci = getattr(obj, f"{r}_ci")
                d.update({f"{r}_pct": getattr(obj, f"{r}_pct"), f"{r}_ci_low": ci[0],
                          f"{r}_ci_high": ci[1]})
            d.update(ttg_s=obj.ttg_s, ttg_all_s=obj.ttg_all_s, exec_ms=obj.exec_ms,
                     **obj.effort)
            return d

        with open(path, "w", newline="") as f:
            for warning in self.warnings:
                f.write(f"# warning: {warning}\n")
            w = csv.DictWriter(f, fieldnames=cols)
            w.writeheader()
            for r in self.scenarios:
                w.writerow(row(r, r.scenario))
            for m in self.methods:
                w.writerow(row(m, "ALL"))

    def plot(self, path_png: str | os.PathLike[str]) -> None:
        """Bar chart of crash and near-miss % per scenario and method (drawn with cv2)."""
        cv2.imwrite(str(path_png), _bar_chart(self))


# --- a bar chart without matplotlib ---

_PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
            (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188)]  # BGR


def _bar_chart(report: MetricsReport) -> np.ndarray:
    methods = [m.method for m in report.methods]
    scenarios = sorted({r.scenario for r in report.scenarios}, key=_natural_key)
    panels = (("crash %", "crash_pct"), ("near-miss %", "near_miss_pct"))
    left, right, top, panel_h, gap = 70, 180, 30 + 20 * len(report.warnings), 220, 60
    group_w = max(40, 14 * max(len(methods), 1) + 16)
    width = left + right + group_w * max(len(scenarios), 1)
    for warning in report.warnings:
        (text_w, _), _ = cv2.getTextSize(f"WARNING: {warning}", cv2.FONT_HERSHEY_SIMPLEX,
                                         0.45, 1)
        width = max(width, text_w + 16)
    height = top + len(panels) * (panel_h + gap) + 10
    img = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, warning in enumerate(report.warnings):  # the title line: red, above the panels
        cv2.putText(img, f"WARNING: {warning}", (8, 16 + 20 * k), font, 0.45, (0, 0, 200), 1)
    values = {(r.method, r.scenario): r for r in report.scenarios}
    for p, (label, attr) in enumerate(panels):
        y0 = top + p * (panel_h + gap)  # top of the panel
        y1 = y0 + panel_h  # x axis
        vmax = max([getattr(r, attr) for r in report.scenarios] + [1.0])
        vmax = 10.0 * math.ceil(vmax / 10.0)
        for t in np.linspace(0.0, vmax, 6):
            y = round(y1 - panel_h * float(t) / vmax)
            cv2.line(img, (left - 4, y), (width - right, y), (225, 225, 225), 1)
            cv2.putText(img, f"{t:.0f}", (left - 40, y + 4), font, 0.4, (0, 0, 0), 1)
        cv2.line(img, (left, y0), (left, y1), (0, 0, 0), 1)
        cv2.line(img, (left, y1), (width - right, y1), (0, 0, 0), 1)
        cv2.putText(img, label, (8, y0 - 10), font, 0.5, (0, 0, 0), 1)
        for s, scen in enumerate(scenarios):
            gx = left + s * group_w + 8
            for k, method in enumerate(methods):
                r = values.get((method, scen))
                if r is None:
                    continue
                h = round(panel_h * float(getattr(r, attr)) / vmax)
                cv2.rectangle(img, (gx + 14 * k, y1 - h), (gx + 14 * k + 11, y1),
                              _PALETTE[k % len(_PALETTE)], -1)
            cv2.putText(img, scen, (gx, y1 + 16), font, 0.4, (0, 0, 0), 1)
        cv2.putText(img, "scenario", (left + (width - left - right) // 2 - 30, y1 + 34), font,
                    0.45, (0, 0, 0), 1)
    for k, method in enumerate(methods):  # legend
        y = top + 10 + 18 * k
        cv2.rectangle(img, (width - right + 15, y - 9), (width - right + 27, y + 1),
                      _PALETTE[k % len(_PALETTE)], -1)
        cv2.putText(img, method, (width - right + 33, y), font, 0.4, (0, 0, 0), 1)
    return img


__all__ = [
    "EFFORT_NAMES",
    "EpisodeOutcome",
    "MethodMetrics",
    "MetricsReport",
    "ScenarioMetrics",
    "compute_metrics",
    "effort_unit",
    "episode_outcome",
    "mean_interval",
    "metrics_from_run",
    "run_completeness",
    "wilson_interval",
]
