"""The ``hyplan`` command: scenes, simulate, evaluate, metrics, view, bench, demo.

Each subcommand parses its arguments here and calls library functions that return results;
only this module prints (STYLE.md: algorithms never print).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, dynamic_ncols=True)


# -- scenes ------------------------------------------------------------------------------
def cmd_scenes(args: argparse.Namespace) -> int:
    from envs import FAMILIES, SPLITS, get_family, layout
    from envs.scenarios import GRIDS

    names = [args.scenario] if args.scenario else list(FAMILIES)
    fams = [get_family(n) for n in names]
    head = ["id", "route m", "pedestrian (along, lat)", "parked", *SPLITS, "description"]
    rows = []
    for f in fams:
        parked = ", ".join(f"({a:g}, {lat:g})" for a, lat in f.parked) or "-"
        rows.append([
            f.name + ("" if f.in_benchmark else "*"), f"{f.route_length_m:.1f}",
            f"({f.ped_along_m:.1f}, {f.ped_lateral_m:g})", parked,
            *(str(f.split_size(s)) for s in SPLITS), f.description,
        ])  # fmt: skip
    widths = [max(len(str(c)) for c in col) for col in zip(head, *rows, strict=True)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)))
    for r in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)))
    bench = [f for f in FAMILIES.values() if f.in_benchmark]
    totals = {s: sum(f.split_size(s) for f in bench) for s in SPLITS}
    n = sum(totals.values())
    print(f"\nbenchmark (9 families): {n} scenes; " + ", ".join(
        f"{s} {totals[s]} ({100 * totals[s] / n:.1f} %)" for s in SPLITS))  # fmt: skip
    print("* variant, not counted in the benchmark")
    for s in SPLITS:
        g = GRIDS[s]
        print(
            f"{s:12s} speeds {g.speeds_mps[0]:.2f}-{g.speeds_mps[-1]:.2f} m/s "
            f"({len(g.speeds_mps)}) x crossing distances {g.distances_m[0]:.2f}-"
            f"{g.distances_m[-1]:.2f} m ({len(g.distances_m)})"
        )
    if args.scenario:
        lay = layout(args.scenario)
        print(f"\nlayout {args.scenario}: goal {lay.goal.round(2).tolist()}")
        for name, rect in zip(lay.names, lay.rects, strict=True):
            print(f"  {name:10s} centre ({rect[0]:.2f}, {rect[1]:.2f}) yaw {rect[2]:.2f} "
                  f"size {rect[3]:.2f} x {rect[4]:.2f} m")  # fmt: skip
    return 0


# -- simulate / evaluate -----------------------------------------------------------------
def _select_scenes(args: argparse.Namespace) -> list:
    from envs import BENCHMARK_FAMILIES, parse_scene_id, scenes

    if getattr(args, "scene", None):
        return [parse_scene_id(s) for s in args.scene]
    fams = args.scenario if args.scenario else list(BENCHMARK_FAMILIES)
    return scenes(fams, args.split, args.limit)


def _print_table(results: list) -> None:
    from hyplan.rollout import EpisodeResult

    by: dict[str, list[EpisodeResult]] = {}
    for r in results:
        by.setdefault(r.family, []).append(r)
    head = ["scenario", "episodes", "crash %", "near-miss %", "goal %", "TTG s", "exec ms"]
    rows = []
    for fam, eps in by.items():
        ttg = [e.ttg_s for e in eps if e.ttg_s is not None]
        rows.append([
            fam, str(len(eps)), f"{100 * np.mean([e.crash for e in eps]):.1f}",
            f"{100 * np.mean([e.near_miss for e in eps]):.1f}",
            f"{100 * np.mean([e.goal for e in eps]):.1f}",
            f"{np.mean(ttg):.2f}" if ttg else "-", f"{np.mean([e.exec_ms for e in eps]):.2f}",
        ])  # fmt: skip
    effort_names = [n for n in ("PT", "NNET", "BNN", "PTN", "PTD", "OBF")
                    if any(n in e.effort for e in results)]  # fmt: skip
    if effort_names:  # planning effort (Table II): mean over episodes of per-episode means
        head += [f"{n} ms" if n in ("PT", "NNET") else n for n in effort_names]
        for row, eps in zip(rows, by.values(), strict=True):
            for n in effort_names:
                vals = [e.effort[n] for e in eps if n in e.effort]
                row.append(f"{np.mean(vals):.2f}" if vals else "-")
    if len(rows) > 1:  # mean over scenarios, each weighing the same (REFERENCE.md 1)
        cols = np.array([[float(c) if c != "-" else np.nan for c in r[2:]] for r in rows])
        rows.append(["mean", str(len(results)), *(f"{v:.2f}" for v in np.nanmean(cols, 0))])
    widths = [max(len(c) for c in col) for col in zip(head, *rows, strict=True)]
    print("  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True)))
    for r in rows:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))


def cmd_simulate(args: argparse.Namespace) -> int:
    from envs import Simulator
    from hyplan.rollout import default_run_dir, make_agent, run_scenes

    sim = Simulator()
    agent = make_agent(args.agent, sim)
    chosen = _select_scenes(args)
    run_dir = None if args.no_record else Path(args.out or default_run_dir(args.agent))
    bar = _progress(len(chosen), args.agent)
    t0 = time.perf_counter()
    results = run_scenes(
        chosen, agent, sim, run_dir, args.seed, args.split, progress=lambda r: bar.update(1)
    )
    bar.close()
    wall = time.perf_counter() - t0
    _print_table(results)
    print(f"\n{len(results)} episodes in {wall:.1f} s", end="")
    if run_dir is not None:
        print(f"; recorded to {run_dir}\n  metrics: hyplan metrics {run_dir}\n"
              f"  replay:  hyplan view {run_dir}")  # fmt: skip
    else:
        print()
    if args.json:
        Path(args.json).write_text(json.dumps([r.__dict__ for r in results], indent=1))
    return 0


# -- metrics / view ----------------------------------------------------------------------
def cmd_metrics(args: argparse.Namespace) -> int:
    from hyplan.metrics import metrics_from_run
    from hyplan.recording import parse_episode_filename

    scenes = None
    if args.same_scenes and len(args.run_dir) > 1:
        # Compare on the scenes every run has (e.g. a full run against a subsample); the
        # file names say which scene each file holds.
        per_run = []
        for d in args.run_dir:
            ids = set()
            for f in Path(d).glob("*.mcap"):
                try:
                    ids.add(parse_episode_filename(f.name)[1])
                except ValueError:
                    continue  # reported by the reader as a problem
            per_run.append(ids)
        scenes = set.intersection(*per_run)
    report = metrics_from_run(args.run_dir, scenes=scenes)
    print(report.to_terminal())
    if report.problems:
        print(f"\n{len(report.problems)} file(s) skipped:", file=sys.stderr)
        for p in report.problems:
            print(f"  {p.file}: {p.kind}: {p.reason}", file=sys.stderr)
    out = Path(args.out or args.run_dir[0])
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.md").write_text(report.to_markdown())
    report.to_csv(out / "metrics.csv")
    report.to_json(out / "metrics.json")
    report.plot(out / "metrics.png")
    print(f"\nwritten: {out}/metrics.md, metrics.csv, metrics.json, metrics.png")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    import viewer  # lazy: the viewer is only needed here (DESIGN.md, one-way arrows)

    viewer.main(args.path, host=args.host, port=args.port)
    return 0


# -- bench -------------------------------------------------------------------------------
def _time_per_call(fn, min_s: float = 1.0) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_s:
        fn()
        n += 1
    return (time.perf_counter() - t0) / n


def bench_env(min_s: float = 1.0) -> dict[str, float]:
    """Env throughput and render time, all measured in this one run."""
    import torch

    from envs import CTS2Env, IntentionRenderer, Simulator, parse_scene_id, scenes

    sim = Simulator()
    one = sim.reset([parse_scene_id("S3/test/0412")])
    a1, s1 = np.array([1]), np.array([0.0])
    out: dict[str, float] = {}
    for backend in ("numba", "numpy"):
        t = _time_per_call(lambda b=backend: sim.step(one, a1, s1, backend=b), min_s)
        out[f"sim_1_scene_{backend}_steps_per_s"] = 1.0 / t
    many = sim.reset(scenes(split="test", limit=8)[:64])
    a64, s64 = np.ones(64, np.int64), np.zeros(64)
    for backend in ("numba", "numpy"):
        t = _time_per_call(lambda b=backend: sim.step(many, a64, s64, backend=b), min_s)
        out[f"sim_64_scenes_{backend}_scene_steps_per_s"] = 64.0 / t
    parts = one.particles(1500)
    a1500, s1500 = np.ones(1500, np.int64), np.zeros(1500)
    out["sim_1500_particles_ms"] = 1e3 * _time_per_call(
        lambda: sim.step(parts, a1500, s1500, validate=False), min_s
    )
    env = CTS2Env(split="test", families="S3")
    td = env.reset()
    td.set("acc", torch.tensor(1))
    td.set("steer", torch.zeros(1))

    def env_step() -> None:
        nonlocal td
        nxt = env.step(td)["next"]
        if nxt["done"].item():
            nxt = env.reset()
        td = nxt.set("acc", torch.tensor(1)).set("steer", torch.zeros(1))

    out["torchrl_env_1_scene_steps_per_s"] = 1.0 / _time_per_call(env_step, min_s)
    r = IntentionRenderer()
    ego = np.array([50.0, 0.0, 0.0])
    boxes = np.array([[60.0, -3.0, 0.0, 0.6, 0.6]])
    paths = np.stack([np.full(20, 60.0), np.linspace(-3, 3, 20)], 1)[None]
    past = np.stack([np.linspace(40, 50, 8), np.zeros(8)], 1)
    plan = np.stack([np.linspace(50, 80, 60), np.zeros(60)], 1)
    out["intention_image_ms"] = 1e3 * _time_per_call(
        lambda: r.render("S3", ego, exo_boxes=boxes, exo_paths=paths, ego_past=past,
                         ego_plan=plan), min_s,
    )  # fmt: skip
    out["numba_speedup_1_scene"] = (
        out["sim_1_scene_numba_steps_per_s"] / out["sim_1_scene_numpy_steps_per_s"]
    )
    return out


def bench_recording_overhead(agent: str, scene_ids: list[str]) -> dict[str, float]:
    """Wall time of the same episodes with and without MCAP recording, in one run."""
    import tempfile

    from envs import Simulator, parse_scene_id
    from hyplan.rollout import make_agent, run_scenes

    sim = Simulator()
    chosen = [parse_scene_id(s) for s in scene_ids]
    run_scenes(chosen[:1], make_agent(agent, sim), sim)  # warm up (compilation, caches)
    t0 = time.perf_counter()
    run_scenes(chosen, make_agent(agent, sim), sim)
    plain = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_scenes(chosen, make_agent(agent, sim), sim, Path(tmp) / "run")
        recorded = time.perf_counter() - t0
    return {
        f"{agent}_eval_s_without_recording": plain,
        f"{agent}_eval_s_with_recording": recorded,
        f"{agent}_recording_overhead_pct": 100.0 * (recorded - plain) / plain,
    }


def cmd_bench(args: argparse.Namespace) -> int:
    targets = {
        "sim_1_scene_numba_steps_per_s": (">=", 5000.0),
        "sim_64_scenes_numba_scene_steps_per_s": (">=", 20000.0),
        "intention_image_ms": ("<=", 0.3),
        "pt_ms_p50": ("<=", 50.0),
        "paper_tree_pt_ms_p50": ("<=", 50.0),  # searches stopped at the paper's 543 nodes
        "astar_replan_ms_p50": ("<=", 30.0),
        "belief_ms_p50": ("<=", 1.0),
        "isdespotp_recording_overhead_pct": ("<=", 5.0),
        "median_ms": ("<=", 5.0),  # NN evaluation of 16 belief nodes x 10 dropout passes
    }
    results: dict[str, dict[str, float]] = {}
    if args.what in ("env", "all"):
        results["env"] = bench_env(args.seconds)
    if args.what in ("recording", "all"):
        from hyplan.recording import bench_recording

        results["recording"] = {
            "step_with_image_and_tree_us": bench_recording(200),
            "step_plain_us": bench_recording(200, image=False, planner=False),
            **bench_recording_overhead(
                "isdespotp", ["S1/test/0400", "S3/test/0400", "S9/test/0300"]
            ),
            **bench_recording_overhead(
                "reactive", [f"S3/test/{i:04d}" for i in range(0, 1288, 64)]
            ),
        }
    if args.what in ("nn", "all"):
        from hyplan.train import bench_nn

        results["nn"] = bench_nn()
    if args.what in ("train", "all"):
        from hyplan.train import bench_train

        results["train"] = bench_train()
    if args.what in ("planner", "all"):
        try:
            from planners.bench import bench_paper_trees, bench_planner
        except ImportError as e:
            print(f"planner benchmark unavailable: {e}", file=sys.stderr)
        else:
            results["planner"] = {**bench_planner(), **bench_paper_trees()}
    for group, vals in results.items():
        print(f"[{group}]")
        for k, v in vals.items():
            tgt = targets.get(k)
            mark = ""
            if tgt is not None:
                ok = v >= tgt[1] if tgt[0] == ">=" else v <= tgt[1]
                mark = f"   target {tgt[0]} {tgt[1]:g}: {'ok' if ok else 'MISSED'}"
            print(f"  {k:45s} {v:12.3f}{mark}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


# -- demo --------------------------------------------------------------------------------
def cmd_demo(args: argparse.Namespace) -> int:
    from envs import BENCHMARK_FAMILIES, Simulator, scenes
    from hyplan.metrics import metrics_from_run
    from hyplan.rollout import all_agents, default_run_dir, make_agent, run_scenes

    AGENTS = all_agents()
    sim = Simulator()
    run_dir = Path(args.out or default_run_dir("demo"))
    chosen = scenes(list(BENCHMARK_FAMILIES), "test", args.limit)
    methods = [m for m in args.agents.split(",") if m]
    for m in methods:
        if m not in AGENTS:
            raise SystemExit(f"unknown agent {m!r}; allowed: {', '.join(AGENTS)}")
    for m in methods:
        bar = _progress(len(chosen), m)
        run_scenes(chosen, make_agent(m, sim), sim, run_dir, args.seed, "test",
                   progress=lambda r, b=bar: b.update(1))  # fmt: skip
        bar.close()
    report = metrics_from_run(run_dir)
    print(report.to_terminal())
    (run_dir / "metrics.md").write_text(report.to_markdown())
    print(f"\nrecorded {len(chosen) * len(methods)} episodes to {run_dir}")
    print(f"replay in a browser:  hyplan view {run_dir}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyplan",
        description="HyPlan: learning-assisted POMDP planning on the rebuilt CARLA-CTS2 benchmark.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scenes", help="list scenario families and scene counts per split")
    s.add_argument("--scenario", help="describe one family (e.g. S3)")
    s.set_defaults(fn=cmd_scenes)

    for name, helptext in (
        ("simulate", "run a reference agent (reactive, oracle) on benchmark scenes"),
        ("evaluate", "run any registered agent on benchmark scenes and record them"),
    ):
        s = sub.add_parser(name, help=helptext)
        s.add_argument(
            "--agent", default="reactive",
            help="reactive | oracle | isdespotp | hyplan | navppo | nava2c",
        )
        s.add_argument("--scenario", action="append", help="family, repeatable (default all 9)")
        s.add_argument("--scene", action="append", help="scene id such as S3/test/0412")
        s.add_argument("--split", default="test", choices=["train", "calibration", "test"])
        s.add_argument("--limit", type=int, help="at most N scenes per family, spread evenly")
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--out", help="run folder (default: a new folder under runs/)")
        s.add_argument("--no-record", action="store_true", help="do not write MCAP files")
        s.add_argument("--json", help="also write per-episode results to this JSON file")
        s.set_defaults(fn=cmd_simulate)

    s = sub.add_parser("metrics", help="Tables I and II from the MCAP files of runs")
    s.add_argument("run_dir", nargs="+", help="one or more run folders (one report)")
    s.add_argument("--same-scenes", action="store_true",
                   help="with several runs: only the scenes that every run has")  # fmt: skip
    s.add_argument("--out", help="folder for metrics.md/csv/json/png (default: the run)")
    s.set_defaults(fn=cmd_metrics)

    s = sub.add_parser("view", help="replay a run or an episode file in the browser")
    s.add_argument("path")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8080)
    s.set_defaults(fn=cmd_view)

    s = sub.add_parser("bench", help="speed benchmarks (ratios measured in one run)")
    s.add_argument(
        "what", choices=["env", "recording", "planner", "nn", "train", "all"], nargs="?",
        default="env",
    )
    s.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    s.add_argument("--json", help="also write the figures to this JSON file")
    s.set_defaults(fn=cmd_bench)

    # `hyplan train` parses its own arguments (hyplan.train) so that the other commands do
    # not import torch; this entry only lists it in the help.
    s = sub.add_parser("train", help="train HyPlan, NavPPO or NavA2C (hyplan train --help)",
                       add_help=False)  # fmt: skip
    s.add_argument("rest", nargs=argparse.REMAINDER)
    s.set_defaults(fn=None)

    s = sub.add_parser("demo", help="the main job: run agents on test scenes, record, report")
    s.add_argument(
        "--agents", default="hyplan,isdespotp,navppo,nava2c,reactive,oracle",
        help="comma-separated agent names (the learned ones use the shipped checkpoints)",
    )
    s.add_argument("--limit", type=int, default=2, help="test scenes per scenario")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", help="run folder (default: a new folder under runs/)")
    s.set_defaults(fn=cmd_demo)
    return p


def _train_main(argv: list[str]) -> int:
    from hyplan.train import add_train_arguments, cmd_train

    p = argparse.ArgumentParser(prog="hyplan train", description="Train a method (Alg. 3).")
    add_train_arguments(p)
    return int(cmd_train(p.parse_args(argv)) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "train":
        return _train_main(argv[1:])
    args = build_parser().parse_args(argv)
    from envs import InvalidActionError, UnknownSceneError

    try:
        return int(args.fn(args) or 0)
    except (UnknownSceneError, InvalidActionError, FileNotFoundError) as e:
        print(f"hyplan {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
