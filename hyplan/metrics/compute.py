"""From per-episode rows (or the episodes and run folders they come from) to a
:class:`~.report.MetricsReport`.

The aggregation starts from an :class:`~.table.EpisodeTable` (:func:`metrics_from_table`):
the counted episodes grouped by (method, scenario), the files that cannot count (corrupt,
foreign, incomplete, duplicate) listed as problems, and a warning for a run folder that
holds fewer episodes than its manifest promises. Reading MCAP files only builds the rows
first (:func:`metrics_from_run`, :func:`compute_metrics`), so a report made from the run
folders and one made from their written table are the same.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Collection, Iterable, Sequence
from dataclasses import replace
from typing import Any

from hyplan.metrics.aggregate import (
    Z95,
    EpisodeOutcome,
    MethodMetrics,
    ScenarioMetrics,
    _method_metrics,
    _natural_key,
    _scenario_metrics,
)
from hyplan.metrics.report import MetricsReport
from hyplan.metrics.table import EpisodeTable, RunInfo, table_from_episodes, table_from_runs
from hyplan.recording.names import parse_episode_filename
from hyplan.recording.reader import Episode, Problem


def _completeness(n_complete: int, scenes: int | None, methods: Sequence[str]) -> str | None:
    if scenes is None:
        return None
    expected = scenes * max(len(methods), 1)
    if n_complete >= expected:
        return None
    per = f" ({scenes} scenes x {len(methods)} methods)" if len(methods) > 1 else ""
    return f"incomplete run: {n_complete} of {expected} scenes{per}"


def run_completeness(episodes: Iterable[Episode], manifest: dict[str, Any] | None) -> str | None:
    """A warning when a run folder holds fewer complete episodes than its manifest says.

    The manifest's ``scenes`` is the number of scenes each of its ``methods`` ran, so a
    complete run has ``scenes x methods`` complete episodes. None when complete, or when
    the manifest does not say (folders written by hand).
    """
    info = RunInfo.from_manifest("", manifest)
    methods = info.methods
    keys = {(e.method, e.scene_id, e.seed) for e in episodes
            if e.complete and (not methods or e.method in methods)}
    return _completeness(len(keys), info.scenes, methods)


def _problem_kept(p: Problem, methods: Collection[str] | None,
                  scenes: Collection[str] | None) -> bool:
    """A problem of the chosen methods and scenes (a file whose name says neither: kept)."""
    try:
        method, scene_id, _ = parse_episode_filename(p.file)
    except ValueError:
        return True
    return ((methods is None or method in methods)
            and (scenes is None or scene_id in scenes))  # fmt: skip


def metrics_from_table(
    table: EpisodeTable,
    *,
    methods: Collection[str] | None = None,
    scenes: Collection[str] | None = None,
    z: float = Z95,
    problems_of_every_scene: bool = False,
) -> MetricsReport:
    """The report of the table's episodes (only ``methods``' and ``scenes``', when given).

    Methods come in the order of the runs' manifests, then the others by name. Problems
    are those of the chosen methods (and scenes, unless ``problems_of_every_scene``); a
    run folder holding fewer complete episodes of its methods than its manifest promises
    adds a warning (with the folder's name when the table holds several runs).
    """
    chosen = [o for o in table.outcomes
              if (methods is None or o.method in methods)
              and (scenes is None or o.scene_id in scenes)]  # fmt: skip
    groups: dict[tuple[str, str], list[EpisodeOutcome]] = defaultdict(list)
    for o in chosen:
        groups[(o.method, o.scenario)].append(o)
    listed: list[str] = []
    days: dict[str, float] = {}
    warnings: list[str] = []
    for run in table.runs:
        run_methods = [m for m in run.methods if methods is None or m in methods]
        listed += [m for m in run_methods if m not in listed]
        days.update(run.training_days)
        n = sum(k for m, k in run.complete.items()
                if (not run_methods or m in run_methods) and (methods is None or m in methods))
        w = _completeness(n, run.scenes, run_methods)
        if w is not None:
            warnings.append(w + (f" in {run.run}" if len(table.runs) > 1 else ""))
    found = {m for m, _ in groups}
    order = [m for m in listed if m in found] + sorted(found - set(listed), key=_natural_key)
    scen_rows: list[ScenarioMetrics] = []
    method_rows: list[MethodMetrics] = []
    for method in order:
        rows = [_scenario_metrics(method, scen, groups[(method, scen)], z)
                for scen in sorted({s for m, s in groups if m == method}, key=_natural_key)]
        scen_rows.extend(rows)
        method_rows.append(_method_metrics(method, rows, days.get(method), z))
    problems = [p for p in table.problems
                if _problem_kept(p, methods, None if problems_of_every_scene else scenes)]
    notes = [f"{o.file}: {n}" for o in chosen for n in o.notes]
    run_dir = table.runs[0].run if len(table.runs) == 1 else None
    return MetricsReport(methods=method_rows, scenarios=scen_rows, problems=problems,
                         notes=notes, run_dir=run_dir, warnings=warnings, outcomes=chosen,
                         table=table)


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

    ``warnings`` (e.g. an incomplete run) are passed through to the report; the manifest's
    own completeness is not checked here (:func:`metrics_from_run` does).
    """
    info = RunInfo.from_manifest("" if run_dir is None else str(run_dir), manifest)
    table = table_from_episodes(episodes, replace(info, scenes=None), manifest)
    table.problems = list(problems) + table.problems
    table.problem_runs = [info.run] * len(table.problems)
    report = metrics_from_table(table, z=z)
    report.warnings = list(warnings) + report.warnings
    report.run_dir = None if run_dir is None else str(run_dir)
    return report


def metrics_from_run(
    run_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    z: float = Z95,
    scenes: Collection[str] | None = None,
    methods: Collection[str] | None = None,
) -> MetricsReport:
    """Read every episode file of one or more run folders (or single episode files) and
    compute their report (:func:`~.table.table_from_runs`, then :func:`metrics_from_table`).

    Several folders (one per method, say) make one comparison; their manifests are merged
    (methods in folder order, training days joined). ``scenes`` keeps only those scene ids
    (e.g. to compare methods on the same subsample); ``methods`` only those methods' files
    of the folders (chosen by file name, the others not read). A folder whose manifest
    promises more episodes than it holds adds a warning. Raises ``FileNotFoundError`` for
    a path that does not exist.
    """
    paths = [run_dir] if isinstance(run_dir, str | os.PathLike) else list(run_dir)
    table = table_from_runs(paths, methods=methods)
    return metrics_from_table(table, methods=methods, scenes=scenes, z=z)
