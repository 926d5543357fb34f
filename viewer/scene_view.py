"""The road scene's drawing: layout meshes, route and goal, the ego and its sensor fan,
the agents' boxes, predicted and planned paths, and the camera over it all.

The static parts are added to viser's scene once per episode, into the app's handle dict
under the keys the app and its tests read ("layout/ROAD", "route", "goal", "ego", "fan");
the per-step parts are segment arrays the app hands to its line nodes. Colours and box heights
are display only; the footprints of the ego and of the exo agents, and the agents' kinds,
come from the recording (:attr:`~hyplan.recording.Episode.ego_size`,
:meth:`~hyplan.recording.Episode.exo_kind`, with the reader's fallbacks for older files).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import viser

from hyplan.recording import Episode, Steps
from viewer import geometry as geo

EGO_HEIGHT_M = 1.5  # display only: the simulator is 2D
EXO_HEIGHT_M: dict[str, float] = {"PEDESTRIAN": 1.8, "CAR": 1.5}
"""Display height [m] of an exo agent's box by its recorded kind name (2D simulator)."""
EXO_DEFAULT_HEIGHT_M = 1.8  # a kind without a height above: drawn as tall as a pedestrian
EGO_RGB = (230, 50, 50)
EXO_RGB = (255, 150, 0)
EXO_HIDDEN_RGB = (150, 120, 90)
ROUTE_RGB = (255, 215, 25)
PLAN_RGB = (50, 230, 230)
PRED_RGB = (255, 100, 0)
SIGHT_RGB = (120, 255, 120)
FAN_RGB = (120, 255, 120)
GOAL_RGB = (40, 200, 60)
DEFAULT_RANGE_M = 50.0  # perception range when the recorded config does not say
FAN_HALF_ANGLE_RAD = math.pi / 2  # the sensor sees agents ahead of the ego


def perception_range(meta: dict[str, Any]) -> float:
    """The recorded ``config``'s perception range, or the default when it has none."""
    cfg = meta.get("config")
    if isinstance(cfg, dict):
        per = cfg.get("perception")
        if isinstance(per, dict) and isinstance(per.get("range_m"), int | float):
            return float(per["range_m"])
        sim = cfg.get("sim")
        if isinstance(sim, dict):
            return perception_range({"config": sim})
    return DEFAULT_RANGE_M


def add_layout(scene: viser.SceneApi, layout: Mapping[str, Any],
               handles: dict[str, Any]) -> None:
    """Add the layout: one mesh per kind, the route and the goal, into ``handles``."""
    rects = np.asarray(layout["rects"], dtype=float).reshape(-1, 5)
    names = list(layout.get("kind_names") or geo.KIND_NAMES_DEFAULT)
    kinds = np.array([geo.kind_name(k, names) for k in np.asarray(layout["kinds"]).tolist()])
    for name in dict.fromkeys(kinds.tolist()):
        rgb, height, solid = geo.KIND_STYLE.get(name, geo.FALLBACK_STYLE)
        sel = rects[kinds == name]
        verts, faces = geo.box_mesh(sel, height) if solid else geo.slab_mesh(sel, height)
        handles[f"layout/{name}"] = scene.add_mesh_simple(
            f"/layout/{name.lower()}", verts, faces, color=rgb, flat_shading=True,
            side="double" if not solid else "front")
    route = geo.polyline_segments(layout["route"], 0.2)
    if len(route):
        handles["route"] = scene.add_line_segments(
            "/layout/route", route, ROUTE_RGB, thickness=2.0, thickness_units="screen")
    goal = np.asarray(layout["goal"], dtype=float).reshape(-1)
    if goal.size >= 2 and np.isfinite(goal[:2]).all():
        handles["goal"] = scene.add_icosphere(
            "/layout/goal", radius=1.0, color=GOAL_RGB,
            position=(float(goal[0]), float(goal[1]), 0.5))


def scene_bounds(steps: Steps, layout: Mapping[str, Any] | None) -> tuple[np.ndarray,
                                                                          np.ndarray]:
    """Lower left and upper right corners [m] of the ego's track and the layout."""
    pts = [np.stack([steps.ego["x"], steps.ego["y"]], axis=1)]
    if layout is not None:
        pts += [geo.rect_corners(layout["rects"]).reshape(-1, 2), layout["route"]]
    allpts = np.concatenate([p.reshape(-1, 2) for p in pts])
    allpts = allpts[np.isfinite(allpts).all(axis=1)]
    if len(allpts) == 0:
        allpts = np.zeros((1, 2))
    return allpts.min(axis=0), allpts.max(axis=0)


def add_ego(scene: viser.SceneApi, ego_size: tuple[float, float], meta: dict[str, Any],
            handles: dict[str, Any]) -> None:
    """Add the ego's box ("ego") and, under it, its sensor fan ("fan"), into ``handles``."""
    handles["ego"] = scene.add_box("/ego", color=EGO_RGB,
                                   dimensions=(ego_size[0], ego_size[1], EGO_HEIGHT_M),
                                   position=(0.0, 0.0, EGO_HEIGHT_M / 2))
    rng = perception_range(meta)
    fv, ff = geo.sector_mesh(rng, FAN_HALF_ANGLE_RAD, -0.7)
    handles["fan"] = scene.add_mesh_simple("/ego/fan", fv, ff, color=FAN_RGB, opacity=0.12,
                                           side="double", cast_shadow=False,
                                           receive_shadow=False)


def exo_box_size(ep: Episode, slot: int) -> tuple[float, float, float]:
    """(length, width, height) [m] of exo slot ``slot``'s box: the recorded size of the
    slot's first recorded kind, and that kind's display height."""
    kinds = [k for k in ep.steps.exo_kind[:, slot] if k is not None]
    kind = ep.exo_kind(kinds[0] if kinds else None)
    return (kind.length_m, kind.width_m, EXO_HEIGHT_M.get(kind.name, EXO_DEFAULT_HEIGHT_M))


def add_exo_boxes(scene: viser.SceneApi, ep: Episode, boxes: list[viser.BoxHandle]) -> None:
    """Append one hidden box per exo agent slot to ``boxes``, sized by the slot's kind."""
    for j in range(ep.steps.exo["x"].shape[1]):
        size = exo_box_size(ep, j)
        boxes.append(scene.add_box(
            f"/exo/{j}", color=EXO_RGB, dimensions=size, visible=False,
            position=(0.0, 0.0, size[2] / 2)))


def predicted_segments(paths: Mapping[str, Any]) -> np.ndarray:
    """The exo agents' predicted paths ``[N, T, 2]`` as segments ``[S, 2, 3]``."""
    exo_paths = np.asarray(paths.get("exo", np.zeros((0, 0, 2))), dtype=float)
    segs = [geo.polyline_segments(p, 0.3) for p in exo_paths.reshape(
        -1, *exo_paths.shape[-2:])] if exo_paths.size else []
    return np.concatenate(segs) if segs else np.zeros((0, 2, 3))


def planned_segments(paths: Mapping[str, Any]) -> np.ndarray:
    """The ego's planned path ``[P, 2]`` as segments ``[P - 1, 2, 3]`` (none without one)."""
    plan = paths.get("ego")
    return geo.polyline_segments(plan, 0.35) if plan is not None else np.zeros((0, 2, 3))


View = tuple[tuple[float, float, float], float, float]
"""What the camera frames: the look-at point [m], the width (x) and height (y) [m]."""

DEFAULT_FOV_RAD = math.radians(75.0)  # viser's default vertical field of view
DEFAULT_ASPECT = 1.4  # canvas width / height before a browser reports its own


def camera_position(view: View, aspect: float = DEFAULT_ASPECT,
                    fov_rad: float = DEFAULT_FOV_RAD) -> tuple[float, float, float]:
    """Where the camera sits to frame ``view`` whole in a canvas of ``aspect`` (w / h)."""
    (cx, cy, _), width, height = view
    tan_half = math.tan(0.5 * fov_rad)
    aspect = aspect if math.isfinite(aspect) and aspect > 0 else DEFAULT_ASPECT
    dist = 1.08 * max(0.5 * height, 0.5 * width / aspect) / tan_half  # 8 % margin
    # Nearly top-down; a little tilt keeps viser's +z-up orbit camera well defined.
    return (cx, cy - 0.05 * dist, dist)


__all__ = [
    "DEFAULT_ASPECT",
    "DEFAULT_FOV_RAD",
    "DEFAULT_RANGE_M",
    "EGO_HEIGHT_M",
    "EGO_RGB",
    "EXO_DEFAULT_HEIGHT_M",
    "EXO_HEIGHT_M",
    "EXO_HIDDEN_RGB",
    "EXO_RGB",
    "FAN_HALF_ANGLE_RAD",
    "FAN_RGB",
    "GOAL_RGB",
    "PLAN_RGB",
    "PRED_RGB",
    "ROUTE_RGB",
    "SIGHT_RGB",
    "View",
    "add_ego",
    "add_exo_boxes",
    "add_layout",
    "camera_position",
    "exo_box_size",
    "perception_range",
    "planned_segments",
    "predicted_segments",
    "scene_bounds",
]
