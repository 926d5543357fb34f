"""MCAP recording of training episodes (``out_dir/episodes``, one file per episode).

A collected episode is written as what the agent observed: the exo states are the
observed positions (the rest of the exo state is not in the tensordict). The learners
record on every backend (their batches carry each slot's scene, ``"train_scene"``, and
the learner keeps an episode's steps until it ends); HyPlan with one collector only (with
several workers the scene of its episodes is not known to the learner).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tensordict import TensorDictBase

from envs.scenarios import Scene
from envs.sim import Simulator
from envs.state import AgentKind
from hyplan.agents.base import PlannerRecord, StepRecord
from hyplan.agents.loop import layout_record
from hyplan.checkpoint import config_to_dict
from hyplan.keys import PLANNER_PI_KEY, PLANNER_STATS, planner_stat_key
from hyplan.learning.config import TrainConfig
from hyplan.recording import RunWriter
from hyplan.version import code_version

__all__: list[str] = []  # used by hyplan.learning.loop only


def _episode_recorder(config: TrainConfig, run_dir: Path) -> RunWriter | None:
    """The run's episode writer, or None when not recording (or HyPlan with workers)."""
    if not config.record or (not config.batched and config.num_collectors != 1):
        return None
    return RunWriter(
        run_dir / "episodes",
        {"code_version": code_version(), "config": config_to_dict(config),
         "methods": [f"{config.method}-train"], "split": config.split, "seed": config.seed},
        exist_ok=True, pedestrian_kinds={int(AgentKind.PEDESTRIAN)},
    )  # fmt: skip


def _record_episode(run: RunWriter, ep: TensorDictBase, scene: Scene, config: TrainConfig) -> None:
    """One collected training episode ``ep`` ``[T]`` to MCAP, as the evaluation's
    :class:`~hyplan.agents.base.StepRecord` per decision."""
    nxt = ep.get("next")

    def arr(td: TensorDictBase, key: str) -> np.ndarray:
        return td.get(key).detach().cpu().numpy()

    keys = set(ep.keys())
    ego, acc, steer = arr(nxt, "ego"), arr(ep, "acc"), arr(ep, "steer").reshape(-1)
    pos, vis, kind = arr(nxt, "exo_pos"), arr(nxt, "exo_visible"), arr(nxt, "exo_kind")
    seen_ped = arr(ep, "exo_visible") & (arr(ep, "exo_kind") == int(AgentKind.PEDESTRIAN))
    t0, t1 = arr(ep, "time_s").reshape(-1), arr(nxt, "time_s").reshape(-1)
    rc, ev = nxt.get("reward_components"), nxt.get("events")
    comps = {k: arr(rc, k).reshape(-1) for k in list(rc.keys())}
    events = {k: arr(ev, k).reshape(-1) for k in list(ev.keys())}
    images = arr(ep, "intention_image") if "intention_image" in keys else None
    stats = {name: arr(ep, planner_stat_key(f)).reshape(-1)
             for name, f in PLANNER_STATS.items() if planner_stat_key(f) in keys}  # fmt: skip
    pi = arr(ep, PLANNER_PI_KEY) if PLANNER_PI_KEY in keys else None
    nan = np.full(pos.shape[1], np.nan)
    meta = {"method": f"{config.method}-train", "scene_id": scene.scene_id,
            "scenario": scene.family, "split": scene.split, "seed": config.seed}  # fmt: skip
    with run.episode(meta, overwrite=True) as writer:
        writer.write_scene(layout_record(scene, Simulator()))
        for t in range(ego.shape[0]):
            planner = None
            if stats:
                planner = PlannerRecord(
                    stats={k: float(v[t]) for k, v in stats.items()},
                    pi=None if pi is None else pi[t],  # type: ignore[arg-type]
                )
            rec = StepRecord(
                t_s=float(t0[t]),
                t_end_s=float(t1[t]),
                ego=dict(zip(("x", "y", "yaw", "speed", "steer"), ego[t, :5], strict=True)),
                exo={"x": pos[t, :, 0], "y": pos[t, :, 1], "yaw": nan, "speed": nan,
                     "kind": kind[t], "present": vis[t], "visible": vis[t]},
                acc=int(acc[t]),
                steer=float(steer[t]),
                reward={k: float(v[t]) for k, v in comps.items()},
                events={k: bool(v[t]) for k, v in events.items()},
                ped_visible=bool(seen_ped[t].any()),
                image=None if images is None else images[t],
                planner=planner,
            )  # fmt: skip
            writer.write_step(rec.t_s, rec.as_mapping())
