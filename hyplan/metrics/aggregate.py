"""Per-episode outcomes and their aggregation per scenario and per method, with intervals.

The definitions (paper Tables I and II) are in the package docstring, :mod:`hyplan.metrics`.
Computation only: reading files is :mod:`hyplan.metrics.compute`'s, showing the numbers
:mod:`hyplan.metrics.report`'s.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from hyplan.keys import PLANNER_STATS
from hyplan.recording.outcome import FLAG_NAMES, roll_up, visible_mean
from hyplan.recording.reader import Episode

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
    split: str = ""
    off_road: bool = False
    ret: float = math.nan  # the episode's return (the summary's sum of rewards)
    steps: int = 0
    run: str = ""  # the run folder (or episode file) it was read from, as given
    variant: str = ""  # HyPlan's ablation variant ("full", "no-pruning", ...), else ""
    settings: dict[str, str] = field(default_factory=dict)  # SETTING_NAMES -> value ("" unknown)
    notes: tuple[str, ...] = ()  # the reader's warnings about the file

    @property
    def fail(self) -> bool:
        return self.crash or self.near_miss


def episode_outcome(ep: Episode) -> EpisodeOutcome:
    """Outcome flags from the summary; exec ms and planning effort from the step columns."""
    if ep.summary is None:
        raise ValueError(f"{ep.path.name}: no summary (incomplete episode)")
    s = ep.summary
    st = ep.steps
    out = roll_up(**{k: s.get(k, False) for k in FLAG_NAMES})
    crash, near_miss, goal, timeout = out.crash, out.near_miss, out.goal, out.timeout
    end_s = s.get("end_s")
    if end_s is None:
        end_s = float(st.t_end_s[-1]) if len(st) else 0.0
    ttg = s.get("ttg_s")
    if goal and ttg is None and len(st) and st.events["goal"].any():
        ttg = float(st.t_end_s[int(np.argmax(st.events["goal"]))])
    # exec ms and Table II: over the decisions with a pedestrian visible (outcome.py)
    effort = {name: (visible_mean(st.planner[name], st.ped_visible)
                     if name in st.planner else math.nan) for name in EFFORT_NAMES}
    return EpisodeOutcome(
        file=ep.path.name, method=ep.method, scenario=ep.scenario, scene_id=ep.scene_id,
        seed=ep.seed, crash=crash, near_miss=near_miss, goal=goal, timeout=timeout,
        ttg_s=float(ttg) if goal and ttg is not None else math.nan, end_s=float(end_s),
        exec_ms=visible_mean(st.exec_ms, st.ped_visible), effort=effort,
        split=ep.split, off_road=out.off_road,
        ret=float(s["return"]) if s.get("return") is not None else math.nan,
        steps=int(s.get("steps", len(st))), notes=tuple(ep.warnings))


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
        # Variance of the rate estimate, Agresti-Coull adjusted (k + z^2/2 of n + z^2), so a
        # scenario without a single event still has a width: 0 of 30 is not "exactly 0".
        p_adj = (k + z * z / 2) / (n + z * z)
        var[f"{name}_pct"] = (100.0 ** 2) * p_adj * (1 - p_adj) / (n + z * z)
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
    if name.endswith("_pct"):  # a rate stays within [0, 100] %
        return m, (max(0.0, m - half), min(100.0, m + half))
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



# --- paired comparisons ---

def _paired_value(o: EpisodeOutcome, name: str) -> float:
    """A flag in % (``crash``, ``near_miss``, ``goal``, ``timeout``), a planning-effort
    statistic (``BNN``, ...) or another numeric outcome (``exec_ms``, ``end_s``)."""
    if name in ("crash", "near_miss", "goal", "timeout"):
        return 100.0 * float(getattr(o, name))
    if name in EFFORT_NAMES:
        return float(o.effort.get(name, math.nan))
    return float(getattr(o, name))


def paired_difference(
    a: Sequence[EpisodeOutcome],
    b: Sequence[EpisodeOutcome],
    name: str = "crash",
    *,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, Interval, int]:
    """``a`` minus ``b`` on the episodes they share (same scene and seed), with a paired
    bootstrap interval.

    The difference is averaged the way the tables average a method: per scenario, then
    over scenarios (each weighs the same). The interval resamples the shared scenes with
    replacement within each scenario (``n_boot`` times, the same scenes for both methods),
    so that the scenes' difficulty, common to both, cancels: far narrower than the two
    methods' own intervals when their outcomes are correlated.

    Returns ``(difference, (low, high), number of shared episodes)``; NaNs when none are
    shared. A value NaN in either episode (no planner statistic) drops that pair.
    """
    key = {(o.scene_id, o.seed): o for o in b}
    diffs: dict[str, list[float]] = defaultdict(list)
    for o in a:
        other = key.get((o.scene_id, o.seed))
        if other is None:
            continue
        d = _paired_value(o, name) - _paired_value(other, name)
        if math.isfinite(d):
            diffs[o.scenario].append(d)
    n = sum(len(v) for v in diffs.values())
    if n == 0:
        return math.nan, _NAN_CI, 0
    groups = [np.asarray(diffs[s]) for s in sorted(diffs, key=_natural_key)]
    point = float(np.mean([g.mean() for g in groups]))
    rng = np.random.default_rng(seed)
    boot = np.zeros(n_boot)
    for g in groups:
        idx = rng.integers(0, g.size, size=(n_boot, g.size))
        boot += g[idx].mean(axis=1)
    boot /= len(groups)
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [tail, 1.0 - tail])
    return point, (float(lo), float(hi)), n
