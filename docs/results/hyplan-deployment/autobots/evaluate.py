"""AutoBots against constant velocity on the calibration split: ADE / FDE with 95 % scene
bootstrap intervals, the per-call time, and the figures of README.md.

    .venv/bin/python docs/results/hyplan-deployment/autobots/evaluate.py [--limit N]

Writes ``results.json``, ``errors.png``, ``error_by_step.png`` and ``examples.png`` beside
this file. The windows are recorded by :func:`hyplan.learning.autobots.record_windows`
(the training data's drivers, seed 1) on the calibration scenes; errors are those of the
deployed predictor (:func:`hyplan.learning.autobots.window_errors`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from envs.state import AgentKind
from hyplan.learning.autobots import Windows, record_windows, window_errors
from hyplan.models.autobots import SHIPPED_CHECKPOINT, load_autobots
from planners.path.autobots import AutobotsPredictor
from planners.path.prediction import (
    ConstantVelocityPredictor,
    PredictionContext,
    velocity_from_history,
)

HERE = Path(__file__).resolve().parent
BOOTSTRAP = 2000


def scene_bootstrap(
    values: np.ndarray, scene: np.ndarray, rng: np.random.Generator
) -> tuple[float, float, float]:
    """Mean and 95 % interval of ``values`` by resampling whole scenes (windows of one
    scene are correlated)."""
    ids, inv = np.unique(scene, return_inverse=True)
    sums = np.bincount(inv, weights=values, minlength=len(ids))
    counts = np.bincount(inv, minlength=len(ids)).astype(float)
    w = rng.multinomial(len(ids), np.full(len(ids), 1.0 / len(ids)), size=BOOTSTRAP)
    means = (w @ sums) / np.maximum(w @ counts, 1.0)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(values.mean()), float(lo), float(hi)


def groups(w: Windows) -> dict[str, np.ndarray]:
    """``[M, A]`` masks of the reported subsets."""
    ped = w.target & (w.kind == AgentKind.PEDESTRIAN)
    return {
        "all": w.target,
        "pedestrians": ped,
        "cars": w.target & (w.kind == AgentKind.CAR),
        "starting pedestrians": w.starts,
    }


def table(w: Windows, err: dict[str, np.ndarray], seed: int = 0) -> dict[str, dict]:
    rng = np.random.default_rng(seed)
    scene = np.broadcast_to(w.scene[:, None], w.target.shape)
    out: dict[str, dict] = {}
    for name, mask in groups(w).items():
        row: dict[str, object] = {"n": int(mask.sum()), "scenes": len(np.unique(scene[mask]))}
        if mask.sum() == 0:
            out[name] = row
            continue
        for metric in ("ade", "fde"):
            for method in ("cv", "ab"):
                row[f"{metric}_{method}"] = scene_bootstrap(err[f"{metric}_{method}"][mask],
                                                            scene[mask], rng)  # fmt: skip
            diff = err[f"{metric}_ab"][mask] - err[f"{metric}_cv"][mask]
            row[f"{metric}_ab_minus_cv"] = scene_bootstrap(diff, scene[mask], rng)
        out[name] = row
    return out


def per_call_ms(predictor: AutobotsPredictor, calls: int = 300) -> dict[str, float]:
    """Median ``predict`` time of a typical decision: S1's pedestrian seen for 8 decisions,
    the ego's 8 last positions, the oncoming-car slot empty; the deployed (traced) call,
    the eager one and constant velocity."""
    hist = np.zeros((8, 2, 2))
    hist[:, 0] = [60.0, -6.0]
    vis = np.zeros((8, 2), bool)
    vis[:, 0] = True
    ego = np.stack([np.array([30.0 + 2.0 * i, 0.0]) for i in range(8)])
    ctx = PredictionContext(hist, vis, ego, 0.0, 8.0, 0.25)
    pos, vel, visible = hist[-1], np.zeros((2, 2)), vis[-1]
    res = {}
    eager = AutobotsPredictor(predictor.model, traced=False)
    for name, pred in (("autobots", predictor), ("autobots_eager", eager),
                       ("cv", ConstantVelocityPredictor())):  # fmt: skip
        for _ in range(20):
            pred.predict(pos, vel, visible, 12, 0.25, context=ctx)
        times = []
        for _ in range(calls):
            t0 = time.perf_counter()
            pred.predict(pos, vel, visible, 12, 0.25, context=ctx)
            times.append(1e3 * (time.perf_counter() - t0))
        res[f"{name}_median_ms"] = float(np.median(times))
        res[f"{name}_p90_ms"] = float(np.percentile(times, 90))
    return res


_CV, _AB = (200, 90, 30), (40, 40, 220)  # BGR: constant velocity blue, AutoBots red
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _text(img: np.ndarray, text: str, xy: tuple[int, int], scale: float = 0.4) -> None:
    cv2.putText(img, text, xy, _FONT, scale, (0, 0, 0), 1, cv2.LINE_AA)


def _bar_panel(img: np.ndarray, x0: int, tab: dict, metric: str, names: list[str]) -> None:
    """ADE or FDE bars (mean, 95 % whiskers) of CV and AutoBots per group."""
    h, w, pad = 300, 380, 40
    top = max(tab[n][f"{metric}_{m}"][2] for n in names for m in ("cv", "ab")) * 1.1
    y_of = lambda v: int(pad + (h - 2 * pad) * (1 - v / top))  # noqa: E731
    cv2.line(img, (x0 + pad, y_of(0)), (x0 + w - 10, y_of(0)), (0, 0, 0), 1)
    for tick in np.linspace(0, top, 5)[1:]:
        _text(img, f"{tick:.2f}", (x0 + 2, y_of(tick) + 4), 0.35)
    _text(img, f"{metric.upper()} [m], 95 % scene bootstrap", (x0 + pad, 20), 0.45)
    slot = (w - pad - 10) / len(names)
    for i, n in enumerate(names):
        for j, (m, colour) in enumerate((("cv", _CV), ("ab", _AB))):
            mean, lo, hi = tab[n][f"{metric}_{m}"]
            xa = int(x0 + pad + i * slot + 8 + j * (slot - 16) / 2)
            xb = int(xa + (slot - 16) / 2 - 4)
            cv2.rectangle(img, (xa, y_of(mean)), (xb, y_of(0)), colour, -1)
            xc = (xa + xb) // 2
            cv2.line(img, (xc, y_of(lo)), (xc, y_of(hi)), (0, 0, 0), 1)
        label = n.replace(" pedestrians", " peds")
        _text(img, label, (int(x0 + pad + i * slot + 4), h - 22), 0.35)
        _text(img, f"n={tab[n]['n']}", (int(x0 + pad + i * slot + 4), h - 8), 0.35)


def figures(w: Windows, tab: dict, predictor: AutobotsPredictor) -> None:
    """errors.png (bars), error_by_step.png (error vs prediction time), examples.png."""
    names = [n for n in tab if "ade_cv" in tab[n]]
    img = np.full((322, 780, 3), 255, np.uint8)
    _bar_panel(img, 0, tab, "ade", names)
    _bar_panel(img, 390, tab, "fde", names)
    _text(img, "blue: constant velocity   red: AutoBots   (calibration split)", (40, 316), 0.4)
    cv2.imwrite(str(HERE / "errors.png"), img)

    t = predictor.config.horizon_steps
    ab, cv = _paths(w, predictor)
    steps = 0.25 * np.arange(1, t + 1)
    curves = []
    for mask, dashed in ((w.target, False), (w.starts, True)):
        for pred, colour in ((cv, _CV), (ab, _AB)):
            e = np.linalg.norm(pred - w.future, axis=-1)[mask].mean(axis=0)
            curves.append((e, colour, dashed))
    img = np.full((320, 480, 3), 255, np.uint8)
    pad, hh, ww = 50, 320, 480
    top = max(c[0].max() for c in curves) * 1.1

    def xy(k: float, v: float) -> tuple[int, int]:
        return int(pad + (ww - pad - 20) * k / (t - 1)), int(30 + (hh - 30 - pad) * (1 - v / top))

    for e, colour, dashed in curves:
        pts = [xy(k, v) for k, v in enumerate(e)]
        for a, b in itertools.pairwise(pts):
            if dashed:
                mid = ((a[0] + b[0]) // 2, (a[1] + b[1]) // 2)
                cv2.line(img, a, mid, colour, 2)
            else:
                cv2.line(img, a, b, colour, 2)
    cv2.line(img, xy(0, 0), xy(t - 1, 0), (0, 0, 0), 1)
    for tick in np.linspace(0, top, 5)[1:]:
        _text(img, f"{tick:.1f}", (5, xy(0, tick)[1] + 4), 0.35)
    for k in range(0, t, 2):
        _text(img, f"{steps[k]:.2f}", (xy(k, 0)[0] - 10, hh - pad + 15), 0.35)
    _text(img, "mean displacement error [m] vs prediction time [s]", (pad, 18), 0.45)
    _text(
        img,
        "blue: CV, red: AutoBots; solid: all, dashed: starting pedestrians",
        (pad, hh - 10),
        0.4,
    )
    cv2.imwrite(str(HERE / "error_by_step.png"), img)

    idx = np.argwhere(w.starts)
    rng = np.random.default_rng(3)
    pick = idx[rng.choice(len(idx), size=min(4, len(idx)), replace=False)]
    panels = []
    for i, j in pick:
        pts = {"history": w.rel[i, j, w.valid[i, j]], "truth": w.future[i, j],
               "cv": cv[i, j], "ab": ab[i, j]}  # fmt: skip
        allp = np.concatenate(list(pts.values()))
        span = max(float(np.ptp(allp, axis=0).max()) + 2.0, 4.0)
        lo = 0.5 * (allp.min(axis=0) + allp.max(axis=0)) - 0.5 * span  # centred
        size = 240
        panel = np.full((size + 30, size, 3), 255, np.uint8)
        for name, colour in (("history", (0, 0, 0)), ("truth", (0, 150, 0)), ("cv", _CV),
                             ("ab", _AB)):  # fmt: skip
            p = pts[name]  # ego frame: x (ahead) up, y (left) to the left
            q = [(int(u), int(v)) for u, v in zip(size - size * (p[:, 1] - lo[1]) / span,
                                                  size - size * (p[:, 0] - lo[0]) / span,
                                                  strict=True)]  # fmt: skip
            for a, b in itertools.pairwise(q):
                cv2.line(panel, a, b, colour, 2)
            for c in q:
                cv2.circle(panel, c, 2, colour, -1)
        _text(panel, f"scene {w.scene[i]}, ego {w.ego_speed[i]:.1f} m/s, "
              f"{w.rel[i, j, -1, 0]:.0f} m ahead", (4, size + 20), 0.35)  # fmt: skip
        panels.append(panel)
    img = np.concatenate(panels, axis=1) if panels else np.full((10, 10, 3), 255, np.uint8)
    legend = np.full((24, img.shape[1], 3), 255, np.uint8)
    _text(legend, "ego frame, heading up; black: history, green: truth, blue: CV, "
          "red: AutoBots", (4, 16), 0.4)  # fmt: skip
    cv2.imwrite(str(HERE / "examples.png"), np.concatenate([img, legend]))


def _paths(w: Windows, predictor: AutobotsPredictor) -> tuple[np.ndarray, np.ndarray]:
    """``([M, A, T, 2], [M, A, T, 2])`` ego-frame paths of AutoBots (as deployed) and CV."""
    t = predictor.config.horizon_steps
    m, a, h, _ = w.rel.shape
    vel, _ = velocity_from_history(w.rel.transpose(2, 0, 1, 3).reshape(h, m * a, 2),
                                   w.valid.transpose(2, 0, 1).reshape(h, m * a), 0.25)  # fmt: skip
    steps = 0.25 * np.arange(1, t + 1)
    cv = w.rel[:, :, -1, None] + vel.reshape(m, a, 1, 2) * steps[None, None, :, None]
    ab = np.concatenate([predictor.predict_batch(w.rel[i : i + 2048], w.valid[i : i + 2048],
                                                 w.is_ego[i : i + 2048])
                         for i in range(0, m, 2048)])  # fmt: skip
    few = w.valid.sum(-1) < 2
    ab[few] = cv[few]
    return ab, cv


def main() -> None:
    global HERE
    p = argparse.ArgumentParser()
    p.add_argument("--limit", type=int, default=None, help="calibration scenes per family")
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="AutoBots weights")
    p.add_argument("--out", default=str(HERE), help="folder of the JSON and figures")
    p.add_argument(
        "--windows",
        help="an .npz of Windows fields recorded before (the same "
        "record_windows call) instead of recording them again",
    )
    args = p.parse_args()
    torch.set_num_threads(1)
    HERE = Path(args.out)
    HERE.mkdir(parents=True, exist_ok=True)
    predictor = AutobotsPredictor(load_autobots(args.checkpoint))
    t0 = time.perf_counter()
    if args.windows:
        data = np.load(args.windows)
        w = Windows(**{k: data[k] for k in data.files})
    else:
        w = record_windows("calibration", scenes_per_family=args.limit, seed=1)
    record_s = time.perf_counter() - t0
    err = window_errors(predictor, w)
    tab = table(w, err)
    timing = per_call_ms(predictor)
    figures(w, tab, predictor)
    from hyplan.checkpoint import load_checkpoint

    ckpt = load_checkpoint(args.checkpoint, allow_version_mismatch=True)
    out = {
        "split": "calibration",
        "scenes_per_family": args.limit,
        "windows": len(w),
        "record_s": record_s,
        "checkpoint": {
            "config": ckpt.config,
            "counters": ckpt.counters,
            "train_config": ckpt.extra.get("train_config"),
        },
        "table": tab,
        "per_call": timing,
        "notes": "values are (mean, 2.5 %, 97.5 %) of a 2000-replicate scene bootstrap; "
        "'starting pedestrians': standing at the current decision (moved < 0.01 m in the "
        "last 0.25 s) and > 0.25 m from there 3 s later",
    }
    (HERE / "results.json").write_text(json.dumps(out, indent=1) + "\n")
    for name, row in tab.items():
        print(name, {k: (tuple(round(x, 3) for x in v) if isinstance(v, tuple) else v)
                     for k, v in row.items()})  # fmt: skip
    print(timing)


if __name__ == "__main__":
    main()
