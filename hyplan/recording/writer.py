"""Write one MCAP file per episode (DESIGN.md, "Recording"); run folders: ``run.py``.

Contract with the simulator and the agents (topics and fields: ``schemas.py``):

``EpisodeWriter(path, meta)``
    ``meta = {"method": str, "scene_id": "S3/test/0412", "scenario": "S3", "split": "test",
    "seed": int, "config": dict, "code_version": str}`` (``dt_s`` optional, default 0.25 s).
``write_scene(layout)`` once
    ``{"rects": [M,5] (cx, cy [m], yaw [rad], length, width [m]), "kinds": [M] int or str,
    "kind_names": [str] (optional, name of each int kind), "route": [P,2] m, "goal": (x, y) m,
    "ego_size": (length, width) m (optional, default ``DEFAULT_EGO_SIZE_M``), "scene": the
    scene's parameters (optional, :func:`~hyplan.recording.scene_parameters`: flat, one
    JSON value each), "exo_kinds": [(name, length, width [m])] (optional, the kind of each
    exo ``kind`` int and its agents' box size)}``;
    any other key is kept under ``extra``.
``write_step(t_s, step)`` once per decision
    ``t_s``: simulation time of the decision [s]. ``step``:
    ``ego {x, y, yaw, speed, steer}``; ``exo {x, y, yaw, speed, kind (int), present,
    visible}`` as [N] arrays; ``action {acc: 0/1/2, steer: rad}``; ``reward {name: value,
    ..., total}`` (total = sum of the others when absent); ``events {crash, near_miss,
    goal, timeout, off_road}`` (what happened during this step); ``exec_ms``; optional
    ``t_end_s`` (when the step ended, default ``t_s + dt_s``: a crash may end it at a
    substep); optional
    ``ped_visible`` (default: any exo agent present, visible and of a pedestrian kind);
    optional ``image`` uint8 [84,84,3] RGB; optional ``paths {exo: [N,T,2], ego: [P,2]}``;
    optional ``planner {stats: {PT, PTN, PTD, BNN, OBF, NNET}, pi: [3], tree: {name: [n]}}``;
    optional ``fallback``: why the agent's decision was replaced by a safe action.
``close(extra)``
    Writes ``/episode/summary``, computed here from the steps seen (outcome flags with the
    no-crash rule for near misses, ttg, return, mean exec ms over steps with a pedestrian
    visible, planner means); the caller's dict only adds ``extra`` fields.

Durability: the episode is written under a temporary name beside its file
(:func:`part_path`: ``.<name>.<pid>.part``, which no ``*.mcap`` glob sees) and renamed to its
``.mcap`` name when it is finished, so a reader, a resumed run or a second writer never takes
a file that is still being written for a finished one. Chunks are small (256 KiB) and the
file object is flushed after every write that the MCAP writer makes, which it does once per
finished chunk, so a process that dies mid-episode leaves a part file that the reader can
read up to its last complete chunk; the next run that locks the folder
(:class:`~hyplan.recording.run.RunWriter`) moves it to its ``.mcap`` name, where it is
reported as truncated and run again.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Collection, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
from mcap.writer import CompressionType, Writer

from hyplan.recording import foxglove as fg
from hyplan.recording import schemas as sc
from hyplan.recording.foxglove import JSON_ENCODER
from hyplan.recording.names import split_scene_id
from hyplan.recording.outcome import roll_up_events

DEFAULT_CHUNK_BYTES = 256 * 1024
"""Small enough that a crash loses little, large enough that zstd still compresses well."""


PART_SUFFIX = ".part"


def part_path(path: str | os.PathLike[str]) -> Path:
    """Where the episode file ``path`` is written until it is finished (this process's)."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}{PART_SUFFIX}")


class _FlushingFile:
    """File wrapper that flushes after every write, so finished chunks reach the OS.

    The MCAP writer writes once per finished chunk (and per metadata record), so this costs
    one syscall per chunk, not per message. Not an ``io.RawIOBase`` on purpose: the MCAP
    writer would wrap that in a BufferedWriter and hold the bytes back again.
    """

    def __init__(self, path: Path) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 - closed by EpisodeWriter

    def write(self, data: bytes | bytearray | memoryview) -> int:
        n = self._f.write(data)
        self._f.flush()
        return n

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _finite(value: Any) -> float | None:
    """float, or None for NaN/inf: JSON has no NaN, and Foxglove's parser rejects it."""
    v = float(value)
    return v if math.isfinite(v) else None


def _float_list(values: Any) -> list[float | None]:
    flat = np.asarray(values, dtype=float).ravel().tolist()
    return [v if math.isfinite(v) else None for v in flat]


def _kind_name(kind: Any, kind_names: list[str]) -> str:
    """A layout kind as its name: ints index ``kind_names`` (their digits without one)."""
    if isinstance(kind, str):
        return kind
    k = int(kind)
    return kind_names[k] if 0 <= k < len(kind_names) else str(k)


def _flat_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """Scene parameters as flat JSON: scalars or lists of scalars, absent values left out.

    Foxglove's schema reader takes one type per field and no nested lists (schemas.py).
    """
    out: dict[str, Any] = {}
    for key, value in _jsonable(dict(params)).items():
        if value is None:
            continue
        if isinstance(value, dict) or (isinstance(value, list) and any(
                isinstance(v, list | dict) or v is None for v in value)):
            raise ValueError(f"scene parameter {key!r} must be a scalar or a flat list of "
                             f"scalars, got {value!r}")
        out[key] = value
    return out


def _exo_kinds(kinds: Any) -> list[dict[str, Any]]:
    """The layout's ``exo_kinds``: one (name, length, width [m]) per exo ``kind`` int."""
    out = []
    for entry in kinds:
        name, length, width = entry
        if not (math.isfinite(float(length)) and math.isfinite(float(width))
                and float(length) > 0 and float(width) > 0):
            raise ValueError(f"exo kind {name!r} needs length, width > 0 m, got "
                             f"{length!r}, {width!r}")
        out.append(dict(zip(sc.EXO_KIND_FIELDS, (str(name), float(length), float(width)),
                            strict=True)))
    return out


def _jsonable(obj: Any) -> Any:
    """Make config and extras JSON-safe (numpy scalars and arrays, tuples, paths)."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    return str(obj)


def _dumps(obj: Any) -> bytes:
    return JSON_ENCODER.encode(obj).encode()


def _validate_meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    missing = [k for k in sc.META_REQUIRED if k not in meta]
    if missing:
        raise ValueError(f"episode meta lacks {missing}")
    scenario, split, _ = split_scene_id(str(meta["scene_id"]))
    if scenario != meta["scenario"] or split != meta["split"]:
        raise ValueError(f"scene_id {meta['scene_id']!r} disagrees with scenario "
                         f"{meta['scenario']!r} / split {meta['split']!r}")
    out = _jsonable(dict(meta))
    out["seed"] = int(meta["seed"])
    out.setdefault("config", {})
    out.setdefault("code_version", "unknown")
    out["dt_s"] = float(meta.get("dt_s", sc.DEFAULT_DT_S))
    out["schema_version"] = sc.SCHEMA_VERSION
    return out


class EpisodeWriter:
    """Writes one episode to one MCAP file; see the module docstring for the contract.

    Args:
        path: the ``.mcap`` file to create (parent folders are created).
        meta: episode identity (method, scene_id, scenario, split, seed, config, code_version).
        chunk_bytes: uncompressed chunk size; a crash loses at most the last chunk.
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        pedestrian_kinds: exo ``kind`` values that count as pedestrians when a step does not
            say ``ped_visible`` itself; None counts every exo agent.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        meta: Mapping[str, Any],
        *,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        compression: str = "zstd",
        pedestrian_kinds: Collection[int] | None = None,
    ) -> None:
        self.path = Path(path)
        self.meta = _validate_meta(meta)
        self._dt_s: float = self.meta["dt_s"]
        self._ped_kinds = None if pedestrian_kinds is None else {int(k) for k in pedestrian_kinds}
        self._closed = False
        self._ego_size = sc.DEFAULT_EGO_SIZE_M
        # Running summary (so close() needs no second pass and can't disagree with the steps).
        self._n_steps = 0
        self._last_t_end = 0.0
        self._any = dict.fromkeys(sc.EVENT_NAMES, False)
        self._ttg_s: float | None = None
        self._return = 0.0
        self._reward_sums: dict[str, float] = {}
        self._exec_sum = 0.0
        self._n_exec = 0
        self._exec_visible_sum = 0.0
        self._n_visible = 0
        self._planner_sums: dict[str, float] = {}
        self._planner_counts: dict[str, int] = {}
        self._n_planner = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._part = part_path(self.path)
        self._file = _FlushingFile(self._part)
        self._mcap = Writer(
            self._file,  # type: ignore[arg-type]
            chunk_size=chunk_bytes,
            compression={"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                         "none": CompressionType.NONE}[compression],
        )
        self._mcap.start(profile="", library=f"hyplan ({sc.SCHEMA_VERSION})")
        # Metadata records are written at once, outside chunks: a file cut before its
        # first chunk still says which episode it was.
        self._mcap.add_metadata(sc.METADATA_EPISODE, {
            k: (v if isinstance(v, str) else json.dumps(v)) for k, v in self.meta.items()})
        self._channels: dict[str, int] = {}
        for spec in sc.TOPICS.values():
            schema_id = self._mcap.register_schema(spec.schema_name, sc.SCHEMA_ENCODING,
                                                   spec.schema_bytes())
            self._channels[spec.topic] = self._mcap.register_channel(
                spec.topic, sc.MESSAGE_ENCODING, schema_id)
        self._emit(sc.TOPIC_META, 0, self.meta)
    # --- plumbing ---

    def _emit(self, topic: str, log_ns: int, payload: Any) -> None:
        self._emit_raw(topic, log_ns, _dumps(payload))

    def _emit_raw(self, topic: str, log_ns: int, data: bytes) -> None:
        self._mcap.add_message(self._channels[topic], log_time=log_ns, publish_time=log_ns,
                               data=data, sequence=self._n_steps)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._closed:
            return
        if exc is not None:
            self.abort(f"{exc_type.__name__ if exc_type else 'error'}: {exc}")
        else:
            self.close()

    @property
    def n_steps(self) -> int:
        return self._n_steps

    # --- scene ---

    def write_scene(self, layout: Mapping[str, Any]) -> None:
        """Write the static layout (``/scene/layout``) and its Foxglove view (``/scene/static``)."""
        rects = np.asarray(layout["rects"], dtype=float).reshape(-1, 5)
        kind_names = [str(k) for k in layout.get("kind_names", [])]
        kinds = [_kind_name(k, kind_names)
                 for k in np.asarray(layout["kinds"], dtype=object).reshape(-1).tolist()]
        if len(kinds) != len(rects):
            raise ValueError(f"{len(rects)} rects but {len(kinds)} kinds")
        route = np.asarray(layout["route"], dtype=float).reshape(-1, 2)
        goal = np.asarray(layout["goal"], dtype=float).reshape(2)
        if layout.get("ego_size") is not None:
            size = np.asarray(layout["ego_size"], dtype=float).reshape(-1)
            if size.shape != (2,) or not (np.isfinite(size).all() and (size > 0).all()):
                raise ValueError(f"ego_size must be (length, width) > 0 m, got {size.tolist()}")
            self._ego_size = (float(size[0]), float(size[1]))
        known = {"rects", "kinds", "kind_names", "route", "goal", "ego_size", "scene",
                 "exo_kinds"}
        msg: dict[str, Any] = {
            "rects": [dict(zip(sc.RECT_FIELDS, r, strict=True)) for r in rects.tolist()],
            "kinds": kinds,
            "route": [{"x": x, "y": y} for x, y in route.tolist()],
            "goal": goal.tolist(),
            "ego_size": list(self._ego_size),
        }
        if layout.get("scene") is not None:
            msg["scene"] = _flat_params(layout["scene"])
        if layout.get("exo_kinds") is not None:
            msg["exo_kinds"] = _exo_kinds(layout["exo_kinds"])
        msg["extra"] = _jsonable({k: v for k, v in layout.items() if k not in known})
        self._emit(sc.TOPIC_LAYOUT, 0, msg)
        self._emit_raw(sc.TOPIC_STATIC, 0, fg.layout_scene(rects, kinds, route, goal))

    # --- steps ---

    def write_step(self, t_s: float, step: Mapping[str, Any]) -> None:
        """Record one decision; see the module docstring for the fields of ``step``."""
        if self._closed:
            raise RuntimeError(f"{self.path.name}: write_step after close")
        index = self._n_steps
        t_s = float(t_s)
        log_ns = round(t_s * 1e9)
        t_end = float(step.get("t_end_s", t_s + self._dt_s))
        ego_in = step["ego"]
        ego = {f: _finite(ego_in[f]) for f in sc.EGO_FIELDS}
        exo = self._exo_record(step.get("exo"))
        action = {"acc": int(step["action"]["acc"]), "steer": _finite(step["action"]["steer"])}
        if action["acc"] not in (0, 1, 2):
            raise ValueError(f"action acc must be 0, 1 or 2, got {action['acc']}")
        reward = {str(k): float(v) for k, v in step.get("reward", {}).items()}
        if "total" not in reward:
            reward["total"] = float(sum(reward.values()))
        events_in = step.get("events", {})
        events = {str(k): bool(v) for k, v in events_in.items()}
        for name in sc.EVENT_NAMES:
            events.setdefault(name, False)
        exec_ms = float(step.get("exec_ms", float("nan")))
        ped_visible = bool(step["ped_visible"]) if "ped_visible" in step else self._ped_seen(exo)

        # Auxiliary messages first, /step last (its presence commits the step; schemas.py).
        planner = step.get("planner")
        if planner is not None:
            self._write_planner(index, t_s, log_ns, planner)
        paths = step.get("paths")
        if paths is not None:
            self._emit(sc.TOPIC_PATHS, log_ns, {
                "index": index, "t_s": t_s,
                **({"exo_paths": sc.encode_ndarray(paths["exo"], "<f4")} if "exo" in paths
                   else {}),
                **({"ego_path": sc.encode_ndarray(paths["ego"], "<f4")} if "ego" in paths
                   else {})})
        self._emit_raw(sc.TOPIC_DYNAMIC, log_ns,
                       fg.dynamic_scene(log_ns, ego, exo, paths, self._ego_size))
        image = step.get("image")
        if image is not None:
            self._emit(sc.TOPIC_IMAGE, log_ns, fg.compressed_image(log_ns, image))
        self._emit(sc.TOPIC_STEP, log_ns, {
            "index": index, "t_s": t_s, "t_end_s": t_end, "ego": ego, "exo": exo,
            "action": action, "reward": reward, "events": events,
            "exec_ms": _finite(exec_ms), "ped_visible": ped_visible,
            **({"fallback": str(step["fallback"])} if step.get("fallback") else {})})

        self._accumulate(t_end, reward, events, exec_ms, ped_visible)
        self._n_steps += 1

    def _exo_record(self, exo_in: Mapping[str, Any] | None) -> dict[str, list[Any]]:
        if exo_in is None:
            return {f: [] for f in (*sc.EXO_FLOAT_FIELDS, "kind", *sc.EXO_BOOL_FIELDS)}
        out: dict[str, list[Any]] = {f: _float_list(exo_in[f]) for f in sc.EXO_FLOAT_FIELDS}
        n = len(out["x"])
        kind = np.asarray(exo_in.get("kind", np.zeros(n, int))).reshape(-1)
        integral = kind.dtype.kind in "iub" or (
            kind.dtype.kind == "f" and np.array_equal(kind, np.round(kind)))
        if not integral:
            raise ValueError(f"exo kind must be integers (envs.AgentKind), got {kind.tolist()}")
        out["kind"] = kind.astype(np.int64).tolist()
        for f in sc.EXO_BOOL_FIELDS:
            out[f] = np.asarray(exo_in.get(f, np.ones(n, bool)), dtype=bool).reshape(-1).tolist()
        return out

    def _ped_seen(self, exo: Mapping[str, list[Any]]) -> bool:
        for present, visible, kind in zip(exo["present"], exo["visible"], exo["kind"]):
            if present and visible and (self._ped_kinds is None or kind in self._ped_kinds):
                return True
        return False

    def _write_planner(self, index: int, t_s: float, log_ns: int,
                       planner: Mapping[str, Any]) -> None:
        stats = {str(k): _finite(v) for k, v in planner.get("stats", {}).items()}
        msg: dict[str, Any] = {"index": index, "t_s": t_s, "stats": stats}
        if planner.get("pi") is not None:
            msg["pi"] = _float_list(planner["pi"])
        self._emit(sc.TOPIC_PLANNER, log_ns, msg)
        tree = planner.get("tree")
        if tree:
            arrays = {str(k): sc.encode_ndarray(v) for k, v in tree.items()}
            n_nodes = max((int(np.size(v)) for v in tree.values()), default=0)
            self._emit(sc.TOPIC_TREE, log_ns,
                       {"index": index, "t_s": t_s, "n_nodes": n_nodes, "arrays": arrays})
        if stats:
            self._n_planner += 1
            for k, v in stats.items():
                if v is not None:
                    self._planner_sums[k] = self._planner_sums.get(k, 0.0) + v
                    self._planner_counts[k] = self._planner_counts.get(k, 0) + 1

    def _accumulate(self, t_end: float, reward: Mapping[str, float],
                    events: Mapping[str, bool], exec_ms: float, ped_visible: bool) -> None:
        self._last_t_end = t_end
        for name in sc.EVENT_NAMES:
            if events[name]:
                self._any[name] = True
        if events["goal"] and self._ttg_s is None:
            self._ttg_s = t_end
        self._return += reward["total"]
        for k, v in reward.items():
            if k != "total":
                self._reward_sums[k] = self._reward_sums.get(k, 0.0) + v
        if math.isfinite(exec_ms):
            self._exec_sum += exec_ms
            self._n_exec += 1
            if ped_visible:
                self._exec_visible_sum += exec_ms
                self._n_visible += 1

    # --- end ---

    def summary(self) -> dict[str, Any]:
        """The summary that ``close`` would write now (without the caller's extras).

        Values that do not exist (ttg without a goal, exec ms without a timed step, planner
        means without a planner) are left out, not null (schemas.py: Foxglove's rules).
        """
        outcome = roll_up_events(self._any)  # the benchmark's roll-up (outcome.py)
        goal = outcome.goal
        out: dict[str, Any] = {
            "schema_version": sc.SCHEMA_VERSION,
            "outcome": outcome.label, **outcome.as_dict(),
            "steps": self._n_steps,
            "end_s": self._last_t_end,
            "return": self._return,
            "reward_sums": dict(self._reward_sums),
            "n_visible_steps": self._n_visible,
            "n_planner_steps": self._n_planner,
        }
        if goal and self._ttg_s is not None:
            out["ttg_s"] = self._ttg_s
        if self._n_exec:
            out["exec_ms_mean"] = self._exec_sum / self._n_exec
        if self._n_visible:
            out["exec_ms_visible"] = self._exec_visible_sum / self._n_visible
        if self._n_planner and self._planner_sums:
            out["planner_means"] = {k: self._planner_sums[k] / self._planner_counts[k]
                                    for k in self._planner_sums}
        return out

    def close(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Write ``/episode/summary`` and finish the file; returns the summary written.

        ``extra`` adds fields under ``summary["extra"]``. A key that repeats a computed field
        with a different value is not trusted: it is kept under ``caller_conflicts`` and
        warned about, and the computed value stands.
        """
        if self._closed:
            raise RuntimeError(f"{self.path.name}: closed twice")
        summary = self.summary()
        extra_in = _jsonable(dict(extra or {}))
        conflicts = {k: v for k, v in extra_in.items()
                     if k in summary and _jsonable(summary[k]) != v}
        summary["extra"] = {k: v for k, v in extra_in.items() if k not in summary}
        if conflicts:
            summary["caller_conflicts"] = conflicts
            warnings.warn(f"{self.path.name}: caller summary disagrees with the recorded steps "
                          f"on {sorted(conflicts)}; kept the recorded values", stacklevel=2)
        summary = _jsonable(summary)
        self._emit(sc.TOPIC_SUMMARY, round(self._last_t_end * 1e9), summary)
        # Finish the last chunk first: metadata records go straight to the file, and a
        # summary record placed before the last steps would survive a cut that loses them.
        self._mcap.flush()
        self._mcap.add_metadata(sc.METADATA_SUMMARY, {"json": json.dumps(summary)})
        self._finish()
        return summary

    def abort(self, reason: str) -> None:
        """Finish the file without a summary (the episode did not end); the reader reports it.

        It takes the episode's name only where no file of that name exists: an earlier file
        (a finished episode being replaced) is kept, and the aborted one removed.
        """
        if self._closed:
            return
        self._mcap.add_metadata("hyplan.aborted", {"reason": reason})
        self._finish(replace=False)

    def _finish(self, replace: bool = True) -> None:
        self._closed = True
        try:
            self._mcap.finish()
        finally:
            self._file.close()
            if replace or not self.path.exists():
                os.replace(self._part, self.path)
            else:
                self._part.unlink(missing_ok=True)
