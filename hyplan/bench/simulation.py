"""Speed benchmarks behind ``hyplan bench``: the simulator and env, recording, IS-DESPOTp.

:func:`bench_env` times the simulator (both backends, 1 and 64 scenes, 1,500 particles),
the TorchRL env and the intention image; :func:`bench_perception` the perception pipeline
as training runs it (one pipeline per env slot); the planning-effort benchmark of IS-DESPOTp
(paper Table II; REFERENCE.md section 1) follows. :func:`bench_render` times the search
nodes' intention images, one ``render`` per node against one ``render_batch`` call.

:func:`bench_planner` drives IS-DESPOTp episodes on a few test scenes and reports, over the
decisions in which a pedestrian is observed (the benchmark's definition of execution time):
planning time PT p50/p95, BNN, PTN, PTD, hybrid A* replanning time, belief-update time and
the share of the decision time spent in each phase. It returns numbers; the CLI prints them.

Trees of the paper's size are timed directly: :func:`bench_paper_trees` runs the same
episodes with ``max_belief_nodes = 543`` (the paper's IS-DESPOTp BNN) and a budget that does
not bind, and reports PT over the decisions whose search stopped at that size.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np

from envs.scenarios import parse_scene_id
from envs.sim import Simulator
from hyplan.agents.despot import DespotAgent, DespotAgentConfig
from hyplan.agents.loop import run_episode, warm_up
from planners.search import DespotConfig

__all__ = [
    "DEFAULT_BENCH_SCENES",
    "bench_env",
    "bench_paper_trees",
    "bench_perception",
    "bench_planner",
    "bench_render",
]

PAPER_BNN = 543  # IS-DESPOTp belief nodes per decision in the paper's Table II
DEFAULT_BENCH_SCENES: tuple[str, ...] = ("S1/test/0400", "S3/test/0400", "S4/test/0700")


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _episodes(
    agent: DespotAgent, scenes: tuple[str, ...], rounds: int, enough: Callable[[], bool]
) -> Iterator[list[dict[str, Any]]]:
    """The search records of episodes of ``scenes`` in turn (at most ``rounds`` times
    each, through the one episode loop), until ``enough()`` holds before the next one."""
    sim = Simulator(agent.sim.config)
    for sid in scenes * max(1, rounds):
        if enough():
            return
        records: list[dict[str, Any]] = []
        run_episode(sim, parse_scene_id(sid), agent,
                    on_step=lambda rec, dec, r=records: r.append(dec.info))  # fmt: skip
        yield records


def bench_planner(
    n_decisions: int = 60,
    scenes: tuple[str, ...] = DEFAULT_BENCH_SCENES,
    num_scenarios: int = 500,
    time_budget_s: float = 0.1,
    max_trials: int | None = None,
    seed: int = 0,
) -> dict[str, float]:
    """Benchmark IS-DESPOTp decisions.

    Episodes of ``scenes`` are run in turn until ``n_decisions`` decisions with an observed
    pedestrian have been collected (the last episode still runs to its end).

    Args:
        n_decisions: decisions with an observed pedestrian to collect.
        scenes: scene ids to drive.
        num_scenarios: K.
        time_budget_s: search budget per decision.
        max_trials: trial cap (with a large budget: a fixed tree size per decision).
        seed: the agent's seed.

    Returns:
        A flat dict: ``pt_ms_p50``, ``pt_ms_p95``, ``decision_ms_p50``, ``decision_ms_p95``,
        ``bnn_mean``, ``bnn_p50``, ``ptn_mean``, ``ptd_mean``, ``obf_mean``,
        ``astar_replan_ms_p50``, ``astar_replan_ms_p95``, ``astar_replans``,
        ``belief_ms_p50``, ``belief_ms_p95``, ``share_search``, ``share_bounds``,
        ``share_belief``, ``share_path``, ``share_other``, ``decisions``,
        ``big_tree_decisions`` (BNN >= 543) and ``pt_ms_per_paper_tree_p50`` (their PT
        scaled to 543 nodes); over every search of the episodes (a pedestrian observed or
        not): ``searches``, ``pt_ms_max``, ``pt_overrun_ms_max`` (the largest PT minus the
        budget, negative when every search ended early) and ``pt_overrun_5pct_share``
        (the share of searches whose PT exceeded the budget by more than 5 %). The
        overrun is measured here, under the machine's real load; the test suite checks
        the budget rule itself on a controlled clock (tests/planners/test_search_budget.py).
    """
    base = DespotAgentConfig()
    cfg = replace(
        base,
        search=DespotConfig(
            num_scenarios=num_scenarios, time_budget_s=time_budget_s, max_trials=max_trials
        ),
        seed=seed,
    )
    agent = DespotAgent("isdespotp", cfg)
    # Kernels compiled / loaded before the first timed search (measured without it: the
    # first search took 932 ms against the 0.1 s budget, the overrun figure's maximum).
    warm_up(agent, parse_scene_id(scenes[0]), Simulator(agent.sim.config))
    pt, dec, bnn, ptn, ptd, obf, astar, bel = [], [], [], [], [], [], [], []
    pt_all: list[float] = []  # every search, for the overrun of the budget
    t_search = t_bounds = t_belief = t_path = t_total = 0.0
    for records in _episodes(agent, scenes, n_decisions, lambda: len(pt) >= n_decisions):
        for rec in records:
            stats = rec.get("stats")
            timings = rec.get("perception_ms") or {}
            assert isinstance(timings, dict)
            if rec.get("replanned"):
                astar.append(float(timings.get("path", 0.0)))
            if isinstance(stats, dict):
                pt_all.append(float(stats["pt_ms"]))
            if not isinstance(stats, dict) or len(pt) >= n_decisions:
                continue
            paths = rec.get("exo_paths")
            if paths is None or not np.isfinite(np.asarray(paths)).any():
                continue  # no pedestrian observed
            pt.append(float(stats["pt_ms"]))
            dec.append(float(rec["decision_ms"]))  # type: ignore[arg-type]
            bnn.append(float(stats["bnn"]))
            ptn.append(float(stats["ptn"]))
            ptd.append(float(stats["ptd"]))
            obf.append(float(stats["obf"]))
            bel.append(float(rec["belief_ms"]))  # type: ignore[arg-type]
            t_bounds += float(stats["bounds_ms"])
            t_search += float(stats["pt_ms"]) - float(stats["bounds_ms"])
            t_belief += float(rec["belief_ms"])  # type: ignore[arg-type]
            t_path += float(timings.get("path", 0.0))
            t_total += float(rec["decision_ms"])  # type: ignore[arg-type]
    total = max(t_total, 1e-12)
    # Time a paper-sized tree takes: PT scaled to 543 nodes over the decisions whose tree
    # grew at least that large (the rest closed their bound gap earlier).
    big = [p * PAPER_BNN / n for p, n in zip(pt, bnn, strict=True) if n >= PAPER_BNN]
    budget_ms = time_budget_s * 1e3
    return {
        "searches": float(len(pt_all)),
        "pt_ms_max": max(pt_all, default=float("nan")),
        "pt_overrun_ms_max": max(pt_all, default=float("nan")) - budget_ms,
        "pt_overrun_5pct_share": (
            float(np.mean(np.asarray(pt_all) > 1.05 * budget_ms)) if pt_all else float("nan")
        ),
        "big_tree_decisions": float(len(big)),
        "pt_ms_per_paper_tree_p50": _pct(big, 50),
        "decisions": float(len(pt)),
        "pt_ms_p50": _pct(pt, 50),
        "pt_ms_p95": _pct(pt, 95),
        "decision_ms_p50": _pct(dec, 50),
        "decision_ms_p95": _pct(dec, 95),
        "bnn_mean": float(np.mean(bnn)) if bnn else float("nan"),
        "bnn_p50": _pct(bnn, 50),
        "ptn_mean": float(np.mean(ptn)) if ptn else float("nan"),
        "ptd_mean": float(np.mean(ptd)) if ptd else float("nan"),
        "obf_mean": float(np.mean(obf)) if obf else float("nan"),
        "astar_replans": float(len(astar)),
        "astar_replan_ms_p50": _pct(astar, 50),
        "astar_replan_ms_p95": _pct(astar, 95),
        "belief_ms_p50": _pct(bel, 50),
        "belief_ms_p95": _pct(bel, 95),
        "share_search": t_search / total,
        "share_bounds": t_bounds / total,
        "share_belief": t_belief / total,
        "share_path": t_path / total,
        "share_other": max(0.0, 1.0 - (t_search + t_bounds + t_belief + t_path) / total),
    }


def bench_paper_trees(
    n_decisions: int = 40,
    scenes: tuple[str, ...] = DEFAULT_BENCH_SCENES,
    num_scenarios: int = 500,
    num_nodes: int = PAPER_BNN,
    seed: int = 0,
) -> dict[str, float]:
    """PT of IS-DESPOTp searches that build trees of ``num_nodes`` belief nodes.

    Every search runs until its tree holds ``num_nodes`` nodes (or its bound gap closes,
    or 10 s pass); only the decisions stopped by the node limit are counted, until
    ``n_decisions`` of them (episodes of ``scenes`` in turn).

    Returns:
        ``paper_tree_decisions``, ``paper_tree_pt_ms_p50`` / ``_p95``, ``paper_tree_bnn_mean``,
        ``paper_tree_ptn_mean``, ``paper_tree_ptd_mean``, ``paper_tree_nnet_ms_p50``.
    """
    base = DespotAgentConfig()
    search_cfg = DespotConfig(
        num_scenarios=num_scenarios, time_budget_s=10.0, max_belief_nodes=num_nodes
    )
    agent = DespotAgent("isdespotp", replace(base, search=search_cfg, seed=seed))
    pt, bnn, ptn, ptd, nnet = [], [], [], [], []
    for records in _episodes(agent, scenes, n_decisions, lambda: len(pt) >= n_decisions):
        for rec in records:
            stats = rec.get("stats")
            if not isinstance(stats, dict) or len(pt) >= n_decisions:
                continue
            if stats.get("stop_reason") != "node_limit":
                continue
            pt.append(float(stats["pt_ms"]))
            bnn.append(float(stats["bnn"]))
            ptn.append(float(stats["ptn"]))
            ptd.append(float(stats["ptd"]))
            nnet.append(float(stats["bounds_ms"]))  # time in the bound callbacks
    return {
        "paper_tree_decisions": float(len(pt)),
        "paper_tree_pt_ms_p50": _pct(pt, 50),
        "paper_tree_pt_ms_p95": _pct(pt, 95),
        "paper_tree_bnn_mean": float(np.mean(bnn)) if bnn else float("nan"),
        "paper_tree_ptn_mean": float(np.mean(ptn)) if ptn else float("nan"),
        "paper_tree_ptd_mean": float(np.mean(ptd)) if ptd else float("nan"),
        "paper_tree_nnet_ms_p50": _pct(nnet, 50),
    }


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


PERCEPTION_STAGES: tuple[str, ...] = ("predict", "costmap", "path", "steer", "image", "total")


def bench_perception(
    num_scenes: int = 32,
    steps: int = 40,
    warmup_steps: int = 20,
    pool_size: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """Time of :meth:`planners.pipeline.PerceptionPipeline.perceive` as training runs it.

    A :class:`~hyplan.perception.PerceptionTransform` on a ``num_scenes``-slot ``CTS2Env``
    over the first ``pool_size`` train scenes (shuffled, seeded), always accelerating and
    steering with the planned steering, one torch thread. After ``warmup_steps`` untimed
    steps (compilation, static layers, heuristic grids), each of the next ``steps`` steps
    samples the latest perception of every slot (for a slot that the step reset, the reset's
    perception). Returns mean / p50 / p90 ms of each stage of ``Perception.timings_ms``
    (``perceive_<stage>_ms_<stat>``), the share of decisions that replanned, the decision
    count and the decisions per second of one core that the mean implies.
    """
    import torch
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    from envs import CTS2Env, scenes
    from envs.actions import Action
    from hyplan.perception import PLANNED_STEER_KEY, PerceptionTransform

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        perception = PerceptionTransform()
        env = TransformedEnv(
            CTS2Env(scene_pool=scenes(None, "train")[:pool_size], num_scenes=num_scenes,
                    shuffle=True, seed=seed),
            Compose(InitTracker(), perception),
        )  # fmt: skip
        acc = torch.full((num_scenes,), int(Action.ACCELERATE), dtype=torch.int64)
        td = env.reset()
        samples: dict[str, list[float]] = {k: [] for k in PERCEPTION_STAGES}
        replans = 0
        for step in range(warmup_steps + steps):
            td.set("acc", acc.clone())
            td.set("steer", td[PLANNED_STEER_KEY].clone())
            _, td = env.step_and_maybe_reset(td)
            if step < warmup_steps:
                continue
            for p in perception.last:
                assert p is not None
                for k in PERCEPTION_STAGES:
                    samples[k].append(p.timings_ms[k])
                replans += p.replanned
    finally:
        torch.set_num_threads(threads)
    out: dict[str, float] = {}
    for k, v in samples.items():
        out[f"perceive_{k}_ms_mean"] = float(np.mean(v))
        out[f"perceive_{k}_ms_p50"] = _pct(v, 50)
        out[f"perceive_{k}_ms_p90"] = _pct(v, 90)
    n = len(samples["total"])
    out["perceive_replan_share"] = replans / n
    out["perceive_decisions"] = float(n)
    out["perceive_decisions_per_s_per_core"] = 1e3 / out["perceive_total_ms_mean"]
    return out


def _render_nodes(m: int, num_exo: int, rng: np.random.Generator) -> dict[str, Any]:
    """``render_batch`` arguments of m belief nodes on S3, as HyPlan's critic builds them.

    The ego drives along the road near x = 50 m; ``num_exo`` pedestrians (some of them
    masked out, as unobserved agents are) within 35 m, with constant-velocity paths of 12
    steps at 0.25 s; the past (8 points) and the plan (60 points) are shared.
    """
    from envs.scenarios import PEDESTRIAN_SIZE_M

    poses = np.stack([50.0 + rng.uniform(0, 4, m), rng.normal(0, 0.3, m),
                      rng.normal(0, 0.05, m)], axis=1)  # fmt: skip
    ex = np.stack([poses[:, None, 0] + rng.uniform(-5, 35, (m, num_exo)),
                   rng.uniform(-8, 8, (m, num_exo)),
                   rng.uniform(-np.pi, np.pi, (m, num_exo))], axis=-1)  # fmt: skip
    boxes = np.zeros((m, num_exo, 5))
    boxes[..., :3] = ex
    boxes[..., 3:] = PEDESTRIAN_SIZE_M
    steps = np.arange(1, 13)[:, None] * 0.25
    speed = rng.uniform(0, 2, (m, num_exo, 1))
    vel = np.stack([np.cos(ex[..., 2]), np.sin(ex[..., 2])], -1) * speed
    past = np.stack([np.linspace(40.0, 49.0, 8), np.zeros(8)], axis=1)
    return {
        "ego_poses": poses,
        "exo_boxes": boxes,
        "exo_mask": rng.random((m, num_exo)) < 0.9,
        "exo_paths": ex[..., None, :2] + steps * vel[..., None, :],
        "ego_past": past,
        "ego_now": poses[:, :2],
        "ego_plan": np.stack([np.linspace(50.0, 80.0, 60), np.zeros(60)], axis=1),
    }


def bench_render(
    min_s: float = 1.0, sizes: tuple[int, ...] = (16, 64), num_exo: int = 6, seed: int = 0
) -> dict[str, float]:
    """Intention images of search nodes: ``render`` per node vs one ``render_batch`` call.

    For each m in ``sizes``, m nodes of :func:`_render_nodes` are drawn both ways in this
    one run. Returns ``render_<m>_nodes_ms_per_node``, ``render_batch_<m>_nodes_ms_per_node``
    and their ratio ``render_batch_<m>_nodes_speedup``, plus ``render_batch_exact`` (1.0
    when the batch equals the per-node images pixel for pixel).
    """
    from envs import IntentionRenderer

    r = IntentionRenderer()
    rng = np.random.default_rng(seed)
    out: dict[str, float] = {}
    exact = True
    for m in sizes:
        kw = _render_nodes(m, num_exo, rng)
        mask = kw["exo_mask"]
        single = [
            (kw["ego_poses"][j], kw["exo_boxes"][j][mask[j]], kw["exo_paths"][j][mask[j]],
             np.concatenate([kw["ego_past"], kw["ego_now"][j : j + 1]]))
            for j in range(m)
        ]  # fmt: skip

        def per_node(nodes=single, plan=kw["ego_plan"]) -> list[np.ndarray]:
            return [
                r.render("S3", pose, exo_boxes=b, exo_paths=p, ego_past=past,
                         ego_plan=plan)
                for pose, b, p, past in nodes
            ]  # fmt: skip

        def batch(kw=kw) -> np.ndarray:
            return r.render_batch("S3", **kw)

        exact &= bool(np.array_equal(np.stack(per_node()), batch()))
        t_one = _time_per_call(per_node, min_s) / m
        t_batch = _time_per_call(batch, min_s) / m
        one = out[f"render_{m}_nodes_ms_per_node"] = 1e3 * t_one
        many = out[f"render_batch_{m}_nodes_ms_per_node"] = 1e3 * t_batch
        out[f"render_batch_{m}_nodes_speedup"] = one / many
    out["render_batch_exact"] = float(exact)
    return out
