"""The ``hyplan`` command: scenes, simulate, evaluate, metrics, view, bench, demo.

Each subcommand parses its arguments here and calls library functions that return results;
only this module prints (STYLE.md: algorithms never print). A bad input ends in one line,
``hyplan CMD: error: ...`` on stderr, and a non-zero exit (2 for a bad argument, 1 when
the input holds nothing to work on); no command writes anything before its inputs check.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from hyplan.cli_args import CliError, positive_int

__all__ = ["CliError", "build_parser", "main", "positive_int"]

DEFAULT_THREADS = 1
"""Torch threads per process for simulate / evaluate / demo. One decision is a few small
tensor operations: on a busy 2-core machine NavA2C's decision took 73 ms with torch's
default thread count and 2.4 ms with one thread."""


def _set_threads(n: int) -> None:
    """Torch's intra-op threads for this process (before any agent is made)."""
    import torch

    torch.set_num_threads(n)


def _check_agents(names: Iterable[str]) -> None:
    """Each name must be registered; the registry's error lists the allowed names."""
    from hyplan.agents import UnknownAgentError, agent_factory, agent_names

    for name in names:
        if name not in agent_names():
            try:
                agent_factory(name)
            except UnknownAgentError as err:
                raise CliError(str(err)) from None


def cold_kernel_modules(modules: Iterable[ModuleType] | None = None) -> list[str]:
    """Modules whose numba kernels will compile on first use (nothing cached for them yet).

    Every project kernel is ``@njit(cache=True)``: compiled once, then loaded from the
    cache index next to the source (``__pycache__/*.nbi``), which numba drops when the
    source changes. A module counts as cold when it has cached, non-inlined kernels and
    none of them has a cache entry; a module with one compiled kernel is warm (its other
    kernels may simply be unused). ``modules``: default, every module loaded now.
    """
    try:
        from numba.core.registry import CPUDispatcher
    except ImportError:
        return []
    cold = []
    for mod in list(modules if modules is not None else sys.modules.values()):
        # issubclass(type(obj), ...), not isinstance: isinstance reads obj.__class__, and
        # some module attributes warn when read (torch.distributed.reduce_op, a FutureWarning).
        kernels = [obj for obj in vars(mod).values() if issubclass(type(obj), CPUDispatcher)
                   and getattr(obj, "__module__", None) == mod.__name__
                   and hasattr(getattr(obj, "_cache", None), "_cache_file")
                   and obj.targetoptions.get("inline") != "always"]
        if not kernels:
            continue
        try:
            # numba's own index (private API): {} when missing or stale.
            entries = sum(len(k._cache._cache_file._load_index()) for k in kernels)
        except Exception:  # another numba version: say nothing rather than guess
            continue
        if entries == 0:
            cold.append(mod.__name__)
    return sorted(cold)


_LAZY_KERNEL_MODULES: tuple[str, ...] = ("envs._kernels",)
"""Kernel modules that load only on first use (the simulator's, at its first step), so the
check imports them first; an agent's planner kernels load when the agent is made."""


def _warn_if_compiling() -> None:
    for name in _LAZY_KERNEL_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:
            continue
    cold = cold_kernel_modules()
    if cold:
        print(f"hyplan: compiling numba kernels ({', '.join(cold)}); first run only, up to "
              "a minute; later runs load them from the cache ...", file=sys.stderr, flush=True)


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
    """The scenes asked for; ``args.split`` is settled here (``--scene`` ids carry theirs).

    ``--scene`` names scenes itself, so ``--scenario`` and ``--limit`` beside it are
    refused, and so is a ``--split`` that is not the scenes' own (a train scene in a run
    labelled test).
    """
    from envs import BENCHMARK_FAMILIES, parse_scene_id, scenes

    if getattr(args, "scene", None):
        if args.scenario or args.limit:
            raise CliError("--scene names the scenes itself; drop --scenario / --limit")
        chosen = [parse_scene_id(s) for s in args.scene]
        splits = sorted({sc.split for sc in chosen})
        if args.split is None and len(splits) > 1:
            raise CliError(f"--scene ids from several splits ({', '.join(splits)}): a run "
                           "holds one split; run each split into its own --out")  # fmt: skip
        if args.split is not None and splits != [args.split]:
            other = [sc.scene_id for sc in chosen if sc.split != args.split]
            raise CliError(f"--scene {other[0]} is not a {args.split} scene (--split "
                           f"{args.split}); drop --split or name {args.split} scenes")  # fmt: skip
        args.split = splits[0]
        return chosen
    if args.split is None:
        args.split = "test"
    fams = args.scenario if args.scenario else list(BENCHMARK_FAMILIES)
    return scenes(fams, args.split, args.limit, seed=args.scene_seed)


def _check_out_dir(path: Path, what: str = "--out") -> None:
    """A run folder that can be made and written: not a file, writable (checked before
    anything runs)."""
    import os

    if path.exists() and not path.is_dir():
        raise CliError(f"{what} {path} is a file, not a folder; name a folder")
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise CliError(f"{what} {path}: cannot write in {probe} (permission denied); "
                       "name a folder you can write")  # fmt: skip


def _check_json_path(args: argparse.Namespace) -> None:
    """``--json FILE`` must be writable, checked before any episode runs."""
    import os

    if not getattr(args, "json", None):
        return
    path = Path(args.json)
    if path.is_dir():
        raise CliError(f"--json {path} is a folder; name a file")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise CliError(f"--json {path}: no folder {parent}; create it or name another file")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise CliError(f"--json {path}: permission denied; name a file you can write")


def _print_table(results: list) -> None:
    from hyplan.agents import EpisodeOutcome
    from hyplan.metrics import EFFORT_NAMES, effort_unit

    by: dict[str, list[EpisodeOutcome]] = {}
    for r in results:
        by.setdefault(r.family, []).append(r)
    head = ["scenario", "episodes", "crash %", "near-miss %", "goal %", "TTG s", "exec ms"]
    rows = []
    def mean(vals: list[float]) -> str:
        # over the episodes that have a value (per-episode means: hyplan.recording.outcome)
        vals = [v for v in vals if np.isfinite(v)]
        return f"{np.mean(vals):.2f}" if vals else "-"

    for fam, eps in by.items():
        rows.append([
            fam, str(len(eps)), f"{100 * np.mean([e.crash for e in eps]):.1f}",
            f"{100 * np.mean([e.near_miss for e in eps]):.1f}",
            f"{100 * np.mean([e.goal for e in eps]):.1f}",
            mean([e.ttg_s for e in eps if e.ttg_s is not None]),
            mean([e.exec_ms for e in eps]),
        ])  # fmt: skip
    effort_names = [n for n in EFFORT_NAMES if any(n in e.effort for e in results)]
    if effort_names:  # planning effort (Table II): mean over episodes of per-episode means
        head += [f"{n}{effort_unit(n)}" for n in effort_names]
        for row, eps in zip(rows, by.values(), strict=True):
            for n in effort_names:
                row.append(mean([e.effort[n] for e in eps if n in e.effort]))
    if len(rows) > 1:  # mean over scenarios, each weighing the same (REFERENCE.md 1)
        cols = np.array([[float(c) if c != "-" else np.nan for c in r[2:]] for r in rows])
        rows.append(["mean", str(len(results)), *(f"{v:.2f}" for v in np.nanmean(cols, 0))])
    widths = [max(len(c) for c in col) for col in zip(head, *rows, strict=True)]
    print("  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True)))
    for r in rows:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))


def _agent_list(text: str) -> list[str]:
    """The agents of an ``--agents a,b,...`` option, in order; an empty list is an error."""
    names = [m for m in text.split(",") if m]
    if not names:
        raise CliError("--agents names no agent")
    return names


def _evaluation_methods(args: argparse.Namespace) -> list[str] | None:
    """The methods of a many-method evaluation (``--all`` / ``--agents``), else None."""
    from hyplan.agents import agent_names

    if getattr(args, "all", False):
        return agent_names()
    if getattr(args, "agents", None):
        return list(dict.fromkeys(_agent_list(args.agents)))
    return None


def _trial_caps(values: list[str] | None, methods: Sequence[str]
                ) -> tuple[int | None, dict[str, int]]:
    """``--max-trials N`` (every planner) and ``--max-trials METHOD=N`` (one method); a
    METHOD that is not among ``methods`` is refused with the allowed names."""
    cap, per = None, {}
    for v in values or []:
        name, _, num = v.rpartition("=")
        try:
            n = int(num)
        except ValueError:
            n = 0
        if n < 1:
            raise CliError(f"--max-trials {v!r}: expected N or METHOD=N with N >= 1")
        if name:
            if name not in methods:
                raise CliError(f"--max-trials {v}: {name!r} is not among the methods run "
                               f"(allowed: {', '.join(methods)})")  # fmt: skip
            per[name] = n
        else:
            cap = n
    return cap, per


def _set_options(args: argparse.Namespace, methods: Sequence[str]) -> dict[str, dict[str, str]]:
    """``--set`` options per method: every method that takes options gets them (the
    IS-DESPOT* planners); none of ``methods`` taking them is an error."""
    from hyplan.agents.overrides import OverrideError, parse_overrides
    from hyplan.agents.registry import takes_settings

    try:
        own = parse_overrides(args.set or [])
    except OverrideError as err:
        raise CliError(str(err)) from None
    takes = [m for m in methods if takes_settings(m)]
    if own and not takes:
        raise CliError(f"--set: {', '.join(methods)} take(s) no settings options (only the "
                       "IS-DESPOT* planners do)")  # fmt: skip
    return {m: own for m in takes if own}


_RUN_DIR: Path | None = None
"""The run folder the running command writes (for the Ctrl-C message)."""


def _evaluate_with_progress(run_dir: Path, chosen: list, settings: Any, **kw: Any) -> list:
    """:func:`hyplan.evaluation.run_evaluation` with a progress bar, the "already recorded"
    line of a resumed run, and its refusals as one-line errors."""
    global _RUN_DIR
    from hyplan.agents.overrides import OverrideError
    from hyplan.evaluation import SettingsMismatchError, run_evaluation

    methods = settings.methods
    bar = None

    def planned(todo: int, done: int) -> None:
        nonlocal bar
        _warn_if_compiling()  # the agents are built and checked by now
        if done:
            print(f"{run_dir}: {done} of {todo + done} episodes already recorded; running "
                  f"the other {todo}", file=sys.stderr)  # fmt: skip
        bar = _progress(todo, f"{len(methods)} methods x {len(chosen)} scenes"
                        if len(methods) > 1 else methods[0])  # fmt: skip

    _RUN_DIR = run_dir
    try:
        out = run_evaluation(run_dir, chosen, settings, on_plan=planned,
                             progress=lambda r: bar.update(1), **kw)  # fmt: skip
    except (SettingsMismatchError, OverrideError) as err:
        raise CliError(str(err)) from None
    finally:
        if bar is not None:
            bar.close()
    _RUN_DIR = None
    return out


def cmd_evaluate_many(args: argparse.Namespace, methods: list[str], *,
                      per_scenario: bool = False) -> int:
    """``hyplan evaluate`` into a run folder: :func:`hyplan.evaluation.run_evaluation`.

    Every setting is checked before the folder is made; a folder that holds a run with
    other settings (split, seed, trial caps, ``--set``) is refused, the same settings
    resume it. ``per_scenario``: print the single agent's per-scenario table of the episodes
    run by this call (``simulate`` / ``evaluate --agent``) instead of Table I.
    """
    from hyplan.agents import default_run_dir
    from hyplan.evaluation import EvaluationSettings, check_backend
    from hyplan.metrics import metrics_from_run

    _check_agents(methods)
    if args.variant and not per_scenario:
        raise CliError("--variant selects one HyPlan variant; with --all / --agents name the "
                       "variants' agents (hyplan_no_pruning, ...)")  # fmt: skip
    if args.no_record:
        raise CliError("--no-record runs one --agent without a run folder; an evaluation of "
                       "several methods (--all / --agents / --workers) is always recorded, "
                       "so that it can be resumed")  # fmt: skip
    try:
        check_backend(args.backend, args.workers)
    except ValueError as err:
        raise CliError(str(err)) from None
    overrides = _set_options(args, methods)
    cap, per_method = _trial_caps(args.max_trials, methods)
    if per_scenario and cap is not None:
        # One agent: the cap is its own, so an agent without trials is told so.
        per_method, cap = {methods[0]: cap, **per_method}, None
    chosen = _select_scenes(args)
    settings = EvaluationSettings(tuple(methods), args.split, args.seed, cap, per_method,
                                  overrides, args.threads)  # fmt: skip
    run_dir = Path(args.out or default_run_dir("eval" if not per_scenario else methods[0]))
    _check_out_dir(run_dir)
    _check_json_path(args)
    t0 = time.perf_counter()
    results = _evaluate_with_progress(run_dir, chosen, settings, workers=args.workers,
                                      backend=args.backend)
    wall = time.perf_counter() - t0
    if per_scenario:
        if results:
            _print_table(results)
        print(f"\n{len(results)} episodes run in {wall:.1f} s; recorded to {run_dir}\n"
              f"  metrics: hyplan metrics {run_dir}\n  replay:  hyplan view {run_dir}")
    else:
        report = metrics_from_run(run_dir, scenes={sc.scene_id for sc in chosen})
        print(report.to_terminal())
        (run_dir / "metrics.md").write_text(report.to_markdown())
        print(f"\n{len(results)} episodes run in {wall:.1f} s; recorded to {run_dir}\n"
              f"  metrics: hyplan metrics {run_dir}\n  replay:  hyplan view {run_dir}")
    if args.json:
        Path(args.json).write_text(json.dumps([r.__dict__ for r in results], indent=1))
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from envs import Simulator
    from hyplan.agents import run_scenes

    methods = _evaluation_methods(args)
    if methods is not None or args.workers > 1 or args.backend != "local":
        return cmd_evaluate_many(args, methods or [args.agent])

    if getattr(args, "variant", None):
        from hyplan.agents.registry import HYPLAN_VARIANT_AGENTS

        if args.agent not in HYPLAN_VARIANT_AGENTS.values():
            raise CliError(f"--variant is HyPlan's; --agent is {args.agent!r}")
        if args.variant not in HYPLAN_VARIANT_AGENTS:
            raise CliError(f"unknown --variant {args.variant!r}; "
                           f"allowed: {', '.join(HYPLAN_VARIANT_AGENTS)}")  # fmt: skip
        args.agent = HYPLAN_VARIANT_AGENTS[args.variant]
    _check_agents([args.agent])
    if not args.no_record:
        # Recorded: the evaluation's path (settings checked against the folder, locked,
        # resumable, complete episodes kept).
        return cmd_evaluate_many(args, [args.agent], per_scenario=True)
    from hyplan.agents.overrides import OverrideError
    from hyplan.evaluation import EvaluationSettings, build_agents

    overrides = _set_options(args, [args.agent])
    cap, per_method = _trial_caps(args.max_trials, [args.agent])
    if cap is not None:
        per_method, cap = {args.agent: cap, **per_method}, None
    chosen = _select_scenes(args)
    _check_json_path(args)
    sim = Simulator()
    try:
        (agent, _), = build_agents(sim, EvaluationSettings(
            (args.agent,), args.split, args.seed, cap, per_method, overrides)).values()
    except OverrideError as err:
        raise CliError(str(err)) from None
    _warn_if_compiling()
    bar = _progress(len(chosen), args.agent)
    t0 = time.perf_counter()
    try:
        results = run_scenes(chosen, agent, sim, None, args.seed, args.split,
                             progress=lambda r: bar.update(1))  # fmt: skip
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    _print_table(results)
    print(f"\n{len(results)} episodes in {wall:.1f} s (not recorded: --no-record)")
    if args.json:
        Path(args.json).write_text(json.dumps([r.__dict__ for r in results], indent=1))
    return 0


# -- metrics / view ----------------------------------------------------------------------
def _scene_ids(path: Path) -> set[str]:
    """Scene ids of a run folder's episode files (or of one file), from the file names."""
    from hyplan.recording import parse_episode_filename

    ids = set()
    for f in [path] if path.is_file() else path.glob("*.mcap"):
        try:
            ids.add(parse_episode_filename(f.name)[1])
        except ValueError:
            continue  # reported by the reader as a problem
    return ids


def _metrics_outputs(args: argparse.Namespace, paths: list[Path]) -> tuple[Path, str]:
    """Folder and file stem of the outputs: ``--out``, else the run folder, else next to
    the episode file as ``<file>.metrics.*`` (a run's own ``metrics.*`` stays untouched)."""
    if args.out:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise CliError(f"--out {out} is a file, not a folder")
        return out, "metrics"
    first = paths[0]
    return (first, "metrics") if first.is_dir() else (first.parent, f"{first.stem}.metrics")


def cmd_metrics(args: argparse.Namespace) -> int:
    from hyplan.metrics import metrics_from_run

    paths = [Path(p) for p in args.run_dir]
    for p in paths:
        if not p.exists():
            raise CliError(f"no such run folder or episode file: {p}")
    out, stem = _metrics_outputs(args, paths)
    _check_out_dir(out, "--out" if args.out else "metrics output folder (the run folder; "
                   "give --out FOLDER to write elsewhere)")  # fmt: skip
    scenes = None
    if args.same_scenes and len(paths) > 1:
        # Compare on the scenes every run has (e.g. a full run against a subsample); the
        # file names say which scene each file holds.
        scenes = set.intersection(*(_scene_ids(p) for p in paths))
    report = metrics_from_run(paths, scenes=scenes)
    _print_problems(report.problems)
    if not report.methods:
        where = ", ".join(str(p) for p in paths)
        if scenes is not None:
            raise CliError(f"no episodes of scenes common to {where}", status=1)
        raise CliError(f"no episodes in {where}", status=1)
    print(report.to_terminal())
    out.mkdir(parents=True, exist_ok=True)
    files = [out / f"{stem}.{ext}" for ext in ("md", "csv", "json", "png")]
    files[0].write_text(report.to_markdown())
    report.to_csv(files[1])
    report.to_json(files[2])
    report.plot(files[3])
    if report.table is not None:  # the per-episode rows: `hyplan report TABLE` reads them
        from hyplan.metrics.table import write_table

        files.append(write_table(report.table, out / f"{stem}.episodes.csv.gz"))
    print(f"\nwritten: {', '.join(str(f) for f in files)}")
    for w in report.warnings:
        print(f"hyplan metrics: warning: {w}", file=sys.stderr)
    return 0


def _scenes_by_method(table) -> dict[str, set[str]]:
    """Each method's scene ids among the table's counted episodes: the files that read as
    complete episodes, never a truncated or aborted one (its name alone counts nothing)."""
    by: dict[str, set[str]] = {}
    for o in table.outcomes:
        by.setdefault(o.method, set()).add(o.scene_id)
    return by


def _common(by: dict[str, set[str]], methods: Iterable[str]) -> set[str]:
    sets = [by[m] for m in methods if m in by]
    return set.intersection(*sets) if sets else set()


def _report_table(paths: list[Path]):
    """The per-episode rows of ``hyplan report``'s inputs: one episode table file, or run
    folders whose MCAP files are read (:mod:`hyplan.metrics.table`)."""
    from hyplan.metrics.table import EpisodeTableError, read_table, table_from_runs

    for p in paths:
        if not p.exists():
            raise CliError(f"no such run folder or episode table: {p}")
    files = [p for p in paths if not p.is_dir()]
    if not files:
        return table_from_runs(paths)
    if len(paths) > 1:
        raise CliError("give one episode table or run folders, not both: "
                       + ", ".join(map(str, paths)))
    try:
        return read_table(files[0])
    except EpisodeTableError as e:
        raise CliError(str(e)) from None


def cmd_report(args: argparse.Namespace) -> int:
    """``hyplan report``: the benchmark report (:mod:`hyplan.metrics.comparison`) from the
    per-episode rows, read from run folders or from their written ``episodes.csv.gz``."""
    from collections import Counter

    from hyplan.metrics import metrics_from_table
    from hyplan.metrics.comparison import ABLATION_VARIANTS, write_benchmark_report
    from hyplan.metrics.table import write_table

    paths = [Path(p) for p in args.run_dir]
    table = _report_table(paths)
    # Two comparisons, each on the scenes all its methods have: the methods (HyPlan's
    # variants aside) and HyPlan's ablation (the full planner and its variants).
    by = _scenes_by_method(table)
    main = [m for m in by if m not in ABLATION_VARIANTS or m == "hyplan"]
    variants = [m for m in by if m in ABLATION_VARIANTS]
    scenes = None if args.all_scenes else _common(by, main)
    report = metrics_from_table(table, scenes=scenes, methods=main,
                                problems_of_every_scene=True)
    _print_problems(report.problems)
    if not report.methods:
        raise CliError("no episodes (of scenes common to every method) in "
                       + ", ".join(map(str, paths)), status=1)
    ablation, abl_scenes = None, None
    if len(variants) > 1:
        abl_scenes = None if args.all_scenes else _common(by, variants)
        ablation = metrics_from_table(table, scenes=abl_scenes, methods=variants,
                                      problems_of_every_scene=True)
    settings: dict[str, object] = {}
    for r in table.runs:
        settings[f"run {Path(r.run).name}"] = (
            f"split {r.split}, seed {r.seed}, code {r.code_version}, "
            f"methods {', '.join(r.methods)}")
    if scenes is not None:
        per = Counter(s.split("/")[0] for s in scenes)
        settings["scenes (common to every method)"] = (
            f"{len(scenes)}: " + ", ".join(f"{k} {v}" for k, v in sorted(per.items())))
        short = {m: len(by[m]) for m in main if len(by[m]) > len(scenes)}
        if short:  # say what the intersection left out, and whose episodes it was
            settings["scenes per method (complete episodes read)"] = ", ".join(
                f"{m} {len(by[m])}" for m in main)
    if abl_scenes is not None:
        per = Counter(s.split("/")[0] for s in abl_scenes)
        settings["ablation scenes (common to HyPlan's variants)"] = (
            f"{len(abl_scenes)}: " + ", ".join(f"{k} {v}" for k, v in sorted(per.items())))
    commands = Path(args.commands).read_text().splitlines() if args.commands else []
    discussion = Path(args.discussion).read_text() if args.discussion else None
    readme = write_benchmark_report(report, args.out, commands=commands, settings=settings,
                                    reliability_png=args.reliability, discussion=discussion,
                                    ablation=ablation)  # fmt: skip
    out = Path(args.out)
    report.to_json(out / "metrics.json")
    report.to_csv(out / "metrics.csv")
    table_path = out / "episodes.csv.gz"
    if not (table_path.exists() and paths[0].resolve() == table_path.resolve()):
        write_table(table, table_path)
    print(f"written: {readme} (+ rates.png, pt_vs_bnn.png, metrics.json, metrics.csv, "
          f"{table_path.name}: {len(table.outcomes)} episodes)")
    return 0


def _print_problems(problems: list) -> None:
    if problems:
        print(f"{len(problems)} file(s) skipped:", file=sys.stderr)
        for p in problems:
            print(f"  {p.file}: {p.kind}: {p.reason}", file=sys.stderr)


def cmd_view(args: argparse.Namespace) -> int:
    if not 0 <= args.port <= 65535:  # before viser, whose server thread would die on it
        raise CliError(f"--port {args.port}: a TCP port is 0-65535 (0: any free port)")
    if not Path(args.path).exists():
        raise CliError(f"no such episode file or run folder: {args.path}")
    import viewer  # lazy: the viewer is only needed here (DESIGN.md, one-way arrows)

    try:
        addresses = viewer.check_address(args.host, args.port)
    except viewer.ViewerError as e:
        raise CliError(str(e)) from None
    catalog = viewer.Catalog.scan(args.path)
    empty = catalog.nothing_to_show()
    if empty is not None:
        raise CliError(empty, status=1)
    if not viewer.is_loopback(addresses):
        print(f"hyplan view: warning: listening on {args.host} ({', '.join(addresses)}), "
              "beyond this machine: anyone who can reach it may open the viewer and the "
              "recorded episodes; --host 127.0.0.1 keeps it local", file=sys.stderr)  # fmt: skip
    app = viewer.serve(args.path, host=args.host, port=args.port, catalog=catalog)
    if app.port != args.port and args.port != 0:
        # viser takes the next free port by itself; say so, or the user opens the wrong one.
        print(f"hyplan view: port {args.port} in use; serving on port {app.port} instead",
              file=sys.stderr)
    print(f"HyPlan viewer on {app.url} (Ctrl-C to stop)", flush=True)
    viewer.serve_forever(app)
    return 0


# -- bench -------------------------------------------------------------------------------
def cmd_bench(args: argparse.Namespace) -> int:
    """``hyplan bench GROUP``: :func:`hyplan.bench.run`, each figure beside its target."""
    from hyplan.bench import TARGETS, run

    _check_json_path(args)
    agents = None
    if args.agents:
        agents = _agent_list(args.agents)
        _check_agents(agents)
    results = run(args.what, args.seconds, agents)
    for group, vals in results.items():
        print(f"[{group}]")
        for k, v in vals.items():
            tgt = TARGETS.get(k)
            mark = ""
            if tgt is not None:
                ok = v >= tgt[1] if tgt[0] == ">=" else v <= tgt[1]
                mark = f"   target {tgt[0]} {tgt[1]:g}: {'ok' if ok else 'MISSED'}"
            print(f"  {k:45s} {v:12.3f}{mark}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


# -- demo --------------------------------------------------------------------------------
DEMO_CROSSING_SCENES: tuple[str, ...] = (
    "S1/test/0853", "S2/test/0848", "S3/test/0853", "S4/test/0853", "S5/test/0853",
    "S6/test/0848", "S7/test/0858", "S8/test/1037", "S9/test/0848",
)
"""One test scene per family in which the pedestrian crosses in front of the ego: a fast
pedestrian (2.05 m/s; 2.45 in S8) and a mid crossing distance (24.75-34.75 m). Checked with
the reactive agent: the pedestrian is in the ego's lane (|lateral| < 1.5 m) 0-25 m ahead of
it at some step (tests/hyplan/test_cli.py)."""


def demo_scenes(limit: int, scene_seed: int = 0) -> list:
    """The demo's scenes: the stratified ``limit`` sample of each family's test split plus
    :data:`DEMO_CROSSING_SCENES` (a scene in both counts once), grouped by family."""
    from envs import BENCHMARK_FAMILIES, parse_scene_id, scenes

    out = []
    for fam in BENCHMARK_FAMILIES:
        chosen = scenes(fam, "test", limit, seed=scene_seed)
        ids = {s.scene_id for s in chosen}
        chosen += [parse_scene_id(c) for c in DEMO_CROSSING_SCENES
                   if c.startswith(f"{fam}/") and c not in ids]  # fmt: skip
        out += chosen
    return out


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job: every method on the demo scenes into one run folder (an evaluation:
    every agent is built before any episode runs, the folder is locked, and the same
    command resumes a stopped demo), then Table I/II from the files."""
    from hyplan.agents import default_run_dir
    from hyplan.agents.registry import AGENTS, HYPLAN_VARIANT_AGENTS
    from hyplan.evaluation import EvaluationSettings
    from hyplan.metrics import metrics_from_run

    # default: every method once (HyPlan's ablation variants only when named)
    ablations = set(HYPLAN_VARIANT_AGENTS.values()) - {"hyplan"}
    # (the built-in methods only: an installed package's agents join when named)
    methods = ([m for m in AGENTS if m not in ablations] if args.agents is None
               else list(dict.fromkeys(_agent_list(args.agents))))  # fmt: skip
    _check_agents(methods)
    run_dir = Path(args.out or default_run_dir("demo"))
    _check_out_dir(run_dir)
    chosen = demo_scenes(args.limit, args.scene_seed)
    settings = EvaluationSettings(tuple(methods), "test", args.seed, threads=args.threads)
    _evaluate_with_progress(run_dir, chosen, settings)
    report = metrics_from_run(run_dir, scenes={sc.scene_id for sc in chosen})
    print(report.to_terminal())
    (run_dir / "metrics.md").write_text(report.to_markdown())
    print(f"\nrecorded {len(chosen) * len(methods)} episodes to {run_dir}")
    print(f"replay in a browser:  hyplan view {run_dir}")
    return 0


def _add_scene_seed(s: argparse.ArgumentParser) -> None:
    s.add_argument("--scene-seed", type=int, default=0,
                   help="seed of the --limit sample (default 0: every method and run gets "
                        "the same scenes; --seed is the agent's, not the scenes')")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyplan",
        description="HyPlan: learning-assisted POMDP planning on the rebuilt CARLA-CTS2 "
                    "benchmark.",
        epilog="--debug (anywhere on the line): show the traceback of an error.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scenes", help="list scenario families and scene counts per split")
    s.add_argument("--scenario", help="describe one family (e.g. S3)")
    s.set_defaults(fn=cmd_scenes)
    _add_evaluate_parsers(sub)

    from hyplan.calibrate import add_parser as add_calibrate

    add_calibrate(sub)
    _add_report_parsers(sub)
    _add_view_parser(sub)
    _add_bench_parser(sub)

    # `hyplan train` parses its own arguments (hyplan.learning.cli) so that the other commands do
    # not import torch; this entry only lists it in the help.
    s = sub.add_parser("train",
                       help="train HyPlan, NavPPO, NavA2C or AutoBots (hyplan train --help)",
                       add_help=False)  # fmt: skip
    s.add_argument("rest", nargs=argparse.REMAINDER)
    s.set_defaults(fn=None)
    _add_demo_parser(sub)
    return p


def _add_evaluate_parsers(sub: Any) -> None:
    """``simulate`` and ``evaluate`` (the same command under two names)."""
    for name, helptext in (
        ("simulate", "run a reference agent (reactive, oracle) on benchmark scenes"),
        ("evaluate", "run any registered agent on benchmark scenes and record them"),
    ):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("--agent", default="reactive",
                       help="a registered agent (hyplan.agents.AGENTS); a wrong name lists them")
        s.add_argument("--variant",
                       help="with --agent hyplan: the ablation variant (full, no-pruning, ...; "
                            "a wrong name lists them)")  # fmt: skip
        s.add_argument("--scenario", action="append", help="family, repeatable (default all 9)")
        s.add_argument("--scene", action="append", help="scene id such as S3/test/0412")
        s.add_argument("--split", choices=["train", "calibration", "test"],
                       help="the scenes' split (default test; with --scene, the scenes' own)")
        s.add_argument("--limit", type=positive_int,
                       help="at most N scenes per family: a seeded stratified sample of the "
                            "speed x distance grid (see --scene-seed)")
        s.add_argument("--seed", type=int, default=0, help="the agent's seed per episode")
        s.add_argument("--set", action="append", metavar="FIELD=VALUE",
                       help="change one field of the agent's settings, repeatable, e.g. "
                            "model.lower_bound=crossing, belief.prior_trigger=0, "
                            "search.max_trials=50 (IS-DESPOT* agents; stored in the manifest)")
        _add_scene_seed(s)
        s.add_argument("--out", help="run folder (default: a new folder under runs/)")
        s.add_argument("--no-record", action="store_true", help="do not write MCAP files")
        s.add_argument("--json", help="also write per-episode results to this JSON file")
        s.add_argument("--all", action="store_true",
                       help="every registered agent on the same scenes, into one run folder "
                            "(resumable: run it again with the same --out to go on)")
        s.add_argument("--agents", help="comma-separated agents on the same scenes (as --all)")
        s.add_argument("--workers", type=positive_int, default=1,
                       help="parallel episodes (at most one local process per core)")
        s.add_argument("--backend", default="local", choices=["local", "ray"],
                       help="local processes, or Ray tasks (a local Ray instance unless "
                            "RAY_ADDRESS names a cluster; needs hyplan[ray])")
        s.add_argument("--max-trials", action="append", metavar="N|METHOD=N",
                       help="deterministic mode: every IS-DESPOT* planner (or METHOD) "
                            "searches at most N trials per decision, its wall-clock budget "
                            "lifted, so results do not depend on the machine's load; "
                            "repeatable")
        _add_threads(s)
        s.set_defaults(fn=cmd_simulate)


def _add_report_parsers(sub: Any) -> None:
    """``metrics`` and ``report``."""
    s = sub.add_parser("metrics", help="Tables I and II from the MCAP files of runs")
    s.add_argument("run_dir", nargs="+",
                   help="run folders or episode .mcap files (one report)")
    s.add_argument("--same-scenes", action="store_true",
                   help="with several runs: only the scenes that every run has")  # fmt: skip
    s.add_argument("--out", help="folder for metrics.md/csv/json/png (default: the run "
                                 "folder; for a file, <file>.metrics.* next to it)")
    s.set_defaults(fn=cmd_metrics)

    s = sub.add_parser("report", help="the benchmark report: Tables I and II beside the "
                                      "paper's, the ablation, orderings, figures")
    s.add_argument("run_dir", nargs="+", metavar="RUN_DIR|TABLE",
                   help="run folders (one report), or one per-episode table "
                        "(episodes.csv.gz, written by an earlier report) in their place")
    s.add_argument("--out", default="results",
                   help="folder for README.md, the figures, metrics.* and episodes.csv.gz")
    s.add_argument("--all-scenes", action="store_true",
                   help="every episode (default: only the scenes every method has)")
    s.add_argument("--commands", help="a text file with the commands that made the runs")
    s.add_argument("--discussion", help="a markdown file included as the discussion")
    s.add_argument("--reliability", help="the calibration's reliability diagram (PNG)")
    s.set_defaults(fn=cmd_report)


def _add_view_parser(sub: Any) -> None:
    s = sub.add_parser("view", help="replay a run or an episode file in the browser")
    s.add_argument("path", help="a run folder of .mcap episodes, or one .mcap file")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only; "
                        "0.0.0.0 opens the viewer to the network, with a warning)")
    s.add_argument("--port", type=int, default=8080,
                   help="first port to try (0-65535; 0: any free one); a taken one moves to "
                        "the next free port, loudly")
    s.set_defaults(fn=cmd_view)


def _add_bench_parser(sub: Any) -> None:
    s = sub.add_parser("bench", help="speed benchmarks (ratios measured in one run)")
    from hyplan.bench import GROUPS

    s.add_argument("what", choices=[*GROUPS, "all"], nargs="?", default="env")
    s.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    s.add_argument("--json", help="also write the figures to this JSON file")
    s.add_argument("--agents", help="`bench hyplan`: comma-separated agents to time, the "
                   "first is the reference of the ratios (default: isdespotp, hyplan, "
                   "hyplan_settled, hyplan_minmax)")  # fmt: skip
    s.set_defaults(fn=cmd_bench)


def _add_demo_parser(sub: Any) -> None:
    s = sub.add_parser("demo", help="the main job: run agents on test scenes, record, report")
    s.add_argument(
        "--agents", default=None,
        help="comma-separated agent names (default: every registered agent; the learned ones "
             "use the shipped checkpoints)",
    )
    s.add_argument("--limit", type=positive_int, default=2,
                   help="sampled test scenes per scenario (plus one where the pedestrian "
                        "crosses in front of the ego)")
    s.add_argument("--seed", type=int, default=0, help="the agents' seed per episode")
    _add_scene_seed(s)
    s.add_argument("--out", help="run folder (default: a new folder under runs/)")
    _add_threads(s)
    s.set_defaults(fn=cmd_demo)


def _add_threads(s: argparse.ArgumentParser) -> None:
    s.add_argument("--threads", type=positive_int, default=DEFAULT_THREADS,
                   help=f"torch threads for the agents (default {DEFAULT_THREADS}: small "
                        "per-decision tensors run fastest on one)")


def _train_main(argv: list[str]) -> int:
    from hyplan.learning.cli import add_train_arguments, cmd_train

    p = argparse.ArgumentParser(prog="hyplan train", description="Train a method (Alg. 3).")
    add_train_arguments(p)
    return int(cmd_train(p.parse_args(argv)) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "train":
        return _train_main(argv[1:])
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "threads", None) is not None:
            _set_threads(args.threads)  # before any agent (and its torch modules) is made
        return int(args.fn(args) or 0)
    except CliError as e:
        if debug:
            raise
        print(f"hyplan {args.command}: error: {e}", file=sys.stderr)
        return e.status
    except KeyboardInterrupt:
        if debug:
            raise
        where = (f"; the finished episodes in {_RUN_DIR} are kept: run the same command "
                 "again to resume" if _RUN_DIR is not None else "")  # fmt: skip
        print(f"\nhyplan {args.command}: interrupted{where}", file=sys.stderr)
        return 130
    except Exception as e:
        if debug or not _is_input_error(e):
            raise
        print(f"hyplan {args.command}: error: {e}", file=sys.stderr)
        return 2


_INPUT_ERRORS: dict[str, tuple[str, ...]] = {
    "envs.scenarios": ("UnknownSceneError",),
    "envs.sim": ("InvalidActionError",),
    "hyplan.agents.registry": ("UnknownAgentError",),
    "hyplan.agents.overrides": ("OverrideError",),
    "hyplan.evaluation": ("SettingsMismatchError", "BackendError"),
    "hyplan.recording.run": ("RunLockedError", "ManifestError"),
    "hyplan.recording.reader": ("RecordingError",),
    "hyplan.checkpoint": ("CheckpointError",),
    "calibration.store": ("CalibrationFileError",),
}
"""Exceptions whose message names a bad input and what to do (shown as one line; any
other exception is a bug and keeps its traceback). Only modules already loaded can have
raised them, so none is imported here (`hyplan view` needs no torch)."""


def _is_input_error(e: Exception) -> bool:
    """Errors whose message names a bad input and the allowed values (no traceback)."""
    if isinstance(e, FileNotFoundError | PermissionError | IsADirectoryError
                  | NotADirectoryError | FileExistsError):  # fmt: skip
        return True
    for module, names in _INPUT_ERRORS.items():
        mod = sys.modules.get(module)
        if mod is None:
            continue
        kinds = tuple(getattr(mod, n) for n in names if hasattr(mod, n))
        if kinds and isinstance(e, kinds):
            return True
    return False


if __name__ == "__main__":
    raise SystemExit(main())
