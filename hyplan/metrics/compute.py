"""From recorded episodes (or run folders of them) to a :class:`~.report.MetricsReport`.

Groups the complete episodes by (method, scenario), lists the files that cannot count
(corrupt, foreign, incomplete, duplicate) as problems, and warns about a run folder that
holds fewer episodes than its manifest promises.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Collection, Iterable, Sequence
from pathlib import Path
from typing import Any

from hyplan.metrics.aggregate import (
    Z95,
    EpisodeOutcome,
    MethodMetrics,
    ScenarioMetrics,
    _method_metrics,
    _natural_key,
    _scenario_metrics,
    episode_outcome,
)
from hyplan.metrics.report import MetricsReport
from hyplan.recording.names import parse_episode_filename
from hyplan.recording.reader import (
    Episode,
    Problem,
    RecordingError,
    iter_run,
    load_manifest,
    read_episode,
)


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
    counted: list[EpisodeOutcome] = []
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
        counted.append(o)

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
                         warnings=list(warnings), outcomes=counted)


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
    methods: Collection[str] | None = None,
) -> MetricsReport:
    """Read every episode file of one or more run folders (or single episode files) and
    compute their report.

    Several folders (one per method, say) make one comparison; their manifests are merged
    (methods in folder order, training days joined). ``scenes`` keeps only those scene ids
    (e.g. to compare methods on the same subsample); ``methods`` only those methods' files
    of the folders (chosen by file name, the others not read). A folder whose manifest promises more
    episodes than it holds adds a warning (:func:`run_completeness`). Raises
    ``FileNotFoundError`` for a path that does not exist.
    """
    paths = [run_dir] if isinstance(run_dir, str | os.PathLike) else list(run_dir)
    select = None
    if methods is not None:
        wanted = set(methods)

        def select(name: str) -> bool:
            try:
                return parse_episode_filename(name)[0] in wanted
            except ValueError:
                return True  # read, so that a bad file is reported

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
        eps = list(iter_run(d, problems, include_incomplete=True, select=select))
        episodes.extend(e for e in eps if scenes is None or e.scene_id in scenes)
        m = load_manifest(d) or {}
        if methods is not None:  # completeness of the chosen methods only
            m = {**m, "methods": [x for x in m.get("methods", []) if x in set(methods)]}
        warning = run_completeness(eps, m)
        if warning is not None:
            warnings.append(warning + (f" in {d}" if len(paths) > 1 else ""))
        manifest["methods"] += [x for x in m.get("methods", []) if x not in manifest["methods"]]
        if isinstance(m.get("training_days"), dict):
            manifest["training_days"].update(m["training_days"])
    problems = [p for p in problems if p.kind != "incomplete"]
    return compute_metrics(episodes, manifest=manifest, problems=problems, z=z,
                           run_dir=paths[0] if len(paths) == 1 else None, warnings=warnings)

