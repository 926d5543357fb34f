"""Foxglove views of an episode: the 3D panel's scene updates and the intention image.

What the writer puts on ``/scene/static``, ``/scene/dynamic`` and ``/intention_image``
(schemas.py) so that Foxglove Studio shows a recorded episode without a plug-in: the layout
as boxes, the route as a line strip, the goal as a disc, the ego and exo agents as boxes
with their paths, and the image as a PNG ``foxglove.CompressedImage``. Display only: the
numbers a reader needs travel on the JSON topics (``/scene/layout``, ``/step``, ...).
"""

from __future__ import annotations

import base64
import functools
import json
import math
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from hyplan.recording import schemas as sc

_EXO_SIZE_M = 0.6  # drawing only: pedestrian box side [m]
_MAX_LINE_POINTS = 16  # drawing only: points per Foxglove line strip (formatting costs ~1 µs each)

# Drawing styles for the Foxglove 3D panel: (r, g, b, a) and box height [m], by kind name.
_KIND_STYLE: dict[str, tuple[tuple[float, float, float, float], float]] = {
    "ROAD": ((0.35, 0.35, 0.38, 1.0), 0.02),
    "SIDEWALK": ((0.70, 0.70, 0.65, 1.0), 0.15),
    "CURB": ((0.80, 0.80, 0.75, 1.0), 0.20),
    "PARKED_CAR": ((0.20, 0.35, 0.80, 1.0), 1.50),
    "BUILDING": ((0.55, 0.45, 0.40, 1.0), 4.00),
}
_DEFAULT_STYLE: tuple[tuple[float, float, float, float], float] = ((0.6, 0.3, 0.6, 1.0), 0.5)

# One encoder for the whole process: json.dumps with options builds a new one per call.
JSON_ENCODER = json.JSONEncoder(separators=(",", ":"), check_circular=False)
"""Compact JSON, shared by every topic the writer records."""


def _stamp(log_ns: int) -> dict[str, int]:
    return {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000}


def _pose(x: float, y: float, z: float, yaw: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _color(rgba: tuple[float, float, float, float]) -> dict[str, float]:
    return {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}


_LINE = ('{{"type":0,"pose":{{"position":{{"x":0,"y":0,"z":0}},"orientation":{{"x":0,"y":0,'
         '"z":0,"w":1}}}},"thickness":{:g},"scale_invariant":false,"points":[{}],'
         '"color":{{"r":{:g},"g":{:g},"b":{:g},"a":{:g}}},"colors":[],"indices":[]}}').format


def _line_json(points: Any, rgba: tuple[float, float, float, float], z: float,
               thickness: float = 0.15) -> str:
    """A Foxglove LinePrimitive (line strip) as JSON text.

    Formatted by hand because paths are the bulk of a step's scene message, and formatting
    [P,2] points to mm is ~4x faster than JSON-encoding a list of point dicts.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > _MAX_LINE_POINTS:
        # Display only: the full path is on /predictions; keep both ends exactly.
        keep = np.unique(np.linspace(0, len(pts) - 1, _MAX_LINE_POINTS).round().astype(int))
        pts = pts[keep]
    body = _points_template(len(pts), f"{z:.3f}") % tuple(pts.ravel().tolist())
    return _LINE(thickness, body, *rgba)


@functools.lru_cache(maxsize=256)
def _points_template(n: int, z: str) -> str:
    # One printf-style pass over all points runs in C: ~3x faster than a format per point.
    return ",".join(['{"x":%.3f,"y":%.3f,"z":' + z + "}"] * n)


def _scene_update_json(entity: dict[str, Any], lines: list[str]) -> bytes:
    """SceneUpdate with one entity whose ``lines`` are JSON text already.

    The entity is encoded without ``lines`` and the lines are spliced in before its closing
    brace, so no string search in user data is needed.
    """
    head = JSON_ENCODER.encode(entity)
    return f'{{"deletions":[],"entities":[{head[:-1]},"lines":[{",".join(lines)}]}}]}}'.encode()


def _entity(log_ns: int, entity_id: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    """A Foxglove SceneEntity without ``lines`` (see :func:`_scene_update_json`)."""
    out: dict[str, Any] = {
        "timestamp": _stamp(log_ns), "frame_id": sc.FRAME_ID, "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
    }
    for key in ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models"):
        out[key] = primitives.get(key, [])
    return out


def layout_scene(rects: np.ndarray, kinds: list[str], route: np.ndarray,
                 goal: np.ndarray) -> bytes:
    """``/scene/static``: the layout's rects as boxes, the route and the goal.

    ``rects``: [M,5] (cx, cy [m], yaw [rad], length, width [m]); ``kinds``: [M] kind names;
    ``route``: [P,2] m; ``goal``: (x, y) m.
    """
    cubes = []
    for (cx, cy, yaw, length, width), name in zip(rects.tolist(), kinds, strict=True):
        rgba, height = _KIND_STYLE.get(name.upper(), _DEFAULT_STYLE)
        cubes.append({"pose": _pose(cx, cy, height / 2, yaw),
                      "size": {"x": length, "y": width, "z": height},
                      "color": _color(rgba)})
    goal_sphere = {"pose": _pose(float(goal[0]), float(goal[1]), 0.5, 0.0),
                   "size": {"x": 6.0, "y": 6.0, "z": 0.2},  # the 3 m goal radius
                   "color": _color((0.1, 0.8, 0.2, 0.5))}
    return _scene_update_json(_entity(0, "layout", cubes=cubes, spheres=[goal_sphere]),
                              [_line_json(route, (1.0, 0.85, 0.1, 1.0), 0.05)])


def dynamic_scene(log_ns: int, ego: Mapping[str, float | None], exo: Mapping[str, list[Any]],
                  paths: Mapping[str, Any] | None, ego_size: tuple[float, float]) -> bytes:
    """``/scene/dynamic``: the ego, the present exo agents and the predicted / planned paths.

    ``ego`` and ``exo`` are the ``/step`` record's (None for a value that is not finite);
    ``ego_size``: (length, width) m.
    """
    ex, ey, eyaw = (ego["x"] or 0.0), (ego["y"] or 0.0), (ego["yaw"] or 0.0)
    length, width = ego_size
    cubes = [{"pose": _pose(ex, ey, 0.75, eyaw), "size": {"x": length, "y": width, "z": 1.5},
              "color": _color((0.9, 0.2, 0.2, 1.0))}]
    for x, y, yaw, present, visible in zip(exo["x"], exo["y"], exo["yaw"], exo["present"],
                                           exo["visible"]):
        if not present or x is None or y is None:
            continue
        # Hidden agents are drawn faint so occlusions are visible in replay.
        cubes.append({"pose": _pose(x, y, 0.9, yaw or 0.0),
                      "size": {"x": _EXO_SIZE_M, "y": _EXO_SIZE_M, "z": 1.8},
                      "color": _color((1.0, 0.6, 0.0, 1.0 if visible else 0.3))})
    lines = []
    if paths is not None:
        if "ego" in paths:
            lines.append(_line_json(paths["ego"], (0.2, 0.9, 0.9, 1.0), 0.1))
        if "exo" in paths:
            for path in np.asarray(paths["exo"], dtype=float).reshape(-1, *np.shape(
                    paths["exo"])[-2:]):
                lines.append(_line_json(path, (1.0, 0.4, 0.0, 0.8), 0.1, 0.1))
    return _scene_update_json(_entity(log_ns, "dynamic", cubes=cubes), lines)


def compressed_image(log_ns: int, image: Any) -> dict[str, Any]:
    """``/intention_image``: a uint8 [H,W,3] RGB image as a PNG ``foxglove.CompressedImage``."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be uint8 [H,W,3], got {img.dtype} {img.shape}")
    # cv2 encodes BGR; swap so the PNG (and Foxglove) shows the RGB image as drawn.
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return {"timestamp": _stamp(log_ns), "frame_id": "intention", "format": "png",
            "data": base64.b64encode(png.tobytes()).decode("ascii")}


__all__ = ["JSON_ENCODER", "compressed_image", "dynamic_scene", "layout_scene"]
