"""Speed benchmarks behind ``hyplan bench GROUP``, every ratio measured in one run.

One module per subject, each returning ``{figure: value}`` and printing nothing:

* :mod:`hyplan.bench.simulation`: the simulator and the env, perception, rendering, and
  IS-DESPOTp's planning effort (``env``, ``perception``, ``render``, ``planner``);
* :mod:`hyplan.bench.recording`: what MCAP recording costs (``recording``);
* :mod:`hyplan.bench.learning`: the critic's network calls and training throughput
  (``nn``, ``train``);
* :mod:`hyplan.bench.decisions`: HyPlan against IS-DESPOTp per decision, by component
  (``hyplan``).

:func:`run` runs the groups asked for; :data:`TARGETS` holds the figures' targets. The
modules are imported only when their group runs (``nn`` and ``train`` import torch).
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["GROUPS", "TARGETS", "run"]

GROUPS: tuple[str, ...] = ("env", "recording", "perception", "nn", "train", "hyplan",
                           "render", "planner")
"""The groups of ``hyplan bench``, in the order ``all`` runs them."""

TARGETS: dict[str, tuple[str, float]] = {
    "sim_1_scene_numba_steps_per_s": (">=", 5000.0),
    "sim_64_scenes_numba_scene_steps_per_s": (">=", 20000.0),
    "intention_image_ms": ("<=", 0.3),
    "pt_ms_p50": ("<=", 50.0),
    "paper_tree_pt_ms_p50": ("<=", 50.0),  # searches stopped at the paper's 543 nodes
    "astar_replan_ms_p50": ("<=", 30.0),
    "belief_ms_p50": ("<=", 1.0),
    "isdespotp_recording_overhead_pct": ("<=", 5.0),
    "median_ms": ("<=", 5.0),  # NN evaluation of 16 belief nodes x 10 dropout passes
    "nn_ms_per_node": ("<=", 0.1),  # issue 24: the critic call's cost per node, 1 thread
    "nn_fixed_ms_per_call": ("<=", 0.3),  # and per call
    "perceive_total_ms_mean": ("<=", 1.0),  # training's 2,000 decisions/s on 2 cores
    "hyplan_decision_ms_p50": ("<=", 30.0),  # issue 11: HyPlan's decision time
    "ratio_p50": ("<=", 0.5),  # HyPlan / IS-DESPOTp (the paper's ratio is 0.64)
    "hyplan_settled_decision_ms_p50": ("<=", 30.0),  # the settled-stop option
    "hyplan_settled_ratio_p50": ("<=", 0.5),
    "hyplan_minmax_decision_ms_p50": ("<=", 30.0),  # the reference's confidence mapping
    "hyplan_minmax_ratio_p50": ("<=", 0.5),
    "hyplan_render_ms_per_node": ("<=", 0.05),
    # issue 10: training throughput (both cores)
    "navppo_2proc_b16_decisions_per_s": (">=", 2000.0),
    "navppo_2proc_b32_decisions_per_s": (">=", 2000.0),
    "navppo_update_decisions_per_s": (">=", 20000.0),
    "hyplan_2proc_decisions_per_s": (">=", 100.0),
    "hyplan_2proc_trials2_b32_decisions_per_s": (">=", 100.0),  # lockstep, 2 trials
}
"""Each figure's target: (">=" or "<=", value)."""


def run(what: str, seconds: float = 1.0,
        agents: Sequence[str] | None = None) -> dict[str, dict[str, float]]:
    """The figures of group ``what`` (or of every group for ``"all"``), by group.

    ``seconds``: time per measurement of the ``env`` and ``render`` groups; ``agents``: the
    agents ``hyplan`` times (the first is the ratios' reference; default its own set).
    """
    if what != "all" and what not in GROUPS:
        raise ValueError(f"unknown bench group {what!r}; allowed: {', '.join(GROUPS)}, all")
    groups = GROUPS if what == "all" else (what,)
    results: dict[str, dict[str, float]] = {}
    for group in groups:
        results[group] = _run_group(group, seconds, agents)
    return results


def _run_group(group: str, seconds: float,
               agents: Sequence[str] | None) -> dict[str, float]:
    if group == "env":
        from hyplan.bench.simulation import bench_env

        return bench_env(seconds)
    if group == "recording":
        from hyplan.bench.recording import bench_recording, bench_recording_overhead

        return {
            "step_with_image_and_tree_us": bench_recording(200),
            "step_plain_us": bench_recording(200, image=False, planner=False),
            **bench_recording_overhead(
                "isdespotp", ["S1/test/0400", "S3/test/0400", "S9/test/0300"]),
            **bench_recording_overhead(
                "reactive", [f"S3/test/{i:04d}" for i in range(0, 1288, 64)]),
        }
    if group == "perception":
        from hyplan.bench.simulation import bench_perception

        return bench_perception()
    if group == "nn":
        from hyplan.bench.learning import bench_nn

        return bench_nn()
    if group == "train":
        from hyplan.bench.learning import bench_train

        return bench_train()
    if group == "hyplan":
        from hyplan.bench.decisions import bench_hyplan

        return bench_hyplan(agents=tuple(agents)) if agents else bench_hyplan()
    if group == "render":
        from hyplan.bench.simulation import bench_render

        return bench_render(seconds)
    from hyplan.bench.simulation import bench_paper_trees, bench_planner

    return {**bench_planner(), **bench_paper_trees()}
