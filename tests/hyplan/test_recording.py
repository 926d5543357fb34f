"""MCAP episode recording: round trip, computed summary, truncation, corrupt and foreign files,
the scene parameters a file carries, and every channel's schema against Foxglove's reader."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from hyplan.recording import (
    DEFAULT_EGO_SIZE_M,
    CorruptEpisodeError,
    EpisodeWriter,
    ForeignFileError,
    IncompatibleVersionError,
    RunWriter,
    episode_filename,
    iter_run,
    parse_episode_filename,
    read_episode,
    scene_parameters,
)
from hyplan.recording import schemas as sc
from hyplan.recording.writer import part_path

META = {"method": "HyPlan", "scene_id": "S3/test/0412", "scenario": "S3", "split": "test",
        "seed": 7, "config": {"K": 50, "gamma": 0.98}, "code_version": "abc123"}
LAYOUT = {"rects": [[50.0, 0.0, 0.0, 120.0, 7.0], [64.0, -4.0, 0.1, 4.5, 2.0]],
          "kinds": [0, 2], "kind_names": ["ROAD", "SIDEWALK", "PARKED_CAR"],
          "route": [[0.0, 0.0], [120.0, 0.0]], "goal": (120.0, 0.0)}


def _step(i: int, rng: np.random.Generator, *, image: bool = False, planner: bool = False,
          events: dict[str, bool] | None = None, visible: bool = True,
          exec_ms: float = 10.0) -> dict[str, Any]:
    step: dict[str, Any] = {
        "ego": {"x": 1.5 * i, "y": 0.1, "yaw": 0.02, "speed": 6.0 + i, "steer": -0.03},
        "exo": {"x": rng.random(2), "y": rng.random(2), "yaw": rng.random(2),
                "speed": rng.random(2), "kind": [0, 1], "present": [True, False],
                "visible": [visible, True]},
        "action": {"acc": i % 3, "steer": -0.03},
        "reward": {"speed": -0.01 * i, "action_change": -0.005},
        "events": events or {},
        "exec_ms": exec_ms,
    }
    if image:
        step["image"] = rng.integers(0, 255, (84, 84, 3), dtype=np.uint8)
    if planner:
        n = 9
        step["planner"] = {
            "stats": {"PT": 100.0 + i, "PTN": 4.0, "PTD": 2.5, "BNN": 15.0, "OBF": 0.9,
                      "NNET": 60.0},
            "pi": [0.1, 0.3, 0.6],
            "tree": {"parent": np.arange(n) - 1, "action": rng.integers(0, 3, n),
                     "L": rng.normal(size=n), "U": rng.normal(size=n) + 1,
                     "pruned": rng.random(n) > 0.5, "on_chosen_path": np.arange(n) < 3},
        }
        step["paths"] = {"exo": rng.random((2, 20, 2)), "ego": rng.random((30, 2))}
    return step


def test_round_trip_step_with_image_and_tree(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    steps = [_step(i, rng, image=True, planner=True) for i in range(5)]
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, META) as w:
        w.write_scene(LAYOUT)
        for i, s in enumerate(steps):
            w.write_step(0.25 * i, s)
    ep = read_episode(path)
    assert ep.complete and ep.recovery.n_steps == 5 and ep.warnings == []
    assert ep.meta["config"] == {"K": 50, "gamma": 0.98} and ep.seed == 7
    assert ep.layout is not None
    np.testing.assert_array_equal(ep.layout["rects"], np.asarray(LAYOUT["rects"]))
    np.testing.assert_array_equal(ep.layout["goal"], [120.0, 0.0])
    st_ = ep.steps
    np.testing.assert_array_equal(st_.t_s, 0.25 * np.arange(5))
    np.testing.assert_array_equal(st_.ego["speed"], 6.0 + np.arange(5))
    np.testing.assert_array_equal(st_.acc, np.arange(5) % 3)
    np.testing.assert_allclose(st_.exo["x"], np.stack([s["exo"]["x"] for s in steps]))
    assert st_.exo["present"][:, 1].sum() == 0
    np.testing.assert_allclose(st_.reward["total"], -0.01 * np.arange(5) - 0.005)
    np.testing.assert_array_equal(st_.planner["PT"], 100.0 + np.arange(5))
    np.testing.assert_array_equal(st_.pi[2], [0.1, 0.3, 0.6])
    for i in (0, 4):
        np.testing.assert_array_equal(ep.image(i), steps[i]["image"])  # PNG is lossless
        tree = ep.tree(i)
        assert tree is not None
        want = steps[i]["planner"]["tree"]
        np.testing.assert_array_equal(tree["parent"], want["parent"])
        np.testing.assert_allclose(tree["L"], want["L"], rtol=1e-6)  # stored as float32
        np.testing.assert_array_equal(tree["pruned"], want["pruned"])
        paths = ep.paths(i)
        assert paths is not None
        np.testing.assert_allclose(paths["exo"], steps[i]["paths"]["exo"], rtol=1e-6)
    assert ep.image_indices == list(range(5)) and ep.tree(99) is None


def test_foxglove_topics_carry_foxglove_schemas(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, META) as w:
        w.write_scene(LAYOUT)
        w.write_step(0.0, _step(0, np.random.default_rng(1), image=True, planner=True))
    with open(path, "rb") as f:
        msgs = {ch.topic: (schema.name, json.loads(m.data))
                for schema, ch, m in make_reader(f).iter_messages()}
    assert msgs[sc.TOPIC_IMAGE][0] == "foxglove.CompressedImage"
    assert msgs[sc.TOPIC_IMAGE][1]["format"] == "png"
    name, static = msgs[sc.TOPIC_STATIC]
    assert name == "foxglove.SceneUpdate" and len(static["entities"][0]["cubes"]) == 2
    dyn = msgs[sc.TOPIC_DYNAMIC][1]["entities"][0]
    assert len(dyn["cubes"]) == 2  # ego + the one present pedestrian
    assert len(dyn["lines"]) == 3  # ego path + two predicted paths
    assert dyn["lines"][0]["points"][0].keys() == {"x", "y", "z"}


def test_summary_is_computed_from_the_steps(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    path = tmp_path / "ep.mcap"
    w = EpisodeWriter(path, META)
    w.write_step(0.0, _step(0, rng, visible=False, exec_ms=500.0))
    w.write_step(0.25, _step(1, rng, events={"near_miss": True}, exec_ms=20.0))
    w.write_step(0.5, _step(2, rng, events={"goal": True}, exec_ms=40.0) | {"t_end_s": 0.6})
    with pytest.warns(UserWarning, match="goal"):
        summary = w.close({"goal": False, "wall_s": 3.5})
    assert summary["goal"] and summary["near_miss"] and not summary["crash"]
    assert summary["ttg_s"] == 0.6 and summary["end_s"] == 0.6 and summary["steps"] == 3
    assert summary["exec_ms_visible"] == pytest.approx(30.0)  # the hidden 500 ms left out
    assert summary["return"] == pytest.approx(-0.03 - 0.015)
    assert summary["extra"] == {"wall_s": 3.5} and summary["caller_conflicts"] == {"goal": False}
    assert read_episode(path).summary == summary


def test_near_miss_then_crash_is_a_crash(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    with EpisodeWriter(tmp_path / "ep.mcap", META) as w:
        w.write_step(0.0, _step(0, rng, events={"near_miss": True}))
        w.write_step(0.25, _step(1, rng, events={"crash": True, "goal": True}))
    s = read_episode(tmp_path / "ep.mcap").summary
    assert s is not None
    assert (s["crash"], s["near_miss"], s["goal"], s["outcome"]) == (True, False, False, "crash")


def _steps_per_complete_chunk(path: Path) -> list[tuple[int, int]]:
    """(end offset, /step messages) of each chunk, by mcap's own parser (not ours)."""
    with open(path, "rb") as f:
        chunk_index = make_reader(f).get_summary().chunk_indexes  # type: ignore[union-attr]
    topics: dict[int, str] = {}
    counts = []
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                n = 0
                for r in breakup_chunk(rec):
                    if hasattr(r, "topic"):
                        topics[r.id] = r.topic  # type: ignore[union-attr]
                    elif hasattr(r, "channel_id") and topics[r.channel_id] == sc.TOPIC_STEP:
                        n += 1
                counts.append(n)
    return [(ci.chunk_start_offset + ci.chunk_length, n) for ci, n in zip(chunk_index, counts)]


def test_truncated_file_recovers_complete_chunks(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, META, chunk_bytes=16 * 1024) as w:
        w.write_scene(LAYOUT)
        for i in range(60):
            w.write_step(0.25 * i, _step(i, rng, image=True, planner=True))
    chunks = _steps_per_complete_chunk(path)
    assert len(chunks) >= 4
    data = path.read_bytes()
    k = len(chunks) // 2
    start_k = chunks[k - 1][0]
    cut = (start_k + chunks[k][0]) // 2  # the middle of chunk k
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(data[:cut])
    ep = read_episode(cut_path)
    expected = sum(n for _, n in chunks[:k])
    assert 0 < expected < 60
    assert len(ep.steps) == expected == ep.recovery.n_steps
    np.testing.assert_array_equal(ep.steps.index, np.arange(expected))
    assert ep.summary is None and ep.recovery.summary_missing and not ep.complete
    assert not ep.recovery.mcap_complete and ep.recovery.n_chunks == k
    assert "truncated" in ep.recovery.reason and f"{expected} steps" in ep.recovery.reason
    # Every recovered step has its image and tree (``/step`` is written last).
    assert ep.image_indices == list(range(expected))
    assert ep.tree(expected - 1) is not None
    # Cut before any chunk: the metadata record still names the episode.
    (tmp_path / "early.mcap").write_bytes(data[: chunks[0][0] - 10])
    early = read_episode(tmp_path / "early.mcap")
    assert early.scene_id == "S3/test/0412" and len(early.steps) == 0 and not early.complete
    # Cut inside the magic/header: nothing to recover.
    (tmp_path / "tiny.mcap").write_bytes(data[:12])
    with pytest.raises(CorruptEpisodeError, match=r"tiny.mcap"):
        read_episode(tmp_path / "tiny.mcap")


def test_writer_that_never_closes_leaves_a_readable_file(tmp_path: Path) -> None:
    """What a killed process leaves: no close, yet the finished chunks are on disk."""
    rng = np.random.default_rng(5)
    path = tmp_path / "killed.mcap"
    w = EpisodeWriter(path, META, chunk_bytes=8 * 1024)
    for i in range(40):
        w.write_step(0.25 * i, _step(i, rng, image=True))
    # the writer is still open: the episode is in its part file, not under its name
    assert not path.exists() and list(tmp_path.glob("*.mcap")) == []
    ep = read_episode(part_path(path))
    assert 0 < len(ep.steps) < 40 and ep.summary is None
    w.abort("test over")
    ep = read_episode(path)
    assert len(ep.steps) == 40 and ep.recovery.aborted == "test over" and not ep.complete
    assert not part_path(path).exists()


def test_an_episode_takes_its_name_only_when_finished(tmp_path: Path) -> None:
    """Written under a part name, renamed on close; an aborted rewrite keeps the old file."""
    rng = np.random.default_rng(7)
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, META) as w:
        for i in range(5):
            w.write_step(0.25 * i, _step(i, rng))
        assert not path.exists() and part_path(path).is_file()
    assert read_episode(path).complete and not part_path(path).exists()
    size = path.stat().st_size
    w = EpisodeWriter(path, META)  # a rerun of the same episode, interrupted
    w.write_step(0.0, _step(0, rng))
    w.abort("interrupted")
    assert read_episode(path).complete and path.stat().st_size == size
    assert list(tmp_path.iterdir()) == [path]


def test_corrupt_foreign_and_version_errors_name_the_file(tmp_path: Path) -> None:
    noise = tmp_path / "noise.mcap"
    noise.write_bytes(np.random.default_rng(6).bytes(5000))
    with pytest.raises(CorruptEpisodeError, match=r"noise.mcap: not an MCAP file"):
        read_episode(noise)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/imu", "json", w.register_schema("Imu", "jsonschema", b"{}"))
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    with pytest.raises(ForeignFileError, match=r"foreign.mcap"):
        read_episode(foreign)
    # A flipped byte inside a compressed chunk: the chunk CRC catches it.
    good = tmp_path / "good.mcap"
    with EpisodeWriter(good, META) as ew:
        for i in range(5):
            ew.write_step(0.25 * i, _step(i, np.random.default_rng(i)))
    end, _ = _steps_per_complete_chunk(good)[0]
    data = bytearray(good.read_bytes())
    data[end - 40] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(CorruptEpisodeError, match=r"flipped.mcap"):
        read_episode(bad)
    future = tmp_path / "future.mcap"
    with open(future, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(sc.METADATA_EPISODE, {"schema_version": "hyplan.recording/9",
                                             "method": "x", "scene_id": "S1/test/0000"})
        w.finish()
    with pytest.raises(IncompatibleVersionError, match=r"future.mcap"):
        read_episode(future)


def test_run_writer_and_iter_run(tmp_path: Path) -> None:
    run = RunWriter(tmp_path / "run", {"methods": ["HyPlan"], "split": "test",
                                       "config": {"a": 1}, "code_version": "v1"})
    manifest = json.loads((run.run_dir / "manifest.json").read_text())
    assert manifest["methods"] == ["HyPlan"] and "created" in manifest and "command" in manifest
    meta = {k: v for k, v in META.items() if k not in ("config", "code_version")}
    with run.episode(meta) as w:
        w.write_step(0.0, _step(0, np.random.default_rng(7), events={"goal": True}))
    assert (run.run_dir / "HyPlan__S3-test-0412__seed7.mcap").exists()
    with pytest.raises(FileExistsError):
        run.episode(meta)
    (run.run_dir / "junk.mcap").write_bytes(b"\x00" * 10)
    problems: list[Any] = []
    eps = list(iter_run(run.run_dir, problems))
    assert [e.meta["code_version"] for e in eps] == ["v1"]
    assert [(p.file, p.kind) for p in problems] == [("junk.mcap", "corrupt")]


@settings(max_examples=40, deadline=None)
@given(method=st.text(st.characters(blacklist_categories=("Cs",)), min_size=1, max_size=12),
       scenario=st.text(st.characters(blacklist_characters="/", blacklist_categories=("Cs",)),
                        min_size=1, max_size=6),
       split=st.sampled_from(["train", "test", "calibration", "val-2"]),
       index=st.integers(0, 99999), seed=st.integers(-5, 10**6))
@example(method="a__b", scenario="S__1-x", split="val-2", index=3, seed=-1)
@example(method="Hy Plan/ß", scenario="%2F", split="test", index=0, seed=0)
def test_file_names_are_safe_and_reversible(method: str, scenario: str, split: str,
                                            index: int, seed: int) -> None:
    scene_id = f"{scenario}/{split}/{index:04d}"
    name = episode_filename(method, scene_id, seed)
    assert "/" not in name and "\x00" not in name
    assert parse_episode_filename(name) == (method, scene_id, seed)


def test_file_name_example() -> None:
    assert episode_filename("HyPlan", "S3/test/0412", 3) == "HyPlan__S3-test-0412__seed3.mcap"


def test_a_name_that_is_not_utf8_text_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match=re.escape("the method '\\ud800' is not valid UTF-8")):
        episode_filename("\ud800", "S3/test/0412", 3)
    with pytest.raises(ValueError, match="scene id"):
        episode_filename("HyPlan", "S\ud800/test/0412", 3)


def test_bench_recording_runs() -> None:
    from hyplan.bench.recording import bench_recording

    us = bench_recording(10, image=True, planner=True)
    assert 0 < us < 1e5


# --- Foxglove's JSON-schema reader ---------------------------------------------------------
# A port of ``parseJsonSchema`` in foxglove/mcap ``typescript/support/src/parseJsonSchema.ts``
# (the function Foxglove runs on every ``jsonschema`` channel; a throw there drops the topic
# from the Plot and Raw Messages panels). It accepts exactly:
#   - an object schema: ``"type": "object"`` with a ``properties`` mapping (it iterates it);
#   - per field: ``oneOf`` only when every alternative has a numeric ``const``; else ``type``
#     one string of boolean | string | number | integer | object | array ("null", type
#     lists and unknown names throw); ``contentEncoding`` absent or "base64" on a string;
#   - an array's ``items``: one schema of type boolean | string (no contentEncoding) |
#     number | integer | object (an array of arrays, a union or a missing ``items`` throws).

class FoxgloveSchemaError(ValueError):
    pass


def foxglove_datatypes(schema: dict[str, Any], type_name: str) -> dict[str, list[str]]:
    """Foxglove's datatypes of a JSON schema (type name -> field names), or the error it
    would throw."""
    out: dict[str, list[str]] = {}

    def visit(node: Any, name: str, path: str) -> None:
        if not isinstance(node, dict) or node.get("type") != "object":
            raise FoxgloveSchemaError(f'{name}: expected "type": "object", got {node!r}')
        props = node.get("properties")
        if not isinstance(props, dict):
            raise FoxgloveSchemaError(f"{name}: object without properties")
        fields = []
        for field_name, field in props.items():
            where = f"{path}{field_name}"
            if isinstance(field.get("oneOf"), list):
                if not all(isinstance(a.get("const"), int | float) for a in field["oneOf"]):
                    raise FoxgloveSchemaError(f"{where}: oneOf alternatives must be numbers")
                fields.append(field_name)
                continue
            kind = field.get("type")
            if kind == "string":
                if field.get("contentEncoding") not in (None, "base64"):
                    raise FoxgloveSchemaError(f"{where}: contentEncoding")
            elif kind == "object":
                visit(field, f"{name}.{field_name}", f"{where}.")
            elif kind == "array":
                items = field.get("items")
                if not isinstance(items, dict):
                    raise FoxgloveSchemaError(f"{where}: array without one items schema")
                item_kind = items.get("type")
                if item_kind == "object":
                    visit(items, f"{name}.{field_name}", f"{where}[].")
                elif item_kind == "string" and items.get("contentEncoding") is not None:
                    raise FoxgloveSchemaError(f"{where}: contentEncoding for array items")
                elif item_kind not in ("boolean", "string", "number", "integer", "object"):
                    raise FoxgloveSchemaError(f"{where}: unsupported array item type "
                                              f"{item_kind!r}")
            elif kind not in ("boolean", "number", "integer"):
                raise FoxgloveSchemaError(f"{where}: unsupported type {kind!r}")
            fields.append(field_name)
        out[name] = fields

    visit(schema, type_name, "")
    return out


_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "boolean": (bool,), "string": (str,), "integer": (int,), "number": (int, float),
    "object": (dict,), "array": (list,),
}


def conforms(value: Any, schema: dict[str, Any], where: str = "") -> list[str]:
    """Where ``value`` disagrees with ``schema``'s types (null allowed for numbers only:
    a step's non-finite value, which Foxglove shows as missing)."""
    kind = schema.get("type")
    if value is None:
        return [] if kind in ("number", "integer") else [f"{where}: null for {kind}"]
    if isinstance(value, bool) and kind in ("integer", "number"):
        return [f"{where}: bool for {kind}"]
    if not isinstance(value, _JSON_TYPES[kind]):
        return [f"{where}: {type(value).__name__} for {kind}"]
    bad: list[str] = []
    if kind == "object":
        for key in schema.get("required", []):
            if key not in value:
                bad.append(f"{where}.{key}: required, missing")
        for key, sub in schema["properties"].items():
            if key in value:
                bad += conforms(value[key], sub, f"{where}.{key}")
    elif kind == "array":
        for i, item in enumerate(value):
            bad += conforms(item, schema["items"], f"{where}[{i}]")
    return bad


def _full_episode(path: Path, *, scene: bool = True) -> None:
    """Every topic the writer has: layout with scene parameters, image, tree, paths, close."""
    from envs import parse_scene_id

    rng = np.random.default_rng(11)
    layout = {**LAYOUT, "ego_size": (4.5, 1.8), "family": "S3"}
    if scene:
        layout["scene"] = scene_parameters(parse_scene_id("S3/test/0412"))
    with EpisodeWriter(path, META) as w:
        w.write_scene(layout)
        for i in range(3):
            step = _step(i, rng, image=True, planner=True, events={"goal": i == 2})
            step["exo"]["x"][1] = np.nan  # a non-finite value is null in a number field
            w.write_step(0.25 * i, step)


def test_every_embedded_schema_loads_in_foxglove(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    _full_episode(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        messages = [(ch.topic, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    assert set(channels) == set(sc.TOPIC_NAMES) == set(sc.TOPICS)
    for topic, schema in channels.items():
        assert schema.encoding == "jsonschema"
        types = foxglove_datatypes(json.loads(schema.data), schema.name)
        assert schema.name in types, topic
    layout_types = foxglove_datatypes(sc.SCENE_LAYOUT, "hyplan.SceneLayout")
    assert "hyplan.SceneLayout.scene" in layout_types  # the scene's parameters are described
    # Messages agree with their schemas (Foxglove does not check: we do).
    seen = set()
    for topic, msg in messages:
        assert conforms(msg, sc.TOPICS[topic].schema, topic) == []
        seen.add(topic)
    assert seen == set(sc.TOPIC_NAMES)


@pytest.mark.parametrize("field", [
    {"type": ["number", "null"]},                             # format 1 summary: ttg_s
    {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},  # rects
    {"type": "array", "items": {"type": ["integer", "string"]}},               # kinds
    {"type": ["object", "null"]},                             # planner_means
    {"type": "array"},                                        # no items
    {"oneOf": [{"type": "number"}, {"type": "string"}]},
    {"type": "object"},                                       # no properties
])
def test_foxglove_rules_reject_what_format_1_used(field: dict[str, Any]) -> None:
    with pytest.raises(FoxgloveSchemaError):
        foxglove_datatypes({"type": "object", "properties": {"f": field}}, "T")


def test_scene_parameters_say_what_the_file_was(tmp_path: Path) -> None:
    from envs import parse_scene_id

    params = scene_parameters(parse_scene_id("S3/test/0412"))
    # 412 = 8 * 46 + 44: speed 0.25 + 0.8 m/s, distance 4.75 + 44 m (the scene grid)
    assert params["ped_speed_mps"] == pytest.approx(1.05)
    assert params["crossing_distance_m"] == pytest.approx(48.75)
    assert (params["split"], params["index"], params["family"]) == ("test", 412, "S3")
    assert (params["ped_along_m"], params["ped_lateral_m"]) == (67.0, -6.0)
    assert (params["parked_along_m"], params["parked_lateral_m"]) == ([64.0], [-4.0])
    assert params["route_length_m"] == 120.0 and "turn_radius_m" not in params
    assert set(params) <= set(sc.SCENE_PARAMS)
    assert conforms(params, sc.SCENE_LAYOUT["properties"]["scene"]) == []
    s9 = scene_parameters(parse_scene_id("S9/train/0000"))
    assert s9["turn_radius_m"] == 6.0 and s9["crossing_distance_m"] == 0.0
    path = tmp_path / "ep.mcap"
    _full_episode(path)
    ep = read_episode(path)
    assert ep.scene_params == params
    assert ep.ego_size == (4.5, 1.8)
    assert ep.layout is not None and ep.layout["extra"] == {"family": "S3"}
    assert ep.layout["kinds"].tolist() == ["ROAD", "PARKED_CAR"]  # ints mapped to names
    np.testing.assert_array_equal(ep.layout["route"], [[0.0, 0.0], [120.0, 0.0]])


def test_a_layout_without_scene_or_ego_size_reads_with_the_default_ego(tmp_path: Path) -> None:
    from envs.config import EgoConfig

    assert (EgoConfig().length_m, EgoConfig().width_m) == DEFAULT_EGO_SIZE_M
    with EpisodeWriter(tmp_path / "ep.mcap", META) as w:
        w.write_scene(LAYOUT)
    ep = read_episode(tmp_path / "ep.mcap")
    assert ep.scene_params is None and ep.ego_size == DEFAULT_EGO_SIZE_M
    with EpisodeWriter(tmp_path / "bad.mcap", META) as w, \
            pytest.raises(ValueError, match="scene parameter 'nested'"):
        w.write_scene({**LAYOUT, "scene": {"nested": {"a": 1}}})
    with EpisodeWriter(tmp_path / "bad2.mcap", META) as w, \
            pytest.raises(ValueError, match="ego_size"):
        w.write_scene({**LAYOUT, "ego_size": (4.5, -1.0)})


def test_summary_leaves_absent_values_out(tmp_path: Path) -> None:
    rng = np.random.default_rng(12)
    with EpisodeWriter(tmp_path / "ep.mcap", META) as w:
        w.write_step(0.0, _step(0, rng, visible=False, exec_ms=float("nan")))
        w.write_step(0.25, _step(1, rng, visible=False, events={"timeout": True},
                                 exec_ms=float("nan")))
    s = read_episode(tmp_path / "ep.mcap").summary
    assert s is not None and s["outcome"] == "timeout"
    for absent in ("ttg_s", "exec_ms_mean", "exec_ms_visible", "planner_means"):
        assert absent not in s
    assert None not in s.values()


def test_exo_kinds_are_integers(tmp_path: Path) -> None:
    rng = np.random.default_rng(13)
    step = _step(0, rng)
    step["exo"]["kind"] = ["pedestrian", "car"]
    with EpisodeWriter(tmp_path / "ep.mcap", META) as w, \
            pytest.raises(ValueError, match="exo kind must be integers"):
        w.write_step(0.0, step)


def test_reads_format_1_files(tmp_path: Path) -> None:
    """A file in the old form (nested-list layout, int kinds with names, string exo kinds,
    ego_size under extra, a null ttg) reads into the same Episode."""
    path = tmp_path / "v1.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ids = {t: w.register_channel(t, "json", w.register_schema(
                   sc.TOPICS[t].schema_name, "jsonschema", b"{}"))
               for t in (sc.TOPIC_META, sc.TOPIC_LAYOUT, sc.TOPIC_STEP, sc.TOPIC_SUMMARY)}
        meta = {**META, "schema_version": "hyplan.recording/1"}
        w.add_message(ids[sc.TOPIC_META], 0, json.dumps(meta).encode(), 0)
        layout = {"rects": LAYOUT["rects"], "kinds": [0, "CURB"], "kind_names": ["ROAD"],
                  "route": LAYOUT["route"], "goal": [120.0, 0.0],
                  "extra": {"ego_size": [4.0, 1.9]}}
        w.add_message(ids[sc.TOPIC_LAYOUT], 0, json.dumps(layout).encode(), 0)
        step = {"index": 0, "t_s": 0.0, "ego": dict.fromkeys(sc.EGO_FIELDS, 0.0),
                "exo": {"x": [1.0], "y": [2.0], "yaw": [0.0], "speed": [1.0],
                        "kind": ["pedestrian"], "present": [True], "visible": [True]},
                "action": {"acc": 1, "steer": 0.0}, "reward": {"total": -1.0},
                "events": {"timeout": True}, "exec_ms": 3.0}
        w.add_message(ids[sc.TOPIC_STEP], 0, json.dumps(step).encode(), 0)
        summary = {"outcome": "timeout", "crash": False, "near_miss": False, "goal": False,
                   "timeout": True, "steps": 1, "ttg_s": None, "end_s": 0.25,
                   "planner_means": None}
        w.add_message(ids[sc.TOPIC_SUMMARY], 0, json.dumps(summary).encode(), 0)
        w.finish()
    ep = read_episode(path)
    assert ep.complete and ep.ego_size == (4.0, 1.9) and ep.scene_params is None
    assert ep.layout is not None and ep.layout["rects"].shape == (2, 5)
    assert ep.layout["kinds"].tolist() == ["ROAD", "CURB"]
    assert ep.steps.exo_kind[0, 0] == "pedestrian"


def test_cut_inside_a_message_index_is_a_truncation(tmp_path: Path) -> None:
    """mcap reads a message index field by field: a cut there is a short read at the end of
    the file, not corruption; every chunk before it still counts."""
    rng = np.random.default_rng(14)
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, META) as w:
        for i in range(5):
            w.write_step(0.25 * i, _step(i, rng, events={"goal": i == 4}))
    end, n_steps = _steps_per_complete_chunk(path)[-1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: end + 12])  # opcode, length and a bit of the index
    ep = read_episode(cut)
    assert len(ep.steps) == 5 == n_steps and not ep.recovery.mcap_complete
    assert ep.complete  # the summary message was in the last chunk
