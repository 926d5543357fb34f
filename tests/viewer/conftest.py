"""Recorded episodes for the viewer tests, written with the real EpisodeWriter.

``run_dir`` holds: a 100-step goal episode with a near miss (HyPlan, S1; its layout
records a 4 x 2 m ego and the scene's parameters), a 40-step crash episode (IS-DESPOTp, S3;
a layout without either, as training recordings may be), a truncated copy of the first
(cut inside its last chunk: replayable, no summary), a file of random bytes and an MCAP
file that HyPlan did not write. Each step carries a distinctive intention image (its colour
encodes the step) and a hand-built 15-node planner tree; the HyPlan episode's trees also
carry the deployment planner's optional arrays (L_tr, phi, mu_cal, sd_cal,
closed_by_confidence), the IS-DESPOTp one's do not. ``reactive_file`` (its own folder) is
a reactive agent's episode: no planner, no tree and no intention image.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from hyplan.recording import EpisodeWriter, episode_filename

DT_S = 0.25
EGO_SPEED_MPS = 10.0
PED_X_M = 120.0  # where the pedestrian crosses
N_TREE_NODES = 15
# Hand-built tree: root; 3 actions; 2 observations each; node 4 expands 3 actions; node 10
# has 2 observations. Chosen path 0 -> 1 -> 4 -> 10 -> 13; node 3 blocked, node 6 pruned.
# The root's heaviest children are 2, then 3, then 1 (so a 2-child limit drops node 1 but
# for the chosen path). HyPlan's critic evaluated nodes 10-14 only (phi NaN elsewhere);
# node 12 was closed by confidence.
TREE_PARENT = np.array([-1, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 4, 10, 10])
TREE_DEPTH = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 3, 3, 4, 4])
TREE_ACTION = np.array([-1, 0, 1, 2, 0, 0, 1, 1, 2, 2, 0, 1, 2, 0, 0])
CHOSEN = np.zeros(N_TREE_NODES, bool)
CHOSEN[[0, 1, 4, 10, 13]] = True
TREE_WEIGHT = 1.0 / np.array([1, 5, 2, 2.5, 6, 6, 6, 6, 6, 6, 18, 18, 18, 36, 36])
PHI = np.full(N_TREE_NODES, np.nan)
PHI[10:15] = [0.2, 0.5, 0.9, 0.4, 0.6]
CLOSED_BY_CONFIDENCE = np.arange(N_TREE_NODES) == 12
LAYOUT: dict[str, Any] = {
    # cx, cy, yaw, length, width: a 300 m road along +x, sidewalks, one parked car.
    "rects": [[150.0, 0.0, 0.0, 300.0, 7.0], [150.0, 5.0, 0.0, 300.0, 3.0],
              [150.0, -5.0, 0.0, 300.0, 3.0], [110.0, -2.6, 0.0, 4.5, 1.8]],
    "kinds": [0, 1, 1, 2],
    "kind_names": ["ROAD", "SIDEWALK", "OBSTACLE"],
    "route": [[float(x), -1.75] for x in range(0, 301, 10)],
    "goal": [250.0, -1.75],
}
EGO_SIZE_M = (4.0, 2.0)  # not the default ego: the viewer must draw the recorded size
SCENE_PARAMS: dict[str, Any] = {
    "scene_id": "S1/test/0000", "family": "S1", "split": "test", "index": 0,
    "ped_speed_mps": 1.2, "crossing_distance_m": 30.75, "ped_along_m": PED_X_M,
    "ped_lateral_m": -6.0, "route_length_m": 300.0, "n_parked": 1,
    "parked_along_m": [110.0], "parked_lateral_m": [2.6],
}


def step_image(i: int) -> np.ndarray:
    """A flat colour that encodes the step, with a white bar whose length is i % 84."""
    img = np.zeros((84, 84, 3), np.uint8)
    img[:] = ((i * 7) % 256, 255 - (i * 5) % 256, (i * 11) % 256)
    img[40:44, : i % 84 + 1] = 255
    return img


def tree_for(i: int, confidence: bool = False) -> dict[str, np.ndarray]:
    """Step ``i``'s tree; with ``confidence``, HyPlan's arrays and L = (1-phi) L_tr + phi U."""
    low = -0.1 * TREE_DEPTH - 0.01 * i
    up = low + 1.0 / (1.0 + TREE_DEPTH)
    tree = {
        "parent": TREE_PARENT, "action": TREE_ACTION,
        "obs": np.arange(N_TREE_NODES) % 2, "depth": TREE_DEPTH,
        "L": low, "U": up,
        "weight": TREE_WEIGHT,
        "n_scenarios": np.array([32, 32, 32, 32, 16, 16, 16, 16, 16, 16, 16, 16, 16, 8, 8]),
        "blocked": np.arange(N_TREE_NODES) == 3,
        "pruned": np.arange(N_TREE_NODES) == 6,
        "on_chosen_path": CHOSEN,
    }
    if confidence:
        phi = PHI.astype(np.float32)
        tree.update({
            "L": np.where(np.isfinite(PHI), (1 - PHI) * low + PHI * up, low),
            "L_tr": low.astype(np.float32), "phi": phi,
            "mu_cal": np.where(np.isfinite(PHI), up - 0.05, np.nan).astype(np.float32),
            "sd_cal": np.where(np.isfinite(PHI), 0.1 + 0.01 * np.arange(N_TREE_NODES),
                               np.nan).astype(np.float32),
            "closed_by_confidence": CLOSED_BY_CONFIDENCE,
        })
    return tree


def write_episode(path: Path, meta: dict[str, Any], n_steps: int, end_event: str,
                  near_miss_at: int | None = None, layout: dict[str, Any] | None = None,
                  planner: bool = True, confidence: bool = False) -> Path:
    """An ego at 10 m/s along +x, a pedestrian crossing at x = 120 m, one parked car.

    ``planner``: each step records an image, paths and a planner tree (a reactive agent
    records none of them); ``confidence``: the trees carry HyPlan's optional arrays.
    """
    with EpisodeWriter(path, meta) as w:
        w.write_scene(LAYOUT if layout is None else layout)
        for i in range(n_steps):
            t = i * DT_S
            ex = EGO_SPEED_MPS * t
            ped_y = -6.0 + 1.2 * t
            last = i == n_steps - 1
            events = {"crash": last and end_event == "crash",
                      "goal": last and end_event == "goal",
                      "near_miss": i == near_miss_at}
            step: dict[str, Any] = {
                "ego": {"x": ex, "y": -1.75, "yaw": 0.0, "speed": EGO_SPEED_MPS, "steer": 0.0},
                "exo": {"x": [PED_X_M], "y": [ped_y], "yaw": [np.pi / 2], "speed": [1.2],
                        "kind": [0], "present": [True], "visible": [i % 20 >= 10]},
                "action": {"acc": i % 3, "steer": 0.0},
                "reward": {"speed": -0.01, "goal": 1.0 if events["goal"] else 0.0,
                           "crash": -1.0 if events["crash"] else 0.0},
                "events": events,
                "exec_ms": 20.0 + i,
            }
            if planner:
                paths = {"exo": np.stack([np.full(8, PED_X_M), ped_y + 0.3 * np.arange(8)],
                                         axis=1)[None],
                         "ego": np.stack([ex + 2.0 * np.arange(10), np.full(10, -1.75)], axis=1)}
                stats = {"PT": 10.0, "PTN": 50, "PTD": 4, "BNN": N_TREE_NODES, "OBF": 2.0,
                         "NNET": 3.0}
                step.update(image=step_image(i), paths=paths, planner={
                    "stats": stats, "pi": [0.2, 0.3, 0.5], "tree": tree_for(i, confidence)})
            w.write_step(t, step)
    return path


def _meta(method: str, scene_id: str, seed: int) -> dict[str, Any]:
    scenario, split, _ = scene_id.split("/")
    return {"method": method, "scene_id": scene_id, "scenario": scenario, "split": split,
            "seed": seed, "config": {"perception": {"range_m": 50.0}}, "code_version": "test"}


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("viewer_run")
    goal = write_episode(d / episode_filename("HyPlan", "S1/test/0000", 0),
                         _meta("HyPlan", "S1/test/0000", 0), 100, "goal", near_miss_at=50,
                         layout={**LAYOUT, "ego_size": EGO_SIZE_M, "scene": SCENE_PARAMS},
                         confidence=True)
    write_episode(d / episode_filename("IS-DESPOTp", "S3/test/0001", 1),
                  _meta("IS-DESPOTp", "S3/test/0001", 1), 40, "crash")
    data = goal.read_bytes()
    with open(goal, "rb") as f:
        last = make_reader(f).get_summary().chunk_indexes[-1]  # type: ignore[union-attr]
    cut = last.chunk_start_offset + last.chunk_length // 2  # inside the last chunk
    (d / episode_filename("HyPlan", "S1/test/0002", 2)).write_bytes(data[:cut])
    rng = np.random.default_rng(0)
    (d / "garbage.mcap").write_bytes(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with open(d / "foreign.mcap", "wb") as f:
        writer = Writer(f)
        writer.start()
        sid = writer.register_schema("other.Thing", "jsonschema", b"{}")
        cid = writer.register_channel("/other", "json", sid)
        writer.add_message(cid, log_time=0, publish_time=0, data=b"{}")
        writer.finish()
    return d


@pytest.fixture(scope="session")
def goal_file(run_dir: Path) -> Path:
    return run_dir / episode_filename("HyPlan", "S1/test/0000", 0)


@pytest.fixture(scope="session")
def reactive_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20-step reactive episode: no planner record, so no tree and no image."""
    d = tmp_path_factory.mktemp("viewer_reactive")
    return write_episode(d / episode_filename("reactive", "S1/test/0000", 0),
                         _meta("reactive", "S1/test/0000", 0), 20, "goal", planner=False)


_PORTS = itertools.count(18000 + 8 * (os.getpid() % 1000))


@pytest.fixture()
def free_port() -> int:
    """A fresh starting port per test; viser moves on by itself if it is taken."""
    return next(_PORTS)
