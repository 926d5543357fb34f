"""Crash, near-miss and goal rates of one method at several trial caps on the same scenes.

    .venv/bin/python docs/results/hyplan-trials-and-safety/summarise.py \
        3=runs/hyplan-no-pruning-limit20-trials3 10=runs/...trials10 30=runs/...trials30

Each ``CAP=RUN`` is a run folder of the same method and scenes; the first cap is the
reference of the paired differences (per scenario, then over scenarios, a paired bootstrap
of the shared scenes: ``hyplan.metrics.paired_difference``).
"""

from __future__ import annotations

import sys

from hyplan.metrics import metrics_from_run, paired_difference
from hyplan.metrics.table import table_from_runs


def main(args: list[str]) -> None:
    runs = [a.split("=", 1) for a in args]
    outcomes = {cap: table_from_runs(run).outcomes for cap, run in runs}
    ref = runs[0][0]
    print("| trials | episodes | crash % [95 %] | near-miss % | goal % | BNN | crash vs "
          f"{ref} trials (pp, paired) | crash + near miss vs {ref} (pp, paired) |")
    print("|---|---|---|---|---|---|---|---|")
    for cap, run in runs:
        (m,) = metrics_from_run(run).methods
        d, (lo, hi), _ = paired_difference(outcomes[cap], outcomes[ref], "crash")
        # "fail" (crash or near miss) comes back as a fraction, the rates in points
        f, (flo, fhi), _ = (100 * v if not isinstance(v, tuple) else tuple(100 * x for x in v)
                            for v in paired_difference(outcomes[cap], outcomes[ref], "fail"))
        print(f"| {cap} | {m.n_episodes} | {m.crash_pct:.2f} [{m.crash_ci[0]:.1f}, "
              f"{m.crash_ci[1]:.1f}] | {m.near_miss_pct:.2f} | {m.goal_pct:.2f} | "
              f"{m.effort['BNN']:.0f} | {d:+.2f} [{lo:+.1f}, {hi:+.1f}] | "
              f"{f:+.2f} [{flo:+.1f}, {fhi:+.1f}] |")


if __name__ == "__main__":
    main(sys.argv[1:])
