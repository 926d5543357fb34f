"""MCAP episode recording: round trip, computed summary, truncation, corrupt and foreign files."""

from __future__ import annotations

import json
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
    CorruptEpisodeError,
    EpisodeWriter,
    ForeignFileError,
    IncompatibleVersionError,
    RunWriter,
    bench_recording,
    episode_filename,
    iter_run,
    parse_episode_filename,
    read_episode,
)
from hyplan.recording import schemas as sc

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
    assert msgs["/intention_image"][0] == "foxglove.CompressedImage"
    assert msgs["/intention_image"][1]["format"] == "png"
    name, static = msgs["/scene/static"]
    assert name == "foxglove.SceneUpdate" and len(static["entities"][0]["cubes"]) == 2
    dyn = msgs["/scene/dynamic"][1]["entities"][0]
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
    ep = read_episode(path)  # the writer is still open
    assert 0 < len(ep.steps) < 40 and ep.summary is None
    w.abort("test over")
    ep = read_episode(path)
    assert len(ep.steps) == 40 and ep.recovery.aborted == "test over" and not ep.complete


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
@given(method=st.text(min_size=1, max_size=12),
       scenario=st.text(st.characters(blacklist_characters="/"), min_size=1, max_size=6),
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


def test_bench_recording_runs() -> None:
    us = bench_recording(10, image=True, planner=True)
    assert 0 < us < 1e5
