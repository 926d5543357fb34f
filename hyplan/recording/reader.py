"""Read HyPlan episode recordings back: whole, truncated, corrupt or foreign files.

``read_episode(path)`` returns an :class:`Episode` (meta, scene layout, steps as columnar
numpy arrays, images / planner trees / predicted paths decoded lazily per step, and the
summary, or None when the episode never closed). It reads the file as a stream, record by
record, instead of through the MCAP summary section, because a run that died mid-episode
leaves no summary section: every complete chunk is still recovered, and
``Episode.recovery`` says how many messages and steps came back and why the file ended.

Files that cannot be an episode raise a :class:`RecordingError` subclass that names the
file: :class:`CorruptEpisodeError` (not MCAP, bad CRC, undecodable record or message),
:class:`ForeignFileError` (a valid MCAP that HyPlan did not write),
:class:`IncompatibleVersionError` (a major ``schema_version`` not in
``schemas.READABLE_MAJORS``). Files of format 1 (nested-list layout) read into the same
:class:`Episode` as format 2 files.

``iter_run(run_dir)`` walks a run folder (``RunWriter``'s layout), yields the complete
episodes and lists every file it skipped, with the reason, in ``problems``.
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from hyplan.recording import schemas as sc

_RECORD_LIMIT_BYTES = 512 * 2**20  # a garbage length field must not make us allocate GiBs

try:  # only to classify its errors; mcap needs it anyway for zstd chunks
    import zstandard

    _DECOMPRESS_ERRORS: tuple[type[BaseException], ...] = (zstandard.ZstdError,)
except ImportError:  # pragma: no cover
    _DECOMPRESS_ERRORS = ()


class RecordingError(Exception):
    """A file that is not a readable HyPlan episode; ``path`` and ``reason`` say why."""

    kind = "unreadable"

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path.name}: {reason}")


class CorruptEpisodeError(RecordingError):
    """Bytes that are not MCAP, or an MCAP record / JSON message that does not decode."""

    kind = "corrupt"

    def __init__(self, path: str | os.PathLike[str], reason: str,
                 n_messages_recovered: int = 0) -> None:
        super().__init__(path, reason)
        self.n_messages_recovered = n_messages_recovered


class ForeignFileError(RecordingError):
    """A valid MCAP file without HyPlan's episode metadata or schemas."""

    kind = "foreign"


class IncompatibleVersionError(RecordingError):
    """A HyPlan recording of another major schema version."""

    kind = "version"


@dataclass(frozen=True)
class Recovery:
    """How much of a file came back.

    ``mcap_complete``: the MCAP footer was read (the writer finished the file).
    ``n_messages`` / ``n_chunks``: records recovered. ``n_steps``: ``/step`` messages.
    ``summary_missing``: no ``/episode/summary`` (truncated, aborted or killed).
    ``reason``: why it ended early, or "" for a complete episode.
    """

    mcap_complete: bool
    n_messages: int
    n_chunks: int
    n_steps: int
    summary_missing: bool
    aborted: str | None
    reason: str


@dataclass(frozen=True)
class Problem:
    """A file that ``iter_run`` skipped: its name, the kind of problem and the reason."""

    file: str
    kind: str  # corrupt | foreign | version | unreadable | incomplete
    reason: str


@dataclass
class Steps:
    """All decisions of an episode as columns; T steps, N exo agents (padded to the max).

    Floats missing in a step are NaN; padded exo agents are ``present = visible = False``.
    ``planner`` holds each planner statistic [T] (NaN at steps without the planner).
    """

    index: np.ndarray  # [T] int
    t_s: np.ndarray  # [T] s, time of the decision
    t_end_s: np.ndarray  # [T] s, time the step ended
    ego: dict[str, np.ndarray]  # x, y [m], yaw [rad], speed [m/s], steer [rad]: [T]
    exo: dict[str, np.ndarray]  # x, y, yaw, speed: [T, N] float; present, visible [T, N] bool
    exo_kind: np.ndarray  # [T, N] object (int or str; None where padded)
    acc: np.ndarray  # [T] int, 0 DECELERATE, 1 MAINTAIN, 2 ACCELERATE
    steer: np.ndarray  # [T] rad
    reward: dict[str, np.ndarray]  # [T] per named component and "total"
    events: dict[str, np.ndarray]  # [T] bool per event
    exec_ms: np.ndarray  # [T] ms
    ped_visible: np.ndarray  # [T] bool
    planner: dict[str, np.ndarray]  # [T] per statistic
    pi: np.ndarray  # [T, 3], NaN without the planner
    has_planner: np.ndarray  # [T] bool
    fallback: list[str | None] = field(default_factory=list)  # [T] why a safe action was used

    def __len__(self) -> int:
        return int(self.index.shape[0])


@dataclass
class Episode:
    """One recorded episode. ``summary`` is None when the episode did not close.

    ``layout`` (None when the file has none): ``rects [M, 5]`` (cx, cy [m], yaw [rad],
    length, width [m]), ``kinds [M]`` kind names, ``route [P, 2]`` m, ``goal [2]`` m,
    ``ego_size`` (length, width) m (the default ego's when the file does not say),
    ``scene`` (the scene's parameters, or None), ``exo_kinds`` (tuple of
    :class:`~hyplan.recording.schemas.ExoKind`, indexed by a step's ``exo.kind``:
    recorded, or ``schemas.DEFAULT_EXO_KINDS`` when the file does not say), ``extra``.
    """

    path: Path
    meta: dict[str, Any]
    layout: dict[str, Any] | None
    steps: Steps
    summary: dict[str, Any] | None
    recovery: Recovery
    warnings: list[str] = field(default_factory=list)
    _images: dict[int, bytes] = field(default_factory=dict, repr=False)
    _trees: dict[int, bytes] = field(default_factory=dict, repr=False)
    _paths: dict[int, bytes] = field(default_factory=dict, repr=False)

    @property
    def complete(self) -> bool:
        return self.summary is not None

    @property
    def method(self) -> str:
        return str(self.meta["method"])

    @property
    def scene_id(self) -> str:
        return str(self.meta["scene_id"])

    @property
    def scenario(self) -> str:
        return str(self.meta["scenario"])

    @property
    def split(self) -> str:
        return str(self.meta["split"])

    @property
    def seed(self) -> int:
        return int(self.meta["seed"])

    @property
    def scene_params(self) -> dict[str, Any] | None:
        """The scene's parameters (speed, crossing distance, family geometry), if recorded."""
        return None if self.layout is None else self.layout.get("scene")

    @property
    def ego_size(self) -> tuple[float, float]:
        """(length, width) [m] of the ego: recorded, or ``schemas.DEFAULT_EGO_SIZE_M``."""
        if self.layout is None:
            return sc.DEFAULT_EGO_SIZE_M
        return self.layout["ego_size"]

    @property
    def exo_kinds(self) -> tuple[sc.ExoKind, ...]:
        """The exo agent kinds, indexed by ``steps.exo_kind``'s ints: recorded in the layout,
        or ``schemas.DEFAULT_EXO_KINDS`` for a file that does not record them."""
        if self.layout is None:
            return sc.DEFAULT_EXO_KINDS
        return self.layout["exo_kinds"]

    def exo_kind(self, kind: object) -> sc.ExoKind:
        """The kind (name, box size) of a ``steps.exo_kind`` value: an int indexes
        :attr:`exo_kinds`; a name (format 1 files) matches one of them, in any case.

        A kind that matches none (or None, a padded slot) keeps its own name and gets the
        first kind's size (the pedestrian's), as the viewer drew unknown kinds before the
        layout recorded ``exo_kinds``.
        """
        kinds = self.exo_kinds
        key = str(kind)
        if key.lstrip("-").isdigit() and 0 <= int(key) < len(kinds):
            return kinds[int(key)]
        named = next((k for k in kinds if k.name.upper() == key.upper()), None)
        if named is not None:
            return named
        return sc.ExoKind(key.upper(), kinds[0].length_m, kinds[0].width_m)

    @property
    def image_indices(self) -> list[int]:
        return sorted(self._images)

    @property
    def tree_indices(self) -> list[int]:
        return sorted(self._trees)

    @property
    def path_indices(self) -> list[int]:
        """The steps that recorded paths (predicted exo paths, planned ego path)."""
        return sorted(self._paths)

    def image(self, index: int) -> np.ndarray | None:
        """The intention image of step ``index`` as uint8 [H, W, 3] RGB, or None."""
        raw = self._images.get(index)
        if raw is None:
            return None
        png = np.frombuffer(base64.b64decode(json.loads(raw)["data"]), dtype=np.uint8)
        bgr = cv2.imdecode(png, cv2.IMREAD_COLOR)
        if bgr is None:
            raise CorruptEpisodeError(self.path, f"image of step {index} does not decode")
        return np.ascontiguousarray(bgr[:, :, ::-1])

    def tree(self, index: int) -> dict[str, np.ndarray] | None:
        """The planner tree of step ``index``: name -> [n_nodes] array, or None."""
        raw = self._trees.get(index)
        if raw is None:
            return None
        arrays = json.loads(raw)["arrays"]
        try:
            return {k: sc.decode_ndarray(v) for k, v in arrays.items()}
        except ValueError as err:
            raise CorruptEpisodeError(self.path, f"tree of step {index}: {err}") from err

    def paths(self, index: int) -> dict[str, np.ndarray] | None:
        """Predicted exo paths [N, T, 2] (``exo``) and planned ego path [P, 2] (``ego``)."""
        raw = self._paths.get(index)
        if raw is None:
            return None
        msg = json.loads(raw)
        out = {}
        for key, name in (("exo_paths", "exo"), ("ego_path", "ego")):
            if key in msg:
                out[name] = sc.decode_ndarray(msg[key]).astype(float)
        return out


# --- reading records ---

@dataclass
class _Raw:
    """What the record stream gave, before interpretation."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    by_topic: dict[str, list[bytes]] = field(default_factory=dict)
    n_messages: int = 0
    n_chunks: int = 0
    n_records: int = 0
    footer: bool = False
    end_reason: str = ""
    error: str = ""


def _scan(path: Path) -> _Raw:
    raw = _Raw()
    try:
        with open(path, "rb") as f:
            try:
                _read_records(f, raw)
            except struct.error:
                # mcap reads a non-chunk record's fields straight from the stream, so a cut
                # inside one (a message index after the last chunk, say) shows up as a
                # short struct read at the end of the file: that is a truncation too.
                if f.tell() >= os.fstat(f.fileno()).st_size:
                    raise EndOfFile() from None
                raise
    except OSError as err:
        raise RecordingError(path, f"cannot read: {err}") from err
    except InvalidMagic:
        if raw.n_records == 0:
            raise CorruptEpisodeError(path, "not an MCAP file (bad magic bytes)") from None
        raw.error = "bad closing magic bytes"
    except EndOfFile:
        if raw.n_records == 0:
            raise CorruptEpisodeError(
                path, f"too short to be an MCAP file ({path.stat().st_size} bytes)") from None
        raw.end_reason = f"file ends mid-record after {path.stat().st_size} bytes (truncated)"
    except (McapError, CRCValidationError, struct.error, zlib.error, ValueError,
            UnicodeDecodeError, MemoryError, RuntimeError, *_DECOMPRESS_ERRORS) as err:
        raw.error = f"{type(err).__name__}: {err}"
    return raw


def _read_records(f: Any, raw: _Raw) -> None:
    reader = StreamReader(f, emit_chunks=True, validate_crcs=True,
                          record_size_limit=_RECORD_LIMIT_BYTES)
    for record in reader.records:
        raw.n_records += 1
        if isinstance(record, Chunk):
            # A chunk arrives whole or not at all (EndOfFile): this is what makes a
            # truncated file readable up to its last complete chunk.
            inner = breakup_chunk(record, validate_crc=True)
            raw.n_chunks += 1
            for rec in inner:
                _take(raw, rec)
        else:
            _take(raw, record)


def _take(raw: _Raw, record: Any) -> None:
    if isinstance(record, Message):
        raw.n_messages += 1
        channel = raw.channels.get(record.channel_id)
        if channel is not None:
            raw.by_topic.setdefault(channel.topic, []).append(record.data)
    elif isinstance(record, Channel):
        raw.channels[record.id] = record
    elif isinstance(record, Schema):
        raw.schemas[record.id] = record
    elif isinstance(record, Metadata):
        raw.metadata[record.name] = dict(record.metadata)
    elif isinstance(record, Footer):
        raw.footer = True


def _is_hyplan(raw: _Raw) -> bool:
    if sc.METADATA_EPISODE in raw.metadata:
        return True
    return any(ch.topic == sc.TOPIC_META and raw.schemas.get(ch.schema_id) is not None
               and raw.schemas[ch.schema_id].name == "hyplan.EpisodeMeta"
               for ch in raw.channels.values())


def _meta_from_metadata(record: dict[str, str]) -> dict[str, Any]:
    """Metadata values are strings; non-string fields were written as JSON."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        if key in ("method", "scene_id", "scenario", "split", "code_version", "schema_version"):
            out[key] = value
        else:
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError:
                out[key] = value
    return out


def _loads(path: Path, data: bytes, what: str) -> Any:
    try:
        return json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CorruptEpisodeError(path, f"{what} is not JSON: {err}") from err


_INDEX_PREFIX = re.compile(rb'\{"index":(\d+)[,}]')


def _index_of(path: Path, data: bytes, what: str) -> int:
    # Only the index is needed until the payload is asked for; our writer puts it first,
    # so trees are not parsed at all when metrics read a run. Other writers: full parse.
    m = _INDEX_PREFIX.match(data)
    if m is not None:
        return int(m.group(1))
    return int(_loads(path, data, what)["index"])


# --- building the columns ---

def _column(values: list[Any], dtype: Any) -> np.ndarray:
    return np.array([np.nan if v is None and dtype is float else v for v in values], dtype=dtype)


def _build_steps(messages: list[dict[str, Any]],
                 planner: dict[int, dict[str, Any]]) -> Steps:
    t = len(messages)
    n = max((len(m.get("exo", {}).get("x", [])) for m in messages), default=0)
    exo = {f: np.full((t, n), np.nan) for f in sc.EXO_FLOAT_FIELDS}
    exo.update({f: np.zeros((t, n), dtype=bool) for f in sc.EXO_BOOL_FIELDS})
    kind = np.full((t, n), None, dtype=object)
    for i, m in enumerate(messages):
        e = m.get("exo") or {}
        k = len(e.get("x", []))
        for f in sc.EXO_FLOAT_FIELDS:
            exo[f][i, :k] = _column(e.get(f, [None] * k), float)
        for f in sc.EXO_BOOL_FIELDS:
            exo[f][i, :k] = np.asarray(e.get(f, [True] * k), dtype=bool)
        kind[i, :k] = e.get("kind", [None] * k)
    reward_names = sorted({k for m in messages for k in m.get("reward", {})} | {"total"})
    event_names = list(sc.EVENT_NAMES) + sorted(
        {k for m in messages for k in m.get("events", {})} - set(sc.EVENT_NAMES))
    stat_names = list(sc.PLANNER_STAT_NAMES) + sorted(
        {k for p in planner.values() for k in p.get("stats", {})} - set(sc.PLANNER_STAT_NAMES))
    indices = [int(m["index"]) for m in messages]
    pi = np.full((t, 3), np.nan)
    for row, idx in enumerate(indices):
        if idx in planner and planner[idx].get("pi") is not None:
            pi[row] = _column(planner[idx]["pi"], float)[:3]
    return Steps(
        index=np.array(indices, dtype=np.int64),
        t_s=_column([m["t_s"] for m in messages], float),
        t_end_s=_column([m.get("t_end_s", m["t_s"]) for m in messages], float),
        ego={f: _column([m["ego"].get(f) for m in messages], float) for f in sc.EGO_FIELDS},
        exo=exo,
        exo_kind=kind,
        acc=np.array([int(m["action"]["acc"]) for m in messages], dtype=np.int64),
        steer=_column([m["action"].get("steer") for m in messages], float),
        reward={r: _column([m.get("reward", {}).get(r) for m in messages], float)
                for r in reward_names},
        events={e: np.array([bool(m.get("events", {}).get(e, False)) for m in messages],
                            dtype=bool) for e in event_names},
        exec_ms=_column([m.get("exec_ms") for m in messages], float),
        # A file without the flag (another writer) falls back to "some exo agent seen".
        ped_visible=np.array([bool(m["ped_visible"]) if "ped_visible" in m
                              else bool(exo["visible"][i].any() & exo["present"][i].any())
                              for i, m in enumerate(messages)], dtype=bool),
        planner={s: _column([planner.get(idx, {}).get("stats", {}).get(s) for idx in indices],
                            float) for s in stat_names},
        pi=pi,
        has_planner=np.array([idx in planner for idx in indices], dtype=bool),
        fallback=[m.get("fallback") for m in messages],
    )


def _layout(lay: dict[str, Any]) -> dict[str, Any]:
    """The ``/scene/layout`` message as arrays, from either format.

    Format 2: rects and route as lists of objects, kinds as names, ``ego_size`` and
    ``scene`` fields. Format 1: ``[M, 5]`` and ``[P, 2]`` nested lists, int or str kinds
    (ints index ``kind_names``), ``ego_size`` (if any) under ``extra``.
    """
    rects_in, route_in = lay["rects"], lay["route"]
    if rects_in and isinstance(rects_in[0], dict):
        rects_in = [[r[f] for f in sc.RECT_FIELDS] for r in rects_in]
    if route_in and isinstance(route_in[0], dict):
        route_in = [[p["x"], p["y"]] for p in route_in]
    names = [str(n) for n in lay.get("kind_names") or []]
    kinds = [k if isinstance(k, str) else (names[k] if 0 <= k < len(names) else str(k))
             for k in lay["kinds"]]
    extra = lay.get("extra") if isinstance(lay.get("extra"), dict) else {}
    size = lay.get("ego_size", extra.get("ego_size"))
    ego_size = sc.DEFAULT_EGO_SIZE_M
    if isinstance(size, list | tuple) and len(size) == 2:
        ego_size = (float(size[0]), float(size[1]))
    scene = lay.get("scene")
    exo_kinds = sc.DEFAULT_EXO_KINDS  # files written before the layout recorded them
    if isinstance(lay.get("exo_kinds"), list) and lay["exo_kinds"]:
        exo_kinds = tuple(sc.ExoKind(str(k["name"]), float(k["length"]), float(k["width"]))
                          for k in lay["exo_kinds"])
    return {**lay,
            "rects": np.asarray(rects_in, dtype=float).reshape(-1, 5),
            "kinds": np.asarray(kinds, dtype=str),
            "kind_names": names,
            "route": np.asarray(route_in, dtype=float).reshape(-1, 2),
            "goal": np.asarray(lay["goal"], dtype=float),
            "ego_size": ego_size,
            "scene": scene if isinstance(scene, dict) else None,
            "exo_kinds": exo_kinds,
            "extra": extra}


def _cross_check(summary: dict[str, Any], steps: Steps) -> list[str]:
    """Disagreements between the summary and the steps (kept as warnings, not fixed)."""
    out = []
    if "steps" in summary and int(summary["steps"]) != len(steps):
        out.append(f"summary says {summary['steps']} steps, file holds {len(steps)}")
    for name in ("crash", "goal"):
        if name in summary and bool(summary[name]) != bool(steps.events[name].any()) and not (
                name == "goal" and summary.get("crash")):
            out.append(f"summary {name}={summary[name]} but the step events say otherwise")
    return out


def read_episode(path: str | os.PathLike[str]) -> Episode:
    """Read one episode file; see the module docstring for the errors it raises."""
    path = Path(path)
    raw = _scan(path)
    if not _is_hyplan(raw):
        if raw.error:
            raise CorruptEpisodeError(path, raw.error, raw.n_messages)
        if raw.end_reason and raw.n_messages == 0 and not raw.metadata:
            raise CorruptEpisodeError(path, f"{raw.end_reason}, before any HyPlan record")
        topics = sorted({ch.topic for ch in raw.channels.values()})
        raise ForeignFileError(path, f"MCAP without HyPlan episode metadata (topics {topics})")
    if raw.error:
        raise CorruptEpisodeError(path, raw.error, raw.n_messages)

    meta_msgs = raw.by_topic.get(sc.TOPIC_META, [])
    meta = (_loads(path, meta_msgs[0], "episode meta") if meta_msgs
            else _meta_from_metadata(raw.metadata[sc.METADATA_EPISODE]))
    major = sc.schema_major(str(meta.get("schema_version", "")))
    if major not in sc.READABLE_MAJORS:
        raise IncompatibleVersionError(
            path, f"schema_version {meta.get('schema_version')!r}; this reader knows "
                  + ", ".join(f"hyplan.recording/{m}" for m in sc.READABLE_MAJORS))
    missing = [k for k in sc.META_REQUIRED if k not in meta]
    if missing:
        raise CorruptEpisodeError(path, f"episode meta lacks {missing}", raw.n_messages)

    warnings: list[str] = []
    step_msgs = [_loads(path, d, "step") for d in raw.by_topic.get(sc.TOPIC_STEP, [])]
    by_index: dict[int, dict[str, Any]] = {}
    for m in step_msgs:
        if int(m["index"]) in by_index:
            warnings.append(f"step {m['index']} recorded twice; kept the first")
            continue
        by_index[int(m["index"])] = m
    ordered = [by_index[i] for i in sorted(by_index)]
    planner = {}
    for d in raw.by_topic.get(sc.TOPIC_PLANNER, []):
        p = _loads(path, d, "planner stats")
        planner[int(p["index"])] = p
    try:
        steps = _build_steps(ordered, planner)
    except (KeyError, TypeError, ValueError) as err:
        raise CorruptEpisodeError(path, f"malformed step message: {err!r}",
                                  raw.n_messages) from err

    layout = None
    if raw.by_topic.get(sc.TOPIC_LAYOUT):
        lay = _loads(path, raw.by_topic[sc.TOPIC_LAYOUT][0], "scene layout")
        try:
            layout = _layout(lay)
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise CorruptEpisodeError(path, f"malformed scene layout: {err!r}",
                                      raw.n_messages) from err

    summary = None
    if raw.by_topic.get(sc.TOPIC_SUMMARY):
        summary = _loads(path, raw.by_topic[sc.TOPIC_SUMMARY][-1], "episode summary")
    elif sc.METADATA_SUMMARY in raw.metadata:
        summary = _loads(path, raw.metadata[sc.METADATA_SUMMARY]["json"].encode(), "summary")
    if summary is not None and int(summary.get("steps", len(steps))) > len(steps):
        # A summary whose steps did not all come back cannot stand for the episode.
        warnings.append(f"summary says {summary['steps']} steps, only {len(steps)} recovered")
        summary = None
    if summary is not None:
        warnings.extend(_cross_check(summary, steps))

    aborted = raw.metadata.get("hyplan.aborted", {}).get("reason")
    if summary is not None:
        reason = ""
    elif aborted is not None:
        reason = f"aborted ({aborted}); no summary"
    elif raw.end_reason:
        reason = f"{raw.end_reason}; no summary, {len(steps)} steps recovered"
    elif warnings and "recovered" in warnings[-1]:
        reason = warnings[-1]
    else:
        reason = "file ends without /episode/summary"
    recovery = Recovery(
        mcap_complete=raw.footer, n_messages=raw.n_messages,
        n_chunks=raw.n_chunks, n_steps=len(steps), summary_missing=summary is None,
        aborted=aborted, reason=reason)
    ep = Episode(path=path, meta=meta, layout=layout, steps=steps, summary=summary,
                 recovery=recovery, warnings=warnings)
    # Heavy payloads stay as bytes until asked for: metrics never decode them.
    for topic, store in ((sc.TOPIC_TREE, ep._trees), (sc.TOPIC_PATHS, ep._paths)):
        for d in raw.by_topic.get(topic, []):
            store[_index_of(path, d, topic)] = d
    # Images carry no index field (Foxglove schema); they come one per step, in order,
    # so their log time finds the step.
    images = raw.by_topic.get(sc.TOPIC_IMAGE, [])
    if images:
        t_to_index = {round(float(t) * 1e9): int(i) for t, i in zip(steps.t_s, steps.index)}
        for d in images:
            stamp = _loads(path, d, "image")["timestamp"]
            idx = t_to_index.get(int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"]))
            if idx is not None:
                ep._images[idx] = d
    return ep


# --- run folders ---

def load_manifest(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The run's ``manifest.json``, or None when there is none.

    Raises :class:`~hyplan.recording.run.ManifestError` (naming the file) when it does not
    read as a JSON object.
    """
    from hyplan.recording.run import read_manifest_file

    p = Path(run_dir) / "manifest.json"
    if not p.exists():
        return None
    return read_manifest_file(p)


def iter_run(run_dir: str | os.PathLike[str], problems: list[Problem] | None = None, *,
             include_incomplete: bool = False,
             select: Callable[[str], bool] | None = None) -> Iterator[Episode]:
    """Yield the episodes of a run folder, in file-name order (only the files whose name
    ``select`` accepts, when given: e.g. some methods' files, without reading the others).

    Every file skipped is appended to ``problems`` (file name, kind, reason): unreadable,
    corrupt, foreign or other-version files, and episodes without a summary unless
    ``include_incomplete`` (then they are yielded and still listed, kind "incomplete").
    """
    sink = problems if problems is not None else []
    for path in sorted(Path(run_dir).glob("*.mcap")):
        if select is not None and not select(path.name):
            continue
        try:
            ep = read_episode(path)
        except RecordingError as err:
            sink.append(Problem(path.name, err.kind, err.reason))
            continue
        if not ep.complete:
            sink.append(Problem(path.name, "incomplete", ep.recovery.reason))
            if not include_incomplete:
                continue
        yield ep


@dataclass
class RunContents:
    """A run folder read at once: manifest, episodes and the files skipped."""

    run_dir: Path
    manifest: dict[str, Any] | None
    episodes: list[Episode]
    problems: list[Problem]


def read_run(run_dir: str | os.PathLike[str], *, include_incomplete: bool = False) -> RunContents:
    """Read a whole run folder (see :func:`iter_run`)."""
    problems: list[Problem] = []
    episodes = list(iter_run(run_dir, problems, include_incomplete=include_incomplete))
    return RunContents(Path(run_dir), load_manifest(run_dir), episodes, problems)
