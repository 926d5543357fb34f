"""The training issue's acceptance figures on the calibration split; from the repo root:

    .venv/bin/python docs/results/training-acceptance/accept.py learners OUT_DIR \
        [--per-family 20] [--navppo CKPT] [--nava2c CKPT] [--only-trained] \
        [--methods navppo,nava2c] [--sampled-only] [--tag SUFFIX]
    .venv/bin/python docs/results/training-acceptance/accept.py hyplan OUT_DIR \
        [--per-family 20] [--hyplan CKPT] [--name hyplan] [--kind hyplan|navppo]

``learners``: the trained NavPPO and NavA2C (greedy, and sampled from the actor seeded
per episode), NavPPO at five
initialisations (torch seeds 0-4, greedy) and the always-accelerate policy, on the same
seeded stratified calibration scenes (``envs.scenarios.scenes(split="calibration",
limit=per_family)``, the nine benchmark families). ``hyplan``: HyPlan's training planner
driving (K = 100, 0.1 s or ``--max-trials`` trials, argmax action) with the critic's
``F = 10`` MC-dropout passes taken at every decision's root
(``hyplan.analysis.acceptance.root_mc_probe``).

The returns are the simulator's (the evaluation's hybrid reward); the critic's targets
``G_t`` (for r(V, G) and the MC-dropout errors) are in the reward the network was trained
on (``ret_g``; ``hyplan.analysis.acceptance.rescore_reward``).

``references``: the untrained (greedy) and always-accelerate rows of ``learners`` alone;
``untrained-sampled``: the five initialisations with sampled actions. ``summary``:
``OUT_DIR/summary.json`` and ``summary.md`` from the episode files already there.

Writes ``OUT_DIR/<method>.jsonl`` (one line per episode, ``EpisodeMeasure.row``), then the
summary of every file in the folder; prints a markdown table. One torch thread.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from envs.config import RewardConfig
from envs.scenarios import scenes
from envs.sim import Simulator
from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig
from hyplan.agents.learners import LearnerAgent, load_network
from hyplan.analysis.acceptance import (
    ConstantActionAgent,
    EpisodeMeasure,
    dropout_spread_stats,
    measure_episodes,
    root_mc_probe,
    value_return_by_outcome,
)
from hyplan.metrics.aggregate import mean_interval, wilson_interval
from hyplan.models.navppo import NavPPO


def _untrained(seed: int) -> NavPPO:
    torch.manual_seed(seed)
    net = NavPPO()
    net.eval()
    net.set_mc_dropout(False)
    return net


def _reference_rows(
    sim: Simulator, reward: RewardConfig
) -> list[tuple[str, object, object, RewardConfig | None]]:
    """The untrained initialisations (greedy, torch seeds 0-4) and always-accelerate."""
    rows: list[tuple[str, object, object, RewardConfig | None]] = [
        (f"untrained_seed{s}", LearnerAgent(_untrained(s), "navppo", sim.config, sample=False),
         None, reward)
        for s in range(5)
    ]  # fmt: skip
    rows.append(("always_accelerate", ConstantActionAgent(sim), None, reward))
    return rows


def _bootstrap_r(eps: list[EpisodeMeasure], reps: int = 1000, seed: int = 0) -> list[float]:
    """95 % interval of the Pearson r(V, G) by resampling whole episodes."""
    rng = np.random.default_rng(seed)
    v = [e.values for e in eps]
    g = [e.returns for e in eps]
    rs = []
    for _ in range(reps):
        idx = rng.integers(0, len(eps), len(eps))
        vv, gg = np.concatenate([v[i] for i in idx]), np.concatenate([g[i] for i in idx])
        ok = np.isfinite(vv)
        if ok.sum() > 2:
            rs.append(float(np.corrcoef(vv[ok], gg[ok])[0, 1]))
    return [float(np.quantile(rs, 0.025)), float(np.quantile(rs, 0.975))] if rs else []


def summarise(eps: list[EpisodeMeasure]) -> dict[str, object]:
    n = len(eps)
    out: dict[str, object] = {"episodes": n}
    m, ci = mean_interval([e.ret for e in eps])
    out["ret"], out["ret_ci"] = m, list(ci)
    m, ci = mean_interval([e.ret_g for e in eps])
    out["ret_g"], out["ret_g_ci"] = m, list(ci)
    for k in ("crash", "near_miss", "goal"):
        c = sum(bool(getattr(e, k)) for e in eps)
        out[k], out[f"{k}_ci"] = c / max(n, 1), list(wilson_interval(c, n))
    speeds = [e.entry_speed for e in eps if e.entry_speed is not None]
    m, ci = mean_interval(speeds)
    out["entry_episodes"], out["entry_speed"], out["entry_speed_ci"] = len(speeds), m, list(ci)
    v = np.concatenate([e.values for e in eps]) if eps else np.zeros(0)
    g = np.concatenate([e.returns for e in eps]) if eps else np.zeros(0)
    ok = np.isfinite(v)
    out["decisions"] = len(v)
    if ok.sum() > 2:
        out["value_return_r"] = float(np.corrcoef(v[ok], g[ok])[0, 1])
        out["value_return_r_ci"] = _bootstrap_r(eps)
        crash = np.concatenate([np.full(len(e.values), e.crash) for e in eps])
        goal = np.concatenate([np.full(len(e.values), e.goal) for e in eps])
        out["by_outcome"] = value_return_by_outcome(v, g, crash, goal)
    mu = np.concatenate([e.mc_mean for e in eps]) if eps else np.zeros(0)
    if mu.size:
        sd = np.concatenate([e.mc_std for e in eps])
        crash = np.concatenate([np.full(len(e.mc_mean), e.crash) for e in eps])
        out["mc_dropout"] = dropout_spread_stats(mu, sd, g, crash)
        out["mc_mean_return_r"] = float(np.corrcoef(mu, g)[0, 1])
    return out


def paired_diff(a: list[EpisodeMeasure], b: list[EpisodeMeasure]) -> dict[str, list[float]]:
    """Mean and 95 % interval of the per-scene return differences a - b (same scenes),
    under the evaluation reward (``ret``) and under the training reward (``ret_g``)."""
    assert [e.scene_id for e in a] == [e.scene_id for e in b]
    out = {}
    for key in ("ret", "ret_g"):
        m, ci = mean_interval([getattr(x, key) - getattr(y, key) for x, y in zip(a, b)])
        out[key] = [m, *ci]
    return out


def _fmt(v: object, ci: object = None, pct: bool = False) -> str:
    if not isinstance(v, float) or math.isnan(v):
        return "-"
    s = 100.0 if pct else 1.0
    txt = f"{s * v:.1f}" if pct else f"{v:.3f}"
    if isinstance(ci, list) and len(ci) == 2 and all(math.isfinite(c) for c in ci):
        txt += f" [{s * ci[0]:.1f}, {s * ci[1]:.1f}]" if pct else f" [{ci[0]:.3f}, {ci[1]:.3f}]"
    return txt


def table(summary: dict[str, dict[str, object]]) -> str:
    head = ("| method | episodes | return (evaluation reward) | return (training reward) | "
            "crash % | near miss % | goal % | lane-entry speed m/s (episodes) | r(V, G) |\n"
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows = [head]
    for name, s in summary.items():
        rows.append(
            f"| {name} | {s['episodes']} | {_fmt(s['ret'], s['ret_ci'])} | "
            f"{_fmt(s['ret_g'], s['ret_g_ci'])} | "
            f"{_fmt(s['crash'], s['crash_ci'], True)} | "
            f"{_fmt(s['near_miss'], s['near_miss_ci'], True)} | "
            f"{_fmt(s['goal'], s['goal_ci'], True)} | "
            f"{_fmt(s['entry_speed'], s['entry_speed_ci'])} ({s['entry_episodes']}) | "
            f"{_fmt(s.get('value_return_r'), s.get('value_return_r_ci'))} |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "group", choices=["learners", "references", "untrained-sampled", "hyplan", "summary"]
    )
    ap.add_argument("out", type=Path)
    ap.add_argument("--per-family", type=int, default=20)
    ap.add_argument("--navppo", default=None)
    ap.add_argument("--nava2c", default=None)
    ap.add_argument("--hyplan", default=None)
    ap.add_argument("--name", default="hyplan")
    ap.add_argument("--kind", default="hyplan", choices=["hyplan", "navppo"],
                    help="hyplan: the checkpoint's method (navppo: NavPPO's critic as "
                         "HyPlan's, as a warm start would begin)")
    ap.add_argument("--max-trials", type=int, default=None,
                    help="hyplan: a trial cap (with a 1 s budget that does not bind): "
                         "load-independent; default: 0.1 s wall-clock, no cap")
    ap.add_argument("--only-trained", action="store_true",
                    help="learners: the trained networks only (no untrained, no accelerate)")
    ap.add_argument("--methods", default="navppo,nava2c",
                    help="learners: which trained networks (comma-separated)")
    ap.add_argument("--sampled-only", action="store_true",
                    help="learners: the sampled rows only (as evaluated), not the greedy ones")
    ap.add_argument("--tag", default="",
                    help="learners: suffix of the rows' names (another checkpoint's rows)")
    args = ap.parse_args()
    if args.group == "summary":
        write_summary(args.out)
        return
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    sim = Simulator()
    pool = scenes(None, "calibration", limit=args.per_family)
    agents: list[tuple[str, object, object, RewardConfig | None]] = []
    if args.group != "hyplan":
        # the reward the shipped learners were trained on: every learner-group row's ret_g
        learner_reward = RewardConfig.named(load_network("navppo", args.navppo).train_reward)
    if args.group == "learners":
        for m in args.methods.split(","):
            net = load_network(m, getattr(args, m))
            if not args.sampled_only:
                agents.append((f"{m}_trained{args.tag}",
                               LearnerAgent(net, m, sim.config, sample=False),
                               None, RewardConfig.named(net.train_reward)))  # fmt: skip
            agents.append((f"{m}_trained_sampled{args.tag}",
                           LearnerAgent(net, m, sim.config, sample=True, seed=0), None,
                           RewardConfig.named(net.train_reward)))  # fmt: skip
        if not args.only_trained:
            agents += _reference_rows(sim, learner_reward)
    elif args.group == "references":
        agents += _reference_rows(sim, learner_reward)
    elif args.group == "untrained-sampled":
        for s in range(5):
            agents.append((f"untrained_seed{s}_sampled", LearnerAgent(
                _untrained(s), "navppo", sim.config, sample=True, seed=0), None,
                learner_reward))  # fmt: skip
    else:
        net = load_network(args.kind, args.hyplan)
        budget = 0.1 if args.max_trials is None else 1.0
        cfg = HyPlanConfig.for_training(num_scenarios=100, time_budget_s=budget,
                                        max_trials=args.max_trials, sample_action=False)
        agents.append((args.name, HyPlanAgent(net, cfg, sim.config), root_mc_probe(10),
                       RewardConfig.named(net.train_reward)))  # fmt: skip
    for name, agent, probe, g_reward in agents:
        t0 = time.time()
        path = args.out / f"{name}.jsonl"
        with path.open("w") as f:
            measure_episodes(
                agent, pool, sim, mc_probe=probe, g_reward=g_reward,  # type: ignore[arg-type]
                progress=lambda e, f=f: (f.write(json.dumps(e.row()) + "\n"), f.flush()),
            )  # fmt: skip
        print(name, f"{time.time() - t0:.0f} s", flush=True)
    write_summary(args.out)


def _load(path: Path) -> list[EpisodeMeasure]:
    out = []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        out.append(EpisodeMeasure(
            r["scene_id"], r["family"], r["ret"], r["crash"], r["near_miss"], r["goal"],
            r["entry_speed"], np.asarray(r["values"], float), np.asarray(r["returns"], float),
            np.asarray(r["mc_mean"], float), np.asarray(r["mc_std"], float), r["ret_g"],
        ))  # fmt: skip
    return out


def write_summary(folder: Path) -> None:
    """``summary.json`` and ``summary.md`` from every ``*.jsonl`` of ``folder``; the
    trained rows get paired return differences against every untrained / reference row
    run on the same scenes."""
    results = {p.stem: _load(p) for p in sorted(folder.glob("*.jsonl"))}
    summary = {name: summarise(eps) for name, eps in results.items()}
    for m in [k for k in results if "_trained" in k]:
        summary[m]["return_minus"] = {
            o: paired_diff(results[m], results[o]) for o in results
            if "_trained" not in o and [e.scene_id for e in results[o]]
            == [e.scene_id for e in results[m]]
        }  # fmt: skip
    (folder / "summary.json").write_text(json.dumps(summary, indent=1))
    md = table(summary) + "\n" + diff_table(summary)
    (folder / "summary.md").write_text(md)
    print(md)


def diff_table(summary: dict[str, dict[str, object]]) -> str:
    """The trained rows' paired return differences, one line per (trained, other)."""
    rows = ["| trained | minus | return difference, evaluation reward | "
            "return difference, training reward |", "|---|---|---:|---:|"]
    for name, s in summary.items():
        for other, d in dict(s.get("return_minus", {})).items():  # type: ignore[arg-type]
            rows.append(f"| {name} | {other} | {_fmt(d['ret'][0], d['ret'][1:])} | "
                        f"{_fmt(d['ret_g'][0], d['ret_g'][1:])} |")
    return "\n".join(rows) + "\n" if len(rows) > 2 else ""


if __name__ == "__main__":
    main()
