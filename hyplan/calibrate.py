"""``hyplan calibrate``: collect, fit, report and store a critic's CRUDE calibration.

The calibration part of Alg. 3 (paper Sec. III-B, end)::

    hyplan calibrate --critic hyplan --per-family 10 --out docs/results/.../hyplan

1. :func:`collect` drives HyPlan (the training planner, ``L = L_tr``: there is no
   confidence yet; the argmax action; a trial cap so that the load of the machine does not
   change the episodes) over stratified calibration scenes and records per decision the
   critic's value and the mean / deviation of ``F`` MC-dropout passes at the root
   (:func:`hyplan.analysis.acceptance.root_mc_probe`) and the realised discounted returns
   under the critic's training reward, one JSONL row per episode as it ends (resumable:
   scenes already in the file are skipped).
2. :func:`calibration.fit.fit_and_report` on those rows (and those of ``--rows`` files of
   earlier collections of the same critic): held-out ECE before / after CRUDE, then the
   fit on all samples, stored as ``hyplan/checkpoints/<critic>.crude.json`` (the file the
   deployment planner loads), with ``OUT/report.json`` and ``OUT/reliability.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

__all__ = ["CollectConfig", "RowsError", "add_parser", "check_rows", "cmd_calibrate", "collect",
           "collect_settings", "critic_stamp", "read_rows"]  # fmt: skip


@dataclass(frozen=True)
class CollectConfig:
    """How the calibration episodes are collected.

    Attributes:
        critic: the shipped critic's name (``hyplan``, ``hyplan_dropout``, ...).
        per_family: calibration scenes per family (stratified, ``envs.scenarios.scenes``).
        scene_seed: the scene sample's seed.
        max_trials: the planner's trial cap (with a 1 s budget that does not bind); None:
            the 0.1 s wall-clock budget.
        num_scenarios: K.
        mc_passes: F.
    """

    critic: str = "hyplan"
    per_family: int = 10
    scene_seed: int = 0
    max_trials: int | None = 2
    num_scenarios: int = 100
    mc_passes: int = 10


ROW_KEYS = ("scene_id", "family", "crash", "returns", "mc_mean", "mc_std")
"""The fields of an episode row that the fit reads (:func:`calibration.fit.samples_from_rows`)."""

STAMP_KEY = "critic"
"""Each row's stamp: ``{"name", "sha256", "mc_passes"}`` of the critic that made it."""

COLLECT_KEY = "collect"
"""Each row's collection settings that change what a row means (trial cap, K)."""


class RowsError(ValueError):
    """A rows file that cannot be used for this critic; the message names it and says what
    to do."""


def critic_stamp(name: str, sha256: str, mc_passes: int) -> dict[str, Any]:
    """The stamp :func:`collect` writes into every row."""
    return {"name": name, "sha256": sha256, "mc_passes": int(mc_passes)}


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The episode rows of a collection JSONL file, none if it does not exist yet.

    A torn last line (a collection killed mid-write) is dropped; any other line that is
    not a JSON object, or a row without the fields the fit reads, raises
    :class:`RowsError` naming the file and the line.
    """
    path = Path(path)
    if not path.exists():
        return []
    if not path.is_file():
        raise RowsError(f"{path} is not a file; give a rows file (JSONL, one episode a line)")
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise RowsError(f"{path} is not a text file of episode rows (JSONL)") from None
    out: list[dict[str, Any]] = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # torn by a kill mid-write: the resumed collection runs it again
            raise RowsError(f"{path}:{i + 1}: not a JSON row; is it a calibration rows "
                            "file (episodes.jsonl of `hyplan calibrate`)?") from None  # fmt: skip
        missing = [k for k in ROW_KEYS if not isinstance(row, dict) or k not in row]
        if missing:
            raise RowsError(f"{path}:{i + 1}: not a calibration row (no {', '.join(missing)}); "
                            "give the episodes.jsonl of a `hyplan calibrate` run")  # fmt: skip
        out.append(row)
    return out


def check_rows(
    rows: list[dict[str, Any]], path: str | Path, stamp: dict[str, Any],
    accept_unstamped: bool = False, collect: dict[str, Any] | None = None,
) -> int:  # fmt: skip
    """Refuse rows that another critic (or other weights, or another F) made.

    Args:
        rows: the rows of ``path`` (:func:`read_rows`).
        stamp: the critic being calibrated (:func:`critic_stamp`).
        accept_unstamped: take rows without a stamp (written before rows carried one) as
            this critic's; otherwise they are refused.
        collect: the collection settings rows must share (a resumed collection), or None.

    Returns:
        The number of rows without a stamp (0 unless ``accept_unstamped``).

    Raises:
        RowsError: naming the file, the critic that made the rows and what to do.
    """
    unstamped = 0
    for row in rows:
        got = row.get(STAMP_KEY)
        if got is None:
            if not accept_unstamped:
                raise RowsError(
                    f"{path}: its rows carry no critic stamp (collected before rows were "
                    f"stamped), so nothing shows that {stamp['name']} made them; pass "
                    f"--unstamped-rows if it did"
                )
            unstamped += 1
            continue
        if not isinstance(got, dict):
            raise RowsError(f"{path}: row {row['scene_id']} has a malformed critic stamp")
        if got.get("name") != stamp["name"]:
            raise RowsError(
                f"{path}: rows made by critic {got.get('name')!r}, not {stamp['name']!r}; "
                f"calibrate them with --critic {got.get('name')}, or give rows of "
                f"{stamp['name']}"
            )
        if got.get("sha256") != stamp["sha256"]:
            raise RowsError(
                f"{path}: rows made by {stamp['name']} with sha256 "
                f"{str(got.get('sha256'))[:12]}..., but its checkpoint now has "
                f"{stamp['sha256'][:12]}... (other weights): collect them again"
            )
        if int(got.get("mc_passes", -1)) != stamp["mc_passes"]:
            raise RowsError(f"{path}: rows of F = {got.get('mc_passes')} MC-dropout passes, "
                            f"this calibration uses F = {stamp['mc_passes']}")  # fmt: skip
        made = row.get(COLLECT_KEY, collect)
        if collect is not None and made != collect:
            made = made if isinstance(made, dict) else {}
            diff = ", ".join(f"{k} {made.get(k)} (now {v})" for k, v in collect.items()
                             if made.get(k) != v)  # fmt: skip
            raise RowsError(f"{path}: collected with {diff}; resume it with the same settings "
                            "or give another --out")  # fmt: skip
    return unstamped


def collect(
    config: CollectConfig, out_jsonl: str | Path,
    progress: Callable[[dict[str, Any]], None] | None = None, accept_unstamped: bool = False,
) -> list[dict[str, Any]]:  # fmt: skip
    """Drive HyPlan over the calibration scenes; append one row per episode (resumable),
    each stamped with the critic (name, checkpoint SHA-256, F) and the collection settings;
    a file of another critic or other settings is refused (:class:`RowsError`)."""
    import torch

    from calibration.store import file_sha256
    from envs.config import RewardConfig
    from envs.scenarios import scenes
    from envs.sim import Simulator
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
    from hyplan.agents.learners import checkpoint_path, load_network
    from hyplan.analysis.acceptance import measure_episodes, root_mc_probe

    torch.set_num_threads(1)
    out = Path(out_jsonl)
    critic_file = checkpoint_path(config.critic)
    stamp = critic_stamp(config.critic, file_sha256(critic_file), config.mc_passes)
    settings = collect_settings(config)
    kept = read_rows(out)
    check_rows(kept, out, stamp, accept_unstamped, collect=settings)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("".join(json.dumps(r) + "\n" for r in kept))  # drops a torn last line
    done = {r["scene_id"] for r in kept}
    pool = [s for s in scenes(None, "calibration", limit=config.per_family,
                              seed=config.scene_seed) if s.scene_id not in done]  # fmt: skip
    sim = Simulator()
    net = load_network("hyplan", critic_file)
    budget = 0.1 if config.max_trials is None else 1.0
    cfg = HyPlanConfig.for_training(num_scenarios=config.num_scenarios, time_budget_s=budget,
                                    max_trials=config.max_trials, sample_action=False)  # fmt: skip
    agent = HyPlanAgent(net, cfg, sim.config)
    with out.open("a") as fh:

        def write(m: Any) -> None:
            row = {**m.row(), STAMP_KEY: stamp, COLLECT_KEY: settings}
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            if progress is not None:
                progress(row)

        measure_episodes(agent, pool, sim, mc_probe=root_mc_probe(config.mc_passes),
                         g_reward=RewardConfig.named(net.train_reward), progress=write)  # fmt: skip
    return read_rows(out)


def collect_settings(config: CollectConfig) -> dict[str, Any]:
    """The settings every row of one collection shares (``per_family`` and ``scene_seed``
    only pick scenes, so a resumed collection may change them)."""
    return {"max_trials": config.max_trials, "num_scenarios": config.num_scenarios}


def add_parser(sub: Any) -> None:
    """Register ``calibrate`` on the CLI's subparsers."""
    from hyplan.cli_args import non_negative_int, positive_int

    s = sub.add_parser("calibrate", help="fit CRUDE and the confidence of a shipped critic")
    s.add_argument("--critic", default="hyplan",
                   help="shipped critic: hyplan/checkpoints/<critic>.pt")  # fmt: skip
    s.add_argument(
        "--per-family",
        type=non_negative_int,
        default=10,
        help="calibration scenes per family (stratified sample; 0: collect none)",
    )
    s.add_argument("--scene-seed", type=int, default=0, help="seed of the scene sample")
    s.add_argument(
        "--max-trials",
        type=positive_int,
        default=2,
        help="the planner's trial cap (its budget then does not bind)",
    )
    s.add_argument(
        "--mapping",
        default="relative",
        choices=["relative", "minmax"],
        help="getConfidence's mapping (calibration.confidence)",
    )
    s.add_argument("--rows", action="append", default=[],
                   help="more episode rows (episodes.jsonl of an earlier collection of the "
                        "same critic), repeatable")  # fmt: skip
    s.add_argument("--unstamped-rows", action="store_true",
                   help="accept rows collected before rows carried their critic's stamp, "
                        "as made by --critic (recorded in the calibration file)")  # fmt: skip
    s.add_argument("--out", required=True, help="folder for episodes.jsonl, report, PNG")
    s.add_argument(
        "--save",
        help="calibration file, .json (default: the shipped file beside "
        "the critic, hyplan/checkpoints/<critic>.crude.json)",
    )
    s.add_argument("--overwrite", action="store_true",
                   help="replace an existing calibration file (the shipped one without "
                        "--save) and OUT/report.json")  # fmt: skip
    s.set_defaults(fn=cmd_calibrate)


@dataclass(frozen=True)
class _Plan:
    """What cmd_calibrate checked before writing anything."""

    critic_path: Path
    gamma: float
    lam: float
    stamp: dict[str, Any]
    dest: Path
    out: Path
    extra_rows: list[dict[str, Any]]
    unstamped_files: list[str]


def _error(message: str) -> Exception:
    from hyplan.cli_args import CliError

    return CliError(message)


def _writable_folder(path: Path, what: str) -> None:
    """``path`` is (or can be made as) a folder this process may write into."""
    probe = path
    while not probe.exists():
        probe = probe.parent
    if probe != path and not probe.is_dir():
        raise _error(f"{what} {path}: {probe} is a file, not a folder")
    if probe == path and not path.is_dir():
        raise _error(f"{what} {path} is a file; give a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise _error(f"{what} {path}: {probe} is not writable; give another folder")


def _check(args: argparse.Namespace, ccfg: CollectConfig) -> _Plan:
    """Every setting and input file, before anything is written; raises CliError."""
    from calibration.store import file_sha256
    from envs.config import DISCOUNT
    from hyplan.agents.learners import CHECKPOINT_DIR, calibration_path, checkpoint_path
    from hyplan.checkpoint import CheckpointError, load_checkpoint

    critic_path = checkpoint_path(args.critic)
    if not critic_path.is_file():
        names = ", ".join(sorted(p.stem for p in CHECKPOINT_DIR.glob("*.pt")))
        raise _error(f"no shipped critic {args.critic!r} ({critic_path}); shipped: {names}")
    try:
        ck = load_checkpoint(critic_path, allow_version_mismatch=True)
    except CheckpointError as e:
        raise _error(str(e)) from None
    tc = ck.extra.get("train_config", {})
    gamma, lam = float(tc.get("gamma", DISCOUNT)), float(tc.get("gae_lambda", 0.9))

    dest = Path(args.save) if args.save else calibration_path(args.critic, args.mapping)
    if dest.is_dir():
        raise _error(f"--save {dest} is a folder; give a .json file")
    if args.save and dest.suffix != ".json":
        raise _error(f"--save {dest}: a calibration file ends in .json")
    if dest.exists() and not args.overwrite:
        what = "a calibration file" if args.save else f"the shipped calibration of {args.critic}"
        alt = "" if args.save else ", or --save FILE to write another"
        raise _error(f"{dest} exists ({what}); pass --overwrite to replace it{alt}")
    _writable_folder(dest.parent, "calibration file's folder")

    out = Path(args.out)
    _writable_folder(out, "--out")
    if (out / "report.json").exists() and not args.overwrite:
        raise _error(f"{out} holds a finished calibration ({out / 'report.json'}); pass "
                     "--overwrite to fit again, or give another --out")  # fmt: skip

    stamp = critic_stamp(args.critic, file_sha256(critic_path), ccfg.mc_passes)
    extra: list[dict[str, Any]] = []
    unstamped: list[str] = []
    try:
        own = read_rows(out / "episodes.jsonl")
        n_own = check_rows(own, out / "episodes.jsonl", stamp, args.unstamped_rows,
                           collect_settings(ccfg) if args.per_family > 0 else None)  # fmt: skip
        if n_own:
            unstamped.append(str(out / "episodes.jsonl"))
        for f in args.rows:
            path = Path(f)
            if not path.exists():
                raise _error(f"no rows file {path}; give the episodes.jsonl of an earlier "
                             "`hyplan calibrate --out` run")  # fmt: skip
            rows = read_rows(path)
            if not rows:
                raise _error(f"{path} holds no episode rows; give the episodes.jsonl of a "
                             "`hyplan calibrate` run that drove some scenes")  # fmt: skip
            if check_rows(rows, path, stamp, args.unstamped_rows):
                unstamped.append(str(path))
            extra += rows
    except RowsError as e:
        raise _error(str(e)) from None
    if args.per_family == 0:
        _check_enough(_unique_scenes([*own, *extra]), gamma, lam)
    else:
        _check_holdout_possible(ccfg, [r["scene_id"] for r in [*own, *extra]])
    return _Plan(critic_path, gamma, lam, stamp, dest, out, extra, unstamped)


def _unique_scenes(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per scene (a scene in two files counts once, the first kept)."""
    seen: set[str] = set()
    out = []
    for r in rows:
        if r["scene_id"] not in seen:
            seen.add(r["scene_id"])
            out.append(r)
    return out


def _check_holdout_possible(ccfg: CollectConfig, known: list[str]) -> None:
    """Before collecting: the planned scenes and the given rows' must fill both halves of
    :func:`calibration.fit.holdout_mask` (every second scene of a family is held out)."""
    import numpy as np

    from calibration.fit import holdout_mask
    from envs.scenarios import scenes

    planned = [s.scene_id for s in scenes(None, "calibration", limit=ccfg.per_family,
                                          seed=ccfg.scene_seed)]  # fmt: skip
    held = holdout_mask(np.array(sorted({*planned, *known})))
    if held.all() or not held.any():
        raise _error(f"--per-family {ccfg.per_family} gives one scene per family, and the "
                     "held-out half takes every second scene of a family: use --per-family "
                     "2 or more, or add --rows of other scenes")  # fmt: skip


def _check_enough(rows: list[dict[str, Any]], gamma: float, lam: float) -> Any:
    """The samples of ``rows``; CliError if they cannot be split into a fit and a
    held-out half (:func:`calibration.fit.fit_and_report` needs two of each)."""
    from calibration.fit import holdout_mask, samples_from_rows

    if not rows:
        raise _error("nothing to fit: no rows (collect some with --per-family N, or give "
                     "--rows FILE)")  # fmt: skip
    try:
        samples = samples_from_rows(rows, gamma, lam)
    except (ValueError, TypeError, KeyError) as e:
        raise _error(f"malformed calibration rows: {e}") from None
    held = holdout_mask(samples.scene_id)
    n_fit, n_held = int((~held).sum()), int(held.sum())
    if n_fit < 2 or n_held < 2:
        n = len({r["scene_id"] for r in rows})
        raise _error(
            f"too few decisions to fit and hold out ({n} scene(s): {n_fit} to fit, "
            f"{n_held} held out; 2 each needed): collect more with --per-family"
        )
    return samples


def cmd_calibrate(args: argparse.Namespace) -> int:
    from calibration.fit import CriticIdentity, FitConfig, fit_and_report
    from calibration.store import save_calibration
    from hyplan.checkpoint import code_version

    ccfg = CollectConfig(critic=args.critic, per_family=args.per_family,
                         scene_seed=args.scene_seed, max_trials=args.max_trials)  # fmt: skip
    plan = _check(args, ccfg)
    out = plan.out
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / "episodes.jsonl"
    t0 = time.time()
    if args.per_family > 0:

        def progress(row: dict[str, Any]) -> None:
            end = "crash" if row["crash"] else "goal" if row["goal"] else "other"
            print(f"{row['scene_id']}: {len(row['returns'])} decisions, {end} "
                  f"({time.time() - t0:.0f} s)", flush=True)  # fmt: skip

        collect(ccfg, rows_path, progress, accept_unstamped=args.unstamped_rows)
    rows = _unique_scenes([*read_rows(rows_path), *plan.extra_rows])
    samples = _check_enough(rows, plan.gamma, plan.lam)
    settings = {**asdict(ccfg), "gamma": plan.gamma, "gae_lambda": plan.lam,
                "rows_files": [str(rows_path), *args.rows]}  # fmt: skip
    if plan.unstamped_files:
        settings["unstamped_rows_files"] = plan.unstamped_files  # taken on the user's word
    ident = CriticIdentity(args.critic, plan.stamp["sha256"], ccfg.mc_passes, settings)
    cal, report = fit_and_report(samples, FitConfig(mapping=args.mapping), ident,
                                 out / "reliability.png")  # fmt: skip
    dest = save_calibration(plan.dest, cal, code_version())
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"{args.critic}: {report['n_samples']} decisions of {report['n_scenes']} scenes; "
          f"held-out ECE {report['ece_before']:.3f} -> {report['ece_after']:.3f}; "
          f"mean(z) {report['z_mean']:.3f}, var(z) {report['z_var']:.3f}; "
          f"phi median {report['phi_quantiles_heldout']['q50']:.2f}; saved {dest}")  # fmt: skip
    return 0
