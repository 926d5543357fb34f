"""Every topic, schema and field name of a HyPlan episode recording, in one place.

One MCAP file holds one episode (DESIGN.md, "Recording"). Messages are JSON (message
encoding ``json``); each channel carries a JSON schema (schema encoding ``jsonschema``).
Where Foxglove has a standard schema (images, 3D scene entities) we use it under its
Foxglove name so the file opens in Foxglove; HyPlan's own data lives on ``hyplan.*``
schemas. Log times are the simulation time of the episode in nanoseconds (``t_s * 1e9``).

| topic                | schema                     | written                  |
|----------------------|----------------------------|--------------------------|
| ``/episode/meta``    | ``hyplan.EpisodeMeta``     | once, at open            |
| ``/scene/layout``    | ``hyplan.SceneLayout``     | once, ``write_scene``    |
| ``/scene/static``    | ``foxglove.SceneUpdate``   | once, ``write_scene``    |
| ``/planner``         | ``hyplan.PlannerStats``    | per step with a planner  |
| ``/planner/tree``    | ``hyplan.PlannerTree``     | per step with a tree     |
| ``/predictions``     | ``hyplan.Paths``           | per step with paths      |
| ``/scene/dynamic``   | ``foxglove.SceneUpdate``   | per step                 |
| ``/intention_image`` | ``foxglove.CompressedImage`` | per step with an image |
| ``/step``            | ``hyplan.Step``            | per step, last           |
| ``/episode/summary`` | ``hyplan.EpisodeSummary``  | once, ``close``          |

Fields and units (m, rad, m/s, s; times of day never appear):

- EpisodeMeta: schema_version, method, scene_id ("S3/test/0412"), scenario, split, seed,
  config (dict), code_version, dt_s [s] (decision period).
- SceneLayout: rects [M] {cx, cy [m], yaw [rad], length, width [m]}, kinds [M] (kind name
  of each rect), route [P] {x, y} m, goal [2] m, ego_size [2] (length, width) m,
  scene (optional: the scene's parameters, :data:`SCENE_PARAMS`), exo_kinds (optional:
  [K] {name, length, width [m]}: the kind that each ``exo.kind`` int stands for, in
  ``envs.AgentKind`` order, and its agents' box size), extra (dict).
- Step: index, t_s (decision time) [s], t_end_s (time the step ended) [s],
  ego {x, y [m], yaw [rad], speed [m/s], steer [rad]},
  exo {x, y [m], yaw [rad], speed [m/s], kind (int), present, visible: [N] lists},
  action {acc: 0 DECELERATE / 1 MAINTAIN / 2 ACCELERATE, steer [rad]},
  reward {component: value, ..., total}, events {crash, near_miss, goal, timeout,
  off_road: bool, during this step}, exec_ms [ms] (agent's decision wall time),
  ped_visible (a pedestrian was observed).
- PlannerStats: index, t_s, stats {PT [ms], PTN [trials], PTD [depth], BNN [nodes],
  OBF [branching], NNET [ms]}, pi [3] (policy over the three actions).
- PlannerTree: index, t_s, n_nodes, arrays {parent, action, obs, depth, L, U, weight,
  n_scenarios, blocked, pruned, on_chosen_path: ndarray [n_nodes]}.
- Paths: index, t_s, exo_paths ndarray [N,T,2] m, ego_path ndarray [P,2] m.
- CompressedImage: timestamp (= step log time), frame_id "intention", format "png",
  data (base64 PNG of the RGB uint8 [84,84,3] intention image).
- SceneUpdate: cubes for rects, ego and exo boxes; line strips for route and paths.
- EpisodeSummary: outcome, crash, near_miss (only without crash), goal, timeout, off_road,
  steps, ttg_s [s] (only with goal), end_s [s], return, reward_sums, exec_ms_mean,
  exec_ms_visible [ms] (mean over steps with a pedestrian visible; only when there are
  such steps), n_visible_steps, planner_means {stat: mean over decisions} (only with a
  planner), n_planner_steps, extra (caller's fields). A value that does not exist is
  left out, never written as null.

Besides the topics, two MCAP metadata records: ``hyplan.episode`` (written first, outside
any chunk, so even a file cut before its first chunk names its episode) and
``hyplan.summary`` (written by ``close``). Metadata values are strings; ``config`` is a JSON
string there.

Order within a step: the auxiliary messages (planner, tree, predictions, scene, image) are
written first and ``/step`` last, so a recovered ``/step`` message implies that all the
messages of that step were in complete chunks too (it acts as the step's commit record).

Every channel's JSON schema stays inside the subset that Foxglove's schema reader
(``parseJsonSchema`` of foxglove/mcap ``typescript/support``) turns into datatypes: each
object has ``"type": "object"`` and ``properties``; a field's ``type`` is one string
(boolean, string, number, integer, object, array; no ``null``, no type lists, ``oneOf``
only for numeric constants); an array's ``items`` is one schema of a scalar or object type
(no arrays of arrays); ``contentEncoding`` only ``base64`` on a plain string field. So
matrices are lists of objects (``rects``, ``route``), kinds have one type, and a missing
number is a missing field (summary) or ``null`` in a number field (a step's non-finite
values), which Foxglove shows as no value. ``tests/hyplan/test_recording.py`` holds every
embedded schema to these rules.

Format versions: 2 (this one) changed the layout (objects instead of nested lists, kinds
as names, ``ego_size`` and ``scene`` as fields), made ``exo.kind`` integers only and left
absent summary values out. The reader reads versions 1 and 2. An optional field added
within a version keeps the version (a reader that predates it passes it through): the
layout's ``exo_kinds`` came later in version 2, and for a file without it the reader
supplies :data:`DEFAULT_EXO_KINDS`.

Large arrays (trees, predicted paths) use the ``ndarray`` encoding: ``{"dtype": "<f4",
"shape": [..], "b64": "..."}`` (little-endian raw bytes, base64), which is ~100x cheaper to
write than JSON lists of floats; small arrays (the exo agents) are plain JSON lists so that
Foxglove's plot panel can read them.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from hyplan.keys import PLANNER_STATS as PLANNER_STATS_BY_NAME

SCHEMA_VERSION = "hyplan.recording/2"
"""Bumped on any incompatible change; the reader refuses a major version it does not know."""

SCHEMA_MAJOR = 2
READABLE_MAJORS: tuple[int, ...] = (1, 2)
"""Format versions the reader understands (1: nested-list layout, mixed-type kinds)."""
DEFAULT_EGO_SIZE_M: tuple[float, float] = (4.5, 1.8)
"""(length, width) [m] of the ego for an older file whose layout does not say: the reader's
fallback only. The size a file records comes from the simulator that ran it (the episode
loop's layout record, ``sim.config.ego``). Retyped here, not imported, because recording
does not import envs; equal to ``envs.config.EgoConfig()``'s default (held equal by
``tests/test_facts_once.py``)."""


@dataclass(frozen=True)
class ExoKind:
    """One exo agent kind as the layout's ``exo_kinds`` records it: name and box size [m]."""

    name: str
    length_m: float
    width_m: float


DEFAULT_EXO_KINDS: tuple[ExoKind, ...] = (
    ExoKind("PEDESTRIAN", 0.6, 0.6), ExoKind("CAR", 4.5, 1.8))
"""The exo kinds (indexed by a step's ``exo.kind``) for an older file whose layout does not
record ``exo_kinds``: the reader's fallback only, as ``DEFAULT_EGO_SIZE_M``. The names and
sizes the simulator gave its agents when such files were written (``envs.AgentKind``,
``envs.scenarios``); held equal to what the episode loop records by
``tests/hyplan/test_recorded_exo_kinds.py``."""
EXO_KIND_FIELDS: tuple[str, ...] = ("name", "length", "width")
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
METADATA_EPISODE = "hyplan.episode"
METADATA_SUMMARY = "hyplan.summary"
FRAME_ID = "map"
DEFAULT_DT_S = 0.25
"""Decision period (DESIGN.md "Time and units"); a step ends at t_s + dt_s unless it says."""

TOPIC_META = "/episode/meta"
TOPIC_LAYOUT = "/scene/layout"
TOPIC_STATIC = "/scene/static"
TOPIC_STEP = "/step"
TOPIC_PLANNER = "/planner"
TOPIC_TREE = "/planner/tree"
TOPIC_PATHS = "/predictions"
TOPIC_DYNAMIC = "/scene/dynamic"
TOPIC_IMAGE = "/intention_image"
TOPIC_SUMMARY = "/episode/summary"

TOPIC_NAMES: tuple[str, ...] = (
    TOPIC_META, TOPIC_LAYOUT, TOPIC_STATIC, TOPIC_STEP, TOPIC_PLANNER, TOPIC_TREE,
    TOPIC_PATHS, TOPIC_DYNAMIC, TOPIC_IMAGE, TOPIC_SUMMARY,
)

RECT_FIELDS: tuple[str, ...] = ("cx", "cy", "yaw", "length", "width")
EGO_FIELDS: tuple[str, ...] = ("x", "y", "yaw", "speed", "steer")
EXO_FLOAT_FIELDS: tuple[str, ...] = ("x", "y", "yaw", "speed")
EXO_BOOL_FIELDS: tuple[str, ...] = ("present", "visible")
EVENT_NAMES: tuple[str, ...] = ("crash", "near_miss", "goal", "timeout", "off_road")
PLANNER_STAT_NAMES: tuple[str, ...] = tuple(PLANNER_STATS_BY_NAME)

TREE_FIELDS: tuple[str, ...] = (
    "parent", "action", "obs", "depth", "L", "U", "weight",
    "n_scenarios", "blocked", "pruned", "on_chosen_path",
)
META_REQUIRED: tuple[str, ...] = ("method", "scene_id", "scenario", "split", "seed")
HYPLAN_SCHEMA_PREFIX = "hyplan."


# --- JSON schema building blocks (kept tiny: the schemas document, they do not validate) ---

def _num(description: str = "") -> dict[str, Any]:
    return {"type": "number", "description": description} if description else {"type": "number"}


def _int(description: str = "") -> dict[str, Any]:
    return {"type": "integer", "description": description} if description else {"type": "integer"}


def _str(description: str = "") -> dict[str, Any]:
    return {"type": "string", "description": description} if description else {"type": "string"}


def _bool(description: str = "") -> dict[str, Any]:
    return {"type": "boolean", "description": description} if description else {"type": "boolean"}


def _arr(items: dict[str, Any], description: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": items}
    if description:
        out["description"] = description
    return out


def _obj(props: dict[str, Any], required: tuple[str, ...] = (), title: str = "",
         extra: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props}
    if title:
        out["title"] = title
    if required:
        out["required"] = list(required)
    if extra:
        out["additionalProperties"] = True
    return out


NDARRAY: dict[str, Any] = _obj(
    {
        "dtype": _str("numpy dtype string, little-endian, e.g. '<f4'"),
        "shape": _arr(_int()),
        "b64": _str("base64 of the C-order raw bytes"),
    },
    ("dtype", "shape", "b64"),
    title="ndarray",
)

# --- Foxglove schemas (JSON flavour of https://docs.foxglove.dev/docs/visualization/message-schemas)

_TIME = _obj({"sec": _int(), "nsec": _int()}, ("sec", "nsec"), title="time")
_VEC3 = _obj({"x": _num(), "y": _num(), "z": _num()}, ("x", "y", "z"), title="foxglove.Vector3")
_QUAT = _obj({"x": _num(), "y": _num(), "z": _num(), "w": _num()}, ("x", "y", "z", "w"),
             title="foxglove.Quaternion")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, ("position", "orientation"),
             title="foxglove.Pose")
_COLOR = _obj({"r": _num(), "g": _num(), "b": _num(), "a": _num()}, ("r", "g", "b", "a"),
              title="foxglove.Color")
_SOLID = {"pose": _POSE, "size": _VEC3, "color": _COLOR}
_LINE = _obj(
    {
        "type": _int("0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"),
        "pose": _POSE,
        "thickness": _num(),
        "scale_invariant": _bool(),
        "points": _arr(_VEC3),
        "color": _COLOR,
        "colors": _arr(_COLOR),
        "indices": _arr(_int()),
    },
    ("type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"),
    title="foxglove.LinePrimitive",
)
_TEXT = _obj(
    {"pose": _POSE, "billboard": _bool(), "font_size": _num(), "scale_invariant": _bool(),
     "color": _COLOR, "text": _str()},
    ("pose", "billboard", "font_size", "scale_invariant", "color", "text"),
    title="foxglove.TextPrimitive",
)
_ENTITY = _obj(
    {
        "timestamp": _TIME,
        "frame_id": _str(),
        "id": _str(),
        "lifetime": _TIME,
        "frame_locked": _bool(),
        "metadata": _arr(_obj({"key": _str(), "value": _str()}, ("key", "value"))),
        "arrows": _arr(_obj({})),
        "cubes": _arr(_obj(_SOLID, ("pose", "size", "color"), title="foxglove.CubePrimitive")),
        "spheres": _arr(_obj(_SOLID, ("pose", "size", "color"),
                             title="foxglove.SpherePrimitive")),
        "cylinders": _arr(_obj({})),
        "lines": _arr(_LINE),
        "triangles": _arr(_obj({})),
        "texts": _arr(_TEXT),
        "models": _arr(_obj({})),
    },
    ("timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
     "spheres", "cylinders", "lines", "triangles", "texts", "models"),
    title="foxglove.SceneEntity",
)
FOXGLOVE_SCENE_UPDATE: dict[str, Any] = _obj(
    {
        "deletions": _arr(_obj(
            {"timestamp": _TIME, "type": _int("0 MATCHING_ID, 1 ALL"), "id": _str()},
            ("timestamp", "type", "id"), title="foxglove.SceneEntityDeletion")),
        "entities": _arr(_ENTITY),
    },
    ("deletions", "entities"),
    title="foxglove.SceneUpdate",
)
FOXGLOVE_COMPRESSED_IMAGE: dict[str, Any] = _obj(
    {
        "timestamp": _TIME,
        "frame_id": _str(),
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": _str("png"),
    },
    ("timestamp", "frame_id", "data", "format"),
    title="foxglove.CompressedImage",
)

# --- HyPlan schemas ---

_FLOATS = _arr(_num())
EPISODE_META: dict[str, Any] = _obj(
    {
        "schema_version": _str(),
        "method": _str("method name, e.g. HyPlan"),
        "scene_id": _str("scenario/split/index, e.g. S3/test/0412"),
        "scenario": _str(),
        "split": _str(),
        "seed": _int(),
        "config": _obj({}, extra=True),
        "code_version": _str(),
        "dt_s": _num("decision period [s]"),
    },
    ("schema_version", *META_REQUIRED),
    title="hyplan.EpisodeMeta",
    extra=True,
)
SCENE_PARAMS: dict[str, dict[str, Any]] = {
    "scene_id": _str("scenario/split/index, e.g. S3/test/0412"),
    "family": _str("scenario family, e.g. S3"),
    "split": _str("train | calibration | test"),
    "index": _int("index of the scene in its family's split"),
    "ped_speed_mps": _num("pedestrian walking speed [m/s]"),
    "crossing_distance_m": _num("the pedestrian starts crossing when the ego is this close "
                                "along the route [m]"),
    "ped_along_m": _num("pedestrian start along the route [m]"),
    "ped_lateral_m": _num("pedestrian start from the ego lane centre, < 0 left [m]"),
    "ped_walks_towards_ego": _bool("walks towards the ego on the sidewalk first (S6)"),
    "route_length_m": _num("length of the ego route [m]"),
    "straight_m": _num("first straight of the route [m]"),
    "turn_radius_m": _num("radius of the right turn [m] (only with a turn)"),
    "after_turn_m": _num("straight after the turn [m]"),
    "road_left_m": _num("carriageway edge left of the ego lane centre [m]"),
    "road_right_m": _num("carriageway edge right of the ego lane centre [m]"),
    "n_parked": _int("number of parked cars"),
    "parked_along_m": _arr(_num(), "[n_parked] parked car centres along the route [m]"),
    "parked_lateral_m": _arr(_num(), "[n_parked] parked car centres, lateral [m]"),
    "building_at_corner": _bool("a building hides the new road (S9)"),
    "oncoming_speed_mps": _num("speed of an oncoming car [m/s] (only with one)"),
    "in_benchmark": _bool("one of the nine benchmark families"),
    "description": _str(),
}
"""Fields of ``/scene/layout``'s ``scene`` (see :func:`hyplan.recording.scene_parameters`):
flat, one JSON type each; a field that does not apply is left out."""

SCENE_LAYOUT: dict[str, Any] = _obj(
    {
        "rects": _arr(_obj({f: _num() for f in RECT_FIELDS}, RECT_FIELDS),
                      "[M] rectangles: centre cx, cy [m], yaw [rad], length, width [m]"),
        "kinds": _arr(_str(), "[M] kind name of each rect (ROAD, SIDEWALK, PARKED_CAR, ...)"),
        "route": _arr(_obj({"x": _num(), "y": _num()}, ("x", "y")),
                      "[P] ego route polyline [m]"),
        "goal": _arr(_num(), "[2] goal x, y [m]"),
        "ego_size": _arr(_num(), "[2] ego length, width [m]"),
        "scene": _obj(SCENE_PARAMS, title="hyplan.SceneParameters", extra=True),
        "exo_kinds": _arr(_obj({"name": _str("envs.AgentKind name"), "length": _num("[m]"),
                                "width": _num("[m]")}, EXO_KIND_FIELDS),
                          "[K] exo agent kinds, indexed by a step's exo.kind (optional)"),
        "extra": _obj({}, extra=True),
    },
    ("rects", "kinds", "route", "goal", "ego_size"),
    title="hyplan.SceneLayout",
)
STEP: dict[str, Any] = _obj(
    {
        "index": _int("decision index, 0-based"),
        "t_s": _num("simulation time of the decision [s]"),
        "t_end_s": _num("simulation time at which the step ended [s]"),
        "ego": _obj({f: _num() for f in EGO_FIELDS}, EGO_FIELDS),
        "exo": _obj({**{f: _FLOATS for f in EXO_FLOAT_FIELDS},
                     "kind": _arr(_int("agent kind (envs.AgentKind)")),
                     **{f: _arr(_bool()) for f in EXO_BOOL_FIELDS}}),
        "action": _obj({"acc": _int("0 DECELERATE, 1 MAINTAIN, 2 ACCELERATE"),
                        "steer": _num("[rad]")}, ("acc", "steer")),
        "reward": _obj({"total": _num()}, ("total",), extra=True),
        "events": _obj({e: _bool() for e in EVENT_NAMES}),
        "exec_ms": _num("wall time of the agent's decision [ms]"),
        "ped_visible": _bool("a pedestrian was observed at this decision"),
        "fallback": _str("why the agent's own decision was replaced by a safe one (optional)"),
    },
    ("index", "t_s", "ego", "action", "reward", "events", "exec_ms"),
    title="hyplan.Step",
)
PLANNER_STATS: dict[str, Any] = _obj(
    {
        "index": _int(),
        "t_s": _num(),
        "stats": _obj({s: _num() for s in PLANNER_STAT_NAMES}),
        "pi": _arr(_num(), "[3] policy over DECELERATE, MAINTAIN, ACCELERATE"),
    },
    ("index", "t_s"),
    title="hyplan.PlannerStats",
)
PLANNER_TREE: dict[str, Any] = _obj(
    {
        "index": _int(),
        "t_s": _num(),
        "n_nodes": _int(),
        "arrays": _obj({f: NDARRAY for f in TREE_FIELDS}, extra=True),
    },
    ("index", "t_s", "arrays"),
    title="hyplan.PlannerTree",
)
PATHS: dict[str, Any] = _obj(
    {"index": _int(), "t_s": _num(), "exo_paths": NDARRAY, "ego_path": NDARRAY},
    ("index", "t_s"),
    title="hyplan.Paths",
)
EPISODE_SUMMARY: dict[str, Any] = _obj(
    {
        "schema_version": _str(),
        "outcome": _str("crash | goal | timeout | off_road | other"),
        **{e: _bool() for e in EVENT_NAMES},
        "steps": _int(),
        "ttg_s": _num("time to goal [s] (only when the goal was reached)"),
        "end_s": _num("end time of the last step [s]"),
        "return": _num("undiscounted sum of reward totals"),
        "reward_sums": _obj({}, extra=True),
        "exec_ms_mean": _num("mean decision time [ms] (only with timed steps)"),
        "exec_ms_visible": _num("mean decision time with a pedestrian visible [ms] "
                                "(only with such steps)"),
        "n_visible_steps": _int(),
        "planner_means": _obj({s: _num() for s in PLANNER_STAT_NAMES}, extra=True),
        "n_planner_steps": _int(),
        "extra": _obj({}, extra=True),
        "caller_conflicts": _obj({}, extra=True),
    },
    ("outcome", *EVENT_NAMES, "steps", "end_s"),
    title="hyplan.EpisodeSummary",
)


@dataclass(frozen=True)
class TopicSpec:
    """One channel of the recording: its topic, schema name and JSON schema."""

    topic: str
    schema_name: str
    schema: dict[str, Any]

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema, separators=(",", ":")).encode()


TOPICS: dict[str, TopicSpec] = {
    spec.topic: spec
    for spec in (
        TopicSpec(TOPIC_META, "hyplan.EpisodeMeta", EPISODE_META),
        TopicSpec(TOPIC_LAYOUT, "hyplan.SceneLayout", SCENE_LAYOUT),
        TopicSpec(TOPIC_STATIC, "foxglove.SceneUpdate", FOXGLOVE_SCENE_UPDATE),
        TopicSpec(TOPIC_STEP, "hyplan.Step", STEP),
        TopicSpec(TOPIC_PLANNER, "hyplan.PlannerStats", PLANNER_STATS),
        TopicSpec(TOPIC_TREE, "hyplan.PlannerTree", PLANNER_TREE),
        TopicSpec(TOPIC_PATHS, "hyplan.Paths", PATHS),
        TopicSpec(TOPIC_DYNAMIC, "foxglove.SceneUpdate", FOXGLOVE_SCENE_UPDATE),
        TopicSpec(TOPIC_IMAGE, "foxglove.CompressedImage", FOXGLOVE_COMPRESSED_IMAGE),
        TopicSpec(TOPIC_SUMMARY, "hyplan.EpisodeSummary", EPISODE_SUMMARY),
    )
}
"""Topic -> spec; the writer registers exactly these and the reader knows exactly these."""


def schema_major(version: str) -> int | None:
    """Major number of a ``hyplan.recording/N`` string, None when it is not one of ours."""
    prefix, _, number = version.partition("/")
    if prefix != "hyplan.recording" or not number.split(".")[0].isdigit():
        return None
    return int(number.split(".")[0])


def encode_ndarray(array: Any, dtype: str | None = None) -> dict[str, Any]:
    """``ndarray`` encoding of an array (see the module docstring); C order, little-endian."""
    arr = np.asarray(array)
    if dtype is not None:
        arr = arr.astype(dtype, copy=False)
    if arr.dtype == np.float64:
        # float32 halves the size and is plenty for bounds, weights and positions.
        arr = arr.astype("<f4")
    arr = np.ascontiguousarray(arr.astype(arr.dtype.newbyteorder("<"), copy=False))
    return {"dtype": arr.dtype.str, "shape": list(arr.shape),
            "b64": base64.b64encode(arr.tobytes()).decode("ascii")}


def decode_ndarray(obj: dict[str, Any]) -> np.ndarray:
    """Inverse of :func:`encode_ndarray`; raises ValueError on a malformed record."""
    try:
        raw = base64.b64decode(obj["b64"], validate=True)
        return np.frombuffer(raw, dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"malformed ndarray record: {err}") from err
