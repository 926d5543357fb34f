"""The benchmark report: our Tables I and II beside the paper's, the ablation table, the
paper's orderings checked, and the figures (``hyplan report``).

Everything is computed from :class:`~hyplan.metrics.report.MetricsReport` objects, i.e.
from the per-episode rows alone (:mod:`hyplan.metrics.table`: read from the runs' MCAP
files or from their written table). The figures are drawn with cv2 (no matplotlib):

* ``rates.png``: crash and near-miss % per scenario and method with their 95 % Wilson
  intervals (:meth:`MetricsReport.plot`);
* ``pt_vs_bnn.png``: each planner's mean planning time against its mean number of belief
  nodes, per scenario (small marks) and overall (large marks);
* the calibration's reliability diagram, copied from the calibration report when given.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hyplan.metrics.aggregate import EpisodeOutcome, MethodMetrics, paired_difference
from hyplan.metrics.paper import CLAIMS, PAPER_METHOD_NAMES, PAPER_TABLE_I, PAPER_TABLE_II, Claim
from hyplan.metrics.report import _PALETTE, MetricsReport

__all__ = ["ClaimCheck", "check_claims", "draw_pt_vs_bnn", "settings_table",
           "write_benchmark_report"]

ABLATION_VARIANTS: dict[str, str] = {
    "hyplan": "full (Alg. 4)",
    "hyplan_no_pruning": "no vertical pruning",
    "hyplan_no_calibration": "no calibration (raw MC-dropout)",
    "hyplan_no_prediction": "no prediction (constant velocity)",
    "hyplan_training_planner": "training planner (L = L_tr, argmax)",
    "hyplan_settled": "full, search stops when the root is settled (ours)",
    "hyplan_minmax": "full, the reference's min-max confidence",
}
"""HyPlan's ablation variants as the report's table names them."""

_TABLE_I = {"si90": "si90", "crash": "crash_pct", "near_miss": "near_miss_pct",
            "ttg": "ttg_s", "exec": "exec_ms"}


def _value(m: MethodMetrics, metric: str) -> float:
    if metric in _TABLE_I:
        return float(getattr(m, _TABLE_I[metric]))
    return float(m.effort.get(metric, math.nan))


def _paper_value(method: str, metric: str) -> float | None:
    row = PAPER_TABLE_I.get(method, {}) if metric in _TABLE_I else PAPER_TABLE_II.get(method, {})
    v = row.get(metric)
    return None if v is None else float(v)


@dataclass(frozen=True)
class ClaimCheck:
    """A paper claim on our numbers: ``holds`` is None when a method it names is missing."""

    claim: Claim
    ours: dict[str, float]
    paper: dict[str, float]
    holds: bool | None
    holds_in_paper: bool


def _holds(values: dict[str, float], best: str, higher: bool) -> bool:
    """``best`` strictly ahead of every other method (a tie does not hold)."""
    others = [v for k, v in values.items() if k != best]
    if best not in values or not others:
        return False
    b = values[best]
    return all(b > v for v in others) if higher else all(b < v for v in others)


def check_claims(report: MetricsReport, claims: Sequence[Claim] = CLAIMS) -> list[ClaimCheck]:
    """Each claim of the paper on our means (methods absent from the report are skipped;
    a claim whose best method is absent, or with no other method present, gets None)."""
    ours_by = {m.method: m for m in report.methods}
    out = []
    for c in claims:
        ours = {k: _value(ours_by[k], c.metric) for k in c.among if k in ours_by}
        ours = {k: v for k, v in ours.items() if math.isfinite(v)}
        paper = {k: v for k in c.among if (v := _paper_value(k, c.metric)) is not None}
        holds = _holds(ours, c.best, c.higher) if c.best in ours and len(ours) > 1 else None
        out.append(ClaimCheck(c, ours, paper, holds, _holds(paper, c.best, c.higher)))
    return out


def _f(v: float | None, digits: int = 2) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _ci(v: float, ci: tuple[float, float], digits: int = 2) -> str:
    if not math.isfinite(v):
        return "-"
    if not all(math.isfinite(x) for x in ci):
        return _f(v, digits)
    return f"{v:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|",
            *("| " + " | ".join(r) + " |" for r in rows)]


def _order(report: MetricsReport, names: Sequence[str] | None = None) -> list[MethodMetrics]:
    """Methods in the paper's Table I order, then the others in the report's order."""
    by = {m.method: m for m in report.methods}
    keys = [k for k in PAPER_METHOD_NAMES if k in by] + [
        m.method for m in report.methods if m.method not in PAPER_METHOD_NAMES]
    if names is not None:
        keys = [k for k in keys if k in names]
    return [by[k] for k in keys]


def table_i(report: MetricsReport, methods: Sequence[str] | None = None) -> list[str]:
    """Table I with 95 % intervals, ours beside the paper's (paper in parentheses)."""
    rows = []
    for m in _order(report, methods):
        p = PAPER_TABLE_I.get(m.method, {})

        def pp(key: str, digits: int = 2, p: dict = p) -> str:
            v = p.get(key)
            return "" if v is None else f" ({v:.{digits}f})"

        rows.append([
            PAPER_METHOD_NAMES.get(m.method, m.method),
            f"{m.si90}{pp('si90', 0)}",
            _ci(m.crash_pct, m.crash_ci) + pp("crash"),
            _ci(m.near_miss_pct, m.near_miss_ci) + pp("near_miss"),
            _ci(m.goal_pct, m.goal_ci),
            _ci(m.ttg_s, m.ttg_ci) + pp("ttg"),
            _ci(m.exec_ms, m.exec_ci, 1) + pp("exec"),
            (_f(m.training_days, 3) if m.training_days is not None else "N/A") + pp("train_days"),
            f"{m.n_scenarios} / {m.n_episodes}",
        ])
    return _md_table(["method", "SI90", "crash %", "near-miss %", "goal %", "TTG s",
                      "exec ms", "training d", "scenarios / episodes"], rows)


def table_ii(report: MetricsReport) -> list[str]:
    """Table II for the methods that planned, ours beside the paper's."""
    rows = []
    names = ("PT", "NNET", "BNN", "PTN", "PTD", "OBF")
    for m in _order(report):
        if not any(math.isfinite(m.effort.get(n, math.nan)) for n in ("PT", "BNN")):
            continue
        p = PAPER_TABLE_II.get(m.method, {})
        cells = []
        for n in names:
            v = m.effort.get(n, math.nan)
            pv = p.get(n)
            cells.append(_f(v) + ("" if pv is None else f" ({pv:g})"))
        rows.append([PAPER_METHOD_NAMES.get(m.method, m.method), *cells])
    return _md_table(["method", "PT ms", "NNET ms", "BNN", "PTN", "PTD", "OBF"], rows)


def ablation_table(report: MetricsReport) -> list[str]:
    """HyPlan's variants (those present) in Table I / II columns, and each variant's crash
    rate and BNN against the full planner's, paired by scene (:func:`paired_difference`:
    the shared scenes' difficulty cancels, so the interval is the difference's own)."""
    by = {m.method: m for m in report.methods}
    full = report.outcomes_of("hyplan")
    rows = []
    for key, label in ABLATION_VARIANTS.items():
        m = by.get(key)
        if m is None:
            continue
        paired = ["", ""]
        if key != "hyplan" and full:
            mine = report.outcomes_of(key)
            d, ci, _ = paired_difference(mine, full, "crash")
            paired[0] = f"{d:+.2f} [{ci[0]:+.2f}, {ci[1]:+.2f}]"
            d, ci, _ = paired_difference(mine, full, "BNN")
            paired[1] = f"{d:+.1f} [{ci[0]:+.1f}, {ci[1]:+.1f}]"
        rows.append([label, _ci(m.crash_pct, m.crash_ci), _ci(m.near_miss_pct, m.near_miss_ci),
                     _ci(m.goal_pct, m.goal_ci), _f(m.ttg_s), _f(m.exec_ms, 1),
                     *(_f(m.effort.get(n, math.nan)) for n in ("PT", "BNN", "PTN", "PTD")),
                     *paired, str(m.n_episodes)])  # fmt: skip
    return _md_table(["variant", "crash %", "near-miss %", "goal %", "TTG s", "exec ms",
                      "PT ms", "BNN", "PTN", "PTD", "crash vs full (pp, paired)",
                      "BNN vs full (paired)", "episodes"], rows)


def _values(outcomes: Sequence[EpisodeOutcome], name: str) -> str:
    """The distinct values of setting ``name`` over ``outcomes``, in order ("-": none)."""
    seen = list(dict.fromkeys(o.settings.get(name, "") for o in outcomes))
    shown = [v for v in seen if v != ""]
    if not shown:
        return "-"
    return ", ".join(shown) + (", - (not recorded)" if "" in seen else "")


def _file_cell(outcomes: Sequence[EpisodeOutcome], role: str) -> str:
    pairs = list(dict.fromkeys((o.settings.get(role, ""), o.settings.get(f"{role}_sha256", ""))
                               for o in outcomes))  # fmt: skip
    cells = [f"{f} ({h})" if h else f for f, h in pairs if f]
    return ", ".join(cells) if cells else "-"


def settings_table(reports: Sequence[MetricsReport]) -> list[str]:
    """Every method's settings as its episodes recorded them (:data:`~.table.SETTING_NAMES`):
    K, depth, time budget, trial cap, action rule, the files it loaded with their sha256
    (first 12 hex digits), code version; several values when its episodes differ."""
    rows = []
    done: set[str] = set()
    for rep in reports:
        for m in _order(rep):
            if m.method in done:
                continue
            done.add(m.method)
            eps = rep.outcomes_of(m.method)
            rows.append([PAPER_METHOD_NAMES.get(m.method, m.method),
                         *(_values(eps, n) for n in ("K", "depth", "time_budget_s",
                                                      "max_trials", "action")),
                         *(_file_cell(eps, r) for r in ("checkpoint", "calibration",
                                                        "predictor")),
                         _values(eps, "code_version"), str(len(eps))])  # fmt: skip
    return _md_table(["method", "K", "depth", "budget s", "trial cap", "action",
                      "checkpoint (sha256)", "calibration (sha256)", "predictor (sha256)",
                      "code", "episodes"], rows)


def claims_table(checks: Sequence[ClaimCheck]) -> list[str]:
    rows = []
    for c in checks:
        best = c.claim.best
        others = {k: v for k, v in c.ours.items() if k != best}
        if c.holds is None:
            ours = "not measured"
        else:
            runner = (max if c.claim.higher else min)(others, key=others.get)
            ours = (f"{PAPER_METHOD_NAMES.get(best, best)} {c.ours[best]:.2f} vs "
                    f"{PAPER_METHOD_NAMES.get(runner, runner)} {others[runner]:.2f}")
        verdict = {None: "-", True: "holds", False: "does not hold"}[c.holds]
        if c.holds is False and others and c.ours[best] == (
                max if c.claim.higher else min)(others.values()):
            verdict = "does not hold (tie)"
        rows.append([c.claim.text, "yes" if c.holds_in_paper else "no", ours, verdict])
    return _md_table(["the paper's ordering", "in the paper's table", "ours (best vs next)",
                      "here"], rows)


def draw_pt_vs_bnn(report: MetricsReport, size: tuple[int, int] = (640, 420)) -> np.ndarray:
    """Planning time against belief nodes: per scenario (small) and mean (large) per
    planner; log-log axes."""
    w, h = size
    left, right, top, bottom = 70, 170, 20, 50
    img = np.full((h, w, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    planners = [m for m in _order(report)
                if math.isfinite(m.effort.get("PT", math.nan))
                and math.isfinite(m.effort.get("BNN", math.nan))]  # fmt: skip
    pts = [(r.effort.get("BNN", math.nan), r.effort.get("PT", math.nan))
           for r in report.scenarios if any(r.method == m.method for m in planners)]
    pts += [(m.effort["BNN"], m.effort["PT"]) for m in planners]
    pts = [(b, t) for b, t in pts if b > 0 and t > 0 and math.isfinite(b) and math.isfinite(t)]
    if not pts:
        cv2.putText(img, "no planner in the runs", (left, h // 2), font, 0.5, (0, 0, 0), 1)
        return img
    bx = np.log10([b for b, _ in pts])
    ty = np.log10([t for _, t in pts])
    x0, x1 = math.floor(bx.min()), math.ceil(bx.max() + 1e-9)
    y0, y1 = math.floor(ty.min()), math.ceil(ty.max() + 1e-9)
    x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)

    def xy(b: float, t: float) -> tuple[int, int]:
        px = left + (math.log10(b) - x0) / (x1 - x0) * (w - left - right)
        py = h - bottom - (math.log10(t) - y0) / (y1 - y0) * (h - top - bottom)
        return round(px), round(py)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for e in range(x0, x1 + 1):
        px, _ = xy(10.0**e, 10.0**y0)
        cv2.putText(img, f"1e{e}", (px - 12, h - bottom + 16), font, 0.4, (0, 0, 0), 1)
    for e in range(y0, y1 + 1):
        _, py = xy(10.0**x0, 10.0**e)
        cv2.putText(img, f"1e{e}", (left - 40, py + 4), font, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "BNN (belief nodes per decision)", (left + 60, h - 12), font, 0.45,
                (0, 0, 0), 1)
    cv2.putText(img, "PT ms", (8, top + 12), font, 0.45, (0, 0, 0), 1)
    for k, m in enumerate(planners):
        colour = _PALETTE[k % len(_PALETTE)]
        for r in report.scenarios:
            b, t = r.effort.get("BNN", math.nan), r.effort.get("PT", math.nan)
            if r.method == m.method and b > 0 and t > 0:
                cv2.circle(img, xy(b, t), 3, colour, -1)
        cv2.circle(img, xy(m.effort["BNN"], m.effort["PT"]), 8, colour, 2)
        y = top + 14 + 18 * k
        cv2.circle(img, (w - right + 20, y - 4), 5, colour, -1)
        cv2.putText(img, PAPER_METHOD_NAMES.get(m.method, m.method), (w - right + 32, y),
                    font, 0.4, (0, 0, 0), 1)
    return img


def write_benchmark_report(
    report: MetricsReport,
    out_dir: str | os.PathLike[str],
    *,
    commands: Sequence[str] = (),
    settings: dict[str, Any] | None = None,
    reliability_png: str | os.PathLike[str] | None = None,
    discussion: str | None = None,
    ablation: MetricsReport | None = None,
) -> Path:
    """Write ``README.md`` and the figures into ``out_dir``; returns the README's path.

    ``ablation``: HyPlan's variants compared on their own common scenes (default: the
    variants found in ``report``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report.plot(out / "rates.png")
    cv2.imwrite(str(out / "pt_vs_bnn.png"), draw_pt_vs_bnn(report))
    figures = ["![crash and near-miss per scenario](rates.png)",
               "![planning time against belief nodes](pt_vs_bnn.png)"]
    if reliability_png is not None and Path(reliability_png).is_file():
        shutil.copyfile(reliability_png, out / "reliability.png")
        figures.append("![calibration reliability diagram](reliability.png)")
    main = [m.method for m in report.methods if m.method not in ABLATION_VARIANTS
            or m.method == "hyplan"]
    lines = ["# Benchmark report", ""]
    lines += [f"> **Warning: {w}**" for w in report.warnings]
    lines += ["Made from the per-episode table `episodes.csv.gz` alone (one row per episode, "
              "with the settings that made it), which `hyplan report RUN_DIR` writes from the "
              "MCAP files of the runs; `hyplan report episodes.csv.gz --out DIR` makes this "
              "report again. Rates: mean over scenarios (each weighs the same) with 95 % "
              "intervals (per-scenario Wilson intervals combined); the paper's values in "
              "parentheses. Absolute times are this machine's, not the paper's DGX-2.", ""]
    abl = ablation if ablation is not None else report
    if settings:
        lines += ["## Settings", ""]
        lines += [f"- {k}: {v}" for k, v in settings.items()]
        lines.append("")
    lines += ["### Each method's settings, as its episodes recorded them", "",
              "K: scenarios; depth: the tree's depth cap; budget: the time budget per "
              "decision (10 s in the trial-capped runs: the cap binds); trial cap: "
              "trials per decision; action: how the action is chosen; files with the "
              "first 12 hex digits of their sha256; \"-\": not a setting of the method, "
              "or not recorded by the run.", "",
              *settings_table([report, abl]), ""]
    if commands:
        lines += ["## Commands", "", "```", *commands, "```", ""]
    lines += ["## Table I: safety and efficiency", "", *table_i(report, main), "",
              "## Table II: planning effort", "", *table_ii(report), ""]
    if any(m.method in ABLATION_VARIANTS and m.method != "hyplan" for m in abl.methods):
        lines += ["## HyPlan's ablation", "", *[f"> **Warning: {w}**" for w in abl.warnings],
                  *ablation_table(abl), ""]
    lines += ["## The paper's orderings, here", "", *claims_table(check_claims(report)), ""]
    if discussion:
        lines += [discussion.rstrip(), ""]
    lines += ["## Figures", "", *figures, ""]
    title, head, rows = report._tables()[2]
    lines += [f"## {title}", "", *_md_table(head, rows), ""]
    if report.problems:
        lines += [f"## Files not counted ({len(report.problems)})", ""]
        lines += [f"- {p.file}: {p.kind}: {p.reason}" for p in report.problems]
    path = out / "README.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path
