"""The metrics report and how it is shown: terminal and Markdown tables, CSV, JSON, PNG.

:class:`MetricsReport` holds Tables I and II per method, the per-scenario rows and the
files not counted; warnings (an incomplete run) come first in every format. The bar
chart is drawn with cv2, so the report needs no matplotlib.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from hyplan.metrics.aggregate import (
    _RATES,
    EFFORT_NAMES,
    EpisodeOutcome,
    Interval,
    MethodMetrics,
    ScenarioMetrics,
    _natural_key,
    effort_unit,
)
from hyplan.recording.reader import Problem

if TYPE_CHECKING:
    from hyplan.metrics.table import EpisodeTable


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
    outcomes: list[EpisodeOutcome] = field(default_factory=list)  # the counted episodes
    table: EpisodeTable | None = field(default=None, repr=False)  # the rows it was made from

    def outcomes_of(self, method: str) -> list[EpisodeOutcome]:
        """The counted episodes of ``method`` (for paired comparisons)."""
        return [o for o in self.outcomes if o.method == method]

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
        """Bar chart of crash and near-miss % per scenario and method with their 95 %
        Wilson intervals as whiskers (drawn with cv2)."""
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
        vmax = max([getattr(r, attr) for r in report.scenarios]
                   + [min(float(getattr(r, attr.replace("_pct", "_ci"))[1]), 100.0)
                      for r in report.scenarios
                      if math.isfinite(getattr(r, attr.replace("_pct", "_ci"))[1])] + [1.0])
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
                lo, hi = getattr(r, attr.replace("_pct", "_ci"))  # 95 % Wilson interval
                if math.isfinite(lo) and math.isfinite(hi):
                    ylo = round(y1 - panel_h * min(float(lo), vmax) / vmax)
                    yhi = round(y1 - panel_h * min(float(hi), vmax) / vmax)
                    xc = gx + 14 * k + 5
                    cv2.line(img, (xc, ylo), (xc, yhi), (0, 0, 0), 1)
                    cv2.line(img, (xc - 3, yhi), (xc + 3, yhi), (0, 0, 0), 1)
                    cv2.line(img, (xc - 3, ylo), (xc + 3, ylo), (0, 0, 0), 1)
            cv2.putText(img, scen, (gx, y1 + 16), font, 0.4, (0, 0, 0), 1)
        cv2.putText(img, "scenario", (left + (width - left - right) // 2 - 30, y1 + 34), font,
                    0.45, (0, 0, 0), 1)
    for k, method in enumerate(methods):  # legend
        y = top + 10 + 18 * k
        cv2.rectangle(img, (width - right + 15, y - 9), (width - right + 27, y + 1),
                      _PALETTE[k % len(_PALETTE)], -1)
        cv2.putText(img, method, (width - right + 33, y), font, 0.4, (0, 0, 0), 1)
    return img


__all__ = ["MetricsReport"]
