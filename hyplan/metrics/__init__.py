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
  decisions that report it and had a pedestrian visible (the reference plans only while a
  pedestrian is observable; all decisions that report it if none had one, as for exec ms),
  then the mean over episodes. A method whose records lack a name (NNET for IS-DESPOTp,
  which has no network) shows "-".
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

Every report starts from per-episode rows (:class:`EpisodeTable`): read from the MCAP files
(:func:`table_from_runs`) or from a written table (:func:`read_table`, ``episodes.csv.gz``),
so a report of the run folders and one of their table are the same.

Modules: ``aggregate`` (per-episode outcomes, per-scenario and per-method aggregation,
intervals), ``table`` (the per-episode rows, their settings, their CSV file), ``report``
(:class:`MetricsReport` and its terminal, Markdown, CSV, JSON and PNG renderings),
``compute`` (rows, episodes or run folders to a report).
"""

from hyplan.metrics.aggregate import (
    EFFORT_NAMES,
    SI90_MAX_FAIL,
    Z95,
    EpisodeOutcome,
    Interval,
    MethodMetrics,
    ScenarioMetrics,
    effort_unit,
    episode_outcome,
    mean_interval,
    paired_difference,
    wilson_interval,
)
from hyplan.metrics.compute import (
    compute_metrics,
    metrics_from_run,
    metrics_from_table,
    run_completeness,
)
from hyplan.metrics.report import MetricsReport
from hyplan.metrics.table import (
    EpisodeTable,
    EpisodeTableError,
    read_table,
    table_from_runs,
    write_table,
)

__all__ = [
    "EFFORT_NAMES",
    "SI90_MAX_FAIL",
    "Z95",
    "EpisodeOutcome",
    "EpisodeTable",
    "EpisodeTableError",
    "Interval",
    "MethodMetrics",
    "MetricsReport",
    "ScenarioMetrics",
    "compute_metrics",
    "effort_unit",
    "episode_outcome",
    "mean_interval",
    "metrics_from_run",
    "metrics_from_table",
    "paired_difference",
    "read_table",
    "run_completeness",
    "table_from_runs",
    "wilson_interval",
    "write_table",
]
