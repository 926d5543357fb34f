"""Side-by-side table of the IS-DESPOTp runs of issue 9 (one planner-model change each).

Reads the ``metrics.json`` that ``hyplan metrics`` wrote for every run folder and prints a
markdown table per scenario (crash, near-miss and goal % with 95 % Wilson intervals) and
the planning effort (Table II) of each run. Usage::

    python docs/results/simulator-fidelity/compare_isdespotp.py after crossing no-trigger before

(names are the sub-folders ``isdespotp-<name>`` next to this file).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).parent


def _load(name: str) -> dict:
    return json.loads((HERE / f"isdespotp-{name}" / "metrics.json").read_text())


def _cell(row: dict, key: str) -> str:
    lo, hi = row[f"{key}_ci"]
    return f"{row[f'{key}_pct']:.1f} [{lo:.1f}, {hi:.1f}]"


def main(names: list[str]) -> None:
    runs = {n: _load(n) for n in names}
    for key, title in (("crash", "crash %"), ("near_miss", "near-miss %"), ("goal", "goal %")):
        print(f"\n#### {title} per scenario (95 % Wilson)\n")
        print("| scenario | " + " | ".join(names) + " |")
        print("|---|" + "---|" * len(names))
        fams = [r["scenario"] for r in runs[names[0]]["scenarios"]]
        for fam in fams:
            cells = []
            for n in names:
                row = next(r for r in runs[n]["scenarios"] if r["scenario"] == fam)
                cells.append(_cell(row, key))
            print(f"| {fam} | " + " | ".join(cells) + " |")
        means = []
        for n in names:
            m = runs[n]["methods"][0]
            means.append(f"{m[f'{key}_pct']:.2f}")
        print("| mean | " + " | ".join(means) + " |")
    print("\n#### Table I and II (mean over scenarios)\n")
    print("| run | episodes | SI90 | TTG s | exec ms | PT ms | BNN | PTN | PTD | OBF |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in names:
        m = runs[n]["methods"][0]
        e = m.get("effort") or {}

        def f(k: str, e: dict = e) -> str:
            v = e.get(k)
            return "-" if v is None else f"{v:.2f}"

        ttg = "-" if m["ttg_s"] is None else f"{m['ttg_s']:.2f}"
        print(
            f"| {n} | {m['n_episodes']} | {m['si90']} | {ttg} | {m['exec_ms']:.1f} | "
            f"{f('PT')} | {f('BNN')} | {f('PTN')} | {f('PTD')} | {f('OBF')} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:] or ["after", "crossing", "no-trigger", "before"])
